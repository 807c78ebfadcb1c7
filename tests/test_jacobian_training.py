"""Jacobian-aware training on a known linear plant: the tape's sensitivities are the plant's exact
discrete ones, the Jacobian term recovers B (and A), and it corrects a derivative fit that the
data alone leave biased."""

import pytest
import torch

from bundlewarp.dynamics import LinearPrior, NeuralODE
from bundlewarp.training.data import finite_difference_dataset
from bundlewarp.training.fit import FitConfig, fit_objective
from bundlewarp.training.jacobian import (TapeJacobians, central_jacobians, input_matrix_error, jacobian_loss,
                                          model_jacobians, tape_jacobians, train_jacobian)

A_TRUE = torch.tensor([[0.0, 1.0], [-4.0, -0.6]], dtype=torch.float64)
B_TRUE = torch.tensor([[0.0], [2.5]], dtype=torch.float64)
DT = 0.02


def _zoh():
    M = torch.zeros(3, 3, dtype=torch.float64)
    M[:2, :2], M[:2, 2:] = A_TRUE * DT, B_TRUE * DT
    E = torch.linalg.matrix_exp(M)
    return E[:2, :2], E[:2, 2:]


def plant_step(x, u):
    """The 'simulator': an exact zero-order-hold step of ż = A z + B u, differentiable by autograd."""
    Ad, Bd = _zoh()
    return x @ Ad.T + u @ Bd.T


def _data(T=150, N=8, radius=5e-3, feedback=3.0, seed=0):
    """Trajectories under strong state feedback u = −k·v + small noise (u nearly a function of the
    state, so a derivative fit cannot tell the input gain from the damping) and noisy readings."""
    g = torch.Generator().manual_seed(seed)
    x, xs, us = torch.randn(N, 2, generator=g, dtype=torch.float64), [], []
    for _ in range(T):
        u = -feedback * x[:, 1:2] + 0.05 * torch.randn(N, 1, generator=g, dtype=torch.float64)
        xs.append(x)
        us.append(u)
        x = plant_step(x, u)
    xs.append(x)
    xs, us = torch.stack(xs), torch.stack(us)
    zm = xs + radius * (2 * torch.rand(xs.shape, generator=g, dtype=torch.float64) - 1)
    return zm, torch.full_like(zm, radius), us, xs


def _tape(xs, us, every=5):
    parts = []
    for t in range(0, us.shape[0], every):
        z, Ju, Jz = tape_jacobians(plant_step, lambda x: x, xs[t], us[t], steps=1, state_jacobian=True)
        parts.append(TapeJacobians(z, us[t], Ju, Jz, 1, DT))
    return TapeJacobians.concat(parts)


def test_tape_jacobians_are_the_plants_discrete_matrices():
    _, _, us, xs = _data(T=5, N=3)
    z, Ju, Jz = tape_jacobians(plant_step, lambda x: x, xs[2], us[2], steps=2, state_jacobian=True)
    Ad, Bd = _zoh()
    assert torch.allclose(Ju, (Ad @ Bd + Bd).expand(3, 2, 1), atol=1e-14)      # u held over 2 steps
    assert torch.allclose(Jz, (Ad @ Ad).expand(3, 2, 2), atol=1e-14)
    with pytest.raises(ValueError, match="state_jacobian"):
        tape_jacobians(plant_step, lambda x: x[:, :1], xs[2], us[2], state_jacobian=True)


def test_model_jacobians_match_autograd_of_one_rk4_step():
    torch.manual_seed(0)
    model = NeuralODE(2, 1, hidden=(8,), control_affine=True).double()
    z, u = torch.randn(4, 2, dtype=torch.float64), torch.randn(4, 1, dtype=torch.float64)
    Ju, Jz = model_jacobians(model, z, u, DT, steps=1, state_jacobian=True)
    for b in range(4):
        ref_u = torch.autograd.functional.jacobian(lambda uu: model.step(z[b:b + 1], uu[None], DT)[0], u[b])
        ref_z = torch.autograd.functional.jacobian(lambda zz: model.step(zz[None], u[b:b + 1], DT)[0], z[b])
        assert torch.allclose(Ju[b], ref_u, atol=1e-12) and torch.allclose(Jz[b], ref_z, atol=1e-12)


