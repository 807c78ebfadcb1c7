"""Training a dynamics model ``f̂θ(z, u) -> ż`` on a :class:`DynamicsDataset`.

The paper's recipe (appendix, "Training"): Adam (β = 0.9, 0.999), cosine annealing from
lr 5e-4, batch 256, gradient-norm clip 1.0, 20 % validation split, early stopping with patience
20 epochs; the loss is the bundle-weighted loss (or MSE for the ablation).

Runs are deterministic under ``seed`` (split, shuffling) and resumable: with a
``checkpoint_dir`` every epoch ends with an atomic checkpoint (model, optimizer, scheduler,
history, best weights), and a later call with the same model architecture, data, config and seed
continues from it and ends exactly where an uninterrupted run would.
"""

from __future__ import annotations

import math
import os
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from ..atomic import read_or_discard, write_torch_atomic
from ..losses import LOSSES
from ..progress import progress as progress_bar, say
from .data import DynamicsDataset
from .tensorboard import dynamics_writer

__all__ = ["TrainConfig", "TrainResult", "train_dynamics", "CHECKPOINT_NAME"]

#: File name of the checkpoint inside ``checkpoint_dir``.
CHECKPOINT_NAME = "dynamics.pt"


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters; defaults are the paper's."""

    lr: float = 5e-4                       # initial learning rate (cosine-annealed per epoch)
    min_lr: float = 0.0                    # learning rate reached at ``max_epochs``
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    batch_size: int = 256
    grad_clip: float = 1.0                 # max global gradient norm
    val_fraction: float = 0.2
    patience: int = 20                     # epochs without a better validation loss before stopping
    max_epochs: int = 200
    loss: str = "bundle"                   # "bundle" (Σ-weighted) or "mse"
    fit_normalisation: bool = True         # call model.fit_normalisation on the training split

    def __post_init__(self):
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr: expected a finite value > 0, got {self.lr}")
        if not 0 <= self.min_lr <= self.lr:
            raise ValueError(f"min_lr: expected in [0, lr={self.lr}], got {self.min_lr}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas: expected two values in [0, 1), got {self.betas}")
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay: expected >= 0, got {self.weight_decay}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size: expected >= 1, got {self.batch_size}")
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip: expected > 0, got {self.grad_clip}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction: expected in (0, 1), got {self.val_fraction}")
        if int(self.patience) < 1:
            raise ValueError(f"patience: expected >= 1 epochs, got {self.patience}")
        if int(self.max_epochs) < 1:
            raise ValueError(f"max_epochs: expected >= 1, got {self.max_epochs}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss: expected one of {sorted(LOSSES)}, got {self.loss!r}")


@dataclass
class TrainResult:
    """``best_val``: best validation loss (the restored weights'); ``epochs``: epochs run in total
    (over all resumed calls); ``history``: one dict per epoch (epoch, train, val, lr);
    ``path``: the checkpoint file or None; ``stopped_early``: patience ran out. Losses are per
    sample in the units of ``TrainConfig.loss`` (:data:`~bundlewarp.training.tensorboard.LOSS_UNITS`:
    bundle dimensionless, mse (state units / s)²), so a bundle and an MSE run do not compare by value."""

    best_val: float
    epochs: int
    history: list[dict] = field(default_factory=list)
    path: Path | None = None
    stopped_early: bool = False


def _state_copy(model: nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@torch.no_grad()
def _evaluate(model: nn.Module, data: DynamicsDataset, loss_fn, chunk: int = 8192) -> float:
    total = 0.0
    for s in range(0, len(data), chunk):
        sl = slice(s, s + chunk)
        pred = model(data.z[sl], data.u[sl])
        total += float(loss_fn(pred, data.zdot[sl], data.sigma[sl])) * pred.shape[0]
    return total / len(data)


def _epoch_generator(seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + epoch) % (2 ** 63))


