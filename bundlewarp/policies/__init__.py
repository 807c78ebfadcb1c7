"""Nominal controllers and learned policies, chosen by name (``--nominal``).

- ``straight``: the scene's own nominal controller, straight at the goal (obstacle-blind).
- ``guidance``: the scene's obstacle-aware guidance (built from the fused obstacle estimates and
  their certified radii, the goal and the state estimate); the robot scenes have one, the process
  scenes (no spatial obstacle) do not.
- ``sac``: a trained SAC policy (``bundlewarp train-policy``), loaded from its checkpoint.
"""

from __future__ import annotations

import importlib

from ..scenes.base import Episode, Scene
from .base import Policy, StraightPolicy, policy_observation

__all__ = ["Policy", "StraightPolicy", "policy_observation", "GUIDANCE", "NOMINALS", "TRAINED_NOMINALS", "make_policy"]

#: scene name -> ``"module:Class"`` (in this package) of its obstacle-aware guidance, a
#: ``Policy`` built as ``Class(scene)``; imported when asked for
GUIDANCE: dict[str, str] = {
    "franka": "guidance_franka:FrankaGuidance",
    "quadrotor": "guidance_quadrotor:QuadrotorGuidance",
    "worm": "guidance_worm:WormGuidance",
}

NOMINALS = ("straight", "guidance", "sac")
#: Nominals loaded from a trained checkpoint (``bundlewarp train-policy``): a run with one needs it
#: (``--policy``), and a sweep, which trains no policy, leaves their methods out by default.
TRAINED_NOMINALS = ("sac",)


def make_policy(name: str, scene: Scene, episode: Episode, checkpoint: str | None = None) -> Policy:
    """The nominal policy ``name`` (one of :data:`NOMINALS`) for ``scene``, reset to ``episode``'s goal.

    ``checkpoint``: the SAC checkpoint file (required for ``sac``)."""
    if name not in NOMINALS:
        raise ValueError(f"nominal: unknown {name!r}; accepted: {list(NOMINALS)}")
    if name == "guidance" and scene.spec.name not in GUIDANCE:
        raise ValueError(f"nominal: scene {scene.spec.name!r} has no guidance (scenes with one: {sorted(GUIDANCE)}); "
                         "accepted: straight or sac")
    if name == "straight":
        policy = StraightPolicy(scene, episode)
    elif name == "guidance":
        module, cls = GUIDANCE[scene.spec.name].split(":")
        policy = getattr(importlib.import_module(f"{__name__}.{module}"), cls)(scene)
    else:
        if checkpoint is None:
            raise ValueError("checkpoint: the 'sac' nominal needs a policy checkpoint (bundlewarp train-policy)")
        from .sac import load_policy  # noqa: PLC0415 (torch networks only when asked for)
        policy = load_policy(checkpoint, scene)
    policy.reset(episode.goal)
    return policy
