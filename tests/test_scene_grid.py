"""Grid scene: the start is an equilibrium, power balance (centre of inertia), the load step's
steady frequency in closed form, monotone response to ramps, the delay exact in steps, the delay
Smith predictor (exact with the nominal constants, its bound covering the error), gradients vs finite differences, protocol and bad inputs."""

import pytest
import torch

from bundlewarp.scenes.grid import DELAY_STEPS, DT, ECONOMIC_RAMP, F_LIMIT, GridScene
from bundlewarp.sensors import MeasurementProcess
from gradcheck import assert_gradients_match_central_differences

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


def test_delay_is_exact_in_steps_and_the_command_history_is_reported(scene):
    ep = scene.reset(5)
    proc = MeasurementProcess(scene.sensors, N, DT, seed=0, nominal_noise=False)
    g = torch.Generator().manual_seed(5)
    x, zs, ys, us = ep.x0, [], [], []
    for _ in range(120):
        zs.append(scene.learn_state(x))
        ys.append(proc.measure(x)[0])
        u = scene.nominal_controller(scene.learn_state(x), ep) + 60.0 * torch.randn(N, 4, generator=g)
        us.append(scene.clamp_control(u))
        x = scene.step(x, u)
    assert (torch.stack(us).abs() == 50.0).any()  # some commands were clamped: the history holds what was applied
    for k in range(DELAY_STEPS, 120):
        torch.testing.assert_close(ys[k][:, :8], zs[k - DELAY_STEPS], rtol=0, atol=1e-6)
        for lag in range(DELAY_STEPS):
            torch.testing.assert_close(ys[k][:, 8 + 4 * lag:12 + 4 * lag], us[k - 1 - lag], rtol=0, atol=0)
    r = proc.measure(x)[1]
    assert (r[:, 8:] == 0).all() and (r[:, :4] == 0.03).all()


def _smith_run(scene, ep, steps, seed, noise=True):
    """Errors ``|z_meas − z|`` and radii ``[T, N, 8]`` of the Smith predictor on the installed
    episode ``ep`` under the nominal controller plus random ramps (σ 20 kW/s), and the mask
    ``[T, N]`` of the steps whose 100-ms window holds no load change (and t ≥ 100 ms: the start's
    zero history is an equilibrium only of the drawn constants, not of those ``_install`` sets)."""
    first_on = torch.round(ep.params["t_step"] / DT).long()  # first state whose z has the load
    proc = MeasurementProcess(scene.sensors, N, DT, seed=seed + 100, nominal_noise=noise)
    g = torch.Generator().manual_seed(seed)
    x, errs, rads, ok = ep.x0, [], [], []
    for t in range(steps):
        z_meas, z_radius = scene.state_measurement(*proc.measure(x))
        errs.append((z_meas - scene.learn_state(x)).abs())
        rads.append(z_radius)
        ok.append(~((t >= first_on) & (t < first_on + DELAY_STEPS)) & (t >= DELAY_STEPS))
        x = scene.step(x, scene.nominal_controller(z_meas, ep) + 20.0 * torch.randn(N, 4, generator=g))
    return torch.stack(errs), torch.stack(rads), torch.stack(ok)


def _install(scene, seed, H, D, B):
    ep = scene.reset(seed)
    ep.params["H"], ep.params["D"], ep.params["B"] = (torch.as_tensor(v).float().expand(N, 4).clone() for v in (H, D, B))
    scene.set_episode(ep)
    return ep


def test_smith_predictor_is_exact_with_the_nominal_constants_and_no_noise(scene):
    ep = _install(scene, 9, 4.5, 22.5, 1150.0)
    errs, rads, ok = _smith_run(scene, ep, 200, seed=9, noise=False)
    assert errs[ok].max() < 2e-3  # float32 angles and RK4 at 2 ms vs the matrix exponential
    assert errs[~ok].max() > 0.1  # a load step inside the window is not seen (excluded from the bound)


def test_smith_bound_covers_the_true_error_at_every_step_outside_the_load_step_window(scene):
    for seed in (10, 11, 12):
        ep = scene.reset(seed)
        errs, rads, ok = _smith_run(scene, ep, 250, seed)
        assert ok.float().mean() > 0.95
        assert (errs[ok] <= rads[ok]).all(), (seed, (errs[ok] / rads[ok]).max(0).values)
    # the corners of the ranges, where the nominal model is furthest off
    ep = _install(scene, 13, [3.0, 6.0, 3.0, 6.0], [15.0, 30.0, 30.0, 15.0], [1500.0, 800.0, 1500.0, 800.0])
    errs, rads, ok = _smith_run(scene, ep, 250, seed=13)
    assert (errs[ok] <= rads[ok]).all(), (errs[ok] / rads[ok]).max(0).values
    # the estimator's radius is the noise part |Φ⁵| 3σ only: frequency ≈ 3σ_f + τ 3σ_R, RoCoF ≥ 3σ_R
    er = scene.estimator_radius(rads[-1])
    assert (er <= rads[-1]).all() and (er[:, :4] > 0.04).all() and (er[:, 4:] >= 0.15).all()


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

    assert_gradients_match_central_differences(
        loss, x0, u, (("u", (0, 0), 5.0), ("u", (2, 3), 5.0), ("x", (1, 4), 0.05), ("x", (3, 0), 0.05)), atol=1e-3)


