"""The differentiable safety filter: ``SafetyFilter.solve(..., differentiable=True)`` (exact
active-set gradient) beside ProxSuite's ``proxsuite.torch.qplayer.QPFunction`` on the same
problems (n = 7 controls, c = 4 rows + box, float64, one thread), per QP: forward, forward +
backward of a random linear loss, and how far QPLayer's solution and gradients are from ours on
the feasible worlds (ours match central differences to 1e-8: tests/test_filter_grad.py).

    python benchmarks/bench_filter_grad.py [--worlds 4096] [--repeats 3] [--out benchmarks/results/bench_filter_grad.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from bundlewarp.filter import SOLVED, SafetyFilter

N_CONTROLS, N_ROWS = 7, 4


def problems(N: int, seed: int = 0):
    """Feasible and infeasible worlds with active rows and box bounds (box [-1, 1]⁷)."""
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    u_nom = 2.0 * torch.randn(N, N_CONTROLS, generator=g, dtype=d)
    A = torch.randn(N, N_ROWS, N_CONTROLS, generator=g, dtype=d)
    l = torch.randn(N, N_ROWS, generator=g, dtype=d) + 0.5
    box = torch.ones(N_CONTROLS, dtype=d)
    return u_nom, A, l, -box, box


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="benchmarks/results/bench_filter_grad.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    N = args.worlds
    u_nom, A, l, lo, hi = problems(N)
    w = torch.randn(N, N_CONTROLS, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    filt = SafetyFilter()

    def ours(backward: bool):
        x = [t.clone().requires_grad_(backward) for t in (u_nom, A, l)]
        u, info = filt.solve(*x, lo, hi, differentiable=backward)
        grads = torch.autograd.grad((u * w).sum(), x) if backward else None
        return u, info, grads

    out = {"worlds": N, "n": N_CONTROLS, "c": N_ROWS}
    out["ours_forward_us"] = 1e6 * median_time(lambda: ours(False), args.repeats) / N
    out["ours_forward_backward_us"] = 1e6 * median_time(lambda: ours(True), args.repeats) / N
    u, info, g_ours = ours(True)
    feasible = info.status == SOLVED
    out["feasible_worlds"] = int(feasible.sum())
    out["exact_grad_worlds"] = int(info.exact_grad.sum())
    try:
        from proxsuite.torch.qplayer import QPFunction
    except ImportError:  # pragma: no cover - proxsuite without its torch layer
        QPFunction = None
    if QPFunction is not None:
        d = torch.float64
        eye = torch.eye(N_CONTROLS, dtype=d)
        none_eq = torch.zeros(N, 0, N_CONTROLS, dtype=d), torch.zeros(N, 0, dtype=d)

        def qplayer():
            x = [t.clone().requires_grad_(True) for t in (u_nom, A, l)]
            G = torch.cat([x[1], eye.expand(N, -1, -1)], 1)
            lower = torch.cat([x[2], lo.expand(N, -1)], 1)
            upper = torch.cat([torch.full((N, N_ROWS), 1e20, dtype=d), hi.expand(N, -1)], 1)
            z = QPFunction()(eye.expand(N, -1, -1), -x[0], *none_eq, G, lower, upper)[0]
            return z, torch.autograd.grad((z * w).sum(), x)

        out["qplayer_forward_backward_us"] = 1e6 * median_time(qplayer, max(1, args.repeats // 2)) / N
        z, g_qp = qplayer()
        f = feasible
        out["qplayer_solution_max_err_feasible"] = (z - u)[f].abs().max().item()
        out["qplayer_solution_worlds_off_1e-6_infeasible"] = int(((z - u)[~f].abs().amax(1) > 1e-6).sum())
        for name, a, b in zip(("u_nom", "A", "l"), g_ours, g_qp):
            e = (a - b)[f].abs().reshape(int(f.sum()), -1).amax(1)
            out[f"qplayer_grad_{name}_max_err_feasible"] = e.max().item()
            out[f"qplayer_grad_{name}_median_err_feasible"] = e.median().item()
    out.update(load_average=os.getloadavg(), torch=torch.__version__, python=platform.python_version(),
               time=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    for k, v in out.items():
        print(f"{k:45s} {v}")
    from bench_rows import write_json_atomic
    write_json_atomic(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
