"""The predictive safety filter (``data-filter``) on a double integrator with a wall, against a
brute-force search over the first input with the braking backup (the safest tail)."""

from types import SimpleNamespace

import pytest
import torch

from bundlewarp.loop import Observation
from bundlewarp.safety import FilterSettings
from bundlewarp.safety.predictive import ModelErrorTightening, PredictiveFilter, PredictiveSettings, predict
from bundlewarp.scenes.base import SceneSpec
from test_baselines import float64_default  # noqa: F401 (the autouse float64 fixture of these modules)

WALL = 1.0


def wall_scene():
    """p̈ = u, |u| ≤ 1, the wall p ≤ 1 (relative degree 2)."""
    spec = SceneSpec("wall", 2, 1, 2, 2, 1, dt=0.01, horizon=10, control_min=(-1.0,), control_max=(1.0,),
                     constraint_names=("wall",), goal_tolerance=0.1, relative_degree=2)
    return SimpleNamespace(spec=spec, device=torch.device("cpu"), barrier=lambda z, env: WALL - z[:, :1])


def double_integrator(z, u):
    return torch.cat([z[:, 1:], u], 1)


def obs_at(z):
    n = z.shape[0]
    zero = torch.zeros(n, 1)
    return Observation(t=0, z_hat=z, z_meas=z, z_radius=torch.zeros_like(z), env=zero, env_radius=zero,
                       env_now=zero, env_now_radius=zero, goal=zero, y=z, radius=torch.zeros_like(z))


def safe_with_brake(p, v, u0, alpha1, horizon, steps, blocks, margin=0.0):
    """Exact kinematics: u0 over the first block, then full braking; every interval end within the
    wall (less ``margin``) and the terminal ψ = −v + α1 (1 − p) ≥ 0."""
    dt, per = horizon / steps, steps // blocks
    for k in range(steps):
        u = u0 if k < per else -1.0
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
        if WALL - p < margin - 1e-12:
            return False
    return -v + alpha1 * (WALL - p) >= -1e-12


def brute_force_u0(p, v, alpha1, horizon, steps, blocks):
    """The largest u0 in [-1, 1] with a safe braking backup (feasibility is monotone in u0), by
    bisection; ``None`` when even u0 = −1 fails."""
    if not safe_with_brake(p, v, -1.0, alpha1, horizon, steps, blocks):
        return None
    if safe_with_brake(p, v, 1.0, alpha1, horizon, steps, blocks):
        return 1.0
    lo, hi = -1.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if safe_with_brake(p, v, mid, alpha1, horizon, steps, blocks) else (lo, mid)
    return lo


def test_prediction_sensitivities_match_finite_differences():
    g = torch.Generator().manual_seed(0)
    f = lambda z, u: torch.cat([z[:, 1:], torch.sin(z[:, :1]) * u - 0.3 * z[:, 1:]], 1)  # noqa: E731
    z0, plan = torch.randn(3, 2, generator=g), torch.randn(3, 4, 1, generator=g)
    pred = predict(f, z0, plan, 1.0, 8, substeps=2)
    eps = 1e-6
    for j in range(4):
        dp = torch.zeros_like(plan)
        dp[:, j, 0] = eps
        fd = (predict(f, z0, plan + dp, 1.0, 8, 2).z - predict(f, z0, plan - dp, 1.0, 8, 2).z) / (2 * eps)
        assert torch.allclose(pred.sens[..., j], fd, atol=1e-7)


