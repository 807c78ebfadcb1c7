"""Obstacle-aware guidance of the Franka Panda: the straight joint-space motion to the goal
configuration, its flange velocity bent around the cubes' estimates and above the table, mapped
back through the Jacobian (damped least squares); the rest of the joint-space motion (its
null-space part: the posture toward the goal configuration) and the joint-limit avoidance stay.

Built only from what a controller may know (:class:`~bundlewarp.loop.Observation`): the state
estimate ``z_hat``, its reading's certified radius ``z_radius``, the fused cube-centre estimates
``env [N, 3K]`` with their certified radii ``env_radius [N, K]``, and the goal
``[p_goal (3), q_goal (7)]``. Never ``Episode.obstacles``.

Per step, with ``q̇_s`` the scene's straight joint velocity (:meth:`FrankaScene.goal_velocity`)
and ``v = J q̇_s`` its flange velocity: for the table and each cube, ``s`` is the clearance of the
flange from the obstacle inflated by d_safe (the table: its 5 cm), the estimate's radius, the
first-order flange uncertainty along the obstacle's normal ``n`` (``Σ_j |n·J_j| δq_j``, the
measurement-aware filter's own first-order margin) and a buffer that keeps the path outside the
filter's stand-off (the two would otherwise meet at the same surface and stall); near the goal
that inflation shrinks so that a goal close to a cube stays reachable; within a band ``s < w``
the part of ``v`` toward the obstacle is removed with weight
``λ = clamp(1 − s/w, 0, 1)`` and given back along the surface (toward the goal side, with an
escape bias up and away from the cube's centre, so a head-on approach goes around the nearest
edge or over the top: cubes float above the table), and inside
(``s < 0``) a repulsion ``k_r(−s) n`` is added. Then ``q̇ = q̇_s + J⁺(v' − v)`` (``J⁺ = Jᵀ(JJᵀ + μ²I)⁻¹``),
scaled to ``‖q̇‖∞ ≤ v_max``, plus the limit avoidance, into the scene's computed-torque law with
nominal constants.
"""

from __future__ import annotations

import torch

from ..loop import Observation
from ..scenes.franka import DOF, TABLE_CLEARANCE, FrankaScene
from .base import Policy

__all__ = ["FrankaGuidance"]


