"""bundlewarp: learning robot dynamics under environmental constraints from local, uncertain
measurements (measurement-induced bundles, measurement-aware CBF safety filters, differentiable
Warp/Newton scenes).

The names a training script needs; everything else lives in its module.
"""

from . import metrics
from .bundle import ConnectionEstimator, MeasurementBundle
from .dynamics import NeuralODE
from .filter import SafetyFilter
from .losses import bundle_weighted_loss
from .mcbf import barrier_rows
from .scenes import make
from .sensors import MeasurementProcess

__all__ = ["make", "MeasurementBundle", "ConnectionEstimator", "MeasurementProcess", "barrier_rows",
           "SafetyFilter", "NeuralODE", "bundle_weighted_loss", "metrics"]
__version__ = "0.1.0"
