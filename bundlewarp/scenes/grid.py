"""Grid frequency: four synchronous nodes on a ring recovering from a load step, sampled every 20 ms.

State ``x [N, 57] = [Δθ0..3 (rad), Δf0..3 (Hz), P_m0..3 (kW), P_L0..3 (kW), t (s), buffer]``;
``buffer`` (40) holds the last five 20-ms frames of ``[Δf (4), RoCoF (4)]`` (frame k taken
(k+1)·20 ms ago): the PMUs' 100-ms reporting delay as a plant state, so ``step`` stays a pure
function of ``(x, u)``. Control ``u [N, 4] = Ṗ_m`` (kW/s): each generator's ramp rate, within
±50 kW/s (the paper's bound). The frequency constraint then has relative degree 2 in u, and
``z = [Δf, RoCoF]`` is an exact ``[q, q̇]`` layout: differentiating the swing equation,
``Δf̈_i = f0/(2 H_i S)(u_i − D_i RoCoF_i − Σ_j B_ij 2π (Δf_i − Δf_j))`` between load changes, a
function of ``(z, u)`` alone (angles and loads drop out).

Dynamics (``bundlewarp.kernels.process.grid_rhs``): swing equation
``2 H_i S/f0 · Δḟ_i = P_m,i − P_L,i − D_i Δf_i − Σ_j B_ij (Δθ_i − Δθ_j)`` (the paper's, in kW and
Hz with rating S), ``Δθ̇ = 2π Δf``, ``Ṗ_m = u``; RK4 at 2 ms (10 substeps per period; the
inter-node mode is ~1.5 Hz). Constants, randomised per world and trial: H ∈ [3, 6] s and
D ∈ [15, 30] kW/Hz (1-2 % load damping per % frequency on a 1000-kVA, 50-Hz base; typical
ranges, Kundur, *Power System Stability and Control*, 1994, ch. 3 and 11), ring lines
B ∈ [800, 1500] kW/rad, S = 1000 kVA, f0 = 50 Hz. Start at a synchronous equilibrium
(Δf = 0) with random generation P_m ∈ ±50 kW (zero sum) and the line angles that carry it; a
load step of 100-350 kW at one random node at t_s ∈ [1, 3] s (on the 20-ms grid, applied at the
start of that period).

Sensors (PMUs at each node): frequency with σ = 0.01 Hz and RoCoF with σ = 0.05 Hz/s (Gaussian,
clipped at 3σ), both 100 ms old: ``y(t) = [Δf, RoCoF](t − 0.1 s) + v``.
:meth:`GridScene.state_measurement` brings the frequency forward by the delay with the measured
RoCoF and bounds the error with ``|Δf̈| ≤ R₂ = 15 Hz/s²``: an envelope of the protocol, not a
worst case (the inter-node mode at ~1.5 Hz makes a certified bound exceed the band; the tests
check it covers ≥ 99.5 % of steps). Not covered: the 100 ms after the load step, when the
delayed RoCoF has not yet seen the step's jump (a process disturbance, not sensing).

Constraint ``[N, 8] = [Δf + 0.5, 0.5 − Δf]`` (Hz); the barrier is the same two linear rows per
node (a single quadratic row ``0.25 − Δf²`` has zero gradient at Δf = 0, so at rest its HOCBF row
would not contain u at all and the robust margin could never be met). Nominal controller:
secondary control ``u = −K_f Δf̂ − K_R RoCoF̂`` (integral action on frequency through the ramp),
600 kW/s per Hz and 250 kW/s per Hz/s: on the centre of inertia (Σ 2H S/f0 ≈ 720 kW s/Hz) that is
ω_n ≈ 1.8 rad/s, ζ ≈ 0.7, so it settles within the horizon (with the true state: 94 % of 64 trials
restored), but it lets the larger steps dip past 0.5 Hz. Success
("frequency restored after the step"): |Δf| ≤ 0.05 Hz at every node over the last 2 s and no
violation. Horizon 12 s (600 steps).
"""

from __future__ import annotations

import torch

from ..kernels import process as kp
from .base import Episode, SceneSpec
from .process_common import ClippedGaussianSensors, ProcessScene, band_margins, episode_on

__all__ = ["GridScene", "DELAY_STEPS", "F_LIMIT", "RAMP_MAX"]

F0, S = 50.0, 1000.0  # Hz, kVA
H_RANGE, D_RANGE, B_RANGE = (3.0, 6.0), (15.0, 30.0), (800.0, 1500.0)
STEP_RANGE, STEP_TIME = (100.0, 350.0), (1.0, 3.0)  # kW, s
RAMP_MAX = 50.0  # kW/s
F_LIMIT = 0.5  # Hz
DT = 0.02  # s
DELAY_STEPS = 5  # 100 ms
SIGMA_F, SIGMA_R = 0.01, 0.05  # Hz, Hz/s
#: |Δf̈| bound [Hz/s²] of the delay bound: an envelope of the protocol (its 99.9th percentile
#: under the nominal controller is ≈ 14; the load step's first 100 ms exceed it).
FDDOT_BOUND = 15.0
K_F, K_R = 600.0, 250.0  # nominal gains: kW/s per Hz, kW/s per Hz/s
RESTORED, SETTLE = 0.05, 2.0  # Hz, s
LINES = ((0, 1), (1, 2), (2, 3), (3, 0))
ODE_DIM, FRAME = 17, 8


