"""The quadrotor's obstacle-aware guidance (the default ``--nominal guidance``).

A :class:`~bundlewarp.policies.guidance.GuidanceField` gives the desired velocity at the estimated
position: toward the goal, circulating around each fused obstacle estimate inflated by the obstacle
radius, the safety distance, that estimate's certified radius and a clearance, and kept inside the
arena (floor included, faces moved in by the same clearance); it prefers to go over an obstacle
(away from the floor, where the climb to the goal goes anyway) unless the goal's direction clearly
points round one side. The scene's PD velocity loop turns it into the
commanded acceleration, ``a_cmd = k_d (v_des − v̂)`` clamped to the bounds. Built only from the
observation (state estimate, fused obstacle estimates and their radii, goal): never from the true
obstacles.
"""

from __future__ import annotations

import torch

from ..loop import Observation
from ..scenes.quadrotor import ARENA_CLEARANCE, ARENA_HALF, ARENA_HEIGHT, QuadrotorScene
from .base import Policy
from .guidance import GuidanceField, inflated_radii

__all__ = ["QuadrotorGuidance"]


class QuadrotorGuidance(Policy):
    """Guidance around K estimated spheres for a :class:`QuadrotorScene`.

    clearance (m): added to every inflated radius and kept from the arena's safe faces. The default
        0.1 m stays outside where a measurement-aware filter holds the drone: at rest the HOCBF
        row needs ``α1 α2 b ≥ M`` (M its measurement and model-error margin), which put the drone
        0.07–0.09 m outside the safety zone on the paper-scale model (M 1.1–1.4 m/s², α 4 1/s);
        guidance that aims closer is stopped there (the deadlock).
    band (m): the field's influence band outside each ball and inside each face.
    tie_break: weight of "up" in the tangent direction (see :class:`GuidanceField`).
    """

    def __init__(self, scene: QuadrotorScene, clearance: float = 0.1, band: float = 0.1, tie_break: float = 1.0):
        if not 0.0 <= clearance < 0.5:
            raise ValueError(f"clearance: got {clearance!r}; accepted: 0 <= clearance < 0.5 m")
        self.scene, self.clearance = scene, float(clearance)
        edge = ARENA_CLEARANCE + self.clearance
        self.field = GuidanceField(gain=scene.k_p / scene.k_d, v_max=scene.v_max, band=band, wall_band=band,
                                   lower=(-ARENA_HALF + edge, -ARENA_HALF + edge, edge),
                                   upper=(ARENA_HALF - edge, ARENA_HALF - edge, ARENA_HEIGHT - edge),
                                   prefer=(0.0, 0.0, 1.0), tie_break=tie_break)

    def desired_velocity(self, obs: Observation) -> torch.Tensor:
        """``v_des [N, 3]`` m/s at the estimated position."""
        n, k = obs.env_radius.shape
        radii = inflated_radii(self.scene.obstacle_radius, self.scene.d_safe, obs.env_radius, self.clearance)
        return self.field.velocity(obs.z_hat[:, 0:3], obs.goal[:, 0:3], obs.env.reshape(n, k, 3), radii)

    def act(self, obs: Observation) -> torch.Tensor:
        """``a_cmd [N, 3]`` m/s²: the scene's velocity loop on :meth:`desired_velocity`."""
        return self.scene.track_velocity(obs.z_hat, self.desired_velocity(obs))
