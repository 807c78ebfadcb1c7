"""Exothermic reactor: a jacketed, continuously fed vessel (A -> B) run for a 3-h campaign,
sampled every 30 s.

State ``x [N, 6] = [T (°C), C_A, C_B (mol/L), s_T, s_A, s_B]``; ``s`` are the sensors' own
first-order states (the 5-s lag ``ṡ = (h(x) − s)/τ`` of the paper), integrated with the plant.
Control ``u [N, 2] = [T_c (°C, 20..90), F (L/s, 0..1)]``: jacket (coolant) temperature and feed.

Dynamics (``bundlewarp.kernels.process.reactor_rhs``), r = k0 exp(−E_a/(R T)) C_A:
``Ṫ = F/V (T_feed − T) − UA/(ρ c_p V)(T − T_c) + (−ΔH)/(ρ c_p) r``,
``Ċ_A = F/V (C_A0 − C_A) − r``, ``Ċ_B = −F/V C_B + r``: the paper's balances (its
``k_c/(m c_p)`` is ``UA/(ρ c_p V)``) with the feed's sensible heat ``F/V (T_feed − T)``, which an
energy balance of a fed vessel needs. Constant volume (overflow at the feed rate).

Constants: E_a/R = 8750 K as in the textbook exothermic CSTR (Seborg, Edgar, Mellichamp & Doyle,
*Process Dynamics and Control*, the nonisothermal CSTR example, ΔH = −5·10⁴ J/mol there; also
Bequette, *Process Control*, 2003); V = 1000 L of a
water-like mixture (ρ c_p = 4180 J/(L K)), jacket UA = 5 kW/K (cooling time constant 14 min) and
k0 = 1.92·10⁸ 1/s (k = 1/300 s at 80 °C: a production-scale vessel, slower than the textbook's
100 L), ΔH = −1.2·10⁵ J/mol and C_A0 ≈ 2 mol/L (adiabatic rise ≈ 57 K, so the reaction heat
exceeds the preheated feed's cooling and the jacket must cool). Randomised per world and trial:
k0 ±10 %, UA ±10 % (fouling), ΔH ±5 %, T_feed ∈ [50, 60] °C, C_A0 ∈ [1.9, 2.1] mol/L, the campaign's feed rate
F_nom ∈ [0.25, 0.45] L/s and recipe temperature T_sp ∈ [84, 87] °C. Start at the steady
composition of T0 ∈ [72, 78] °C under F_nom, sensors settled.

Integration: RK4 at 0.1 s (300 substeps per 30-s period: 20 launches of 15 unrolled substeps).

Constraints ``[N, 2]``: ``85 − T`` (°C, runaway limit) and ``C_B − 1.3`` (mol/L, the product's
minimum quality in the outflow). Success ("target conversion reached safely"): conversion
``1 − C_A/C_A0 ≥ 0.85`` at the end of the campaign and no violation.

Sensors: T with σ = 0.3 °C, C_A and C_B with σ = 0.02 mol/L (Gaussian, clipped at 3σ), read from
the lagged sensor states s (τ = 5 s). The reading lags the state: with ``s(0) = x(0)``,
``|s − x| ≤ τ · sup|ẋ|``; :meth:`ReactorScene.state_measurement` adds ``τ R`` with R the largest
rate over the operating envelope (T ≤ 90 °C, C ≤ C_A0,max, every control in its bounds, every
constant at its worst, see :data:`RATE_BOUND`; the temperature's bound grows with the measured
C_A, see :meth:`ReactorScene.state_measurement`) to the noise bound 3σ.

Nominal controller: production control that rides the recipe temperature (some recipes sit above
the 85 °C limit, as when operators push a campaign): model-based P control of T via T_c with the
nominal constants, feed at the campaign's rate.

The safety filter measures a change of control in fractions of each input's range
(``SceneSpec.control_scale`` = 70 °C, 1 L/s): in raw units a litre per second would cost what a
degree costs, and the filter cooled by tripling the feed (the feed is at 50-60 °C), which cut
the residence time and the conversion (quick run: mcbf SR 12.5 %; with the ranges 87.5 %).
"""

