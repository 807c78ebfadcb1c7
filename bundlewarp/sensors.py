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
    "Fault",
    "Gaussian",
    "Bias",
    "DriftingBias",
    "Delay",
    "Failure",
    "MeasurementProcess",
    "parse_fault",
]


@dataclass(frozen=True)
class SensorBlock:
    """One physical sensor: ``dim`` consecutive components of ``y`` sharing one ball radius."""

    name: str
    dim: int


class SensorArray:
    """Base class of a scene's sensors. Subclasses implement :meth:`h` and :meth:`block_radius`.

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
        raise NotImplementedError

    def block_radius(self, x: torch.Tensor) -> torch.Tensor:
        """True fiber radius per block ``[N, B]`` at the true state (bound on each block's noise
        norm). Drives the simulated noise; controllers never see it."""
        raise NotImplementedError

    def block_radius_bound(self, y: torch.Tensor) -> torch.Tensor:
        """Radius bound per block ``[N, B]`` computable from the measurement alone, with the
        sensor's datasheet bound (e.g. the largest noise ratio), ``≥ block_radius(x)`` whenever
        ``y`` lies in the fiber of ``x``. This is what a controller may use."""
        raise NotImplementedError

    # -- derived ------------------------------------------------------------------------------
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


# ------------------------------------------------------------------------------------------------
# Faults. Each fault keeps per-world state; ``reset`` sizes it, ``apply`` transforms one step.
# ------------------------------------------------------------------------------------------------


class Fault:
    """A measurement fault: ``apply(y, t) -> y`` at step time ``t`` seconds, per-world state."""

    def reset(self, num_worlds: int, dim: int, dt: float, device, generator: torch.Generator) -> None:
        self.num_worlds, self.dim, self.dt, self.device, self.generator = num_worlds, dim, dt, device, generator

    def apply(self, y: torch.Tensor, t: float) -> torch.Tensor:
        raise NotImplementedError


def _channels(which, dim: int, param: str) -> torch.Tensor:
    """Boolean mask ``[k]`` of the channels a fault touches (``None`` = all)."""
    mask = torch.zeros(dim, dtype=torch.bool)
    if which is None:
        mask[:] = True
        return mask
    idx = torch.as_tensor(which, dtype=torch.long).reshape(-1)
    if idx.numel() and (idx.min() < 0 or idx.max() >= dim):
        raise ValueError(f"{param}: channel indices {idx.tolist()} out of range; accepted: 0..{dim - 1}")
    mask[idx] = True
    return mask


class Gaussian(Fault):
    """Additive white Gaussian noise with standard deviation ``sigma`` (measurement units, scalar
    or ``[k]``), on the channels ``which`` (default all)."""

    def __init__(self, sigma, which=None):
        self.sigma = torch.as_tensor(sigma, dtype=torch.float32)
        if not torch.isfinite(self.sigma).all() or (self.sigma < 0).any():
            raise ValueError(f"sigma: got {sigma}; accepted: finite values >= 0")
        self.which = which

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.mask = _channels(self.which, dim, "which").to(device)

    def apply(self, y, t):
        noise = torch.randn(y.shape, generator=self.generator, device=y.device, dtype=y.dtype)
        return y + noise * self.sigma.to(y.device, y.dtype) * self.mask


class Bias(Fault):
    """Constant offset ``bias`` (scalar or ``[k]``) on the channels ``which`` (default all)."""

    def __init__(self, bias, which=None):
        self.bias = torch.as_tensor(bias, dtype=torch.float32)
        if not torch.isfinite(self.bias).all():
            raise ValueError(f"bias: got {bias}; accepted: finite values")
        self.which = which

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.mask = _channels(self.which, dim, "which").to(device)

    def apply(self, y, t):
        return y + self.bias.to(y.device, y.dtype) * self.mask


class DriftingBias(Fault):
    """Offset growing linearly in time, ``d(t) = rate · t`` (units per second), from ``start`` s."""

    def __init__(self, rate, which=None, start: float = 0.0):
        self.rate = torch.as_tensor(rate, dtype=torch.float32)
        if not torch.isfinite(self.rate).all():
            raise ValueError(f"rate: got {rate}; accepted: finite values")
        if not (start >= 0.0):
            raise ValueError(f"start: got {start}; accepted: >= 0 seconds")
        self.which, self.start = which, float(start)

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.mask = _channels(self.which, dim, "which").to(device)

    def apply(self, y, t):
        return y + self.rate.to(y.device, y.dtype) * max(t - self.start, 0.0) * self.mask


class Delay(Fault):
    """Pure transport delay of ``seconds``, rounded to whole steps: ``y(t) -> y(t − d·dt)``.

    Until ``d`` steps have passed the first measurement is repeated (the sensor's first frame).
    """

    def __init__(self, seconds: float):
        if not (seconds >= 0.0 and math.isfinite(seconds)):
            raise ValueError(f"seconds: got {seconds}; accepted: finite, >= 0")
        self.seconds = float(seconds)

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.steps = int(round(self.seconds / dt))
        self.buffer = None  # [steps + 1, N, k] ring, filled on the first apply
        self.head = 0

    def apply(self, y, t):
        if self.steps == 0:
            return y
        if self.buffer is None:
            self.buffer = y.detach().unsqueeze(0).repeat(self.steps + 1, 1, 1)
        self.buffer[self.head] = y.detach()
        out = self.buffer[(self.head + 1) % (self.steps + 1)].clone()
        self.head = (self.head + 1) % (self.steps + 1)
        return out


class Failure(Fault):
    """Sensor failure: from time ``when`` (seconds; scalar or per-world ``[N]``) the channels
    ``which`` fail. ``mode``: ``"stuck"`` holds the last good value, ``"zero"`` reads 0,
    ``"max"`` reads ``value`` (a saturated sensor)."""

    MODES = ("stuck", "zero", "max")

    def __init__(self, which=None, when=0.0, mode: str = "stuck", value: float = 0.0):
        if mode not in self.MODES:
            raise ValueError(f"mode: got {mode!r}; accepted: {self.MODES}")
        w = torch.as_tensor(when, dtype=torch.float32)
        if not torch.isfinite(w).all() or (w < 0).any():
            raise ValueError(f"when: got {when}; accepted: finite seconds >= 0")
        self.which, self.when, self.mode, self.value = which, w, mode, float(value)

    def reset(self, num_worlds, dim, dt, device, generator):
        super().reset(num_worlds, dim, dt, device, generator)
        self.mask = _channels(self.which, dim, "which").to(device)
        when = self.when.to(device)
        if when.ndim == 1 and when.numel() != num_worlds:
            raise ValueError(f"when: per-world length {when.numel()}; accepted: {num_worlds} (num_worlds)")
        self.when_w = when.expand(num_worlds).clone()
        self.held = None

    def apply(self, y, t):
        failed = (t >= self.when_w).unsqueeze(1) & self.mask  # [N, k]
        if self.held is None:
            self.held = y.detach().clone()
        if self.mode == "stuck":
            fill = self.held
        elif self.mode == "zero":
            fill = torch.zeros_like(y)
        else:
            fill = torch.full_like(y, self.value)
        out = torch.where(failed, fill, y)
        self.held = torch.where(failed, self.held, y.detach())
        return out


def parse_fault(text: str) -> Fault:
    """Parse a CLI fault spec ``name:value`` (``gaussian:0.1``, ``bias:0.2``, ``drift:0.01``,
    ``delay:0.05``, ``failure:2.0``) into a :class:`Fault` acting on every channel."""
    name, _, value = text.partition(":")
    kinds = {"gaussian": Gaussian, "bias": Bias, "drift": DriftingBias, "delay": Delay}
    try:
        v = float(value)
    except ValueError:
        raise ValueError(f"fault: {text!r} needs a number after ':'; e.g. gaussian:0.1") from None
    if name in kinds:
        return kinds[name](v)
    if name == "failure":
        return Failure(when=v, mode="stuck")
    raise ValueError(f"fault: unknown kind {name!r}; accepted: {sorted([*kinds, 'failure'])}")


class MeasurementProcess:
    """What the controller sees, step by step: ``y = faults(h(x) + v)``, ``v`` uniform in the fiber.

    Args:
        sensors: the scene's :class:`SensorArray`.
        faults: applied in order after the nominal in-fiber noise.
        num_worlds: N. dt: seconds per :meth:`measure` call. seed: seeds all randomness.
        nominal_noise: draw the in-fiber noise (``False``: clean ``h(x)`` before faults).
    """

    def __init__(self, sensors: SensorArray, num_worlds: int, dt: float, seed: int, device="cpu",
                 faults: Sequence[Fault] = (), nominal_noise: bool = True):
        if num_worlds < 1:
            raise ValueError(f"num_worlds: got {num_worlds}; accepted: >= 1")
        if not (dt > 0.0):
            raise ValueError(f"dt: got {dt}; accepted: > 0 seconds")
        self.sensors, self.num_worlds, self.dt, self.device = sensors, num_worlds, float(dt), torch.device(device)
        self.faults, self.nominal_noise, self.seed = list(faults), nominal_noise, int(seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart time and every fault's per-world state."""
        if seed is not None:
            self.seed = int(seed)
        self.generator = torch.Generator(device=self.device).manual_seed(self.seed)
        self.step_count = 0
        for f in self.faults:
            f.reset(self.num_worlds, self.sensors.dim, self.dt, self.device, self.generator)

    @property
    def time(self) -> float:
        return self.step_count * self.dt

    def measure(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: ``(y [N, k], δ̂ [N, k])``, δ̂ the radius bound computed from y alone
        (:meth:`SensorArray.block_radius_bound`). Controllers read these two, never x."""
        with torch.no_grad():
            y = self.sensors.h(x)
            rb = self.sensors.block_radius(x)
            if self.nominal_noise:
                y = y + ball_noise(self.sensors, rb, self.generator)
            t = self.time
            for f in self.faults:
                y = f.apply(y, t)
            self.step_count += 1
            return y, self.sensors.expand(self.sensors.block_radius_bound(y))
