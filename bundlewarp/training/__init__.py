"""Training: data from a scene's sensors, the dynamics model, gait and policy learning.

Your own data, the bundle-weighted loss (the names a script needs, importable from here):

- :func:`finite_difference_dataset` (``data``): measured trajectories ``z_meas [T+1, N, d]``, their
  fiber radii ``z_radius [T+1, N, d]`` and controls ``u [T, N, m]`` -> a :class:`DynamicsDataset`
  (``z``, ``u``, derivative targets ``zdot`` and their variances ``sigma``, the Σᵢ of the loss);
- :func:`train_dynamics` (``dynamics``) fits any ``model(z, u) -> ż`` (e.g.
  :class:`bundlewarp.NeuralODE`) under a :class:`TrainConfig` (the paper's recipe; ``loss="bundle"``
  or ``"mse"``) and returns a :class:`TrainResult` whose ``best_val`` and per-epoch ``history``
  losses are in the units of that loss (bundle: dimensionless; mse: (state units / s)²:
  ``bundlewarp.training.tensorboard.LOSS_UNITS``, :mod:`bundlewarp.losses`); they do not compare
  across losses by value.

The rest, by module: ``collect`` (``collect_transitions``: excite a scene, record its readings),
``rollout`` (multi-step rollout loss), ``jacobian`` (fit to the tape's Jacobians), ``fit`` (a
generic objective trainer), ``greybox`` (physical priors identified from data), ``gait`` (the
worm's gait), ``policy`` (SAC with the safety layer in the loop), ``tensorboard`` (logs).
"""

from .data import DynamicsDataset, finite_difference_dataset
from .dynamics import TrainConfig, TrainResult, train_dynamics

__all__ = ["DynamicsDataset", "finite_difference_dataset", "TrainConfig", "TrainResult", "train_dynamics"]
