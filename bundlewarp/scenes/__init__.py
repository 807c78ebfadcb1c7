"""Scenes: differentiable, batched simulations behind one contract, built by name.

``make(name, num_worlds=1, device="cpu", seed=0, saturation="clip", **params)`` builds one of
:data:`REGISTRY` (``quadrotor``, ``franka``, ``worm``, ``building``, ``reactor``, ``grid``);
``scene_class(name)`` gives its class (constructor parameters in its docstring).

A :class:`Scene` (the contract, :mod:`bundlewarp.scenes.base`): ``spec`` (:class:`SceneSpec`:
dims, ``dt``, control bounds, constraint names), ``reset(seed) -> Episode`` (:class:`Episode`:
start states, goals, obstacles, parameters), ``step(x, u) -> x_next`` (differentiable in x and u;
controls saturate at the bounds: :data:`SATURATIONS`, :func:`smooth_clip`, ``Scene.set_saturation``),
``constraints(x) -> h`` (safe when ≥ 0), ``sensors``, ``learn_state(x) -> z``,
``barrier(z, env) -> b0``, ``state_measurement(y, radius)``, ``environment_estimate(...)``,
``nominal_controller(z_hat, episode)``, ``success(record)``.
"""

from __future__ import annotations

import importlib

from .base import SATURATIONS, Episode, Scene, SceneSpec, smooth_clip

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


def make(name: str, num_worlds: int = 1, device: str = "cpu", seed: int = 0, saturation: str = "clip",
         **params) -> Scene:
    """Build the scene called ``name`` (one of :data:`REGISTRY`) with ``num_worlds`` worlds on
    ``device`` (``"cpu"`` or ``"cuda[:k]"``); ``params`` go to the scene's constructor.

    ``saturation``: ``"clip"`` (default) or ``"smooth"``, how ``step`` treats controls at their
    bounds (:meth:`Scene.set_saturation`: clipped controls get zero gradient)."""
    cls = scene_class(name)
    if not isinstance(num_worlds, int) or num_worlds < 1:
        raise ValueError(f"num_worlds: got {num_worlds!r}; accepted: an int >= 1")
    if saturation not in SATURATIONS:
        raise ValueError(f"saturation: got {saturation!r}; accepted: {SATURATIONS}")
    scene = cls(num_worlds=num_worlds, device=device, seed=seed, **params)
    scene.set_saturation(saturation)
    return scene


__all__ = ["make", "scene_class", "REGISTRY", "Scene", "SceneSpec", "Episode", "SATURATIONS", "smooth_clip"]
