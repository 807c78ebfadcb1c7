"""A fault monitor in the measurement path: detect lying sensors; widen, isolate and dead-reckon.

Per sensor block (``scene.sensors.blocks``) and per world, batched, from what a controller has:

(a) **stuck**: a block whose reading repeats exactly while its nominal noise is non-zero. A
    healthy block repeats with probability at most ``q_b`` (``SensorArray.repeat_probability``:
    noise density times the float32 cell, whatever the past), so a run of ``W`` repeats has
    probability ``≤ q_b^W``; over ``T`` samples (the horizon) the union bound ``T q_b^W ≤ α``
    gives the run length. The monitor sums ``log q_b`` over the current run and flags it at
    ``≤ log(α / T)`` (α = ``MonitorSettings.false_alarm`` per block per trial). Exact blocks
    (``q_b = 1``) are never flagged by this test.
(b) **out of range**: a component whose certified ball misses ``SensorArray.valid_range``
    entirely (saturated, dead: no true value in the range explains the reading) flags its block
    at once. The ball, not the bare reading: a healthy hygrometer at 100 % RH reads up to 3σ above.
(c) **innovation**: both the new reading's ball (``z_meas`` with its certified ``z_radius``) and
    the one-step prediction of the previous certified state (``f̂`` over dt, radius grown by the
    model-error tube :func:`bundlewarp.bundle.channel_tube`; in a world that is dead-reckoning, the
    prediction of its dead-reckoned ball) contain the truth, so they must
    intersect: ``|z_i − ẑ_i| ≤ r_i + r̂_i``. A channel that fails implicates the blocks it is read
    from. For a static environment the same holds for each environment sensor alone against the
    fused estimate. It is a hard bound when the model-error bound and the Lipschitz constant hold;
    the block is flagged after ``innovation_count`` consecutive failures.
(d) **timestamp**: each reading's age (``MeasurementProcess.stamp``) against the block's nominal
    latency gives its lateness in whole samples (:func:`lateness`).

Three degradation levels per block: **trusted** (its reading at its radius), **widened** (its
reading kept, at a larger radius, honest for the sensor as it now behaves) and **isolated** (its
reading dropped). Hard faults isolate: stuck, out of range, or later than ``max_lag`` samples.
A sensor that is alive but worse is widened instead:

- **noise**: a block feeding learned channels whose innovation test fails ``innovation_count``
  times in a row is widened: each channel's radius becomes ``r + t_m · σ̂``, ``σ̂²`` the mean
  squared innovation over the last ``noise_window`` samples since it was widened (``m`` of
  them; the older ones predate the fault) and ``t_m`` the
  Student-t quantile at ``1 − α/(2d)``: for zero-mean Gaussian excess noise independent over
  time, ``g / σ̂ ~ t_m`` exactly, so the next reading's error is covered with probability
  ``≥ 1 − α/d`` per channel (``≥ 1 − α`` per world and sample). The innovation also carries the
  nominal noise and the prediction's error, which only raise ``σ̂``. A widened block that fails
  the widened test (``|z − ẑ| ≤ R + r̂``) ``innovation_count`` times in a row is isolated.
- **lateness**: a reading ``k`` samples older than nominal (``1 ≤ k ≤ max_lag``, from the
  stamps) certifies the state ``k`` samples ago; it is carried to now with ``f̂`` and the inputs
  applied since (from the monitor's certified output at that sample for the channels it does
  not hold; ``≤ lag_substeps`` RK4 steps, each with the mean input over its samples), radius
  :func:`channel_tube` over ``k·dt``. A late environment-only block is left out for the step
  (a static environment keeps its fused estimate). Two or more samples late still counts as a
  detection (cause ``stale``).

Per learned channel the loop gets the tighter of the widened or carried reading and the dead
reckoning: a channel whose blocks are isolated, or whose widened radius is above its
dead-reckoning tube (a widened reading already in use stays in use while the world is not
dead-reckoning), is **dead-reckoned** with ``f̂`` from the last output at which the world had
every channel, with radius :func:`channel_tube` (the estimator stops fusing it). The estimator
weighs a kept reading by its own radius (:attr:`FaultMonitor.noise_radius`). A reading that
fails its test is left out for that step even before the count flags its block. A block
consistent (every test passed at its nominal radius) for ``reentry_window`` samples returns to
trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .bundle import channel_tube, log_norm_estimate, model_jacobian
from .dynamics import INTEGRATORS

__all__ = ["MonitorSettings", "FaultMonitor", "CAUSES", "lateness"]

#: Detector codes in :meth:`FaultMonitor.record` ``cause`` (0: never flagged).
CAUSES = {1: "stuck", 2: "range", 3: "innovation", 4: "stale"}


def lateness(age: torch.Tensor, latency: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(late, stale)`` ``[N, B]`` bool for readings of ``age`` seconds against the blocks' nominal
    ``latency [B]``: late = at least one sample older than nominal (not this sample's reading),
    stale = at least two. Stamps lie on the sampling grid, so a late reading is a whole sample
    late: half-sample tolerances make the test immune to the stamps' float32 rounding (~1e-6 s at
    t = 12 s, which a 1e-6·dt tolerance read as late in a third of the grid's readings)."""
    return age > latency + 0.5 * dt, age > latency + 1.5 * dt


