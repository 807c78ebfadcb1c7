"""Grid scene: the start is an equilibrium, power balance (centre of inertia), the load step's
steady frequency in closed form, monotone response to ramps, the delay exact in steps, the delay
bound on the protocol, gradients vs finite differences, protocol and bad inputs."""

import pytest
import torch

from bundlewarp.scenes.grid import DELAY_STEPS, DT, F_LIMIT, GridScene
from bundlewarp.sensors import MeasurementProcess

N = 4


@pytest.fixture(scope="module")
def scene():
    return GridScene(N, seed=0)


def _roll(scene, x, u, steps):
    xs = [x]
    for _ in range(steps):
        x = scene.step(x, u)
        xs.append(x)
    return torch.stack(xs)


def test_start_is_a_synchronous_equilibrium(scene):
    ep = scene.reset(1)
    assert (ep.params["t_step"] >= 1.0).all()
    X = _roll(scene, ep.x0, torch.zeros(N, 4), 40)  # 0.8 s, before any load step
    torch.testing.assert_close(X[-1, :, :16], ep.x0[:, :16], rtol=0, atol=1e-4)
    assert X[:, :, 4:8].abs().max() < 1e-4


def test_power_balance_of_the_centre_of_inertia(scene):
    ep = scene.reset(2)
    p = ep.params
    g = torch.Generator().manual_seed(0)
    x = ep.x0.clone()
    x[:, 0:4] += 0.05 * torch.randn(N, 4, generator=g)
    x[:, 4:8] += 0.1 * torch.randn(N, 4, generator=g)
    # Σ (2 H S / f0) RoCoF = Σ (P_m − P_L − D Δf): the line flows cancel
    m = 2.0 * p["H"] * p["S"][:, None] / p["f0"][:, None]
    lhs = (m * scene.rocof(x)).sum(1)
    rhs = (x[:, 8:12] - x[:, 12:16] - p["D"] * x[:, 4:8]).sum(1)
    torch.testing.assert_close(lhs, rhs, rtol=1e-4, atol=1e-3)
    # and the kernel integrates it: Σ m Δf changes by ∫ Σ(P_m − P_L − D Δf) dt (trapezoid, one step)
    x1 = scene.step(x, torch.zeros(N, 4))
    rhs1 = (x1[:, 8:12] - x1[:, 12:16] - p["D"] * x1[:, 4:8]).sum(1)
    change = (m * (x1[:, 4:8] - x[:, 4:8])).sum(1)
    torch.testing.assert_close(change, 0.5 * DT * (rhs + rhs1), rtol=2e-2, atol=1e-3)


def test_load_step_settles_at_the_damping_frequency_in_closed_form(scene):
    ep = scene.reset(3)
    p = ep.params
    X = _roll(scene, ep.x0, torch.zeros(N, 4), 7500)  # 150 s ≫ M/ΣD (≤ 16 s), no secondary control
    size = p["step"].sum(1)
    torch.testing.assert_close(X[-1, :, 4:8], (-size / p["D"].sum(1))[:, None].expand(N, 4), rtol=5e-3, atol=3e-3)  # float32 angles reach ~4000 rad
    on = X[:, :, 12:16].sum(2) > 0
    first = on.float().argmax(0)  # first state with the load on
    torch.testing.assert_close(first.float() * DT, torch.round(p["t_step"] / DT) * DT + DT, rtol=0, atol=1e-4)


def test_ramping_up_raises_frequency_monotonically(scene):
    ep = scene.reset(4)
    lo = _roll(scene, ep.x0, torch.zeros(N, 4), 25)
    hi = _roll(scene, ep.x0, torch.full((N, 4), 50.0), 25)
    assert (hi[1:, :, 4:8].mean(2) > lo[1:, :, 4:8].mean(2)).all()
    torch.testing.assert_close(hi[-1, :, 8:12] - lo[-1, :, 8:12], torch.full((N, 4), 25.0), rtol=1e-5, atol=1e-3)


