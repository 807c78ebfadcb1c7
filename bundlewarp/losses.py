"""Losses for learning dynamics from measured derivatives.

The paper's bundle-weighted loss is the Mahalanobis norm of the residual under each sample's
measurement covariance, ``(1/B) Σᵢ (f̂ᵢ − ẋᵢ)ᵀ Σᵢ⁻¹ (f̂ᵢ − ẋᵢ)``: samples whose fiber is wide
(poor sensing) count less. :func:`mse_loss` is the unweighted ablation, the same formula with
``Σᵢ = I``.

Units differ, so the two never compare by value: the bundle-weighted loss is dimensionless (a
squared Mahalanobis distance per sample; about n, the state dimension, for a model whose errors
are exactly the measurement noise Σᵢ describes, less where Σᵢ is conservative), while the MSE is in
the squared units of ``ẋ`` summed over its components (e.g. (m/s²)² + (rad/s)²). The trainer's
``train`` / ``val`` / ``best_val`` numbers are in the units of its configured loss
(``TrainConfig.loss``); to compare a bundle-trained and an MSE-trained model, evaluate both with one
loss (or by rollout error) on the same data.
"""

from __future__ import annotations

import torch

__all__ = ["bundle_weighted_loss", "mse_loss", "LOSSES"]


def _check_pair(pred: torch.Tensor, target: torch.Tensor) -> None:
    if not (torch.is_tensor(pred) and pred.is_floating_point() and pred.dim() == 2):
        raise ValueError(f"pred: expected a floating-point tensor [B, n], got {getattr(pred, 'shape', pred)}")
    if not torch.is_tensor(target) or target.shape != pred.shape:
        raise ValueError(f"target: expected shape {tuple(pred.shape)}, got {getattr(target, 'shape', target)}")
    if pred.shape[0] == 0:
        raise ValueError("pred: empty batch (B = 0)")


def mse_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``(1/B) Σᵢ ‖predᵢ − targetᵢ‖²`` for ``pred, target [B, n]`` (sum over components), in the
    squared units of ``pred``."""
    _check_pair(pred, target)
    return (pred - target).pow(2).sum(dim=1).mean()


def bundle_weighted_loss(pred: torch.Tensor, target: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``(1/B) Σᵢ rᵢᵀ Σᵢ⁻¹ rᵢ`` with ``rᵢ = predᵢ − targetᵢ``.

    ``sigma`` is either the diagonal of each ``Σᵢ`` (variances ``[B, n]``, all > 0) or the full
    matrices ``[B, n, n]`` (symmetric positive definite; solved by Cholesky, never inverted).
    Units: ``sigma`` in the squared units of ``pred``; the loss is dimensionless (module docstring:
    it does not compare with :func:`mse_loss` by value).
    """
    _check_pair(pred, target)
    if not (torch.is_tensor(sigma) and sigma.is_floating_point()):
        raise ValueError("sigma: expected a floating-point tensor [B, n] or [B, n, n]")
    if not bool(torch.isfinite(sigma).all()):
        raise ValueError("sigma: contains NaN or inf")
    r = pred - target
    B, n = pred.shape
    if sigma.shape == (B, n):
        if not bool((sigma > 0).all()):
            raise ValueError(f"sigma: diagonal variances must be > 0; smallest is {sigma.min().item():.3g}")
        return (r.pow(2) / sigma).sum(dim=1).mean()
    if sigma.shape == (B, n, n):
        scale = sigma.abs().amax(dim=(1, 2), keepdim=True)
        asym = (sigma - sigma.transpose(1, 2)).abs() / scale.clamp_min(torch.finfo(sigma.dtype).tiny)
        if not bool((asym <= 1e-5).all()):
            raise ValueError("sigma: covariance matrices must be symmetric")
        L, info = torch.linalg.cholesky_ex(sigma)
        if bool((info != 0).any()):
            bad = int((info != 0).nonzero()[0, 0])
            raise ValueError(f"sigma: covariance of sample {bad} is not positive definite")
        y = torch.linalg.solve_triangular(L, r.unsqueeze(-1), upper=False)
        return y.squeeze(-1).pow(2).sum(dim=1).mean()
    raise ValueError(f"sigma: expected shape {(B, n)} or {(B, n, n)}, got {tuple(sigma.shape)}")


def _mse_ignoring_sigma(pred, target, sigma):
    return mse_loss(pred, target)


#: Training losses by name, all with signature ``(pred, target, sigma) -> scalar``.
LOSSES = {"bundle": bundle_weighted_loss, "mse": _mse_ignoring_sigma}
