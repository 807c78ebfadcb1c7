"""Gradients of the safety filter (``SafetyFilter.solve(..., differentiable=True)``) against central
finite differences of the filter itself, the one-row closed form, and the fail-safe paths."""

import pytest
import torch

from bundlewarp.filter import FAILED, SLACK, SOLVED, SafetyFilter
from bundlewarp.filter_grad import attach_gradient

F64 = torch.float64


def batch(N, n, c, seed, shift=0.5, dtype=F64):
    """Random worlds with a box [-1, 1]ⁿ (per-world boxes widened a little), nominals 2σ wide so
    that many coordinates sit on the box and many rows are active; ``shift`` > 3 makes most
    worlds infeasible."""
    g = torch.Generator().manual_seed(seed)
    u_nom = 2.0 * torch.randn(N, n, generator=g, dtype=F64)
    A = torch.randn(N, c, n, generator=g, dtype=F64)
    l = torch.randn(N, c, generator=g, dtype=F64) + shift
    lo = -1.0 - 0.2 * torch.rand(N, n, generator=g, dtype=F64)
    hi = 1.0 + 0.2 * torch.rand(N, n, generator=g, dtype=F64)
    scale = 0.5 + torch.rand(n, generator=g, dtype=F64)
    return [t.to(dtype) for t in (u_nom, A, l, lo, hi, scale)]


NAMES = ("u_nom", "A", "l", "u_min", "u_max", "scale")


def fd_check(filt, inputs, h=1e-6, seed=0):
    """Per world, the directional derivative of w·u along a random direction of each input: the
    autograd value against the central difference of two filter solves. Returns {name: (autograd
    [N], fd [N])}, the filter's status and exact_grad."""
    g = torch.Generator().manual_seed(seed)
    x = [t.clone().requires_grad_(True) for t in inputs]
    u, info = filt.solve(*x[:5], scale=x[5], differentiable=True)
    N = u.shape[0]
    w = torch.randn(u.shape, generator=g, dtype=u.dtype)
    grads = torch.autograd.grad((u * w).sum(), x)
    out = {}
    for k, name in enumerate(NAMES):
        v = torch.randn(x[k].shape, generator=g, dtype=u.dtype)
        args = [t.detach().clone() for t in inputs]
        args[k] = inputs[k] + h * v
        up, _ = filt.solve(*args[:5], scale=args[5])
        args[k] = inputs[k] - h * v
        um, _ = filt.solve(*args[:5], scale=args[5])
        fd = ((up - um) * w).sum(-1) / (2 * h)
        if x[k].shape[0] == N:
            an = (grads[k] * v).reshape(N, -1).sum(-1)
        else:  # a shared input: its direction moves every world, so compare the batch totals
            an, fd = (grads[k] * v).sum()[None], fd.sum()[None]
        out[name] = (an, fd)
    return out, info


@pytest.mark.parametrize("backend,c", [("auto", 4), ("qp_kernel", 3), ("proxsuite", 3), ("daqp", 2),
                                       ("closed_form", 1)])
def test_gradients_match_central_differences_on_feasible_worlds(backend, c):
    n, N = 4, 48
    inputs = batch(N, n, c, seed=c, shift=-0.3 if backend == "closed_form" else 0.3)
    filt = SafetyFilter(backend=backend)
    res, info = fd_check(filt, inputs)
    feasible = info.status == SOLVED
    assert feasible.sum() >= N // 2 and bool(info.exact_grad[feasible].all())
    # the cases the test is about: active and inactive rows, coordinates on the box and free
    u, _ = filt.solve(*inputs[:5], scale=inputs[5])
    gap = (inputs[1] * u[:, None]).sum(-1) - inputs[2]
    active = (gap.abs() < 1e-9)[feasible]
    on_box = ((u - inputs[3]).abs() < 1e-12) | ((u - inputs[4]).abs() < 1e-12)
    assert active.any(1).sum() >= 5 and (~active).any(1).sum() >= 5
    assert on_box[feasible].any(1).sum() >= 5 and (~on_box[feasible]).any(1).sum() >= 5
    for name, (an, fd) in res.items():
        sel = feasible if an.shape[0] == N else slice(None)
        err = (an - fd)[sel].abs()
        assert err.max() <= 1e-6 * (1.0 + an[sel].abs().max()), (name, err.max().item())


