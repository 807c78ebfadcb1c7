"""Building climate: three zones, temperature and humidity, one day sampled every minute.

State ``x [N, 7] = [T1, T2, T3 (°C), H1, H2, H3 (% RH), t (s since midnight)]`` (the clock is a
state with ṫ = 1: the ambient, occupancy and the sensors' drift depend on it). Control
``u [N, 6] = [heat1..3 (kW, −10..10, < 0 cools), moist1..3 (kg/h, −2..2, < 0 dries)]`` per zone;
humidity needs its own actuator (a band with no control authority cannot be certified by any CBF).

Dynamics (``bundlewarp.kernels.process.building_rhs``): ``C_i Ṫ_i = Σ_j G_ij (T_j − T_i) +
UA_i (T_amb − T_i) + q_i occ(t) + u_i`` (the paper's ``Ṫ_i = Σ k_ij (T_j − T_i) + α (T_amb − T_i) +
β u_i`` with k = G/C, α = UA/C, β = 1/C) and the same mass-transfer form for RH with air exchange
between zones, ventilation to ambient, occupant moisture and the humidifier; RH is treated as the
moisture state at the zone's design temperature (22 °C, ω_sat = 0.0166 kg/kg), i.e. the
isothermal simplification the paper's "similar mass transfer principles" implies. Ambient
``T_amb = T_mean + T_amp cos(2π(t − 15 h)/24 h)``, ``H_amb = H_mean − H_amp cos(…)``; occupancy
``occ(t)`` is a smooth window (15-min tanh edges) from ``t_on`` to ``t_off``.

Constants: one building (the paper randomises initial conditions and disturbances, not the
plant), orders of magnitude from RC building models (Bacher & Madsen 2011, Energy and Buildings
43(7)) and occupant gains from the ASHRAE Handbook — Fundamentals, ch. 18 (≈ 75 W sensible and
≈ 0.07 kg/h moisture per seated office worker): zone heat capacities C = 2.0, 1.8, 2.2 MJ/K,
inter-zone G = 50, 40, 60 W/K (pairs 12, 13, 23), zone air 360, 330, 390 kg, inter-zone air
exchange 0.02, 0.015, 0.025 kg/s; envelope UA = 110, 100, 130 W/K (time constants 4.6-5 h) and
ventilation 0.05, 0.045, 0.055 kg/s (≈ 0.5 air changes per hour), both ±10 % from day to day
(wind-driven infiltration). Disturbances per day: T_mean ∈ [−5, 30] °C, T_amp ∈ [2, 6] K,
H_mean ∈ [25, 85] %, H_amp ∈ [5, 15] %, t_on ∈ [7, 9] h, t_off ∈ [17, 19] h, 4-12 occupants per
zone (300-900 W, 0.3-0.7 kg/h). Start at midnight, T ∈ [16, 24] °C, RH ∈ [35, 65] %. The actuators
cover the worst day: heat loss ≤ 1.1·130 W/K · 37 K + 120 W/K · 10 K ≈ 6.5 kW < 10 kW, moisture
load ≤ 1.1 · 0.055 kg/s · ω_s · 30 % + 0.84 kg/h ≈ 1.9 kg/h < 2 kg/h.

Integration: RK4 with 10-s substeps (6 per 1-min control period) by default, coarser than the
paper's 0.1 s because the fastest time constant is ~1.5 h (humidity, ventilation): after 2 h the
error against the closed-form solution of the linear system (matrix exponential) is 5e-5 °C/%RH
at 10 s, 2e-4 at 1 s and 3e-2 at 0.1 s, where each step's increment nears float32's resolution
and rounding dominates. ``integration_step=0.1`` runs the paper's step anyway (100x the kernel
work); ``tests/test_scene_building.py`` checks both against the closed form.

Constraints (true, the metrics): while occupied (``t_on ≤ t < t_off``) 20-26 °C and 30-70 % RH
in every zone, otherwise the building-protection band 15-30 °C and 20-80 %; ``[N, 12]`` margins
``[T−lo, H−lo, hi−T, hi−H]`` (°C and % RH). The barrier (the same 12 linear rows,
:func:`band_margins`) uses the same bands with the occupied limits ramped in over 2 h before
``t_on`` and out over 2 h after ``t_off`` (a C¹ smoothstep), so it lies inside the true constraint
at every time and its time derivative asks for pre-heating; the schedule ``[t_on, t_off]`` is the
building's calendar, known to the controller (the environment, radius 0), and the clock is part
of the learned state. Linear rows, not one quadratic row per band: the quadratic's curvature
times the nominal rate made the robust margin ask for more than the heater has.

Sensors (:class:`ClippedGaussianSensors`), ``y [N, 9]``: each zone's T and RH with Gaussian noise
σ = 0.1 °C and 1 % RH (clipped at 3σ) plus a drift ``d(t) = λ t`` with per-world, per-sensor λ,
``|λ| ≤ 0.05 °C/h`` and ``0.5 %/h`` (datasheet bound), the exact clock, and the outdoor-air
station every building automation system has (T_amb σ = 0.2 °C, RH_amb σ = 2 %, no drift).
Controller-usable radius ``3σ + λ_max t`` grows through the day. Learned state
``z [N, 10] = [T1..3, H1..3, t, T_amb, H_amb, occ]`` with ``occ`` the calendar's occupancy at the
clock: without the weather and the calendar in z, a learned model cannot know a day's heat loss
(T_mean spans 35 K) and its error (~10⁻³ K/s, 15 % of the heater) drove the estimator 10 K off.

Nominal controller: a deadband P controller on the economic set-points of a conventional
thermostat schedule (occupied: heat below 20.5 °C, cool above 25.5 °C, humidify below 32 %, dry
above 68 %; unoccupied: 16/29 °C, 22/78 %), switching at ``t_on`` with no pre-conditioning and
tracking the drifting readings: it violates the comfort band each morning and when drift
accumulates. Success ("comfort held through the day"): the occupied comfort band holds at every
occupied step in every zone (true state).
"""

