"""The barrier condition of a scene's rows split into the parts that the learning and adaptive
baselines change: the function whose derivative is constrained, its gradient in the channels
the model drives, and the model's drift and input terms.

For each row ``j`` the constrained function is ``h_j = b0_j`` at relative degree 1, or the HOCBF's
``h_j = ψ1_j = ∇_q b0_j·q̇ + α1·b0_j`` at relative degree 2 (``q̇`` read from z, as in
:func:`bundlewarp.mcbf.barrier_rows`). Its time derivative along the learned model is

    ḣ_j(u) = drift_j + A_j·u,     drift_j = ∂h_j/∂z·ż_used(u0) − A_j·u0,   A_j = grad_j·∂f̂_driven/∂u,

with ``ż_used = [q̇, q̈̂(z, u)]`` (degree 2) or ``f̂(z, u)`` (degree 1), the driven channels the
model's acceleration part (degree 2) or every channel (degree 1), and ``grad_j = ∂h_j/∂(driven
channels)`` (``∇_q b0_j`` at degree 2, ``∇_z b0_j`` at degree 1). A correction of the driven
channels by ``e`` changes ḣ_j by exactly ``grad_j·e``: that is where an adaptive parameter
estimate (``adaptive``) or a learned residual (``structured``) enters. The row of the filter is
``ḣ_j(u) + correction_j(u) + α·(h_j − offset_j) ≥ 0`` with ``α = α2`` (degree 2) or ``α1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..mcbf import _as_rows, _lie_terms, _model_jacobians, _world_row_grad

__all__ = ["LieRows", "lie_rows"]


@dataclass
class LieRows:
    """Per world and row, every tensor detached. ``h [N, c]`` the constrained function (b0's units,
    per second at degree 2), ``b0 [N, c]``, ``grad [N, c, k]`` its gradient in the k driven
    channels, ``drift [N, c]`` and ``A [N, c, m]`` (ḣ = drift + A·u on the model, units of h per
    second), ``f [N, k]`` the model's driven channels at ``u0``, ``rate [N, k]`` the state each
    driven channel's damping acts on (q̇ at degree 2, z at degree 1), ``gain`` the class-K gain."""

    h: torch.Tensor
    b0: torch.Tensor
    grad: torch.Tensor
    drift: torch.Tensor
    A: torch.Tensor
    f: torch.Tensor
    rate: torch.Tensor
    gain: float

    def bound(self, extra: torch.Tensor, offset: torch.Tensor | float = 0.0) -> torch.Tensor:
        """``l [N, c]`` of the rows ``A' u ≥ l`` for the condition ``drift + extra + A'·u + gain·(h −
        offset) ≥ 0`` (``extra [N, c]``: the u-free part of a correction)."""
        return -(self.drift + extra + self.gain * (self.h - offset))


def lie_rows(scene, model, z: torch.Tensor, env: torch.Tensor, u0: torch.Tensor, alpha1: float,
             alpha2: float) -> LieRows:
    """The :class:`LieRows` of ``scene.barrier`` on ``model`` at the measured state ``z [N, d]``,
    environment estimate ``env [N, e]`` and linearisation point ``u0 [N, m]`` (gains in 1/s)."""
    spec = scene.spec
    rd, cd = spec.relative_degree, spec.config_dim
    first = cd if rd == 2 else 0
    with torch.enable_grad():
        zz = z.detach().requires_grad_(True)
        b0 = _as_rows(scene.barrier)(zz, env.detach())
        gb = _world_row_grad(zz, create_graph=rd == 2)(b0)                  # [N, c, d]
        h, gz = _lie_terms(b0, gb, zz[:, None, cd:], _world_row_grad(zz, create_graph=False), cd, rd, alpha1)
    h, gz, grad = h.detach(), gz.detach(), (gb[..., :cd] if rd == 2 else gb).detach()
    f, _, ju = _model_jacobians(model, z, u0, first, wrt_z=False)            # [N, k], [N, k, m]
    zdot = torch.cat([z[:, cd:], f], 1) if rd == 2 else f                   # ż_used at u0
    A = torch.einsum("nck,nkm->ncm", grad, ju)
    drift = (gz * zdot[:, None]).sum(-1) - (A * u0[:, None]).sum(-1)
    return LieRows(h=h, b0=b0.detach(), grad=grad, drift=drift, A=A, f=f, rate=z[:, cd:] if rd == 2 else z,
                   gain=alpha2 if rd == 2 else alpha1)