from __future__ import annotations

import math

import torch

from ..kernels import process as kp
from .base import Episode, SceneSpec
from .process_common import ClippedGaussianSensors, ProcessScene, episode_on

__all__ = ["ReactorScene", "NOMINAL", "RATE_BOUND", "T_MAX", "QUALITY_MIN", "TARGET_CONVERSION"]

NOMINAL = {"k0": 1.92e8, "EoR": 8750.0, "V": 1000.0, "UA": 5000.0, "rho_cp": 4180.0, "dH": -1.2e5,
           "T_feed": 55.0, "C_A0": 2.0, "tau": 5.0}
SPREAD = {"k0": 0.10, "UA": 0.10, "dH": 0.05}
T_MAX, QUALITY_MIN, TARGET_CONVERSION = 85.0, 1.3, 0.85
CA0_RANGE = (1.9, 2.1)  # mol/L
TC_RANGE, F_MAX = (20.0, 90.0), 1.0
SIGMA = (0.3, 0.02, 0.02)
#: Physical range of the sensors: a 0..200 °C thermometer and two 0..5 mol/L analysers. Their
#: first-order lag (τ = 5 s) is sensor dynamics inside the fiber radius, not a transport delay:
#: nominal latency 0.
SENSOR_RANGE = ([0.0, 0.0, 0.0], [200.0, 5.0, 5.0])
T_ENVELOPE = 90.0  # °C: the rate bound holds while T stays below this
KP = 3.0  # nominal controller's proportional gain on T (K/K)


def _rate_bound() -> tuple[float, float, float]:
    """Envelope rate constants over T ∈ [20, 90] °C, C ≤ C_A0,max, controls in bounds, constants
    at their worst: ``|Ṫ| ≤ a + b C_A`` (a [K/s], b [K L/(mol s)]) and ``|Ċ_A|, |Ċ_B| ≤ R_C``."""
    n = NOMINAL
    k_max = n["k0"] * (1 + SPREAD["k0"]) * math.exp(-n["EoR"] / (T_ENVELOPE + kp.KELVIN))
    ca0 = CA0_RANGE[1]
    f_v = F_MAX / n["V"]
    kappa = n["UA"] * (1 + SPREAD["UA"]) / (n["rho_cp"] * n["V"])
    heat = -n["dH"] * (1 + SPREAD["dH"]) / n["rho_cp"]
    span = T_ENVELOPE - TC_RANGE[0]  # largest |T_feed − T|, |T − T_c| in the envelope
    return (f_v + kappa) * span, heat * k_max, (f_v + k_max) * ca0


#: ``(a, b, R_C)`` of :func:`_rate_bound`, used by the lag bound.
RATE_BOUND = _rate_bound()


