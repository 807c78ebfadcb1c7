"""Warp kernels of the process-control scenes (building, reactor, grid): pure Warp, no torch.

Each scene's ODE is a ``wp.func`` ``rhs(x, u, p, i) -> ẋ`` on a fixed-length state vector, with
the control ``u`` held and per-world constants in row ``i`` of ``p [N, P]`` (column layouts below,
shared with ``bundlewarp.scenes.<name>``). :func:`rk4_kernel` turns one into a kernel that takes
``substeps`` classical RK4 steps of ``h`` seconds. The substep loop has a compile-time bound
(``wp.constant``), so Warp unrolls it and its adjoint is exact (a run-time bound accumulating into
a local gets a wrong adjoint, PLATFORM.md). No ``from __future__ import annotations`` here: the kernel factory's
annotations must resolve to the closure's types.
"""

import math

import warp as wp

__all__ = ["rk4_kernel", "building_rhs", "reactor_rhs", "grid_rhs", "BUILDING_PARAMS", "REACTOR_PARAMS",
           "GRID_PARAMS", "building_state", "building_control", "reactor_state", "reactor_control", "grid_state",
           "grid_control", "KELVIN", "DAY"]

KELVIN = 273.15
DAY = 86400.0
TWO_PI = wp.constant(2.0 * math.pi)
KELVIN_W = wp.constant(KELVIN)
OMEGA_DAY = wp.constant(2.0 * math.pi / DAY)
T_PEAK = wp.constant(15.0 * 3600.0)  # s: ambient temperature peaks at 15:00
OCC_WIDTH = wp.constant(900.0)  # s: occupancy switches on/off over ~15 min (tanh edges)
OMEGA_SAT = wp.constant(0.0166)  # kg water / kg air at 100 % RH, 22 °C (saturation humidity ratio)

building_state = wp.types.vector(length=7, dtype=wp.float32)
building_control = wp.types.vector(length=6, dtype=wp.float32)
reactor_state = wp.types.vector(length=6, dtype=wp.float32)
reactor_control = wp.types.vector(length=2, dtype=wp.float32)
grid_state = wp.types.vector(length=17, dtype=wp.float32)
grid_control = wp.types.vector(length=4, dtype=wp.float32)

#: Columns of the building's ``p``: zone heat capacities C [J/K], envelope conductances UA [W/K],
#: inter-zone conductances G [W/K] (pairs 12, 13, 23), zone air masses [kg], ventilation air flows
#: [kg/s], inter-zone air exchange [kg/s] (pairs 12, 13, 23), ambient temperature mean and
#: amplitude [°C], ambient RH mean and amplitude [%], occupancy start and end [s of day],
#: occupant sensible gains at full occupancy [W] and moisture gains [kg/s] per zone.
BUILDING_PARAMS = ("C1", "C2", "C3", "UA1", "UA2", "UA3", "G12", "G13", "G23", "M1", "M2", "M3",
                   "V1", "V2", "V3", "X12", "X13", "X23", "T_mean", "T_amp", "H_mean", "H_amp", "t_on", "t_off",
                   "q1", "q2", "q3", "w1", "w2", "w3")
#: Columns of the reactor's ``p``: pre-exponential k0 [1/s], E_a/R [K], volume V [L], jacket UA
#: [W/K], ρc_p [J/(L K)], ΔH [J/mol] (< 0: exothermic), feed temperature [°C], feed
#: concentration C_A0 [mol/L], sensor lag τ [s].
REACTOR_PARAMS = ("k0", "EoR", "V", "UA", "rho_cp", "dH", "T_feed", "C_A0", "tau")
#: Columns of the grid's ``p``: inertia constants H [s] (4), damping D [kW/Hz] (4), ring line
#: synchronising coefficients B [kW/rad] for lines 0-1, 1-2, 2-3, 3-0, rating S [kVA], f0 [Hz].
GRID_PARAMS = ("H0", "H1", "H2", "H3", "D0", "D1", "D2", "D3", "B01", "B12", "B23", "B30", "S", "f0")