@pytest.mark.parametrize("backend", ["qp_kernel", "daqp"])
def test_gradients_match_central_differences_on_slack_worlds(backend):
    """Infeasible worlds: the gradient of the documented slack optimum (ρ = 10, so that u_nom
    still matters) on its violated rows and box."""
    n, c, N = 4, 3, 48
    inputs = batch(N, n, c, seed=7, shift=3.5)
    filt = SafetyFilter(backend=backend, slack_penalty=10.0)
    res, info = fd_check(filt, inputs)
    soft = info.status == SLACK
    assert soft.sum() >= N // 2 and bool(info.exact_grad[info.status != FAILED].all())
    for name, (an, fd) in res.items():
        sel = soft if an.shape[0] == N else slice(None)
        err = (an - fd)[sel].abs()
        assert err.max() <= 1e-6 * (1.0 + an[sel].abs().max()), (name, err.max().item())
    assert res["u_nom"][0][soft].abs().max() > 1e-2  # u_nom moves the slack optimum


def test_one_active_row_without_box_is_the_projection_jacobian():
    """One active row, box far away: u = u_nom + (l − a·u_nom)/‖a‖² a, so ∂u/∂u_nom = I − a aᵀ/‖a‖²
    and ∂u/∂l = a/‖a‖² (closed form)."""
    g = torch.Generator().manual_seed(3)
    n = 5
    a = torch.randn(1, 1, n, generator=g, dtype=F64)
    u_nom = torch.randn(1, n, generator=g, dtype=F64).requires_grad_(True)
    l = ((a[:, 0] * u_nom).sum(-1, keepdim=True) + 0.7).detach().requires_grad_(True)
    box = torch.full((n,), 100.0, dtype=F64)
    u, info = SafetyFilter().solve(u_nom, a, l, -box, box, differentiable=True)
    jac = torch.stack([torch.autograd.grad(u[0, k], u_nom, retain_graph=True)[0][0] for k in range(n)])
    av = a[0, 0]
    want = torch.eye(n, dtype=F64) - torch.outer(av, av) / (av @ av)
    assert torch.allclose(jac, want, atol=1e-12)
    dl = torch.stack([torch.autograd.grad(u[0, k], l, retain_graph=True)[0][0, 0] for k in range(n)])
    assert torch.allclose(dl, av / (av @ av), atol=1e-12)


def test_values_are_the_solvers_and_default_outputs_are_detached():
    inputs = batch(32, 4, 3, seed=11)
    filt = SafetyFilter()
    u0, info0 = filt.solve(*inputs[:5], scale=inputs[5])
    assert not u0.requires_grad and info0.exact_grad is None
    x = [t.clone().requires_grad_(True) for t in inputs]
    u1, info1 = filt.solve(*x[:5], scale=x[5], differentiable=True)
    assert u1.requires_grad and torch.equal(u1.detach(), u0)
    assert torch.equal(info1.status, info0.status)
    with pytest.raises(ValueError, match="differentiable"):
        filt.solve(*inputs[:5], differentiable=1)


def test_float32_gradients_agree_with_float64():
    inputs = batch(32, 4, 3, seed=5)
    filt = SafetyFilter()
    grads = []
    for dtype in (F64, torch.float32):
        x = [t.to(dtype).requires_grad_(True) for t in inputs]
        u, info = filt.solve(*x[:5], scale=x[5], differentiable=True)
        assert u.dtype == dtype and bool(info.exact_grad.all())
        grads.append(torch.autograd.grad(u.sum(), x[:3]))
    for g64, g32 in zip(*grads):
        assert torch.allclose(g32.double(), g64, atol=1e-3 * (1 + g64.abs().max()))


