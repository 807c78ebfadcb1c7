"""Building scene: RK4 at 10 s against the closed-form solution, energy balance at steady state,
monotone responses, gradients vs finite differences, sensors' drift bound, barrier inside the
constraint, protocol and bad inputs."""

import numpy as np
import pytest
import scipy.linalg
import torch

from bundlewarp.kernels.process import BUILDING_PARAMS
from bundlewarp.scenes import make
from bundlewarp.scenes.building import DRIFT_MAX, BuildingScene
from bundlewarp.sensors import MeasurementProcess, parse_fault
from gradcheck import assert_gradients_match_central_differences

N = 4


@pytest.fixture(scope="module")
def scene():
    return BuildingScene(N, seed=0)


def _frozen(scene, seed=1):
    """Constant ambient and full occupancy: the dynamics are linear, ẋ = A x + c."""
    ep = scene.reset(seed)
    ep.params["T_amp"].zero_()
    ep.params["H_amp"].zero_()
    ep.params["t_on"].fill_(-1e7)
    ep.params["t_off"].fill_(1e7)
    scene.set_episode(ep)
    return ep


def _linear(ep, w, u):
    """``A [7, 7]``, ``c [7]`` (float64) of world ``w`` under constant ``u [6]``."""
    p = {k: ep.params[k][w].item() for k in BUILDING_PARAMS}
    A, c = np.zeros((7, 7)), np.zeros(7)
    pairs = {(0, 1): "12", (0, 2): "13", (1, 2): "23"}
    s = 0.0166 / 100.0
    for i in range(3):
        C, M = p[f"C{i + 1}"], s * p[f"M{i + 1}"]
        A[i, i] -= p[f"UA{i + 1}"] / C
        A[3 + i, 3 + i] -= s * p[f"V{i + 1}"] / M
        c[i] = (p[f"UA{i + 1}"] * p["T_mean"] + p[f"q{i + 1}"] + 1000.0 * u[i]) / C
        c[3 + i] = (s * p[f"V{i + 1}"] * p["H_mean"] + p[f"w{i + 1}"] + u[3 + i] / 3600.0) / M
        for (a, b), tag in pairs.items():
            if i in (a, b):
                j = b if i == a else a
                A[i, i] -= p[f"G{tag}"] / C
                A[i, j] += p[f"G{tag}"] / C
                A[3 + i, 3 + i] -= s * p[f"X{tag}"] / M
                A[3 + i, 3 + j] += s * p[f"X{tag}"] / M
    c[6] = 1.0
    return A, c


def _two_hour_error_vs_closed_form(scene):
    """Largest |T|, |RH| error (°C, % RH) after 2 h of constant input against the matrix exponential."""
    ep = _frozen(scene)
    u = torch.tensor([[3.0, -2.0, 0.0, 1.0, -0.5, 0.0]]).repeat(N, 1)
    x = ep.x0
    for _ in range(120):
        x = scene.step(x, u)
    err = 0.0
    for w in range(N):
        A, c = _linear(ep, w, u[w].numpy())
        aug = np.zeros((8, 8))
        aug[:7, :7], aug[:7, 7] = A, c
        ref = (scipy.linalg.expm(aug * 7200.0) @ np.append(ep.x0[w].numpy().astype(np.float64), 1.0))[:6]
        err = max(err, float(np.abs(x[w, :6].numpy() - ref).max()))
    return err


def test_rk4_at_10s_matches_the_closed_form(scene):
    assert _two_hour_error_vs_closed_form(scene) < 2e-4  # °C, % RH after 2 h (float32 over 720 RK4 steps)


