"""Franka guidance: built from measurements only (the true cubes can move under fixed readings),
reaches the goal around the cube(s) on the true plant, registered as the scene's guidance, bad
input."""

import pytest
import torch

from bundlewarp.loop import Observation
from bundlewarp.policies import make_policy
from bundlewarp.policies.guidance_franka import FrankaGuidance
from bundlewarp.scenes import make
from bundlewarp.sensors import MeasurementProcess


def _observation(scene, y, radius, goal, t=0):
    """What the loop hands a controller, from readings ``y`` (the state estimate = the reading)."""
    z, zr = scene.state_measurement(y, radius)
    env, env_r = scene.environment_estimate(y, radius, z)
    return Observation(t=t, z_hat=z, z_meas=z, z_radius=zr, env=env, env_radius=env_r[:, None] if env_r.ndim == 1
                       else env_r, env_now=env, env_now_radius=env_r, goal=goal, y=y, radius=radius)


def _rollout(scene, episode, act, steps):
    """True plant under ``act(x, t)``; returns the true states ``[T+1, N, 14]`` and margins ``[T+1, N, c]``."""
    x, xs, hs = episode.x0, [episode.x0], [scene.constraints(episode.x0)]
    with torch.no_grad():
        for t in range(steps):
            x = scene.step(x, act(x, t))
            xs.append(x)
            hs.append(scene.constraints(x))
    return torch.stack(xs), torch.stack(hs)


def test_guidance_reads_the_estimate_never_the_truth():
    """Readings fixed, the true cubes moved (episode and cameras): the output is unchanged. The
    estimate it reads does matter: the same readings with the cube estimate moved onto the flange's
    path change the output."""
    scene = make("franka", num_worlds=6, seed=0, obstacles=2)
    ep = scene.reset(3)
    policy = make_policy("guidance", scene, ep)
    assert isinstance(policy, FrankaGuidance)
    x = ep.x0.clone()
    x[:, 7:] = 0.3 * torch.randn(6, 7, generator=torch.Generator().manual_seed(0))
    y, radius = MeasurementProcess(scene.sensors, 6, scene.spec.dt, seed=1).measure(x)
    obs = _observation(scene, y, radius, ep.goal)
    u = policy.act(obs)
    ep.obstacles[:, :, :3] += 0.3
    scene.set_episode(ep)
    assert not torch.equal(scene.sensors.h(x), y)  # the truth did move
    torch.testing.assert_close(policy.act(obs), u, rtol=0, atol=0)
    # a cube estimate 8 cm ahead of the flange along its motion changes the command
    moved = y.clone()
    p = scene.position(x)
    moved[:, 17:20] = p + 0.08 * torch.nn.functional.normalize(ep.goal[:, :3] - p, dim=1)
    assert (policy.act(_observation(scene, moved, radius, ep.goal)) - u).abs().max() > 1.0


@pytest.mark.parametrize("obstacles, seed", [(1, 11), (3, 12)])
def test_guidance_reaches_the_goal_around_the_cubes(obstacles, seed):
    """On the true plant (payload, friction) with the sensors' noisy readings as the estimate, for
    seeded trials: every flange ends within 2 cm of its goal with no joint-limit, table or cube
    violation; the straight controller on the same trials enters a cube's safety zone."""
    scene = make("franka", num_worlds=8, seed=0, obstacles=obstacles)
    ep = scene.reset(seed)
    policy = make_policy("guidance", scene, ep)
    mp = MeasurementProcess(scene.sensors, 8, scene.spec.dt, seed=seed)

    def guided(x, t):
        return policy.act(_observation(scene, *mp.measure(x), ep.goal, t))

    X, h = _rollout(scene, ep, guided, scene.spec.horizon)
    assert scene.success({"x": X}).all()
    assert h.min() >= 0.0
    _, h_straight = _rollout(scene, ep, lambda x, t: scene.nominal_controller(x, ep), scene.spec.horizon)
    assert h_straight[:, :, 8:].amin((0, 2)).max() < 0.0


@pytest.mark.parametrize("kwargs, name", [
    (dict(band=0.0), "band"), (dict(buffer=-0.01), "buffer"), (dict(damping=0.0), "damping"),
    (dict(bias=-1.0), "bias"), (dict(repulsion=float("inf")), "repulsion"),
])
def test_bad_parameters_raise(kwargs, name):
    scene = make("franka", num_worlds=1, seed=0)
    with pytest.raises(ValueError, match=name):
        FrankaGuidance(scene, **kwargs)
    with pytest.raises(ValueError, match="scene"):
        FrankaGuidance(object())
