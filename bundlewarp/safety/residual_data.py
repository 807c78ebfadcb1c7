"""Samples of the learned model's error in the channels it drives, from measured trajectories:
what the adaptive and the residual-learning baselines fit their corrections to.

``residual_samples`` turns trajectories ``{"z_meas" [T+1, N, d], "u" [T, N, m], "dt"}``
(``collect_transitions``, or a layer's own recorded episodes) into finite-difference targets
(:func:`bundlewarp.training.data.finite_difference_dataset`) and returns, per sample, the state,
the control, the world it came from and the residual ``r = ż_fd − f̂(z, u)`` of the driven
channels (the acceleration part at relative degree 2, every channel at degree 1). The samples
carry no weights, so the trajectories' radii (``z_radius``, where present) are not read; a
non-finite state or control raises, naming the field (nothing is dropped or zeroed).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..training.data import finite_difference_dataset

__all__ = ["ResidualSamples", "residual_samples"]


@dataclass
class ResidualSamples:
    """``z [S, d]``, ``u [S, m]``, ``world [S]`` (long: the trajectory's world index), ``residual
    [S, k]`` (driven channels' units per second)."""

    z: torch.Tensor
    u: torch.Tensor
    world: torch.Tensor
    residual: torch.Tensor


def residual_samples(data: dict, model, first: int, window: int = 10, max_per_world: int | None = None,
                     seed: int = 0) -> ResidualSamples:
    """The :class:`ResidualSamples` of ``data`` under ``model`` (driven channels ``first:``), the
    derivative targets by differences over ``window`` steps (clipped to the trajectory's length),
    at most ``max_per_world`` samples per world (drawn under ``seed``; default all)."""
    for name in ("z_meas", "u"):
        bad = int((~torch.isfinite(data[name])).sum())
        if bad:
            raise ValueError(f"data[{name!r}]: {bad} non-finite entries (NaN or inf); accepted: finite trajectories")
    z_meas, u = data["z_meas"], data["u"]
    steps, n = u.shape[0], u.shape[1]
    window = max(1, min(int(window), steps))
    # zero radii: the samples' weights are not used, and finite data keeps every sample
    ds = finite_difference_dataset(z_meas, torch.zeros_like(z_meas), u, float(data["dt"]), window)
    world = torch.arange(n).repeat(steps + 1 - window)
    if max_per_world is not None:
        g = torch.Generator().manual_seed(seed)
        keep = torch.cat([torch.nonzero(world == w)[:, 0][torch.randperm(int((world == w).sum()), generator=g)
                                                           [:max_per_world]] for w in range(n)])
        world, zs, us, zdot = world[keep], ds.z[keep], ds.u[keep], ds.zdot[keep]
    else:
        zs, us, zdot = ds.z, ds.u, ds.zdot
    dev = next((p.device for p in getattr(model, "parameters", lambda: iter(()))()), zs.device)
    zs, us, zdot = zs.to(dev), us.to(dev), zdot.to(dev)
    with torch.no_grad():
        pred = torch.cat([model(zs[i:i + 8192], us[i:i + 8192]) for i in range(0, len(zs), 8192)])
    return ResidualSamples(zs, us, world.to(dev), (zdot - pred)[:, first:])
