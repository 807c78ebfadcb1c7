"""Obstacle-aware guidance for the soft worm: a short-horizon manoeuvre search on the scene's
crawl model around the inflated obstacle estimates.

The worm is a unicycle-like crawler (``u = [drive ∈ [0, 1], steer ∈ [−1, 1]]``): it cannot move
sideways and turns on a radius of ~0.37 m (:data:`~bundlewarp.scenes.worm.TURN_RADIUS`), so a
detour must begin at once and turn back toward the target as early as the obstacle allows; with
the protocol's target only 0.33–0.42 m behind the obstacle, a field that circulates round the
obstacle until the target is in view (the generic :class:`~bundlewarp.policies.guidance.GuidanceField`,
the previous guidance; or heading for the tangent of the inflated disc) carries the body past the
target and round it (measured on the crawl prior at 0.1 m/s over 64 protocol samples: 7 and 0 of
64 targets reached; this search: 14 of 16 at the turning speed; ``tests/test_guidance_worm.py``
checks that it reaches more targets than the field).

So, per step and world, :func:`plan_arcs` rolls out 2 × :data:`HOLDS` manoeuvres on the crawl
model (:class:`~bundlewarp.scenes.worm.GaitPrior`, the nominal body's fixed constants at its
turning speed: turning radius 0.37 m): full steer (±1) held for k = 0 … HOLDS − 1 cycles, then the scene's heading
controller toward the target, :data:`HORIZON` steps; it keeps those whose capsule barrier
(:meth:`bundlewarp.scenes.worm.WormScene.barrier`: capsule radius, r_obs, 3 cm) stays above each
obstacle's certified estimate radius plus :data:`CLEARANCE`, and the arena rows above 0, and
takes the one that reaches the target first (none clear: the one with the largest worst margin).
Its first action is applied (that steer at full drive now, or crawl toward the target), and the search
is repeated the next step (receding horizon). A world that has come within :data:`ARRIVED` of the
target, or within :data:`PASSING` once its distance grows again, stops for good, ``u = [0, 0]``
(past it, a body with a 0.37 m turning radius would otherwise circle it; a steer at drive 0 would
still bend the body and swing its ends).

Only measurement-derived quantities enter: ``obs.z_hat``, ``obs.env``, ``obs.env_radius`` and the
goal, never ``Episode.obstacles``.
"""

from __future__ import annotations

import torch

from ..loop import Observation
from ..scenes.worm import PRIOR_YAW, TURN_RADIUS, GaitPrior, WormScene
from .base import Policy

__all__ = ["WormGuidance", "plan_arcs", "CLEARANCE", "ARRIVED", "PASSING", "HOLDS", "HORIZON", "PURSUE_BONUS", "STEER_LEVELS"]

CLEARANCE = 0.01  # m kept beyond the filter's own margins (capsule, r_obs, 3 cm, certified radius)
ARRIVED = 0.03  # m from the target: stop there (the body coasts ~1-3 cm)
PASSING = 0.04  # m: ... or stop here once the distance starts growing (the crawler passes by, it cannot turn onto it)
HOLDS = 24  # manoeuvres per side: full steer for 0..23 cycles (0-3.7 s, up to ~0.9 rad of turn)
STEER_LEVELS = (-1.0, 1.0)  # steer held in the first phase of a manoeuvre (the MPM body turns at ±0.23-0.27
                            # rad/s at ±1 but only ±0.04-0.09 at ±0.25-0.5: the crawl model's linear yaw holds at ±1)
PURSUE_BONUS = 10  # control steps: a clear straight pursuit wins unless a manoeuvre arrives this much earlier
HORIZON = 80  # control steps rolled out (12.8 s: the ~1 m path at ~0.085-0.1 m/s)


