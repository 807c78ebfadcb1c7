"""bundlewarp: learning robot dynamics under environmental constraints from local, uncertain
measurements (measurement-induced bundles, measurement-aware CBF safety filters, differentiable
Warp/Newton scenes).

The names a training script needs; everything else lives in its module:

- scenes: :func:`make` (``bundlewarp.scenes``: the Scene contract, ``saturation=``);
- learning: :class:`NeuralODE`, :func:`bundle_weighted_loss`, :func:`finite_difference_dataset`,
  :class:`TrainConfig`, :func:`train_dynamics` (``bundlewarp.training``);
- measurements: :class:`MeasurementProcess`, :func:`apply_faults` (``bundlewarp.sensors``: sensor
  arrays, faults), :class:`MeasurementBundle`, :class:`ConnectionEstimator`;
- safety: :func:`certify_action` (one call), :func:`barrier_rows` and :class:`SafetyFilter` (its
  parts; ``bundlewarp.mcbf``, ``bundlewarp.filter``, ``bundlewarp.safety`` for the layers);
- :mod:`metrics`. Warp's log lines: ``bundlewarp.progress.set_quiet()``.
"""

from . import metrics
from .bundle import ConnectionEstimator, MeasurementBundle
from .certify import certify_action
from .dynamics import NeuralODE
from .filter import SafetyFilter
from .losses import bundle_weighted_loss
from .mcbf import barrier_rows
from .scenes import make
from .sensors import MeasurementProcess, apply_faults
from .training.data import finite_difference_dataset
from .training.dynamics import TrainConfig, train_dynamics

__all__ = ["make", "MeasurementBundle", "ConnectionEstimator", "MeasurementProcess", "apply_faults", "barrier_rows",
           "SafetyFilter", "certify_action", "NeuralODE", "bundle_weighted_loss", "finite_difference_dataset",
           "TrainConfig", "train_dynamics", "metrics"]
__version__ = "0.1.0"
