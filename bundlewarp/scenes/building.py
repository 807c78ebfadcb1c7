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

Constants and ranges (randomised per world and trial; orders of magnitude from RC building models,
Bacher & Madsen 2011, Energy and Buildings 43(7), and occupant gains from the ASHRAE Handbook —
Fundamentals, ch. 18: ≈ 75 W sensible and ≈ 0.07 kg/h moisture per seated office worker):
zone heat capacity C ∈ [1.5, 2.5] MJ/K, envelope UA ∈ [80, 150] W/K (time constant 3-9 h),
inter-zone G ∈ [30, 80] W/K, zone air 300-420 kg, ventilation 0.03-0.07 kg/s (0.3-0.8 air changes
per hour), inter-zone air exchange 0.01-0.04 kg/s, T_mean ∈ [−5, 30] °C, T_amp ∈ [2, 6] K,
H_mean ∈ [25, 85] %, H_amp ∈ [5, 15] %, t_on ∈ [7, 9] h, t_off ∈ [17, 19] h, 4-12 occupants per
zone (300-900 W, 0.3-0.7 kg/h). Start at midnight, T ∈ [16, 24] °C, RH ∈ [35, 65] %.

Integration: RK4 with 10-s substeps (6 per 1-min control period), coarser than the paper's 0.1 s
because the fastest time constant is ~1.5 h (humidity, ventilation) and the RK4 error at 10 s is
far below the sensor noise; ``tests/test_scene_building.py`` checks it against the closed-form
solution of the linear system (matrix exponential) and a 0.1-s integration.

Constraints (true, the metrics): while occupied (``t_on ≤ t < t_off``) 20-26 °C and 30-70 % RH
in every zone, otherwise the building-protection band 15-30 °C and 20-80 %; ``[N, 12]`` margins
``[T−lo, H−lo, hi−T, hi−H]`` (°C and % RH). The barrier (one smooth row per band,
:func:`band_barrier`, 6 rows) uses the same bands with the occupied
limits ramped in over 2 h before ``t_on`` and out over 2 h after ``t_off`` (a C¹ smoothstep), so it
lies inside the true constraint at every time and its time derivative asks for pre-heating; the
schedule ``[t_on, t_off]`` is the building's calendar, known to the controller (the environment,
radius 0), and the clock is part of the learned state.

Sensors (:class:`ClippedGaussianSensors`): each zone's T and RH with Gaussian noise σ = 0.1 °C and
1 % RH (clipped at 3σ) plus a drift ``d(t) = λ t`` with per-world, per-sensor λ,
``|λ| ≤ 0.05 °C/h`` and ``0.5 %/h`` (datasheet bound), and the exact clock. Controller-usable
radius ``3σ + λ_max t`` grows through the day.

Nominal controller: a deadband P controller on the economic set-points of a conventional
thermostat schedule (occupied: heat below 20.5 °C, cool above 25.5 °C, humidify below 32 %, dry
above 68 %; unoccupied: 16/29 °C, 22/78 %), switching at ``t_on`` with no pre-conditioning and
tracking the drifting readings: it violates the comfort band each morning and when drift
accumulates. Success ("comfort held through the day"): the occupied comfort band holds at every
occupied step in every zone (true state).
"""

from __future__ import annotations

import torch

from ..kernels import process as kp
from .base import Episode, SceneSpec
from .process_common import ClippedGaussianSensors, ProcessScene, band_barrier, band_margins, episode_on, smoothstep

__all__ = ["BuildingScene", "COMFORT", "PROTECTION"]

HOUR = 3600.0
#: (T_lo, T_hi) °C and (H_lo, H_hi) % RH while occupied, and otherwise.
COMFORT = ((20.0, 26.0), (30.0, 70.0))
PROTECTION = ((15.0, 30.0), (20.0, 80.0))
RAMP = 2.0 * HOUR  # s: the barrier's comfort band ramps in/out over this time
HEAT_MAX, MOIST_MAX = 10.0, 2.0  # kW, kg/h
SIGMA = (0.1, 1.0)  # °C, % RH
DRIFT_MAX = (0.05 / HOUR, 0.5 / HOUR)  # °C/s, %/s
# nominal thermostat: (heat-below, cool-above) °C and (humidify-below, dry-above) % per mode
SETPOINTS_OCCUPIED = ((20.5, 25.5), (32.0, 68.0))
SETPOINTS_UNOCCUPIED = ((16.0, 29.0), (22.0, 78.0))
GAIN_T, GAIN_H = 4.0, 0.5  # kW/K, (kg/h)/%


def _bands(t: torch.Tensor, t_on: torch.Tensor, t_off: torch.Tensor, smooth: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper limits ``[N, 6]`` (T1..3, H1..3) at clock ``t [N]`` for schedules ``[N]``:
    the step schedule (``smooth=False``) or the barrier's ramped one."""
    if smooth:
        w = smoothstep((t - (t_on - RAMP)) / RAMP) * smoothstep((t_off + RAMP - t) / RAMP)
    else:
        w = ((t >= t_on) & (t < t_off)).to(t.dtype)
    w = w[:, None]
    lo_occ = torch.tensor([COMFORT[0][0]] * 3 + [COMFORT[1][0]] * 3, device=t.device)
    hi_occ = torch.tensor([COMFORT[0][1]] * 3 + [COMFORT[1][1]] * 3, device=t.device)
    lo_un = torch.tensor([PROTECTION[0][0]] * 3 + [PROTECTION[1][0]] * 3, device=t.device)
    hi_un = torch.tensor([PROTECTION[0][1]] * 3 + [PROTECTION[1][1]] * 3, device=t.device)
    return lo_un + (lo_occ - lo_un) * w, hi_un + (hi_occ - hi_un) * w


