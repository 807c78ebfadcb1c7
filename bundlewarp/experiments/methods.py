"""Methods: named recipes — nominal policy × learned model × safety layer (+ the fault monitor) —
so that ours, baselines and ablations differ only where they truly differ.

Every method sees the same measurements, starts, goals, parameters and noise draws; the state
estimator always predicts with the method's learned model. A recipe names:

- ``safety``: a layer of :data:`bundlewarp.safety.registry.LAYERS` (``pass``, ``cbf``, ``mcbf``,
  ``robust-cbf``, ``mr-cbf``) or a factory ``(scene, model, ctx) -> SafetyLayer``;
- ``model``: which learned model (:class:`ModelVariant`: loss ``bundle``/``mse``, symmetry-invariant
  inputs on/off), each trained once per run into its own file;
- ``policy``: ``None`` (the run's nominal policy) or a nominal policy's name
  (``bundlewarp.policies.NOMINALS``);
- ``monitor``: run the sensor fault monitor in the measurement path (``bundlewarp.monitor``);
- ``connection``: the state estimator's gain, ``kalman`` (state-dependent, the default) or
  ``constant`` (``bundlewarp.experiments.variants``);
- ``scenes``: ``None`` (applies to every scene) or the scenes it applies to.

Adding a method is one layer module under ``bundlewarp/safety/`` (with its ``LAYERS`` line) and one
line below. The ablations are ``mcbf`` with one part changed (``dataclasses.replace``), so they
follow ``mcbf``'s other settings.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

from ..policies import TRAINED_NOMINALS
from .variants import CONNECTIONS, fixed_fiber_layer

__all__ = ["ModelVariant", "Method", "METHODS", "get_method"]

LOSSES = ("bundle", "mse")


@dataclass(frozen=True)
class ModelVariant:
    """Which learned model a method uses: the dynamics ``loss`` (``bundle``: the bundle-weighted
    loss; ``mse``: plain MSE) and ``symmetry`` (the scene's symmetry-invariant inputs, or
    ``NeuralODE(invariance=None)``)."""

    loss: str = "bundle"
    symmetry: bool = True

    def __post_init__(self):
        if self.loss not in LOSSES:
            raise ValueError(f"loss: got {self.loss!r}; accepted: {list(LOSSES)}")

    @property
    def key(self) -> str:
        """The model's file stem: ``bundle``, ``mse``, ``bundle-nosym``, …"""
        return self.loss + ("" if self.symmetry else "-nosym")


@dataclass(frozen=True)
class Method:
    """A recipe (module docstring). ``safety``: layer name or factory; ``model``: the learned model;
    ``policy``: ``None`` (the run's nominal) or a nominal policy's name; ``monitor``: the sensor
    fault monitor; ``scenes``: ``None`` (everywhere) or the scene names it applies to."""

    name: str
    safety: str | Callable = "pass"
    model: ModelVariant = ModelVariant()
    policy: str | None = None
    monitor: bool = False
    scenes: tuple[str, ...] | None = None
    description: str = ""
    connection: str = "kalman"

    def __post_init__(self):
        if self.connection not in CONNECTIONS:
            raise ValueError(f"connection: got {self.connection!r}; accepted: {list(CONNECTIONS)}")

    @property
    def loss(self) -> str:
        """The dynamics loss of the method's model (``model.loss``)."""
        return self.model.loss

    @property
    def needs_checkpoint(self) -> bool:
        """Its policy is a trained one (:data:`~bundlewarp.policies.TRAINED_NOMINALS`)."""
        return self.policy in TRAINED_NOMINALS

    def applies_to(self, scene: str) -> bool:
        return self.scenes is None or scene in self.scenes


_mcbf = Method("mcbf", "mcbf", monitor=True, description="measurement-aware HOCBF filter with the fault monitor (ours)")

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("none", "pass", description="nominal policy, no filter"),
        Method("cbf", "cbf", description="HOCBF filter, measurements taken as exact"),
        _mcbf,
        Method("robust-cbf", "robust-cbf",
               description="RobustSafe (Gurriet et al. 2020): HOCBF with one constant worst-case margin"),
        Method("mr-cbf", "mr-cbf",
               description="measurement-robust CBF (Dean et al. 2020): (a + b|u|) eps tightening, SOCP"),
        Method("adapt-safe", "adapt-safe", scenes=("quadrotor", "franka", "building", "reactor", "grid"),
               description="adaptive CBF (Taylor & Ames 2020): input gains, biases, damping adapted online"),
        Method("struct-cbf", "struct-cbf",
               description="learned CBF-derivative residual a(x) + b(x)u (Taylor et al. 2020), episodic"),
        Method("neural-cbf", "neural-cbf", scenes=("quadrotor", "reactor"),
               description="learned barrier (MLP 128-64-32, tanh), grid-certified with its Lipschitz bound, "
                           "HOCBF rows where uncertified"),
        Method("data-filter", "data-filter",
               description="predictive safety filter (Wabersich et al. 2023): horizon MPC on the learned model, "
                           "model-error tightening, safe terminal set"),
        Method("gp-mpc", "gp-mpc",
               description="GP-MPC (Hewing et al. 2020; Bonzanini et al. 2021): GPyTorch GP on the model residual, "
                           "chance-constrained MPC (z_0.95 sigma tightening propagated along the horizon)"),
        Method("safe-rl", "safe-rl", policy="sac",
               description="RL-CBF (Cheng et al. 2019): SAC policy (train-policy --method safe-rl; run with --policy) "
                           "through a CBF compensator on the GP-corrected model, k_delta sigma_GP bound"),
        dataclasses.replace(_mcbf, name="mcbf-nomon", monitor=False,
                            description="ablation w/o monitor: mcbf trusting every reading (no isolation, no fallback)"),
        dataclasses.replace(_mcbf, name="mcbf-mse", model=ModelVariant(loss="mse"),
                            description="ablation w/o bundle: mcbf on a model trained with plain MSE"),
        dataclasses.replace(_mcbf, name="mcbf-nofilter", safety="pass",
                            description="ablation w/o mCBF: mcbf's model and monitor, no filter"),
        dataclasses.replace(_mcbf, name="mcbf-nolie", model=ModelVariant(symmetry=False),
                            scenes=("worm", "franka", "quadrotor"),  # the scenes with a symmetry group
                            description="ablation w/o Lie group: mcbf on a model without invariant inputs"),
        dataclasses.replace(_mcbf, name="mcbf-fixedfiber", safety=fixed_fiber_layer,
                            description="variant: mcbf on a constant fiber radius (the operating region's largest)"),
        dataclasses.replace(_mcbf, name="mcbf-simpleconn", connection="constant",
                            description="variant: mcbf with a constant estimator gain (simple connection)"),
    )
}


def get_method(name: str) -> Method:
    """The method called ``name``."""
    if name not in METHODS:
        raise ValueError(f"method: unknown method {name!r}; accepted: {sorted(METHODS)}")
    return METHODS[name]