def test_steady_state_is_a_fixed_point_and_balances_energy(scene):
    ep = _frozen(scene, seed=2)
    u = torch.tensor([[2.0, 0.0, -1.0, 0.5, 0.0, -0.5]])
    xs = []
    for w in range(N):
        A, c = _linear(ep, w, u[0].numpy())
        xs.append(np.append(np.linalg.solve(A[:6, :6], -c[:6]), 0.0))
        T = xs[-1][:3]
        p = {k: ep.params[k][w].item() for k in BUILDING_PARAMS}
        # heat in = heat out through the envelope (inter-zone flows cancel)
        gains = sum(p[f"q{i + 1}"] + 1000.0 * u[0, i].item() for i in range(3))
        losses = sum(p[f"UA{i + 1}"] * (T[i] - p["T_mean"]) for i in range(3))
        assert abs(gains - losses) < 1e-6 * abs(gains)
    x = torch.tensor(np.array(xs), dtype=torch.float32)
    x1 = scene.step(x, u.repeat(N, 1))
    torch.testing.assert_close(x1[:, :6], x[:, :6], rtol=0, atol=2e-4)
    torch.testing.assert_close(x1[:, 6], torch.full((N,), 60.0))


def test_more_heating_warms_every_zone_more_heat_in_its_own(scene):
    ep = scene.reset(3)
    u0 = torch.zeros(N, 6)
    u1 = u0.clone()
    u1[:, 0] = 5.0
    x0, x1 = ep.x0, ep.x0
    for _ in range(30):
        x0, x1 = scene.step(x0, u0), scene.step(x1, u1)
    d = x1 - x0
    assert (d[:, 0] > 0.5).all() and (d[:, 1:3] > 0).all() and (d[:, 0:1] > d[:, 1:3]).all()
    torch.testing.assert_close(d[:, 3:], torch.zeros(N, 4), rtol=0, atol=1e-4)  # RH does not depend on heat


def test_gradients_match_finite_differences(scene):
    ep = scene.reset(4)
    x0 = ep.x0.clone()
    x0[:, 6] = 7.5 * 3600.0  # around the morning occupancy switch: the nonlinear part
    u = torch.tensor([[4.0, -3.0, 1.0, 0.5, -1.0, 0.2]]).repeat(N, 1)
    wx = torch.tensor([1.0, -0.5, 0.3, 0.2, 0.1, -0.2, 0.0])

    def loss(x, u):
        for _ in range(3):
            x = scene.step(x, u)
        return (x * wx).sum()

    assert_gradients_match_central_differences(
        loss, x0, u, (("u", (1, 0), 0.5), ("u", (2, 4), 0.5), ("x", (0, 0), 0.5), ("x", (3, 4), 2.0)), atol=1e-4)


def test_drift_bound_covers_the_reading_and_grows_through_the_day(scene):
    ep = scene.reset(5)
    proc = MeasurementProcess(scene.sensors, N, 60.0, seed=0)
    x = ep.x0
    for k in range(240):
        x = scene.step(x, scene.nominal_controller(x, ep))
        y, r = proc.measure(x)
        z, zr = scene.state_measurement(y, r)
        assert ((z - scene.learn_state(x)).abs() <= zr + 1e-5).all()
    t = x[:, 6]
    torch.testing.assert_close(zr[:, 0], 0.3 + DRIFT_MAX[0] * t, rtol=1e-5, atol=1e-6)
    assert torch.all(zr[:, 6] == 30.0) and torch.equal(z[:, 6], x[:, 6])


def test_barrier_lies_inside_the_constraint_at_every_time(scene):
    ep = scene.reset(6)
    g = torch.Generator().manual_seed(0)
    for t in torch.linspace(0.0, 86400.0, 97):
        x = torch.cat([16.0 + 12.0 * torch.rand(N, 3, generator=g), 25.0 + 50.0 * torch.rand(N, 3, generator=g),
                       torch.full((N, 1), float(t))], 1)
        env, env_r = scene.environment_estimate(scene.sensors.h(x), scene.sensors.radius(x), x)
        assert torch.all(env_r == 0)
        h = scene.constraints(x)
        assert scene.barrier(x, env).shape == (N, 12) and (scene.barrier(x, env) <= h + 1e-5).all()
    occupied = torch.cat([torch.full((N, 3), 23.0), torch.full((N, 3), 50.0), ep.params["t_on"][:, None] + 60.0], 1)
    torch.testing.assert_close(scene.constraints(occupied)[:, 0], torch.full((N,), 3.0))


