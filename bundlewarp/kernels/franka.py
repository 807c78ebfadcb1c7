"""Warp kernels of the Franka Panda scene: state packing and the joint-torque writer.
Pure Warp: no torch, no scene imports.

Conventions (shared with ``bundlewarp.scenes.franka``):
- state ``x [N, 14] = [q (7) rad, q̇ (7) rad/s]``; Newton's ``joint_q`` / ``joint_qd`` hold the
  same numbers flattened world-major (``7 w + j``), one revolute joint per DOF.
- control ``u [N, 7]`` joint torques [N m], clamped to ``±tau_max`` here (the motor limit).
- joint friction per world and joint: viscous ``b [N m s/rad]`` and Coulomb ``f_c [N m]``,
  smoothed as ``f_c tanh(q̇ / v_s)`` with ``v_s [rad/s]`` per joint, so the torque reaching the
  joint is ``τ = clamp(u) − b q̇ − f_c tanh(q̇ / v_s)``; it is written into ``control.joint_f``.
"""

from __future__ import annotations

import warp as wp

DOF = wp.constant(7)


@wp.kernel
def state_to_joints(x: wp.array2d[float], joint_q: wp.array[float], joint_qd: wp.array[float]):
    """``x [N, 14]`` -> ``joint_q``, ``joint_qd`` ``[7 N]``. Launch with ``dim=(N, 7)``."""
    i, j = wp.tid()
    joint_q[i * DOF + j] = x[i, j]
    joint_qd[i * DOF + j] = x[i, DOF + j]


@wp.kernel
def joints_to_state(joint_q: wp.array[float], joint_qd: wp.array[float], x: wp.array2d[float]):
    """``joint_q``, ``joint_qd`` ``[7 N]`` -> ``x [N, 14]``. Launch with ``dim=(N, 7)``."""
    i, j = wp.tid()
    x[i, j] = joint_q[i * DOF + j]
    x[i, DOF + j] = joint_qd[i * DOF + j]


@wp.kernel
def joint_torque(
    u: wp.array2d[float],
    joint_qd: wp.array[float],
    tau_max: wp.array[float],
    viscous: wp.array2d[float],
    coulomb: wp.array2d[float],
    v_s: wp.array[float],
    joint_f: wp.array[float],
):
    """Net joint torque ``τ = clamp(u, −τ_max, τ_max) − b q̇ − f_c tanh(q̇ / v_s)`` [N m].

    ``u [N, 7]``, ``joint_qd [7 N]``, ``tau_max [7]``, ``viscous``/``coulomb [N, 7]`` (per world),
    ``v_s [7]`` -> ``joint_f [7 N]``. Launch with ``dim=(N, 7)``.
    """
    i, j = wp.tid()
    k = i * DOF + j
    qd = joint_qd[k]
    tau = wp.clamp(u[i, j], -tau_max[j], tau_max[j])
    joint_f[k] = tau - viscous[i, j] * qd - coulomb[i, j] * wp.tanh(qd / v_s[j])


@wp.kernel
def flange_position(body_q: wp.array[wp.transform], link: int, offset: wp.vec3, p: wp.array[wp.vec3]):
    """World position [m] of the point ``offset`` (link frame) on link ``link`` of each world's
    arm, from Newton's ``body_q`` (7 bodies per world): ``p [N]``. Launch with ``dim=N``."""
    i = wp.tid()
    p[i] = wp.transform_point(body_q[i * DOF + link], offset)
