import math

import pytest
import torch
from torch import nn

from bundlewarp.dynamics import INTEGRATORS, LinearPrior, NeuralODE

# damped oscillator with two inputs: ẋ = A x + B u
A = torch.tensor([[0.0, 1.0], [-4.0, -0.5]], dtype=torch.float64)
B = torch.tensor([[0.0, 0.3], [2.0, -1.0]], dtype=torch.float64)


def _linear_model(dtype=torch.float64) -> NeuralODE:
    """A NeuralODE that is exactly ẋ = A x + B u: fixed linear prior, zero neural residual."""
    model = NeuralODE(2, 2, prior=LinearPrior(2, 2, A, B, learnable=False)).to(dtype)
    last = model.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
    return model


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_default_architecture_is_the_papers():
    model = NeuralODE(6, 3)
    kinds = [type(m) for m in model.net]
    assert kinds == [nn.Linear, nn.LayerNorm, nn.ReLU] * 3 + [nn.Linear]
    assert [m.out_features for m in model.net if isinstance(m, nn.Linear)] == [128, 64, 32, 6]
    assert model.net[0].in_features == 9
    for name in ("in_mean", "in_std", "out_mean", "out_std"):
        assert name in model.state_dict()


def test_shapes():
    torch.manual_seed(0)
    model = NeuralODE(4, 2, hidden=(16, 8))
    x, u = torch.randn(5, 4), torch.randn(5, 2)
    assert model(x, u).shape == (5, 4)
    assert model.step(x, u, 0.01).shape == (5, 4)
    assert model.step(x, u, 0.01, method="euler").shape == (5, 4)
    xs = model.rollout(x, torch.randn(7, 5, 2), 0.01)
    assert xs.shape == (8, 5, 4) and torch.equal(xs[0], x)
    assert model.control_jacobian(x, u).shape == (5, 4, 2)
    assert model.state_jacobian(x, u).shape == (5, 4, 4)
    assert set(INTEGRATORS) == {"euler", "rk4"}


def _exact_zoh(x0, u, dt, steps):
    """x(k dt) for ẋ = A x + B u with u held, by the matrix exponential of [[A, B], [0, 0]]."""
    M = torch.zeros(4, 4, dtype=torch.float64)
    M[:2, :2], M[:2, 2:] = A, B
    E = torch.linalg.matrix_exp(M * dt)
    out = [x0]
    for _ in range(steps):
        out.append(out[-1] @ E[:2, :2].T + u @ E[:2, 2:].T)
    return torch.stack(out)


def test_integrators_against_matrix_exponential():
    model = _linear_model()
    x0 = torch.randn(3, 2, generator=_gen(1), dtype=torch.float64)
    u = torch.randn(3, 2, generator=_gen(2), dtype=torch.float64)
    T_end = 1.0
    errs = {}
    for method in ("euler", "rk4"):
        for steps in (20, 40):
            dt = T_end / steps
            with torch.no_grad():
                xs = model.rollout(x0, u.expand(steps, 3, 2), dt, method=method)
            errs[method, steps] = float((xs[-1] - _exact_zoh(x0, u, dt, steps)[-1]).abs().max())
    assert errs["rk4", 40] < 1e-6
    assert errs["euler", 40] < 0.2
    # convergence orders: halving dt divides the error by ~2 (Euler) and ~16 (RK4)
    assert 1.7 < errs["euler", 20] / errs["euler", 40] < 2.3
    assert 13.0 < errs["rk4", 20] / errs["rk4", 40] < 19.0


def test_rk4_step_is_the_fourth_order_taylor_polynomial():
    model = _linear_model()
    x = torch.randn(4, 2, generator=_gen(3), dtype=torch.float64)
    u = torch.randn(4, 2, generator=_gen(4), dtype=torch.float64)
    h = 0.1
    I = torch.eye(2, dtype=torch.float64)
    Phi = sum(torch.linalg.matrix_power(h * A, k) / math.factorial(k) for k in range(5))
    Gam = sum(h ** k * torch.linalg.matrix_power(A, k - 1) / math.factorial(k) for k in range(1, 5)) @ B
    assert torch.allclose(model.step(x, u, h, "rk4"), x @ Phi.T + u @ Gam.T, atol=1e-13)
    assert torch.allclose(model.step(x, u, h, "euler"), x @ (I + h * A).T + h * u @ B.T, atol=1e-14)


def _nonlinear_model():
    torch.manual_seed(0)
    model = NeuralODE(3, 2, hidden=(32, 16)).double()
    x = torch.randn(64, 3, generator=_gen(5), dtype=torch.float64)
    u = torch.randn(64, 2, generator=_gen(6), dtype=torch.float64)
    model.fit_normalisation(x, u, torch.randn(64, 3, generator=_gen(7), dtype=torch.float64))
    return model


