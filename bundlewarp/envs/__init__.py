"""Gymnasium environments over the scenes, registered on import::

    import gymnasium, bundlewarp.envs
    envs = gymnasium.make_vec("bundlewarp/Quadrotor-v0", num_envs=8)   # BundleVectorEnv, one batch
    env = gymnasium.make("bundlewarp/Quadrotor-v0")                    # BundleEnv, one world

Ids: ``bundlewarp/<Scene>-v0`` for Quadrotor, Franka, Worm, Building, Reactor, Grid; keyword
arguments go to :class:`BundleVectorEnv` (observation, action, reward, cost and episodes are
defined in :mod:`bundlewarp.envs.vector`). Wrappers: :class:`SafetyFilter`, :class:`MeasurementFaults`;
Stable-Baselines3: :class:`bundlewarp.envs.sb3.SB3VecEnv` (the ``sb3`` extra).
"""

from __future__ import annotations

import gymnasium as gym

from .single import BundleEnv
from .vector import BundleVectorEnv
from .wrappers import MeasurementFaults, SafetyFilter, quick_model

__all__ = ["BundleVectorEnv", "BundleEnv", "SafetyFilter", "MeasurementFaults", "quick_model", "ENV_IDS"]

#: Gymnasium id -> scene name
ENV_IDS = {f"bundlewarp/{name.capitalize()}-v0": name
           for name in ("quadrotor", "franka", "worm", "building", "reactor", "grid")}

for _id, _scene in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="bundlewarp.envs.single:BundleEnv",
                     vector_entry_point="bundlewarp.envs.vector:BundleVectorEnv", kwargs={"scene": _scene})
