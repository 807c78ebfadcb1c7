import math

import pytest
import torch

from bundlewarp.dynamics import NeuralODE
from bundlewarp.symmetry import PlanarSE2, Translation

# state [px, py, ψ, vx, vy, ω, z]: planar position, heading, planar velocity, yaw rate, height
SE2 = PlanarSE2(position_index=(0, 1), heading_index=2, vector_index=((3, 4),))


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _states(n, dim, seed=1, dtype=torch.float64):
    return (3.0 * torch.randn(n, dim, generator=_gen(seed))).to(dtype)


def test_translation_invariant_coordinates_drop_positions():
    tr = Translation(position_index=(0, 1))
    x = _states(8, 5)
    g = tr.sample(8, generator=_gen(), scale=10.0).double()
    gx = tr.act(g, x)
    assert torch.equal(gx[:, 2:], x[:, 2:])
    assert torch.allclose(gx[:, :2], x[:, :2] + g)
    assert torch.equal(tr.invariant(x), x[:, 2:])
    assert tr.invariant_dim(5) == 3
    v = torch.randn(8, 5, dtype=torch.float64)
    assert torch.equal(tr.act_tangent(g, x, v), v)


def test_neural_ode_with_translation_is_exactly_invariant():
    torch.manual_seed(0)
    tr = Translation(position_index=(0, 1, 2))
    model = NeuralODE(6, 2, invariance=tr)
    x = _states(16, 6, dtype=torch.float32)
    u = torch.randn(16, 2, generator=_gen(3))
    g = tr.sample(16, generator=_gen(4), scale=100.0)
    with torch.no_grad():
        assert torch.equal(model(tr.act(g, x), u), tr.act_tangent(g, x, model(x, u)))
    assert torch.equal(model.control_jacobian(tr.act(g, x), u), model.control_jacobian(x, u))


def test_se2_invariant_is_invariant_and_frames_are_inverse():
    x = _states(32, 7)
    g = SE2.sample(32, generator=_gen(), scale=5.0).double()
    assert torch.allclose(SE2.invariant(SE2.act(g, x)), SE2.invariant(x), atol=1e-12)
    assert SE2.invariant(x).shape == (32, SE2.invariant_dim(7)) == (32, 4)
    w = torch.randn(32, 7, dtype=torch.float64)
    assert torch.allclose(SE2.from_world(x, SE2.to_world(x, w)), w, atol=1e-12)
    # body-frame velocity: a robot heading along +y moving along +y has forward speed vx_body > 0
    x1 = torch.tensor([[0.0, 0.0, math.pi / 2, 0.0, 2.0, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(SE2.invariant(x1)[0, :2], torch.tensor([2.0, 0.0], dtype=torch.float64), atol=1e-12)


def test_se2_act_tangent_is_the_differential_of_act():
    x = _states(10, 7)
    g = SE2.sample(10, generator=_gen(5), scale=2.0).double()
    v = torch.randn(10, 7, generator=_gen(6)).double()
    jac = torch.func.vmap(torch.func.jacrev(lambda gi, xi: SE2.act(gi, xi), argnums=1))(g, x)
    assert torch.allclose(SE2.act_tangent(g, x, v), (jac @ v[:, :, None])[:, :, 0], atol=1e-12)


def test_se2_is_a_group_action():
    x = _states(6, 7)
    g1 = SE2.sample(6, generator=_gen(7)).double()
    g2 = SE2.sample(6, generator=_gen(8)).double()
    th = g1[:, 0] + g2[:, 0]
    c, s = torch.cos(g2[:, 0]), torch.sin(g2[:, 0])
    t = torch.stack([c * g1[:, 1] - s * g1[:, 2], s * g1[:, 1] + c * g1[:, 2]], 1) + g2[:, 1:]
    g21 = torch.cat([th[:, None], t], 1)  # g2 ∘ g1
    assert torch.allclose(SE2.act(g2, SE2.act(g1, x)), SE2.act(g21, x), atol=1e-10)
    assert torch.allclose(SE2.act(torch.zeros(3, dtype=torch.float64), x), x)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 2e-5)])
def test_neural_ode_with_se2_is_equivariant(dtype, tol):
    torch.manual_seed(0)
    model = NeuralODE(7, 3, invariance=SE2).to(dtype)
    x = _states(64, 7, dtype=dtype)
    u = torch.randn(64, 3, generator=_gen(2)).to(dtype)
    g = SE2.sample(64, generator=_gen(9), scale=10.0).to(dtype)
    with torch.no_grad():
        lhs = model(SE2.act(g, x), u)
        rhs = SE2.act_tangent(g, x, model(x, u))
    scale = rhs.abs().max()
    assert torch.allclose(lhs, rhs, atol=tol * float(scale))
    # the control Jacobian transforms the same way: ∂f/∂u(Ψ(g,x)) = dΨ ∂f/∂u(x)
    J = model.control_jacobian(x, u)
    Jg = model.control_jacobian(SE2.act(g, x), u)
    rot = torch.stack([SE2.act_tangent(g, x, J[:, :, j]) for j in range(3)], dim=2)
    assert torch.allclose(Jg, rot, atol=tol * float(J.abs().max()))


def test_plain_neural_ode_is_not_equivariant():
    torch.manual_seed(0)
    model = NeuralODE(7, 3).double()
    x = _states(64, 7)
    u = torch.randn(64, 3, dtype=torch.float64)
    g = SE2.sample(64, generator=_gen(9), scale=10.0).double()
    with torch.no_grad():
        err = (model(SE2.act(g, x), u) - SE2.act_tangent(g, x, model(x, u))).abs().max()
    assert err > 1e-2


def test_se2_without_vectors_has_only_scalars_left():
    se2 = PlanarSE2(position_index=(0, 1), heading_index=2)
    x = _states(4, 3)
    assert se2.invariant(x).shape == (4, 0)
    torch.manual_seed(0)
    model = NeuralODE(3, 2, invariance=se2).double()
    u = torch.randn(4, 2, dtype=torch.float64)
    g = se2.sample(4, generator=_gen()).double()
    with torch.no_grad():
        assert torch.allclose(model(se2.act(g, x), u), se2.act_tangent(g, x, model(x, u)), atol=1e-10)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="disjoint"):
        PlanarSE2(position_index=(0, 1), heading_index=1)
    with pytest.raises(ValueError, match="position_index"):
        PlanarSE2(position_index=(0, 1, 2), heading_index=3)
    with pytest.raises(ValueError, match="vector_index"):
        PlanarSE2(vector_index=((3, 4, 5),))
    with pytest.raises(ValueError, match="position_index"):
        Translation(position_index=(0, 0))
    with pytest.raises(ValueError, match="position_index"):
        Translation(position_index=-1)
    with pytest.raises(ValueError, match="position_index"):
        Translation(position_index=(0.5, 1))
    with pytest.raises(ValueError, match="state_dim"):
        NeuralODE(4, 1, invariance=SE2)
    with pytest.raises(ValueError, match="g"):
        SE2.act(torch.zeros(5, 2), torch.zeros(5, 7))
    with pytest.raises(ValueError, match="num"):
        SE2.sample(0)