def test_delay_is_exact_in_steps_and_its_bound_covers_the_protocol(scene):
    ep = scene.reset(5)
    proc = MeasurementProcess(scene.sensors, N, DT, seed=0, nominal_noise=False)
    x, zs, ys = ep.x0, [], []
    for _ in range(200):
        zs.append(scene.learn_state(x))
        ys.append(proc.measure(x)[0])
        x = scene.step(x, scene.nominal_controller(scene.learn_state(x), ep))
    for k in range(DELAY_STEPS, 200):
        torch.testing.assert_close(ys[k], zs[k - DELAY_STEPS], rtol=0, atol=1e-6)
    # the extrapolated, noisy reading lies within z_radius at (nearly) every step of a protocol run
    proc = MeasurementProcess(scene.sensors, N, DT, seed=1)
    x, covered, total = ep.x0, 0, 0
    for _ in range(300):
        y, r = proc.measure(x)
        z_meas, z_radius = scene.state_measurement(y, r)
        covered += int(((z_meas - scene.learn_state(x)).abs() <= z_radius).all(1).sum())
        total += N
        x = scene.step(x, scene.nominal_controller(z_meas, ep))
    assert covered >= 0.98 * total


def test_gradients_match_finite_differences(scene):
    ep = scene.reset(6)
    x0 = ep.x0.clone()
    x0[:, 4:8] = torch.tensor([0.1, -0.05, 0.02, 0.0])
    u = torch.tensor([[20.0, -10.0, 5.0, 0.0]]).repeat(N, 1)
    w = torch.linspace(-1.0, 1.0, scene.spec.state_dim)

    def loss(x, u):
        for _ in range(3):
            x = scene.step(x, u)
        return (x * w).sum()

    xg, ug = x0.clone().requires_grad_(True), u.clone().requires_grad_(True)
    loss(xg, ug).backward()
    assert ug.grad.abs().sum() > 0 and xg.grad.abs().sum() > 0
    for name, idx, eps in (("u", (0, 0), 5.0), ("u", (2, 3), 5.0), ("x", (1, 4), 0.05), ("x", (3, 0), 0.05)):
        base = u if name == "u" else x0
        grad = ug.grad if name == "u" else xg.grad
        plus, minus = base.clone(), base.clone()
        plus[idx] += eps
        minus[idx] -= eps
        fd = ((loss(x0, plus) - loss(x0, minus)) if name == "u" else (loss(plus, u) - loss(minus, u))) / (2 * eps)
        assert abs(fd.item() - grad[idx].item()) <= 2e-2 * abs(fd.item()) + 1e-3, (name, idx, fd.item(), grad[idx].item())


def test_protocol_and_bad_inputs(scene):
    ep = scene.reset(7)
    spec = scene.spec
    assert spec.relative_degree == 2 and 2 * spec.config_dim == spec.learn_dim == 8
    assert torch.equal(scene.constraints(ep.x0), torch.full((N, 8), F_LIMIT))
    x = ep.x0.clone()
    rec = {"x": torch.stack([x] * 200)}
    assert scene.success(rec).all()
    rec["x"][50, :, 5] = -0.6
    assert not scene.success(rec).any()
    rec["x"][50, :, 5] = 0.0
    rec["x"][-1, :, 5] = 0.1  # not restored at the end
    assert not scene.success(rec).any()
    u = scene.nominal_controller(torch.cat([torch.full((N, 4), -0.3), torch.zeros(N, 4)], 1), ep)
    assert (u > 0).all() and (u <= 50.0).all()
    with pytest.raises(ValueError, match="x"):
        scene.step(ep.x0[:, :17], torch.zeros(N, 4))
    with pytest.raises(ValueError, match="params"):
        ep.params["H"] = -ep.params["H"]
        scene.set_episode(ep)