class BuildingScene(ProcessScene):
    """Three-zone building over one day (module docstring). Args: num_worlds, device, seed,
    horizon (control steps of 60 s, default 1440 = one day)."""

    STATE_TYPE = kp.building_state
    CONTROL_TYPE = kp.building_control
    RHS = kp.building_rhs
    ode_dim = 7
    RUN_SCALES = {
        "quick": {"data_worlds": 16, "data_steps": 1440, "max_epochs": 20, "window": 10, "horizon": 1440, "correlation_time": 1200.0},
        "paper": {"data_worlds": 64, "data_steps": 1440, "max_epochs": 40, "window": 10, "horizon": 1440, "correlation_time": 1200.0},
    }
    #: CBF gains [1/s] for a 60-s control period (α·dt = 0.1: the continuous-time condition must
    #: not let the barrier fall faster than a sample can see).
    CBF_GAINS = {"alpha1": 1.0 / 600.0, "alpha2": 1.0 / 600.0}

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, horizon: int = 1440):
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        super().__init__(num_worlds, device, substeps=6, launches=1, h=10.0)
        names = [f"T{i}" for i in (1, 2, 3)] + [f"H{i}" for i in (1, 2, 3)]
        self.spec = SceneSpec(
            name="building", state_dim=7, control_dim=6, measurement_dim=7, learn_dim=7, config_dim=7, dt=60.0,
            horizon=horizon, control_min=(-HEAT_MAX,) * 3 + (-MOIST_MAX,) * 3,
            control_max=(HEAT_MAX,) * 3 + (MOIST_MAX,) * 3,
            constraint_names=tuple(f"{n}_min" for n in names) + tuple(f"{n}_max" for n in names),
            goal_tolerance=3.0, relative_degree=1)
        self.sensors = ClippedGaussianSensors(
            names + ["clock"], [SIGMA[0]] * 3 + [SIGMA[1]] * 3 + [0.0], read=lambda x: x[:, :7], device=self.device,
            drift_max=[DRIFT_MAX[0]] * 3 + [DRIFT_MAX[1]] * 3 + [0.0], clock=lambda x: x[:, 6], clock_channel=6)
        self.sensors.duration = horizon * self.spec.dt
        self.reset(seed)

    # -- episode ------------------------------------------------------------------------------
    def reset(self, seed: int) -> Episode:
        """Sample one day per world (ranges in the module docstring), install it, return it."""
        g = torch.Generator().manual_seed(int(seed))
        n = self.num_worlds

        def U(lo, hi, k=1):
            return lo + (hi - lo) * torch.rand(n, k, generator=g)

        cols = [U(1.5e6, 2.5e6, 3), U(80.0, 150.0, 3), U(30.0, 80.0, 3), U(300.0, 420.0, 3), U(0.03, 0.07, 3),
                U(0.01, 0.04, 3), U(-5.0, 30.0), U(2.0, 6.0), U(25.0, 85.0), U(5.0, 15.0),
                U(7.0 * HOUR, 9.0 * HOUR), U(17.0 * HOUR, 19.0 * HOUR)]
        people = torch.floor(U(4.0, 13.0, 3))  # 4..12 occupants per zone
        cols += [75.0 * people, people * 0.07 / 3600.0]  # W and kg/s at full occupancy (ASHRAE)
        matrix = torch.cat(cols, dim=1)
        drift = torch.cat([U(-DRIFT_MAX[0], DRIFT_MAX[0], 3), U(-DRIFT_MAX[1], DRIFT_MAX[1], 3), torch.zeros(n, 1)], 1)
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

    # -- dynamics -----------------------------------------------------------------------------
    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One minute: ``x [N, 7]``, ``u [N, 6]`` (clamped to the bounds) -> ``x [N, 7]``.
        Differentiable in x and u."""
        self.check("x", x, 7)
        self.check("u", u, 6)
        return self.integrate(x, self.clamp_control(u))

    # -- protocol -----------------------------------------------------------------------------
    def _schedule(self):
        return self.params_matrix[:, 22], self.params_matrix[:, 23]

    def occupied(self, t: torch.Tensor) -> torch.Tensor:
        """``[N] bool`` occupied at clock ``t [N]`` (s)."""
        t_on, t_off = self._schedule()
        return (t >= t_on) & (t < t_off)

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, 12]`` margins of the step schedule's bands (°C, % RH); rows may be ``[M·N, 7]``
        stacked over time (the schedule repeats per world)."""
        t_on, t_off = (v.repeat(x.shape[0] // self.num_worlds) for v in self._schedule())
        lo, hi = _bands(x[:, 6], t_on, t_off, smooth=False)
        return band_margins(x[:, :6], lo, hi)

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, :7]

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
        """``z_meas = y`` (T, RH, clock), ``z_radius = radius`` (``3σ + λ_max t̂``) and, for the
        exact clock, half a sampling period (the sample's time within its period: a valid bound
        that keeps the bundle-weighted loss finite on a channel with no noise)."""
        zr = radius[:, :7].clone()
        zr[:, 6] = 0.5 * self.spec.dt
        return y[:, :7], zr

    def environment_estimate(self, y: torch.Tensor, radius: torch.Tensor, z_meas: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """The occupancy calendar ``[t_on, t_off] [N, 2]`` s, known exactly (radius 0)."""
        t_on, t_off = self._schedule()
        return torch.stack([t_on, t_off], dim=1), torch.zeros(y.shape[0], device=y.device)

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``[N, 6]``: one smooth row per ramped band at the clock ``z[:, 6]``
        (:func:`band_barrier`, ≤ the distance to either edge), differentiable in z."""
        lo, hi = _bands(z[:, 6], env[:, 0], env[:, 1], smooth=True)
        return band_barrier(z[:, :6], lo, hi)

