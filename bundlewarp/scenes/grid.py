"""Grid frequency: four synchronous nodes on a ring recovering from a load step, sampled every 20 ms.

State ``x [N, 77] = [Δθ0..3 (rad), Δf0..3 (Hz), P_m0..3 (kW), P_L0..3 (kW), t (s), buffer,
history]``; ``buffer`` (40) holds the last five 20-ms frames of ``[Δf (4), RoCoF (4)]`` (frame k
taken (k+1)·20 ms ago): the PMUs' 100-ms reporting delay as a plant state, so ``step`` stays a
pure function of ``(x, u)``; ``history`` (20) the last five applied (clamped) commands, newest
first. Control ``u [N, 4] = Ṗ_m`` (kW/s): each generator's ramp rate, within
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
load step of 100-250 kW at one random node at t_s ∈ [1, 3] s (on the 20-ms grid, applied at the
start of that period). 250 kW is the largest step the ramp limit can hold: with every generator
ramping at +50 kW/s from the moment the step is seen, the nadir at the ranges' worst corner is
0.47 Hz (a larger step could not be recovered safely by any controller, so it would test the
disturbance, not the filter).

Sensors (PMUs at each node): frequency with σ = 0.01 Hz and RoCoF with σ = 0.05 Hz/s (Gaussian,
clipped at 3σ), both 100 ms old, plus the controller's own last five commands as exact channels
(radius 0): ``y(t) = [[Δf, RoCoF](t − 0.1 s) + v, u(t − h), …, u(t − 5h)]`` ``[N, 28]``.
:meth:`GridScene.state_measurement` is a Smith predictor: it carries the reading over those
commands with the nominal (mid-constant) swing equation, integrated exactly, so ``z_meas`` ≈
``z(t)`` (and the learner's pairs ``(z_meas(t), u(t))`` are aligned), with a bound from the
noise carried through the predictor plus the model error over the H, D, B ranges (see the
method). That bound is certified but wide (RoCoF ≈ 1.1 Hz/s at rest, median 2 Hz/s after the
step; the product k·B spans ±95 % of its mid value): the true error is ≤ 0.31 of it in the
tests. Not covered: the 100 ms after the load step, when the reading predates the step (a
process disturbance of up to 2.9 Hz/s, not sensing).

Constraint ``[N, 8] = [Δf + 0.5, 0.5 − Δf]`` (Hz); the barrier is the same two linear rows per
node (a single quadratic row ``0.25 − Δf²`` has zero gradient at Δf = 0, so at rest its HOCBF row
would not contain u at all and the robust margin could never be met). Nominal controller:
secondary control ``u = −K_f Δf̂ − K_R RoCoF̂`` (integral action on frequency through the ramp),
600 kW/s per Hz and 250 kW/s per Hz/s, dispatched within the units' economic ramp rate of
±20 kW/s; ±50 kW/s is their emergency rate, which only the safety filter calls on. On the centre
of inertia (Σ 2H S/f0 ≈ 720 kW s/Hz) the gains give ω_n ≈ 1.8 rad/s, ζ ≈ 0.7. With the true state
and 256 trials the nominal holds the band in 89 % of them (the larger steps dip to 0.62 Hz); the
emergency rate is what holds the largest step (tests). Success
("frequency restored after the step"): |Δf| ≤ 0.05 Hz at every node over the last 2 s and no
violation. Horizon 12 s (600 steps).

Learning: :meth:`GridScene.dynamics_prior` is the swing equation on ``z`` with the ranges' mid
constants (fixed); the network learns the residual. The data are excited over the whole ramp
range (OU σ 50 kW/s, clipped, correlation 1 s, nominal feedback weight 0.2) and differenced over
100 ms (the Smith-forwarded RoCoF carries 0.085 Hz/s rms of noise; over 40 ms that swamped
``∂Δf̈/∂u`` ≈ 0.006 Hz/s² per kW/s).
"""

from __future__ import annotations

import math

import torch

from ..dynamics import LinearPrior
from ..kernels import process as kp
from .base import Episode, SceneSpec
from .process_common import CLIP_SIGMA, ClippedGaussianSensors, ProcessScene, band_margins, episode_on

__all__ = ["GridScene", "DELAY_STEPS", "ECONOMIC_RAMP", "F_LIMIT", "RAMP_MAX"]

