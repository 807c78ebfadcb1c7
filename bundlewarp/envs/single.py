"""The single-environment view: a ``gymnasium.Env`` over a one-world :class:`BundleVectorEnv`
(for ``gymnasium.make``, ``check_env`` and libraries that vectorise themselves). Same
observation, action, reward, cost and episode rules; call ``reset()`` after an episode ends."""

from __future__ import annotations

import gymnasium as gym

from .vector import BundleVectorEnv

__all__ = ["BundleEnv"]


class BundleEnv(gym.Env):
    """One world of scene ``scene``; keyword arguments as :class:`BundleVectorEnv` (``num_envs`` is 1)."""

    metadata = {"render_modes": []}

    def __init__(self, scene: str, **kwargs):
        if "num_envs" in kwargs:
            raise ValueError("num_envs: the single-env view has one world; use gymnasium.make_vec for more")
        self.vector = BundleVectorEnv(scene, num_envs=1, **kwargs)
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.vector.reset(seed=seed, options=options)
        return obs[0], _first(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.vector.step(action[None])
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), _first(info)


def _first(info: dict) -> dict:
    """World 0's entries of a vector info dict (masks dropped)."""
    return {k: v[0] for k, v in info.items() if not k.startswith("_")}
