"""Worm guidance: built from the measurements only (the truth can move, the output does not), it
turns away from an obstacle estimate ahead and equals the straight nominal where nothing is in the
way, and on the crawl model it detours around an obstacle that the straight nominal runs into."""

import math

import pytest
import torch

from bundlewarp.loop import Observation
from bundlewarp.policies import StraightPolicy, make_policy
from bundlewarp.policies.guidance_worm import WormGuidance
from bundlewarp.scenes import make
from bundlewarp.scenes.base import Episode
from bundlewarp.sensors import MeasurementProcess


@pytest.fixture(scope="module")
def scene():
    return make("worm", 4, "cpu", seed=0, resolution="quick", obstacles=2)


def _observation(z, env, env_radius, goal, y=None, radius=None):
    n = z.shape[0]
    y = torch.zeros(n, 1) if y is None else y
    radius = torch.zeros(n, 1) if radius is None else radius
    return Observation(t=0, z_hat=z, z_meas=z, z_radius=torch.zeros_like(z), env=env, env_radius=env_radius,
                       env_now=env, env_now_radius=env_radius, goal=goal, y=y, radius=radius)


def _pose(n, xy, heading):
    z = torch.zeros(n, 6)
    z[:, :2], z[:, 2] = torch.tensor(xy), heading
    return z


def test_output_depends_on_the_estimate_not_on_the_true_obstacles(scene):
    ep = scene.reset(5)
    y, radius = MeasurementProcess(scene.sensors, 4, scene.spec.dt, seed=1).measure(ep.x0)
    z, _ = scene.state_measurement(y, radius)
    env, env_radius = scene.environment_estimate(y, radius, z)
    obs = _observation(z, env, env_radius, ep.goal, y, radius)
    policy = make_policy("guidance", scene, ep)
    assert isinstance(policy, WormGuidance)
    u = policy.act(obs)
    moved = ep.obstacles.clone()
    moved[..., :2] += torch.tensor([0.3, -0.2])   # the truth elsewhere, the readings kept
    scene.set_episode(Episode(x0=ep.x0, goal=ep.goal, obstacles=moved, params=ep.params, seed=ep.seed))
    try:
        torch.testing.assert_close(policy.act(obs), u, atol=0, rtol=0)
    finally:
        scene.set_episode(ep)
    # ... while the estimate it is given does steer it (the first obstacle's estimate moved aside)
    shifted = env.clone()
    shifted[:, :2] = z[:, :2] + 0.3 * torch.stack([torch.cos(z[:, 2]), torch.sin(z[:, 2])], 1)
    far = env.clone()
    far[:, :2] = z[:, :2] - 0.6 * torch.stack([torch.cos(z[:, 2]), torch.sin(z[:, 2])], 1)
    far[:, 2:] = far[:, :2]
    shifted[:, 2:] = far[:, 2:]
    u_near = policy.act(_observation(z, shifted, env_radius, ep.goal))
    u_far = policy.act(_observation(z, far, env_radius, ep.goal))
    assert float((u_near[:, 1] - u_far[:, 1]).abs().max()) > 0.2


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_turns_away_from_an_estimate_ahead_and_is_straight_when_clear(scene, side):
    n = 4
    z = _pose(n, [0.0, 0.0], 0.0)
    start = _pose(n, [-0.3, 0.0], 0.0)
    goal = torch.tensor([[0.68, 0.0, 0.0]]).expand(n, 3)                   # the protocol's geometry, inside the walls
    policy = WormGuidance(scene)
    policy.reset(goal)
    radius = torch.full((n, 2), 0.035)
    ahead = torch.tensor([[0.3, 0.03 * side, -0.6, 0.8]]).expand(n, 4)     # obstacle 0 0.6 m ahead, a bit to one side
    u = policy.act(_observation(start, ahead, radius, goal))
    assert (torch.sign(u[:, 1]) == -side).all() and (u[:, 1].abs() > 0.3).all(), u  # turns away from it
    assert (u[:, 0] == 1.0).all()
    clear = torch.tensor([[-0.5, 0.6, -0.6, -0.8]]).expand(n, 4)           # both well off the path
    goal = torch.tensor([[0.7, 0.0, 0.0]]).expand(n, 3)                    # inside the wall rows' box
    policy.reset(goal)
    straight = StraightPolicy(scene, Episode(x0=torch.zeros(n, 1), goal=goal, obstacles=torch.zeros(n, 2, 4)))
    obs = _observation(z + torch.tensor([0.0, 0.0, 0.2, 0.0, 0.0, 0.1]), clear, radius, goal)
    torch.testing.assert_close(policy.act(obs), straight.act(obs))


def _crawl(scene, policy, z, centres, goal, steps, dt):
    """Closed loop on the scene's crawl model (GaitPrior, Euler), estimates exact up to 3.5 cm."""
    prior = scene.dynamics_prior()
    env = centres.reshape(z.shape[0], -1)
    radius = torch.full(centres.shape[:2], 0.035)
    worst = math.inf
    for _ in range(steps):
        u = policy.act(_observation(z, env, radius, goal))
        z = z + dt * prior(z, u)
        worst = min(worst, float(scene.barrier(z, env)[:, :-2].min()))
    return z, worst