def test_failed_or_unreproduced_worlds_get_no_gradient():
    """attach_gradient gives a zero gradient and exact False to a FAILED world and to a world
    whose active-set formula does not reproduce the given u (here: a u moved off the optimum)."""
    inputs = batch(8, 3, 2, seed=2)
    u, info = SafetyFilter().solve(*inputs[:5], scale=inputs[5])
    status = info.status.clone()
    status[0] = FAILED
    u = u.clone()
    u[1] += 0.1 * (inputs[4][1] - u[1]).sign() * (u[1] - inputs[3][1]).clamp_max(0.1)  # inside the box, off the optimum
    x = [t.clone().requires_grad_(True) for t in inputs]
    out, exact = attach_gradient(u, status, x[0], x[1], x[2], x[3], x[4], x[5], 1e6, SOLVED, SLACK)
    assert torch.equal(out.detach(), u)
    assert not exact[0] and not exact[1] and bool(exact[2:].all())
    g = torch.autograd.grad(out.sum(), x[0])[0]
    assert torch.equal(g[:2], torch.zeros_like(g[:2])) and g[2:].abs().sum() > 0


def test_gradcheck_through_the_filter():
    """torch.autograd.gradcheck (its own central differences) on a small feasible batch."""
    inputs = batch(6, 3, 2, seed=13)
    filt = SafetyFilter()
    lo, hi, s = inputs[3], inputs[4], inputs[5]

    def f(u_nom, A, l):
        return filt.solve(u_nom, A, l, lo, hi, scale=s, differentiable=True)[0]

    x = tuple(t.clone().requires_grad_(True) for t in inputs[:3])
    assert torch.autograd.gradcheck(f, x, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_fuzz_classes_give_finite_gradients_and_exact_float64_worlds():
    """The adversarial classes of tests/test_filter_fuzz.py (zero, duplicate, opposite, nearly
    parallel, tiny, huge, overflowing and underflowing rows, far nominals, degenerate boxes,
    infeasible shifts): values unchanged, every gradient finite, and in float64 every world that is
    not FAILED carries the exact active-set gradient. (float32: a few degenerate worlds, e.g.
    opposite rows pinching the box, do not reproduce after the rounding and are flagged instead.)"""
    import numpy as np
    import test_filter_fuzz as fz

    rng = np.random.default_rng(0)
    missed64 = 0
    for _ in range(120):
        N, n, c = int(rng.integers(1, 5)), int(rng.integers(1, 9)), int(rng.integers(0, 9))
        dtype = (F64, F64, torch.float32)[int(rng.integers(0, 3))]
        kinds = fz.kinds_for(list(rng.choice(fz.ROW_KINDS, size=c)), dtype)
        batch = fz.fuzz_batch(rng, N, n, kinds, 10.0 ** int(rng.integers(-4, 5)),
                              (0.0, 0.3, 3.0, 100.0, 1e12)[int(rng.integers(0, 5))],
                              (0.0, 0.1, 1.0, 10.0)[int(rng.integers(0, 4))], bool(rng.integers(0, 2)))
        t = [torch.tensor(x, dtype=dtype) for x in batch]
        filt = SafetyFilter(slack_penalty=(1e6, 1.0, 1e3)[int(rng.integers(0, 3))])
        u0, _ = filt.solve(*t)
        x = [v.clone().requires_grad_(True) for v in t[:3]]
        u, info = filt.solve(*x, t[3], t[4], differentiable=True)
        assert torch.equal(u.detach(), u0)
        for g in torch.autograd.grad(u.sum(), x, allow_unused=True):
            assert g is None or bool(torch.isfinite(g).all())
        if dtype == F64:
            missed64 += int((~info.exact_grad & (info.status != FAILED)).sum())
    assert missed64 == 0
