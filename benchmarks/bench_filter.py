"""Safety-filter speed and accuracy: our backends beside DAQP and qpsolvers loops on the same QPs.

    python benchmarks/bench_filter.py [--quick] [--out benchmarks/results/bench_filter.json]

For N = 1, 64, 1024, 4096 worlds, n = 4 and 7 controls and c = 1, 4, 8 rows (random feasible rows
through a point inside a per-world box, u_nom pushed outside, float64), it times one batch per
method (median of repeats, after one warm-up call that also builds ProxSuite's BatchQP) and reports
µs per QP and the max |u − u_ref| against the exact reference: a direct ``daqp.solve`` loop on the
raw problem (dual active set, exact to rounding). The qpsolvers loops are timed on the first
``--sample`` problems only when N is larger and scaled to N (marked "sampled k/N"); their error is
measured on those problems. Prints a table and writes JSON atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import daqp
import numpy as np
import qpsolvers
import torch

from bundlewarp.filter import SafetyFilter

WORLDS = (1, 64, 1024, 4096)
CONTROLS = (4, 7)
ROWS = (1, 4, 8)


def problems(N, n, c, seed):
    """Feasible batch: rows through a point inside a random box, u_nom outside. float64 tensors."""
    g = torch.Generator().manual_seed(seed)
    lo = -0.5 - 1.5 * torch.rand(N, n, generator=g, dtype=torch.float64)
    hi = 0.5 + 1.5 * torch.rand(N, n, generator=g, dtype=torch.float64)
    inside = lo + (hi - lo) * (0.1 + 0.8 * torch.rand(N, n, generator=g, dtype=torch.float64))
    A = torch.randn(N, c, n, generator=g, dtype=torch.float64)
    l = torch.einsum("icn,in->ic", A, inside) - 0.5 * torch.rand(N, c, generator=g, dtype=torch.float64)
    u_nom = inside + 3.0 * torch.randn(N, n, generator=g, dtype=torch.float64)
    return u_nom, A, l, lo, hi


def daqp_loop(u_nom, A, l, lo, hi, count):
    """Direct daqp.solve per problem on the raw data (the exact reference)."""
    n, c = u_nom.shape[1], A.shape[1]
    eye = np.eye(n)
    upper_rows = np.full(c, np.inf)
    out = np.empty((count, n))
    for i in range(count):
        out[i] = daqp.solve(eye, -u_nom[i], A[i], np.r_[hi[i], upper_rows], np.r_[lo[i], l[i]], primal_tol=1e-12)[0]
    return out


def qpsolvers_loop(solver):
    def run(u_nom, A, l, lo, hi, count):
        n = u_nom.shape[1]
        eye = np.eye(n)
        out = np.empty((count, n))
        for i in range(count):
            x = qpsolvers.solve_qp(eye, -u_nom[i], -A[i], -l[i], lb=lo[i], ub=hi[i], solver=solver)
            out[i] = np.nan if x is None else x
        return out
    return run


def timed(fn, repeats):
    fn()  # warm-up (and ProxSuite's one-time BatchQP set-up)
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def bench_case(N, n, c, repeats, sample, proxsuite_threads):
    tensors = problems(N, n, c, seed=1000 * n + 10 * c + N)
    arrays = [t.numpy() for t in tensors]
    u_ref = daqp_loop(*arrays, N)
    rows = []

    def record(method, seconds, u, count, info=None):
        err = float(np.abs(np.asarray(u) - u_ref[:count]).max())
        row = {
            "N": N, "n": n, "c": c, "method": method, "batch_ms": 1e3 * seconds * N / count,
            "us_per_qp": 1e6 * seconds / count, "max_err": err,
            "sampled": count if count < N else None,
        }
        if info is not None:
            row["status_counts"] = torch.bincount(info.status.long(), minlength=3).tolist()
            row["exact_fallbacks"] = int(info.exact_fallback.sum())
        rows.append(row)

    backends = ["auto", "proxsuite", "daqp"] + (["closed_form"] if c == 1 else [])
    for backend in backends:
        filt = SafetyFilter(backend, num_threads=proxsuite_threads if N >= 64 else 1)
        seconds, (u, info) = timed(lambda: filt.solve(*tensors), repeats)
        record(f"ours:{backend}", seconds, u.numpy(), N, info)
    seconds, u = timed(lambda: daqp_loop(*arrays, N), repeats)
    record("daqp.solve loop (reference)", seconds, u, N)
    count = min(N, sample)
    for solver in [s for s in ("daqp", "proxqp", "piqp") if s in qpsolvers.available_solvers]:
        seconds, u = timed(lambda: qpsolvers_loop(solver)(*arrays, count), repeats)
        record(f"qpsolvers:{solver} loop", seconds, u, count)
    return rows


def table(rows):
    head = f"{'N':>5} {'n':>2} {'c':>2}  {'method':<28} {'batch ms':>10} {'us/QP':>9} {'max err':>9}  note"
    lines = [head, "-" * len(head)]
    for r in rows:
        note = []
        if r["sampled"]:
            note.append(f"sampled {r['sampled']}/{r['N']}, scaled")
        if "status_counts" in r:
            note.append(f"status {r['status_counts']}")
            if r["exact_fallbacks"]:
                note.append(f"{r['exact_fallbacks']} DAQP fallbacks")
        lines.append(
            f"{r['N']:>5} {r['n']:>2} {r['c']:>2}  {r['method']:<28} {r['batch_ms']:>10.3f} "
            f"{r['us_per_qp']:>9.2f} {r['max_err']:>9.1e}  {'; '.join(note)}"
        )
    return "\n".join(lines)


def write_atomic(path: Path, payload: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=1)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="N up to 1024, one repeat, sample 64 (smoke run)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "bench_filter.json")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per method (default 3, quick 1)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch intra-op threads (default 1: on a shared 2-core machine 2 threads stalled "
                         "the closed form 10-20x whenever another process held a core)")
    ap.add_argument("--proxsuite-threads", type=int, default=None,
                    help="ProxSuite threads at N >= 64 (default: every available core; the filter's own default "
                         "caps them at torch's thread count, which this benchmark sets to --torch-threads)")
    ap.add_argument("--sample", type=int, default=None, help="qpsolvers loops: problems timed when N is larger (default 256, quick 64)")
    args = ap.parse_args(argv)
    worlds = WORLDS[:3] if args.quick else WORLDS
    repeats = args.repeats or (1 if args.quick else 3)
    sample = args.sample or (64 if args.quick else 256)
    if repeats < 1 or sample < 1 or args.torch_threads < 1:
        raise ValueError("--repeats, --sample and --torch-threads must be >= 1")
    torch.set_num_threads(args.torch_threads)
    proxsuite_threads = args.proxsuite_threads or len(os.sched_getaffinity(0))
    if proxsuite_threads < 1:
        raise ValueError("--proxsuite-threads must be >= 1")
    rows = []
    for N in worlds:
        for n in CONTROLS:
            for c in ROWS:
                rows += bench_case(N, n, c, repeats, sample, proxsuite_threads)
                print(f"done N={N} n={n} c={c}", flush=True)
    print(table(rows))
    missing = [s for s in ("piqp",) if s not in qpsolvers.available_solvers]
    notes = [
        "reference: direct daqp.solve loop on the raw problem (its own error is 0 by definition)",
        f"qpsolvers loops timed on the first {sample} problems when N > {sample}, scaled to N",
        "qpsolvers solvers run with their default settings",
        f"ours:proxsuite threads: 1 below N = 64, else {proxsuite_threads} (machine shared, noisy)",
        f"torch intra-op threads: {args.torch_threads}",
    ] + [f"qpsolvers solver {s!r} not installed: skipped" for s in missing]
    print("\n".join(f"note: {x}" for x in notes))
    payload = {
        "benchmark": "bench_filter",
        "quick": args.quick,
        "repeats": repeats,
        "torch_threads": args.torch_threads,
        "proxsuite_threads": proxsuite_threads,
        "sample": sample,
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cores": len(os.sched_getaffinity(0))},
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "qpsolvers": qpsolvers.__version__,
                     "solvers": list(qpsolvers.available_solvers)},
        "notes": notes,
        "rows": rows,
    }
    write_atomic(args.out, payload)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