def rk4_kernel(rhs, state_type, control_type, substeps: int):
    """Kernel ``(x_in [N] state, u [N] control, p [N, P], h) -> x_out [N] state``: ``substeps``
    RK4 steps of ``h`` seconds of ``rhs`` with ``u`` held (``substeps`` ≤ 16 so Warp unrolls)."""
    if not (isinstance(substeps, int) and 1 <= substeps <= wp.config.max_unroll):
        raise ValueError(f"substeps: got {substeps!r}; accepted: an int in 1..{wp.config.max_unroll}")
    n_sub = wp.constant(substeps)

    @wp.kernel(module="unique")
    def rk4(x_in: wp.array(dtype=state_type), u: wp.array(dtype=control_type), p: wp.array2d(dtype=float),
            h: float, x_out: wp.array(dtype=state_type)):
        i = wp.tid()
        x = x_in[i]
        uu = u[i]
        for _s in range(n_sub):
            k1 = rhs(x, uu, p, i)
            k2 = rhs(x + k1 * (0.5 * h), uu, p, i)
            k3 = rhs(x + k2 * (0.5 * h), uu, p, i)
            k4 = rhs(x + k3 * h, uu, p, i)
            x = x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0)
        x_out[i] = x

    return rk4


@wp.func
def occupancy(t: float, t_on: float, t_off: float):
    """Smooth occupancy in [0, 1] of clock ``t`` [s of day] between ``t_on`` and ``t_off``."""
    return 0.25 * (1.0 + wp.tanh((t - t_on) / OCC_WIDTH)) * (1.0 + wp.tanh((t_off - t) / OCC_WIDTH))


@wp.func
def building_rhs(x: building_state, u: building_control, p: wp.array2d(dtype=float), i: int):
    """Three zones, state ``[T1, T2, T3 (°C), H1, H2, H3 (% RH), t (s of day)]``, control
    ``[heat1..3 (kW, < 0 cools), moist1..3 (kg/h, < 0 dries)]``.

    Heat [W]: ``C_i Ṫ_i = UA_i (T_amb − T_i) + Σ_j G_ij (T_j − T_i) + q_i occ(t) + 1000 u_i``.
    Moisture [kg/s], with the zone's moisture capacity ``M_i ω_s / 100`` kg per % RH:
    ``(M_i ω_s/100) Ḣ_i = (ω_s/100)[V_i (H_amb − H_i) + Σ_j X_ij (H_j − H_i)] + w_i occ(t) + u_{3+i}/3600``.
    Ambient: ``T_amb = T_mean + T_amp cos(2π(t − 15 h)/day)``, ``H_amb = H_mean − H_amp cos(…)``.
    """
    t = x[6]
    c = wp.cos(OMEGA_DAY * (t - T_PEAK))
    t_amb = p[i, 18] + p[i, 19] * c
    h_amb = p[i, 20] - p[i, 21] * c
    occ = occupancy(t, p[i, 22], p[i, 23])
    q0 = p[i, 3] * (t_amb - x[0]) + p[i, 6] * (x[1] - x[0]) + p[i, 7] * (x[2] - x[0]) + p[i, 24] * occ + 1000.0 * u[0]
    q1 = p[i, 4] * (t_amb - x[1]) + p[i, 6] * (x[0] - x[1]) + p[i, 8] * (x[2] - x[1]) + p[i, 25] * occ + 1000.0 * u[1]
    q2 = p[i, 5] * (t_amb - x[2]) + p[i, 7] * (x[0] - x[2]) + p[i, 8] * (x[1] - x[2]) + p[i, 26] * occ + 1000.0 * u[2]
    s = OMEGA_SAT / 100.0
    w0 = s * (p[i, 12] * (h_amb - x[3]) + p[i, 15] * (x[4] - x[3]) + p[i, 16] * (x[5] - x[3])) + p[i, 27] * occ + u[3] / 3600.0
    w1 = s * (p[i, 13] * (h_amb - x[4]) + p[i, 15] * (x[3] - x[4]) + p[i, 17] * (x[5] - x[4])) + p[i, 28] * occ + u[4] / 3600.0
    w2 = s * (p[i, 14] * (h_amb - x[5]) + p[i, 16] * (x[3] - x[5]) + p[i, 17] * (x[4] - x[5])) + p[i, 29] * occ + u[5] / 3600.0
    return building_state(q0 / p[i, 0], q1 / p[i, 1], q2 / p[i, 2],
                          w0 / (s * p[i, 9]), w1 / (s * p[i, 10]), w2 / (s * p[i, 11]), 1.0)


