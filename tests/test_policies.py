"""Nominal policies by name (bundlewarp.policies.make_policy) and each scene's default nominal."""

import pytest
import torch

from bundlewarp.experiments.runner import RunConfig
from bundlewarp.loop import ClosedLoop
from bundlewarp.policies import GUIDANCE, StraightPolicy, make_policy, policy_observation
from point_scene import PointScene


def test_straight_is_the_scenes_nominal_controller_and_unknown_names_are_refused():
    scene = PointScene(4)
    episode = scene.reset(0)
    obs = ClosedLoop(scene, scene.true_model, torch.full((6,), 1e-3), seed=1, steps=5).reset(episode)
    policy = make_policy("straight", scene, episode)
    assert isinstance(policy, StraightPolicy)
    assert torch.equal(policy.act(obs), scene.nominal_controller(obs.z_hat, episode))
    assert policy_observation(obs).shape == (4, 6 + 3 + 3 + 1)
    with pytest.raises(ValueError, match="no guidance"):
        make_policy("guidance", scene, episode)  # a scene without a registered guidance
    with pytest.raises(ValueError, match="checkpoint"):
        make_policy("sac", scene, episode)
    with pytest.raises(ValueError, match="nominal: unknown"):
        make_policy("vortex", scene, episode)


def test_robot_scenes_default_to_their_guidance_except_the_worm():
    assert set(GUIDANCE) == {"quadrotor", "franka", "worm"}
    defaults = {s: RunConfig(scene=s).nominal_policy() for s in ("quadrotor", "franka", "worm", "grid", "reactor")}
    assert defaults == {"quadrotor": "guidance", "franka": "guidance", "worm": "straight", "grid": "straight",
                        "reactor": "straight"}
    assert RunConfig(scene="worm", nominal="guidance").nominal_policy() == "guidance"
    with pytest.raises(ValueError, match="nominal"):
        RunConfig(scene="grid", nominal="vortex").validate()