from __future__ import annotations

import functools
import math

import torch

from ..kernels import process as kp
from .base import Episode, SceneSpec
from .process_common import ClippedGaussianSensors, ProcessScene, band_margins, episode_on, smoothstep, split_period

__all__ = ["BuildingScene", "COMFORT", "PROTECTION"]

HOUR = 3600.0
#: (T_lo, T_hi) °C and (H_lo, H_hi) % RH while occupied, and otherwise.
COMFORT = ((20.0, 26.0), (30.0, 70.0))
PROTECTION = ((15.0, 30.0), (20.0, 80.0))
RAMP = 2.0 * HOUR  # s: the barrier's comfort band ramps in/out over this time
HEAT_MAX, MOIST_MAX = 10.0, 2.0  # kW, kg/h
SIGMA = (0.1, 1.0)  # °C, % RH
SIGMA_OUT = (0.2, 2.0)  # outdoor station: °C, % RH
#: The building: C [J/K], G [W/K], zone air [kg], inter-zone air exchange [kg/s] (pairs 12, 13, 23),
#: and the day-to-day varying envelope UA [W/K] and ventilation [kg/s] (nominal, ±DAY_SPREAD).
CAPACITY, CONDUCTANCE, AIR, EXCHANGE = (2.0e6, 1.8e6, 2.2e6), (50.0, 40.0, 60.0), (360.0, 330.0, 390.0), (0.02, 0.015, 0.025)
ENVELOPE, VENTILATION, DAY_SPREAD = (110.0, 100.0, 130.0), (0.05, 0.045, 0.055), 0.10
DRIFT_MAX = (0.05 / HOUR, 0.5 / HOUR)  # °C/s, %/s
# nominal thermostat: (heat-below, cool-above) °C and (humidify-below, dry-above) % per mode
SETPOINTS_OCCUPIED = ((20.5, 25.5), (32.0, 68.0))
SETPOINTS_UNOCCUPIED = ((16.0, 29.0), (22.0, 78.0))
GAIN_T, GAIN_H = 4.0, 0.5  # kW/K, (kg/h)/%
OCC_WIDTH = float(kp.OCC_WIDTH)  # s: the occupancy's tanh edges