@wp.func
def reactor_rhs(x: reactor_state, u: reactor_control, p: wp.array2d(dtype=float), i: int):
    """Jacketed, continuously fed vessel (constant volume, overflow), A -> B, state
    ``[T (°C), C_A, C_B (mol/L), s_T, s_A, s_B]`` (s: the sensors' lagged readings), control
    ``[T_c (°C), F (L/s)]``; ``r = k0 exp(−E_a/(R T_K)) C_A``:

    ``Ṫ = F/V (T_feed − T) − UA/(ρc_p V) (T − T_c) + (−ΔH)/(ρc_p) r``,
    ``Ċ_A = F/V (C_A0 − C_A) − r``, ``Ċ_B = −F/V C_B + r``, ``ṡ = (x − s)/τ``.
    """
    temp = x[0]
    ca = x[1]
    cb = x[2]
    f_v = u[1] / p[i, 2]
    r = p[i, 0] * wp.exp(-p[i, 1] / (temp + KELVIN_W)) * ca
    dT = f_v * (p[i, 6] - temp) - p[i, 3] / (p[i, 4] * p[i, 2]) * (temp - u[0]) - p[i, 5] / p[i, 4] * r
    dA = f_v * (p[i, 7] - ca) - r
    dB = -f_v * cb + r
    tau = p[i, 8]
    return reactor_state(dT, dA, dB, (temp - x[3]) / tau, (ca - x[4]) / tau, (cb - x[5]) / tau)


@wp.func
def grid_rhs(x: grid_state, u: grid_control, p: wp.array2d(dtype=float), i: int):
    """Four nodes on a ring, state ``[Δθ0..3 (rad), Δf0..3 (Hz), P_m0..3 (kW), P_L0..3 (kW),
    t (s)]``, control ``u = Ṗ_m`` (kW/s, generation ramp rates). Swing equation
    ``2 H_i S/f0 · Δḟ_i = P_m,i − P_L,i − D_i Δf_i − Σ_j B_ij (Δθ_i − Δθ_j)``, ``Δθ̇ = 2π Δf``;
    loads change only between steps (the scene's load step)."""
    b01 = p[i, 8] * (x[0] - x[1])
    b12 = p[i, 9] * (x[1] - x[2])
    b23 = p[i, 10] * (x[2] - x[3])
    b30 = p[i, 11] * (x[3] - x[0])
    k = p[i, 13] / (2.0 * p[i, 12])
    a0 = k / p[i, 0] * (x[8] - x[12] - p[i, 4] * x[4] - b01 + b30)
    a1 = k / p[i, 1] * (x[9] - x[13] - p[i, 5] * x[5] - b12 + b01)
    a2 = k / p[i, 2] * (x[10] - x[14] - p[i, 6] * x[6] - b23 + b12)
    a3 = k / p[i, 3] * (x[11] - x[15] - p[i, 7] * x[7] - b30 + b23)
    return grid_state(TWO_PI * x[4], TWO_PI * x[5], TWO_PI * x[6], TWO_PI * x[7], a0, a1, a2, a3,
                      u[0], u[1], u[2], u[3], 0.0, 0.0, 0.0, 0.0, 1.0)