def test_detours_around_an_obstacle_on_the_crawl_model(scene):
    n = 4
    z = _pose(n, [-0.6, 0.0], 0.0)
    z[:, 2] = torch.tensor([0.0, 0.1, -0.1, 0.05])
    goal = torch.tensor([[0.6, 0.0, 0.0]]).expand(n, 3)
    centres = torch.tensor([[[0.1, 0.02], [0.1, 0.9]]]).expand(n, 2, 2)
    guidance = WormGuidance(scene)
    guidance.reset(goal)
    straight = StraightPolicy(scene, Episode(x0=torch.zeros(n, 1), goal=goal, obstacles=torch.zeros(n, 2, 4)))
    dt = scene.spec.dt
    z_g, worst_g = _crawl(scene, guidance, z, centres, goal, 150, dt)
    _, worst_s = _crawl(scene, straight, z, centres, goal, 150, dt)
    assert worst_s < -0.1                                   # straight through the obstacle
    assert worst_g > 0.0, worst_g                           # the capsule stays clear of it
    assert float((z_g[:, :2] - goal[:, :2]).norm(dim=1).max()) < 0.05


def test_bad_inputs(scene):
    with pytest.raises(ValueError, match="scene"):
        WormGuidance(make("building", 1))
    with pytest.raises(RuntimeError, match="reset"):
        WormGuidance(scene).act(_observation(torch.zeros(4, 6), torch.zeros(4, 4), torch.zeros(4, 2),
                                             torch.zeros(4, 3)))


def _protocol_on_the_crawl_model(n):
    """``n`` protocol episodes (seed 0) for a closed loop on the crawl model at the body's turning
    speed: ``(scene, episode, plant, env [n, 2], radius [n, 1])``, the estimates exact up to 4.5 cm."""
    from bundlewarp.scenes.worm import PRIOR_YAW, TURN_RADIUS, GaitPrior

    s = make("worm", n, "cpu", seed=0, resolution="quick")
    ep = s.reset(0)
    return (s, ep, GaitPrior(speed=TURN_RADIUS * PRIOR_YAW), ep.obstacles[:, :, :2].reshape(n, -1),
            torch.full((n, 1), 0.045))


def test_reaches_protocol_targets_on_the_crawl_model():
    """Protocol episodes (the scene's reset) on the crawl model at the body's turning speed, the
    estimates exact up to 4.5 cm: the guidance goes round the obstacle with the capsule clear of
    the inflated estimate and stops at the target in most trials; the generic circulation field
    (the previous guidance) carries the body past these targets."""
    from bundlewarp.policies.guidance import GuidanceField
    from bundlewarp.scenes.worm import PRIOR_SPEED

    n = 6
    s, ep, plant, env, radius = _protocol_on_the_crawl_model(n)

    def run(act):
        z = s.learn_state(ep.x0)
        worst = math.inf
        for _ in range(140):
            z = z + s.spec.dt * plant(z, act(_observation(z, env, radius, ep.goal)))
            worst = min(worst, float((s.barrier(z, env)[:, 0] - radius[:, 0]).min()))
        return (z[:, :2] - ep.goal[:, :2]).norm(dim=1), worst

    guidance = WormGuidance(s)
    guidance.reset(ep.goal)
    dist, worst = run(guidance.act)
    assert worst > 0.0
    assert int((dist <= s.spec.goal_tolerance).sum()) >= n - 1, dist
    field = GuidanceField(gain=2.0, v_max=PRIOR_SPEED, band=0.2, tie_break=0.0)
    inflate = s.obstacle_radius + s.safety_margin + s.capsule_radius + 0.045 + 0.03

    def circulate(obs):
        z = obs.z_hat
        e = torch.stack([torch.cos(z[:, 2]), torch.sin(z[:, 2])], 1)
        v = field.velocity(z[:, :2] + 0.2 * e, ep.goal[:, :2] + 0.2 * e, env.reshape(n, -1, 2),
                           torch.full((n, 1), inflate))
        return s.crawl_toward(z, v, (ep.goal[:, :2] - z[:, :2]).norm(dim=1))

    dist_field, _ = run(circulate)
    assert int((dist_field <= s.spec.goal_tolerance).sum()) < int((dist <= s.spec.goal_tolerance).sum())