class FrankaGuidance(Policy):
    """Guidance around the cubes' estimates (module docstring).

    Args:
        scene: a :class:`~bundlewarp.scenes.franka.FrankaScene` (its kinematics, gains and
            computed-torque law; never its episode).
        band: width ``w`` of the zone where the flange velocity is bent [m] (> 0).
        buffer: extra clearance beyond d_safe, the estimate's radius and the flange uncertainty [m] (≥ 0).
        damping: ``μ`` of the damped least-squares inverse [m] (> 0).
        bias: weight of the escape direction (up plus away from the cube's centre, along its
            surface) in the redirect, per unit of removed speed (≥ 0).
        repulsion: ``k_r`` [1/s] inside the inflated obstacle (≥ 0).
    """

    def __init__(self, scene: FrankaScene, band: float = 0.1, buffer: float = 0.03, damping: float = 0.05,
                 bias: float = 1.0, repulsion: float = 5.0):
        if not isinstance(scene, FrankaScene):
            raise ValueError(f"scene: got {type(scene).__name__}; accepted: a FrankaScene")
        for name, v, positive in (("band", band, True), ("buffer", buffer, False), ("damping", damping, True),
                                  ("bias", bias, False), ("repulsion", repulsion, False)):
            if not (v > 0 if positive else v >= 0) or v == float("inf"):
                raise ValueError(f"{name}: got {v!r}; accepted: finite, {'> 0' if positive else '>= 0'}")
        self.scene = scene
        self.band, self.buffer, self.damping = float(band), float(buffer), float(damping)
        self.bias, self.repulsion = float(bias), float(repulsion)

    def act(self, obs: Observation) -> torch.Tensor:
        sc = self.scene
        z = obs.z_hat
        q = z[:, :DOF]
        n_w = q.shape[0]
        with torch.no_grad():
            a, o, p = sc.kin.screw_frames(q)
            jac = torch.linalg.cross(a, p[:, None] - o).transpose(1, 2)  # [N, 3, 7]: column j = a_j × (p − o_j)
            dq = obs.z_radius[:, :DOF]
            v_goal = sc.goal_velocity(q, obs.goal[:, 3:])
            v = (jac @ v_goal[..., None])[..., 0]  # [N, 3] flange velocity of the straight motion
            up = torch.tensor([0.0, 0.0, 1.0], device=q.device).expand(n_w, 3)
            centres = obs.env.reshape(n_w, -1, 3)
            goal = obs.goal[:, :3]
            to_goal = (p - goal).norm(dim=1)
            bent = self._bend(v, up, p[:, 2] - TABLE_CLEARANCE, jac, dq, goal[:, 2] - TABLE_CLEARANCE, to_goal)
            for k in range(centres.shape[1]):
                dist, normal = _box_distance(p, centres[:, k], sc.cube_half)
                inflate = sc.d_safe + obs.env_radius[:, k]
                goal_clear = _box_distance(goal, centres[:, k], sc.cube_half)[0] - inflate
                bent = self._bend(bent, normal, dist - inflate, jac, dq, goal_clear, to_goal, p - centres[:, k])
            jjt = jac @ jac.transpose(1, 2) + self.damping ** 2 * torch.eye(3, device=q.device)
            v_des = v_goal + (jac.transpose(1, 2) @ torch.linalg.solve(jjt, (bent - v)[..., None]))[..., 0]
            v_des = v_des * (sc.v_max / v_des.abs().max(1, keepdim=True).values.clamp_min(1e-9)).clamp_max(1.0)
            return sc.computed_torque(z, v_des + sc.limit_velocity(q))

    def _bend(self, v, normal, clearance, jac, dq, goal_clear, to_goal, offset=None):
        """``v [N, 3]`` bent away from one obstacle of outward ``normal [N, 3]`` at nominal
        ``clearance [N]`` (m, before the uncertainty and the buffer). Near the goal (``to_goal
        [N]`` m away, at nominal clearance ``goal_clear [N]``) the uncertainty and buffer shrink
        to at most ``goal_clear / 2 + to_goal``, so a goal close to an obstacle stays reachable.
        With the flange's ``offset [N, 3]`` from the obstacle's centre the removed speed is given
        back along the surface, biased up and away from the centre; without (the table), it is not."""
        unc = ((normal[:, :, None] * jac).sum(1).abs() * dq).sum(1)  # Σ_j |n·J_j| δq_j
        s = clearance - torch.minimum(unc + self.buffer, 0.5 * goal_clear.clamp_min(0.0) + to_goal)
        lam = (1.0 - s / self.band).clamp(0.0, 1.0)
        vn = (v * normal).sum(1)
        inward = (lam * (-vn).clamp_min(0.0))[:, None]  # removed speed toward the obstacle
        out = v + inward * normal
        if offset is not None:
            up = torch.zeros_like(v)
            up[:, 2] = 1.0
            side = _tangential(offset, normal) / offset.norm(dim=1, keepdim=True).clamp_min(1e-9)  # continuous
            along = _tangential(v, normal)
            # escape: up along the surface (cubes float above the table; with bias < 2 it cannot
            # cancel a downward ‖v_t‖ = |v_n|, the only stall point) and, where the approach is
            # nearly head-on (‖v_t‖ < |v_n| / 2), away from the centre
            head_on = (vn.abs() - 2.0 * along.norm(dim=1)).clamp_min(0.0)[:, None]
            t = along + self.bias * (vn.abs()[:, None] * _tangential(up, normal) + head_on * side)
            t = t + 1e-6 * torch.linalg.cross(normal, torch.tensor([0.6, 0.8, 0.0], device=v.device).expand_as(v))
            out = out + inward * t / t.norm(dim=1, keepdim=True)
        return out + (self.repulsion * (-s).clamp_min(0.0))[:, None] * normal


def _tangential(w: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """The part of ``w [N, 3]`` along the surface of unit ``normal [N, 3]``."""
    return w - (w * normal).sum(1, keepdim=True) * normal


def _box_distance(p: torch.Tensor, centre: torch.Tensor, half: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance ``[N]`` m from ``p [N, 3]`` to the axis-aligned cube (``centre [N, 3]``,
    half edge ``half``) and its outward unit normal ``[N, 3]`` (the nearest face's inside)."""
    rel = p - centre
    d = rel.abs() - half
    outside = d.clamp_min(0.0)
    dist_out = outside.norm(dim=1)
    sign = torch.where(rel >= 0, 1.0, -1.0)
    face = torch.nn.functional.one_hot(d.argmax(1), 3).to(p.dtype)
    is_out = (dist_out > 0)[:, None]
    normal = torch.where(is_out, outside / dist_out.clamp_min(1e-12)[:, None], face) * sign
    return torch.where(is_out[:, 0], dist_out, d.max(1).values), normal