F0, S = 50.0, 1000.0  # Hz, kVA
H_RANGE, D_RANGE, B_RANGE = (3.0, 6.0), (15.0, 30.0), (800.0, 1500.0)
#: load steps up to 250 kW: ramping every generator at the limit from the moment the step is
#: seen (100 ms + one period) holds the nadir at 0.47 Hz at the ranges' worst corner (H 3 s,
#: D 15 kW/Hz, B 800 kW/rad; tested); a 350-kW step there dips to 0.82 Hz whatever the control.
STEP_RANGE, STEP_TIME = (100.0, 250.0), (1.0, 3.0)  # kW, s
RAMP_MAX = 50.0  # kW/s
F_LIMIT = 0.5  # Hz
DT = 0.02  # s
DELAY_STEPS = 5  # 100 ms
SIGMA_F, SIGMA_R = 0.01, 0.05  # Hz, Hz/s
K_F, K_R = 600.0, 250.0  # nominal gains: kW/s per Hz, kW/s per Hz/s
ECONOMIC_RAMP = 20.0  # kW/s: the nominal dispatch's ramp limit (the units' normal rate; ±50 is the emergency rate)
RESTORED, SETTLE = 0.05, 2.0  # Hz, s
LINES = ((0, 1), (1, 2), (2, 3), (3, 0))
ODE_DIM, FRAME = 17, 8
HIST = ODE_DIM + DELAY_STEPS * FRAME  # first index of the command history in x
STATE_DIM = HIST + DELAY_STEPS * 4
#: Physical range: PMUs read Δf within ±5 Hz and RoCoF within ±20 Hz/s; the command log holds
#: ramps within the emergency rate.
SENSOR_RANGE = ([-5.0] * 4 + [-20.0] * 4 + [-RAMP_MAX] * (4 * DELAY_STEPS),
                [5.0] * 4 + [20.0] * 4 + [RAMP_MAX] * (4 * DELAY_STEPS))


def _mid(r):
    return 0.5 * (r[0] + r[1])


def _spread(values, mid):
    """max |v − mid| over the corners ``values`` (products of the ranges' ends)."""
    return max(abs(v - mid) for v in values)


K_MID = F0 / (2.0 * _mid(H_RANGE) * S)  # 1/(kW s²)·Hz: f0/(2 H̄ S)
K_ENDS = (F0 / (2.0 * H_RANGE[0] * S), F0 / (2.0 * H_RANGE[1] * S))
#: Bounds on the RoCoF-row model error of the mid-constant swing equation over the ranges,
#: ``|Ṙ_true − Ṙ_nom| ≤ C_U |u_i| + C_R |R_i| + C_L Σ_j∈nbr(i) |Δf_i − Δf_j|``.
C_U = _spread(K_ENDS, K_MID)
C_R = _spread([k * d for k in K_ENDS for d in D_RANGE], K_MID * _mid(D_RANGE))
C_L = 2.0 * torch.pi * _spread([k * b for k in K_ENDS for b in B_RANGE], K_MID * _mid(B_RANGE))


