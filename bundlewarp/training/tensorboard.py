"""TensorBoard logs of training (``torch.utils.tensorboard``): one writer per trainer, opened as a
context manager on a folder, written as it goes; ``tensorboard --logdir RUN_FOLDER`` shows them.

Logging reads the figures the trainers compute anyway: it draws no random numbers and changes
no result. Scalars (x axis: epochs for the dynamics model, gradient updates for the policy):

- dynamics: ``dynamics/train_loss``, ``dynamics/val_loss`` (per sample, in the loss's units:
  :data:`LOSS_UNITS`), ``dynamics/lr`` (learning rate);
- policy: ``policy/return`` (mean episode return, reward units of
  :class:`bundlewarp.training.policy.RewardWeights`), ``policy/SR`` and ``policy/CSR`` (shares
  0..1), ``policy/cost`` (share of control steps with a true constraint violated, the
  Safety-Gymnasium cost per step), ``policy/intervention_rate`` (share of steps the safety layer
  changed), ``policy/final_distance`` (m), ``policy/critic_loss``, ``policy/actor_loss``,
  ``policy/alpha`` (entropy temperature), ``policy/entropy`` (nats).
"""

from __future__ import annotations

import math
import os

__all__ = ["LOSS_UNITS", "DynamicsWriter", "PolicyWriter", "dynamics_writer", "policy_writer"]

#: What one unit of each dynamics loss is.
LOSS_UNITS = {
    "bundle": "dimensionless: squared Mahalanobis norm r^T Sigma^-1 r of the derivative residual per sample",
    "mse": "(learned-state units / s)^2: squared norm of the derivative residual per sample",
}


class _Writer:
    """A ``SummaryWriter`` on ``folder`` with the units written once as text."""

    def __init__(self, folder: str | os.PathLike, units: str):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=os.fspath(folder))
        self.writer.add_text("units", units, 0)

    def _scalars(self, prefix: str, step: int, values: dict) -> None:
        for key, value in values.items():
            if value is not None and math.isfinite(float(value)):
                self.writer.add_scalar(f"{prefix}/{key}", float(value), step)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.writer.close()


class DynamicsWriter(_Writer):
    def epoch(self, epoch: int, train_loss: float, val_loss: float, lr: float) -> None:
        """One epoch's losses (per sample, :data:`LOSS_UNITS`) and learning rate."""
        self._scalars("dynamics", epoch, {"train_loss": train_loss, "val_loss": val_loss, "lr": lr})
        self.writer.flush()


class PolicyWriter(_Writer):
    COLUMNS = {"return": "return", "SR": "SR", "CSR": "CSR", "violation_rate": "cost",
               "intervention_rate": "intervention_rate", "final_distance": "final_distance",
               "critic_loss": "critic_loss", "actor_loss": "actor_loss", "alpha": "alpha", "entropy": "entropy"}

    def episode(self, row: dict) -> None:
        """One training episode's learning-curve row (:data:`bundlewarp.training.policy.CURVE_COLUMNS`),
        at its gradient-update count."""
        self._scalars("policy", int(row["updates"]), {tag: row[key] for key, tag in self.COLUMNS.items() if key in row})
        self.writer.flush()


def dynamics_writer(folder: str | os.PathLike, loss: str) -> DynamicsWriter:
    """The dynamics trainer's log in ``folder`` for the loss named ``loss``."""
    unit = LOSS_UNITS.get(loss, f"as defined by bundlewarp.losses.LOSSES[{loss!r}]")
    return DynamicsWriter(folder, f"dynamics loss {loss!r}: {unit}; x axis: epochs")


def policy_writer(folder: str | os.PathLike) -> PolicyWriter:
    """The policy trainer's log in ``folder``."""
    return PolicyWriter(folder, "return: reward units (RewardWeights); SR, CSR, cost, intervention_rate: shares "
                                "0..1; final_distance: m; entropy: nats; x axis: gradient updates")
