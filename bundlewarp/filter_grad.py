"""Exact gradients of the safety filter's solution by implicit differentiation on its active set.

At the filter's certified solution ``u*`` of (in the variable ``w = u/s``, ``b_j = a_j ⊙ s``)

    minimise ‖w − w_nom‖²  s.t.  b_j·w ≥ l_j,  lo ≤ w ≤ hi,

the active set (rows on their bound, coordinates on a box bound) fixes the solution map near the
inputs: with ``F`` the box-fixed coordinates (``w_F`` their bound) and ``S`` the active rows
restricted to the free coordinates (unit rows ``b̂_j = b_j/‖b_j‖``, linearly independent),

    w_free = w_nom,free + Ĝᵀ μ,   (Ĝ Ĝᵀ) μ = l̂_S − Ĝ w_nom,free − B̂_{S,F} w_F,

and for the slack problem ``min ‖w − w_nom‖² + ρ Σ_j max(0, l̂_j − b̂_j·w)²`` (the filter's
documented form, σ drops out in these units) with ``V`` the violated rows,

    (I + ρ B̂_Vᵀ B̂_V)_free w_free = w_nom,free + ρ B̂_Vᵀ (l̂_V − B̂_{V,F} w_F).

These are closed forms in every input, so torch's autograd through them gives the exact
derivative of ``u*`` with respect to ``u_nom``, ``A``, ``l``, ``u_min``, ``u_max`` and ``scale``
wherever the active set is locally constant (strict complementarity; at a degenerate point it is
one of the one-sided derivatives). The returned tensor carries the solver's own value (the
closed form only supplies the gradient) and each world's formula is checked to reproduce that
value; a world that does not (or whose status is FAILED) gets no gradient and is flagged.
"""

from __future__ import annotations

import torch

__all__ = ["attach_gradient"]

_ACTIVE_TOL = {torch.float64: 1e-9, torch.float32: 1e-5}  # gap of an active row / bound, rescaled units
_REPRO_TOL = {torch.float64: 1e-7, torch.float32: 1e-4}  # closed form vs solver, rescaled units
_INDEP_TOL = 1e-9  # a unit row whose part outside the span of the earlier active rows is below this is dependent


def _unit_rows(B: torch.Tensor, l: torch.Tensor):
    """Unit rows ``b̂ [N,c,n]``, bounds ``l̂ [N,c]`` and the live mask ``[N,c]`` (finite l, nonzero
    row), computed safely (divided by max |b| before the norm); dead rows are zeros, never NaN."""
    big = B.detach().abs().amax(-1)
    live = torch.isfinite(l) & (big > 0) & torch.isfinite(big)
    big = torch.where(live, big, torch.ones_like(big))
    Bs = torch.where(live[..., None], B, torch.zeros_like(B)) / big[..., None]
    norm = Bs.norm(dim=-1)  # >= 1 on live rows
    norm = torch.where(live, norm, torch.ones_like(norm))
    l_safe = torch.where(live, l, torch.zeros_like(l))
    return Bs / norm[..., None], l_safe / (big * norm), live