class GridScene(ProcessScene):
    """The four-node grid (module docstring). Args: num_worlds, device, seed, horizon (steps of
    20 ms, default 600 = 12 s)."""

    STATE_TYPE = kp.grid_state
    CONTROL_TYPE = kp.grid_control
    RHS = kp.grid_rhs
    ode_dim = ODE_DIM
    RUN_SCALES = {
        "quick": {"data_worlds": 32, "data_steps": 600, "max_epochs": 30, "window": 5, "horizon": 600, "correlation_time": 1.0, "data_feedback": 0.2, "data_excitation": 1.0},
        "paper": {"data_worlds": 128, "data_steps": 600, "max_epochs": 60, "window": 5, "horizon": 600, "correlation_time": 1.0, "data_feedback": 0.2, "data_excitation": 1.0},
    }
    #: HOCBF gains [1/s], α·dt = 0.4. At rest the robust row needs α1 α2 (0.5 − δ_f) to exceed
    #: (α1 + α2) δ_R + Σ_j |∂Δf̈/∂Δf_j| δ_f + the model error (Smith bound at rest: δ_f ≈ 0.07 Hz,
    #: δ_R ≈ 1.1 Hz/s): no slack at rest in the quick run; 40/40 measured worse (mcbf CSR 92.7
    #: vs 97.0, 16 trials, with the earlier 350-kW steps and a dense learned input matrix).
    CBF_GAINS = {"alpha1": 20.0, "alpha2": 20.0}
    #: Tube limit (Hz, Hz/s) for the fallback: 0.5, the band's half-width: a frequency known no
    #: better than ±0.5 Hz cannot be certified inside the ±0.5 Hz band from any reading.
    FALLBACK_TUBE = 0.5

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, horizon: int = 600):
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        super().__init__(num_worlds, device, substeps=10, launches=1, h=DT / 10)
        self.spec = SceneSpec(
            name="grid", state_dim=STATE_DIM, control_dim=4, measurement_dim=FRAME + 4 * DELAY_STEPS, learn_dim=8,
            config_dim=4, dt=DT, horizon=horizon, control_min=(-RAMP_MAX,) * 4, control_max=(RAMP_MAX,) * 4,
            constraint_names=tuple(f"f{i}_min" for i in range(4)) + tuple(f"f{i}_max" for i in range(4)),
            goal_tolerance=RESTORED, relative_degree=2)
        oldest = ODE_DIM + (DELAY_STEPS - 1) * FRAME
        names = [f"f{i}" for i in range(4)] + [f"rocof{i}" for i in range(4)] + \
            [f"u{i}_lag{k + 1}" for k in range(DELAY_STEPS) for i in range(4)]
        self.sensors = ClippedGaussianSensors(names, [SIGMA_F] * 4 + [SIGMA_R] * 4 + [0.0] * (4 * DELAY_STEPS),
                                              read=lambda x: torch.cat([x[:, oldest:oldest + FRAME], x[:, HIST:]], 1),
                                              device=self.device, latency=[DELAY_STEPS * DT] * FRAME + [0.0] * (4 * DELAY_STEPS),
                                              valid_range=SENSOR_RANGE)
        self.sensors.duration = horizon * DT
        self._setup_predictor()
        self.reset(seed)

    def _setup_predictor(self) -> None:
        """The Smith predictor's constants (float64, then float32 on the device): the nominal
        (mid-constant) swing equation on ``z`` discretised exactly over one 20-ms period,
        ``Φ = e^{Ā h}``, ``Γ = ∫₀ʰ e^{Ā s} ds B̄`` (matrix exponential of ``[[Ā, B̄], [0, 0]] h``);
        ``|Φᵏ|`` (elementwise) for ``k = 0..d`` to carry the reading noise; ``e^{|Ā| h}``, an
        elementwise bound on ``|e^{Ā s}|`` for ``0 ≤ s ≤ h`` (every term of the series of ``e^{Ā s}`` is bounded
        elementwise by the one of ``e^{|Ā| s}``, which grows with s)."""
        prior = self.dynamics_prior()
        A, B = prior.A.detach().double(), prior.B.detach().double()
        M = torch.zeros(12, 12, dtype=torch.float64)
        M[:8, :8], M[:8, 8:] = A, B
        E = torch.linalg.matrix_exp(M * DT)
        phi = E[:8, :8]
        powers = [torch.eye(8, dtype=torch.float64)]
        for _ in range(DELAY_STEPS):
            powers.append(phi @ powers[-1])
        dev = self.device
        self._phi, self._gamma = phi.float().to(dev), E[:8, 8:].float().to(dev)
        self._phi_abs_pow = torch.stack([q.abs() for q in powers]).float().to(dev)  # [d+1, 8, 8]
        self._phi_abs = phi.abs().float().to(dev)
        self._growth = torch.linalg.matrix_exp(A.abs() * DT).float().to(dev)
        adj = torch.zeros(4, 4)
        for i, j in LINES:
            adj[i, j] = adj[j, i] = 1.0
        self._adj = adj.to(dev)
        noise = torch.tensor([SIGMA_F] * 4 + [SIGMA_R] * 4, dtype=torch.float64) * CLIP_SIGMA
        self._noise_radius = (powers[-1].abs() @ noise).float().to(dev)  # [8]: nominal sensors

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
        x0 = torch.cat([theta[:, :, 0], z, pm, z, torch.zeros(n, 1), torch.zeros(n, DELAY_STEPS * (FRAME + 4))], 1)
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
        start and the command history by the applied (clamped) ``u``. ``x [N, 77]``,
        ``u [N, 4]`` -> ``x [N, 77]``; differentiable in x and u."""
        self.check_tensor("x", x, self.spec.state_dim)
        self.check_tensor("u", u, 4)
        x = self._with_load(x)
        u = self.clamp_control(self.saturate(u))  # clipped: zero gradient beyond the bounds (set_saturation)
        frame = torch.cat([x[:, 4:8], self.rocof(x)], dim=1)
        ode = self.integrate(x[:, :ODE_DIM], u)
        buffer = torch.cat([frame, x[:, ODE_DIM:ODE_DIM + (DELAY_STEPS - 1) * FRAME]], dim=1)
        history = torch.cat([u, x[:, HIST:HIST + (DELAY_STEPS - 1) * 4]], dim=1)
        return torch.cat([ode, buffer, history], dim=1)

    def dynamics_prior(self) -> LinearPrior:
        """The swing equation on ``z`` with the ranges' mid constants (H 4.5 s, D 22.5 kW/Hz,
        B 1150 kW/rad), fixed: ``ż = [RoCoF, k̄ (u − D̄ RoCoF − 2π B̄ L Δf)]``, ``k̄ = f0/(2 H̄ S)``.
        The learner adds what a world's own constants change. The same model is the Smith
        predictor's in :meth:`state_measurement`."""
        h, d, b = (sum(r) / 2.0 for r in (H_RANGE, D_RANGE, B_RANGE))
        k = F0 / (2.0 * h * S)
        lap = self._laplacian(torch.full((1, 4), b))[0]
        eye = torch.eye(4)
        A = torch.zeros(8, 8)
        A[:4, 4:] = eye
        A[4:, :4] = -k * 2.0 * torch.pi * lap
        A[4:, 4:] = -k * d * eye
        B = torch.cat([torch.zeros(4, 4), k * eye])
        return LinearPrior(8, 4, A=A, B=B, learnable=False)

    def input_structure(self) -> torch.Tensor:
        """``[8, 4]``: generator i's ramp moves only its own node's RoCoF derivative (``Δf̈_i``)."""
        mask = torch.zeros(8, 4, dtype=torch.bool)
        mask[4:] = torch.eye(4, dtype=torch.bool)
        return mask

    # -- protocol -----------------------------------------------------------------------------
    def constraint_units(self) -> tuple[str, ...]:
        return ("Hz",) * len(self.spec.constraint_names)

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
        """``u = −K_f Δf̂ − K_R RoCoF̂`` kW/s, within the economic ramp ±20 kW/s ``[N, 4]``."""
        return (-K_F * z_hat[:, 0:4] - K_R * z_hat[:, 4:8]).clamp(-ECONOMIC_RAMP, ECONOMIC_RAMP)

    def fallback_action(self, obs, hold: torch.Tensor | None = None) -> torch.Tensor:
        """The safe-side input: the secondary control at the units' EMERGENCY ramp,
        ``u = −K_f Δf̂ − K_R RoCoF̂`` clamped to ±50 kW/s ``[N, 4]``, on ``obs.z_hat`` (dead
        reckoning once the PMUs are isolated). No input without information is safe here: the
        steady deviation is ``(ΣP_m − P_L)/ΣD`` and ΣD ≤ 120 kW/Hz, so the ±0.5 Hz band admits a
        generation window 120 kW wide, while the unseen step spans 100-250 kW (150 kW); holding
        the band needs the step's size, which only the frequency carries. The fallback ramps
        every unit against the estimated deviation at the full rate that holds the largest step.
        ``hold``: unused."""
        return (-K_F * obs.z_hat[:, 0:4] - K_R * obs.z_hat[:, 4:8]).clamp(-RAMP_MAX, RAMP_MAX)

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[N]``: no violation at any step ``t ≥ 1`` and |Δf| ≤ 0.05 Hz at every node over the
        last 2 s."""
        f = record["x"][1:, :, 4:8]
        settle = max(1, int(round(SETTLE / DT)))
        safe = (f.abs() <= F_LIMIT).all(dim=2).all(dim=0)
        return safe & (f[-settle:].abs() <= RESTORED).all(dim=2).all(dim=0)

    # -- mCBF hooks (measurements only) -------------------------------------------------------
    def state_measurement(self, y: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Smith predictor: the 100-ms-old reading ``y_z = z(t − τ) + v`` carried over the
        last d = 5 commands (exact channels of ``y``) by the nominal model,
        ``ẑ_{k+1} = Φ ẑ_k + Γ u_{t−τ+kh}``, ``ẑ_0 = y_z``; ``ẑ_d`` ≈ ``z(t)``. ``y [N, 28]``,
        ``radius [N, 28]`` -> ``z_meas, z_radius [N, 8]``.

        Bound (linear in z between load changes; ``e = z − ẑ``): ``e = −Φᵈ v + p`` with
        ``ṗ = Ā p + g``, ``g = [0, Ṙ_true − Ṙ_nom](z, u)`` the model error, so
        ``|e_d| ≤ |Φᵈ| δ_v + P_d``, ``P_{k+1} = |Φ| P_k + h e^{|Ā|h} [0, G_k]``, with
        ``G_k,i = C_U |u_i| + C_R R̄_i + C_L Σ_{j∈nbr(i)} ΔF̄_ij`` (the constants' worst case
        over the H, D, B ranges, module constants) on the period's envelope of the true state:
        ``R̄ = max(|R̂_k|, |R̂_{k+1}|) + N_R + P_R``, ``ΔF̄_ij = max |Δf̂_i − Δf̂_j| + N_f,i + N_f,j
        + P_f,i + P_f,j`` (``N = max(|Φᵏ|, |Φᵏ⁺¹|) δ_v`` the noise carried so far), evaluated
        with ``P`` at the period's end from a first pass at its start. Approximations: inside a
        20-ms period the nominal path, the carried noise and ``P`` are taken at their endpoints'
        envelope (a fixed-point step, not a proof; the path's curvature there is < 1e-3 Hz,
        1e-2 Hz/s); the tests check coverage at every step, also at the ranges' corners. Not covered: the 100 ms after the load step (the reading
        predates the step: a process disturbance of up to f0 ΔP/(2 H S) = 2.9 Hz/s, not sensing).
        A reading with radius +inf (isolated by a fault monitor) makes every channel it reaches +inf.
        """
        self.check_tensor("y", y, self.spec.measurement_dim)
        if radius.shape != y.shape or radius.dtype != y.dtype or torch.isnan(radius).any() or (radius < 0).any():
            raise ValueError(f"radius: got {radius.dtype} {tuple(radius.shape)}; accepted: {y.dtype} {tuple(y.shape)}, "
                             ">= 0 (+inf: an isolated sensor)")
        n, d = y.shape[0], DELAY_STEPS
        commands = y[:, FRAME:].reshape(n, d, 4)  # [:, k] applied (k+1)·20 ms ago
        noise = torch.einsum("kij,nj->kni", self._phi_abs_pow, radius[:, :FRAME])  # [d+1, N, 8]
        z, p = y[:, :FRAME], torch.zeros(n, FRAME, device=y.device)
        for k in range(d):
            u = commands[:, d - 1 - k]
            z_next = z @ self._phi.T + u @ self._gamma.T
            env_r = torch.maximum(z[:, 4:].abs(), z_next[:, 4:].abs()) + torch.maximum(noise[k], noise[k + 1])[:, 4:]
            df = torch.maximum((z[:, :4, None] - z[:, None, :4]).abs(), (z_next[:, :4, None] - z_next[:, None, :4]).abs())
            n_f = torch.maximum(noise[k], noise[k + 1])[:, :4]
            p_end = p
            for _ in range(2):
                f_pair = df + n_f[:, :, None] + n_f[:, None, :] + p_end[:, :4, None] + p_end[:, None, :4]
                g = C_U * u.abs() + C_R * (env_r + p_end[:, 4:]) + C_L * (f_pair * self._adj).sum(2)
                forcing = torch.cat([torch.zeros_like(g), g], 1)
                p_end = p @ self._phi_abs.T + DT * forcing @ self._growth.T
            z, p = z_next, p_end
        # an isolated reading (radius +inf) gives inf·0 = NaN where |Φ| has zeros: +inf (unknown)
        return z, torch.nan_to_num(noise[d] + p, nan=math.inf, posinf=math.inf)

    def estimator_radius(self, z_radius: torch.Tensor) -> torch.Tensor:
        """The noise part ``|Φᵈ| 3σ`` of the radius (capped by ``z_radius``), without the
        model-error part ``P_d``: that is a worst case over the parameter ranges, not noise."""
        return torch.minimum(z_radius, self._noise_radius.expand_as(z_radius))

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``[N, 8] = [Δf + 0.5, 0.5 − Δf]`` Hz on the configuration ``z[:, :4]`` (the constraint)."""
        return band_margins(z[:, 0:4], -F_LIMIT, F_LIMIT)