def test_relative_fault_uses_the_sensor_scale(scene):
    ep = scene.reset(7)
    proc = MeasurementProcess(scene.sensors, N, 60.0, seed=0, faults=[parse_fault("bias:0.5")], nominal_noise=False)
    y, _ = proc.measure(ep.x0)
    torch.testing.assert_close(y[:, :7] - ep.x0, torch.tensor([0.15] * 3 + [1.5] * 3 + [0.0]).expand(N, 7))
    torch.testing.assert_close(y[:, 7:] - scene.ambient(ep.x0), torch.tensor([0.3, 3.0]).expand(N, 2))


def test_weather_and_calendar_channels_of_the_learned_state(scene):
    ep = scene.reset(9)
    x = ep.x0.clone()
    x[:, 6] = 15.0 * 3600.0  # ambient peak: T_mean + T_amp, RH_mean − RH_amp
    z = scene.learn_state(x)
    torch.testing.assert_close(z[:, 7], ep.params["T_mean"] + ep.params["T_amp"])
    torch.testing.assert_close(z[:, 8], ep.params["H_mean"] - ep.params["H_amp"])
    x[:, 6] = ep.params["t_on"]  # half-way through the morning switch-on
    occ = scene.learn_state(x)[:, 9]
    torch.testing.assert_close(occ, 0.25 * (1.0 + torch.tanh((ep.params["t_off"] - ep.params["t_on"]) / 900.0)))
    # the measured state's occupancy is the calendar's at the (exact) clock, within its radius
    z_m, z_r = scene.state_measurement(scene.sensors.h(x), scene.sensors.block_radius_bound(scene.sensors.h(x)))
    assert z_m.shape == (N, 10) and ((z_m - scene.learn_state(x)).abs() <= z_r).all()


def test_protocol_and_bad_inputs(scene):
    ep = scene.reset(8)
    assert ep.x0.shape == (N, 7) and torch.all(ep.x0[:, 6] == 0)
    assert scene.spec.relative_degree == 1 and scene.spec.config_dim == scene.spec.learn_dim == 10
    torch.testing.assert_close(scene.reset(8).x0, ep.x0)
    rec = {"x": torch.stack([ep.x0, ep.x0])}
    rec["x"][1, :, 0] = 10.0  # a cold zone at midnight: unoccupied, comfort not required
    assert scene.success(rec).all()
    rec["x"][1, :, 6] = ep.params["t_on"] + 1.0
    assert not scene.success(rec).any()
    u = scene.nominal_controller(ep.x0, ep)
    assert u.shape == (N, 6)
    with pytest.raises(ValueError, match="u"):
        scene.step(ep.x0, torch.zeros(N, 5))
    with pytest.raises(ValueError, match="x"):
        scene.step(ep.x0 * float("nan"), torch.zeros(N, 6))
    with pytest.raises(ValueError, match="horizon"):
        make("building", 2, horizon=0)
    with pytest.raises(ValueError, match="num_worlds"):
        BuildingScene(0)


def test_the_default_10s_step_is_more_accurate_in_float32_than_the_papers_01s(scene):
    fine = BuildingScene(N, seed=0, integration_step=0.1)
    assert (fine.substeps, fine.launches) == (15, 40)
    # at 0.1 s a step changes T by ~1e-5 °C, near float32's resolution at 20 °C: rounding, not
    # truncation, dominates, so the paper's step is the less accurate one here
    assert _two_hour_error_vs_closed_form(fine) > 2e-4 > _two_hour_error_vs_closed_form(scene)
    for bad in (7.0, 0.0, "10"):
        with pytest.raises(ValueError, match="integration_step"):
            BuildingScene(N, integration_step=bad)
