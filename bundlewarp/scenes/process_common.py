"""What the three process-control scenes (building, reactor, grid) share.

- :class:`ClippedGaussianSensors`: one scalar channel per block, Gaussian noise of standard
  deviation σ_k clipped at ``CLIP_SIGMA`` σ_k (so the fiber is bounded; the clip moves 0.27 % of
  the samples onto the ball's edge), plus an optional drift ``λ_k t`` with a per-world rate
  ``|λ_k| ≤ λ_max,k`` and the clock read from the state. Fiber radius ``3σ_k + |λ_k| t``; the
  controller-usable bound ``3σ_k + λ_max,k t̂`` with the (exact) clock reading ``t̂``.
- :class:`ProcessScene`: an ODE part of the state integrated by a Warp RK4 kernel from
  :mod:`bundlewarp.kernels.process` (``substeps`` unrolled per launch, ``launches`` per control
  step, each launch its own output array so the tape's adjoint is exact), input checks, and the
  pieces of the mCBF contract that are the same for all three (no spatial environment: the
  constraints are fixed bands, so the environment is a zero placeholder with radius 0).
- :func:`band_margins`: the two rows ``v − lo`` and ``hi − v`` of a band constraint, also the
  scenes' barrier (linear rows: no curvature for the robust margin to pay for, and the input
  appears in every row even at the band's centre).
"""

from __future__ import annotations

import math

from typing import Callable, Sequence

import torch
import warp as wp

from ..sensors import SensorArray, SensorBlock, float_cell
from ..sim import WarpOp, warp_call
from .base import Episode, Scene, parse_device

__all__ = ["CLIP_SIGMA", "ClippedGaussianSensors", "ProcessScene", "band_margins", "smoothstep"]

#: Multiple of σ at which the nominal Gaussian noise is clipped (the fiber's radius).
CLIP_SIGMA = 3.0


def band_margins(v: torch.Tensor, lo, hi) -> torch.Tensor:
    """``[N, c]`` values, bounds broadcastable -> ``[N, 2c]`` margins ``[v − lo, hi − v]``."""
    return torch.cat([v - lo, hi - v], dim=1)


