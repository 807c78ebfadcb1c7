"""Safe degradation: a wrapper safety layer that hands a world over to its scene's fallback
action (``Scene.fallback_action``: hover, brake, the safe-side input) where its sensors can no
longer certify a step.

Per world and step, the fallback replaces the inner layer's action where

- the world is degraded (``obs.degraded``: the fault monitor isolated a sensor block, or
  ``obs.tube > 0``: some state channel is dead-reckoned this step) and the inner filter could not
  certify the step (status not SOLVED: slack or failed), or
- the dead-reckoning tube ``obs.tube`` has passed the scene's
  ``FALLBACK_TUBE`` (state units, stated and justified per scene; a tube that overflowed to
  +inf counts as past it), or
- the scene opts in (``FALLBACK_ON_INFEASIBLE``) and the filter could not certify the step, with
  or without a fault.
"""

from __future__ import annotations

import dataclasses

import torch

from ..filter import SOLVED
from ..loop import Observation
from ..scenes.base import Episode, Scene
from .base import SafetyInfo, SafetyLayer

__all__ = ["FallbackLayer", "fallback_mask"]


def past_tube(obs: Observation, tube_limit: float) -> torch.Tensor:
    """``[N]`` bool: worlds whose dead-reckoning tube in use is past ``tube_limit`` or not finite,
    or whose state radius is not finite (an overflowed tube)."""
    return ~(obs.tube <= tube_limit) | ~torch.isfinite(obs.z_radius).all(dim=1)


def _finite(t: torch.Tensor, rows: torch.Tensor, cap: float = 0.0) -> torch.Tensor:
    """``t`` with its non-finite entries set to 0 (radii: capped at ``cap``) in the worlds ``rows``."""
    fixed = torch.nan_to_num(t, nan=0.0, posinf=0.0, neginf=0.0) if cap == 0.0 else \
        torch.nan_to_num(t, nan=cap, posinf=cap).clamp(max=cap)
    return torch.where(rows.reshape(-1, *([1] * (t.ndim - 1))), fixed, t)


def _finite_view(obs: Observation, past: torch.Tensor, cap: float) -> Observation:
    """``obs`` as the inner layer sees it: the inner action is discarded in the worlds ``past``
    the tube, so there the dead-reckoned state (which may have diverged) is made finite and the
    radii are capped at the tube limit; an overflowing tube (+inf) never reaches the filter."""
    return dataclasses.replace(obs, z_hat=_finite(obs.z_hat, past), z_meas=_finite(obs.z_meas, past),
                               z_radius=_finite(obs.z_radius, past, cap))


def fallback_mask(obs: Observation, status: torch.Tensor, tube_limit: float, on_infeasible: bool) -> torch.Tensor:
    """``[N]`` bool: the worlds that take the fallback this step (module docstring). ``status [N]``
    the inner layer's filter status (−1 where no filter ran: never uncertified); ``tube_limit``
    in the learned state's units."""
    uncertified = (status != SOLVED) & (status >= 0)
    degraded = obs.degraded | (obs.tube > 0)  # a block isolated, or this step's reading dropped
    fall = uncertified & degraded | past_tube(obs, tube_limit)
    return fall | uncertified if on_infeasible else fall


class FallbackLayer(SafetyLayer):
    """Run ``inner`` and, per world, switch to ``scene.fallback_action(obs, hold)`` (clamped to
    the input bounds) where :func:`fallback_mask` says so; ``SafetyInfo.fallback`` marks those
    worlds. ``hold`` is the scene's fallback memory (``Scene.fallback_hold``; by default each
    world's estimate ``obs.z_hat`` latched on the step it entered the fallback, kept while it stays
    there: hover or brake AT that place, not drift from it); for a scene with
    ``FALLBACK_TAKES_LAST`` also the control applied on the step before (zero before the first
    step), passed as ``last [N, m]``.

    Args:
        inner: the safety layer whose action is kept elsewhere.
        scene: supplies ``fallback_action``, ``FALLBACK_TUBE`` and ``FALLBACK_ON_INFEASIBLE``.
        tube_limit: overrides the scene's ``FALLBACK_TUBE`` (finite, > 0, state units).
    """

    def __init__(self, inner: SafetyLayer, scene: Scene, tube_limit: float | None = None):
        super().__init__(scene)
        limit = float(scene.FALLBACK_TUBE if tube_limit is None else tube_limit)
        if not 0.0 < limit < float("inf"):
            raise ValueError(f"tube_limit: got {limit!r}; accepted: finite, > 0 (state units)")
        self.inner, self.tube_limit = inner, limit
        self.hold = self.active = self.applied = self.last = None
        self.on_infeasible = bool(scene.FALLBACK_ON_INFEASIBLE)
        self.takes_last = bool(scene.FALLBACK_TAKES_LAST)

    def reset(self, episode: Episode) -> None:
        self.inner.reset(episode)
        self.hold = self.active = self.applied = self.last = None

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        past = past_tube(obs, self.tube_limit)
        u, info = self.inner.act(_finite_view(obs, past, self.tube_limit), _finite(u_nom, past))
        fall = fallback_mask(obs, info.status, self.tube_limit, self.on_infeasible)
        if self.active is None:
            self.active = torch.zeros_like(fall)
            self.applied = self.last = torch.zeros_like(u)
        entering = fall & ~self.active
        self.hold = self.scene.fallback_hold(obs, self.hold, entering, fall)
        self.last = torch.where(entering[:, None], self.applied, self.last)
        self.active = fall
        extra = {"last": self.last} if self.takes_last else {}
        u_fb = self.scene.fallback_action(obs, self.hold, **extra)
        u_fb = self.clamp(torch.nan_to_num(u_fb, nan=0.0))  # NaN: a diverged dead reckoning
        u = torch.where(fall[:, None], u_fb.to(u.dtype), u)
        self.applied = u.detach()
        return u, SafetyInfo(info.status, info.slack, info.margin, fallback=fall | info.fallback)
