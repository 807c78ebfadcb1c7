"""adapt-safe (Taylor & Ames 2020): on a double integrator with an unknown input gain, the adaptive
CBF keeps the true state safe where the nominal-parameter CBF does not, θ̂ follows the update law,
the parameter set is recovered from data with known constants, and the Lie rows equal
``barrier_rows``'s blind rows."""

import sys
from types import SimpleNamespace

import pytest
import torch

from bundlewarp.mcbf import barrier_rows, sphere_barrier
from bundlewarp.safety.adaptive import AdaptiveCBFLayer, ParameterSet, parameter_set
from bundlewarp.safety.cbf import CBFLayer, FilterSettings
from bundlewarp.safety.lie import lie_rows
from bundlewarp.scenes.base import SceneSpec

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from line_scene import line_scene, model, obs_at, push_at_wall  # noqa: E402

pytestmark = pytest.mark.usefixtures("float64_default")


def test_adaptive_cbf_is_safe_where_the_nominal_cbf_violates():
    scene, s = line_scene(), FilterSettings(2.0, 2.0)
    theta = torch.tensor([0.35, 0.5, 0.8, 1.0])                       # true gains; Θ holds θ − 1
    params = ParameterSet(torch.tensor([-0.7, -0.2, -0.2]), torch.tensor([0.2, 0.2, 0.2]))
    h_cbf, _ = push_at_wall(CBFLayer(scene, model, s, measurement_aware=False), theta)
    assert h_cbf[0] < -0.05 and h_cbf[1] < -0.02                       # weak actuators overshoot the wall
    h_tight, _ = push_at_wall(AdaptiveCBFLayer(scene, model, params, s, relaxed=False), theta)
    assert (h_tight >= 0).all()                                         # Taylor & Ames: Ḣ ≥ 0
    # the relaxed condition keeps ψ1 ≥ c = ρ·ψ1(0) = 1 m/s: the point stops by x ≤ 1 − c/α1 = 0.5
    h_ad, trace = push_at_wall(AdaptiveCBFLayer(scene, model, params, s), theta)
    assert (h_ad > 0.4).all() and (h_ad < 0.6).all()
    # the gain estimate moves toward the true deviation θ − 1 where it is identifiable (weak gains)
    assert trace[-1][0, 0, 0] < -0.5 and trace[-1][1, 0, 0] < -0.35


def test_theta_hat_follows_the_update_law():
    scene, s = line_scene(), FilterSettings(2.0, 2.0)
    params = ParameterSet(torch.tensor([-0.7, -0.2, -0.2]), torch.tensor([0.2, 0.2, 0.2]))
    layer = AdaptiveCBFLayer(scene, model, params, s, budget=0.5)
    layer.reset(None)
    z = torch.tensor([[0.2, 0.3], [0.5, -0.1]])
    u, _ = layer.act(obs_at(z), torch.full((2, 1), 1.0))
    # ψ1 = −v + α1(1 − x): ∂ψ1/∂x = (−α1, −1); Y = [[0, 0, 0], [u, 1, v]] -> ∂ψ1/∂x·Y = −[u, 1, v]
    psi0 = -z[:, 1] + 2.0 * (1 - z[:, 0])
    kappa = 3 / (2 * 0.5 * psi0)
    gamma = kappa[:, None] * (params.hi - params.lo) ** 2
    want = torch.clamp(0.01 * gamma * torch.stack([u[:, 0], torch.ones(2), z[:, 1]], 1), params.lo, params.hi)
    assert torch.allclose(layer.theta[:, 0], want, atol=1e-12)
    assert torch.allclose(layer.offset[:, 0], 3 / (2 * kappa))          # c = p / (2κ) = ρ ψ1(x0)
    theta1 = layer.theta.clone()
    u2, _ = layer.act(obs_at(z), torch.full((2, 1), -1.0))
    want2 = torch.clamp(theta1[:, 0] + 0.01 * gamma * torch.stack([u2[:, 0], torch.ones(2), z[:, 1]], 1),
                        params.lo, params.hi)
    assert torch.allclose(layer.theta[:, 0], want2, atol=1e-12)