def smoothstep(s: torch.Tensor) -> torch.Tensor:
    """C¹ ramp ``3s² − 2s³`` of ``s`` clamped to [0, 1] (0 below, 1 above)."""
    s = s.clamp(0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


class ClippedGaussianSensors(SensorArray):
    """Scalar channels ``y_k = read(x)_k + clip(σ_k n, ±3σ_k) + λ_k t(x)`` (see module docstring).

    Args:
        names: one name per channel. sigma: σ_k per channel (0: exact channel, e.g. a clock).
        read: ``x [N, n] -> [N, k]``, the sensor's clean output (may be a lagged or delayed
            sensor state kept in ``x``).
        drift_max: λ_max,k per channel [units/s] (default none). clock: ``x -> t [N]`` seconds,
            needed with drift. clock_channel: index of the channel that reads the clock exactly.
        device: torch device.
        latency: seconds from a channel's sample time to the step that receives it (its nominal
            transport delay, default 0). valid_range: ``(lo, hi)`` per channel, the sensor's
            physical range (default unbounded).

    :meth:`set_drift` installs the per-world rates ``[N, k]`` (the scene does it on reset).
    """

    def __init__(self, names: Sequence[str], sigma: Sequence[float], read: Callable[[torch.Tensor], torch.Tensor],
                 device, drift_max: Sequence[float] | None = None, clock: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 clock_channel: int | None = None, latency: Sequence[float] | None = None,
                 valid_range: tuple[Sequence[float], Sequence[float]] | None = None):
        super().__init__([SensorBlock(n, 1) for n in names])
        self.device = torch.device(device)
        self.sigma = torch.tensor(sigma, dtype=torch.float32, device=self.device)
        if self.sigma.shape != (self.dim,) or (self.sigma < 0).any():
            raise ValueError(f"sigma: got {list(sigma)}; accepted: {self.dim} values >= 0")
        self.read = read
        self.drift_max = torch.zeros(self.dim, device=self.device) if drift_max is None else \
            torch.tensor(drift_max, dtype=torch.float32, device=self.device)
        if self.drift_max.shape != (self.dim,) or (self.drift_max < 0).any():
            raise ValueError(f"drift_max: got {drift_max}; accepted: {self.dim} values >= 0")
        drifting = bool((self.drift_max > 0).any())
        if drifting and (clock is None or clock_channel is None):
            raise ValueError("clock: a drifting sensor needs clock and clock_channel")
        self.clock, self.clock_channel = clock, clock_channel
        self.drift = None
        self.latency = torch.zeros(self.dim) if latency is None else torch.tensor(latency, dtype=torch.float32)
        if self.latency.shape != (self.dim,) or not torch.isfinite(self.latency).all() or (self.latency < 0).any():
            raise ValueError(f"latency: got {latency}; accepted: {self.dim} finite values >= 0 (seconds)")
        lo, hi = (None, None) if valid_range is None else valid_range
        self.range_lo = torch.full((self.dim,), -math.inf) if lo is None else torch.tensor(lo, dtype=torch.float32)
        self.range_hi = torch.full((self.dim,), math.inf) if hi is None else torch.tensor(hi, dtype=torch.float32)
        if self.range_lo.shape != (self.dim,) or self.range_hi.shape != (self.dim,) or (self.range_lo >= self.range_hi).any():
            raise ValueError(f"valid_range: got {valid_range}; accepted: (lo, hi) with {self.dim} values each, lo < hi")

    def set_drift(self, rate: torch.Tensor) -> None:
        """Per-world drift rates ``[N, k]`` [units/s], ``|rate| ≤ drift_max``."""
        if rate.ndim != 2 or rate.shape[1] != self.dim or (rate.abs() > self.drift_max * (1 + 1e-6)).any():
            raise ValueError(f"rate: need [N, {self.dim}] with |rate| <= drift_max; got shape {tuple(rate.shape)}")
        self.drift = rate

    def _elapsed(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(x.shape[0], 1, device=x.device) if self.clock is None else self.clock(x)[:, None]

    def _rates(self, n: int) -> torch.Tensor:
        return torch.zeros(n, self.dim, device=self.device) if self.drift is None else self.drift

    def h(self, x: torch.Tensor) -> torch.Tensor:
        return self.read(x)

    def nominal_noise(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``clip(σ n, ±3σ) + λ t(x)`` ``[N, k]``."""
        bound = CLIP_SIGMA * self.sigma
        n = torch.randn(x.shape[0], self.dim, generator=generator, device=x.device, dtype=x.dtype)
        v = torch.maximum(torch.minimum(n * self.sigma, bound), -bound)
        return v + self._rates(x.shape[0]) * self._elapsed(x)

    def block_radius(self, x: torch.Tensor) -> torch.Tensor:
        return CLIP_SIGMA * self.sigma + self._rates(x.shape[0]).abs() * self._elapsed(x)

    def block_radius_bound(self, y: torch.Tensor) -> torch.Tensor:
        """``3σ + λ_max t̂`` with ``t̂`` the clock channel of ``y`` (exact)."""
        r = (CLIP_SIGMA * self.sigma).expand(y.shape[0], self.dim)
        if self.clock_channel is None:
            return r.clone()
        return r + self.drift_max * y[:, self.clock_channel:self.clock_channel + 1].clamp_min(0.0)

    def valid_range(self, device=None):
        return self.range_lo.to(device), self.range_hi.to(device)

    def nominal_latency(self, device=None):
        return self.latency.to(device)

    def repeat_probability(self, y: torch.Tensor) -> torch.Tensor:
        """``[N, k]``: the Gaussian part has density ≤ ``1/(σ√(2π))`` (bound on landing in the
        float32 cell of ``y``, :func:`~bundlewarp.sensors.float_cell`), and the clip puts an atom
        of mass ``Φ(−3)`` on each edge: both readings on the same edge has probability
        ``≤ 2 Φ(−3)²``. 1 for an exact channel (σ = 0)."""
        atom = 0.5 * math.erfc(CLIP_SIGMA / math.sqrt(2.0))
        density = 1.0 / (self.sigma * math.sqrt(2.0 * math.pi))      # inf where σ = 0
        return (density * float_cell(y) + 2.0 * atom * atom).clamp(max=1.0)

    def covariance(self, x: torch.Tensor) -> torch.Tensor:
        """``diag(σ²)`` ``[N, k, k]`` (the clip lowers the true variance by 0.5 %; drift is not noise)."""
        return torch.diag_embed((self.sigma ** 2).expand(x.shape[0], self.dim))


def split_period(dt: float, step: float) -> tuple[int, int]:
    """``(substeps, launches)`` with ``substeps · launches · step = dt``: a control period of
    ``dt`` seconds in integration steps of ``step`` seconds, at most Warp's ``max_unroll``
    unrolled per kernel launch (the most of them, so the fewest launches). ValueError unless ``step`` divides
    ``dt`` into a whole number of steps."""
    total = dt / step if step > 0 else math.nan
    if not (math.isfinite(total) and total >= 1 and abs(total - round(total)) < 1e-9 * total):
        raise ValueError(f"integration_step: got {step!r} s; accepted: > 0 and dividing the {dt:g}-s period "
                         f"into a whole number of steps")
    total = int(round(total))
    substeps = max(k for k in range(1, wp.config.max_unroll + 1) if total % k == 0)
    return substeps, total // substeps


class ProcessScene(Scene):
    """Base of the process scenes. A subclass sets, before calling ``__init__`` here:
    ``STATE_TYPE``/``CONTROL_TYPE`` (Warp vector types of the ODE part and the control), ``RHS``
    (the ``wp.func``), ``ode_dim`` (leading state components the ODE integrates) and passes
    ``substeps``, ``launches`` and ``h`` (integration step, s) so that
    ``substeps · launches · h = spec.dt``. It then sets ``self.params_matrix [N, P]`` (the kernel's
    ``p``) via :meth:`install_params`."""

    STATE_TYPE = None
    CONTROL_TYPE = None
    RHS = None
    ode_dim: int

    def __init__(self, num_worlds: int, device, substeps: int, launches: int, h: float):
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: got {num_worlds!r}; accepted: an int >= 1")
        self.device = parse_device(device)
        if not (isinstance(launches, int) and launches >= 1):
            raise ValueError(f"launches: got {launches!r}; accepted: an int >= 1")
        self.num_worlds = num_worlds
        self.substeps, self.launches, self.h = substeps, launches, float(h)
        wp.init()
        self._wp_device = wp.device_from_torch(self.device)
        self._kernel = _kernel_for(type(self).RHS, type(self).STATE_TYPE, type(self).CONTROL_TYPE, substeps)
        self._op = WarpOp(self._integrate_fn, (self.STATE_TYPE, self.CONTROL_TYPE),
                          (((num_worlds, self.ode_dim), self.STATE_TYPE),))
        self._p = None

    def install_params(self, matrix: torch.Tensor) -> None:
        """Per-world kernel constants ``[N, P]`` (float32, finite)."""
        if matrix.ndim != 2 or matrix.shape[0] != self.num_worlds or not torch.isfinite(matrix).all():
            raise ValueError(f"params: need a finite [{self.num_worlds}, P] matrix; got {tuple(matrix.shape)}")
        self.params_matrix = matrix.to(self.device, torch.float32).contiguous()
        self._p = wp.from_torch(self.params_matrix)

    def _integrate_fn(self, ins, outs, requires_grad):
        x = ins[0]
        for k in range(self.launches):
            out = outs[0] if k == self.launches - 1 else wp.empty(
                self.num_worlds, dtype=self.STATE_TYPE, device=self._wp_device, requires_grad=requires_grad)
            wp.launch(self._kernel, dim=self.num_worlds, inputs=[x, ins[1], self._p, self.h], outputs=[out],
                      device=self._wp_device)
            x = out

    def integrate(self, x_ode: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The ODE part over one control period, ``[N, ode_dim], [N, m] -> [N, ode_dim]``
        (differentiable through the Warp tape)."""
        return warp_call(self._op, x_ode.contiguous(), u.contiguous())[0]

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One control period: ``x [N, state_dim]``, ``u [N, control_dim]`` (clamped to the
        bounds: zero gradient beyond unless ``saturation="smooth"``, see
        :meth:`~bundlewarp.scenes.base.Scene.set_saturation`) -> ``x [N, state_dim]``.
        Differentiable in x and u."""
        self.check_tensor("x", x, self.spec.state_dim)
        self.check_tensor("u", u, self.spec.control_dim)
        return self.integrate(x, self.clamp_control(self.saturate(u)))

    def environment_estimate(self, y: torch.Tensor, radius: torch.Tensor, z_meas: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """No spatial environment: the constraints are fixed bands. ``(zeros [N, 1], zeros [N])``."""
        n = y.shape[0]
        return torch.zeros(n, 1, device=y.device), torch.zeros(n, device=y.device)


_KERNELS: dict = {}


def _kernel_for(rhs, state_type, control_type, substeps):
    """One compiled RK4 kernel per (rhs, substeps), shared by every scene instance."""
    key = (rhs.key, substeps)
    if key not in _KERNELS:
        from ..kernels.process import rk4_kernel

        _KERNELS[key] = rk4_kernel(rhs, state_type, control_type, substeps)
    return _KERNELS[key]


def episode_on(device, x0, goal, obstacles, params: dict, seed: int) -> Episode:
    """An :class:`Episode` with every tensor float32 on ``device``."""
    return Episode(x0=x0.to(device).float(), goal=goal.to(device).float(), obstacles=obstacles.to(device).float(),
                   params={k: v.to(device).float().contiguous() for k, v in params.items()}, seed=int(seed))