@dataclass(frozen=True)
class MonitorSettings:
    """false_alarm: α, the stuck detector's false-alarm probability per block per trial, and the
    widened radius' miss probability per world and sample (default 1e-3). innovation_count:
    consecutive failed innovation tests that widen a block, or isolate a widened one (default 2).
    reentry_window: consecutive consistent samples before a widened or isolated block is trusted
    again (default 20). lipschitz_samples: states at which the model's Lipschitz constant is
    estimated when none is given (default 256). noise_window: innovations the widened radius is
    estimated from (default 64). max_lag: samples a late reading may be carried over (default
    256; later: isolated). lag_substeps: RK4 steps that carry a late reading (default 8)."""

    false_alarm: float = 1e-3
    innovation_count: int = 2
    reentry_window: int = 20
    lipschitz_samples: int = 256
    noise_window: int = 64
    max_lag: int = 256
    lag_substeps: int = 8

    def __post_init__(self):
        if not (0.0 < self.false_alarm < 1.0):
            raise ValueError(f"false_alarm: got {self.false_alarm}; accepted: 0 < false_alarm < 1")
        for name in ("innovation_count", "reentry_window", "lipschitz_samples", "noise_window", "max_lag",
                     "lag_substeps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name}: got {v!r}; accepted: an int >= 1")


def _finite_radius(r: torch.Tensor) -> torch.Tensor:
    """A radius from a scene read with isolated blocks: NaN (inf·0) counts as unknown (+inf)."""
    return torch.nan_to_num(r, nan=math.inf, posinf=math.inf)


def widening_quantiles(window: int, miss: float) -> torch.Tensor:
    """``[window + 1]``: entry ``m`` is the Student-t quantile ``t_m(1 − miss/2)`` (``m`` degrees
    of freedom; +inf below 2): a new zero-mean Gaussian sample ``g`` exceeds ``t_m σ̂`` with
    probability ``miss``, ``σ̂²`` the mean of ``m`` earlier squared samples."""
    from scipy.stats import t as student_t

    m = torch.arange(window + 1, dtype=torch.float64)
    q = torch.tensor(student_t.ppf(1.0 - miss / 2.0, m.clamp_min(2.0).numpy()), dtype=torch.float64)
    return torch.where(m >= 2, q, torch.full_like(q, math.inf)).float()


