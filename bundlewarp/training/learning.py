"""How a run fits its Neural ODE (``bundlewarp run --learning``): one entry per recipe, all on the
same collected data and the same model form, so only the fit differs.

* ``fd``: the bundle-weighted loss on finite-difference derivatives (``training.dynamics``), the
  paper's recipe and the default.
* ``rollout``: the multi-step rollout loss (``training.rollout``), windows of ``4 × window`` steps
  from every step of the data, the curriculum growing K over the first third of the epochs.
* ``jacobian``: the derivative loss plus the tape's Jacobians (``training.jacobian``) replayed
  along the collected rollouts, one linearisation every ``window`` steps. Where the learned state
  is the full state (the Franka) over one step, with the state Jacobian; for a reduced state (the
  quadrotor's hidden attitude, the worm's body) ``u`` held over ``window`` steps, the span each
  derivative target measures. Reads the simulator's true states and derivatives: not available
  from a robot's log. A scene's ``JACOBIAN_REPLAY`` may space the linearisations further apart
  and take them by central differences of the simulator's forward (the worm: its MPM reverse pass
  costs ~10 forwards per output channel).
* ``greybox``: the scene's physical prior (``training.greybox``; quadrotor, reactor, worm) identified on
  the derivative data first, then frozen, and the network fitted to the residual by ``fd``.
"""

from __future__ import annotations

from typing import Callable

import torch

from .data import DynamicsDataset
from .fit import FitConfig
from .greybox import GREYBOX_PRIORS, greybox_prior, identify
from .jacobian import replay_tape_jacobians, train_jacobian
from .rollout import rollout_windows, train_rollout

__all__ = ["LEARNING", "check_learning", "learning_prior", "fit_learned", "ROLLOUT_FACTOR"]

LEARNING = ("fd", "rollout", "jacobian", "greybox")
#: Rollout windows span this many derivative windows.
ROLLOUT_FACTOR = 4


def check_learning(learning: str, scene: str) -> None:
    """Raise ``ValueError`` unless ``learning`` is one of :data:`LEARNING` and applies to ``scene``."""
    if learning not in LEARNING:
        raise ValueError(f"learning: got {learning!r}; accepted: {list(LEARNING)}")
    if learning == "greybox" and scene not in GREYBOX_PRIORS:
        raise ValueError(f"learning: 'greybox' has physical priors for {sorted(GREYBOX_PRIORS)} only, not {scene!r}")


def learning_prior(learning: str, scene):
    """The model's prior: the grey-box prior (one set of parameters for all worlds) for
    ``greybox``, else the scene's own ``dynamics_prior()``."""
    return greybox_prior(scene.spec.name) if learning == "greybox" else scene.dynamics_prior()


def fit_learned(learning: str, model, ds: DynamicsDataset, data: dict, sizes: dict, seed: int,
                data_scene: Callable[[], object], data_seed: int, train_fd: Callable[[], object]):
    """Fit ``model`` (normalisation already set from ``ds``) by ``learning``; returns an object with
    ``best_val``, ``epochs`` and ``history``. ``data``: the collected record (``z_meas``,
    ``z_radius``, ``u``, ``dt``); ``sizes``: the run's scale sizes (``window``, ``max_epochs``,
    ``patience``); ``data_scene()`` makes the collection's scene and ``data_seed`` is its seed
    (for the tape's replay); ``train_fd()`` runs the run's own derivative fit (``fd`` and the
    grey-box residual)."""
    dt, window = float(data["dt"]), int(sizes["window"])
    config = FitConfig(max_epochs=sizes["max_epochs"], patience=sizes["patience"],
                       batches_per_epoch=max(len(ds) // 256, 1))
    if learning == "fd":
        return train_fd()
    if learning == "greybox":
        identify(model.prior, ds)
        model.prior.log_scale.requires_grad_(False)
        model.fit_normalisation(ds.z, ds.u, ds.zdot)  # the network's targets are now the residual
        return train_fd()
    if learning == "rollout":
        steps = min(ROLLOUT_FACTOR * window, data["u"].shape[0])
        windows = rollout_windows(data["z_meas"], data["z_radius"], data["u"], steps)
        return train_rollout(model, windows, dt, config, ramp_epochs=max(sizes["max_epochs"] // 3, 1), seed=seed)
    if learning == "jacobian":
        scene = data_scene()
        x0 = scene.reset(data_seed).x0
        full = scene.spec.learn_dim == scene.spec.state_dim and torch.equal(scene.learn_state(x0), x0)
        # a full state has no hidden dynamics: one step's sensitivities are exact and cheapest; a
        # reduced state (hidden attitude, body) is matched over the derivative window's span
        replay = scene.JACOBIAN_REPLAY
        sensitivity = replay.get("sensitivity", "tape")
        tape = replay_tape_jacobians(scene, data_seed, data["u"], every=replay.get("every", window),
                                     steps=1 if full else window, state_jacobian=full and sensitivity == "tape",
                                     z_meas=data["z_meas"], z_radius=data["z_radius"], sensitivity=sensitivity)
        return train_jacobian(model, ds, tape, config, seed=seed)
    raise ValueError(f"learning: got {learning!r}; accepted: {list(LEARNING)}")
