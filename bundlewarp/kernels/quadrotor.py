"""Warp kernels of the quadrotor scene: state packing, rotor forces, the onboard geometric
controller and the external wrench. Pure Warp: no torch, no scene imports.

Conventions (shared with ``bundlewarp.scenes.quadrotor``):
- state ``x [N, 13] = [p (3) m, q (4) unit quaternion xyzw body->world, v (3) m/s world,
  ω (3) rad/s BODY frame]``. Newton stores ``body_q = (p, q xyzw)`` and
  ``body_qd = (v, ω)`` with both halves in the WORLD frame (linear first); the kernels convert.
- body axes: x forward, y left, z up (thrust along +z_body).
- rotors, X layout, at ``arm · (cos θ, sin θ, 0)`` in the body frame with
  θ = 45°, 135°, 225°, 315°: 0 front-left, 1 back-left, 2 back-right, 3 front-right. Rotors 0 and 2
  spin clockwise seen from above, so their drag reaction yaws the body by +k_m ω² about +z_body;
  rotors 1 and 3 spin counter-clockwise (−k_m ω²).
- rotor commands are squared speeds ``w = ω² [rpm²]`` (a vec4 per world): thrust k_f w along
  +z_body, yaw torque ±k_m w. Working in ω² keeps the map smooth (no sqrt at ω = 0).
"""

from __future__ import annotations

import warp as wp

# sign of each rotor's yaw reaction torque (see module docstring)
YAW_SIGN = wp.constant(wp.vec4(1.0, -1.0, 1.0, -1.0))
# rotor positions are (±1, ±1)·arm/√2
ROLL_SIGN = wp.constant(wp.vec4(1.0, 1.0, -1.0, -1.0))  # sign of y_i (rotor 0, 1 on the left)
PITCH_SIGN = wp.constant(wp.vec4(-1.0, 1.0, 1.0, -1.0))  # sign of −x_i (rotor 1, 2 at the back)
INV_SQRT2 = wp.constant(0.70710678118654752)


@wp.func
def rotor_thrust_torque(w: wp.vec4, k_f: float, k_m: float, arm: float):
    """Total thrust [N] along +z_body and body-frame torque [N m] of squared rotor speeds
    ``w [rpm²]`` with thrust coefficient ``k_f [N/rpm²]``, drag-torque coefficient
    ``k_m [N m/rpm²]`` and arm length ``arm [m]`` (X layout)."""
    d = arm * INV_SQRT2
    thrust = k_f * (w[0] + w[1] + w[2] + w[3])
    torque = wp.vec3(k_f * d * wp.dot(ROLL_SIGN, w), k_f * d * wp.dot(PITCH_SIGN, w), k_m * wp.dot(YAW_SIGN, w))
    return thrust, torque


@wp.func
def rotor_allocation(thrust: float, torque: wp.vec3, k_f: float, k_m: float, arm: float, w_max: float):
    """Inverse of :func:`rotor_thrust_torque`: squared speeds ``w [rpm²]`` giving ``thrust [N]``
    and body torque ``torque [N m]``, each clamped to ``[0, w_max]``. The four sign rows are
    orthogonal with squared norm 4, so the inverse is their transpose over 4."""
    d = arm * INV_SQRT2
    ones = wp.vec4(1.0, 1.0, 1.0, 1.0)
    w = (ones * (thrust / k_f) + ROLL_SIGN * (torque[0] / (k_f * d)) + PITCH_SIGN * (torque[1] / (k_f * d))
         + YAW_SIGN * (torque[2] / k_m)) * 0.25
    return wp.vec4(wp.clamp(w[0], 0.0, w_max), wp.clamp(w[1], 0.0, w_max), wp.clamp(w[2], 0.0, w_max),
                   wp.clamp(w[3], 0.0, w_max))