def test_the_jacobian_term_recovers_the_input_matrix_exactly():
    _, _, us, xs = _data()
    tape = _tape(xs, us)
    model = LinearPrior(2, 1).double()
    w, s = torch.ones(2, dtype=torch.float64), torch.ones(1, dtype=torch.float64)
    fit_objective(model, lambda m, idx, e: jacobian_loss(m, tape.subset(idx), w, s, torch.ones(2, dtype=torch.float64)),
                  len(tape), FitConfig(lr=0.05, max_epochs=300, patience=300, batch_size=64), seed=0)
    # RK4 on the exact A, B differs from the matrix exponential by O((A dt)^5) ~ 1e-7
    assert float((model.B.detach() - B_TRUE).norm() / B_TRUE.norm()) < 1e-4
    assert float((model.A.detach() - A_TRUE).norm() / A_TRUE.norm()) < 1e-4
    assert input_matrix_error(model, tape) < 1e-4


def test_the_jacobian_term_corrects_a_biased_derivative_fit():
    zm, zr, us, xs = _data()
    ds = finite_difference_dataset(zm, zr, us, DT, window=2)
    tape = _tape(xs, us)
    cfg = FitConfig(lr=0.03, max_epochs=150, patience=150, batch_size=256)
    errs = {}
    for lam in (0.0, 1.0):
        model = LinearPrior(2, 1).double()
        train_jacobian(model, ds, tape, cfg, jacobian_weight=lam, seed=0)
        errs[lam] = float((model.B.detach() - B_TRUE).norm() / B_TRUE.norm())
    # under the strong feedback the derivative fit alone misses B by more than 10 %; with the
    # tape's sensitivities it is within 1 %
    assert errs[0.0] > 0.10 and errs[1.0] < 0.01


def _quadratic_step(x, u):
    """A plant nonlinear in ``u`` (so a central difference has an O(h²) error only) that refuses a
    control outside ``[-1, 1]``: the probes must stay inside the bounds."""
    if bool((u.abs() > 1.0 + 1e-12).any()):
        raise AssertionError("a probe left the control bounds")
    return x + DT * torch.cat([u[:, :1] + 0.5 * u[:, 1:] ** 2, x[:, :1] * u[:, 1:]], 1)


def test_central_jacobians_match_the_exact_sensitivity_and_stay_inside_the_bounds():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(5, 2, generator=g, dtype=torch.float64)
    u = torch.tensor([[0.2, -0.4], [1.0, 1.0], [-1.0, 0.3], [0.0, -1.0], [0.99, 0.5]], dtype=torch.float64)
    lo, hi = -torch.ones(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64)
    z, Ju, uc = central_jacobians(_quadratic_step, lambda xx: xx, x, u, lo, hi, steps=2, eps=0.05)
    assert torch.equal(z, x)
    # the centre moved inside by the probe (0.05 of the half range) only where u was nearer a bound
    assert torch.allclose(uc, u.clamp(-0.95, 0.95))
    _, Ju_exact, _ = tape_jacobians(_quadratic_step, lambda xx: xx, x, uc, steps=2)
    # over two steps the plant is cubic in u (the x·u term): the difference error h²/6 · f''' is
    # ~5e-7 at h = 0.05, f''' = 3·DT²; the entries are ~1e-2
    assert torch.allclose(Ju, Ju_exact, atol=2e-6)
    assert not torch.allclose(Ju, Ju_exact, atol=1e-12)  # a difference, not the autograd answer
    with pytest.raises(ValueError, match="eps"):
        central_jacobians(_quadratic_step, lambda xx: xx, x, u, lo, hi, eps=0.0)