def test_control_and_state_jacobians_match_finite_differences():
    model = _nonlinear_model()
    x = torch.randn(6, 3, generator=_gen(8), dtype=torch.float64)
    u = torch.randn(6, 2, generator=_gen(9), dtype=torch.float64)
    J = model.control_jacobian(x, u)
    Jx = model.state_jacobian(x, u)
    assert not J.requires_grad
    eps = 1e-6
    with torch.no_grad():
        fd = torch.stack([(model(x, u + eps * e) - model(x, u - eps * e)) / (2 * eps)
                          for e in torch.eye(2, dtype=torch.float64)], dim=2)
        fdx = torch.stack([(model(x + eps * e, u) - model(x - eps * e, u)) / (2 * eps)
                           for e in torch.eye(3, dtype=torch.float64)], dim=2)
    assert J.abs().max() > 1e-3
    assert torch.allclose(J, fd, atol=1e-7)
    assert torch.allclose(Jx, fdx, atol=1e-7)


def test_control_jacobian_with_graph_is_differentiable():
    model = _nonlinear_model()
    x = torch.randn(6, 3, generator=_gen(8), dtype=torch.float64, requires_grad=True)
    u = torch.randn(6, 2, generator=_gen(9), dtype=torch.float64)
    J = model.control_jacobian(x, u, create_graph=True)
    J.pow(2).sum().backward()
    assert model.net[0].weight.grad.abs().max() > 0
    assert x.grad.abs().max() > 0


def test_rollout_gradient_matches_finite_differences():
    model = _nonlinear_model()
    x0 = torch.randn(2, 3, generator=_gen(10), dtype=torch.float64)
    us = torch.randn(5, 2, 2, generator=_gen(11), dtype=torch.float64, requires_grad=True)
    model.rollout(x0, us, 0.05)[-1].sum().backward()
    eps = 1e-6
    e = torch.zeros_like(us)
    e[1, 0, 1] = eps
    with torch.no_grad():
        fd = (model.rollout(x0, us + e, 0.05)[-1].sum() - model.rollout(x0, us - e, 0.05)[-1].sum()) / (2 * eps)
    assert abs(float(us.grad[1, 0, 1]) - float(fd)) < 1e-7
    assert abs(float(fd)) > 1e-4


def test_fit_normalisation_standardises_inputs_and_residual_targets():
    torch.manual_seed(0)
    prior = LinearPrior(2, 1, A, B[:, :1])
    model = NeuralODE(2, 1, hidden=(8,), prior=prior)
    x = 5.0 + 2.0 * torch.randn(500, 2, generator=_gen(12))
    u = torch.full((500, 1), 3.0)  # constant control: std must fall back to 1
    xdot = prior(x, u) + 0.1 + 0.5 * torch.randn(500, 2, generator=_gen(13))
    model.fit_normalisation(x, u, xdot)
    assert torch.allclose(model.in_mean[:2], x.mean(0)) and torch.allclose(model.in_std[:2], x.std(0))
    assert model.in_mean[2] == 3.0 and model.in_std[2] == 1.0
    resid = (xdot - prior(x, u)).detach()
    assert torch.allclose(model.out_mean, resid.mean(0)) and torch.allclose(model.out_std, resid.std(0))
    # saved with the weights
    clone = NeuralODE(2, 1, hidden=(8,), prior=LinearPrior(2, 1))
    clone.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert torch.equal(clone(x[:4], u[:4]), model(x[:4], u[:4]))


def test_prior_parameters_are_learnable():
    model = NeuralODE(2, 1, hidden=(8,), prior=LinearPrior(2, 1))
    names = {n for n, _ in model.named_parameters()}
    assert {"prior.A", "prior.B"} <= names
    fixed = NeuralODE(2, 1, hidden=(8,), prior=LinearPrior(2, 1, learnable=False))
    assert not {"prior.A", "prior.B"} & {n for n, _ in fixed.named_parameters()}


