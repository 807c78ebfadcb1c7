"""Worm scene: protocol sampling, learned state, sensors and their bounds, the capsule barrier is
conservative w.r.t. the true nearest-particle clearance, the gait crawls forward, bad inputs."""

import math

import pytest
import torch

from bundlewarp.scenes import make
from bundlewarp.scenes.base import Episode
from bundlewarp.scenes.worm import GOAL_BOX, GOAL_DISTANCE, MPM_DT, OBSTACLE_AHEAD, WormScene, muscle_groups, worm_body
from bundlewarp.sensors import MeasurementProcess
from bundlewarp.training.jacobian import central_jacobians, tape_jacobians


@pytest.fixture(scope="module")
def scene():
    return make("worm", 6, "cpu", seed=0, resolution="quick")


def test_body_and_groups():
    b = worm_body(0.01)
    assert 3400 <= len(b["pos"]) <= 3800  # paper scale ~3 700 particles
    ext = b["pos"].max(0) - b["pos"].min(0)
    assert ext[0] == pytest.approx(0.49, abs=0.01) and ext[2] == pytest.approx(0.09, abs=0.01)
    assert set(b["group"].tolist()) == {0, 1, 2, 3}
    fore = b["pos"][b["group"] == 0][:, 0].mean() > b["pos"][b["group"] == 1][:, 0].mean()
    upper = b["pos"][b["group"] == 0][:, 2].mean() > b["pos"][b["group"] == 2][:, 2].mean()
    assert fore and upper


def test_protocol(scene):
    ep = scene.reset(3)
    z = scene.learn_state(ep.x0)
    d = (ep.goal[:, :2] - z[:, :2]).norm(dim=1)
    assert ((d >= GOAL_DISTANCE[0] - 1e-4) & (d <= GOAL_DISTANCE[1] + 1e-4)).all()
    assert (z[:, :2].abs() <= 0.2 + 1e-4).all() and (ep.goal[:, :2].abs() <= GOAL_BOX + 1e-5).all()
    along = ((ep.obstacles[:, 0, :2] - z[:, :2]) * (ep.goal[:, :2] - z[:, :2])).sum(1) / d
    assert ((along > OBSTACLE_AHEAD[0] - 1e-4) & (along < OBSTACLE_AHEAD[1] + 1e-4)).all()
    for k in ("mu", "lam"):
        nominal = scene.mu0 if k == "mu" else scene.lam0
        assert ((ep.params[k] / nominal - 1).abs() <= 0.1 + 1e-6).all()
    assert ((ep.params["muscle"] / scene.muscle0 - 1).abs() <= 0.05 + 1e-6).all()
    assert (scene.constraints(ep.x0) > 0).all()


MIXED_U = torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, -1.0], [0.6, 0.5], [0.0, 0.0], [0.8, -1.0]])


def test_gait_crawls_forward_and_barrier_is_conservative(scene):
    """The capsule rows never exceed the true nearest-particle clearance, and the arena rows never
    exceed the true wall margin (the body's extent about its centre stays within the rest body's
    support plus the slack), for straight, turning, slow and idle crawling."""
    ep = scene.reset(1)
    x = ep.x0
    z0 = scene.learn_state(x)
    gen = torch.Generator().manual_seed(0)
    worst_obstacle = worst_wall = math.inf
    for _ in range(8):
        x = scene.step(x, MIXED_U)  # straight, turning both ways, slow, idle
        z = scene.learn_state(x)
        X = scene.particles(x)
        # 16 obstacles around the body (one block each): true clearance >= capsule barrier
        ang = 2 * math.pi * torch.rand(6, 16, generator=gen)
        rad = 0.15 + 0.3 * torch.rand(6, 16, generator=gen)
        c = torch.stack([z[:, 0:1] + rad * torch.cos(ang), z[:, 1:2] + rad * torch.sin(ang)], -1)  # [6, 16, 2]
        b = scene.barrier(z, c.reshape(6, 32))
        assert b.shape == (6, 16 + 2)
        c3 = torch.cat([c, torch.full((6, 16, 1), 0.07)], -1)
        d = (X[:, None] - c3[:, :, None]).norm(dim=-1).min(2).values - 0.07 - 0.03
        worst_obstacle = min(worst_obstacle, float((d - b[:, :16]).min()))
        # walls: with the centre at the origin the row is 1 − (extent bound); the true extent about the centre
        centred = z.clone()
        centred[:, :2] = 0.0
        bound = 1.0 - scene.barrier(centred, c.reshape(6, 32))[:, 16:]                      # [6, 2]
        extent = (X[..., :2] - z[:, None, :2]).abs().max(1).values                             # [6, 2]
        worst_wall = min(worst_wall, float((bound - extent).min()))
        torch.testing.assert_close(scene.constraints(x)[:, 1:], 1.0 - X[..., :2].abs().max(1).values)
    assert worst_obstacle >= 0.0 and worst_wall >= 0.0, (worst_obstacle, worst_wall)
    heading = torch.stack([torch.cos(z0[:, 2]), torch.sin(z0[:, 2])], 1)
    advance = ((z[:, :2] - z0[:, :2]) * heading).sum(1)
    assert advance[:3].mean() > 0.02  # m in 1.28 s (measured speeds 0.03-0.11 m/s)


