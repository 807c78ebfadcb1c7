"""Safety layers by name: each entry builds a layer from ``(scene, model, ctx)``.

A method (``bundlewarp.experiments.methods``) names its layer here, or gives its own factory with
the same signature. :class:`SafetyContext` carries what a layer may need besides the scene and
the learned model: the filter settings, the model-error bound and the operating region (the
training data's states), each optional; a layer that needs a missing one says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..scenes.base import Scene
from .adaptive import AdaptiveCBFLayer, parameter_set
from .base import PassThrough, SafetyLayer
from .cbf import CBFLayer, FilterSettings
from .mrcbf import MRCBFLayer
from .neural_cbf import NeuralCBFLayer
from .gpmpc import gp_mpc_layer
from .predictive import ModelErrorTightening, PredictiveFilter
from .region import OperatingRegion
from .rlcbf import safe_rl_layer
from .robust import RobustCBFLayer
from .structured import StructuredCBFLayer

__all__ = ["SafetyContext", "LAYERS", "make_layer"]


@dataclass(frozen=True)
class SafetyContext:
    """What a layer factory gets besides scene and model. ``model_error [d]``: bound on the model's
    error per learned-state channel; ``region``: the operating region (training data); ``data``: the
    run's training trajectories (``collect_transitions``: ``z_meas``, ``z_radius [T+1, N, d]``,
    ``u [T, N, m]``, ``dt``), for layers that learn from earlier episodes."""

    settings: FilterSettings = FilterSettings()
    model_error: torch.Tensor | None = None
    region: OperatingRegion | None = None
    data: dict | None = None

    def need_region(self, layer: str) -> OperatingRegion:
        if self.region is None:
            raise ValueError(f"region: layer {layer!r} needs the operating region (the run's training data); got None")
        return self.region

    def need_data(self, layer: str) -> dict:
        if self.data is None:
            raise ValueError(f"data: layer {layer!r} needs the run's training trajectories; got None")
        return self.data


Factory = Callable[[Scene, object, SafetyContext], SafetyLayer]

LAYERS: dict[str, Factory] = {
    "pass": lambda scene, model, ctx: PassThrough(scene),
    "cbf": lambda scene, model, ctx: CBFLayer(scene, model, ctx.settings, measurement_aware=False),
    "mcbf": lambda scene, model, ctx: CBFLayer(scene, model, ctx.settings, measurement_aware=True,
                                               model_error=ctx.model_error),
    "robust-cbf": lambda scene, model, ctx: RobustCBFLayer(scene, model, ctx.need_region("robust-cbf"),
                                                           ctx.settings, model_error=ctx.model_error),
    "mr-cbf": lambda scene, model, ctx: MRCBFLayer(scene, model, ctx.need_region("mr-cbf"), ctx.settings),
    "adapt-safe": lambda scene, model, ctx: AdaptiveCBFLayer(
        scene, model, parameter_set(ctx.need_data("adapt-safe"), model, scene), ctx.settings),
    "struct-cbf": lambda scene, model, ctx: StructuredCBFLayer(scene, model, ctx.need_data("struct-cbf"),
                                                               ctx.settings),
    "neural-cbf": lambda scene, model, ctx: NeuralCBFLayer(scene, model, ctx.need_region("neural-cbf"), ctx.settings),
    "data-filter": lambda scene, model, ctx: PredictiveFilter(scene, model, ctx.settings,
                                                              tightening=ModelErrorTightening(ctx.model_error)),
    "gp-mpc": lambda scene, model, ctx: gp_mpc_layer(scene, model, ctx.need_data("gp-mpc"), ctx.settings),
    "safe-rl": lambda scene, model, ctx: safe_rl_layer(scene, model, ctx.need_data("safe-rl"), ctx.settings),
}


def make_layer(safety: str | Factory, scene: Scene, model, ctx: SafetyContext) -> SafetyLayer:
    """The layer named ``safety`` (a key of :data:`LAYERS`) or built by the factory ``safety``."""
    if callable(safety):
        layer = safety(scene, model, ctx)
    elif safety in LAYERS:
        layer = LAYERS[safety](scene, model, ctx)
    else:
        raise ValueError(f"safety: unknown layer {safety!r}; accepted: {sorted(LAYERS)} or a callable(scene, model, ctx)")
    if not isinstance(layer, SafetyLayer):
        raise ValueError(f"safety: the factory returned {type(layer).__name__}; accepted: a SafetyLayer")
    return layer