def train_dynamics(model: nn.Module, dataset: DynamicsDataset, config: TrainConfig | None = None,
                   checkpoint_dir: str | os.PathLike | None = None, seed: int = 0,
                   progress: bool = True, tensorboard: str | os.PathLike | None = None) -> TrainResult:
    """Fit ``model`` (any ``nn.Module`` with ``forward(z [B, d], u [B, m]) -> [B, d]``) to
    ``dataset``; on return the model holds the weights with the best validation loss.

    ``progress``: a bar over the epochs with the last train and validation losses
    (:mod:`bundlewarp.progress`). ``checkpoint_dir``: where ``dynamics.pt`` is written each epoch
    and resumed from if present (it must come from a run with the same config, seed and dataset
    size; an unreadable one is moved aside and training starts over). ``tensorboard``: a folder for
    a TensorBoard log of every epoch (:func:`bundlewarp.training.tensorboard.dynamics_writer`);
    ``None``: no log. Neither changes the result.
    """
    config = TrainConfig() if config is None else config
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config: expected a TrainConfig, got {type(config).__name__}")
    if not isinstance(dataset, DynamicsDataset):
        raise ValueError(f"dataset: expected a DynamicsDataset, got {type(dataset).__name__}")
    for attr, have in (("state_dim", dataset.state_dim), ("control_dim", dataset.control_dim)):
        want = getattr(model, attr, have)
        if want != have:
            raise ValueError(f"dataset: {attr} is {have} but the model expects {want}")
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("model: has no trainable parameters")
    device = params[0].device
    train, val = dataset.to(device).split(config.val_fraction, seed)
    loss_fn = LOSSES[config.loss]
    if config.fit_normalisation and hasattr(model, "fit_normalisation"):
        model.fit_normalisation(train.z, train.u, train.zdot)

    opt = torch.optim.Adam(params, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.max_epochs, eta_min=config.min_lr)
    meta = {"config": asdict(config), "seed": int(seed), "num_samples": len(dataset)}
    epoch, history, best_val, bad, done = 0, [], math.inf, 0, False
    best_state = _state_copy(model)

    path = None
    if checkpoint_dir is not None:
        path = Path(checkpoint_dir) / CHECKPOINT_NAME
        path.parent.mkdir(parents=True, exist_ok=True)
        ck = read_or_discard(path, lambda f: torch.load(f, map_location=device, weights_only=True))
        if ck is not None:
            if ck["meta"] != meta:
                raise ValueError(
                    f"checkpoint_dir: {path} was written by a run with {ck['meta']}; this run has "
                    f"{meta}. Accepted: the same config, seed and dataset, or an empty folder."
                )
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            sched.load_state_dict(ck["scheduler"])
            epoch, history, best_val = ck["epoch"], ck["history"], ck["best_val"]
            bad, done, best_state = ck["bad_epochs"], ck["done"], ck["best_state"]
            if progress:
                say(f"[dynamics] resumed {path} at epoch {epoch}")

    n, bs = len(train), int(config.batch_size)
    log = dynamics_writer(tensorboard, config.loss) if tensorboard is not None else nullcontext()
    bar_scope = progress_bar(config.max_epochs, "train dynamics", unit="epoch", initial=epoch, enabled=progress)
    with bar_scope as bar, log as writer:
        while epoch < config.max_epochs and not done:
            lr = opt.param_groups[0]["lr"]
            perm = torch.randperm(n, generator=_epoch_generator(seed, epoch)).to(device)
            total = torch.zeros((), device=device)
            for s in range(0, n, bs):
                idx = perm[s:s + bs]
                loss = loss_fn(model(train.z[idx], train.u[idx]), train.zdot[idx], train.sigma[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
                opt.step()
                total += loss.detach() * idx.numel()
            train_loss = float(total) / n
            if not math.isfinite(train_loss):
                raise FloatingPointError(
                    f"train_dynamics: training loss became {train_loss} at epoch {epoch + 1}; "
                    "lower lr or check the data (the last checkpoint holds the previous epoch)"
                )
            val_loss = _evaluate(model, val, loss_fn)
            sched.step()
            epoch += 1
            history.append({"epoch": epoch, "train": train_loss, "val": val_loss, "lr": lr})
            if val_loss < best_val:
                best_val, bad, best_state = val_loss, 0, _state_copy(model)
            else:
                bad += 1
            done = bad >= config.patience
            if path is not None:
                write_torch_atomic(path, {"meta": meta, "model": model.state_dict(), "optimizer": opt.state_dict(),
                                          "scheduler": sched.state_dict(), "epoch": epoch, "history": history,
                                          "best_val": best_val, "bad_epochs": bad, "done": done,
                                          "best_state": best_state})
            bar.update()
            bar.set_postfix(train=f"{train_loss:.3e}", val=f"{val_loss:.3e}", best=f"{best_val:.3e}")
            if writer is not None:
                writer.epoch(epoch, train_loss, val_loss, lr)
            if done and progress:
                say(f"[dynamics] early stop after epoch {epoch}: no better validation loss in {config.patience} epochs")
    model.load_state_dict(best_state)
    return TrainResult(best_val=best_val, epochs=epoch, history=history, path=path, stopped_early=done)
