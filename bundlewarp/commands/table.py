"""``bundlewarp table``: one scene's methods over several runs (seeds), mean ± 95 % CI."""

from __future__ import annotations

NAME = "table"
ORDER = 20
HELP = "one scene's methods over several runs (seeds): mean ± 95 % CI"


def add_arguments(tb) -> None:
    tb.add_argument("runs", nargs="+", help="`bundlewarp run` folders of one scene (one per seed)")
    tb.add_argument("--metrics", default="SR,CSR,MMC,ACM,CS", help="comma-separated metric names")


def main(args) -> int:
    from ..experiments.compare import seed_table

    print(seed_table(args.runs, tuple(x for x in args.metrics.split(",") if x)))
    return 0
