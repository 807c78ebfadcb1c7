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
obstacle's certified estimate radius plus :data:`CLEARANCE` plus the filter's margin at rest
(:func:`stop_margin`: where the body goes, the measurement-aware rows still accept a stop; without
it the guidance led the body to b ≈ 5 cm, where the rows, needing b ≳ 14 cm at rest, were
infeasible even for u = 0), and the arena rows above 0, and
takes the one that reaches the target first (none clear: the one with the largest worst margin).
Hysteresis: a manoeuvre whose first steer reverses the sign of the last command counts as clear
(and, when none is clear, as better) only by a margin of :data:`HYSTERESIS` more (one gait cycle's
crawl); without it the search flipped the steer between ±1 every cycle along the boundary of the
clear set (measured on the MPM from step ~11 of a quick trial).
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
from ..scenes.worm import AXIS_HALF, GAIT_FREQ, PRIOR_SPEED, PRIOR_YAW, TURN_RADIUS, GaitPrior, WormScene
from .base import Policy

__all__ = ["WormGuidance", "plan_arcs", "stop_margin", "CLEARANCE", "ARRIVED", "PASSING", "HOLDS", "HORIZON",
           "HYSTERESIS", "PURSUE_BONUS", "STEER_LEVELS"]

CLEARANCE = 0.01  # m kept beyond the filter's own margins (capsule, r_obs, 3 cm, certified radius)
ARRIVED = 0.03  # m from the target: stop there (the body coasts ~1-3 cm)
PASSING = 0.04  # m: ... or stop here once the distance starts growing (the crawler passes by, it cannot turn onto it)
HOLDS = 24  # manoeuvres per side: full steer for 0..23 cycles (0-3.7 s, up to ~0.9 rad of turn)
STEER_LEVELS = (-1.0, 1.0)  # steer held in the first phase of a manoeuvre (the MPM body turns at ±0.23-0.27
                            # rad/s at ±1 but only ±0.04-0.09 at ±0.25-0.5: the crawl model's linear yaw holds at ±1)
PURSUE_BONUS = 10  # control steps: a clear straight pursuit wins unless a manoeuvre arrives this much earlier
HORIZON = 80  # control steps rolled out (12.8 s: the ~1 m path at ~0.085-0.1 m/s)
HYSTERESIS = PRIOR_SPEED / GAIT_FREQ  # m: 1.6 cm, one gait cycle's crawl (a plan at the clear set's
                                      # boundary cannot flip back within the cycle its first action takes)


def stop_margin(z_radius: torch.Tensor, model_error: torch.Tensor, alpha1: float, alpha2: float,
                lever: float = AXIS_HALF) -> torch.Tensor:
    """``[N]`` m: the first-order margin the measurement-aware HOCBF row of a planar barrier with
    ``‖∂b/∂p‖ ≤ 1`` and ``|∂b/∂ψ| ≤ a`` (``lever``; the capsule's half-axis by default) subtracts
    at rest, in metres of barrier (divided by κ = α1·α2), beyond the obstacle estimate's own radius:
    ``‖δp‖ + a δψ + (‖e_v̇‖ + a e_ψ̈ + (α1 + α2)(‖δv‖ + a δψ̇)) / κ``, ``z_radius [N, 6]`` the
    state's certified radius and ``model_error [6]`` the model's error bound (``bundlewarp.mcbf``:
    the pose radius enters through b, the rates through ψ1 = ḃ + α1 b, the model error through q̈)."""
    a, kappa = lever, alpha1 * alpha2
    pose = z_radius[:, :2].norm(dim=1) + a * z_radius[:, 2]
    rate = z_radius[:, 3:5].norm(dim=1) + a * z_radius[:, 5]
    model = model_error[3:5].norm() + a * model_error[5]
    return pose + (model + (alpha1 + alpha2) * rate) / kappa