def test_the_rows_regressor_is_the_row_gradient_times_the_models_regressor():
    """``regressor`` (∂h/∂x·Y, the update law's) and ``parameter_set``'s ``Y`` share one layout:
    on a model with two inputs and two driven channels, grad·Y equals the rows' regressor."""
    from bundlewarp.mcbf import _model_jacobians
    from bundlewarp.safety.adaptive import ParameterLayout, regressor

    spec = SceneSpec("plane", 4, 2, 4, 4, 2, dt=0.01, horizon=10, control_min=(-1.0, -1.0),
                     control_max=(1.0, 1.0), constraint_names=("a", "b"), goal_tolerance=0.1)
    scene = SimpleNamespace(spec=spec, barrier=lambda z, env: torch.stack([1.0 - z[:, 0] ** 2, 2.0 + z[:, 1]], 1))
    mix = torch.tensor([[1.0, 0.5], [-0.3, 2.0]])
    plane = lambda z, u: torch.cat([z[:, 2:], u @ mix.T * (1.0 + z[:, :1] ** 2) - 0.1 * z[:, 2:]], 1)  # noqa: E731
    g = torch.Generator().manual_seed(4)
    z, u = torch.randn(3, 4, generator=g), torch.randn(3, 2, generator=g)
    rows = lie_rows(scene, plane, z, torch.zeros(3, 1), u, 2.0, 2.0)
    layout = ParameterLayout.of(spec)
    ju = mix * (1.0 + z[:, :1, None] ** 2)                                         # ∂v̇/∂u by hand [N, k, m]
    # by hand, in the layout's order: input gains, biases, damping (one per driven channel)
    Y = torch.cat([ju * u[:, None], torch.eye(2).expand(3, 2, 2), torch.diag_embed(z[:, 2:])], -1)
    torch.testing.assert_close(layout.columns(_model_jacobians(plane, z, u, 2)[2] * u[:, None],
                                              torch.eye(2).expand(3, 2, 2), z[:, None, 2:]), Y)
    assert layout.size == 6 and Y.shape == (3, 2, 6)
    assert torch.allclose(regressor(rows, u), rows.grad @ Y)
    theta = torch.arange(6.0)
    assert torch.equal(layout.gains(theta), theta[:2])


def test_model_jacobians_of_an_uncontrolled_model_are_zero():
    """A model whose driven channels depend on neither input (drift only, or a constant) gives
    zero Jacobians, with and without the state Jacobian, instead of an autograd error."""
    from bundlewarp.mcbf import _model_jacobians
    z, u = torch.randn(3, 4, generator=torch.Generator().manual_seed(1)), torch.zeros(3, 2)
    for f in (lambda z, u: torch.cat([z[:, 2:], -z[:, 2:]], 1), lambda z, u: torch.ones(3, 4)):
        for wrt_z in (False, True):
            value, jz, ju = _model_jacobians(f, z, u, 2, wrt_z=wrt_z)
            assert torch.equal(ju, torch.zeros(3, 2, 2)) and value.shape == (3, 2)
            assert (jz is None) == (not wrt_z)
    _, jz, _ = _model_jacobians(lambda z, u: torch.cat([z[:, 2:], -z[:, 2:]], 1), z, u, 2, wrt_z=True)
    torch.testing.assert_close(jz, torch.cat([torch.zeros(2, 2), -torch.eye(2)], 1).expand(3, 2, 4))


