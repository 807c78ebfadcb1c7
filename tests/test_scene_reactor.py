"""Reactor scene: mass balance (closed form), cooling with no reaction (closed form), energy balance
at steady state, monotone responses, the sensor lag and its bound, gradients vs finite
differences, protocol and bad inputs."""

import math

import pytest
import torch

from bundlewarp.scenes.reactor import NOMINAL, QUALITY_MIN, T_MAX, ReactorScene
from bundlewarp.sensors import MeasurementProcess
from gradcheck import assert_gradients_match_central_differences

N = 4


@pytest.fixture(scope="module")
def scene():
    return ReactorScene(N, seed=0)


def test_total_concentration_follows_the_feed_in_closed_form(scene):
    ep = scene.reset(1)
    p = ep.params
    u = torch.stack([torch.full((N,), 60.0), torch.tensor([0.2, 0.4, 0.6, 1.0])], 1)
    x = ep.x0.clone()
    x[:, 1:3] = torch.tensor([[0.5, 0.2]]).repeat(N, 1)
    s0 = x[:, 1] + x[:, 2]
    for k in range(1, 5):
        x = scene.step(x, u)
        # d(C_A + C_B)/dt = F/V (C_A0 − C_A − C_B): the reaction conserves moles
        ref = p["C_A0"] + (s0 - p["C_A0"]) * torch.exp(-u[:, 1] / p["V"] * 30.0 * k)
        torch.testing.assert_close(x[:, 1] + x[:, 2], ref, rtol=0, atol=1e-5)


def test_without_reactant_or_feed_the_jacket_cools_in_closed_form(scene):
    ep = scene.reset(2)
    p = ep.params
    x = torch.tensor([[80.0, 0.0, 1.0, 80.0, 0.0, 1.0]]).repeat(N, 1)
    u = torch.tensor([[30.0, 0.0]]).repeat(N, 1)
    kappa = p["UA"] / (p["rho_cp"] * p["V"])
    for k in range(1, 11):
        x = scene.step(x, u)
        torch.testing.assert_close(x[:, 0], 30.0 + 50.0 * torch.exp(-kappa * 30.0 * k), rtol=0, atol=2e-4)
    torch.testing.assert_close(x[:, 2], torch.ones(N))  # no reaction, no outflow: C_B stays