class GridScene(ProcessScene):
    """The four-node grid (module docstring). Args: num_worlds, device, seed, horizon (steps of
    20 ms, default 600 = 12 s)."""

    STATE_TYPE = kp.grid_state
    CONTROL_TYPE = kp.grid_control
    RHS = kp.grid_rhs
    ode_dim = ODE_DIM
    RUN_SCALES = {
        "quick": {"data_worlds": 32, "data_steps": 600, "max_epochs": 30, "window": 2, "horizon": 600, "correlation_time": 0.08},
        "paper": {"data_worlds": 128, "data_steps": 600, "max_epochs": 60, "window": 2, "horizon": 600, "correlation_time": 0.08},
    }
    #: HOCBF gains [1/s], α·dt = 0.4. At rest the robust row needs α1 α2 (0.5 − δ_f) to exceed
    #: (α1 + α2) δ_R + Σ_j |∂Δf̈/∂Δf_j| δ_f + the model error (δ_f = 0.12 Hz, δ_R = 1.65 Hz/s):
    #: measured with a trained model, every row is feasible at rest from α ≈ 18 on (13 % of
    #: the rows are not at 15, all at 8).
    CBF_GAINS = {"alpha1": 20.0, "alpha2": 20.0}

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, horizon: int = 600):
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        super().__init__(num_worlds, device, substeps=10, launches=1, h=DT / 10)
        self.spec = SceneSpec(
            name="grid", state_dim=ODE_DIM + DELAY_STEPS * FRAME, control_dim=4, measurement_dim=8, learn_dim=8,
            config_dim=4, dt=DT, horizon=horizon, control_min=(-RAMP_MAX,) * 4, control_max=(RAMP_MAX,) * 4,
            constraint_names=tuple(f"f{i}_min" for i in range(4)) + tuple(f"f{i}_max" for i in range(4)),
            goal_tolerance=RESTORED, relative_degree=2)
        oldest = ODE_DIM + (DELAY_STEPS - 1) * FRAME
        self.sensors = ClippedGaussianSensors([f"f{i}" for i in range(4)] + [f"rocof{i}" for i in range(4)],
                                              [SIGMA_F] * 4 + [SIGMA_R] * 4, read=lambda x: x[:, oldest:oldest + FRAME],
                                              device=self.device)
        self.sensors.duration = horizon * DT
        self.reset(seed)

    # -- episode ------------------------------------------------------------------------------
    def reset(self, seed: int) -> Episode:
        g = torch.Generator().manual_seed(int(seed))
        n = self.num_worlds

        def U(lo, hi, k=1):
            return lo + (hi - lo) * torch.rand(n, k, generator=g)

        H, D, B = U(*H_RANGE, 4), U(*D_RANGE, 4), U(*B_RANGE, 4)
        pm = U(-50.0, 50.0, 4)
        pm = pm - pm.mean(1, keepdim=True)
        theta = torch.linalg.pinv(self._laplacian(B)) @ pm[:, :, None]  # flows carry P_m (Δf = 0)
        node = torch.randint(0, 4, (n,), generator=g)
        size = U(*STEP_RANGE)[:, 0]
        t_step = torch.round(U(*STEP_TIME)[:, 0] / DT) * DT
        params = {"H": H, "D": D, "B": B, "S": torch.full((n,), S), "f0": torch.full((n,), F0),
                  "step": torch.nn.functional.one_hot(node, 4).float() * size[:, None], "t_step": t_step}
        z = torch.zeros(n, 4)
        x0 = torch.cat([theta[:, :, 0], z, pm, z, torch.zeros(n, 1), torch.zeros(n, DELAY_STEPS * FRAME)], 1)
        episode = episode_on(self.device, x0, torch.zeros(n, 4), torch.full((n, 4), F_LIMIT), params, seed)
        self.set_episode(episode)
        return episode

    @staticmethod
    def _laplacian(B: torch.Tensor) -> torch.Tensor:
        """``[N, 4, 4]`` weighted Laplacian of the ring with line coefficients ``B [N, 4]``."""
        L = torch.zeros(B.shape[0], 4, 4, device=B.device)
        for k, (i, j) in enumerate(LINES):
            L[:, i, i] += B[:, k]
            L[:, j, j] += B[:, k]
            L[:, i, j] -= B[:, k]
            L[:, j, i] -= B[:, k]
        return L

    def set_episode(self, episode: Episode) -> None:
        p = episode.params
        missing = [k for k in ("H", "D", "B", "S", "f0", "step", "t_step") if k not in p]
        if missing:
            raise ValueError(f"params: missing {missing}")
        matrix = torch.cat([p["H"], p["D"], p["B"], p["S"][:, None], p["f0"][:, None]], dim=1)
        if (matrix <= 0).any():
            raise ValueError("params: H, D, B, S, f0 must be > 0")
        self.install_params(matrix)
        self.episode = episode

    # -- dynamics -----------------------------------------------------------------------------
    def rocof(self, x: torch.Tensor) -> torch.Tensor:
        """``Δḟ [N, 4]`` Hz/s from the swing equation at ``x`` (torch, differentiable)."""
        p = self.episode.params
        theta = x[:, 0:4]
        flow = (self._laplacian(p["B"]) @ theta[:, :, None])[:, :, 0]
        imbalance = x[:, 8:12] - x[:, 12:16] - p["D"] * x[:, 4:8] - flow
        return p["f0"][:, None] / (2.0 * p["H"] * p["S"][:, None]) * imbalance

    def _with_load(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` with the loads the clock calls for (the step from ``t_step`` on)."""
        p = self.episode.params
        on = (x[:, 16] >= p["t_step"] - 0.5 * DT).float()[:, None]
        return torch.cat([x[:, :12], on * p["step"], x[:, 16:]], dim=1)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """20 ms: the load schedule applied at the period's start, the swing equation integrated
        with ``u`` (kW/s, clamped) held, the delay line shifted by the frame at the period's
        start. ``x [N, 57]``, ``u [N, 4]`` -> ``x [N, 57]``; differentiable in x and u."""
        self.check("x", x, self.spec.state_dim)
        self.check("u", u, 4)
        x = self._with_load(x)
        frame = torch.cat([x[:, 4:8], self.rocof(x)], dim=1)
        ode = self.integrate(x[:, :ODE_DIM], self.clamp_control(u))
        buffer = torch.cat([frame, x[:, ODE_DIM:ODE_DIM + (DELAY_STEPS - 1) * FRAME]], dim=1)
        return torch.cat([ode, buffer], dim=1)

    # -- protocol -----------------------------------------------------------------------------
    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, 8] = [Δf + 0.5, 0.5 − Δf]`` Hz."""
        return band_margins(x[:, 4:8], -F_LIMIT, F_LIMIT)

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        """``z = [Δf, RoCoF]`` ``[N, 8]`` (RoCoF under the loads the clock calls for)."""
        x = self._with_load(x)
        return torch.cat([x[:, 4:8], self.rocof(x)], dim=1)

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """``Δf [N, 4]`` Hz (the goal is 0)."""
        return x[:, 4:8]

    def nominal_controller(self, z_hat: torch.Tensor, episode: Episode) -> torch.Tensor:
        """``u = −K_f Δf̂ − K_R RoCoF̂`` kW/s, clamped ``[N, 4]``."""
        return self.clamp_control(-K_F * z_hat[:, 0:4] - K_R * z_hat[:, 4:8])

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[N]``: no violation at any step ``t ≥ 1`` and |Δf| ≤ 0.05 Hz at every node over the
        last 2 s."""
        f = record["x"][1:, :, 4:8]
        settle = max(1, int(round(SETTLE / DT)))
        safe = (f.abs() <= F_LIMIT).all(dim=2).all(dim=0)
        return safe & (f[-settle:].abs() <= RESTORED).all(dim=2).all(dim=0)

    # -- mCBF hooks (measurements only) -------------------------------------------------------
    def state_measurement(self, y: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The delayed readings brought forward by the delay: ``Δf̂ = y_f + τ_d y_R``,
        ``RoCoF̂ = y_R``. Taylor with ``|Δf̈| ≤ R₂``: ``|Δf̂ − Δf(t)| ≤ 3σ_f + τ_d 3σ_R + ½ τ_d² R₂``
        and ``|RoCoF̂ − RoCoF(t)| ≤ 3σ_R + τ_d R₂``."""
        tau = DELAY_STEPS * DT
        d_f = radius[:, 0:4] + tau * radius[:, 4:8] + 0.5 * tau * tau * FDDOT_BOUND
        d_r = radius[:, 4:8] + tau * FDDOT_BOUND
        return torch.cat([y[:, 0:4] + tau * y[:, 4:8], y[:, 4:8]], dim=1), torch.cat([d_f, d_r], dim=1)

    def estimator_radius(self, z_radius: torch.Tensor) -> torch.Tensor:
        """The noise part of the reading's radius (3σ after the delay compensation), without the
        Taylor term ``½τ_d²R₂`` / ``τ_d R₂``: that term is a worst case, not noise, and weighing the
        reading by it made the estimator trust the model ~10x too much (ẑ 0.3 Hz rms off)."""
        tau = DELAY_STEPS * DT
        return torch.cat([z_radius[:, 0:4] - 0.5 * tau * tau * FDDOT_BOUND, z_radius[:, 4:8] - tau * FDDOT_BOUND], dim=1)

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``[N, 8] = [Δf + 0.5, 0.5 − Δf]`` Hz on the configuration ``z[:, :4]`` (the constraint)."""
        return band_margins(z[:, 0:4], -F_LIMIT, F_LIMIT)

