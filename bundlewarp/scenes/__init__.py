"""Scene registry: ``make(name, num_worlds, device, seed, **params)``."""

from __future__ import annotations

import importlib

from .base import Episode, Scene, SceneSpec

# name -> "module:Class", imported on first use so that importing bundlewarp stays light.
REGISTRY = {
    "quadrotor": "bundlewarp.scenes.quadrotor:QuadrotorScene",
}


def make(name: str, num_worlds: int = 1, device: str = "cpu", seed: int = 0, **params) -> Scene:
    """Build the scene called ``name`` with ``num_worlds`` worlds on ``device``."""
    if name not in REGISTRY:
        raise ValueError(f"name: unknown scene {name!r}; accepted: {sorted(REGISTRY)}")
    if not isinstance(num_worlds, int) or num_worlds < 1:
        raise ValueError(f"num_worlds: got {num_worlds!r}; accepted: an int >= 1")
    module, cls = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)(num_worlds=num_worlds, device=device, seed=seed, **params)


__all__ = ["make", "REGISTRY", "Scene", "SceneSpec", "Episode"]