def _independent(G: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """The rows of ``G [N,c,n]`` marked in ``S [N,c]`` less those in the span of the earlier kept
    ones (batched modified Gram–Schmidt over the c rows, detached). Returns a mask ``[N,c]``."""
    N, c, n = G.shape
    Q = torch.zeros(N, 0, n, dtype=G.dtype, device=G.device)
    keep = torch.zeros_like(S)
    for j in range(c):
        g = G[:, j]
        r = g
        for _ in range(2):  # orthogonalised twice: once leaves ~eps/‖residual‖ of a near-parallel earlier row
            r = r - (Q.transpose(1, 2) @ (Q @ r[..., None]))[..., 0]
        rn = r.norm(dim=-1)
        ok = S[:, j] & (rn > _INDEP_TOL * G[:, j].norm(dim=-1).clamp_min(1e-300))
        keep[:, j] = ok
        q = torch.where(ok[:, None], r / rn.clamp_min(1e-300)[:, None], torch.zeros_like(r))
        Q = torch.cat([Q, q[:, None]], 1)
    return keep


def attach_gradient(u: torch.Tensor, status: torch.Tensor, u_nom, A, l, u_min, u_max, scale, rho: float,
                    solved: int = 0, slack: int = 1, u_ref: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``u [N,n]`` (the filter's solution, detached) as a tensor with the same values and the exact
    active-set gradient with respect to the inputs of :meth:`bundlewarp.filter.SafetyFilter.solve`
    (any of which may require grad). ``status [N]``: the filter's (``solved``/``slack`` codes).
    ``u_ref [N,n]`` float64 (optional): the solver's solution before the cast to ``u``'s dtype; the
    active set is then read from it (a float32 ``u`` cannot tell a row violated by 1e-7 of the box,
    which a slack optimum with ρ = 1e6 weighs at O(1), from a satisfied one).

    Returns ``(u_out [N,n], exact [N] bool)``: ``exact`` marks worlds whose gradient is the
    closed form above (their status SOLVED or SLACK and the closed form reproduces ``u``); the
    other worlds' ``u_out`` is constant (zero gradient)."""
    dtype = u.dtype
    f64 = torch.float64
    N, n = u.shape
    c = A.shape[1]
    s = torch.ones(n, dtype=f64, device=u.device) if scale is None else scale.to(f64)
    wn = u_nom.to(f64) / s
    lo = (u_min.to(f64) / s).expand(N, n)
    hi = (u_max.to(f64) / s).expand(N, n)
    Bh, lh, live = _unit_rows(A.to(f64) * s[..., None, :], l.to(f64))
    with torch.no_grad():
        w = (u if u_ref is None else u_ref).to(f64) / s.detach()
        sigma = (0.5 * (hi - lo)).amax(-1, keepdim=True).clamp_min(1e-300)
        # a float32 u's hard rows sit on rows tightened by its rounding: the looser tolerance there
        exact_in = _ACTIVE_TOL[f64 if u_ref is not None else dtype]
        tol = exact_in * sigma
        gap = torch.where(live, (Bh * w[:, None]).sum(-1) - lh, torch.full_like(lh, torch.inf)) / sigma
        at_lo = w <= lo + tol
        at_hi = (w >= hi - tol) & ~at_lo
        fixed = at_lo | at_hi
        hard = status == solved
        soft = status == slack
        rows_on = torch.where(hard[:, None], gap.abs() <= _ACTIVE_TOL[dtype], gap < -exact_in) & live
        free = (~fixed).to(f64)
        S = _independent(Bh.detach() * free[:, None], rows_on & hard[:, None]) | (rows_on & soft[:, None])
    w_fix = torch.where(at_lo, lo, hi)
    Gf = Bh * free[:, None] * S[..., None].to(f64)  # active (or violated) rows on the free coordinates
    r = torch.where(S, lh - (Bh * torch.where(fixed, w_fix, torch.zeros_like(w_fix))[:, None]).sum(-1),
                    torch.zeros_like(lh))
    eye = torch.eye(n, dtype=f64, device=u.device)
    # hard: (Ĝ Ĝᵀ + I on the rows not in S) μ = r − Ĝ w_nom;  w_free = w_nom + Ĝᵀ μ (Ĝ: the hard
    # worlds' independent active rows; a slack world's violated rows may be dependent, so not here)
    Gh = Gf * hard[:, None, None].to(f64)
    gram = Gh @ Gh.transpose(1, 2) + torch.diag_embed((~(S & hard[:, None])).to(f64))
    with torch.no_grad():  # a world whose Gram is numerically singular gets the identity (and no gradient)
        singular = torch.linalg.cholesky_ex(gram.detach())[1] != 0
    gram = torch.where(singular[:, None, None], torch.eye(c, dtype=f64, device=u.device), gram)
    mu = torch.linalg.solve(gram, (r - (Gh * wn[:, None]).sum(-1))[..., None])[..., 0]
    w_hard = wn + (Gh * mu[..., None]).sum(1)
    # slack: (I + ρ Ĝᵀ Ĝ) w_free = w_nom + ρ Ĝᵀ r  (fixed coordinates: identity rows, overwritten)
    H = eye + rho * Gf.transpose(1, 2) @ Gf
    w_soft = torch.linalg.solve(H, (wn + rho * (Gf * r[..., None]).sum(1))[..., None])[..., 0]
    w_expr = torch.where(fixed, w_fix, torch.where(soft[:, None], w_soft, w_hard))
    u_expr = w_expr * s
    with torch.no_grad():
        far = wn.abs().amax(-1, keepdim=True).div(sigma).clamp_min(1.0)
        err = ((u_expr.detach() - w * s) / s).abs().amax(-1, keepdim=True) / sigma
        exact = ((hard & ~singular) | soft) & (err <= _REPRO_TOL[dtype] * far)[:, 0] & torch.isfinite(u_expr).all(-1)
    u_expr = torch.where(exact[:, None], u_expr, u.detach().to(f64))  # others: constant, no gradient
    return u.detach() + (u_expr - u_expr.detach()).to(dtype), exact