def plan_arcs(scene: WormScene, z: torch.Tensor, goal: torch.Tensor, env: torch.Tensor, margin: torch.Tensor,
              holds: int = HOLDS, horizon: int = HORIZON) -> tuple[torch.Tensor, torch.Tensor]:
    """Pick, per world, the quickest of ``2·holds`` manoeuvres that keeps the inflated barrier clear
    on the crawl model :class:`~bundlewarp.scenes.worm.GaitPrior` of the nominal body (no per-world
    knowledge) at its measured turning speed ``TURN_RADIUS · PRIOR_YAW`` = 0.0925 m/s (its turning
    radius is then :data:`~bundlewarp.scenes.worm.TURN_RADIUS`; the straight 0.1 m/s of the prior
    gives 0.4 m and plans detours too wide to reach a target behind the obstacle): full drive at a steer of :data:`STEER_LEVELS` for
    ``k = 0, 1, …, holds − 1`` cycles, then :meth:`~bundlewarp.scenes.worm.WormScene.crawl_toward` the target, rolled out
    ``horizon`` control steps from the estimate ``z [N, 6]``.

    ``env [N, 2K]`` obstacle centre estimates, ``margin [N, K]`` m subtracted from the scene's
    capsule barrier (certified radius + clearance); a manoeuvre is clear while every obstacle row
    ``b`` and the wall rows stay ≥ 0. Cost: the first step within :data:`ARRIVED` of the target
    (``horizon`` + the closest approach / 0.1 m/s / dt when it never arrives); an unclear manoeuvre costs
    ``1e6 − its worst margin``; plus, in steps at 0.1 m/s, how far it approaches faster than the
    filter's first HOCBF condition allows (``max(0, −(b + ḃ/α1))``, α1 from ``scene.CBF_GAINS``: a
    soft term, so that a plant faster than this model is not left without a clear manoeuvre); a
    clear pursuit (``k = 0``) is preferred unless another manoeuvre
    arrives :data:`PURSUE_BONUS` steps earlier (where nothing is in the way the guidance is the
    straight nominal). Returns ``(hold [N] bool: steer now, side [N]: that steer)``."""
    n, K = z.shape[0], margin.shape[1]
    levels = torch.tensor(STEER_LEVELS, device=z.device)
    m = len(STEER_LEVELS) * holds
    dt, prior = scene.spec.dt, GaitPrior(speed=TURN_RADIUS * PRIOR_YAW)
    side = levels.repeat_interleave(holds)                                                 # [M]
    k = torch.arange(holds, device=z.device).repeat(len(STEER_LEVELS))                    # [M]
    zz = z.detach().repeat_interleave(m, 0)                                                # [N·M, 6]
    g = goal.repeat_interleave(m, 0)
    e = env.repeat_interleave(m, 0)
    mg = margin.repeat_interleave(m, 0)
    side_w, k_w = side.repeat(n), k.repeat(n)
    alpha1 = scene.CBF_GAINS["alpha1"]
    worst = torch.full((n * m,), float("inf"), device=z.device)
    rush = torch.zeros(n * m, device=z.device)
    prev = scene.barrier(zz, e)[:, :K] - mg
    arrive = torch.full((n * m,), float(horizon), device=z.device)
    closest = torch.full((n * m,), float("inf"), device=z.device)
    for t in range(horizon):
        to_goal = g - zz[:, :2]
        dist = to_goal.norm(dim=1)
        closest = torch.minimum(closest, dist)
        pursue = scene.crawl_toward(zz, to_goal, dist)
        steer = torch.where(k_w > t, side_w, pursue[:, 1])
        drive = torch.where(k_w > t, torch.ones_like(dist), pursue[:, 0])
        arrive = torch.where((dist <= ARRIVED) & (arrive >= horizon), float(t), arrive)
        drive = torch.where(arrive < horizon, torch.zeros_like(drive), drive)  # stopped there, as the policy does
        zz = zz + dt * prior(zz, torch.stack([drive, steer], 1))
        b = scene.barrier(zz, e)
        obstacle = b[:, :K] - mg
        # the filter's first HOCBF condition, ḃ + α1 b ≥ 0, in metres: b + ḃ/α1
        approach = obstacle + (obstacle - prev) / (dt * alpha1)
        prev = obstacle
        worst = torch.minimum(worst, torch.cat([obstacle, b[:, K:]], 1).min(1).values)
        rush = torch.maximum(rush, (-approach.min(1).values).clamp_min(0.0))
    closest = torch.minimum(closest, (g - zz[:, :2]).norm(dim=1))
    cost = torch.where(arrive < horizon, arrive, horizon + closest / (0.1 * dt)) + rush / (0.1 * dt)
    cost = torch.where((worst >= 0.0) & (k_w == 0), cost - PURSUE_BONUS, cost)
    cost = torch.where(worst >= 0.0, cost, 1e6 - worst).reshape(n, m)
    best = cost.argmin(1)
    return k[best] > 0, side[best]


class WormGuidance(Policy):
    """``act(obs) -> [drive, steer] [N, 2]`` by :func:`plan_arcs`; see the module docstring."""

    def __init__(self, scene: WormScene):
        if not isinstance(scene, WormScene):
            raise ValueError(f"scene: got {type(scene).__name__}; accepted: the worm scene")
        self.scene = scene
        self.goal = self.arrived = self.last = None

    def reset(self, goal: torch.Tensor) -> None:
        """``goal [N, 3]`` (planar target first)."""
        self.goal = goal[:, :2]
        self.arrived = torch.zeros(goal.shape[0], dtype=torch.bool, device=goal.device)
        self.last = torch.full((goal.shape[0],), float("inf"), device=goal.device)

    def act(self, obs: Observation) -> torch.Tensor:
        if self.goal is None:
            raise RuntimeError("act: call reset(goal) first")
        s, z = self.scene, obs.z_hat
        hold, side = plan_arcs(s, z, self.goal, obs.env, obs.env_radius + CLEARANCE)
        to_goal = self.goal - z[:, :2]
        dist = to_goal.norm(dim=1)
        u = s.crawl_toward(z, to_goal, dist)
        u = torch.where(hold[:, None], torch.stack([torch.ones_like(side), side], 1), u)
        # stop within ARRIVED, or within PASSING once the distance grows again (the closest approach passed)
        self.arrived = self.arrived | (dist <= ARRIVED) | ((dist <= PASSING) & (dist > self.last))
        self.last = dist
        return torch.where(self.arrived[:, None], torch.zeros_like(u), u)  # arrived: stop, no tonic steer either