def test_bad_inputs_raise():
    model = NeuralODE(3, 2, hidden=(8,))
    x, u = torch.zeros(4, 3), torch.zeros(4, 2)
    with pytest.raises(ValueError, match="x: expected shape"):
        model(torch.zeros(4, 2), u)
    with pytest.raises(ValueError, match="u: expected shape"):
        model(x, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="u: expected shape"):
        model(x, torch.zeros(2))
    with pytest.raises(ValueError, match="x: contains NaN"):
        model(torch.full((4, 3), float("nan")), u)
    with pytest.raises(ValueError, match="u: contains NaN"):
        model.control_jacobian(x, torch.full((4, 2), float("inf")))
    with pytest.raises(ValueError, match="x: expected a floating"):
        model(torch.zeros(4, 3, dtype=torch.long), u)
    with pytest.raises(ValueError, match="dtypes"):
        model(x.double(), u.double())
    with pytest.raises(ValueError, match="dt"):
        model.step(x, u, 0.0)
    with pytest.raises(ValueError, match="dt"):
        model.rollout(x, torch.zeros(2, 4, 2), float("nan"))
    with pytest.raises(ValueError, match="method"):
        model.step(x, u, 0.1, method="midpoint")
    with pytest.raises(ValueError, match="us: expected shape"):
        model.rollout(x, u, 0.1)
    with pytest.raises(ValueError, match="xdot"):
        model.fit_normalisation(x, u, torch.zeros(4, 2))
    with pytest.raises(ValueError, match="hidden"):
        NeuralODE(3, 2, hidden=())
    with pytest.raises(ValueError, match="state_dim"):
        NeuralODE(0, 2)
    with pytest.raises(ValueError, match="A: expected shape"):
        LinearPrior(2, 1, A=torch.zeros(3, 3))


@pytest.mark.parametrize("invariance", [None, "planar"])
def test_control_affine_model_is_exactly_affine_in_u_and_equivariant(invariance):
    from bundlewarp.symmetry import PlanarSE2

    torch.manual_seed(3)
    inv = PlanarSE2((0, 1), 2, vector_index=((3, 4),)) if invariance else None
    model = NeuralODE(6, 3, hidden=(16, 8), invariance=inv, control_affine=True).double()
    x = torch.randn(64, 6, generator=_gen(1), dtype=torch.float64)
    u = torch.randn(64, 3, generator=_gen(2), dtype=torch.float64)
    model.fit_normalisation(x, u, torch.randn(64, 6, generator=_gen(3), dtype=torch.float64))
    assert model.net[0].in_features == (inv.invariant_dim(6) if inv else 6)  # the MLP never sees u
    J = model.control_jacobian(x, u)
    J_other = model.control_jacobian(x, 3.0 * u + 1.0)
    torch.testing.assert_close(J, J_other, rtol=1e-12, atol=1e-12)  # ∂f/∂u does not depend on u
    du = torch.randn(64, 3, generator=_gen(4), dtype=torch.float64)
    # f(x, u + du) = f(x, u) + J du exactly (not to first order)
    torch.testing.assert_close(model(x, u + 5.0 * du), model(x, u) + 5.0 * (J @ du[..., None])[..., 0],
                               rtol=1e-10, atol=1e-10)
    assert J.abs().max() > 1e-3  # the input matrix is not trivially zero
    if inv:
        g = inv.sample(64, _gen(5))
        torch.testing.assert_close(model(inv.act(g, x), u), inv.act_tangent(g, x, model(x, u)),
                                   rtol=1e-9, atol=1e-9)


def test_input_mask_zeroes_the_learned_input_matrix_outside_the_wiring_and_keeps_the_prior():
    mask = torch.zeros(4, 2, dtype=torch.bool)
    mask[2, 0] = mask[3, 1] = True
    prior = LinearPrior(4, 2, B=torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.5], [0.0, 2.0]]), learnable=False)
    model = NeuralODE(4, 2, hidden=(16, 8), control_affine=True, input_mask=mask, prior=prior).double()
    x = torch.randn(32, 4, generator=_gen(1), dtype=torch.float64)
    u = torch.randn(32, 2, generator=_gen(2), dtype=torch.float64)
    model.fit_normalisation(x, u, torch.randn(32, 4, generator=_gen(3), dtype=torch.float64))
    J = model.control_jacobian(x, u)
    # the network's part is zero off the wiring; the prior's (1, 0.5 | 0, 2) stays where it is
    net = J - prior.B.double()
    assert net[:, ~mask].abs().max() == 0.0
    assert net[:, mask].abs().min() > 0.0
    torch.testing.assert_close(J[:, 2, 1], torch.full((32,), 0.5, dtype=torch.float64), rtol=0, atol=0)
    assert "input_mask" in model.state_dict()
    with pytest.raises(ValueError, match="input_mask: accepted only with control_affine"):
        NeuralODE(4, 2, input_mask=mask)
    with pytest.raises(ValueError, match=r"input_mask: got .*accepted: bool \[4, 2\]"):
        NeuralODE(4, 2, control_affine=True, input_mask=mask.float())
    with pytest.raises(ValueError, match=r"accepted: bool \[4, 2\]"):
        NeuralODE(4, 2, control_affine=True, input_mask=mask[:3])
