"""The closed loop (bundlewarp.loop) on the pure-torch point scene: per-block static fusion,
observations free of the truth, and the loop's steps equal to stepping the plant by hand."""

import torch

from bundlewarp.loop import ClosedLoop, fuse_static
from bundlewarp.safety import PassThrough
from point_scene import PointScene


def test_fuse_static_keeps_the_tighter_ball_per_block():
    env = torch.tensor([[0.0, 0.0, 1.0, 1.0]])
    radius = torch.tensor([[0.1, 0.5]])
    new = torch.tensor([[9.0, 9.0, 2.0, 2.0]])
    fused, r = fuse_static(env, radius, new, torch.tensor([[0.3, 0.2]]))
    assert torch.equal(fused, torch.tensor([[0.0, 0.0, 2.0, 2.0]]))  # block 0 kept, block 1 replaced
    assert torch.equal(r, torch.tensor([[0.1, 0.2]]))
    first, r1 = fuse_static(None, None, new, torch.tensor([0.4]))  # [N] radius: one block
    assert torch.equal(first, new) and r1.shape == (1, 1)


def test_loop_steps_the_plant_and_its_radius_never_grows():
    scene = PointScene(8)
    episode = scene.reset(3)
    loop = ClosedLoop(scene, scene.true_model, torch.full((6,), 1e-3), seed=4, steps=50)
    obs = loop.reset(episode)
    layer = PassThrough(scene)
    x = episode.x0
    radii = [obs.env_radius]
    for t in range(50):
        u_nom = scene.nominal_controller(obs.z_hat, episode)
        u, info = layer.act(obs, u_nom)
        x = scene.step(x, u)
        obs = loop.step(u)
        radii.append(obs.env_radius)
        assert obs.t == t + 1 and (info.status == -1).all()
    assert torch.equal(loop.x, x)
    assert torch.equal(loop.h, scene.constraints(x))
    r = torch.stack(radii)
    assert (r[1:] <= r[:-1]).all() and (r[-1] < r[0]).any()  # fused: closer readings are tighter
    assert (obs.env_now_radius >= obs.env_radius).all()


def test_same_seed_same_observations():
    def final(seed):
        scene = PointScene(4)
        episode = scene.reset(0)
        loop = ClosedLoop(scene, scene.true_model, torch.full((6,), 1e-3), seed=seed, steps=10)
        obs = loop.reset(episode)
        for _ in range(10):
            obs = loop.step(scene.nominal_controller(obs.z_hat, episode))
        return obs.y
    assert torch.equal(final(1), final(1)) and not torch.equal(final(1), final(2))


def test_observation_without_monitor_trusts_every_block():
    scene = PointScene(3)
    loop = ClosedLoop(scene, scene.true_model, torch.full((6,), 1e-3), seed=0, steps=5)
    obs = loop.reset(scene.reset(0))
    assert obs.trusted.shape == (3, len(scene.sensors.blocks)) and obs.trusted.all()
    assert obs.degraded.shape == (3,) and not obs.degraded.any()
    assert obs.tube.shape == (3,) and (obs.tube == 0).all()
    obs = loop.step(torch.zeros(3, scene.spec.control_dim))
    assert obs.trusted.all() and not obs.degraded.any()
