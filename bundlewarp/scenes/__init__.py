"""Scene registry: ``make(name, num_worlds, device, seed, **params)``."""

from __future__ import annotations

import importlib

from .base import Episode, Scene, SceneSpec

# name -> "module:Class", imported on first use so that importing bundlewarp stays light.
REGISTRY = {
    "quadrotor": "bundlewarp.scenes.quadrotor:QuadrotorScene",
    "franka": "bundlewarp.scenes.franka:FrankaScene",
    "worm": "bundlewarp.scenes.worm:WormScene",
    "building": "bundlewarp.scenes.building:BuildingScene",
    "reactor": "bundlewarp.scenes.reactor:ReactorScene",
    "grid": "bundlewarp.scenes.grid:GridScene",
}


def scene_class(name: str) -> type[Scene]:
    """The class of the scene called ``name`` (imports its module)."""
    if name not in REGISTRY:
        raise ValueError(f"name: unknown scene {name!r}; accepted: {sorted(REGISTRY)}")
    module, cls = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make(name: str, num_worlds: int = 1, device: str = "cpu", seed: int = 0, **params) -> Scene:
    """Build the scene called ``name`` with ``num_worlds`` worlds on ``device``."""
    cls = scene_class(name)
    if not isinstance(num_worlds, int) or num_worlds < 1:
        raise ValueError(f"num_worlds: got {num_worlds!r}; accepted: an int >= 1")
    return cls(num_worlds=num_worlds, device=device, seed=seed, **params)


__all__ = ["make", "scene_class", "REGISTRY", "Scene", "SceneSpec", "Episode"]
