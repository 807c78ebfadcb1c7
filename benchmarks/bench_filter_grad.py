"""The differentiable safety filter: ``SafetyFilter.solve(..., differentiable=True)`` (exact
active-set gradient) beside ProxSuite's ``proxsuite.torch.qplayer.QPFunction`` on the same
problems (n = 7 controls, c = 4 rows + box, float64, one thread), per QP: forward, forward +
backward of a random linear loss, and how far QPLayer's solution and gradients are from ours on
the feasible worlds (ours match central differences to 1e-8: tests/test_filter_grad.py).

    python benchmarks/bench_filter_grad.py [--quick] [--out benchmarks/results/bench_filter_grad.json]
"""

from __future__ import annotations


import torch

from benchlib import row, script_main, timed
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


def measure(N: int, repeats: int) -> dict:
    """Per-QP times (µs) of ours and of QPLayer at ``N`` worlds and how far QPLayer is from ours."""
    torch.set_num_threads(1)
    u_nom, A, l, lo, hi = problems(N)
    w = torch.randn(N, N_CONTROLS, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    filt = SafetyFilter()

    def ours(backward: bool):
        x = [t.clone().requires_grad_(backward) for t in (u_nom, A, l)]
        u, info = filt.solve(*x, lo, hi, differentiable=backward)
        grads = torch.autograd.grad((u * w).sum(), x) if backward else None
        return u, info, grads

    out = {"worlds": N, "n": N_CONTROLS, "c": N_ROWS}
    out["ours_forward_us"] = 1e6 * timed(lambda: ours(False), repeats)[0] / N
    out["ours_forward_backward_us"] = 1e6 * timed(lambda: ours(True), repeats)[0] / N
    u, info, g_ours = ours(True)
    feasible = info.status == SOLVED
    out["feasible_worlds"] = int(feasible.sum())
    out["exact_grad_worlds"] = int(info.exact_grad.sum())
    try:
        from proxsuite.torch.qplayer import QPFunction
    except ImportError:  # pragma: no cover - proxsuite without its torch layer
        return out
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

    out["qplayer_forward_backward_us"] = 1e6 * timed(qplayer, max(1, repeats // 2))[0] / N
    z, g_qp = qplayer()
    f = feasible
    out["qplayer_solution_max_err_feasible"] = (z - u)[f].abs().max().item()
    out["qplayer_solution_worlds_off_1e-6_infeasible"] = int(((z - u)[~f].abs().amax(1) > 1e-6).sum())
    for name, a, b in zip(("u_nom", "A", "l"), g_ours, g_qp):
        e = (a - b)[f].abs().reshape(int(f.sum()), -1).amax(1)
        out[f"qplayer_grad_{name}_max_err_feasible"] = e.max().item()
        out[f"qplayer_grad_{name}_median_err_feasible"] = e.median().item()
    return out


def run(quick: bool = False) -> list[dict]:
    """``bundlewarp bench`` row: our differentiable solve, forward + backward, beside QPLayer's, s
    per QP (quick: N = 256, one repeat; else N = 4096, three repeats). Without ``proxsuite.torch``
    the reference is missing (``reference_s`` None)."""
    N, repeats = (256, 1) if quick else (4096, 3)
    m = measure(N, repeats)
    ref = m.get("qplayer_forward_backward_us")
    extra = {k: v for k, v in m.items() if k not in ("ours_forward_backward_us", "qplayer_forward_backward_us")}
    return [row("filter_grad", f"N={N} n={N_CONTROLS} c={N_ROWS}+box", "SafetyFilter.solve(differentiable) fwd+bwd",
                1e-6 * m["ours_forward_backward_us"], "per QP", "proxsuite.torch QPLayer fwd+bwd",
                None if ref is None else 1e-6 * ref, ref is not None, **extra)]


if __name__ == "__main__":
    raise SystemExit(script_main("bench_filter_grad", run, __doc__, "N = 256, one repeat (a smoke run)"))
