"""Measurement maps, state-dependent fiber radii and composable measurement faults.

A scene's :class:`SensorArray` maps a batch of true states ``x [N, n]`` to clean measurements
``h(x) -> y [N, k]`` and to the fiber radius ``radius(x) -> δ [N, k]``. The measurement vector is
a concatenation of *blocks* (one per physical sensor, e.g. one depth camera); every component of a
block carries that block's radius, and the bound is on the block's Euclidean norm:
``‖v_block‖ ≤ δ_block(x)``. That is the fiber of the measurement bundle,
``π⁻¹(x) = {h(x) + v : ‖v_b‖ ≤ δ_b(x) for every block b}``.

:class:`MeasurementProcess` turns clean measurements into what a controller sees: in-fiber noise
(uniform in each block's ball, the nominal sensor) followed by any chain of faults
(:class:`Gaussian`, :class:`Bias`, :class:`DriftingBias`, :class:`Delay`, :class:`Failure`), each
with per-world state and seeded randomness. Faults may push a measurement outside its fiber: that
is what they are for.

Names: :class:`SensorBlock`, :class:`SensorArray` (subclass it: ``h``, ``block_radius``,
``block_radius_bound``), :class:`MeasurementProcess`, the faults :class:`Gaussian`, :class:`Bias`,
:class:`DriftingBias`, :class:`Delay`, :class:`Failure`, :class:`Dropout` (their lifecycle and the
accepted ``which`` forms: :class:`Fault`), :func:`apply_faults` (faults on your own readings
``[T, N, k]``), :func:`parse_fault` (the CLI's specs), :func:`ball_noise`, :func:`tightest_estimate`.

A sensor array may override :meth:`SensorArray.nominal_noise` (e.g. clipped Gaussian noise plus a
drift, the process scenes) and :meth:`SensorArray.nominal_scale`.

**The fault suite** (the paper's uncertainty table; :func:`parse_fault`, ``--fault`` on the CLI) is
defined relative to each sensor so that a number means the same on every scene. The unit is the
channel's *nominal scale* ``s_k``: the controller-usable radius bound of the first nominal reading,
``nominal_scale(y_0)`` (default ``block_radius_bound(y_0)`` per component: for a clipped Gaussian
sensor ``3σ``). Channels with ``s_k = 0`` (exact channels: a clock, the IMU attitude) are untouched.

- ``gaussian:a``  extra white noise, σ = a·s_k;
- ``bias:a``      constant offset a·s_k;
- ``drift:a``     offset growing linearly from 0 to a·s_k at the end of the horizon
  (rate a·s_k / duration; ``duration`` from the :class:`MeasurementProcess`, else the sensor
  array's ``duration`` attribute);
- ``delay:d``     transport delay of d seconds: the freshest frame taken at least d ago, i.e.
  ``ceil(d/dt)`` whole sampling periods (exact in steps);
- ``failure:t[:mode]`` from t seconds on, every sensed channel fails: ``stuck`` (default) holds
  the last good reading, ``zero`` reads 0, ``max`` saturates at the last good reading + 10·s_k;
- ``failure:random[:mode]`` the same from a time drawn uniformly in ``[0, duration)`` per world
  (from the process's seeded generator);
- ``dropout:p``   intermittent: each sample of each sensed block is lost independently with
  probability p; a lost sample holds the block's last value (what a driver does) with its old
  sample time.

**Sample times.** Every reading carries the time it was sampled, ``MeasurementProcess.stamp
[N, B]`` seconds (per block): ``t − nominal_latency`` for a healthy sensor (a sensor's own
transport delay, e.g. the grid's 100 ms, is part of it), older under :class:`Delay` and for a
held (dropped) sample. A fault monitor compares the age ``t − stamp`` with the nominal latency.

**What a monitor may know of each sensor** (datasheet facts, not the truth):
:meth:`SensorArray.valid_range` (physical range per component, default unbounded),
:meth:`SensorArray.nominal_latency` (per block, default 0) and
:meth:`SensorArray.repeat_probability` (a bound on the chance that a healthy block repeats its last
reading exactly, from the noise density and the float32 resolution).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

__all__ = [
    "SensorBlock",
    "SensorArray",
    "ball_noise",
    "tightest_estimate",
    "Fault",
    "Gaussian",
    "Bias",
    "DriftingBias",
    "Delay",
    "Failure",
    "Dropout",
    "MeasurementProcess",
    "apply_faults",
    "parse_fault",
]


@dataclass(frozen=True)
class SensorBlock:
    """One physical sensor: ``dim`` consecutive components of ``y`` sharing one ball radius."""

    name: str
    dim: int


def _to_implement(obj, what: str) -> str:
    """The message of a base-class method a subclass must override."""
    return f"{type(obj).__name__} must implement {what} (a {type(obj).__mro__[-2].__name__} subclass)"


class SensorArray:
    """Base class of a scene's sensors. Subclasses implement :meth:`h`, :meth:`block_radius` and
    :meth:`block_radius_bound` (the rest have defaults).

    ``blocks`` fixes the layout of ``y``. ``block_radius(x) -> [N, B]`` gives one radius per block
    (in the block's units); :meth:`radius` expands it to ``[N, k]``.
    """

    def __init__(self, blocks: Sequence[SensorBlock]):
        if not blocks:
            raise ValueError("blocks: need at least one SensorBlock")
        self.blocks = tuple(blocks)
        starts, k = [], 0
        for b in self.blocks:
            if b.dim < 1:
                raise ValueError(f"blocks: block {b.name!r} has dim {b.dim}; accepted: dim >= 1")
            starts.append(k)
            k += b.dim
        self.dim = k
        self._slices = tuple(slice(s, s + b.dim) for s, b in zip(starts, self.blocks))
        self._block_of = torch.tensor(
            [i for i, b in enumerate(self.blocks) for _ in range(b.dim)], dtype=torch.long
        )

    # -- to implement -------------------------------------------------------------------------
    def h(self, x: torch.Tensor) -> torch.Tensor:
        """Clean measurement ``h(x) -> [N, k]``."""
        raise NotImplementedError(_to_implement(self, "h(x [N, n]) -> y [N, k], the clean measurement"))

    def block_radius(self, x: torch.Tensor) -> torch.Tensor:
        """True fiber radius per block ``[N, B]`` at the true state (bound on each block's noise
        norm). Drives the simulated noise; controllers never see it."""
        raise NotImplementedError(_to_implement(self, "block_radius(x [N, n]) -> [N, B], the true fiber "
                                                      "radius of each block at the true state"))

    def block_radius_bound(self, y: torch.Tensor) -> torch.Tensor:
        """Radius bound per block ``[N, B]`` computable from the measurement alone, with the
        sensor's datasheet bound (e.g. the largest noise ratio), ``≥ block_radius(x)`` whenever
        ``y`` lies in the fiber of ``x``. This is what a controller may use."""
        raise NotImplementedError(_to_implement(self, "block_radius_bound(y [N, k]) -> [N, B], a radius "
                                                      "bound per block from the measurement alone"))

    #: Seconds of the protocol horizon, the time unit of the relative ``drift`` fault (a scene
    #: sets it; ``None``: the :class:`MeasurementProcess` must be given ``duration``).
    duration: float | None = None

    def nominal_noise(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """The sensor's own noise ``v [N, k]`` at the true state, inside the fiber
        (``‖v_b‖ ≤ δ_b(x)``). Default: uniform in each block's ball (:func:`ball_noise`)."""
        return ball_noise(self, self.block_radius(x), generator)

    def nominal_scale(self, y: torch.Tensor) -> torch.Tensor:
        """Per-component unit ``[N, k]`` of the relative faults, from the first nominal reading:
        the controller-usable radius bound, ``expand(block_radius_bound(y))``."""
        return self.expand(self.block_radius_bound(y))

    # -- datasheet facts a fault monitor may use ---------------------------------------------
    def valid_range(self, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Physical range of each component, ``(lo [k], hi [k])`` in measurement units: a healthy
        sensor never reads outside it (saturation, out-of-range). Default unbounded (±inf)."""
        inf = torch.full((self.dim,), math.inf, device=device)
        return -inf, inf

    def nominal_latency(self, device=None) -> torch.Tensor:
        """``[B]`` seconds between a block's sample time and the control step that receives it,
        for the healthy sensor (default 0: read at the step)."""
        return torch.zeros(len(self.blocks), device=device)

    def noise_floor(self, y: torch.Tensor) -> torch.Tensor:
        """``[N, B]`` lower bound on each block's true fiber radius given the reading (datasheet
        minimum). Default :meth:`block_radius_bound` (sensors whose bound is their radius)."""
        return self.block_radius_bound(y)

    def repeat_probability(self, y: torch.Tensor) -> torch.Tensor:
        """``[N, B]`` bound on the chance that a healthy block's next reading equals ``y`` exactly.

        For the nominal ball noise (uniform in a d-ball of radius δ ≥ :meth:`noise_floor`) every
        component has a density of at most ``p_max = Γ(d/2 + 1) / (√π Γ(d/2 + 1/2) δ)``, so it
        lands in the float32 rounding cell of a value (width ≤ ``eps·|y|``, eps = 2⁻²³) with
        probability ≤ ``p_max · eps·|y|`` whatever the past; the block repeats only if every
        component does, so the smallest component bound holds for the block. 1 (no information)
        for an exact block (δ = 0)."""
        dims = torch.tensor([b.dim for b in self.blocks], dtype=y.dtype, device=y.device)
        p_max = torch.exp(torch.lgamma(dims / 2 + 1) - torch.lgamma(dims / 2 + 0.5)) / math.sqrt(math.pi)
        density = p_max / self.noise_floor(y).clamp_min(0.0)                     # [N, B], inf if exact
        return self.block_min(self.expand(density) * float_cell(y)).clamp(max=1.0)

    # -- derived ------------------------------------------------------------------------------
    def block_min(self, per_component: torch.Tensor) -> torch.Tensor:
        """``[N, k] -> [N, B]``: the smallest value in each block."""
        return torch.stack([per_component[:, s].min(dim=1).values for s in self._slices], dim=1)

    def block_any(self, per_component: torch.Tensor) -> torch.Tensor:
        """``[N, k] bool -> [N, B]``: some component of the block is True."""
        return torch.stack([per_component[:, s].any(dim=1) for s in self._slices], dim=1)

    def block_slice(self, name: str) -> slice:
        """Slice of ``y`` holding the block called ``name``."""
        for b, s in zip(self.blocks, self._slices):
            if b.name == name:
                return s
        raise KeyError(f"name: no sensor block {name!r}; accepted: {[b.name for b in self.blocks]}")

    def expand(self, per_block: torch.Tensor) -> torch.Tensor:
        """``[N, B] -> [N, k]``: every component gets its block's value."""
        return per_block[:, self._block_of.to(per_block.device)]

    def radius(self, x: torch.Tensor) -> torch.Tensor:
        """Fiber radius per component ``δ(x) -> [N, k]`` (the block's ball radius)."""
        return self.expand(self.block_radius(x))

    def covariance(self, x: torch.Tensor) -> torch.Tensor:
        """Diagonal covariance ``[N, k, k]`` of the nominal noise (uniform in each block's ball).

        A point uniform in a d-ball of radius δ has per-component variance δ²/(d + 2).
        """
        dims = torch.tensor([b.dim for b in self.blocks], dtype=x.dtype, device=x.device)
        var = self.block_radius(x) ** 2 / (dims + 2.0)
        return torch.diag_embed(self.expand(var))


def tightest_estimate(estimates: torch.Tensor, radii: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per world and object, the estimate with the smallest certified radius among S sensors.

    ``estimates [N, K, S, w]`` (each object k as read by each sensor s), ``radii [N, K, S]`` (each
    a bound on that estimate's error). Returns ``(env [N, K·w], env_radius [N, K])``."""
    n, k, _, w = estimates.shape
    env_radius, best = radii.min(dim=2)
    env = estimates.gather(2, best[..., None, None].expand(n, k, 1, w))[:, :, 0]
    return env.reshape(n, k * w), env_radius


def ball_noise(sensors: SensorArray, radius_blocks: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Noise uniform in each block's ball: ``[N, B]`` radii -> ``[N, k]`` noise, ``‖v_b‖ ≤ δ_b``."""
    n = radius_blocks.shape[0]
    dev, dt = radius_blocks.device, radius_blocks.dtype
    out = []
    for i, b in enumerate(sensors.blocks):
        g = torch.randn(n, b.dim, generator=generator, device=dev, dtype=dt)
        g = g / g.norm(dim=1, keepdim=True).clamp_min(1e-12)
        rho = torch.rand(n, 1, generator=generator, device=dev, dtype=dt) ** (1.0 / b.dim)
        out.append(g * rho * radius_blocks[:, i : i + 1])
    return torch.cat(out, dim=1)


def float_cell(y: torch.Tensor) -> torch.Tensor:
    """Upper bound on the width of the float32 rounding cell around each value of ``y`` (the
    spacing of float32 numbers at ``|y|``: at most ``2⁻²³ |y|``, at least the smallest normal)."""
    f = torch.finfo(torch.float32)
    return (y.abs() * f.eps).clamp_min(f.tiny)


# ------------------------------------------------------------------------------------------------
# Faults. Each fault keeps per-world state; ``reset`` sizes it, ``apply`` transforms one step.
# ------------------------------------------------------------------------------------------------


class Fault:
    """A measurement fault: ``apply(y [N, k], t) -> y [N, k]`` at step time ``t`` seconds, with
    per-world state.

    Lifecycle (a :class:`MeasurementProcess` runs it; :func:`apply_faults` runs it on a tensor of
    readings; by hand, in this order):

    1. ``set_layout(block_of, num_blocks, names)`` (optional): the sensor blocks, needed for
       ``which`` given as block names and by :class:`Dropout` (default: one block per channel);
    2. ``reset(num_worlds, dim, dt, device, generator)``: sizes the per-world state (every episode);
    3. ``calibrate(scale [N, k], duration)``: required before the first ``apply`` for a relative
       fault and for ``Failure(when="random")``, a no-op otherwise;
    4. ``apply(y, t)`` once per step, in time order.

    Calling ``apply`` out of order raises a RuntimeError naming the missing step.

    ``relative=True`` (the CLI suite): amplitudes are in units of each channel's nominal scale,
    fixed by :meth:`calibrate` on the first measurement (see the module docstring).

    ``which`` (the faults that take it): ``None`` (every channel), channel indices (ints), a
    boolean mask of length k, or block names (strings, resolved with the layout).
    """

    relative: bool = False
    block_of: torch.Tensor | None = None  # [k] each channel's block (set_layout)
    num_blocks: int = 0
    block_names: tuple[str, ...] = ()
    _stage: int = 0  # 0: new, 1: reset, 2: calibrated

    def set_layout(self, block_of: torch.Tensor, num_blocks: int, names: Sequence[str] = ()) -> None:
        """The sensor array's layout (``block_of [k]``: each component's block; ``names``: the
        blocks' names, optional), before :meth:`reset`. Faults acting per block use it."""
        self.block_of, self.num_blocks, self.block_names = block_of, int(num_blocks), tuple(names)

    def reset(self, num_worlds: int, dim: int, dt: float, device, generator: torch.Generator) -> None:
        """Size the per-world state: N worlds of ``dim`` channels, steps of ``dt`` s."""
        if self.block_of is None or self.block_of.numel() != dim:
            self.set_layout(torch.arange(dim, device=device), dim)
        self.num_worlds, self.dim, self.dt, self.device, self.generator = num_worlds, dim, dt, device, generator
        self._stage = 1

    def calibrate(self, scale: torch.Tensor, duration: float | None) -> None:
        """Called once per episode before the first :meth:`apply` with the nominal scale
        ``[N, k]`` and the horizon ``duration`` (s, or ``None``). Absolute faults ignore it."""
        self._require(1, "calibrate")
        if tuple(scale.shape) != (self.num_worlds, self.dim):
            raise ValueError(f"scale: shape {tuple(scale.shape)}; accepted: [{self.num_worlds}, {self.dim}] "
                             "(num_worlds, channels)")
        self._stage = 2

    @property
    def needs_calibration(self) -> bool:
        """Whether :meth:`calibrate` must run before :meth:`apply`."""
        return self.relative

    def _require(self, stage: int, method: str) -> None:
        if self._stage < 1:
            raise RuntimeError(f"{type(self).__name__}.{method}: call reset(num_worlds, dim, dt, device, generator) "
                               "first (lifecycle: set_layout -> reset -> calibrate -> apply; see Fault)")
        if stage > 1 and self._stage < 2 and self.needs_calibration:
            raise RuntimeError(f"{type(self).__name__}.{method}: call calibrate(scale [N, k], duration) after reset "
                               "and before the first apply (this fault is relative or has a random time)")

    def channels(self) -> torch.Tensor:
        """Boolean mask ``[k]`` of the channels ``self.which`` selects, on the fault's device."""
        return _channels(self.which, self.dim, self.block_of, self.block_names).to(self.device)

    def apply(self, y: torch.Tensor, t: float) -> torch.Tensor:
        """``y [N, k]`` at step time ``t`` s -> the faulted ``y [N, k]``."""
        raise NotImplementedError(_to_implement(self, "apply(y [N, k], t seconds) -> y [N, k]"))

    def apply_stamped(self, y: torch.Tensor, stamp: torch.Tensor, t: float) -> tuple[torch.Tensor, torch.Tensor]:
        """``(y [N, k], stamp [N, B]) -> (y, stamp)``: the reading and its sample times (s). A
        fault that does not age readings keeps the stamps (default)."""
        return self.apply(y, t), stamp


def _channels(which, dim: int, block_of: torch.Tensor, names: Sequence[str]) -> torch.Tensor:
    """Boolean mask ``[k]`` of the channels ``which`` selects (``Fault``'s accepted forms)."""
    accepted = (f"accepted: None, channel indices in 0..{dim - 1}, a bool mask of length {dim}, "
                f"or block names {list(names) if names else '(none: no named layout)'}")
    if which is None:
        return torch.ones(dim, dtype=torch.bool)
    which = [which] if isinstance(which, str) else which
    if isinstance(which, (list, tuple)) and which and all(isinstance(w, str) for w in which):
        unknown = [w for w in which if w not in names]
        if unknown:
            raise ValueError(f"which: unknown block names {unknown}; {accepted}")
        return torch.isin(block_of.cpu(), torch.tensor([list(names).index(w) for w in which]))
    try:
        w = torch.as_tensor(which)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"which: got {which!r}; {accepted}") from None
    if w.dtype == torch.bool:
        if w.shape != (dim,):
            raise ValueError(f"which: bool mask of shape {tuple(w.shape)}; {accepted}")
        return w.clone()
    if w.numel() == 0:
        return torch.zeros(dim, dtype=torch.bool)
    if w.is_floating_point() or w.is_complex():
        raise ValueError(f"which: got {which!r}; {accepted}")
    idx = w.reshape(-1).long()
    if idx.numel() and (idx.min() < 0 or idx.max() >= dim):
        raise ValueError(f"which: channel indices {idx.tolist()} out of range; {accepted}")
    mask = torch.zeros(dim, dtype=torch.bool)
    mask[idx] = True
    return mask


class _ChannelFault(Fault):
    """A fault of one per-channel amplitude ``value`` (scalar or ``[k]``; with ``relative=True`` in
    nominal scales) on the channels ``which``: :attr:`gain` ``[k]`` (or ``[N, k]`` once a relative
    fault is calibrated) is ``value`` on those channels and 0 elsewhere."""

    name = "value"

    def __init__(self, value, which, relative: bool):
        self.value = torch.as_tensor(value, dtype=torch.float32)
        if not torch.isfinite(self.value).all():
            raise ValueError(f"{self.name}: got {value}; accepted: finite values")
        self.which, self.relative = which, bool(relative)

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        if self.value.ndim > 1 or self.value.numel() not in (1, dim):
            raise ValueError(f"{self.name}: shape {tuple(self.value.shape)}; accepted: a scalar or [{dim}] "
                             "(one per channel)")
        self.mask = self.channels()
        self.gain = self.value.to(device) * self.mask

    def calibrate(self, scale, duration):
        super().calibrate(scale, duration)
        if self.relative:
            self.gain = self.value.to(scale.device) * scale * self.mask


class Gaussian(_ChannelFault):
    """Additive white Gaussian noise with standard deviation ``sigma`` (measurement units, scalar
    or ``[k]``; with ``relative=True`` in nominal scales), on the channels ``which`` (default all;
    the forms :class:`Fault` lists)."""

    name = "sigma"

    def __init__(self, sigma, which=None, relative: bool = False):
        super().__init__(sigma, which, relative)
        if (self.value < 0).any():
            raise ValueError(f"sigma: got {sigma}; accepted: finite values >= 0")

    def apply(self, y, t):
        self._require(2, "apply")
        noise = torch.randn(y.shape, generator=self.generator, device=y.device, dtype=y.dtype)
        return y + noise * self.gain.to(y.dtype)


class Bias(_ChannelFault):
    """Constant offset ``bias`` (scalar or ``[k]``; with ``relative=True`` in nominal scales) on
    the channels ``which`` (default all; the forms :class:`Fault` lists: ``which=[True, False,
    False]`` biases channel 0 only)."""

    name = "bias"

    def __init__(self, bias, which=None, relative: bool = False):
        super().__init__(bias, which, relative)

    @property
    def offset(self) -> torch.Tensor:
        """The offset ``[k]`` or ``[N, k]`` added to y (measurement units)."""
        return self.gain

    def apply(self, y, t):
        self._require(2, "apply")
        return y + self.gain.to(y.dtype)


class DriftingBias(_ChannelFault):
    """Offset growing linearly in time, ``d(t) = rate · (t − start)`` (units per second) from
    ``start`` s, on the channels ``which`` (default all; the forms :class:`Fault` lists).

    ``relative=True``: ``rate`` is the offset reached at the end of the horizon, in nominal
    scales, so the rate is ``rate · s_k / duration`` (``duration`` in seconds, from
    :meth:`calibrate`)."""

    name = "rate"

    def __init__(self, rate, which=None, start: float = 0.0, relative: bool = False):
        super().__init__(rate, which, relative)
        if not (start >= 0.0):
            raise ValueError(f"start: got {start}; accepted: >= 0 seconds")
        self.start = float(start)

    def calibrate(self, scale, duration):
        if self.relative and (duration is None or not (duration > 0.0 and math.isfinite(duration))):
            raise ValueError(f"duration: got {duration!r}; accepted: the horizon in seconds (> 0), given to "
                             "MeasurementProcess(duration=...) or set as the sensor array's `duration`")
        super().calibrate(scale, duration)
        if self.relative:
            self.gain = self.gain / float(duration)

    def apply(self, y, t):
        self._require(2, "apply")
        return y + self.gain.to(y.dtype) * max(t - self.start, 0.0)


class Delay(Fault):
    """Pure transport delay of ``seconds``: at step time ``t`` the controller gets the freshest
    frame taken at least ``seconds`` ago, ``y(t − d·dt)`` with ``d = ceil(seconds / dt)`` whole
    steps (a multiple of dt within 1e-6 relative counts as exact: 0.05 s at dt 0.01 s is 5 steps,
    at dt 0.02 s it is 3). Until ``d`` steps have passed the first frame is repeated."""

    def __init__(self, seconds: float):
        if not (seconds >= 0.0 and math.isfinite(seconds)):
            raise ValueError(f"seconds: got {seconds}; accepted: finite, >= 0")
        self.seconds = float(seconds)

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.steps = int(math.ceil(self.seconds / dt - 1e-6))
        self.buffer = None  # [steps + 1, N, k] ring, filled on the first apply
        self.stamps = None  # [steps + 1, N, B] the frames' sample times
        self.head = 0

    def apply_stamped(self, y, stamp, t):
        """The delayed frame with its own (older) sample times."""
        self._require(2, "apply_stamped")
        if self.steps == 0:
            return y, stamp
        if self.stamps is None:
            self.stamps = stamp.unsqueeze(0).repeat(self.steps + 1, 1, 1)
        self.stamps[self.head] = stamp
        old = self.stamps[(self.head + 1) % (self.steps + 1)].clone()
        return self.apply(y, t), old

    def apply(self, y, t):
        self._require(2, "apply")
        if self.steps == 0:
            return y
        if self.buffer is None:
            self.buffer = y.detach().unsqueeze(0).repeat(self.steps + 1, 1, 1)
        self.buffer[self.head] = y.detach()
        out = self.buffer[(self.head + 1) % (self.steps + 1)].clone()
        self.head = (self.head + 1) % (self.steps + 1)
        return out


class Failure(Fault):
    """Sensor failure: from time ``when`` (seconds; scalar or per-world ``[N]``; ``"random"``:
    uniform in ``[0, duration)`` per world, drawn from the process's generator at calibration)
    the channels ``which`` fail. ``mode``: ``"stuck"`` holds the last good value, ``"zero"`` reads 0,
    ``"max"`` reads ``value`` (a saturated sensor).

    ``which``: the forms :class:`Fault` lists (default all). ``relative=True`` (the CLI suite):
    the sensed channels fail (nominal scale > 0; exact channels keep working; ``which`` must then
    be ``None``), and ``"max"`` reads the last good value plus ``value`` nominal scales."""

    MODES = ("stuck", "zero", "max")

    def __init__(self, which=None, when=0.0, mode: str = "stuck", value: float = 0.0, relative: bool = False):
        if mode not in self.MODES:
            raise ValueError(f"mode: got {mode!r}; accepted: {self.MODES}")
        self.random_time = isinstance(when, str)
        if self.random_time and when != "random":
            raise ValueError(f"when: got {when!r}; accepted: seconds >= 0 or 'random'")
        w = torch.as_tensor(0.0 if self.random_time else when, dtype=torch.float32)
        if not torch.isfinite(w).all() or (w < 0).any():
            raise ValueError(f"when: got {when}; accepted: finite seconds >= 0")
        if not math.isfinite(value):
            raise ValueError(f"value: got {value}; accepted: finite")
        if relative and which is not None:
            raise ValueError(f"which: got {which!r} with relative=True; accepted: None (a relative failure "
                             "takes every sensed channel)")
        self.which, self.when, self.mode, self.value, self.relative = which, w, mode, float(value), bool(relative)

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.mask = self.channels()
        when = self.when.to(device)
        if when.ndim == 1 and when.numel() != num_worlds:
            raise ValueError(f"when: per-world length {when.numel()}; accepted: {num_worlds} (num_worlds)")
        self.when_w = when.expand(num_worlds).clone()
        self.held = None
        self.saturation = None

    @property
    def needs_calibration(self) -> bool:
        return self.relative or self.random_time

    def calibrate(self, scale, duration):
        super().calibrate(scale, duration)
        if self.random_time:
            if duration is None or not (duration > 0.0 and math.isfinite(duration)):
                raise ValueError(f"duration: got {duration!r}; accepted: the horizon in seconds (> 0) for when='random'")
            u = torch.rand(self.num_worlds, generator=self.generator, device=self.device)
            self.when_w = u * float(duration)
        if self.relative:
            self.mask = scale > 0  # [N, k]: sensed channels
            self.saturation = self.value * scale

    def apply(self, y, t):
        self._require(2, "apply")
        failed = (t >= self.when_w).unsqueeze(1) & self.mask  # [N, k]
        if self.held is None:
            self.held = y.detach().clone()
        if self.mode == "stuck":
            fill = self.held
        elif self.mode == "zero":
            fill = torch.zeros_like(y)
        elif self.saturation is not None:
            fill = self.held + self.saturation.to(y.dtype)
        else:
            fill = torch.full_like(y, self.value)
        out = torch.where(failed, fill, y)
        self.held = torch.where(failed, self.held, y.detach())
        return out


class Dropout(Fault):
    """Intermittent loss: each sample of each sensed block (nominal scale > 0 somewhere in it) is
    lost independently with probability ``p`` per world; a lost sample holds the block's last
    delivered value and sample time (what a driver does). The first sample is always delivered."""

    def __init__(self, p: float):
        if not (0.0 <= p <= 1.0):
            raise ValueError(f"p: got {p}; accepted: 0 <= p <= 1")
        self.p = float(p)

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.held = self.held_stamp = None
        self.sensed = None

    def calibrate(self, scale, duration):
        super().calibrate(scale, duration)
        counts = torch.zeros(scale.shape[0], self.num_blocks, device=scale.device)
        self.sensed = counts.index_add_(1, self.block_of.to(scale.device), (scale > 0).float()) > 0  # [N, B]

    def apply(self, y, t):
        return self.apply_stamped(y, torch.zeros(y.shape[0], self.num_blocks, device=y.device), t)[0]

    def apply_stamped(self, y, stamp, t):
        self._require(2, "apply_stamped")
        if self.held is None:
            self.held, self.held_stamp = y.detach().clone(), stamp.clone()
            return y, stamp
        lost = torch.rand(stamp.shape, generator=self.generator, device=y.device) < self.p
        if self.sensed is not None:
            lost &= self.sensed
        y = torch.where(lost[:, self.block_of.to(y.device)], self.held, y)
        stamp = torch.where(lost, self.held_stamp, stamp)
        self.held, self.held_stamp = y.detach().clone(), stamp.clone()
        return y, stamp


def parse_fault(text: str) -> Fault:
    """Parse a CLI fault spec into a *relative* :class:`Fault` (units in the module docstring):
    ``gaussian:A``, ``bias:A``, ``drift:A`` (nominal scales), ``delay:SECONDS``,
    ``failure:SECONDS|random[:stuck|zero|max]``, ``dropout:P``."""
    name, _, rest = text.partition(":")
    value, _, mode = rest.partition(":")
    kinds = {"gaussian": Gaussian, "bias": Bias, "drift": DriftingBias, "delay": Delay, "dropout": Dropout}
    accepted = sorted([*kinds, "failure"])
    if name == "failure" and value == "random":
        if mode not in ("", *Failure.MODES):
            raise ValueError(f"fault: {text!r}: mode {mode!r}; accepted: {Failure.MODES}")
        return Failure(when="random", mode=mode or "stuck", value=10.0, relative=True)
    if name not in kinds and name != "failure":
        raise ValueError(f"fault: unknown kind {name!r}; accepted: {accepted}")
    try:
        v = float(value)
    except ValueError:
        raise ValueError(f"fault: {text!r} needs a number after ':'; e.g. gaussian:0.1") from None
    if not math.isfinite(v):
        raise ValueError(f"fault: {text!r} needs a finite number")
    if mode and name != "failure":
        raise ValueError(f"fault: {text!r}: only failure takes a mode (failure:SECONDS:stuck|zero|max)")
    if name == "failure":
        if mode not in ("", *Failure.MODES):
            raise ValueError(f"fault: {text!r}: mode {mode!r}; accepted: {Failure.MODES}")
        return Failure(when=v, mode=mode or "stuck", value=10.0, relative=True)
    if name == "delay":
        return Delay(v)
    if name == "dropout":
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"fault: {text!r}: dropout probability {v}; accepted: 0 <= p <= 1")
        return Dropout(v)
    return kinds[name](v, relative=True)


class MeasurementProcess:
    """What the controller sees, step by step: ``y = faults(h(x) + v)``, ``v`` uniform in the fiber.

    Args:
        sensors: the scene's :class:`SensorArray`.
        faults: applied in order after the nominal in-fiber noise.
        num_worlds: N. dt: seconds per :meth:`measure` call. seed: seeds all randomness.
        nominal_noise: draw the sensor's own noise (``SensorArray.nominal_noise``; ``False``:
            clean ``h(x)`` before faults).
        duration: horizon in seconds, the time unit of relative drift (default the sensor
            array's ``duration``).

    Relative faults are calibrated on the first :meth:`measure` after a reset with
    ``sensors.nominal_scale`` of that step's nominal reading. After each :meth:`measure`,
    ``stamp [N, B]`` holds each block's sample time (s; see the module docstring).
    """

    def __init__(self, sensors: SensorArray, num_worlds: int, dt: float, seed: int, device="cpu",
                 faults: Sequence[Fault] = (), nominal_noise: bool = True, duration: float | None = None):
        if num_worlds < 1:
            raise ValueError(f"num_worlds: got {num_worlds}; accepted: >= 1")
        if not (dt > 0.0):
            raise ValueError(f"dt: got {dt}; accepted: > 0 seconds")
        if duration is not None and not (duration > 0.0 and math.isfinite(duration)):
            raise ValueError(f"duration: got {duration}; accepted: None or finite seconds > 0")
        self.sensors, self.num_worlds, self.dt, self.device = sensors, num_worlds, float(dt), torch.device(device)
        self.faults, self.nominal_noise, self.seed = list(faults), nominal_noise, int(seed)
        self.duration = duration if duration is not None else getattr(sensors, "duration", None)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart time and every fault's per-world state."""
        if seed is not None:
            self.seed = int(seed)
        self.generator = torch.Generator(device=self.device).manual_seed(self.seed)
        self.step_count = 0
        self.calibrated = False
        names = [b.name for b in self.sensors.blocks]
        for f in self.faults:
            f.set_layout(self.sensors._block_of.to(self.device), len(names), names)
            f.reset(self.num_worlds, self.sensors.dim, self.dt, self.device, self.generator)
        self.latency = self.sensors.nominal_latency(self.device).float()
        self.stamp = None

    @property
    def time(self) -> float:
        return self.step_count * self.dt

    def measure(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: ``(y [N, k], δ̂ [N, k])``, δ̂ the radius bound computed from y alone
        (:meth:`SensorArray.block_radius_bound`). Controllers read these two, never x."""
        with torch.no_grad():
            y = self.sensors.h(x)
            if self.nominal_noise:
                y = y + self.sensors.nominal_noise(x, self.generator)
            if not self.calibrated:
                scale = self.sensors.nominal_scale(y)
                for f in self.faults:
                    f.calibrate(scale, self.duration)
                self.calibrated = True
            t = self.time
            stamp = (t - self.latency).expand(self.num_worlds, -1).clone()
            for f in self.faults:
                y, stamp = f.apply_stamped(y, stamp, t)
            self.stamp = stamp
            self.step_count += 1
            return y, self.sensors.expand(self.sensors.block_radius_bound(y))


class _Readings(SensorArray):
    """Readings given as they are (``h(y) = y``), for :func:`apply_faults`: ``scale [N, k]`` is the
    nominal scale of the relative faults; no radius is known (0)."""

    def __init__(self, blocks: Sequence[SensorBlock], scale: torch.Tensor | None):
        super().__init__(blocks)
        self.scale = scale

    def h(self, x):
        return x

    def block_radius(self, x):
        return torch.zeros(x.shape[0], len(self.blocks), dtype=x.dtype, device=x.device)

    block_radius_bound = block_radius

    def nominal_scale(self, y):
        return torch.zeros_like(y) if self.scale is None else self.scale.to(y).expand_as(y)


def apply_faults(y: torch.Tensor, faults: Sequence[Fault], dt: float, seed: int = 0,
                 blocks: Sequence[SensorBlock] | None = None, scale=None,
                 duration: float | None = None) -> torch.Tensor:
    """Run ``faults`` (in order) over your own readings ``y [T, N, k]`` sampled every ``dt`` s;
    returns the faulted readings ``[T, N, k]``, deterministic under ``seed``.

    ``blocks``: the layout of the k channels (:class:`SensorBlock` s; default one block per
    channel, named ``"0"``, ``"1"``, …), so that ``which`` may name blocks. ``scale``: the unit of
    relative faults (``relative=True``), a scalar, ``[k]`` or ``[N, k]``, required when one is
    given. ``duration``: the horizon of relative drift and random failure times (default
    ``T·dt``). This is the fault lifecycle of :class:`Fault` run by a :class:`MeasurementProcess`
    with no nominal noise."""
    if not (torch.is_tensor(y) and y.is_floating_point() and y.ndim == 3 and y.shape[0] >= 1 and y.shape[1] >= 1):
        raise ValueError(f"y: got {tuple(getattr(y, 'shape', ()))}; accepted: a float tensor [T, N, k] "
                         "(time, worlds, channels)")
    T, n, k = y.shape
    blocks = [SensorBlock(str(i), 1) for i in range(k)] if blocks is None else list(blocks)
    if sum(b.dim for b in blocks) != k:
        raise ValueError(f"blocks: dims add up to {sum(b.dim for b in blocks)}; accepted: {k} (y's channels)")
    if scale is None and any(f.relative for f in faults):
        raise ValueError("scale: a relative fault needs each channel's unit; accepted: a scalar, [k] or [N, k]")
    if scale is not None:
        scale = torch.as_tensor(scale, dtype=y.dtype, device=y.device)
        if scale.shape not in ((), (k,), (n, k)):
            raise ValueError(f"scale: shape {tuple(scale.shape)}; accepted: (), ({k},) or ({n}, {k})")
    process = MeasurementProcess(_Readings(blocks, scale), n, dt, seed, device=y.device, faults=faults,
                                 nominal_noise=False, duration=T * float(dt) if duration is None else duration)
    return torch.stack([process.measure(y[t])[0] for t in range(T)])
