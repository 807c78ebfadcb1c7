"""The multi-step rollout loss: windows from measured data, gradients through RK4 against finite
differences (float64), and a linear plant recovered by training on it."""

import pytest
import torch

from bundlewarp.dynamics import LinearPrior, NeuralODE
from bundlewarp.training.fit import FitConfig
from bundlewarp.training.rollout import (curriculum_steps, model_rollout, rollout_loss, rollout_windows,
                                         train_rollout)

A_TRUE = torch.tensor([[0.0, 1.0], [-4.0, -0.6]], dtype=torch.float64)
B_TRUE = torch.tensor([[0.0], [2.5]], dtype=torch.float64)
DT = 0.02


def _linear_data(T=200, N=8, radius=1e-3, seed=0):
    """A damped oscillator ż = A z + B u (exact zero-order-hold discretisation), random controls,
    measurements with uniform noise of half-width ``radius`` per component."""
    g = torch.Generator().manual_seed(seed)
    M = torch.zeros(3, 3, dtype=torch.float64)
    M[:2, :2], M[:2, 2:] = A_TRUE * DT, B_TRUE * DT
    E = torch.linalg.matrix_exp(M)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    u = torch.randn(T, N, 1, generator=g, dtype=torch.float64)
    z = [torch.randn(N, 2, generator=g, dtype=torch.float64)]
    for t in range(T):
        z.append(z[-1] @ Ad.T + u[t] @ Bd.T)
    z = torch.stack(z)
    noise = radius * (2 * torch.rand(z.shape, generator=g, dtype=torch.float64) - 1)
    return z + noise, torch.full_like(z, radius), u, z


def test_windows_hold_the_measured_segments_and_drop_non_finite():
    zm, zr, u, _ = _linear_data(T=20, N=3)
    zm[7, 1, 0] = float("nan")
    w = rollout_windows(zm, zr, u, steps=4, stride=2)
    starts = range(0, 20 - 4 + 1, 2)  # t ≤ T − steps
    assert len(w) == len(starts) * 3 - sum(1 for s in starts if s <= 7 <= s + 4)
    # the first window of world 0 starts at t = 0
    assert torch.equal(w.z0[0], zm[0, 0]) and torch.equal(w.z[:, 0], zm[1:5, 0]) and torch.equal(w.u[:, 0], u[0:4, 0])
    assert torch.allclose(w.sigma, torch.full_like(w.sigma, 1e-6 / 3))
    with pytest.raises(ValueError, match="steps"):
        rollout_windows(zm, zr, u, steps=21)


def test_curriculum_grows_from_one_to_the_longest_window():
    assert [curriculum_steps(e, 9, 4) for e in range(6)] == [1, 3, 5, 7, 9, 9]
    assert curriculum_steps(None, 9, 4) == 9 and curriculum_steps(0, 9, 0) == 9


def test_rollout_loss_gradient_matches_finite_differences_float64():
    zm, zr, u, _ = _linear_data(T=30, N=4)
    w = rollout_windows(zm, zr, u, steps=6, stride=5)
    torch.manual_seed(0)
    model = NeuralODE(2, 1, hidden=(8, 8), control_affine=True).double()
    params = [p for p in model.parameters()]
    loss = rollout_loss(model, w, DT)
    grads = torch.autograd.grad(loss, params)
    g = torch.Generator().manual_seed(1)
    dirs = [torch.randn(p.shape, generator=g, dtype=torch.float64) for p in params]
    analytic = sum((gr * d).sum() for gr, d in zip(grads, dirs))
    eps = 1e-6
    with torch.no_grad():
        for p, d in zip(params, dirs):
            p.add_(eps * d)
        up = rollout_loss(model, w, DT)
        for p, d in zip(params, dirs):
            p.sub_(2 * eps * d)
        down = rollout_loss(model, w, DT)
    numeric = (up - down) / (2 * eps)
    assert abs(float(analytic)) > 1e-3
    assert float(analytic) == pytest.approx(float(numeric), rel=1e-6)
    # and through the start state (the integrator's chain over all K steps)
    z0 = w.z0.clone().requires_grad_(True)
    pred = model_rollout(model, z0, w.u, DT)
    gz = torch.autograd.grad(pred[-1].sum(), z0)[0]
    dz = torch.zeros_like(z0)
    dz[0, 1] = eps
    with torch.no_grad():
        fd = (model_rollout(model, w.z0 + dz, w.u, DT)[-1].sum() - model_rollout(model, w.z0 - dz, w.u, DT)[-1].sum()) / (2 * eps)
    assert float(gz[0, 1]) == pytest.approx(float(fd), rel=1e-6)


def test_training_on_the_rollout_loss_recovers_a_linear_plant():
    zm, zr, u, _ = _linear_data(T=200, N=8, radius=2e-3)
    w = rollout_windows(zm, zr, u, steps=10, stride=3)
    model = LinearPrior(2, 1).double()
    res = train_rollout(model, w, DT, FitConfig(lr=5e-2, max_epochs=60, patience=60, batch_size=128),
                        ramp_epochs=10, seed=0)
    assert [h["steps"] for h in res.history[:3]] == [1, 1, 2]
    # noise ±2 mm on a 10-step window: A and B within 3 % (relative Frobenius error)
    assert float((model.B.detach() - B_TRUE).norm() / B_TRUE.norm()) < 0.03
    assert float((model.A.detach() - A_TRUE).norm() / A_TRUE.norm()) < 0.03
    # a model with the true A, B scores the measurement noise only: E[r²/σ] ≈ 1 per component per
    # step on targets, plus the start's noise carried along the window
    true = LinearPrior(2, 1, A=A_TRUE, B=B_TRUE, learnable=False).double()
    assert 1.0 < float(rollout_loss(true, w, DT)) < 10.0
