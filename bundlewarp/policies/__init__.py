"""Nominal controllers and learned policies, chosen by name (``--nominal``).

- ``straight``: the scene's own nominal controller, straight at the goal (obstacle-blind).
- ``guidance``: the scene's obstacle-aware guidance (built from the fused obstacle estimates and
  their certified radii, the goal and the state estimate); the robot scenes have one, the process
  scenes (no spatial obstacle) do not.
- ``sac``: a trained SAC policy (``bundlewarp train-policy``), loaded from its checkpoint.
"""

from __future__ import annotations

import importlib
import inspect

from ..scenes.base import Episode, Scene
from .base import Policy, StraightPolicy, policy_observation

__all__ = ["Policy", "StraightPolicy", "policy_observation", "GUIDANCE", "NOMINALS", "TRAINED_NOMINALS", "make_policy"]

#: scene name -> ``"module:Class"`` (in this package) of its obstacle-aware guidance, a
#: ``Policy`` built as ``Class(scene)`` (plus ``model_error=`` where the class takes it); imported
#: when asked for
GUIDANCE: dict[str, str] = {
    "franka": "guidance_franka:FrankaGuidance",
    "quadrotor": "guidance_quadrotor:QuadrotorGuidance",
    "worm": "guidance_worm:WormGuidance",
}

NOMINALS = ("straight", "guidance", "sac")
#: Nominals loaded from a trained checkpoint (``bundlewarp train-policy``): a run with one needs it
#: (``--policy``), and a sweep, which trains no policy, leaves their methods out by default.
TRAINED_NOMINALS = ("sac",)


def make_policy(name: str, scene: Scene, episode: Episode, checkpoint: str | None = None,
                model_error=None) -> Policy:
    """The nominal policy ``name`` (one of :data:`NOMINALS`) for ``scene``, reset to ``episode``'s goal.

    ``checkpoint``: the SAC checkpoint file (required for ``sac``). ``model_error [d]``: the
    learned model's error bound (the filter's), handed to a guidance that plans with it (the
    worm's: it keeps the body where the filter's rows accept a stop)."""
    if name not in NOMINALS:
        raise ValueError(f"nominal: unknown {name!r}; accepted: {list(NOMINALS)}")
    if name == "guidance" and scene.spec.name not in GUIDANCE:
        raise ValueError(f"nominal: scene {scene.spec.name!r} has no guidance (scenes with one: {sorted(GUIDANCE)}); "
                         "accepted: straight or sac")
    if name == "straight":
        policy = StraightPolicy(scene, episode)
    elif name == "guidance":
        module, cls_name = GUIDANCE[scene.spec.name].split(":")
        cls = getattr(importlib.import_module(f"{__name__}.{module}"), cls_name)
        takes = model_error is not None and "model_error" in inspect.signature(cls).parameters
        policy = cls(scene, model_error=model_error) if takes else cls(scene)
    else:
        if checkpoint is None:
            raise ValueError("checkpoint: the 'sac' nominal needs a policy checkpoint (bundlewarp train-policy)")
        from .sac import load_policy  # noqa: PLC0415 (torch networks only when asked for)
        policy = load_policy(checkpoint, scene)
    policy.reset(episode.goal)
    return policy