def test_parameter_set_recovers_known_constants_from_data():
    # four worlds: ẍ = g_w u + β_w − d_w v; their deviations from the model ẍ = u are (g_w − 1, β_w, −d_w)
    g = torch.Generator().manual_seed(0)
    gains, biases, damps = torch.tensor([0.8, 1.0, 1.1, 1.2]), torch.tensor([0.1, -0.2, 0.0, 0.3]), \
        torch.tensor([0.0, 0.2, 0.4, 0.1])
    dt, steps = 0.01, 400
    z = torch.zeros(4, 2)
    zs, us = [z], []
    for _ in range(steps):
        u = torch.randn(4, 1, generator=g).clamp(-3, 3) - 0.5 * z[:, :1]
        acc = gains[:, None] * u + biases[:, None] - damps[:, None] * z[:, 1:]
        z = torch.cat([z[:, :1] + dt * z[:, 1:] + 0.5 * dt ** 2 * acc, z[:, 1:] + dt * acc], 1)
        zs.append(z)
        us.append(u)
    data = {"z_meas": torch.stack(zs), "z_radius": torch.full((steps + 1, 4, 2), 1e-6), "u": torch.stack(us),
            "dt": torch.tensor(dt)}
    ps = parameter_set(data, model, line_scene(), widen=0.0, ridge=0.0, window=1)
    truth = torch.stack([gains - 1, biases, -damps], 1)
    assert torch.allclose(ps.lo, truth.amin(0).clamp_max(0), atol=0.02)
    assert torch.allclose(ps.hi, truth.amax(0).clamp_min(0), atol=0.02)
    wide = parameter_set(data, model, line_scene(), widen=0.5, ridge=0.0, window=1)
    assert (wide.lo < ps.lo - 0.05).all() and (wide.hi > ps.hi + 0.05).all()
    shrunk = parameter_set(data, model, line_scene(), widen=0.0, ridge=10.0, window=1)
    assert (shrunk.hi - shrunk.lo < ps.hi - ps.lo).all()             # the ridge pulls the fits toward 0
    floor = parameter_set(data, model, line_scene(), widen=5.0, ridge=0.0, min_gain=-0.3, window=1)
    assert float(floor.lo[0]) == pytest.approx(-0.3)
    with pytest.raises(ValueError, match="lo <= 0 <= hi"):
        ParameterSet(torch.tensor([0.1]), torch.tensor([0.2]))


@pytest.mark.parametrize("degree", [1, 2])
@pytest.mark.parametrize("rows", [1, 3])
def test_lie_rows_equal_the_blind_barrier_rows(degree, rows):
    # a 3-D point mass with drag around spheres (and, with 3 rows, a curved wall): A u >= l from
    # lie_rows is barrier_rows's blind row, at relative degree 2 (force control) and 1 (velocity
    # control, u moves every channel), one row or several (batched over rows), float64
    def barrier(z, env):
        rows_ = [sphere_barrier(z[:, :3], env[:, :3], 0.2), sphere_barrier(z[:, :3], env[:, 3:], 0.3),
                 1.0 - z[:, 0] * z[:, 1] - z[:, 2] ** 2][:rows]
        return torch.stack(rows_, 1)

    d = 6 if degree == 2 else 3
    spec = SceneSpec("pt", d, 3, d, d, 3, dt=0.01, horizon=10, control_min=(-3.0,) * 3, control_max=(3.0,) * 3,
                     constraint_names=tuple(f"c{j}" for j in range(rows)), goal_tolerance=0.1, relative_degree=degree)
    scene = SimpleNamespace(spec=spec, device=torch.device("cpu"), barrier=barrier)
    if degree == 2:
        m = lambda z, u: torch.cat([z[:, 3:], u * (1 + 0.2 * z[:, :3].sin()) - 0.5 * z[:, 3:] + 0.1 * z[:, :3] ** 2], 1)  # noqa: E731
    else:
        m = lambda z, u: u * (1 + 0.2 * z.cos()) + 0.1 * z ** 2  # noqa: E731
    g = torch.Generator().manual_seed(2)
    n = 5
    z, env, u = (torch.randn(n, k, generator=g, dtype=torch.float64) for k in (d, 6, 3))
    lr = lie_rows(scene, m, z, env, u, 1.5, 2.5)
    ref = barrier_rows(barrier, m, z, env, u, 3, degree, alpha1=1.5, alpha2=2.5, stacked=False)
    assert lr.A.shape == (n, rows, 3)
    assert torch.allclose(lr.A, ref.A, rtol=0, atol=1e-10)
    assert torch.allclose(lr.bound(torch.zeros(n, rows)), ref.l, rtol=0, atol=1e-10)