class ReactorScene(ProcessScene):
    """The reactor campaign (module docstring). Args: num_worlds, device, seed, horizon (control
    steps of 30 s, default 360 = 3 h)."""

    STATE_TYPE = kp.reactor_state
    CONTROL_TYPE = kp.reactor_control
    RHS = kp.reactor_rhs
    ode_dim = 6
    RUN_SCALES = {
        "quick": {"data_worlds": 32, "data_steps": 360, "max_epochs": 30, "window": 3, "horizon": 360, "correlation_time": 180.0},
        "paper": {"data_worlds": 128, "data_steps": 360, "max_epochs": 60, "window": 3, "horizon": 360, "correlation_time": 180.0},
    }
    #: CBF gains [1/s] for a 30-s control period (α·dt = 0.1).
    CBF_GAINS = {"alpha1": 1.0 / 300.0, "alpha2": 1.0 / 300.0}
    #: Tube limit (°C; the concentrations' tubes stay far below it) for the fallback: 1 °C, the
    #: gap between the lowest recipe (84 °C) and the runaway limit (85 °C): a temperature known
    #: no better than that cannot tell a recipe below the limit from one above it.
    FALLBACK_TUBE = 1.0

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, horizon: int = 360):
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        super().__init__(num_worlds, device, substeps=15, launches=20, h=0.1)
        self.spec = SceneSpec(
            name="reactor", state_dim=6, control_dim=2, measurement_dim=3, learn_dim=3, config_dim=3, dt=30.0,
            horizon=horizon, control_min=(TC_RANGE[0], 0.0), control_max=(TC_RANGE[1], F_MAX),
            constraint_names=("T_max", "quality"), goal_tolerance=0.05, relative_degree=1,
            control_scale=(TC_RANGE[1] - TC_RANGE[0], F_MAX))
        self.sensors = ClippedGaussianSensors(["T", "C_A", "C_B"], SIGMA, read=lambda x: x[:, 3:6], device=self.device,
                                              valid_range=SENSOR_RANGE)
        self.sensors.duration = horizon * self.spec.dt
        self.reset(seed)

    # -- episode ------------------------------------------------------------------------------
    def reset(self, seed: int) -> Episode:
        g = torch.Generator().manual_seed(int(seed))
        n = self.num_worlds

        def U(lo, hi):
            return lo + (hi - lo) * torch.rand(n, generator=g)

        p = {k: torch.full((n,), v) for k, v in NOMINAL.items()}
        for k, s in SPREAD.items():
            p[k] = NOMINAL[k] * (1.0 + s * U(-1.0, 1.0))
        p["T_feed"], p["C_A0"] = U(50.0, 60.0), U(*CA0_RANGE)
        p["F_nom"], p["T_sp"] = U(0.25, 0.45), U(84.0, 87.0)
        T0 = U(72.0, 78.0)
        k = p["k0"] * torch.exp(-p["EoR"] / (T0 + kp.KELVIN))
        ca = p["C_A0"] / (1.0 + k * p["V"] / p["F_nom"])
        cb = p["C_A0"] - ca
        x0 = torch.stack([T0, ca, cb, T0, ca, cb], dim=1)
        ca0 = p["C_A0"]
        goal = torch.stack([(1 - TARGET_CONVERSION) * ca0, TARGET_CONVERSION * ca0], dim=1)
        limits = torch.tensor([T_MAX, QUALITY_MIN]).expand(n, 2)
        episode = episode_on(self.device, x0, goal, limits, p, seed)
        self.set_episode(episode)
        return episode

    def set_episode(self, episode: Episode) -> None:
        p = episode.params
        missing = [k for k in (*kp.REACTOR_PARAMS, "F_nom", "T_sp") if k not in p]
        if missing:
            raise ValueError(f"params: missing {missing}")
        matrix = torch.stack([p[k] for k in kp.REACTOR_PARAMS], dim=1)
        if (matrix[:, [0, 1, 2, 3, 4, 7, 8]] <= 0).any() or (p["dH"] >= 0).any():
            raise ValueError("params: k0, EoR, V, UA, rho_cp, C_A0, tau must be > 0 and dH < 0 (exothermic)")
        self.install_params(matrix)
        self.episode = episode

    # -- dynamics -----------------------------------------------------------------------------
    def rate(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``ẋ [N, 6]`` at ``x`` under ``u`` (torch, the kernel's right-hand side)."""
        p = self.episode.params
        T, ca, cb = x[:, 0], x[:, 1], x[:, 2]
        f_v = u[:, 1] / p["V"]
        r = p["k0"] * torch.exp(-p["EoR"] / (T + kp.KELVIN)) * ca
        dT = f_v * (p["T_feed"] - T) - p["UA"] / (p["rho_cp"] * p["V"]) * (T - u[:, 0]) - p["dH"] / p["rho_cp"] * r
        dA = f_v * (p["C_A0"] - ca) - r
        dB = -f_v * cb + r
        ds = (x[:, 0:3] - x[:, 3:6]) / p["tau"][:, None]
        return torch.cat([torch.stack([dT, dA, dB], 1), ds], 1)

    # -- protocol -----------------------------------------------------------------------------
    def constraint_units(self) -> tuple[str, ...]:
        return ("°C", "mol/L")

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, 2] = [85 − T (°C), C_B − 1.3 (mol/L)]``."""
        return torch.stack([T_MAX - x[:, 0], x[:, 2] - QUALITY_MIN], dim=1)

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0:3]

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """``[C_A, C_B]`` mol/L (the goal is the target conversion's composition)."""
        return x[:, 1:3]

    def conversion(self, x: torch.Tensor) -> torch.Tensor:
        """``1 − C_A/C_A0`` ``[N]`` (rows may be stacked over time)."""
        ca0 = self.episode.params["C_A0"].repeat(x.shape[0] // self.num_worlds)
        return 1.0 - x[:, 1] / ca0

    def nominal_controller(self, z_hat: torch.Tensor, episode: Episode) -> torch.Tensor:
        """``T_c = T_sp + K_p (T_sp − T̂) − (J r̂ + F/V (T_feed − T̂))/κ`` with the nominal
        constants (J = −ΔH/ρc_p, κ = UA/(ρc_p V), r̂ = k(T̂) Ĉ_A), ``F = F_nom``; ``[N, 2]``."""
        n = NOMINAL
        T, ca = z_hat[:, 0], z_hat[:, 1].clamp_min(0.0)
        t_sp, f = episode.params["T_sp"], episode.params["F_nom"]
        r = n["k0"] * torch.exp(-n["EoR"] / (T + kp.KELVIN)) * ca
        kappa = n["UA"] / (n["rho_cp"] * n["V"])
        gen = -n["dH"] / n["rho_cp"] * r + f / n["V"] * (n["T_feed"] - T)
        tc = t_sp + KP * (t_sp - T) - gen / kappa
        return self.clamp_control(torch.stack([tc, f], dim=1))

    def fallback_action(self, obs, hold: torch.Tensor | None = None) -> torch.Tensor:
        """The safe-side input ``[N, 2] = [T_c min (20 °C), F = 0]``: full cooling, no feed (needs
        no state). Without feed the vessel runs as a batch: ``Ċ_B = r ≥ 0`` (the quality row
        only gains), ``Ċ_A = −r ≤ 0`` (the heat release k(T) C_A only falls), and
        ``Ṫ = −κ (T − 20) + J k(T) C_A < 0`` wherever ``C_A < κ (T − 20) / (J k(T))`` (at 85 °C
        with the constants at their worst: C_A < 0.5 mol/L; the campaign runs at 0.15-0.4).
        Conversion only rises, so a campaign past its target stays past it. ``hold``: unused."""
        n = obs.z_hat.shape[0]
        return self.control_bounds(obs.z_hat)[0].expand(n, 2).clone()

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[N]``: final conversion ≥ 0.85 and every margin ≥ 0 at every step ``t ≥ 1``."""
        x = record["x"]
        T, N = x.shape[0] - 1, x.shape[1]
        flat = x[1:].reshape(T * N, -1)
        safe = (self.constraints(flat).reshape(T, N, -1) >= 0).all(dim=2).all(dim=0)
        return safe & (self.conversion(x[-1]) >= TARGET_CONVERSION)

    # -- mCBF hooks (measurements only) -------------------------------------------------------
    def state_measurement(self, y: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``z_meas = y`` (lagged, noisy T, C_A, C_B) and ``z_radius`` = noise bound 3σ plus the
        lag bound. With ``e = s − x``, ``ė = −e/τ − ẋ`` and ``e(0) = 0``:
        ``|e(t)| ≤ ∫₀^∞ e^{−σ/τ} |ẋ(t − σ)| dσ``. Concentrations: ``|ẋ| ≤ R_C`` gives ``τ R_C``.
        Temperature: ``|Ṫ| ≤ a + b C_A`` and ``C_A(t − σ) ≤ C_A(t) + R_C σ`` give
        ``τ (a + b (C_A(t) + τ R_C))`` with ``C_A(t) ≤ ŷ_A + δ_A``."""
        a, b, r_c = RATE_BOUND
        tau = NOMINAL["tau"]
        d_c = radius[:, 1:3] + tau * r_c
        ca_hi = y[:, 1].clamp_min(0.0) + d_c[:, 0]
        d_t = radius[:, 0] + tau * (a + b * (ca_hi + tau * r_c))
        return y[:, 0:3], torch.cat([d_t[:, None], d_c], dim=1)

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``[N, 2] = [85 − T, C_B − 1.3]`` on the learned state."""
        return self.constraints(z)