def test_protocol_and_bad_inputs(scene):
    ep = scene.reset(7)
    spec = scene.spec
    assert spec.relative_degree == 2 and 2 * spec.config_dim == spec.learn_dim == 8
    assert spec.state_dim == 77 and spec.measurement_dim == 28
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
    assert torch.equal(u, torch.full((N, 4), ECONOMIC_RAMP))  # the dispatch's rate, not the emergency one
    with pytest.raises(ValueError, match="x"):
        scene.step(ep.x0[:, :17], torch.zeros(N, 4))
    with pytest.raises(ValueError, match="params"):
        ep.params["H"] = -ep.params["H"]
        scene.set_episode(ep)


def test_dynamics_prior_is_the_swing_equation_at_the_mid_constants(scene):
    ep = scene.reset(8)
    p = ep.params
    p["H"], p["D"], p["B"] = torch.full((N, 4), 4.5), torch.full((N, 4), 22.5), torch.full((N, 4), 1150.0)
    scene.set_episode(ep)
    g = torch.Generator().manual_seed(1)
    x = ep.x0.clone()
    x[:, 0:4] += 0.02 * torch.randn(N, 4, generator=g)
    x[:, 4:8] += 0.1 * torch.randn(N, 4, generator=g)
    u = 40.0 * torch.rand(N, 4, generator=g) - 20.0
    z0, z1 = scene.learn_state(x), scene.learn_state(scene.step(x, u))
    prior = scene.dynamics_prior()
    # the prior is linear, so its mean over the step is its value at the mean state (trapezoid)
    torch.testing.assert_close(prior(0.5 * (z0 + z1), u), (z1 - z0) / DT, rtol=2e-2, atol=2e-2)
    assert not any(t.requires_grad for t in prior.parameters())


def _nadir(sizes, corner, control):
    """Lowest node frequency (Hz) over 5 s after load steps of ``sizes`` (kW) at node 0 at 1 s,
    with the constants ``corner = (H, D, B)`` at every node and ``control(scene, k, x) -> u``."""
    n = len(sizes)
    scene = GridScene(n, seed=0)
    ep = scene.reset(0)
    H, D, B = corner
    size = torch.tensor(sizes)
    ep.params.update(H=torch.full((n, 4), H), D=torch.full((n, 4), D), B=torch.full((n, 4), B),
                     step=torch.nn.functional.one_hot(torch.zeros(n, dtype=torch.long), 4).float() * size[:, None],
                     t_step=torch.full((n,), 1.0))
    x = ep.x0.clone()
    x[:, 0:4] = 0.0
    x[:, 8:12] = 0.0
    scene.set_episode(ep)
    nadir = torch.zeros(n)
    for k in range(int(round(6.0 / DT))):
        x = scene.step(x, control(scene, k, x))
        nadir = torch.minimum(nadir, x[:, 4:8].min(1).values)
    return nadir


def _emergency_ramp_once_seen(scene, k, x):
    """+50 kW/s at every generator from the moment the step is seen (100 ms + one period)."""
    seen = k * DT >= 1.0 + (DELAY_STEPS + 1) * DT - 1e-9
    return torch.full((x.shape[0], 4), 50.0 if seen else 0.0)


def test_the_largest_load_step_is_recoverable_within_the_band_and_only_just():
    from bundlewarp.scenes.grid import B_RANGE, D_RANGE, H_RANGE, STEP_RANGE
    # the ranges' worst corner (least inertia, damping and coupling): the largest step is held,
    # a step 40 % larger is not, whatever the control (+50 kW/s everywhere is the most it can do)
    nadir = _nadir([STEP_RANGE[1], 1.4 * STEP_RANGE[1]], (H_RANGE[0], D_RANGE[0], B_RANGE[0]), _emergency_ramp_once_seen)
    assert -F_LIMIT < nadir[0] < -0.9 * F_LIMIT
    assert nadir[1] < -F_LIMIT
    # the nominal dispatch (economic ramp), even on the true, undelayed state, does not hold it
    nominal = _nadir([STEP_RANGE[1]], (H_RANGE[0], D_RANGE[0], B_RANGE[0]),
                     lambda scene, k, x: scene.nominal_controller(scene.learn_state(x), scene.episode))
    assert nominal[0] < -F_LIMIT


def test_learned_model_follows_the_generator_wiring(scene):
    from bundlewarp.dynamics import NeuralODE
    mask = scene.input_structure()
    model = NeuralODE(8, 4, hidden=(8,), prior=scene.dynamics_prior(), control_affine=True, input_mask=mask)
    z = torch.randn(3, 8, generator=torch.Generator().manual_seed(0))
    J = model.control_jacobian(z, torch.zeros(3, 4))
    assert J[:, :4].abs().max() == 0.0  # Δḟ = RoCoF: no input enters
    off = ~torch.eye(4, dtype=torch.bool)
    assert J[:, 4:][:, off].abs().max() == 0.0  # generator i's ramp moves only node i
    assert (J[:, 4:].diagonal(dim1=1, dim2=2) != 0).all()
