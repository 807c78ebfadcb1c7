"""The safety-layer contract: what sits between the nominal action and the plant.

``reset(episode)`` once per episode, then ``act(obs, u_nom) -> (u, SafetyInfo)`` every control
step, from an :class:`~bundlewarp.loop.Observation` (what a controller may know) only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..loop import Observation
from ..scenes.base import Episode, Scene

__all__ = ["SafetyInfo", "SafetyLayer", "PassThrough"]


@dataclass
class SafetyInfo:
    """Per-world outcome of one ``act``: ``status [N]`` int8 (filter status, −1 where no filter ran),
    ``slack [N]`` (largest row violation accepted, rows' units), ``margin [N, c]`` (measurement
    margin subtracted from each constraint), ``fallback [N]`` bool (the scene's fallback action
    was applied instead, :class:`~bundlewarp.safety.fallback.FallbackLayer`; default all False)."""

    status: torch.Tensor
    slack: torch.Tensor
    margin: torch.Tensor
    fallback: torch.Tensor | None = None

    def __post_init__(self):
        if self.fallback is None:
            self.fallback = torch.zeros(self.status.shape[0], dtype=torch.bool, device=self.status.device)


class SafetyLayer:
    """Base class of the safety layers; subclasses implement :meth:`act`."""

    def __init__(self, scene: Scene):
        self.scene = scene
        spec = scene.spec
        self.u_min = torch.tensor(spec.control_min, device=scene.device)
        self.u_max = torch.tensor(spec.control_max, device=scene.device)

    def clamp(self, u: torch.Tensor) -> torch.Tensor:
        """``u [N, m]`` clamped to the scene's input box (a nominal action before it is filtered)."""
        return torch.minimum(torch.maximum(u, self.u_min), self.u_max)

    def reset(self, episode: Episode) -> None:
        """Called before the first ``act`` of an episode; default: nothing to reset."""

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        raise NotImplementedError


class PassThrough(SafetyLayer):
    """No filter: the nominal action, clamped to the input bounds, goes to the plant."""

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        n, dev = u_nom.shape[0], u_nom.device
        u = self.clamp(u_nom)
        return u, SafetyInfo(torch.full((n,), -1, dtype=torch.int8, device=dev), torch.zeros(n, device=dev),
                             torch.zeros(n, len(self.scene.spec.constraint_names), device=dev))
