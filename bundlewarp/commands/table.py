"""``bundlewarp table``: one scene's methods over several runs (seeds), mean ± 95 % CI."""

from __future__ import annotations

import json

from ..metrics import METRICS

NAME = "table"
ORDER = 20
HELP = "one scene's methods over several runs (seeds): mean ± 95 % CI"


def add_arguments(tb) -> None:
    tb.add_argument("runs", nargs="+", help="`bundlewarp run` folders of one scene (one per seed)")
    tb.add_argument("--metrics", default="SR,CSR,MMC,ACM,CS",
                    help=f"comma-separated metric names, of {', '.join(METRICS)}")


def main(args) -> int:
    from ..experiments.compare import seed_table

    try:
        print(seed_table(args.runs, tuple(x for x in args.metrics.split(",") if x)))
    except json.JSONDecodeError as err:
        raise ValueError(f"runs: a run's JSON file is unreadable ({err}); rerun its `bundlewarp run` command") from None
    except FileNotFoundError as err:
        raise ValueError(f"runs: {err.filename} is missing (not a finished `bundlewarp run` folder)") from None
    return 0
