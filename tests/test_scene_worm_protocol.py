"""Worm protocol: sampled episodes satisfy the placement rule of ``bundlewarp.scenes.worm`` (the
straight path is blocked, a full-steer turn from the start clears the filter's reach, the filter's
rows accept stopping at t = 0 with the measured radii), and the fallback input stops the crawl."""

import math

import pytest
import torch

from bundlewarp.loop import Observation
from bundlewarp.mcbf import barrier_rows
from bundlewarp.scenes import make
from bundlewarp.scenes.worm import AXIS_HALF, FILTER_REACH, GOAL_BOX, OBSTACLE_OFFSET, TURN_RADIUS


@pytest.fixture(scope="module")
def scene():
    return make("worm", 64, "cpu", seed=0, resolution="quick")


def _readings(scene, x):
    y, r = scene.sensors.h(x), scene.sensors.radius(x)
    z_meas, z_radius = scene.state_measurement(y, r)
    env, env_radius = scene.environment_estimate(y, r, z_meas)
    return y, r, z_meas, z_radius, env, env_radius


@pytest.mark.parametrize("seed", [0, 7])
def test_sampled_episodes_satisfy_the_placement_rule(scene, seed):
    ep = scene.reset(seed)
    z = scene.learn_state(ep.x0)
    p, psi, o, goal = z[:, :2], z[:, 2], ep.obstacles[:, 0, :2], ep.goal[:, :2]
    line = (goal - p) / (goal - p).norm(dim=1, keepdim=True)
    sideways = (o - p)[:, 0] * line[:, 1] - (o - p)[:, 1] * line[:, 0]
    # blocked: the rest body crawling along the line would come closer than r_obs + 3 cm
    half_width = (scene.rest - scene.rest.mean(0))[:, 1].abs().max()
    assert (sideways.abs() <= OBSTACLE_OFFSET + 1e-5).all()
    assert (sideways.abs() + scene.obstacle_radius + scene.safety_margin < half_width + 0.1).all()
    # a full-steer turn begun at the start (either side) keeps the barrier axis the filter's reach
    # from the obstacle: the axis sweeps out to sqrt(R² + a²) from the turning centre
    normal = torch.stack([-torch.sin(psi), torch.cos(psi)], 1)
    sweep = math.hypot(TURN_RADIUS, AXIS_HALF)
    clear = torch.stack([(o - (p + s * TURN_RADIUS * normal)).norm(dim=1) for s in (-1.0, 1.0)], 1).max(1).values
    assert (clear >= sweep + FILTER_REACH - 1e-4).all()
    # the target lies beyond the filter's reach from the obstacle, inside the box where the wall rows hold
    assert ((goal - o).norm(dim=1) >= FILTER_REACH).all() and (goal.abs() <= GOAL_BOX + 1e-5).all()
    # t = 0: the estimate's certified radius covers the true centre, the barrier on the estimate is
    # positive, and the HOCBF rows on the prior accept stopping (u = 0)
    _, _, z_meas, z_radius, env, env_radius = _readings(scene, ep.x0)
    assert ((env - o).norm(dim=1) <= env_radius[:, 0]).all()
    assert (scene.barrier(z, o)[:, 0] - env_radius[:, 0] > 0.1).all()
    rows = barrier_rows(scene.barrier, scene.dynamics_prior(), z_meas, env, torch.zeros(scene.num_worlds, 2),
                        scene.spec.config_dim, relative_degree=2, alpha1=scene.CBF_GAINS["alpha1"],
                        alpha2=scene.CBF_GAINS["alpha2"], z_radius=z_radius, env_radius=env_radius)
    assert (rows.l <= 0).all()  # A·0 >= l in every row of every world


def test_fallback_stops_the_crawl_and_holds_the_bend():
    """Crawl at full drive (straight, and turning either way), then apply the fallback from the
    same states: after a straight crawl the centre of mass stops; after a turn a plain release
    (steer 0) lets the bent body slide on, while holding the last steer's tonic activation (the
    fallback given ``last``) keeps its excursion well below the plain stop's in every world."""
    s = make("worm", 3, "cpu", seed=0, resolution="quick")
    x = s.episode.x0
    u = torch.tensor([[1.0, 0.0], [1.0, 0.8], [1.0, -1.0]])
    for _ in range(4):
        x = s.step(x, u)
    before = s.position(x)[:, :2]
    x = s.step(x, u)
    crawl = (s.position(x)[:, :2] - before).norm(dim=1)  # one cycle's crawl
    assert (crawl > 0.008).all()
    y, r, z_meas, z_radius, env, env_radius = _readings(s, x)
    obs = Observation(t=5, z_hat=s.learn_state(x), z_meas=z_meas, z_radius=z_radius, env=env, env_radius=env_radius,
                      env_now=env, env_now_radius=env_radius, goal=s.episode.goal, y=y, radius=r)
    plain, held = s.fallback_action(obs), s.fallback_action(obs, last=u)
    assert plain.shape == (3, 2) and plain.dtype == torch.float32 and (plain == 0).all()
    torch.testing.assert_close(held, torch.stack([torch.zeros(3), u[:, 1]], 1))
    start = s.position(x)[:, :2]

    def excursion(stop):  # [cycles, N]: distance from where the stop began, and per-cycle motion
        xx, away, moved = x, [], []
        for _ in range(6):
            last = s.position(xx)[:, :2]
            xx = s.step(xx, stop)
            away.append((s.position(xx)[:, :2] - start).norm(dim=1))
            moved.append((s.position(xx)[:, :2] - last).norm(dim=1))
        return torch.stack(away), torch.stack(moved)

    away_plain, moved_plain = excursion(plain)
    away_held, _ = excursion(held)
    assert (moved_plain[2:, 0] < 2e-3).all() and moved_plain[2:, 0].max() < 0.1 * crawl[0]   # straight: stopped
    assert (moved_plain[:, 1:].mean(0) < 0.8 * crawl[1:]).all()                             # turned: slides, slower
    assert (away_plain.max(0).values[1:] > 0.02).all()                                      # ... centimetres
    assert (away_held.max(0).values[1:] < 0.7 * away_plain.max(0).values[1:]).all(), (away_held, away_plain)