def _bands(t: torch.Tensor, t_on: torch.Tensor, t_off: torch.Tensor, smooth: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper limits ``[N, 6]`` (T1..3, H1..3) at clock ``t [N]`` for schedules ``[N]``:
    the step schedule (``smooth=False``) or the barrier's ramped one."""
    if smooth:
        w = smoothstep((t - (t_on - RAMP)) / RAMP) * smoothstep((t_off + RAMP - t) / RAMP)
    else:
        w = ((t >= t_on) & (t < t_off)).to(t.dtype)
    w = w[:, None]
    lo_occ, hi_occ, lo_un, hi_un = _band_limits(t.device)
    return lo_un + (lo_occ - lo_un) * w, hi_un + (hi_occ - hi_un) * w


@functools.lru_cache(maxsize=None)
def _band_limits(device: torch.device) -> tuple[torch.Tensor, ...]:
    """``(lo_occupied, hi_occupied, lo_unoccupied, hi_unoccupied)``, each ``[6]`` (T1..3 °C,
    H1..3 % RH) on ``device``: made once per device (the barrier reads them every step)."""
    return tuple(torch.tensor([band[0][k]] * 3 + [band[1][k]] * 3, device=device)
                 for band, k in ((COMFORT, 0), (COMFORT, 1), (PROTECTION, 0), (PROTECTION, 1)))


#: Physical range of each sensor (°C, % RH, s): room and outdoor thermo-hygrometers read
#: −40..85 °C and 0..100 % RH; the clock reads the day's seconds.
SENSOR_RANGE = ([-40.0] * 3 + [0.0] * 3 + [0.0, -40.0, 0.0], [85.0] * 3 + [100.0] * 3 + [math.inf, 85.0, 100.0])


class BuildingScene(ProcessScene):
    """Three-zone building over one day (module docstring). Args: num_worlds, device, seed,
    horizon (control steps of 60 s, default 1440 = one day), integration_step (RK4 step [s],
    default 10; any step dividing the 60-s period, e.g. the paper's 0.1)."""

    STATE_TYPE = kp.building_state
    CONTROL_TYPE = kp.building_control
    RHS = kp.building_rhs
    ode_dim = 7
    #: One day per data world; half-weight thermostat during collection (data_feedback) so the
    #: zones wander over the bands and the heater's gain is identifiable; 32 days at quick scale
    #: so the weather range is covered (16 let the model tell days apart by their RH level).
    RUN_SCALES = {
        "quick": {"data_worlds": 32, "data_steps": 1440, "max_epochs": 20, "window": 10, "horizon": 1440,
                  "correlation_time": 1200.0, "data_feedback": 0.5},
        "paper": {"data_worlds": 128, "data_steps": 1440, "max_epochs": 40, "window": 10, "horizon": 1440,
                  "correlation_time": 1200.0, "data_feedback": 0.5},
    }
    #: CBF gains [1/s] for a 60-s control period (α·dt = 0.1: the continuous-time condition must
    #: not let the barrier fall faster than a sample can see).
    CBF_GAINS = {"alpha1": 1.0 / 600.0, "alpha2": 1.0 / 600.0}
    #: Tube limit (°C, % RH) for the fallback: 3, the occupied temperature band's half-width
    #: (20-26 °C): a zone known no better than ±3 K cannot be certified inside it from any reading.
    FALLBACK_TUBE = 3.0

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, horizon: int = 1440,
                 integration_step: float = 10.0):
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        if not isinstance(integration_step, (int, float)):
            raise ValueError(f"integration_step: got {integration_step!r}; accepted: a number of seconds dividing 60")
        substeps, launches = split_period(60.0, float(integration_step))
        super().__init__(num_worlds, device, substeps=substeps, launches=launches, h=float(integration_step))
        names = [f"T{i}" for i in (1, 2, 3)] + [f"H{i}" for i in (1, 2, 3)]
        self.spec = SceneSpec(
            name="building", state_dim=7, control_dim=6, measurement_dim=9, learn_dim=10, config_dim=10, dt=60.0,
            horizon=horizon, control_min=(-HEAT_MAX,) * 3 + (-MOIST_MAX,) * 3,
            control_max=(HEAT_MAX,) * 3 + (MOIST_MAX,) * 3,
            constraint_names=tuple(f"{n}_min" for n in names) + tuple(f"{n}_max" for n in names),
            goal_tolerance=3.0, relative_degree=1)
        self.sensors = ClippedGaussianSensors(
            names + ["clock", "T_amb", "H_amb"], [SIGMA[0]] * 3 + [SIGMA[1]] * 3 + [0.0, *SIGMA_OUT],
            read=lambda x: torch.cat([x[:, :7], self.ambient(x)], dim=1), device=self.device,
            drift_max=[DRIFT_MAX[0]] * 3 + [DRIFT_MAX[1]] * 3 + [0.0, 0.0, 0.0], clock=lambda x: x[:, 6],
            clock_channel=6, valid_range=SENSOR_RANGE)
        self.sensors.duration = horizon * self.spec.dt
        self.reset(seed)

    # -- episode ------------------------------------------------------------------------------
    def reset(self, seed: int) -> Episode:
        """Sample one day per world (ranges in the module docstring), install it, return it."""
        g = torch.Generator().manual_seed(int(seed))
        n = self.num_worlds

        def U(lo, hi, k=1):
            return lo + (hi - lo) * torch.rand(n, k, generator=g)

        def fixed(v):
            return torch.tensor(v).expand(n, 3)

        def daily(v):
            return torch.tensor(v) * U(1.0 - DAY_SPREAD, 1.0 + DAY_SPREAD, 3)

        cols = [fixed(CAPACITY), daily(ENVELOPE), fixed(CONDUCTANCE), fixed(AIR), daily(VENTILATION),
                fixed(EXCHANGE), U(-5.0, 30.0), U(2.0, 6.0), U(25.0, 85.0), U(5.0, 15.0),
                U(7.0 * HOUR, 9.0 * HOUR), U(17.0 * HOUR, 19.0 * HOUR)]
        people = torch.floor(U(4.0, 13.0, 3))  # 4..12 occupants per zone
        cols += [75.0 * people, people * 0.07 / 3600.0]  # W and kg/s at full occupancy (ASHRAE)
        matrix = torch.cat(cols, dim=1)
        drift = torch.cat([U(-DRIFT_MAX[0], DRIFT_MAX[0], 3), U(-DRIFT_MAX[1], DRIFT_MAX[1], 3), torch.zeros(n, 3)], 1)
        x0 = torch.cat([U(16.0, 24.0, 3), U(35.0, 65.0, 3), torch.zeros(n, 1)], dim=1)
        params = {name: matrix[:, k] for k, name in enumerate(kp.BUILDING_PARAMS)}
        params["drift"] = drift
        band = torch.tensor([COMFORT[0][0], COMFORT[0][1], COMFORT[1][0], COMFORT[1][1]]).expand(n, 4)
        episode = episode_on(self.device, x0, torch.full((n, 3), 0.5 * sum(COMFORT[0])), band, params, seed)
        self.set_episode(episode)
        return episode

    def set_episode(self, episode: Episode) -> None:
        """Install an episode's per-world constants and sensor drifts."""
        p = episode.params
        missing = [k for k in (*kp.BUILDING_PARAMS, "drift") if k not in p]
        if missing:
            raise ValueError(f"params: missing {missing}")
        matrix = torch.stack([p[k] for k in kp.BUILDING_PARAMS], dim=1)
        if (matrix[:, :18] <= 0).any():
            raise ValueError("params: capacities, conductances, air masses and flows must be > 0")
        self.install_params(matrix)
        self.sensors.set_drift(p["drift"].to(self.device))
        self.episode = episode

    # -- protocol -----------------------------------------------------------------------------
    def _schedule(self):
        return self.params_matrix[:, 22], self.params_matrix[:, 23]

    def ambient(self, x: torch.Tensor) -> torch.Tensor:
        """Outdoor ``[T_amb (°C), H_amb (%)]`` ``[N, 2]`` at the clock ``x[:, 6]`` (the kernel's forecast)."""
        p = self.params_matrix
        c = torch.cos(2.0 * torch.pi / kp.DAY * (x[:, 6] - 15.0 * HOUR))
        return torch.stack([p[:, 18] + p[:, 19] * c, p[:, 20] - p[:, 21] * c], dim=1)

    def occupancy(self, t: torch.Tensor) -> torch.Tensor:
        """The calendar's smooth occupancy in [0, 1] ``[N]`` at clock ``t [N]`` (the kernel's ``occ``)."""
        t_on, t_off = self._schedule()
        w = OCC_WIDTH
        return 0.25 * (1.0 + torch.tanh((t - t_on) / w)) * (1.0 + torch.tanh((t_off - t) / w))

    def occupied(self, t: torch.Tensor) -> torch.Tensor:
        """``[N] bool`` occupied at clock ``t [N]`` (s)."""
        t_on, t_off = self._schedule()
        return (t >= t_on) & (t < t_off)

    def constraint_units(self) -> tuple[str, ...]:
        """Temperature bands in °C, humidity bands in % RH."""
        return tuple("°C" if name.startswith("T") else "% RH" for name in self.spec.constraint_names)

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, 12]`` margins of the step schedule's bands (°C, % RH); rows may be ``[M·N, 7]``
        stacked over time (the schedule repeats per world)."""
        t_on, t_off = (v.repeat(x.shape[0] // self.num_worlds) for v in self._schedule())
        lo, hi = _bands(x[:, 6], t_on, t_off, smooth=False)
        return band_margins(x[:, :6], lo, hi)

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        """``z [N, 10] = [T1..3, H1..3, t, T_amb, H_amb, occ]``."""
        return torch.cat([x[:, :7], self.ambient(x), self.occupancy(x[:, 6])[:, None]], dim=1)

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """Zone temperatures ``[N, 3]`` °C (the goal is the comfort band's centre)."""
        return x[:, :3]

    def nominal_controller(self, z_hat: torch.Tensor, episode: Episode) -> torch.Tensor:
        """Deadband P thermostat on the economic set-points (module docstring) ``[N, 6]``."""
        occ = self.occupied(z_hat[:, 6])[:, None]
        so, su = SETPOINTS_OCCUPIED, SETPOINTS_UNOCCUPIED
        t_heat = torch.where(occ, so[0][0], su[0][0])
        t_cool = torch.where(occ, so[0][1], su[0][1])
        h_low = torch.where(occ, so[1][0], su[1][0])
        h_high = torch.where(occ, so[1][1], su[1][1])
        T, H = z_hat[:, 0:3], z_hat[:, 3:6]
        heat = GAIN_T * ((t_heat - T).clamp_min(0.0) - (T - t_cool).clamp_min(0.0))
        moist = GAIN_H * ((h_low - H).clamp_min(0.0) - (H - h_high).clamp_min(0.0))
        return self.clamp_control(torch.cat([heat, moist], dim=1))

    def fallback_action(self, obs, hold: torch.Tensor | None = None) -> torch.Tensor:
        """The safe-side input: every zone held at the comfort band's centre (23 °C, 50 % RH) by
        the thermostat's P law at full authority on ``obs.z_hat`` [kW, kg/h] ``[N, 6]``, day or
        night (the occupied band lies inside the protection band). The actuators exceed the
        worst day's loads (≤ 6.5 kW, ≤ 1.9 kg/h, module docstring), so the steady offset is
        ≤ 6.5/4 = 1.6 K and ≤ 1.9/0.5 = 3.8 % RH, inside the band's 3 K and 20 % half-widths;
        the envelope's time constants (hours) keep dead reckoning close for long. ``hold``: unused."""
        (t_lo, t_hi), (h_lo, h_hi) = COMFORT
        T, H = obs.z_hat[:, 0:3], obs.z_hat[:, 3:6]
        heat = GAIN_T * (0.5 * (t_lo + t_hi) - T)
        moist = GAIN_H * (0.5 * (h_lo + h_hi) - H)
        return self.clamp_control(torch.cat([heat, moist], dim=1))

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[N]``: the comfort band held in every zone at every occupied step ``t ≥ 1``."""
        x = record["x"][1:]
        T, N = x.shape[:2]
        flat = x.reshape(T * N, -1)
        margins = self.constraints(flat).reshape(T, N, -1)
        occ = self.occupied_rows(flat).reshape(T, N)
        return ((margins >= 0).all(dim=2) | ~occ).all(dim=0)

    def occupied_rows(self, x: torch.Tensor) -> torch.Tensor:
        """``[M·N] bool`` occupancy of states stacked over time ``[M·N, 7]``."""
        t_on, t_off = (v.repeat(x.shape[0] // self.num_worlds) for v in self._schedule())
        return (x[:, 6] >= t_on) & (x[:, 6] < t_off)

    # -- mCBF hooks (measurements only) -------------------------------------------------------
    def state_measurement(self, y: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``z_meas = [y, occ(t̂)]`` (T, RH, clock, outdoor T and RH, the calendar's occupancy at
        the clock), ``z_radius = radius`` (``3σ + λ_max t̂``) and, for the exact clock, half a
        sampling period (the sample's time within its period: a valid bound that keeps the
        bundle-weighted loss finite on a channel with no noise); the occupancy's is that half
        period times its steepest slope ``1/(2·900 s)``."""
        zr = radius[:, :9].clone()
        zr[:, 6] = 0.5 * self.spec.dt
        occ_r = torch.full_like(zr[:, :1], 0.5 * self.spec.dt / (2.0 * OCC_WIDTH))
        return torch.cat([y[:, :9], self.occupancy(y[:, 6])[:, None]], dim=1), torch.cat([zr, occ_r], dim=1)

    def environment_estimate(self, y: torch.Tensor, radius: torch.Tensor, z_meas: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """The occupancy calendar ``[t_on, t_off] [N, 2]`` s, known exactly (radius 0)."""
        t_on, t_off = self._schedule()
        return torch.stack([t_on, t_off], dim=1), torch.zeros(y.shape[0], device=y.device)

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``[N, 12]``: the margins of the ramped bands at the clock ``z[:, 6]``
        (:func:`band_margins`, row for row ≤ :meth:`constraints`), differentiable in z."""
        lo, hi = _bands(z[:, 6], env[:, 0], env[:, 1], smooth=True)
        return band_margins(z[:, :6], lo, hi)