@wp.func
def gust_force(p: wp.vec3, const: wp.vec3, wave: wp.vec3, wavevector: wp.vec3, phase: float,
               centre: wp.vec3, radius: float):
    """Gust field [N] at position ``p [m]``: ``s(p) · (const + wave · sin(wavevector·p + phase))``
    inside a zone of ``radius [m]`` around ``centre``, with the smooth bump
    ``s = (1 − ‖p − centre‖²/radius²)²`` (0 outside), so ``‖F‖ ≤ ‖const‖ + ‖wave‖``."""
    r = p - centre
    rho2 = wp.dot(r, r) / (radius * radius)
    f = wp.vec3(0.0)
    if rho2 < 1.0:
        s = (1.0 - rho2) * (1.0 - rho2)
        f = (const + wave * wp.sin(wp.dot(wavevector, p) + phase)) * s
    return f


@wp.kernel
def state_to_body(x: wp.array2d[float], body_q: wp.array[wp.transform], body_qd: wp.array[wp.spatial_vector]):
    """``x [N, 13]`` (ω in body frame, quaternion normalised here) -> Newton ``body_q``,
    ``body_qd`` (world-frame twist, linear first)."""
    i = wp.tid()
    p = wp.vec3(x[i, 0], x[i, 1], x[i, 2])
    q = wp.normalize(wp.quat(x[i, 3], x[i, 4], x[i, 5], x[i, 6]))
    v = wp.vec3(x[i, 7], x[i, 8], x[i, 9])
    wb = wp.vec3(x[i, 10], x[i, 11], x[i, 12])
    body_q[i] = wp.transform(p, q)
    body_qd[i] = wp.spatial_vector(v, wp.quat_rotate(q, wb))


@wp.kernel
def body_to_state(body_q: wp.array[wp.transform], body_qd: wp.array[wp.spatial_vector], x: wp.array2d[float]):
    """Newton ``body_q``, ``body_qd`` -> ``x [N, 13]`` (ω rotated into the body frame)."""
    i = wp.tid()
    tf = body_q[i]
    p = wp.transform_get_translation(tf)
    q = wp.transform_get_rotation(tf)
    tw = body_qd[i]
    v = wp.spatial_top(tw)
    wb = wp.quat_rotate_inv(q, wp.spatial_bottom(tw))
    for k in range(3):
        x[i, k] = p[k]
        x[i, 7 + k] = v[k]
        x[i, 10 + k] = wb[k]
    for k in range(4):
        x[i, 3 + k] = q[k]


@wp.kernel
def rotor_speed_squared(omega: wp.array[wp.vec4], omega_max: float, w: wp.array[wp.vec4]):
    """Rotor speeds ``omega [N] vec4 rpm`` clamped to ``[0, omega_max]`` -> ``w = ω² [rpm²]``."""
    i = wp.tid()
    o = omega[i]
    c = wp.vec4(wp.clamp(o[0], 0.0, omega_max), wp.clamp(o[1], 0.0, omega_max), wp.clamp(o[2], 0.0, omega_max),
                wp.clamp(o[3], 0.0, omega_max))
    w[i] = wp.cw_mul(c, c)


