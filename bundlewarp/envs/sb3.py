"""Stable-Baselines3 adapter (the ``sb3`` extra): a ``stable_baselines3`` ``VecEnv`` over a
:class:`~bundlewarp.envs.vector.BundleVectorEnv` (possibly wrapped), still one batched step for
all worlds.

SB3 resets a finished sub-environment within the same step (its ``step_wait`` returns the next
trial's first observation and the last one as ``info["terminal_observation"]``); the Gymnasium
env resets on the NEXT step. The adapter bridges the two exactly when every world's episode ends
on the same step: it then takes the autoreset step at once (the actions are ignored there). So it
needs ``terminate_on_success=False`` (episodes end together at the horizon, a time limit that
SB3 bootstraps through: ``info["TimeLimit.truncated"]``).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """``env``: a Gymnasium vector env whose ``unwrapped`` is a BundleVectorEnv with
    ``terminate_on_success=False``. Per-world infos carry the env's keys (``cost``, ``margin``,
    ``success``, with a filter ``intervened``)."""

    def __init__(self, env):
        if env.unwrapped.terminate_on_success:
            raise ValueError("env: SB3VecEnv needs episodes that end together; build the env with "
                             "terminate_on_success=False")
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self.env = env
        self._actions = None

    def reset(self) -> np.ndarray:
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        obs, _ = self.env.reset(seed=seed)
        self._reset_seeds()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.env.step(self._actions)
        done = terminated | truncated
        infos = [{k: v[i] for k, v in info.items() if not k.startswith("_")} for i in range(self.num_envs)]
        for i in range(self.num_envs):
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        if done.any():
            if not done.all():
                raise RuntimeError("SB3VecEnv: some worlds ended before the others (needs terminate_on_success=False)")
            for i in range(self.num_envs):
                infos[i]["terminal_observation"] = obs[i]
            obs = self.env.step(np.zeros_like(self._actions))[0]  # NEXT_STEP autoreset: the new trials
        return obs, reward, done, infos

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.env.unwrapped, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        raise AttributeError(f"set_attr: the {self.num_envs} worlds share one scene; set {attr_name!r} on the env")

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise AttributeError(f"env_method: the {self.num_envs} worlds share one scene; call {method_name!r} on the env")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)
