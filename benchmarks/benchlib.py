"""What the benchmarks share: one row format for the side-by-side table, the table, the machine
description and an atomic JSON write.

Every ``bench_<name>.py`` here exposes ``run(quick: bool = False) -> list[dict]`` of :func:`row`
dicts (``bundlewarp bench`` finds them by that function) and stays runnable as a script.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

from bundlewarp.atomic import write_atomic

__all__ = ["row", "timed", "machine", "format_table", "write_json", "script_main"]

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def row(name: str, case: str, ours: str, ours_s: float, unit: str, reference: str,
        reference_s: float | None, measured: bool, **extra) -> dict:
    """One comparison: ``ours`` took ``ours_s`` seconds ``unit`` (e.g. "per QP") on ``case``;
    ``reference`` took ``reference_s`` (``None``: not available), ``measured`` in this same run
    (``False``: a recorded figure, named in ``extra["reference_source"]``). ``ratio`` = ours /
    reference (below 1: ours is faster)."""
    ratio = ours_s / reference_s if reference_s else None
    return {"name": name, "case": case, "ours": ours, "ours_s": ours_s, "unit": unit, "reference": reference,
            "reference_s": reference_s, "ratio": ratio, "reference_measured": bool(measured), **extra}


def timed(fn, repeats: int, calls: int = 1) -> tuple[float, float, object]:
    """``(wall s, thread CPU s, last output)`` of ``fn()``: the medians over ``repeats`` of the mean
    of ``calls`` calls, after one warm-up call. On a shared machine the CPU time is what a call
    costs on a core of its own."""
    out = fn()  # warm-up
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(calls):
            out = fn()
        times.append((time.perf_counter() - t0) / calls)
        cpu.append((time.thread_time() - c0) / calls)
    return statistics.median(times), statistics.median(cpu), out


def machine() -> dict:
    """Where and when: platform, Python, torch, cores available, load average, UTC time."""
    import torch

    return {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cores": len(os.sched_getaffinity(0)), "load_avg": os.getloadavg(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def _seconds(s: float | None) -> str:
    if s is None:
        return "-"
    for scale, unit in ((1.0, "s"), (1e-3, "ms"), (1e-6, "us")):
        if abs(s) >= scale:
            return f"{s / scale:.3g} {unit}"
    return f"{s * 1e9:.3g} ns"


def format_table(rows: list[dict]) -> str:
    """The rows as a text table; a reference not measured in this run is marked ``*``."""
    head = ("bench", "case", "ours", "ours", "reference", "reference", "ratio")
    body = [(r["name"], r["case"], r["ours"], f"{_seconds(r['ours_s'])} {r['unit']}",
             r["reference"] + ("" if r["reference_measured"] else " *"), _seconds(r["reference_s"]),
             "-" if r["ratio"] is None else f"{r['ratio']:.3g}") for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(line, widths)).rstrip() for line in [head, *body]]
    lines.insert(1, "-" * len(lines[0]))
    if any(not r["reference_measured"] for r in rows):
        lines.append("* not measured in this run: a recorded figure (its reference_source in the JSON)")
    return "\n".join(lines)


def write_json(path: str | os.PathLike, payload) -> None:
    """``json.dump(payload)`` to ``path`` atomically (indented)."""
    write_atomic(path, lambda f: json.dump(payload, f, indent=1))


def script_main(name: str, run, doc: str, quick_help: str, argv=None, **extra) -> int:
    """The command line a benchmark script shares, ``[--quick] [--out FILE]`` (default
    ``benchmarks/results/<name>.json``): runs ``run(quick)``, prints the table, writes the JSON
    (the rows, the machine and ``extra``)."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--quick", action="store_true", help=quick_help)
    p.add_argument("--out", default=os.path.join(RESULTS, f"{name}.json"))
    args = p.parse_args(argv)
    rows = run(args.quick)
    print(format_table(rows))
    write_json(args.out, {"benchmark": name, "quick": args.quick, "machine": machine(), **extra, "rows": rows})
    print(f"wrote {args.out}")
    return 0
