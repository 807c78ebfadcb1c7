"""A minibatch trainer for objectives over sample indices (rollout windows, tape Jacobians).

:func:`fit_objective` minimises ``objective(model, idx, epoch) -> scalar`` over random batches of
sample indices with the paper's optimiser (Adam β = 0.9, 0.999, cosine-annealed lr, gradient-norm
clip, early stopping on a held-out share of the samples). The validation loss is the objective at
``epoch=None`` (the objective's final form, e.g. the longest rollout of a curriculum), so epochs
compare on one scale. The per-sample derivative fit stays in :mod:`bundlewarp.training.dynamics`.
"""

from __future__ import annotations

import csv
import math
import sys
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import nn

from ..atomic import write_atomic

__all__ = ["FitConfig", "FitResult", "fit_objective", "write_curve_csv"]

Objective = Callable[[nn.Module, torch.Tensor, "int | None"], torch.Tensor]


@dataclass(frozen=True)
class FitConfig:
    """Optimiser settings (the paper's where it names them). ``batches_per_epoch``: cap on the
    batches drawn per epoch (``None``: one pass over the training samples)."""

    lr: float = 5e-4
    min_lr: float = 0.0
    batch_size: int = 256
    grad_clip: float = 1.0
    val_fraction: float = 0.2
    patience: int = 20
    max_epochs: int = 200
    batches_per_epoch: int | None = None

    def __post_init__(self):
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr: got {self.lr}; accepted: a finite value > 0")
        if not 0 <= self.min_lr <= self.lr:
            raise ValueError(f"min_lr: got {self.min_lr}; accepted: in [0, lr={self.lr}]")
        for name in ("batch_size", "patience", "max_epochs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: got {getattr(self, name)}; accepted: an int >= 1")
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip: got {self.grad_clip}; accepted: > 0")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction: got {self.val_fraction}; accepted: in (0, 1)")
        if self.batches_per_epoch is not None and int(self.batches_per_epoch) < 1:
            raise ValueError(f"batches_per_epoch: got {self.batches_per_epoch}; accepted: None or an int >= 1")


@dataclass
class FitResult:
    """``best_val``: the restored weights' validation loss; ``history``: one dict per epoch
    (epoch, train, val, lr and whatever ``describe(epoch)`` adds); ``stopped_early``."""

    best_val: float
    epochs: int
    history: list[dict] = field(default_factory=list)
    stopped_early: bool = False


@torch.no_grad()
def _evaluate(model, objective: Objective, idx: torch.Tensor, batch: int) -> float:
    total = 0.0
    for s in range(0, idx.numel(), batch):
        part = idx[s:s + batch]
        total += float(objective(model, part, None)) * part.numel()
    return total / idx.numel()


def fit_objective(model: nn.Module, objective: Objective, num_samples: int, config: FitConfig | None = None,
                  seed: int = 0, describe: Callable[[int], dict] | None = None,
                  progress: bool | int = False) -> FitResult:
    """Fit ``model``'s trainable parameters to ``objective`` over ``num_samples`` samples; on
    return the model holds the weights with the best validation loss.

    ``objective(model, idx [b] long, epoch)`` returns the mean loss over samples ``idx`` at
    ``epoch`` (0-based) or, with ``epoch=None``, in its final form (validation). ``describe(epoch)``
    adds columns to the epoch's history row (e.g. the curriculum's rollout length). Deterministic
    under ``seed`` (split, shuffling). ``progress``: print every k-th epoch to stderr.
    """
    config = FitConfig() if config is None else config
    if num_samples < 2:
        raise ValueError(f"num_samples: got {num_samples}; accepted: >= 2 (a training and a validation sample)")
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("model: has no trainable parameters")
    gen = torch.Generator().manual_seed(int(seed))
    perm = torch.randperm(num_samples, generator=gen)
    n_val = min(max(int(round(config.val_fraction * num_samples)), 1), num_samples - 1)
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    opt = torch.optim.Adam(params, lr=config.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.max_epochs, eta_min=config.min_lr)
    bs = int(config.batch_size)
    per_epoch = math.ceil(train_idx.numel() / bs)
    if config.batches_per_epoch is not None:
        per_epoch = min(per_epoch, int(config.batches_per_epoch))
    history, best_val, bad, done, epoch = [], math.inf, 0, False, 0
    best = {k: v.detach().clone() for k, v in model.state_dict().items()}
    every = int(progress)
    while epoch < config.max_epochs and not done:
        lr = opt.param_groups[0]["lr"]
        order = train_idx[torch.randperm(train_idx.numel(), generator=gen)]
        total, count = 0.0, 0
        for b in range(per_epoch):
            idx = order[b * bs:(b + 1) * bs]
            loss = objective(model, idx, epoch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            opt.step()
            total, count = total + float(loss.detach()) * idx.numel(), count + idx.numel()
        train_loss = total / count
        if not math.isfinite(train_loss):
            raise FloatingPointError(f"fit_objective: training loss became {train_loss} at epoch {epoch + 1}; "
                                     "lower lr or check the data")
        val_loss = _evaluate(model, objective, val_idx, bs)
        sched.step()
        history.append({"epoch": epoch + 1, "train": train_loss, "val": val_loss, "lr": lr,
                        **(describe(epoch) if describe is not None else {})})
        epoch += 1
        if val_loss < best_val:
            best_val, bad = val_loss, 0
            best = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            bad += 1
        done = bad >= config.patience
        if every and (epoch % every == 0 or done or epoch == config.max_epochs):
            print(f"[fit] epoch {epoch:4d}/{config.max_epochs} train {train_loss:.4e} val {val_loss:.4e} "
                  f"best {best_val:.4e}", file=sys.stderr, flush=True)
    model.load_state_dict(best)
    return FitResult(best_val=best_val, epochs=epoch, history=history, stopped_early=done)


def write_curve_csv(path, history: list[dict]) -> None:
    """Write a training history (one dict per epoch) as CSV, atomically; columns in first-seen order."""
    cols: list[str] = []
    for row in history:
        cols += [k for k in row if k not in cols]

    def write(f):
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(history)

    write_atomic(path, write)
