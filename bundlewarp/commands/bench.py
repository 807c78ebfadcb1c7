"""``bundlewarp bench``: every benchmark of ``benchmarks/`` beside its named references, one JSON
and one printed table.

A benchmark is a module ``benchmarks/bench_<name>.py`` with ``run(quick: bool) -> list[dict]``
(rows of ``benchmarks/benchlib.py``); it is found by listing that folder, so adding one is adding
a module. The folder ships with the source checkout, not with an installed wheel.
"""

from __future__ import annotations

import importlib
import os
import sys
import time
from pathlib import Path
from types import ModuleType

NAME = "bench"
ORDER = 40
HELP = "run the benchmarks beside their references (DAQP, ProxSuite, Clarabel, QPLayer, MuJoCo, Genesis)"


def benchmarks_folder() -> Path:
    """``benchmarks/`` of the source checkout this package runs from."""
    folder = Path(__file__).resolve().parents[2] / "benchmarks"
    if not (folder / "benchlib.py").is_file():
        raise ValueError(f"bench: no benchmarks folder at {folder}; accepted: run from a source checkout "
                         f"(pip install -e .), where benchmarks/ sits beside bundlewarp/")
    return folder


def available() -> list[str]:
    """Names of the benchmarks (``bench_<name>.py`` defining ``run``), sorted."""
    folder = benchmarks_folder()
    return sorted(p.stem.removeprefix("bench_") for p in folder.glob("bench_*.py")
                  if "\ndef run(" in p.read_text(encoding="utf-8"))


def load(name: str) -> ModuleType:
    """The module of benchmark ``name`` (``"lib"``: ``benchlib``), its folder put on ``sys.path``
    (the benchmarks import ``benchlib``)."""
    folder = str(benchmarks_folder())
    if folder not in sys.path:
        sys.path.insert(0, folder)
    return importlib.import_module(f"bench{name}" if name == "lib" else f"bench_{name}")


def add_arguments(p) -> None:
    p.add_argument("--only", action="append", default=None,
                   help="repeatable or comma-separated benchmark names (default: all: filter, filter_grad, franka, "
                        "mpm, rows)")
    p.add_argument("--quick", action="store_true", help="small sizes and one repeat: a fast smoke check, not a measurement")
    p.add_argument("--out", required=True, help="JSON file to write (every row, the machine and the load average)")


def main(args) -> int:
    from ..atomic import check_writable_folder

    names = available()
    only = [x for item in (args.only or []) for x in item.split(",") if x] or names
    if unknown := [x for x in only if x not in names]:
        raise ValueError(f"only: unknown benchmark(s) {unknown}; accepted: {names}")
    if os.path.isdir(args.out):
        raise ValueError(f"out: {args.out!r} is a folder; accepted: a JSON file path")
    check_writable_folder(os.path.dirname(os.path.abspath(args.out)), "out")
    lib = load("lib")  # benchlib: the row format, the table, the JSON writer
    rows, seconds = [], {}
    for name in only:
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        rows += load(name).run(quick=args.quick)
        seconds[name] = time.perf_counter() - t0
    lib.write_json(args.out, {"quick": args.quick, "benchmarks": only, "machine": lib.machine(),
                              "wall_seconds": seconds, "rows": rows})
    print(lib.format_table(rows))
    print(f"[bench] wrote {args.out}", file=sys.stderr)
    return 0