def test_sensor_bounds_and_environment_estimate(scene):
    ep = scene.reset(2)
    s = scene.sensors
    proc = MeasurementProcess(s, 6, scene.spec.dt, seed=0)
    x = ep.x0
    for _ in range(5):  # the planar estimate must contain the centre at every step, for every control
        x = scene.step(x, MIXED_U)
        y, radius = proc.measure(x)
        true_r = s.radius(x)
        assert (radius >= true_r - 1e-7).all()
        clean = s.h(x)
        for name in s.VISUAL:
            sl = s.block_slice(f"{name}_0")
            assert ((y[:, sl] - clean[:, sl]).norm(dim=1) <= true_r[:, sl.start] + 1e-6).all()
        z_meas, z_radius = scene.state_measurement(y, radius)
        env, env_radius = scene.environment_estimate(y, radius, z_meas)
        assert env.shape == (6, 2) and env_radius.shape == (6, 1) and (env_radius < 0.05).all()  # side mounts: 3.5 cm + noise
        assert ((env - ep.obstacles[:, 0, :2]).norm(dim=1) <= env_radius[:, 0]).all()


def test_gait_prior_steady_crawl_and_equivariance(scene):
    """The prior's steady state (v̇ = 0) at drive 1 is the simulated mean crawl speed; it is
    affine in u and SE(2)-equivariant."""
    ep = scene.reset(4)
    x = ep.x0
    u = torch.tensor([[1.0, 0.0]]).expand(6, 2).contiguous()
    speeds = []
    for k in range(6):
        x = scene.step(x, u)
        if k >= 2:  # after the start-up transient
            z = scene.learn_state(x)
            e = torch.stack([torch.cos(z[:, 2]), torch.sin(z[:, 2])], 1)
            speeds.append((z[:, 3:5] * e).sum(1))
    prior = scene.dynamics_prior()
    zs = z.clone()
    zs[:, 3:5] = prior.speed * e  # at the prior's steady crawl
    zs[:, 5] = 0.0
    torch.testing.assert_close(prior(zs, u)[:, 3:6], torch.zeros(6, 3), atol=1e-6, rtol=0)
    assert prior.speed == pytest.approx(float(torch.stack(speeds).mean()), rel=0.3)  # measured 0.09-0.11 m/s
    u2 = torch.tensor([[0.3, -0.4]]).expand(6, 2)
    torch.testing.assert_close(prior(z, 0.5 * (u + u2)), 0.5 * (prior(z, u) + prior(z, u2)), atol=1e-6, rtol=1e-5)
    a = 0.7
    c, s_ = math.cos(a), math.sin(a)
    zr = z.clone()
    zr[:, 0], zr[:, 1] = c * z[:, 0] - s_ * z[:, 1], s_ * z[:, 0] + c * z[:, 1]
    zr[:, 3], zr[:, 4] = c * z[:, 3] - s_ * z[:, 4], s_ * z[:, 3] + c * z[:, 4]
    zr[:, 2] = z[:, 2] + a
    f, fr = prior(z, u), prior(zr, u)
    torch.testing.assert_close(fr[:, 3], c * f[:, 3] - s_ * f[:, 4], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(fr[:, 5], f[:, 5], atol=1e-5, rtol=1e-4)


def test_bad_inputs(scene):
    with pytest.raises(ValueError, match="resolution"):
        WormScene(1, resolution="fine")
    with pytest.raises(ValueError, match="control_dt"):
        WormScene(1, control_dt=3e-4)
    with pytest.raises(ValueError, match="u"):
        scene.step(scene.episode.x0, torch.zeros(6, 3))
    x = scene.episode.x0.clone()
    x[0, 7] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        scene.step(x, torch.zeros(6, 2))
    assert scene.spec.relative_degree == 2 and scene.spec.dt == pytest.approx(320 * MPM_DT)


def test_lateral8_groups_split_paper4_by_side():
    b = worm_body(0.025)  # odd lattice width: a midline column
    g, mix = muscle_groups(b, "lateral8")
    g4, mix4 = muscle_groups(b, "paper4")
    assert mix.shape == (8, 12) and mix4.shape == (4, 4)
    y = b["pos"][:, 1]
    assert (g[y > 1e-6] < 4).all() and ((g[y < -1e-6] >= 4) & (g[y < -1e-6] < 8)).all()
    assert (g[abs(y) < 1e-6] >= 8).all() and (g % 4 == g4).all()
    torch.testing.assert_close(torch.tensor(mix.sum(0)), torch.ones(12))  # every solver group fully driven
    with pytest.raises(ValueError, match="muscle_layout"):
        WormScene(1, muscle_layout="paper6")


def test_steer_sign_sets_yaw_direction_at_any_heading():
    s = WormScene(4, resolution="quick")
    hd = torch.tensor([0.0, 0.0, 1.2, 1.2])  # the same pair of commands at a grid-aligned and an oblique heading
    x = s.rest_state(torch.zeros(4, 2), hd)
    u = torch.tensor([[1.0, 1.0], [1.0, -1.0], [1.0, 1.0], [1.0, -1.0]])
    x = s.step(x, u)
    z1 = s.learn_state(x)
    for _ in range(3):
        x = s.step(x, u)
    yaw = (s.learn_state(x)[:, 2] - z1[:, 2]) / (3 * s.spec.dt)  # rad/s, after the first cycle
    assert (yaw[[0, 2]] > 0.05).all() and (yaw[[1, 3]] < -0.05).all(), yaw  # measured ±0.09-0.12 rad/s
    # mirror images: left and right turns are about equal and opposite, and the heading hardly
    # matters (the body-aligned grid; stick-slip contact amplifies round-off, hence the tolerances)
    assert float((yaw[0] + yaw[1]).abs()) < 0.4 * float(yaw[0].abs()), yaw
    assert float((yaw[2:] - yaw[:2]).abs().max()) < 0.25 * float(yaw[:2].abs().min()), yaw


def test_paper4_body_at_rest_is_stress_free_and_crawls_along_its_axis():
    s = WormScene(2, resolution="quick", muscle_layout="paper4")
    x = s.rest_state(torch.tensor([[0.0, 0.0], [0.3, -0.1]]), torch.tensor([0.0, 2.0]))
    x1 = s.step(x, torch.zeros(2, 2))  # no drive: the rotated rest body must stay put (only sag)
    assert float((s.learn_state(x1)[:, 2] - x[:, 1]).abs().max()) < 1e-4
    assert float((s.particles(x1) - s.particles(x)).norm(dim=-1).max()) < 5e-3
    u = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    z0 = s.learn_state(x)
    for _ in range(3):
        x = s.step(x, u)
    z = s.learn_state(x)
    d = z[:, :2] - z0[:, :2]
    e = torch.stack([torch.cos(z0[:, 2]), torch.sin(z0[:, 2])], 1)
    along = (d * e).sum(1)
    assert (along > 0.02).all()  # forward along the body axis at both headings
    assert float((along[1] - along[0]).abs()) < 0.1 * float(along[0])  # measured 4 %
    assert float((z[:, 2] - z0[:, 2]).abs().max()) < 1e-3  # no drift toward the grid axes


def test_filter_keeps_the_body_inside_the_arena():
    """Crawling straight at a target beyond the x = 1 m wall: the measurement-aware filter (crawl
    model, the scene's rows and gains) keeps every particle inside; unfiltered, the body leaves."""
    from bundlewarp.loop import ClosedLoop
    from bundlewarp.policies import StraightPolicy
    from bundlewarp.safety import CBFLayer, FilterSettings, PassThrough

    s = WormScene(2, resolution="quick")
    ep = s.reset(0)
    start = torch.tensor([[0.62, 0.0], [0.0, 0.62]])
    heading = torch.tensor([0.0, 0.5 * math.pi])
    wall_ep = Episode(x0=s.rest_state(start, heading), goal=torch.tensor([[1.4, 0.0, 0.0], [0.0, 1.4, 0.0]]),
                      obstacles=torch.tensor([[[-0.5, 0.0, 0.07, 0.07]], [[0.0, -0.5, 0.07, 0.07]]]),
                      params=ep.params)
    s.set_episode(wall_ep)
    prior = s.dynamics_prior()
    walls = {}
    for name, layer in (("mcbf", CBFLayer(s, prior, FilterSettings(**WormScene.CBF_GAINS))), ("none", PassThrough(s))):
        loop = ClosedLoop(s, prior, torch.full((6,), 1e-4), seed=0, steps=14)
        obs, policy, lowest = loop.reset(wall_ep), StraightPolicy(s, wall_ep), math.inf
        for _ in range(14):
            u, _ = layer.act(obs, policy.act(obs))
            obs = loop.step(u)
            lowest = min(lowest, float(loop.h[:, 1:].min()))
        walls[name] = lowest
    assert walls["mcbf"] >= 0.0 and walls["none"] < 0.0, walls


def test_k_obstacles_placed_clear_and_each_estimated():
    s = WormScene(64, resolution="quick", obstacles=5)
    ep = s.reset(7)
    o = ep.obstacles
    assert o.shape == (64, 5, 4) and s.spec.constraint_names[-2:] == ("arena_x", "arena_y")
    z = s.learn_state(ep.x0)
    start, goal = z[:, None, :2], ep.goal[:, None, :2]
    path = goal[:, 0] - start[:, 0]
    along = ((o[:, 0, :2] - start[:, 0]) * path).sum(1) / path.norm(dim=1)
    assert ((along > OBSTACLE_AHEAD[0] - 1e-4) & (along < OBSTACLE_AHEAD[1] + 1e-4)).all()  # the first blocks the path
    extra = o[:, 1:, :2]
    assert ((extra - start).norm(dim=2) >= 0.4 - 1e-5).all() and ((extra - goal).norm(dim=2) >= 0.4 - 1e-5).all()
    gaps = (o[:, :, None, :2] - o[:, None, :, :2]).norm(dim=3) + 10 * torch.eye(5)
    assert (gaps >= 0.36 - 1e-5).all() and (o[..., :2].abs() <= 1.0 - 0.07 - 0.18 + 1e-6).all()
    h = s.constraints(ep.x0)
    assert h.shape == (64, 7) and (h > 0).all()
    y, radius = MeasurementProcess(s.sensors, 64, s.spec.dt, seed=3).measure(ep.x0)
    assert y.shape == (64, 6 + 24 * 5)
    zm, _ = s.state_measurement(y, radius)
    env, env_radius = s.environment_estimate(y, radius, zm)
    assert env.shape == (64, 10) and env_radius.shape == (64, 5)
    assert ((env.reshape(64, 5, 2) - o[..., :2]).norm(dim=2) <= env_radius).all()
    for bad in (0, 6, True, 2.0):
        with pytest.raises(ValueError, match="obstacles"):
            WormScene(1, obstacles=bad)


def test_central_sensitivities_match_the_tape_while_crawling():
    """The jacobian recipe's linearisations (``JACOBIAN_REPLAY``: central differences of the MPM
    forward) agree with the reverse tape on the forward speed's response to drive and steer (one
    reverse pass)."""
    s = make("worm", 1, "cpu", seed=3, resolution="quick")
    assert s.JACOBIAN_REPLAY["sensitivity"] == "central"
    x = s.episode.x0
    with torch.no_grad():
        for _ in range(2):
            x = s.step(x, torch.tensor([[0.9, 0.4]]))
    u = torch.tensor([[0.8, 0.3]])
    heading = x[:, 1:2]
    forward = lambda xx: (s.learn_state(xx)[:, 3:5] * torch.cat([heading.cos(), heading.sin()], 1)).sum(1, True)  # noqa: E731
    lo, hi = torch.tensor(s.spec.control_min), torch.tensor(s.spec.control_max)
    _, Jc, uc = central_jacobians(s.step, forward, x, u, lo, hi)
    _, Jt, _ = tape_jacobians(s.step, forward, x, uc)
    assert float(Jt.norm()) > 1e-3                                   # the crawl answers the controls
    assert float((Jc - Jt).norm() / Jt.norm()) < 0.1
