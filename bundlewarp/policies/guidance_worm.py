"""Obstacle-aware guidance for the soft worm: steer along the generic guidance field
(:class:`~bundlewarp.policies.guidance.GuidanceField`) evaluated ahead of the body.

The worm is a unicycle-like crawler (``u = [drive ∈ [0, 1], steer ∈ [−1, 1]]``): it cannot move
sideways and turns at ~0.25 rad/s at ~0.09 m/s (a turning radius of ~0.35 m), so it has to start a
detour early. The field is therefore read at a look-ahead point ``q = p̂ + L (cos ψ̂, sin ψ̂)``
(``L`` = :data:`LOOKAHEAD` m, near the head) with the goal shifted by the same offset (so the
attraction is the centre of mass's own, ``goal − p̂``): the obstacles bend it as seen from the head,
which also decides the side of the detour by where the body already points. Each obstacle is a ball around its fused centre *estimate* (``obs.env``)
grown by what could bring the truth closer: ``r_obs + 3 cm + capsule radius + env_radius +``
:data:`CLEARANCE` (the filter's capsule barrier, :meth:`bundlewarp.scenes.worm.WormScene.barrier`).
The field's direction is tracked by the scene's heading controller
(:meth:`~bundlewarp.scenes.worm.WormScene.crawl_toward`), the drive ramps down at the target, and
a world that has come within :data:`ARRIVED` of it stops for good (past the target, a body with a
0.35 m turning radius would otherwise circle it).

Only measurement-derived quantities enter: ``obs.z_hat``, ``obs.env``, ``obs.env_radius`` and the
goal, never ``Episode.obstacles``. The arena walls are left to the filter's rows (the field's arena
faces would turn the body away from targets near the walls).
"""

from __future__ import annotations

import torch

from ..loop import Observation
from ..scenes.worm import PRIOR_SPEED, WormScene
from .base import Policy
from .guidance import GuidanceField, inflated_radii

__all__ = ["WormGuidance", "LOOKAHEAD", "CLEARANCE", "BAND", "ARRIVED"]

LOOKAHEAD = 0.2  # m ahead of the centre of mass (the head is 0.24 m ahead)
CLEARANCE = 0.03  # m added to each inflated obstacle beyond the filter's own margins
BAND = 0.2  # m: influence band of each ball (about half the turning radius)
ARRIVED = 0.03  # m from the target: stop there (the body coasts ~1-3 cm)


class WormGuidance(Policy):
    """``act(obs) -> [drive, steer] [N, 2]`` along the guidance field; see the module docstring."""

    def __init__(self, scene: WormScene):
        if not isinstance(scene, WormScene):
            raise ValueError(f"scene: got {type(scene).__name__}; accepted: the worm scene")
        self.scene = scene
        # no tie-break axis: the side is where the estimate lies off the look-ahead point's line to the goal
        self.field = GuidanceField(gain=2.0, v_max=PRIOR_SPEED, band=BAND, tie_break=0.0)
        self.goal = self.arrived = None

    def reset(self, goal: torch.Tensor) -> None:
        """``goal [N, 3]`` (planar target first)."""
        self.goal = goal[:, :2]
        self.arrived = torch.zeros(goal.shape[0], dtype=torch.bool, device=goal.device)

    def act(self, obs: Observation) -> torch.Tensor:
        if self.goal is None:
            raise RuntimeError("act: call reset(goal) first")
        s, z = self.scene, obs.z_hat
        n = z.shape[0]
        heading = torch.stack([torch.cos(z[:, 2]), torch.sin(z[:, 2])], 1)
        look = z[:, :2] + LOOKAHEAD * heading
        centres = obs.env.reshape(n, -1, 2)
        radii = inflated_radii(s.obstacle_radius, s.safety_margin + s.capsule_radius, obs.env_radius, CLEARANCE)
        direction = self.field.velocity(look, self.goal + LOOKAHEAD * heading, centres, radii)
        dist = (self.goal - z[:, :2]).norm(dim=1)
        self.arrived = self.arrived | (dist <= ARRIVED)
        u = s.crawl_toward(z, direction, dist)
        return torch.stack([torch.where(self.arrived, 0.0, u[:, 0]), u[:, 1]], 1)
