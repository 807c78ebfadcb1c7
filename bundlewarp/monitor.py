"""A fault monitor in the measurement path: detect, isolate and dead-reckon around lying sensors.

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
(d) **timestamp**: a reading older than the block's nominal latency plus one sample
    (``MeasurementProcess.stamp``) is flagged; one older than the nominal latency alone (a single
    held sample) is left out for that step only.

A flagged block is **isolated**: the loop reads the scene with that block's radius set to +inf,
so ``scene.state_measurement`` / ``scene.environment_estimate`` (tightest picks, static fusion)
ignore it; learned-state channels left without a reading are dead-reckoned with ``f̂`` from the
last reading at which the world had every channel, with radius :func:`channel_tube` (the estimator
stops fusing them). A reading that fails the innovation test is left out for that step even
before the count flags its block. A block consistent (every test passed) for ``reentry_window``
samples re-enters.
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
    """false_alarm: α, the stuck detector's false-alarm probability per block per trial (default
    1e-3). innovation_count: consecutive failed innovation tests that flag a block (default 2).
    reentry_window: consecutive consistent samples before an isolated block re-enters (default
    20). lipschitz_samples: states at which the model's Lipschitz constant is estimated when none
    is given (default 256)."""

    false_alarm: float = 1e-3
    innovation_count: int = 2
    reentry_window: int = 20
    lipschitz_samples: int = 256

    def __post_init__(self):
        if not (0.0 < self.false_alarm < 1.0):
            raise ValueError(f"false_alarm: got {self.false_alarm}; accepted: 0 < false_alarm < 1")
        for name in ("innovation_count", "reentry_window", "lipschitz_samples"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name}: got {v!r}; accepted: an int >= 1")


def _finite_radius(r: torch.Tensor) -> torch.Tensor:
    """A radius from a scene read with isolated blocks: NaN (inf·0) counts as unknown (+inf)."""
    return torch.nan_to_num(r, nan=math.inf, posinf=math.inf)


class FaultMonitor:
    """Detection, isolation and dead reckoning for every world of a :class:`~bundlewarp.loop.ClosedLoop`.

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
    blocks to isolate) and :meth:`dead_reckon` (the state reading with lost channels replaced).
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

    # -- set-up ---------------------------------------------------------------------------------
    def reset(self, y: torch.Tensor, radius: torch.Tensor, stamp: torch.Tensor, dt: float, steps: int) -> None:
        """Start an episode at the first reading ``y, radius [N, k]``, ``stamp [N, B]``; ``dt`` s per
        sample, ``steps`` samples in the trial (the horizon of the false-alarm bound)."""
        scene, s = self.scene, self.scene.sensors
        n, nb, dev = y.shape[0], len(s.blocks), y.device
        self.dt, self.steps = float(dt), int(steps)
        self.log_threshold = math.log(self.settings.false_alarm / self.steps)
        self.lo, self.hi = (v.to(dev) for v in s.valid_range(dev))
        self.latency = s.nominal_latency(dev).float()
        z0, r0 = scene.state_measurement(y, radius)
        # which learned-state channels each block feeds: isolate it alone and see what is lost
        dep = []
        for b in range(nb):
            rb = radius.clone()
            rb[:, s._slices[b]] = math.inf
            dep.append(~torch.isfinite(_finite_radius(scene.state_measurement(y, rb)[1])).any(0))
        self.feeds = torch.stack(dep).to(dev)                                   # [B, d] bool
        self.env_blocks = self._environment_blocks(y, radius, z0)
        if not self._given_lipschitz:
            self.lipschitz, self.growth = self._estimate_lipschitz(z0)
        self.prev_y = torch.full_like(y, math.nan)  # the first reading repeats nothing
        self.prev_stamp = torch.full_like(stamp, -math.inf)
        self.run_logp = torch.zeros(n, nb, device=dev)
        self.innov_run = torch.zeros(n, nb, dtype=torch.long, device=dev)
        self.ok_run = torch.zeros(n, nb, dtype=torch.long, device=dev)
        self.isolated = torch.zeros(n, nb, dtype=torch.bool, device=dev)
        self.first = torch.full((n, nb), -1, dtype=torch.long, device=dev)
        self.cause = torch.zeros(n, nb, dtype=torch.int8, device=dev)
        self.isolated_steps = torch.zeros(n, nb, dtype=torch.long, device=dev)
        self.degraded_steps = torch.zeros(n, dtype=torch.long, device=dev)
        self.dr_z, self.dr_e0 = z0.clone(), _finite_radius(r0).clone()
        self.age = torch.zeros(n, device=dev)
        self._prop = None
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

    # -- per step -------------------------------------------------------------------------------
    def detect(self, y, radius, stamp, z_raw, r_raw, u, env_prev=None, env_prev_radius=None) -> torch.Tensor:
        """Run the detectors on this step's reading and update the isolation; returns the blocks
        not to use this step, ``[N, B]`` bool: the isolated ones, those whose reading failed
        this step's innovation test (suspended for the step before the count flags them, so that
        one inconsistent reading never enters the static fusion) and those older than their
        nominal latency (a held sample certifies the past, not now; flagged beyond one sample).
        ``z_raw, r_raw``: the scene's state reading with no block isolated; ``u``: the control
        applied since the last reading (``None`` at the first); ``env_prev, env_prev_radius``: the
        fused environment before this reading."""
        s, set_ = self.scene.sensors, self.settings
        # (d) timestamp
        late, stale = lateness(self.t * self.dt - stamp, self.latency, self.dt)
        # (a) stuck: repeats whose stamp advanced (a held sample keeps its old stamp: that is (d))
        same = (s.block_min((y == self.prev_y).float()) > 0.5) & (stamp > self.prev_stamp)  # [N, B]
        logq = torch.log(s.repeat_probability(torch.where(torch.isnan(self.prev_y), y, self.prev_y)).clamp_min(1e-38))
        self.run_logp = torch.where(same, self.run_logp + logq, torch.zeros_like(logq))
        stuck = self.run_logp <= self.log_threshold
        moving = ~same | (logq == 0)
        # (b) range
        out = s.block_any((y + radius < self.lo) | (y - radius > self.hi))  # no true value in range fits
        # (c) innovation
        bad = torch.zeros_like(same)
        self._prop = None
        if u is not None:
            # one propagation serves both: the dead-reckoned state equals the last output in every
            # world with no lost channel (and its tube over age + dt the output's one-step tube);
            # a degraded world is predicted from its dead-reckoned ball (valid, a little looser)
            zp = self._prop = self.step_fn(self.model, self.dr_z, u, self.dt)
            rp = channel_tube(self.age + self.dt, self.dr_e0, self.lipschitz, self.innovation_error, self.growth)
            rr = _finite_radius(r_raw)
            viol = ((z_raw - zp).abs() > rr + rp) & torch.isfinite(rr)               # [N, d]
            bad = (viol.float() @ self.feeds.float().T) > 0                          # [N, B]
            if self.env_blocks and env_prev is not None:
                bad = bad | self._environment_inconsistent(y, radius, z_raw, env_prev, env_prev_radius)
        self.innov_run = torch.where(bad, self.innov_run + 1, torch.zeros_like(self.innov_run))
        innov = self.innov_run >= set_.innovation_count
        flag = stuck | out | innov | stale
        consistent = moving & ~out & ~bad & ~stale
        self.ok_run = torch.where(consistent, self.ok_run + 1, torch.zeros_like(self.ok_run))
        reenter = self.isolated & ~flag & (self.ok_run >= set_.reentry_window)
        code = torch.where(stuck, 1, torch.where(out, 2, torch.where(stale, 4, 3))).to(torch.int8)  # stale explains
        new = flag & (self.first < 0)
        self.first = torch.where(new, self.t, self.first)
        self.cause = torch.where(new, code, self.cause)
        self.isolated = (self.isolated | flag) & ~reenter
        self.isolated_steps += self.isolated.long()
        self.degraded_steps += self.isolated.any(1).long()
        self.prev_y, self.prev_stamp = y.clone(), stamp.clone()
        return self.isolated | bad | late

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
        """The state reading with the isolated blocks dropped (``z_iso, r_iso``: the scene's, with
        +inf where a channel lost its reading) and those channels dead-reckoned. Returns
        ``(z [N, d], z_radius [N, d], lost [N, d] bool, tube [N])``, ``tube`` the largest
        dead-reckoning radius in use (0 where none)."""
        r_iso = _finite_radius(r_iso)
        lost = ~torch.isfinite(r_iso)
        degraded = lost.any(1)
        prop = self.dr_z if self._prop is None else self._prop
        self.age = torch.where(degraded, self.age + (0.0 if u is None else self.dt), torch.zeros_like(self.age))
        self.dr_z = torch.where(degraded[:, None], prop, z_iso)
        self.dr_e0 = torch.where(degraded[:, None], self.dr_e0, r_iso)
        tube_r = channel_tube(self.age, self.dr_e0, self.lipschitz, self.model_error, self.growth)
        z = torch.where(lost, self.dr_z, z_iso)
        r = torch.where(lost, tube_r, r_iso)
        self.t += 1
        return z, r, lost, torch.where(lost, tube_r, torch.zeros_like(tube_r)).amax(1)

    def record(self) -> dict[str, torch.Tensor]:
        """Per-world record: ``first_detection [N, B]`` (step, −1 if never flagged), ``cause
        [N, B]`` int8 (:data:`CAUSES`, 0 if never), ``isolated_steps [N, B]``, ``degraded_steps [N]``
        (steps with some block isolated)."""
        return {"first_detection": self.first.clone(), "cause": self.cause.clone(),
                "isolated_steps": self.isolated_steps.clone(), "degraded_steps": self.degraded_steps.clone()}