def test_keeps_u_nom_when_its_backup_is_safe_and_matches_brute_force_otherwise():
    s, ps = FilterSettings(alpha1=2.0), PredictiveSettings(steps=10, blocks=5, iterations=3)
    horizon = ps.horizon_for(s)
    layer = PredictiveFilter(wall_scene(), double_integrator, s, ps)
    # a grid of nominal inputs (one per world) from one state
    u_nom = torch.linspace(-1.0, 1.0, 41)[:, None]
    for p0, v0 in ((0.0, 0.0), (0.2, 0.8), (-0.5, 1.2)):
        star = brute_force_u0(p0, v0, 2.0, horizon, 10, 5)
        assert star is not None and -1.0 < star < 1.0 or (p0, v0) == (0.0, 0.0)
        layer.reset(None)
        z = torch.tensor([[p0, v0]]).expand(41, -1).clone()
        u, info = layer.act(obs_at(z), u_nom)
        assert (info.status == 0).all()
        backup_ok = torch.tensor([safe_with_brake(p0, v0, float(un), 2.0, horizon, 10, 5) for un in u_nom[:, 0]])
        # modified only where the backup from u_nom fails ...
        assert torch.allclose(u[backup_ok], u_nom[backup_ok], atol=1e-4)
        # ... and there to the brute-force answer (the largest safe first input)
        assert torch.allclose(u[~backup_ok], torch.full_like(u[~backup_ok], star), atol=1e-4)
        # where u_nom's own tail (u_nom held) is already safe, it passes bit for bit
        held = torch.tensor([safe_with_brake(p0, v0, float(un), 2.0, horizon, 10, 10) for un in u_nom[:, 0]])
        assert torch.equal(u[held & backup_ok], u_nom[held & backup_ok])


def test_model_error_tightens_the_wall_and_the_previous_plan_is_the_fallback():
    s, ps = FilterSettings(alpha1=2.0), PredictiveSettings(steps=10, blocks=5, iterations=3)
    horizon = ps.horizon_for(s)
    e = 0.05  # a constant acceleration error: the wall moves in by e·t²/2 at time t
    layer = PredictiveFilter(wall_scene(), double_integrator, s, ps,
                             tightening=ModelErrorTightening(torch.tensor([0.0, e])))
    z = torch.tensor([[0.2, 0.8]])
    u, info = layer.act(obs_at(z), torch.ones(1, 1))
    plain = brute_force_u0(0.2, 0.8, 2.0, horizon, 10, 5)
    assert info.status.tolist() == [0] and float(u) < plain - 1e-3
    # the tightening at interval k is e·(k dt)²/2 (first interval in info.margin)
    dt = horizon / 10
    assert abs(float(info.margin[0, 0]) - 0.5 * e * dt * dt) < 1e-9
    # an unrecoverable state: no plan holds, the previous plan (shifted) is applied
    first_plan = layer.plan.clone()
    u2, info2 = layer.act(obs_at(torch.tensor([[0.95, 3.0]])), torch.ones(1, 1))
    assert info2.status.tolist() == [1] and float(info2.slack) > 0
    assert float(u2) == float(first_plan[0, 0, 0])
    # with no previous plan the last iterate is applied: it brakes
    layer.reset(None)
    u3, info3 = layer.act(obs_at(torch.tensor([[0.95, 3.0]])), torch.ones(1, 1))
    assert info3.status.tolist() == [1] and float(u3) == -1.0


def test_settings_are_checked():
    with pytest.raises(ValueError, match="blocks"):
        PredictiveSettings(steps=10, blocks=3)
    with pytest.raises(ValueError, match="horizon"):
        PredictiveSettings(horizon=-1.0)
    with pytest.raises(ValueError, match="model_error"):
        ModelErrorTightening(torch.tensor([-1.0]))


def test_data_filter_runs_in_the_episode_loop_and_keeps_the_point_mass_safe():
    """``data-filter`` through ``run_episode`` on the point-mass double (per-world obstacle radii
    read by the barrier): the true state stays safe where the nominal policy's does not, and the
    nominal input passes unchanged on most steps."""
    import sys

    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from point_scene import PointScene

    from bundlewarp.experiments.episode import run_episode
    from bundlewarp.experiments.methods import get_method

    torch.set_default_dtype(torch.float32)

    def go(name):
        scene = PointScene(4, gamma_max=0.05)
        return run_episode(scene, scene.reset(0), get_method(name), scene.true_model, torch.full((6,), 1e-3),
                           seed=1, settings=FilterSettings(4.0, 4.0), steps=120, progress=False)

    free, rec = go("none"), go("data-filter")
    # measurement-blind (the reading taken as exact): within the sensing error of the boundary
    assert free["h"].amin() < -0.05 and rec["h"].amin() > -0.005
    kept = (rec["u"] == rec["u_nom"]).all(-1).float().mean()
    assert 0.3 < kept < 1.0 and (rec["status"] == 0).float().mean() > 0.9
