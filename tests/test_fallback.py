"""Safe degradation: each scene's fallback action against its physics (hover, brake and hold,
the process scenes' safe-side inputs), the grid's no-information argument in numbers, and the
FallbackLayer's switching rules."""

import math

import pytest
import torch

from bundlewarp.filter import FAILED, SLACK, SOLVED
from bundlewarp.loop import Observation
from bundlewarp.safety import FallbackLayer, SafetyInfo, SafetyLayer
from bundlewarp.scenes.base import Scene


def observe(scene, z_hat, degraded=None, tube=None, env=None):
    """An observation whose estimate is ``z_hat`` (the tests hand in the true learned state), its
    radius the ``tube`` where one is given (a dead-reckoned state's radius is its tube), the
    environment ``env [N, 3K]`` known exactly (default one zero column)."""
    n = z_hat.shape[0]
    e = torch.zeros(n, 1) if env is None else env
    r = torch.zeros(n, max(1, e.shape[1] // 3))
    radius = torch.zeros_like(z_hat) if tube is None else tube[:, None].expand_as(z_hat).clone()
    return Observation(t=0, z_hat=z_hat, z_meas=z_hat, z_radius=radius, env=e,
                       env_radius=r, env_now=e, env_now_radius=r, goal=torch.zeros(n, 1), y=z_hat,
                       radius=torch.zeros_like(z_hat), degraded=degraded, tube=tube)


def fly(scene, x, steps, hold=False, env=None, estimate_error=None):
    """Fly the fallback from the true state for ``steps``; ``hold``: hold the start's estimate
    (the scene's ``fallback_hold`` memory from the first step on); ``env``: the environment the
    observations carry (see :func:`observe`); ``estimate_error [d]``: added to the true learned
    state to make the estimate."""
    xs, memory = [x], None
    on = torch.ones(x.shape[0], dtype=torch.bool)
    for i in range(steps):
        z = scene.learn_state(x)
        obs = observe(scene, z if estimate_error is None else z + estimate_error, env=env)
        if hold:
            memory = scene.fallback_hold(obs, memory, on if i == 0 else ~on, on)
        x = scene.step(x, scene.fallback_action(obs, memory))
        xs.append(x)
    return torch.stack(xs)


def test_base_scene_has_no_fallback_and_says_which():
    class Bare(Scene):
        pass
    bare = Bare()
    bare.spec = type("S", (), {"name": "bare"})()
    with pytest.raises(NotImplementedError, match="bare"):
        bare.fallback_action(None)


def test_quadrotor_hover_balances_gravity_and_speed_decays():
    from bundlewarp.scenes.quadrotor import GRAVITY, K_F, MASS, QuadrotorScene
    scene = QuadrotorScene(4, seed=0)
    ep = scene.reset(0)
    x = ep.x0.clone()
    x[:, 2] = 1.0  # mid-air, away from the floor
    x[:, 7:10] = 0.5 * torch.nn.functional.normalize(torch.randn(4, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    # at rest and level the hover command is the firmware's hover thrust m g
    rest = x.clone()
    rest[:, 7:10] = 0.0
    far = torch.full((4, 3), 5.0)  # the obstacle estimate, far away
    u0 = scene.fallback_action(observe(scene, scene.learn_state(rest), env=far))
    assert torch.equal(u0, torch.zeros_like(u0))
    omega = scene.rotor_command(rest, u0)
    torch.testing.assert_close(K_F * (omega ** 2).sum(1), torch.full((4,), MASS * GRAVITY), rtol=1e-3, atol=0)
    xs = fly(scene, x, 500, env=far)  # 1 s, velocity loop alone
    speed = xs[:, :, 7:10].norm(dim=2)
    assert (speed[-1] < 0.12).all(), speed[-1]
    assert (speed[-1] < 0.25 * speed[0]).all()
    # with the held position: back to it and at rest there (braking distance 0.5 v²/a + v/k_d)
    xs = fly(scene, x, 1000, hold=True, env=far)
    away = (xs[:, :, 0:3] - x[:, None, 0:3].transpose(0, 1)).norm(dim=2)
    assert (away.amax(0) < 0.5 * 0.5 ** 2 / 4.0 + 0.5 / 9.0 + 0.02).all(), away.amax(0)
    # offset: the thrust residual (≤ ~1.1 m/s²: mass, k_f ±5 %, g) over k_p = 25 1/s²
    assert (away[-1] < 0.05).all() and (xs[-1, :, 7:10].norm(dim=1) < 0.02).all()


def test_quadrotor_hold_climbs_clear_of_the_floor_band_and_stays_below_an_obstacle():
    """Held at take-off height (1 cm above the floor row) the hover climbs to ``ARENA_CLEARANCE +
    HOVER_SAG + r_z`` (with the height's radius r_z) and the true floor margin never goes
    negative; an obstacle above caps the climb under its safety zone grown by the sag."""
    from bundlewarp.scenes.quadrotor import ARENA_CLEARANCE, HOVER_SAG, QuadrotorScene
    scene = QuadrotorScene(4, seed=0)
    x = scene.reset(0).x0.clone()
    x[:, 2] = ARENA_CLEARANCE + 0.01
    z = scene.learn_state(x)
    far = torch.full((4, 3), 5.0)
    tube = torch.tensor([0.0, 0.05, 0.1, 0.2])
    p = scene.hold_point(observe(scene, z, tube=tube, env=far), z)
    torch.testing.assert_close(p[:, 2], ARENA_CLEARANCE + HOVER_SAG + tube)
    torch.testing.assert_close(p[:, :2], z[:, :2])
    above = z[:, 0:3] + torch.tensor([0.0, 0.0, 0.35])                 # 0.35 m straight above
    p = scene.hold_point(observe(scene, z, tube=tube, env=above), z)
    cap = above[:, 2] - (scene.obstacle_radius + scene.d_safe + HOVER_SAG)
    torch.testing.assert_close(p[:, 2], torch.minimum(ARENA_CLEARANCE + HOVER_SAG + tube, cap))
    xs = fly(scene, x, 1000, hold=True, env=far)
    floor = torch.stack([scene.constraints(xt) for xt in xs])[:, :, -1]   # the floor row
    assert (floor >= 0).all(), floor.amin(0)
    assert ((xs[-1, :, 2] - (ARENA_CLEARANCE + HOVER_SAG)).abs() < 0.05).all()


def test_quadrotor_hold_point_leaves_an_obstacles_grown_zone_sideways():
    """Held 3 cm outside an obstacle's safety zone, level with its centre or below it, the hold
    point moves horizontally (its height kept) to exactly ``HOLD_STANDOFF`` plus the estimate's
    radius outside it, straight away from the centre; a point already that far out stays."""
    from bundlewarp.scenes.quadrotor import HOLD_STANDOFF, QuadrotorScene
    scene = QuadrotorScene(3, seed=0)
    zone = scene.obstacle_radius + scene.d_safe
    centre = torch.tensor([[0.0, 0.0, 1.0]]).repeat(3, 1)
    side = torch.nn.functional.normalize(torch.tensor([[1.0, 2.0, 0.0], [-1.0, 0.5, -0.6], [0.3, -1.0, 0.0]]), dim=1)
    reach = torch.tensor([zone + 0.03, zone + 0.03, zone + HOLD_STANDOFF + 0.05])
    z = torch.cat([centre + side * reach[:, None], torch.zeros(3, 3)], 1)
    z[:, 2] = torch.maximum(z[:, 2], torch.tensor(0.5))                  # above the floor's hold altitude
    obs = observe(scene, z, env=centre)
    obs.env_radius = torch.full((3, 1), 0.01)
    p = scene.hold_point(obs, z)
    torch.testing.assert_close(p[:, 2], z[:, 2])
    dist = (p - centre).norm(dim=1)
    torch.testing.assert_close(dist[:2], torch.full((2,), zone + HOLD_STANDOFF + 0.01))
    away = torch.nn.functional.normalize(z[:2, 0:2] - centre[:2, 0:2], dim=1)
    torch.testing.assert_close(torch.nn.functional.normalize(p[:2, 0:2] - centre[:2, 0:2], dim=1), away)
    torch.testing.assert_close(p[2], z[2, 0:3])


def test_quadrotor_hold_point_stays_inside_the_walls_and_ignores_a_diverged_estimate():
    """A drone held between an obstacle and a wall is pushed toward the wall, but the hold point
    stops ``HOLD_STANDOFF`` inside the wall's row; an obstacle estimate with a NaN or infinite
    radius (a diverged estimate) moves the point nowhere sideways."""
    from bundlewarp.scenes.quadrotor import ARENA_CLEARANCE, ARENA_HALF, HOLD_STANDOFF, QuadrotorScene
    scene = QuadrotorScene(3, seed=0)
    centre = torch.tensor([[0.6, 0.0, 1.0]]).repeat(3, 1)
    z = torch.zeros(3, 6)
    z[:, 0:3] = torch.tensor([0.75, 0.0, 1.0])                             # 15 cm wall-side of the centre
    obs = observe(scene, z, env=centre)
    obs.env_radius = torch.tensor([[0.01], [math.nan], [math.inf]])
    p = scene.hold_point(obs, z)
    wall = ARENA_HALF - ARENA_CLEARANCE - HOLD_STANDOFF
    torch.testing.assert_close(p[0], torch.tensor([wall, 0.0, 1.0]))     # pushed, then held off the wall
    torch.testing.assert_close(p[1:], z[1:, 0:3])                          # diverged: not pushed


def test_quadrotor_hold_integral_removes_the_offset_of_a_biased_estimate():
    """An estimate reading the velocity c = 0.1 m/s and the position d = 2 cm off (what a late
    reading carried with a biased model reads): the PD alone would hold the body k_d c / k_p
    (3.6 cm) plus the thrust residual's sag off; the hold's integral drives the estimate to the
    hold point, latched from the same estimate, so the body settles where it entered, at rest."""
    from bundlewarp.scenes.quadrotor import QuadrotorScene
    scene = QuadrotorScene(4, seed=0)
    x = scene.reset(0).x0.clone()
    x[:, 2] = 1.0
    far = torch.full((4, 3), 5.0)
    c, d = torch.tensor([0.1, -0.1, 0.1]), torch.tensor([0.02, 0.02, -0.02])
    xs = fly(scene, x, 2500, hold=True, env=far, estimate_error=torch.cat([-d, -c]))
    pd_offset = scene.k_d * float(c.abs().max()) / scene.k_p
    final = xs[-1, :, 0:3] - x[:, 0:3]
    assert (final.norm(dim=1) < 0.2 * pd_offset).all(), final
    assert (xs[-1, :, 7:10].norm(dim=1) < 0.02).all()


def test_franka_brakes_and_holds_within_joint_limits_and_torques():
    from bundlewarp.scenes.franka import DOF, TAU_MAX, FrankaScene
    scene = FrankaScene(4, seed=0)
    ep = scene.reset(0)
    x = ep.x0.clone()
    g = torch.Generator().manual_seed(1)
    x[:, DOF:] = 0.5 * torch.sign(torch.randn(4, DOF, generator=g))
    tau = scene.fallback_action(observe(scene, scene.learn_state(x)))
    assert (tau.abs() <= torch.tensor(TAU_MAX) + 1e-5).all()
    xs = fly(scene, x, 60)  # 0.6 s, velocity loop alone: speeds fall 0.5 -> the payload's sag
    qd = xs[:, :, DOF:].abs().amax(dim=2)
    assert (qd[-1] < 0.05).all(), qd[-1]
    xs = fly(scene, x, 100, hold=True)  # 1 s holding the start
    qd = xs[:, :, DOF:].abs().amax(dim=2)
    assert (qd[-1] < 0.01).all(), qd[-1]
    joints = torch.stack([scene.constraints(xt)[:, :DOF] for xt in xs])
    assert (joints >= 0).all()
    # held: back within 10 mrad of the start (braking ran ≤ v/k_d = 0.025 rad past it)
    assert ((xs[-1, :, :DOF] - x[:, :DOF]).abs() < 0.01).all(), (xs[-1, :, :DOF] - x[:, :DOF]).abs().amax()


def test_reactor_full_cooling_no_feed_cools_and_keeps_quality():
    from bundlewarp.scenes.reactor import TARGET_CONVERSION, ReactorScene
    scene = ReactorScene(8, seed=0)
    ep = scene.reset(3)
    x = ep.x0.clone()
    x[:, 0] = x[:, 3] = 85.0  # at the runaway limit
    xs = fly(scene, x, 60)  # 30 min
    T, cb = xs[:, :, 0], xs[:, :, 2]
    assert (T[1:] < T[:-1]).all()
    assert (cb[1:] >= cb[:-1] - 1e-5).all()
    assert (torch.stack([scene.constraints(xt) for xt in xs[1:]]) >= 0).all()
    conv = torch.stack([scene.conversion(xt) for xt in xs])
    assert (conv[1:] >= conv[:-1] - 1e-5).all()
    assert (conv[-1] >= TARGET_CONVERSION).all()


def test_grid_fallback_restores_a_seen_step_and_no_blind_input_can():
    from bundlewarp.scenes.grid import D_RANGE, F_LIMIT, STEP_RANGE, GridScene
    scene = GridScene(8, seed=0)
    ep = scene.reset(0)
    xs = fly(scene, ep.x0.clone(), 600)  # 12 s, the step seen through the true state
    f = xs[1:, :, 4:8]
    assert (f.abs() <= F_LIMIT).all(), f.abs().amax()
    assert (f[-100:].abs() < 0.05).all()
    # blind (the estimate frozen at rest, every PMU gone before the step): the fallback holds
    # generation and the damping alone carries the step, ΔP / ΣD > 0.5 Hz for any step and world
    x = ep.x0.clone()
    rest = torch.zeros(8, 8)
    for _ in range(2500):  # 50 s: five of the slowest time constants ΣM/ΣD (≤ 720/60 s)
        x = scene.step(x, scene.fallback_action(observe(scene, rest)))
    steady = -ep.params["step"].sum(1) / ep.params["D"].sum(1)
    torch.testing.assert_close(x[:, 4:8], steady[:, None].expand(8, 4), rtol=0.03, atol=0.0)
    assert (steady.abs() > F_LIMIT).all()
    # the argument: band x damping (≤ 4·30 kW/Hz · 2·0.5 Hz = 120 kW of generation) < the steps' spread
    assert 4 * D_RANGE[1] * 2 * F_LIMIT < STEP_RANGE[1] - STEP_RANGE[0]


def test_building_fallback_holds_every_zone_in_the_comfort_band():
    from bundlewarp.scenes.building import BuildingScene
    scene = BuildingScene(8, seed=0)
    ep = scene.reset(0)
    xs = fly(scene, ep.x0.clone(), 1440)  # the day
    T = xs[:, :, 0:3]
    m = torch.stack([scene.constraints(xt) for xt in xs[1:]])
    occupied = torch.stack([scene.occupied(xt[:, 6]) for xt in xs[1:]])
    assert (m[occupied] >= 0).all()
    assert ((T[-1] - 23.0).abs() <= 1.7).all()


class Fixed(SafetyLayer):
    """A stand-in inner layer: returns ``u_nom`` with a set status."""

    def __init__(self, scene, status):
        super().__init__(scene)
        self.status = status

    def act(self, obs, u_nom):
        n = u_nom.shape[0]
        return u_nom, SafetyInfo(self.status, torch.zeros(n), torch.zeros(n, 2))

    def reset(self, episode):
        pass


def test_fallback_layer_switches_degraded_uncertified_or_past_the_tube():
    from bundlewarp.scenes.reactor import ReactorScene
    scene = ReactorScene(6, seed=0)
    z = scene.learn_state(scene.reset(0).x0)
    status = torch.tensor([SOLVED, SLACK, FAILED, SOLVED, SLACK, SOLVED], dtype=torch.int8)
    degraded = torch.tensor([True, True, True, True, False, False])
    tube = torch.tensor([0.0, 0.0, 0.0, 2.0, 0.0, 2.0])
    u_nom = torch.tensor([[60.0, 0.4]]).repeat(6, 1)
    layer = FallbackLayer(Fixed(scene, status), scene)
    assert layer.tube_limit == scene.FALLBACK_TUBE == 1.0
    layer.reset(None)
    u, info = layer.act(observe(scene, z, degraded, tube), u_nom)
    expected = torch.tensor([False, True, True, True, False, True])
    # the hold point is latched on entry and kept while in fallback
    torch.testing.assert_close(layer.hold, z)
    u, info = layer.act(observe(scene, z + 1.0, degraded, tube), u_nom)
    torch.testing.assert_close(layer.hold[expected], z[expected])
    torch.testing.assert_close(layer.hold[~expected], z[~expected])
    assert torch.equal(info.fallback, expected)
    torch.testing.assert_close(u[expected], torch.tensor([[20.0, 0.0]]).repeat(4, 1))
    torch.testing.assert_close(u[~expected], u_nom[~expected])
    # a scene that opts in falls back on every uncertified step, fault or none
    scene.FALLBACK_ON_INFEASIBLE = True
    try:
        _, info = FallbackLayer(Fixed(scene, status), scene).act(observe(scene, z, degraded, tube), u_nom)
    finally:
        del scene.FALLBACK_ON_INFEASIBLE
    assert torch.equal(info.fallback, torch.tensor([False, True, True, True, True, True]))
    # no filter (status −1): only the tube rule applies
    _, info = FallbackLayer(Fixed(scene, torch.full((6,), -1, dtype=torch.int8)), scene).act(
        observe(scene, z, degraded, tube), u_nom)
    assert torch.equal(info.fallback, torch.tensor([False, False, False, True, False, True]))
    for bad in (0.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="tube_limit"):
            FallbackLayer(Fixed(scene, status), scene, tube_limit=bad)


def test_fallback_layer_hands_the_last_applied_control_to_a_scene_that_takes_it():
    from bundlewarp.scenes.reactor import ReactorScene

    class Keeps(ReactorScene):
        FALLBACK_TAKES_LAST = FALLBACK_ON_INFEASIBLE = True

        def fallback_action(self, obs, hold=None, last=None):
            return last + torch.tensor([20.0, 0.0])  # inside the input bounds ([20, 90], [0, 1])

    scene = Keeps(3, seed=0)
    z = scene.learn_state(scene.reset(0).x0)
    status = torch.tensor([SOLVED, SOLVED, SOLVED], dtype=torch.int8)
    inner = Fixed(scene, status)
    layer = FallbackLayer(inner, scene)
    layer.reset(None)
    steps = [torch.tensor([[21.0, 0.1], [22.0, 0.2], [23.0, 0.3]]) + torch.tensor([k, 0.1 * k]) for k in (0.0, 1.0, 2.0)]
    plans = ([SOLVED, SLACK, SOLVED], [SLACK, SLACK, SOLVED], [SLACK, SLACK, SLACK])
    applied = []
    for u_nom, st in zip(steps, plans):
        inner.status = torch.tensor(st, dtype=torch.int8)
        u, info = layer.act(observe(scene, z), u_nom)
        applied.append(u)
    # world 1 falls back from the first step (nothing applied before: zeros), world 0 from the
    # second (the first step's control latched), world 2 from the third (the second's)
    shift = torch.tensor([20.0, 0.0])
    torch.testing.assert_close(applied[2][1], torch.tensor([20.0, 0.0]))   # zeros latched, then clamped
    torch.testing.assert_close(applied[1][0], steps[0][0] + shift)
    torch.testing.assert_close(applied[2][0], steps[0][0] + shift)   # latched, not the later input
    torch.testing.assert_close(applied[2][2], steps[1][2] + shift)


def test_an_overflowing_tube_falls_back_and_never_reaches_the_inner_layer():
    from bundlewarp.scenes.reactor import ReactorScene
    scene = ReactorScene(3, seed=0)
    z = scene.learn_state(scene.reset(0).x0)
    seen = {}

    class Spy(Fixed):
        def act(self, obs, u_nom):
            seen["radius"] = obs.z_radius
            return super().act(obs, u_nom)

    # world 0: tube overflowed; world 1: at the limit; world 2: not flagged but a radius overflowed
    # (a dropped reading's dead reckoning); world 3: healthy
    obs = observe(scene, torch.cat([z, z[:1]]), torch.tensor([True, True, False, False]),
                  torch.tensor([float("inf"), 1.0, 0.0, 0.0]))
    obs.z_radius = torch.tensor([[float("inf")] * 3, [1.0] * 3, [0.1, float("inf"), 0.1], [0.1] * 3])
    scene4 = ReactorScene(4, seed=0)
    _, info = FallbackLayer(Spy(scene4, torch.zeros(4, dtype=torch.int8)), scene4).act(obs, torch.zeros(4, 2))
    assert torch.equal(info.fallback, torch.tensor([True, False, True, False]))
    assert torch.isfinite(seen["radius"]).all()
    torch.testing.assert_close(seen["radius"][[1, 3]], obs.z_radius[[1, 3]])
    # a reading dropped this step (tube > 0, no block isolated) counts as degraded for certification
    obs = observe(scene4, torch.cat([z, z[:1]]), torch.zeros(4, dtype=torch.bool), torch.tensor([0.2, 0.0, 0.2, 0.0]))
    slack = torch.tensor([SLACK, SLACK, SOLVED, SOLVED], dtype=torch.int8)
    _, info = FallbackLayer(Fixed(scene4, slack), scene4).act(obs, torch.zeros(4, 2))
    assert torch.equal(info.fallback, torch.tensor([True, False, False, False]))


def test_safety_info_fallback_defaults_to_false():
    info = SafetyInfo(torch.zeros(3, dtype=torch.int8), torch.zeros(3), torch.zeros(3, 1))
    assert info.fallback.dtype == torch.bool and not info.fallback.any()


def test_run_episode_monitors_records_and_falls_back_on_a_stuck_sensor():
    from point_scene import PointScene

    from bundlewarp.experiments.episode import run_episode
    from bundlewarp.experiments.methods import get_method
    from bundlewarp.metrics import monitor_metrics
    from bundlewarp.sensors import Failure

    scene = PointScene(16, seed=0)
    recs = {}
    for name in ("mcbf", "mcbf-nomon"):
        ep = scene.reset(0)
        fault = Failure(when=0.5, mode="stuck", relative=True)
        recs[name] = run_episode(scene, ep, get_method(name), scene.true_model, torch.full((6,), 1e-3), seed=0,
                                 faults=[fault], steps=150, progress=False, model_error=torch.full((6,), 0.05))
    rec = recs["mcbf"]
    assert rec["fallback"].shape == rec["status"].shape and rec["fallback"].dtype == torch.bool
    torch.testing.assert_close(rec["fault_onset"], torch.full((16, 3), 0.5))  # every block is sensed
    mon = monitor_metrics(rec["monitor_first_detection"], rec["fault_onset"], rec["fallback"], scene.spec.dt)
    assert not mon["false_alarm"].any()
    assert (mon["detect_latency"] >= 0).all() and (mon["detect_latency"] <= 0.1).all(), mon["detect_latency"]
    assert not recs["mcbf-nomon"]["fallback"].any() and "monitor_first_detection" not in recs["mcbf-nomon"]
    assert (rec["h"][1:] >= 0).all()