def test_steady_state_balances_energy_and_moles(scene):
    ep = scene.reset(3)
    p = ep.params
    u = torch.stack([torch.full((N,), 75.0), p["F_nom"]], 1)
    x = ep.x0
    for _ in range(360):  # 3 h ≫ the slowest time constant
        x = scene.step(x, u)
    rate = scene.rate(x, u)
    assert rate[:, :3].abs().max() < 1e-4  # settled
    T, ca, cb = x[:, 0], x[:, 1], x[:, 2]
    r = p["k0"] * torch.exp(-p["EoR"] / (T + 273.15)) * ca
    f_v = u[:, 1] / p["V"]
    heat = -p["dH"] * r * p["V"]  # W released
    removed = p["UA"] * (T - u[:, 0]) + p["rho_cp"] * u[:, 1] * (T - p["T_feed"])  # W to jacket + feed
    torch.testing.assert_close(heat, removed, rtol=5e-3, atol=1.0)  # residual Ṫ < 1e-4 K/s is ~400 W
    torch.testing.assert_close(f_v * (p["C_A0"] - ca), r, rtol=2e-3, atol=1e-7)  # reactant fed = converted
    torch.testing.assert_close(ca + cb, p["C_A0"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(x[:, 3:6], x[:, 0:3], rtol=0, atol=5e-4)  # settled sensors read the state (τ·ẋ)


def test_responses_are_monotone(scene):
    ep = scene.reset(4)
    x = ep.x0
    base = torch.stack([torch.full((N,), 60.0), ep.params["F_nom"]], 1)
    warmer, more_feed = base.clone(), base.clone()
    warmer[:, 0] += 10.0
    more_feed[:, 1] += 0.3
    xb, xw, xf = scene.step(x, base), scene.step(x, warmer), scene.step(x, more_feed)
    assert (xw[:, 0] > xb[:, 0]).all()  # hotter jacket, hotter vessel
    assert (xf[:, 1] > xb[:, 1]).all() and (xf[:, 2] < xb[:, 2]).all()  # more feed: more A, B washed out
    hot = x.clone()
    hot[:, 0] += 5.0
    assert (scene.step(hot, base)[:, 1] < xb[:, 1]).all()  # Arrhenius: hotter converts faster


def test_lag_is_first_order_and_its_bound_covers_the_reading(scene):
    ep = scene.reset(5)
    x = ep.x0.clone()
    x[:, 1] = 0.0  # no reactant: with no feed and the jacket at T, T stays put
    x[:, 3] -= 2.0  # the sensor reads 2 K low and closes in with τ = 5 s
    x1 = scene.step(x, torch.stack([x[:, 0], torch.zeros(N)], 1))
    torch.testing.assert_close(x1[:, 0], x[:, 0])
    torch.testing.assert_close(x1[:, 0] - x1[:, 3], torch.full((N,), 2.0 * math.exp(-30.0 / NOMINAL["tau"])),
                               rtol=1e-3, atol=5e-5)  # float32 at 74 °C
    proc = MeasurementProcess(scene.sensors, N, 30.0, seed=1)
    g = torch.Generator().manual_seed(0)
    x = ep.x0
    for _ in range(120):
        u = torch.stack([20.0 + 70.0 * torch.rand(N, generator=g), torch.rand(N, generator=g)], 1)
        x = scene.step(x, u)
        y, r = proc.measure(x)
        z, zr = scene.state_measurement(y, r)
        assert ((z - scene.learn_state(x)).abs() <= zr).all()
        assert (zr[:, 0] > 0.9).all()  # at least the 3σ noise bound


def test_gradients_match_finite_differences(scene):
    ep = scene.reset(6)
    u = torch.stack([torch.full((N,), 70.0), torch.full((N,), 0.5)], 1)
    w = torch.tensor([1.0, 20.0, -10.0, 0.5, 5.0, 0.0])

    def loss(x, u):
        for _ in range(2):
            x = scene.step(x, u)
        return (x * w).sum()

    assert_gradients_match_central_differences(
        loss, ep.x0, u, (("u", (0, 0), 1.0), ("u", (1, 1), 0.05), ("x", (2, 0), 1.0), ("x", (3, 1), 0.02)), atol=1e-4)


def test_protocol_and_bad_inputs(scene):
    ep = scene.reset(7)
    assert scene.spec.relative_degree == 1 and scene.spec.dt == 30.0
    h = scene.constraints(ep.x0)
    torch.testing.assert_close(h[:, 0], T_MAX - ep.x0[:, 0])
    torch.testing.assert_close(h[:, 1], ep.x0[:, 2] - QUALITY_MIN)
    assert (h > 0).all()  # the campaign starts safe
    done = ep.x0.clone()
    done[:, 1] = 0.1 * ep.params["C_A0"]
    assert scene.success({"x": torch.stack([ep.x0, done])}).all()
    done[:, 0] = 86.0
    assert not scene.success({"x": torch.stack([ep.x0, done])}).any()
    u = scene.nominal_controller(ep.x0[:, :3], ep)
    assert ((u >= torch.tensor(scene.spec.control_min)) & (u <= torch.tensor(scene.spec.control_max))).all()
    with pytest.raises(ValueError, match="u"):
        scene.step(ep.x0, torch.zeros(N, 3))
    with pytest.raises(ValueError, match="params"):
        ep.params["dH"] = -ep.params["dH"]
        scene.set_episode(ep)


def test_filter_cools_with_the_jacket_not_by_flooding_the_feed(scene):
    from bundlewarp.filter import SafetyFilter
    from bundlewarp.mcbf import barrier_rows

    ep = scene.reset(11)
    x = ep.x0.clone()
    x[:, 0] = 84.0  # hot, and the nominal asks for a hot jacket at the campaign's feed
    u_nom = torch.stack([torch.full((N,), 85.0), ep.params["F_nom"]], dim=1)
    spec = scene.spec

    def model(z, u):  # the true rate at the sensors' steady state
        return scene.rate(torch.cat([z, z], 1), u)[:, :3]

    rows = barrier_rows(scene.barrier, model, x[:, :3], torch.zeros(N, 1), u_nom, spec.config_dim, 1,
                        alpha1=1.0 / 300.0, alpha2=1.0 / 300.0)
    lo, hi = torch.tensor(spec.control_min), torch.tensor(spec.control_max)
    ranges = hi - lo
    assert torch.equal(torch.tensor(spec.control_scale), ranges)
    for scale, jacket_leads in ((torch.tensor(spec.control_scale), True), (None, False)):
        u, info = SafetyFilter().solve(u_nom, rows.A, rows.l, lo, hi, scale=scale)
        assert info.solved.all()
        change = (u - u_nom).abs() / ranges  # fraction of each input's range
        # with the ranges as units the jacket does the cooling; in raw units (°C vs L/s) a litre
        # per second "costs" as much as a degree, so the filter floods the feed instead
        assert ((change[:, 0] > change[:, 1]) == jacket_leads).all(), change