def test_stop_margin_bounds_the_filter_rows_margin_at_rest(scene):
    """``stop_margin`` (plus the estimate's radius) bounds, in metres, what the measurement-aware
    HOCBF row of the capsule barrier subtracts for a body at rest (``barrier_rows`` on the crawl
    prior, seeded random poses, radii and model-error bounds), and is not looser than 3x."""
    from bundlewarp.mcbf import barrier_rows
    from bundlewarp.policies.guidance_worm import stop_margin

    g = torch.Generator().manual_seed(3)
    n = scene.num_worlds
    a1, a2 = scene.CBF_GAINS["alpha1"], scene.CBF_GAINS["alpha2"]
    for _ in range(16):
        z = torch.zeros(n, 6)
        z[:, :2] = torch.rand(n, 2, generator=g) - 0.5
        z[:, 2] = (torch.rand(n, generator=g) - 0.5) * 2 * math.pi
        angle = torch.rand(n, generator=g) * 2 * math.pi
        reach = 0.25 + 0.4 * torch.rand(n, generator=g)                  # centre 0.25-0.65 m away
        env = torch.cat([z[:, :2] + reach[:, None] * torch.stack([torch.cos(angle), torch.sin(angle)], 1),
                         z[:, :2] + 5.0], 1)                              # the second obstacle far away
        z_radius = torch.tensor([3e-3, 3e-3, 0.01, 0.02, 0.02, 0.05]) * (0.2 + torch.rand(n, 6, generator=g))
        env_radius = 0.02 + 0.04 * torch.rand(n, 2, generator=g)
        model_error = torch.tensor([0.01, 0.01, 0.02, 0.05, 0.1, 0.1]) * (0.2 + torch.rand(6, generator=g))
        rows = barrier_rows(scene.barrier, scene.dynamics_prior(), z, env, torch.zeros(n, 2), 3, 2, alpha1=a1,
                            alpha2=a2, z_radius=z_radius, env_radius=env_radius, model_error=model_error)
        need = rows.margin[:, 0] / (a1 * a2)                              # metres of barrier
        bound = env_radius[:, 0] + stop_margin(z_radius, model_error, a1, a2)
        assert (need <= bound + 1e-5).all(), (need, bound)
        assert (need >= 0.35 * bound).all(), (need, bound)  # first order, not vacuous


def test_with_the_model_error_the_detour_keeps_a_stop_certifiable(scene):
    """Given the filter's model-error bound, the guidance's detour on the crawl model keeps the
    capsule barrier above the estimate's radius plus the rows' margin at rest, so the filter's rows
    would accept a stop anywhere along it; without it the detour comes closer than that."""
    from bundlewarp.policies.guidance_worm import stop_margin

    n = 4
    z0 = _pose(n, [-0.6, 0.0], 0.0)
    z0[:, 2] = torch.tensor([0.0, 0.1, -0.1, 0.05])
    goal = torch.tensor([[0.6, 0.0, 0.0]]).expand(n, 3)
    centres = torch.tensor([[[0.1, 0.02], [0.1, 0.9]]]).expand(n, 2, 2)
    model_error = torch.tensor([0.008, 0.01, 0.023, 0.052, 0.108, 0.098])   # the quick fd model's (README)
    rest = float(stop_margin(torch.zeros(1, 6), model_error, scene.CBF_GAINS["alpha1"], scene.CBF_GAINS["alpha2"]))
    worst, final = {}, {}
    for given in (True, False):
        policy = WormGuidance(scene, model_error=model_error if given else None)
        policy.reset(goal)
        final[given], worst[given] = _crawl(scene, policy, z0, centres, goal, 150, scene.spec.dt)
    assert worst[True] - 0.035 >= rest, (worst, rest)
    assert worst[False] - 0.035 < rest
    assert float((final[True][:, :2] - goal[:, :2]).norm(dim=1).max()) < 0.05   # the margin-aware one still arrives


def test_hysteresis_stops_the_steer_chattering_along_the_clear_set():
    """Protocol episodes on the crawl model with estimates jittered within the sensors' radii
    (seeded): without the hysteresis band the steer flips sign again and again along the boundary
    of the clear set (measured on the MPM too); with it, it reverses less than half as often, and
    the capsule stays clear of the inflated estimates."""
    n = 4
    s, ep, plant, env, radius = _protocol_on_the_crawl_model(n)
    jitter = torch.tensor([3e-3, 3e-3, 0.01, 0.01, 0.01, 0.02])    # pose and rate radii
    flips = {}
    for band in (0.0, None):
        policy = WormGuidance(s) if band is None else WormGuidance(s, hysteresis=band)
        policy.reset(ep.goal)
        g = torch.Generator().manual_seed(1)
        z, prev, count, worst = s.learn_state(ep.x0), torch.zeros(n), torch.zeros(n), math.inf
        for _ in range(100):
            noise = (2 * torch.rand(n, 6, generator=g) - 1) * jitter
            u = policy.act(_observation(z + noise, env, radius, ep.goal))
            sign = torch.sign(u[:, 1]) * (u[:, 1].abs() > 0.5)
            count += ((sign * prev) < 0).float()
            prev = torch.where(sign != 0, sign, prev)
            z = z + s.spec.dt * plant(z, u)
            worst = min(worst, float((s.barrier(z, env)[:, 0] - radius[:, 0]).min()))
        flips[band] = count
        assert worst > 0.0
    assert flips[0.0].sum() >= 10, flips                           # the chatter is there without the band
    assert flips[None].sum() <= 0.5 * flips[0.0].sum(), flips
