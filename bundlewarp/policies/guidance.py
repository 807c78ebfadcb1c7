"""A generic obstacle-avoiding guidance field (2-D or 3-D), pure torch and batched over worlds.

:class:`GuidanceField` maps a position to a desired velocity: goal attraction
``v₀ = gain (goal − p)`` (saturated at ``v_max``), bent around K inflated balls and kept inside an
axis-aligned arena. The balls are what a controller may know: centre *estimates* and radii grown by
everything that could make the truth closer (see :func:`inflated_radii`).

Around each ball (centre c, radius R), with ``n = (p − c)/‖p − c‖`` and a weight ``w`` that is 1
on the ball and falls smoothly (smoothstep) to 0 at ``band`` metres outside it:

- the inward part of the velocity, ``a = max(−v·n, 0)``, is removed and the same speed is turned
  into the tangent direction ``t̂`` (circulation): ``v ← v + w a (n + t̂)``; ``t̂`` is the goal
  direction's tangential part plus ``tie_break·‖v‖`` times the tangential part of ``prefer``
  (which decides the side where the goal lies straight behind the ball: no stagnation point);
- inside the ball the field also pushes out at ``gain·(R − d)``.

Balls are applied farthest first, so the nearest ball has the last word. A ball never swallows the
goal: on the goal's side of a ball (the angle at the centre between the position and the goal
below 60°, blended to 90°) its radius is capped ``goal_gap`` metres short of the goal's distance
from the centre; elsewhere it keeps its full radius, so the field goes round the whole ball first
and then comes in to a goal close to it (the safety filter, not this field, is what keeps the true
state safe). Arena faces (``lower``/``upper``,
already shrunk by any clearance) remove the outward velocity component within ``wall_band`` and
push back in outside. The result is saturated at ``v_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["GuidanceField", "inflated_radii"]


def inflated_radii(obstacle_radius, safety: float, env_radius: torch.Tensor, clearance: float) -> torch.Tensor:
    """``[N, K]`` m: obstacle radius + safety distance + certified estimate radius + clearance.

    ``obstacle_radius``: scalar or ``[N, K]`` (m); ``env_radius [N, K]`` (m, one certified radius
    per obstacle centre estimate)."""
    if safety < 0 or clearance < 0:
        raise ValueError(f"safety, clearance: got {safety}, {clearance}; accepted: >= 0 m")
    return obstacle_radius + safety + env_radius + clearance


def _smooth_weight(s: torch.Tensor) -> torch.Tensor:
    """1 for s <= 0, 0 for s >= 1, smoothstep between."""
    x = s.clamp(0.0, 1.0)
    return 1.0 - x * x * (3.0 - 2.0 * x)


def _tangential(v: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    return v - (v * n).sum(-1, keepdim=True) * n


@dataclass(frozen=True)
class GuidanceField:
    """Desired-velocity field; see the module docstring.

    gain (1/s): goal attraction. v_max (m/s): speed limit. band (m): influence band outside each
    ball. lower, upper: arena corners ``[D]`` (m) the position must stay within, or ``None``.
    wall_band (m): influence band inside each face. prefer: tie-break direction ``[D]`` (default the
    last axis: "up" in 3-D). tie_break: its weight relative to the speed. goal_gap (m): how far
    short of the goal each ball's radius is capped.
    """

    gain: float = 2.0
    v_max: float = 0.5
    band: float = 0.1
    lower: tuple[float, ...] | None = None
    upper: tuple[float, ...] | None = None
    wall_band: float = 0.1
    prefer: tuple[float, ...] | None = None
    tie_break: float = 0.3
    goal_gap: float = 0.02

    def __post_init__(self):
        for name in ("gain", "v_max", "band", "wall_band"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: got {value!r}; accepted: a finite number > 0")
        for name in ("tie_break", "goal_gap"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: got {value!r}; accepted: a finite number >= 0")
        if (self.lower is None) != (self.upper is None):
            raise ValueError("lower, upper: give both arena corners or neither")
        if self.lower is not None and (len(self.lower) != len(self.upper)
                                       or any(lo >= hi for lo, hi in zip(self.lower, self.upper))):
            raise ValueError(f"lower, upper: got {self.lower}, {self.upper}; accepted: equal lengths, lower < upper")

    def _check(self, p, goal, centres, radii) -> None:
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise ValueError(f"p: shape {tuple(p.shape)}; accepted: [N, D] with D = 2 or 3")
        n, d = p.shape
        if goal.shape != (n, d):
            raise ValueError(f"goal: shape {tuple(goal.shape)}; accepted: [{n}, {d}]")
        if centres.ndim != 3 or centres.shape[0] != n or centres.shape[2] != d:
            raise ValueError(f"centres: shape {tuple(centres.shape)}; accepted: [{n}, K, {d}]")
        if radii.shape != centres.shape[:2] or (radii < 0).any():
            raise ValueError(f"radii: shape {tuple(radii.shape)}; accepted: [{n}, {centres.shape[1]}], >= 0 m")
        for name, size in (("lower", None if self.lower is None else len(self.lower)),
                           ("prefer", None if self.prefer is None else len(self.prefer))):
            if size is not None and size != d:
                raise ValueError(f"{name}: has {size} entries for positions of dimension {d}")

    def velocity(self, p: torch.Tensor, goal: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor
                 ) -> torch.Tensor:
        """Desired velocity ``[N, D]`` (m/s) at ``p [N, D]`` toward ``goal [N, D]`` around balls
        ``centres [N, K, D]``, ``radii [N, K]`` (m; K may be 0)."""
        self._check(p, goal, centres, radii)
        kw = {"dtype": p.dtype, "device": p.device}
        d = p.shape[1]
        v = self.gain * (goal - p)
        v = v * (self.v_max / v.norm(dim=1, keepdim=True).clamp_min(self.v_max))
        prefer = torch.zeros(d, **kw)
        prefer[-1] = 1.0
        if self.prefer is not None:
            prefer = torch.tensor(self.prefer, **kw)
        # the tie-break direction, plus a little of the first axis for where ``prefer`` is itself normal
        tie = torch.zeros(d, **kw)
        tie[0] = 1e-3
        tie = self.tie_break * (prefer + tie)
        rel = p[:, None, :] - centres                                        # [N, K, D]
        dist = rel.norm(dim=-1).clamp_min(1e-9)                              # [N, K]
        to_goal = goal[:, None, :] - centres
        goal_dist = to_goal.norm(dim=-1).clamp_min(1e-9)
        goal_side = (2.0 * (rel * to_goal).sum(-1) / (dist * goal_dist)).clamp(0.0, 1.0)  # 1 within 60°
        radii = radii - goal_side * (radii - (goal_dist - self.goal_gap).clamp_min(0.0)).clamp_min(0.0)
        for k in dist.argsort(dim=1, descending=True).T:                     # farthest first
            idx = k[:, None]
            r, c = dist.gather(1, idx), radii.gather(1, idx)                 # [N, 1]
            n = rel.gather(1, idx[:, :, None].expand(-1, 1, d))[:, 0] / r    # [N, D]
            w = _smooth_weight((r - c) / self.band)
            inward = (-(v * n).sum(1, keepdim=True)).clamp_min(0.0)
            speed = v.norm(dim=1, keepdim=True)
            t = _tangential(v + speed * tie, n)
            t_hat = t / t.norm(dim=1, keepdim=True).clamp_min(1e-9)
            v = v + w * inward * (n + t_hat) + self.gain * (c - r).clamp_min(0.0) * n
        if self.lower is not None:
            lo, hi = torch.tensor(self.lower, **kw), torch.tensor(self.upper, **kw)
            for gap, sign in ((p - lo, 1.0), (hi - p, -1.0)):              # sign: inward direction
                w = _smooth_weight(gap / self.wall_band)
                outward = (-sign * v).clamp_min(0.0)
                v = v + sign * (w * outward + self.gain * (-gap).clamp_min(0.0))
        return v * (self.v_max / v.norm(dim=1, keepdim=True).clamp_min(self.v_max))