class FaultMonitor:
    """Detection, widening, isolation and dead reckoning for every world of a
    :class:`~bundlewarp.loop.ClosedLoop`.

    Args:
        scene: the scene (its sensors, ``state_measurement``, ``environment_estimate``).
        model: the learned ``f̂(z, u) -> ż`` (the prediction and the dead reckoning).
        model_error: ``[d]`` bound on ``|f̂ − f|`` per learned-state channel (units/s), for the
            dead-reckoning tube (the bound the filter also uses).
        innovation_error: ``[d]`` pointwise bound for the innovation test's one-step prediction
            (default ``model_error``; at least it). A per-world *mean* bound (the runner's
            ``model_error``) is exceeded sample by sample by a model that misses a fast
            fluctuation (the worm's gait): the runner passes a high quantile of the pointwise
            residual here.
        lipschitz: ``L`` of ``f̂`` in z (1/s), used as every row's constant and the growth rate;
            ``None``: estimated at :meth:`reset` from the model's Jacobians at the first readings
            with random inputs in the control box (local estimates): each output's largest gradient
            norm ``L_i`` and the largest logarithmic norm ``μ`` (the tube's growth rate, see
            :func:`~bundlewarp.bundle.channel_tube`).
        settings: :class:`MonitorSettings`.

    The loop calls :meth:`reset` with the first reading, then per step :meth:`detect` (which
    blocks not to read at face value) and :meth:`dead_reckon` (the state reading with those
    channels replaced by their widened or carried reading, or dead-reckoned).
    """

    def __init__(self, scene, model, model_error: torch.Tensor, lipschitz: float | None = None,
                 settings: MonitorSettings = MonitorSettings(), innovation_error: torch.Tensor | None = None):
        d = scene.spec.learn_dim
        rho, rho_step = (torch.as_tensor(v, dtype=torch.float32, device=scene.device)
                         for v in (model_error, model_error if innovation_error is None else innovation_error))
        for name, v in (("model_error", rho), ("innovation_error", rho_step)):
            if v.shape != (d,) or not torch.isfinite(v).all() or (v < 0).any():
                raise ValueError(f"{name}: need [{d}] finite values >= 0; got shape {tuple(v.shape)}")
        if lipschitz is not None and not (math.isfinite(lipschitz) and lipschitz >= 0.0):
            raise ValueError(f"lipschitz: got {lipschitz}; accepted: finite, >= 0, or None")
        self.scene, self.model, self.model_error, self.settings = scene, model, rho, settings
        self.innovation_error = torch.maximum(rho, rho_step)
        self.lipschitz = None if lipschitz is None else float(lipschitz)   # row constants L_i (or L)
        self.growth = self.lipschitz                                          # μ (1/s)
        self._given_lipschitz = lipschitz is not None
        self.step_fn = INTEGRATORS["rk4"]
        self.quantile = widening_quantiles(settings.noise_window, settings.false_alarm / d).to(scene.device)

    # -- set-up ---------------------------------------------------------------------------------
    def reset(self, y: torch.Tensor, radius: torch.Tensor, stamp: torch.Tensor, dt: float, steps: int) -> None:
        """Start an episode at the first reading ``y, radius [N, k]``, ``stamp [N, B]``; ``dt`` s per
        sample, ``steps`` samples in the trial (the horizon of the false-alarm bound)."""
        scene, s, set_ = self.scene, self.scene.sensors, self.settings
        n, nb, dev = y.shape[0], len(s.blocks), y.device
        self.dt, self.steps = float(dt), int(steps)
        self.log_threshold = math.log(set_.false_alarm / self.steps)
        self.lo, self.hi = (v.to(dev) for v in s.valid_range(dev))
        self.latency = s.nominal_latency(dev).float()
        z0, r0 = scene.state_measurement(y, radius)
        d = z0.shape[1]
        # which learned-state channels each block feeds: isolate it alone and see what is lost
        dep = []
        for b in range(nb):
            rb = radius.clone()
            rb[:, s._slices[b]] = math.inf
            dep.append(~torch.isfinite(_finite_radius(scene.state_measurement(y, rb)[1])).any(0))
        self.feeds = torch.stack(dep).to(dev)                                   # [B, d] bool
        self.learned_blocks = self.feeds.any(1)                                 # [B]
        self.env_blocks = self._environment_blocks(y, radius, z0)
        if not self._given_lipschitz:
            self.lipschitz, self.growth = self._estimate_lipschitz(z0)
        self.prev_y = torch.full_like(y, math.nan)  # the first reading repeats nothing
        self.prev_stamp = torch.full_like(stamp, -math.inf)
        zeros = lambda dtype: torch.zeros(n, nb, dtype=dtype, device=dev)
        self.run_logp = zeros(torch.float32)
        self.innov_run, self.wide_run, self.ok_run = zeros(torch.long), zeros(torch.long), zeros(torch.long)
        self.isolated, self.widened = zeros(torch.bool), zeros(torch.bool)
        self.first = torch.full((n, nb), -1, dtype=torch.long, device=dev)
        self.cause = zeros(torch.int8)
        self.isolated_steps, self.widened_steps = zeros(torch.long), zeros(torch.long)
        self.degraded_steps = torch.zeros(n, dtype=torch.long, device=dev)
        self.dr_z, self.dr_e0 = z0.clone(), _finite_radius(r0).clone()
        self.dr_e0_nominal = self.dr_e0.clone()   # the same with every reading at its nominal radius
        self.age = torch.zeros(n, device=dev)
        self.in_use = torch.zeros(n, d, dtype=torch.bool, device=dev)             # widened reading output
        self.innovations = torch.full((set_.noise_window, n, d), math.nan, device=dev)   # ring
        ring = set_.max_lag + 1
        self.past_z = torch.zeros(ring, n, d, device=dev)                        # outputs, by sample
        self.past_r = torch.full((ring, n, d), math.inf, device=dev)
        self.input_sum = torch.zeros(ring, n, scene.spec.control_dim, dtype=torch.float64, device=dev)
        self._prop = self._candidate = None
        self.t = 0

    def _environment_blocks(self, y, radius, z0) -> list[int]:
        """Blocks that feed no learned channel and alone give a finite environment estimate."""
        scene, s = self.scene, self.scene.sensors
        others = [b for b in range(len(s.blocks)) if not bool(self.feeds[b].any())]
        if not others:
            return []
        blind = radius.clone()
        for b in others:
            blind[:, s._slices[b]] = math.inf
        if torch.isfinite(_finite_radius(self._env(y, blind, z0)[1])).all():
            return []                                 # the environment does not come from sensors
        out = []
        for b in others:
            solo = blind.clone()
            solo[:, s._slices[b]] = radius[:, s._slices[b]]
            if torch.isfinite(_finite_radius(self._env(y, solo, z0)[1])).any():
                out.append(b)
        return out

    def _env(self, y, radius, z):
        env, r = self.scene.environment_estimate(y, radius, z)
        return env, _finite_radius(r[:, None] if r.ndim == 1 else r)

    def _estimate_lipschitz(self, z0: torch.Tensor) -> tuple[torch.Tensor, float]:
        """``(L_i [d], μ)`` from the model's Jacobians at sampled first readings and inputs."""
        spec = self.scene.spec
        g = torch.Generator(device=z0.device).manual_seed(0)
        idx = torch.randint(0, z0.shape[0], (self.settings.lipschitz_samples,), generator=g, device=z0.device)
        lo = torch.tensor(spec.control_min, device=z0.device)
        hi = torch.tensor(spec.control_max, device=z0.device)
        u = lo + (hi - lo) * torch.rand(len(idx), spec.control_dim, generator=g, device=z0.device)
        jac = model_jacobian(self.model, z0[idx], u).detach()
        return jac.norm(dim=2).amax(0), float(log_norm_estimate(jac))

    def _tube(self, t: torch.Tensor, e0: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        return channel_tube(t, e0, self.lipschitz, rho, self.growth)

    # -- late readings --------------------------------------------------------------------------
    def _carry(self, z: torch.Tensor, lag: torch.Tensor) -> torch.Tensor:
        """``z [N, d]`` at sample ``t − lag [N]`` carried to sample ``t`` with ``f̂`` and the inputs
        applied since: ``min(lag, lag_substeps)`` RK4 steps, each over a run of samples with
        their mean input (exact, one sample a step, up to ``lag_substeps`` samples)."""
        ring, t = self.input_sum.shape[0], self.t
        steps = lag.clamp(max=self.settings.lag_substeps)
        per = steps.clamp_min(1)
        for j in range(int(steps.max())):
            a, b = t - lag + (j * lag) // per, t - lag + ((j + 1) * lag) // per       # samples (a, b]
            rows = torch.arange(z.shape[0], device=z.device)
            u = (self.input_sum[b % ring, rows] - self.input_sum[a % ring, rows]) / (b - a).clamp_min(1)[:, None]
            h = ((b - a).float() * self.dt)[:, None]
            z = torch.where((j < steps)[:, None], self.step_fn(self.model, z, u.float(), h), z)
        return z

    def _readings_now(self, z_raw, r_raw, lag_blocks):
        """The state reading as of now, ``(z, r) [N, d]``: channels read ``k ≥ 1`` samples late
        (``lag_blocks [N, B]``, per block) carried over the world's largest lag from the output at
        that sample (:meth:`_carry`, radius the tube over the lag); the others as read."""
        lag_ch = (lag_blocks[:, :, None] * self.feeds[None].long()).amax(1)          # [N, d]
        lag = lag_ch.amax(1)                                                           # [N]
        if not bool((lag > 0).any()):
            return z_raw, r_raw
        ring = self.past_z.shape[0]
        rows = torch.arange(lag.shape[0], device=lag.device)
        at = (self.t - lag) % ring
        own = (lag_ch == lag[:, None]) & (lag[:, None] > 0)
        z0 = torch.where(own, z_raw, self.past_z[at, rows])
        e0 = torch.where(own, r_raw, self.past_r[at, rows])
        z_now = self._carry(z0, lag)
        r_now = self._tube(lag.float() * self.dt, torch.nan_to_num(e0, posinf=1e30), self.model_error)
        late = lag_ch > 0
        return torch.where(late, z_now, z_raw), torch.where(late, _finite_radius(r_now), r_raw)

    # -- per step -------------------------------------------------------------------------------
    def detect(self, y, radius, stamp, z_raw, r_raw, u, env_prev=None, env_prev_radius=None) -> torch.Tensor:
        """Run the detectors on this step's reading and update the levels; returns the blocks not
        to read at face value this step, ``[N, B]`` bool: the isolated and widened ones, late
        ones (carried or left out) and those whose reading failed this step's test (left out
        before the count flags them, so that one inconsistent reading never enters the static
        fusion). ``z_raw, r_raw``: the scene's state reading with no block isolated; ``u``: the
        control applied since the last reading (``None`` at the first); ``env_prev,
        env_prev_radius``: the fused environment before this reading."""
        s, set_ = self.scene.sensors, self.settings
        ring = self.input_sum.shape[0]
        if u is not None:
            self.input_sum[self.t % ring] = self.input_sum[(self.t - 1) % ring] + u.double()
        # (d) timestamp: whole samples late
        age = self.t * self.dt - stamp
        late, stale = lateness(age, self.latency, self.dt)
        lag = torch.where(late, torch.round((age - self.latency) / self.dt).long().clamp_min(1), 0)
        too_late = lag > set_.max_lag
        # (a) stuck: repeats whose stamp advanced (a held sample keeps its old stamp: that is (d))
        same = (s.block_min((y == self.prev_y).float()) > 0.5) & (stamp > self.prev_stamp)  # [N, B]
        logq = torch.log(s.repeat_probability(torch.where(torch.isnan(self.prev_y), y, self.prev_y)).clamp_min(1e-38))
        self.run_logp = torch.where(same, self.run_logp + logq, torch.zeros_like(logq))
        stuck = self.run_logp <= self.log_threshold
        moving = ~same | (logq == 0)
        # (b) range
        out = s.block_any((y + radius < self.lo) | (y - radius > self.hi))  # no true value in range fits
        # (c) innovation, at the nominal radius (bad) and at the widened one (bad_wide)
        bad, bad_wide = torch.zeros_like(same), torch.zeros_like(same)
        self._prop = self._candidate = None
        if u is not None:
            bad, bad_wide = self._innovation(y, radius, z_raw, r_raw, u, torch.where(too_late, 0, lag),
                                             env_prev, env_prev_radius)
        self.innov_run = torch.where(bad, self.innov_run + 1, torch.zeros_like(self.innov_run))
        innov = self.innov_run >= set_.innovation_count
        widen = innov & self.learned_blocks & ~self.isolated
        widened = self.widened | widen
        # a block just widened estimates its noise from its own samples since (the window's older
        # ones predate the fault and would understate it)
        fresh = self._fed(widen & ~self.widened)
        self.innovations[:, fresh] = math.nan
        self.wide_run = torch.where(bad_wide & widened, self.wide_run + 1, torch.zeros_like(self.wide_run))
        isolate = stuck | out | too_late | (innov & ~self.learned_blocks) | \
            (widened & (self.wide_run >= set_.innovation_count))
        # a widened block re-enters only on one-step predictions from the last output (a world that
        # is dead-reckoning predicts with a tube wide enough to pass the noise it was widened for)
        tight = (self.age == 0)[:, None] | ~self.widened
        consistent = moving & ~out & ~bad & ~stale & tight
        self.ok_run = torch.where(consistent, self.ok_run + 1, torch.zeros_like(self.ok_run))
        flag = isolate | widen | stale
        reenter = (self.isolated | widened) & ~flag & (self.ok_run >= set_.reentry_window)
        code = torch.where(stuck, 1, torch.where(out, 2, torch.where(stale | too_late, 4, 3))).to(torch.int8)
        new = flag & (self.first < 0)
        self.first = torch.where(new, self.t, self.first)
        self.cause = torch.where(new, code, self.cause)
        self.isolated = (self.isolated | isolate) & ~reenter
        self.widened = widened & ~self.isolated & ~reenter
        self.isolated_steps += self.isolated.long()
        self.widened_steps += self.widened.long()
        self.degraded_steps += self.isolated.any(1).long()
        self.prev_y, self.prev_stamp = y.clone(), stamp.clone()
        # widened blocks that pass their widened test and late ones that pass the nominal test are
        # read through the candidate (dead_reckon); the rest not trusted and on time are dropped
        self._left_out = self.isolated | torch.where(self.widened, bad_wide, bad)
        return self._left_out | self.widened | late

    def _innovation(self, y, radius, z_raw, r_raw, u, lag, env_prev, env_prev_radius):
        """``(bad, bad_wide) [N, B]``: blocks whose reading (carried to now where ``lag [N, B]``
        samples late) misses the one-step prediction at its nominal radius, and at its widened
        one; keeps the candidate readings for :meth:`dead_reckon` and updates the innovation window."""
        # one propagation serves both: the dead-reckoned state equals the last output in every
        # world with no lost channel (and its tube over age + dt the output's one-step tube);
        # a degraded world is predicted from its dead-reckoned ball (valid, a little looser)
        zp = self._prop = self.step_fn(self.model, self.dr_z, u, self.dt)
        rp = self._tube(self.age + self.dt, self.dr_e0, self.innovation_error)
        rp_nominal = self._tube(self.age + self.dt, self.dr_e0_nominal, self.innovation_error)
        zc, rc = self._readings_now(z_raw, _finite_radius(r_raw), lag)
        gap, known = (zc - zp).abs(), torch.isfinite(rc)
        count = (~torch.isnan(self.innovations)).sum(0)                                # [N, d]
        scale = torch.nan_to_num(self.innovations, nan=0.0).square().sum(0) / count.clamp_min(1)
        wide = torch.where(count >= 2, rc + self.quantile[count] * scale.sqrt(), math.inf)
        self.innovations[self.t % self.settings.noise_window] = torch.where(known, zc - zp, math.nan)
        bad = self._implicated((gap > rc + rp_nominal) & known)
        bad_wide = self._implicated((gap > wide + rp) & known)
        if self.env_blocks and env_prev is not None:
            bad = bad | self._environment_inconsistent(y, radius, z_raw, env_prev, env_prev_radius)
        self._candidate = (zc, wide, rc, _finite_radius(r_raw))
        return bad, bad_wide

    def _implicated(self, channels: torch.Tensor) -> torch.Tensor:
        """``[N, d]`` bool per learned channel -> ``[N, B]``: the blocks feeding a True channel."""
        return (channels.float() @ self.feeds.float().T) > 0

    def _fed(self, blocks: torch.Tensor) -> torch.Tensor:
        """``[N, B]`` bool per block -> ``[N, d]``: the learned channels a True block feeds."""
        return (blocks.float() @ self.feeds.float()) > 0

    def _environment_inconsistent(self, y, radius, z, env_prev, env_prev_radius) -> torch.Tensor:
        """``[N, B]``: an environment sensor whose own estimate's ball misses the fused one."""
        s = self.scene.sensors
        iso = s.expand(self.isolated)
        base = torch.where(iso, torch.full_like(radius, math.inf), radius)
        blind = base.clone()
        for b in self.env_blocks:
            blind[:, s._slices[b]] = math.inf
        bad = torch.zeros(y.shape[0], len(s.blocks), dtype=torch.bool, device=y.device)
        width = env_prev.shape[1] // env_prev_radius.shape[1]
        for b in self.env_blocks:
            solo = blind.clone()
            solo[:, s._slices[b]] = radius[:, s._slices[b]]
            env, r = self._env(y, solo, z)
            gap = (env - env_prev).reshape(y.shape[0], -1, width).norm(dim=2)      # [N, K]
            ok = torch.isfinite(r) & torch.isfinite(env_prev_radius)
            bad[:, b] = ((gap > r + env_prev_radius) & ok).any(1)
        return bad

    def dead_reckon(self, z_iso, r_iso, u) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The state reading with the blocks of :meth:`detect` dropped (``z_iso, r_iso``: the
        scene's, +inf where a channel lost its reading), each such channel taken from its widened
        or carried reading where that is usable and tighter than the dead reckoning, else
        dead-reckoned. Returns ``(z [N, d], z_radius [N, d], lost [N, d] bool, tube [N])``:
        ``lost`` the dead-reckoned channels, ``tube`` the largest radius of those and of the late
        readings carried over their lag (model-propagated too; 0 where none). After
        it, ``noise_radius [N, d]`` is the radius the state estimator weighs each kept reading by:
        the reading's own, as if it were trusted (+inf where dead-reckoned)."""
        r_iso = _finite_radius(r_iso)
        lost = ~torch.isfinite(r_iso)
        z_in, r_in, r_nominal = z_iso, r_iso, r_iso
        self.carried = torch.zeros_like(lost)
        self.noise_radius = r_iso
        if self._candidate is not None:
            zc, wide, rc, r_read = self._candidate
            widened = self._fed(self.widened)
            dropped = self._fed(self._left_out)
            r_cand = torch.where(widened, wide, rc)
            tube_next = self._tube(self.age + self.dt, self.dr_e0, self.model_error)
            # the tighter one (ties: the reading); a widened reading that was in use last step in a
            # world not dead-reckoning stays in use: the step from it is no surer than it is
            keep = self.in_use & widened & (self.age == 0)[:, None]
            take = lost & ~dropped & torch.isfinite(r_cand) & ((r_cand <= tube_next) | keep)
            self.in_use = take & widened
            self.carried = take & ~widened & (rc > r_read)      # a late reading, carried over its lag
            lost = lost & ~take
            z_in, r_in = torch.where(take, zc, z_iso), torch.where(take, r_cand, r_iso)
            r_nominal = torch.where(take, rc, r_iso)
            # the estimator weighs a kept reading as before, by its own radius: what widens is the
            # certified radius (a carried reading's tube is a model-error worst case, not noise)
            self.noise_radius = torch.where(take, r_read, r_iso)
        degraded = lost.any(1)
        prop = self.dr_z if self._prop is None else self._prop
        self.age = torch.where(degraded, self.age + (0.0 if u is None else self.dt), torch.zeros_like(self.age))
        self.dr_z = torch.where(degraded[:, None], prop, z_in)
        self.dr_e0 = torch.where(degraded[:, None], self.dr_e0, r_in)
        self.dr_e0_nominal = torch.where(degraded[:, None], self.dr_e0_nominal, r_nominal)
        tube_r = self._tube(self.age, self.dr_e0, self.model_error)
        z = torch.where(lost, self.dr_z, z_in)
        r = torch.where(lost, tube_r, r_in)
        ring = self.past_z.shape[0]
        self.past_z[self.t % ring], self.past_r[self.t % ring] = z, r
        self.t += 1
        return z, r, lost, torch.where(lost | self.carried, r, torch.zeros_like(r)).amax(1)

    @property
    def degraded(self) -> torch.Tensor:
        """``[N]`` bool: a block feeding the learned state is isolated (an isolated environment-only
        block loses nothing the static fusion holds; a widened or late block is in use)."""
        return (self.isolated & self.learned_blocks).any(1)

    def record(self) -> dict[str, torch.Tensor]:
        """Per-world record: ``first_detection [N, B]`` (step, −1 if never flagged), ``cause
        [N, B]`` int8 (:data:`CAUSES`, 0 if never), ``isolated_steps``, ``widened_steps [N, B]``,
        ``degraded_steps [N]`` (steps with some block isolated)."""
        return {"first_detection": self.first.clone(), "cause": self.cause.clone(),
                "isolated_steps": self.isolated_steps.clone(), "widened_steps": self.widened_steps.clone(),
                "degraded_steps": self.degraded_steps.clone()}
