"""Variants of the measurement bundle for the paper's structure ablations, defined concretely.

**Fiber size** (the paper's "fixed vs adaptive dimension"). *Adaptive*: the filter reads each
step's certified radius δ(x) of the learned state (``mcbf``). *Fixed*: it reads one constant
radius per learned-state channel, δ̄ = the largest certified radius over the operating region
(the run's training data), the same at every state (in a world where the fault monitor has lost
a sensor, the larger of δ̄ and that step's radius, which holds the dead-reckoning tube). Where
δ(x) = δ̄ the two are the same filter (a channel read by a plain 3σ sensor, e.g. the reactor's
concentrations, has δ(x) = δ̄ everywhere); elsewhere (the reactor's lag-corrected temperature,
the building's drifting hygrometers, depth-proportional noise) the fixed fiber is the adaptive
one's worst case: a margin at least as large.

**Connection** (the paper's "simple vs complex connection"): the estimator's gain K in
``x̂' = f̂(x̂, u) + K(y − h(x̂))``. *Complex*: the state-dependent steady-state Kalman gain
``K(δ(x̂))`` of each channel (``ConnectionEstimator``'s default, ``Method.connection = "kalman"``).
*Simple*: one constant gain per channel, the Kalman gain at the operating region's largest radius
δ̄ (``"constant"``, :func:`constant_connection`; zero on a channel the monitor has lost, as the
Kalman gain is at δ = ∞). Where δ(x̂) = δ̄ the two gains are equal.

**Geometric representation of the measurement uncertainty**:

- *product manifold* ``M × B(δ̄)``: a fiber that does not depend on the base point, i.e. the fixed
  fiber above (the same recipe, ``mcbf-fixedfiber``);
- *vector bundle*: the state-dependent fiber ``π⁻¹(x) = {h(x) + v : ‖v‖ ≤ δ(x)}`` with no group
  acting on it: ``mcbf`` on a model without symmetry-invariant inputs (``mcbf-nolie``);
- *principal bundle*: the same fibers transported by the scene's symmetry group (the learned
  model is invariant under the group action, ``bundlewarp.symmetry``): ``mcbf``. On a scene with
  no symmetry (the process scenes) the group is trivial and the principal bundle is the vector
  bundle: the same model, the same records.

:func:`scale_noise` scales a scene's nominal sensor noise (the theorem's δ_v).
"""

from __future__ import annotations

import dataclasses

import torch

from ..bundle import ConnectionEstimator, kalman_gain
from ..loop import Observation
from ..safety.base import SafetyLayer
from ..safety.cbf import CBFLayer
from ..safety.registry import SafetyContext

__all__ = ["scale_noise", "FixedFiberLayer", "fixed_fiber_layer", "constant_connection", "CONNECTIONS"]

#: ``Method.connection`` values: the estimator's gain (module docstring).
CONNECTIONS = ("kalman", "constant")


def scale_noise(scene, factor: float):
    """``scene`` with its sensors' nominal noise σ multiplied by ``factor`` (in place; returned).

    The fiber radius 3σ (and every bound derived from σ: the filter's radii, the estimator's
    gain, the monitor's tests) scales with it; a drift bound does not. Only scenes whose sensors
    are :class:`~bundlewarp.scenes.process_common.ClippedGaussianSensors` (grid, reactor,
    building) have a scalar σ to scale; ``factor == 1`` leaves any scene as it is."""
    if factor == 1.0:
        return scene
    from ..scenes.process_common import ClippedGaussianSensors

    if not isinstance(scene.sensors, ClippedGaussianSensors):
        raise ValueError(f"noise_scale: scene {scene.spec.name!r} has no scalar sensor noise to scale; "
                         "accepted: 1.0 there, any factor > 0 on grid, reactor, building")
    scene.sensors.sigma = scene.sensors.sigma * float(factor)
    return scene


class FixedFiberLayer(SafetyLayer):
    """The measurement-aware filter reading a constant fiber radius ``radius [d]`` per learned-state
    channel instead of δ(x) (module docstring); in a degraded world (a lost sensor) the larger of
    the two, so the dead-reckoning tube is kept."""

    def __init__(self, inner: CBFLayer, radius: torch.Tensor):
        super().__init__(inner.scene)
        if radius.ndim != 1 or radius.shape[0] != inner.scene.spec.learn_dim or (radius < 0).any():
            raise ValueError(f"radius: need [{inner.scene.spec.learn_dim}] values >= 0; got {tuple(radius.shape)}")
        self.inner, self.radius = inner, radius.to(inner.scene.device)

    def reset(self, episode) -> None:
        self.inner.reset(episode)

    def act(self, obs: Observation, u_nom: torch.Tensor):
        fixed = torch.maximum(self.radius.expand_as(obs.z_radius), obs.z_radius * obs.degraded[:, None])
        return self.inner.act(dataclasses.replace(obs, z_radius=fixed), u_nom)


def fixed_fiber_layer(scene, model, ctx: SafetyContext) -> FixedFiberLayer:
    """Factory (``Method.safety``): ``mcbf``'s filter on the operating region's largest radii."""
    inner = CBFLayer(scene, model, ctx.settings, measurement_aware=True, model_error=ctx.model_error)
    return FixedFiberLayer(inner, ctx.need_region("mcbf-fixedfiber").max_radius())


def constant_connection(model, dt: float, process_var: torch.Tensor, radius: torch.Tensor) -> ConnectionEstimator:
    """The simple connection: an estimator whose gain is the Kalman gain at the constant radius
    ``radius [d]`` per channel (1/s), zero where a reading's radius is infinite (a lost sensor)."""
    k = kalman_gain(radius ** 2 / 3.0, process_var, dt)

    def gain(x_hat: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return torch.diag_embed(k.to(x_hat.device).expand_as(x_hat) * torch.isfinite(r))

    return ConnectionEstimator(model, dt, process_var=process_var, gain=gain)