@wp.kernel
def geometric_controller(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    a_cmd: wp.array[wp.vec3],
    yaw_goal: wp.array[float],
    a_min: wp.vec3,
    a_max: wp.vec3,
    mass: float,
    gravity: float,
    inertia: wp.vec3,
    k_att: wp.vec3,
    k_rate: wp.vec3,
    k_f: float,
    k_m: float,
    arm: float,
    w_max: float,
    yaw_error_max: float,
    w: wp.array[wp.vec4],
):
    """Onboard SO(3) tracking controller (Lee, Leok, McClamroch 2010), firmware constants only.

    Inputs per world: commanded world acceleration ``a_cmd [m/s²]`` (clamped to
    ``[a_min, a_max]``), goal yaw ``yaw_goal [rad]``. Constants: nominal ``mass [kg]``,
    ``gravity [m/s²]``, diagonal ``inertia [kg m²]``, attitude gain ``k_att [1/s²]`` and rate gain
    ``k_rate [1/s]`` (angular-acceleration units, per body axis), ``k_f``, ``k_m``, ``arm``,
    ``w_max [rpm²]`` and ``yaw_error_max [rad]``. Output: squared rotor speeds ``w [rpm²]``.

    The heading set-point is the current heading moved toward the goal yaw by at most
    ``yaw_error_max`` (the SO(3) error vanishes at a 180° yaw error, so an unlimited set-point
    would stall there and flip the roll/pitch response).
    F = m (a_cmd + g e3); b3d = F/‖F‖, b2d ∝ b3d × (cos ψ, sin ψ, 0), b1d = b2d × b3d;
    e_R = ½ vee(R_dᵀR − RᵀR_d), e_ω = ω_body (zero desired rate);
    τ = J(−k_att∘e_R − k_rate∘e_ω) + ω × Jω; thrust = F · R e3.
    """
    i = wp.tid()
    tf = body_q[i]
    q = wp.transform_get_rotation(tf)
    R = wp.quat_to_matrix(q)
    wb = wp.quat_rotate_inv(q, wp.spatial_bottom(body_qd[i]))

    a = a_cmd[i]
    a = wp.vec3(wp.clamp(a[0], a_min[0], a_max[0]), wp.clamp(a[1], a_min[1], a_max[1]),
                wp.clamp(a[2], a_min[2], a_max[2]))
    f_des = (a + wp.vec3(0.0, 0.0, gravity)) * mass
    b3 = wp.normalize(f_des)
    psi_now = wp.atan2(R[1, 0], R[0, 0])
    dpsi = yaw_goal[i] - psi_now
    psi = psi_now + wp.clamp(wp.atan2(wp.sin(dpsi), wp.cos(dpsi)), -yaw_error_max, yaw_error_max)
    b1c = wp.vec3(wp.cos(psi), wp.sin(psi), 0.0)
    b2 = wp.normalize(wp.cross(b3, b1c))
    b1 = wp.cross(b2, b3)
    Rd = wp.transpose(wp.mat33(b1[0], b1[1], b1[2], b2[0], b2[1], b2[2], b3[0], b3[1], b3[2]))

    E = (wp.transpose(Rd) * R - wp.transpose(R) * Rd) * 0.5
    e_R = wp.vec3(E[2, 1], E[0, 2], E[1, 0])
    Jw = wp.cw_mul(inertia, wb)
    torque = wp.cw_mul(inertia, -wp.cw_mul(k_att, e_R) - wp.cw_mul(k_rate, wb)) + wp.cross(wb, Jw)
    z_body = wp.vec3(R[0, 2], R[1, 2], R[2, 2])
    thrust = wp.dot(f_des, z_body)
    w[i] = rotor_allocation(thrust, torque, k_f, k_m, arm, w_max)


@wp.kernel
def rotor_wrench(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    w: wp.array[wp.vec4],
    k_f: wp.array[float],
    k_m: wp.array[float],
    drag: wp.array[float],
    gust_const: wp.array[wp.vec3],
    gust_wave: wp.array[wp.vec3],
    gust_wavevector: wp.array[wp.vec3],
    gust_phase: wp.array[float],
    gust_centre: wp.array[wp.vec3],
    gust_radius: wp.array[float],
    arm: float,
    body_f: wp.array[wp.spatial_vector],
):
    """World-frame wrench on each body (gravity excluded: Newton adds it per world):
    force = R (0, 0, k_f Σw) − drag · v + gust(p) [N]; torque = R τ_body [N m] about the COM.
    Per-world true ``k_f [N/rpm²]``, ``k_m [N m/rpm²]``, ``drag [N s/m]`` and gust field
    (:func:`gust_force`)."""
    i = wp.tid()
    tf = body_q[i]
    p = wp.transform_get_translation(tf)
    q = wp.transform_get_rotation(tf)
    v = wp.spatial_top(body_qd[i])
    thrust, torque_b = rotor_thrust_torque(w[i], k_f[i], k_m[i], arm)
    force = wp.quat_rotate(q, wp.vec3(0.0, 0.0, thrust)) - v * drag[i]
    force = force + gust_force(p, gust_const[i], gust_wave[i], gust_wavevector[i], gust_phase[i],
                               gust_centre[i], gust_radius[i])
    body_f[i] = wp.spatial_vector(force, wp.quat_rotate(q, torque_b))
