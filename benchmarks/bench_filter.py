"""Safety-filter speed and accuracy: every backend beside DAQP, Clarabel and ProxSuite's bare BatchQP.

    python benchmarks/bench_filter.py [--quick] [--fuzz K] [--out benchmarks/results/bench_filter.json]

For N = 1, 64, 1024, 4096 worlds, n = 4 and 7 controls and c = 1, 4, 8 rows (random feasible rows
through a point inside a per-world box, u_nom pushed outside, float64) it times one
``SafetyFilter.solve`` per backend (the whole call: checks, copies, solve, certificate; median of
repeats after one warm-up call that also builds caches; at N = 1 the mean over many calls) and
reports µs per QP and the max |u − u_ref| against the exact reference, a direct ``daqp.solve`` loop
on the raw problem (dual active set, exact to rounding). Beside it on the same problems: that DAQP
loop's wall time and DAQP's own C solve time (its ``solve_time``), ProxSuite's bare ``BatchQP``
``solve_in_parallel`` (exact settings, set-up excluded) and a Clarabel loop (interior point,
tolerances 1e-12; timed on the first ``--sample`` problems, scaled to N), each timed over as many
calls as ours. Wall and thread CPU time
are both reported: on a shared machine the CPU time is what a call costs on a core of its own. ``--fuzz K`` also runs the
fuzz checks of tests/test_filter_fuzz.py on about K random adversarial QPs and prints the counts of
wrong optima, NaN and untruthful statuses. Prints a table and writes JSON atomically.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import clarabel
import daqp
import numpy as np
import proxsuite
import scipy.sparse as sp
import torch

from bundlewarp.filter import BACKENDS, SafetyFilter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import test_filter_fuzz as fuzz  # noqa: E402  (the fuzz generator and checks, shared with the tests)
from benchlib import row, timed, write_json  # noqa: E402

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
    """Direct daqp.solve per problem on the raw data (the exact reference). Returns (u, C solve s)."""
    n, c = u_nom.shape[1], A.shape[1]
    eye = np.eye(n)
    upper_rows = np.full(c, np.inf)
    out = np.empty((count, n))
    solve_time = 0.0
    for i in range(count):
        out[i], _, _, info = daqp.solve(eye, -u_nom[i], A[i], np.r_[hi[i], upper_rows], np.r_[lo[i], l[i]],
                                        primal_tol=1e-12)
        solve_time += info["solve_time"]
    return out, solve_time


def clarabel_loop(u_nom, A, l, lo, hi, count):
    """Clarabel per problem (tolerances 1e-12): min ‖u − u_nom‖², A u ≥ l, box."""
    n = u_nom.shape[1]
    P = sp.csc_matrix(2 * np.eye(n))
    G = [sp.csc_matrix(np.vstack([-A[i], np.eye(n), -np.eye(n)])) for i in range(count)]
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-12
    out = np.empty((count, n))
    for i in range(count):
        cone = [clarabel.NonnegativeConeT(G[i].shape[0])]
        sol = clarabel.DefaultSolver(P, -2 * u_nom[i], G[i], np.r_[-l[i], hi[i], -lo[i]], cone, s).solve()
        out[i] = sol.x if str(sol.status) == "Solved" else np.nan
    return out


class BareBatchQP:
    """ProxSuite BatchQP with the filter's exact settings (and iteration cap; cold start) on the raw
    problem, set up once; ``solve`` times ``solve_in_parallel`` alone (plus reading x)."""

    def __init__(self, u_nom, A, l, lo, hi, threads):
        N, n = u_nom.shape
        c = A.shape[1]
        self.batch = proxsuite.proxqp.dense.BatchQP(N)
        self.threads = threads
        C = np.concatenate([A, np.broadcast_to(np.eye(n), (N, n, n))], 1)
        lower, upper = np.concatenate([l, lo], 1), np.concatenate([np.full((N, c), np.inf), hi], 1)
        for i in range(N):
            qp = self.batch.init_qp_in_place(n, 0, c + n)
            s = qp.settings
            s.eps_abs, s.eps_rel, s.check_duality_gap = 1e-9, 0.0, True
            s.eps_duality_gap_abs, s.eps_duality_gap_rel, s.eps_primal_inf = 1e-8, 0.0, 1e-12
            # cold solves, capped as the filter: re-solving a solved batch from the default initial guess
            # ran for minutes (N = 4096, n = 4, c = 8)
            s.max_iter, s.initial_guess = 100, proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
            qp.init(np.eye(n), -u_nom[i], None, None, np.ascontiguousarray(C[i]), lower[i], upper[i])
        self.n = n

    def solve(self):
        proxsuite.proxqp.dense.solve_in_parallel(self.batch, self.threads)
        return np.stack([self.batch.get(i).results.x for i in range(self.batch.size())])


def bench_case(N, n, c, repeats, sample, proxsuite_threads, backends=None):
    """The rows of one problem size: each of our ``backends`` (default every one) and each reference."""
    tensors = problems(N, n, c, seed=1000 * n + 10 * c + N)
    arrays = [t.numpy() for t in tensors]
    u_ref, _ = daqp_loop(*arrays, N)
    rows = []

    def record(method, seconds, cpu_seconds, u, count, info=None, note=None):
        err = float(np.abs(np.asarray(u) - u_ref[:count]).max())
        row = {"N": N, "n": n, "c": c, "method": method, "batch_ms": 1e3 * seconds * N / count,
               "us_per_qp": 1e6 * seconds / count, "cpu_us_per_qp": 1e6 * cpu_seconds / count, "max_err": err,
               "sampled": count if count < N else None}
        if info is not None:
            row["status_counts"] = torch.bincount(info.status.long(), minlength=3).tolist()
            row["exact_fallbacks"] = int(info.exact_fallback.sum())
        if note:
            row["note"] = note
        rows.append(row)

    calls = 200 if N == 1 else 1
    for backend in [b for b in (backends or BACKENDS) if b != "closed_form" or c == 1]:
        filt = SafetyFilter(backend, num_threads=proxsuite_threads if N >= 64 else 1)
        seconds, cpu, (u, info) = timed(lambda: filt.solve(*tensors), repeats, calls)
        record(f"ours:{backend}", seconds, cpu, u.numpy(), N, info)
    # the references are timed over as many calls as ours: a single short call is rarely preempted on
    # a loaded machine, a run of 200 is, so unequal call counts skew the wall-time ratio
    seconds, cpu, (u, c_time) = timed(lambda: daqp_loop(*arrays, N), repeats, calls)
    record("daqp.solve loop (reference)", seconds, cpu, u, N)
    record("daqp C solve_time", c_time, c_time, u, N, note="DAQP's own solve_time, summed")
    bare = BareBatchQP(*arrays, proxsuite_threads if N >= 64 else 1)
    seconds, cpu, u = timed(bare.solve, repeats, calls)
    record("proxsuite bare BatchQP", seconds, cpu, u, N, note="solve_in_parallel only, exact settings")
    count = min(N, sample)
    seconds, cpu, u = timed(lambda: clarabel_loop(*arrays, count), repeats, calls)
    record("clarabel loop", seconds, cpu, u, count)
    return rows


def run_fuzz(total, backends, seed=0):
    """The fuzz checks on about ``total`` QPs; returns counts per problem kind and classes covered."""
    rng = np.random.default_rng(seed)
    counts = {k: 0 for k in ("qps", "nan", "outside_box", "untruthful", "failed", "wrong_optimum", "wrong_slack")}
    examples = []
    while counts["qps"] < total:
        N, n, c = int(rng.integers(1, 9)), int(rng.integers(1, 9)), int(rng.integers(0, 9))
        dtype = torch.float32 if rng.uniform() < 1 / 3 else torch.float64
        kinds = fuzz.kinds_for(rng.choice(fuzz.ROW_KINDS, size=c), dtype)
        batch = fuzz.fuzz_batch(rng, N, n, kinds, 10.0 ** rng.integers(-4, 5),
                                float(rng.choice([0.0, 0.3, 3.0, 100.0, 1e12])), float(rng.choice([0.0, 0.1, 1.0, 10.0])),
                                bool(rng.integers(2)))
        rho = float(rng.choice([1e6, 1.0, 1e3]))
        single_row = (np.isfinite(batch[2]).sum(1) <= 1).all()
        found = fuzz.check_batch(batch, [b for b in backends if b != "closed_form" or single_row], rho, dtype)
        for kind, backend, detail in found:
            counts[kind] += 1
            if len(examples) < 20:
                examples.append(f"{kind} {backend} {detail}")
        counts["qps"] += N
    return counts, examples


def table(rows):
    head = f"{'N':>5} {'n':>2} {'c':>2}  {'method':<28} {'batch ms':>10} {'us/QP':>9} {'cpu us/QP':>9} {'max err':>9}  note"
    lines = [head, "-" * len(head)]
    for r in rows:
        note = [r["note"]] if "note" in r else []
        if r["sampled"]:
            note.append(f"sampled {r['sampled']}/{r['N']}, scaled")
        if "status_counts" in r:
            note.append(f"status {r['status_counts']}")
            if r["exact_fallbacks"]:
                note.append(f"{r['exact_fallbacks']} DAQP fallbacks")
        lines.append(f"{r['N']:>5} {r['n']:>2} {r['c']:>2}  {r['method']:<28} {r['batch_ms']:>10.3f} "
                     f"{r['us_per_qp']:>9.2f} {r['cpu_us_per_qp']:>9.2f} {r['max_err']:>9.1e}  {'; '.join(note)}")
    return "\n".join(lines)


REFERENCES = {"daqp.solve loop (reference)": "DAQP loop (daqp.solve)", "daqp C solve_time": "DAQP own C solve time",
              "proxsuite bare BatchQP": "ProxSuite BatchQP (exact settings)", "clarabel loop": "Clarabel loop"}


def run(quick: bool = False) -> list[dict]:
    """``bundlewarp bench`` rows: the whole default ``SafetyFilter.solve`` call (backend ``auto``)
    beside each reference on the same problems, seconds per QP (wall; thread CPU time and the max
    error against DAQP in the extras). One torch and ProxSuite thread. Quick: N = 1, 256 at n = 7,
    c = 4, one repeat; else N = 1, 64, 4096 at (n, c) = (4, 1), (7, 4), (7, 8), five repeats."""
    torch.set_num_threads(1)
    worlds, shapes = ((1, 256), ((7, 4),)) if quick else ((1, 64, 4096), ((4, 1), (7, 4), (7, 8)))
    repeats, sample = (1, 16) if quick else (5, 64)
    rows = []
    for N in worlds:
        for n, c in shapes:
            detail = bench_case(N, n, c, repeats, sample, 1, backends=("auto",))
            ours = detail[0]
            for r in detail[1:]:
                rows.append(row("filter", f"N={N} n={n} c={c}+box", "SafetyFilter.solve (auto)", 1e-6 * ours["us_per_qp"],
                                "per QP", REFERENCES[r["method"]], 1e-6 * r["us_per_qp"], True,
                                ours_cpu_s=1e-6 * ours["cpu_us_per_qp"], reference_cpu_s=1e-6 * r["cpu_us_per_qp"],
                                ours_max_err=ours["max_err"], reference_max_err=r["max_err"],
                                reference_sampled=r["sampled"]))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="N up to 1024, one repeat, sample 16 (smoke run)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "bench_filter.json")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per method (default 5, quick 1)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch intra-op threads (default 1: on a shared 2-core machine 2 threads stalled "
                         "the closed form 10-20x whenever another process held a core)")
    ap.add_argument("--proxsuite-threads", type=int, default=1,
                    help="ProxSuite threads at N >= 64 (default 1: the one-thread comparison of issue #11)")
    ap.add_argument("--sample", type=int, default=None, help="Clarabel: problems timed when N is larger (default 64, quick 16)")
    ap.add_argument("--fuzz", type=int, default=0, help="also run the fuzz checks on about this many QPs (0: skip)")
    ap.add_argument("--fuzz-backends", default="auto", help="comma-separated backends the fuzz checks (default auto)")
    args = ap.parse_args(argv)
    worlds = WORLDS[:3] if args.quick else WORLDS
    repeats = args.repeats or (1 if args.quick else 5)
    sample = args.sample or (16 if args.quick else 64)
    fuzz_backends = args.fuzz_backends.split(",")
    if repeats < 1 or sample < 1 or args.torch_threads < 1 or args.proxsuite_threads < 1 or args.fuzz < 0:
        raise ValueError("--repeats, --sample, --torch-threads, --proxsuite-threads must be >= 1; --fuzz >= 0")
    if unknown := [b for b in fuzz_backends if b not in BACKENDS]:
        raise ValueError(f"--fuzz-backends: unknown {unknown}; accepted: {sorted(BACKENDS)}")
    torch.set_num_threads(args.torch_threads)
    rows = []
    for N in worlds:
        for n in CONTROLS:
            for c in ROWS:
                rows += bench_case(N, n, c, repeats, sample, args.proxsuite_threads)
                print(f"done N={N} n={n} c={c}", flush=True)
    print(table(rows))
    for r in rows:
        if r["method"] == "ours:auto" and r["n"] == 7 and r["c"] == 4 and r["N"] in (1, 4096):
            same = {x["method"]: x for x in rows if (x["N"], x["n"], x["c"]) == (r["N"], 7, 4)}
            loop, c_time = same["daqp.solve loop (reference)"], same["daqp C solve_time"]
            print(f"target N={r['N']} n=7 c=4 default: {r['us_per_qp']:.2f} us/QP wall ({r['cpu_us_per_qp']:.2f} CPU), "
                  f"{r['batch_ms'] * 1e3:.1f} us per call, max err {r['max_err']:.1e} | DAQP loop "
                  f"{loop['us_per_qp']:.2f} wall ({loop['cpu_us_per_qp']:.2f} CPU), DAQP's C solve {c_time['us_per_qp']:.2f}")
    notes = [
        "reference: direct daqp.solve loop on the raw problem (its own error is 0 by definition)",
        f"Clarabel timed on the first {sample} problems when N > {sample}, scaled to N",
        f"ProxSuite threads (ours and bare): 1 below N = 64, else {args.proxsuite_threads}",
        "ours:proxsuite warm-starts from its previous solution (here the same problem: a flattering case); "
        "the bare BatchQP row is a cold solve",
        f"torch intra-op threads: {args.torch_threads}; Warp CPU kernels run on one thread",
        "machine shared and noisy: compare rows of one run; cpu us/QP is the thread's CPU time (what the "
        "call costs when it has a core to itself)",
    ]
    payload = {
        "benchmark": "bench_filter", "quick": args.quick, "repeats": repeats, "torch_threads": args.torch_threads,
        "proxsuite_threads": args.proxsuite_threads, "sample": sample,
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cores": len(os.sched_getaffinity(0)), "load_avg": os.getloadavg()},
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "proxsuite": proxsuite.__version__,
                     "daqp": getattr(daqp, "__version__", "?"), "clarabel": clarabel.__version__},
        "notes": notes, "rows": rows,
    }
    if args.fuzz:
        t0 = time.perf_counter()
        counts, examples = run_fuzz(args.fuzz, fuzz_backends)
        payload["fuzz"] = {"backends": fuzz_backends, "counts": counts, "examples": examples,
                           "seconds": time.perf_counter() - t0}
        print(f"fuzz ({','.join(fuzz_backends)}): {counts}")
        for e in examples:
            print(f"  {e}")
    print("\n".join(f"note: {x}" for x in notes))
    write_json(args.out, payload)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