def plan_arcs(scene: WormScene, z: torch.Tensor, goal: torch.Tensor, env: torch.Tensor, margin: torch.Tensor,
              holds: int = HOLDS, horizon: int = HORIZON, last_steer: torch.Tensor | None = None,
              hysteresis: float = HYSTERESIS, wall_margin: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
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
    straight nominal). ``last_steer [N]`` (default none): the last command's steer; a manoeuvre
    whose first steer has the opposite sign has ``hysteresis`` m taken off its worst margin (a
    Schmitt trigger on the steer's sign). ``wall_margin [N]`` m (default 0) is subtracted from the
    arena rows. Returns ``(hold [N] bool: steer now, side [N]: that steer)``."""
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
    wm = 0.0 if wall_margin is None else wall_margin.repeat_interleave(m)[:, None]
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
        if t == 0:
            first = steer
        drive = torch.where(k_w > t, torch.ones_like(dist), pursue[:, 0])
        arrive = torch.where((dist <= ARRIVED) & (arrive >= horizon), float(t), arrive)
        drive = torch.where(arrive < horizon, torch.zeros_like(drive), drive)  # stopped there, as the policy does
        zz = zz + dt * prior(zz, torch.stack([drive, steer], 1))
        b = scene.barrier(zz, e)
        obstacle = b[:, :K] - mg
        # the filter's first HOCBF condition, ḃ + α1 b ≥ 0, in metres: b + ḃ/α1
        approach = obstacle + (obstacle - prev) / (dt * alpha1)
        prev = obstacle
        worst = torch.minimum(worst, torch.cat([obstacle, b[:, K:] - wm], 1).min(1).values)
        rush = torch.maximum(rush, (-approach.min(1).values).clamp_min(0.0))
    closest = torch.minimum(closest, (g - zz[:, :2]).norm(dim=1))
    cost = torch.where(arrive < horizon, arrive, horizon + closest / (0.1 * dt)) + rush / (0.1 * dt)
    if last_steer is not None:  # Schmitt trigger: reversing the steer must win by the band
        worst = torch.where(first * last_steer.repeat_interleave(m) < 0, worst - hysteresis, worst)
    cost = torch.where((worst >= 0.0) & (k_w == 0), cost - PURSUE_BONUS, cost)
    cost = torch.where(worst >= 0.0, cost, 1e6 - worst).reshape(n, m)
    best = cost.argmin(1)
    return k[best] > 0, side[best]


class WormGuidance(Policy):
    """``act(obs) -> [drive, steer] [N, 2]`` by :func:`plan_arcs`; see the module docstring.

    Args:
        scene: the worm scene.
        model_error: ``[6]`` the filter's model-error bound (the learned model's, per learned-state
            channel); with it each obstacle's clearance includes :func:`stop_margin` at the scene's
            ``CBF_GAINS``; ``None``: the estimate's radius and :data:`CLEARANCE` only.
        hysteresis: m, the Schmitt band of the return to the pursuit (:func:`plan_arcs`), >= 0.
    """

    def __init__(self, scene: WormScene, model_error: torch.Tensor | None = None, hysteresis: float = HYSTERESIS):
        if not isinstance(scene, WormScene):
            raise ValueError(f"scene: got {type(scene).__name__}; accepted: the worm scene")
        if model_error is not None and (model_error.shape != (6,) or not torch.isfinite(model_error).all()
                                        or (model_error < 0).any()):
            raise ValueError(f"model_error: got shape {tuple(model_error.shape)}; accepted: [6] finite values >= 0")
        if not hysteresis >= 0.0:
            raise ValueError(f"hysteresis: got {hysteresis!r}; accepted: >= 0 (m)")
        self.scene, self.model_error, self.hysteresis = scene, model_error, float(hysteresis)
        # |∂b/∂ψ| of the capsule rows (≤ its half-axis) and of the wall rows (≤ the outline's reach)
        self.lever = max(AXIS_HALF, float(scene.outline.norm(dim=1).max()))
        self.goal = self.arrived = self.last = self.steer = None

    def reset(self, goal: torch.Tensor) -> None:
        """``goal [N, 3]`` (planar target first)."""
        self.goal = goal[:, :2]
        self.arrived = torch.zeros(goal.shape[0], dtype=torch.bool, device=goal.device)
        self.steer = torch.zeros(goal.shape[0], device=goal.device)
        self.last = torch.full((goal.shape[0],), float("inf"), device=goal.device)

    def act(self, obs: Observation) -> torch.Tensor:
        if self.goal is None:
            raise RuntimeError("act: call reset(goal) first")
        s, z = self.scene, obs.z_hat
        margin, walls = obs.env_radius + CLEARANCE, None
        if self.model_error is not None:
            gains = s.CBF_GAINS
            walls = stop_margin(obs.z_radius, self.model_error.to(z.device), gains["alpha1"], gains["alpha2"],
                                lever=self.lever).nan_to_num(nan=2.0).clamp(max=2.0)  # unbounded or NaN: nothing clear
            margin = margin + walls[:, None]
        hold, side = plan_arcs(s, z, self.goal, obs.env, margin, last_steer=self.steer, hysteresis=self.hysteresis,
                               wall_margin=walls)
        to_goal = self.goal - z[:, :2]
        dist = to_goal.norm(dim=1)
        u = s.crawl_toward(z, to_goal, dist)
        u = torch.where(hold[:, None], torch.stack([torch.ones_like(side), side], 1), u)
        # stop within ARRIVED, or within PASSING once the distance grows again (the closest approach passed)
        self.arrived = self.arrived | (dist <= ARRIVED) | ((dist <= PASSING) & (dist > self.last))
        self.last = dist
        u = torch.where(self.arrived[:, None], torch.zeros_like(u), u)  # arrived: stop, no tonic steer either
        self.steer = u[:, 1]
        return u
