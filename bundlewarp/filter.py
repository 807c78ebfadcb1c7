"""Batched safety filter: for every world i, the projection QP

    minimise ‖u − u_nom‖²  subject to  A u ≥ l  (c rows),  u_min ≤ u ≤ u_max,

or with a per-input ``scale`` s, ``minimise Σ_j ((u_j − u_nom,j)/s_j)²`` (solved as the first form in
the variable u/s).

Rows with ``l = -inf`` are inactive. When the rows are infeasible together with the box, the world
gets the slack-relaxed problem instead,

    minimise ‖u − u_nom‖² + ρ‖s‖²  subject to  A u + s ≥ l,  s ≥ 0,  u_min ≤ u ≤ u_max,

and its status says so. Backends are chosen by name from :data:`BACKENDS`:

- ``"closed_form"``: exact and vectorised for at most one active row per world. The dual scalar
  λ ≥ 0 gives u(λ) = clip(u_nom + λ a, u_min, u_max); aᵀu(λ) is piecewise linear and nondecreasing,
  so the root of aᵀu(λ) = l is found exactly between sorted breakpoints (slack: aᵀu(λ) + λ/ρ = l).
- ``"proxsuite"``: ProxSuite ``BatchQP`` + ``solve_in_parallel`` with exact settings (duality-gap
  check, tight tolerances), the box stacked into C, reused across calls of one (N, n, c) shape.
  Every result's status and KKT conditions are checked; a world that fails them is re-solved by the
  exact DAQP path (``FilterInfo.exact_fallback``).
- ``"daqp"``: DAQP (dual active set, exact) in a Python loop over worlds: the reference path.
- ``"auto"``: closed form when every world has at most one active row, else ProxSuite.

All backends solve in float64 on a per-world rescaled problem (box centred, widest half-width 1,
rows normalised), which leaves the minimiser unchanged and makes the tolerances scale-free. A world
reported SOLVED satisfies every row to 1e-8 in those units (row norm times box half-width in the
rows' units) and the box exactly; any backend result that does not is reported FAILED. Outputs are
detached: the filter is not differentiable.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Callable

import daqp
import numpy as np
import proxsuite
import torch

__all__ = ["FilterInfo", "SafetyFilter", "BACKENDS", "SOLVED", "SLACK", "FAILED"]

SOLVED, SLACK, FAILED = 0, 1, 2

_ROW_TOL = 1e-8  # accepted row violation in normalised units (row norm 1, widest box half-width 1)
_KKT_TOL = 1e-7  # accepted stationarity / complementarity residual of a ProxSuite result
_DAQP_SETTINGS = {"primal_tol": 1e-12, "dual_tol": 1e-12}
# the slack problem weighs s by ρ against u: with a long row (ρ‖a‖² ~ 1e12) DAQP's default
# singularity test rejects the box-bound + row active set and reports a feasible problem infeasible
_DAQP_SLACK_SETTINGS = {**_DAQP_SETTINGS, "sing_tol": 1e-20}
# beyond ρ‖a‖² ~ 1e11 (rescaled units) even that fails: the active set {box bound, row} is then
# numerically dependent. DAQP then retries with the weight ρ‖a_j‖² of each unit row capped at these
# values in turn; where the box decides the slack (the usual case there) u is unchanged, else it
# moves by O(1/cap) relative to the box size.
_SLACK_WEIGHT_CAPS = (math.inf, 1e8, 1e6)
_PARALLEL_MIN_WORLDS = 64  # below this ProxSuite runs on one thread (PLATFORM.md)


@dataclass
class FilterInfo:
    """Per-world outcome of :meth:`SafetyFilter.solve`; every field is an ``[N]`` tensor on the
    input device.

    status: int8, 0 = SOLVED (rows and box satisfied), 1 = SLACK (rows infeasible together with the
        box; the slack-relaxed problem was solved), 2 = FAILED (no trustworthy solution; ``u`` is
        the backend's best effort, always finite and inside the box).
    solved: bool, ``status == 0``.
    infeasible: bool, rows and box have no common point (slack was needed).
    slack: input dtype, max row violation ``max_j (l_j − a_jᵀu)⁺`` at the returned ``u``, in the
        rows' units (zero up to rounding when solved).
    iterations: int32, solver iterations (0 for the closed form).
    exact_fallback: bool, the world was re-solved by the exact DAQP path because ProxSuite did not
        return a verified optimum (always False for the other backends).
    """

    status: torch.Tensor
    solved: torch.Tensor
    infeasible: torch.Tensor
    slack: torch.Tensor
    iterations: torch.Tensor
    exact_fallback: torch.Tensor


@dataclass
class _Scaled:
    """One batch in the rescaled variable v, u = center + sigma·v (float64, shapes as noted).

    vn [N,n] nominal, lo/hi [N,n] box (widest half-width 1), a_hat [N,c,n] unit rows, l_hat [N,c]
    normalised bounds (-inf: inactive or zero row), a [N,c,n] original rows and b [N,c] = (l −
    a·center)/sigma for the slack problem (a·v + s' ≥ b, s = sigma·s'; -inf: inactive or zero row),
    pre_infeasible [N] bool: infeasibility already certain (a zero row with l > 0, or one row that
    the box alone cannot satisfy).
    """

    center: torch.Tensor
    sigma: torch.Tensor
    vn: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    a_hat: torch.Tensor
    l_hat: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    pre_infeasible: torch.Tensor


def _scale(u_nom, A, l, u_min, u_max) -> _Scaled:
    center = 0.5 * (u_min + u_max)
    sigma = (0.5 * (u_max - u_min)).amax(dim=1, keepdim=True)
    sigma = torch.where(sigma > 0, sigma, torch.ones_like(sigma))
    vn = (u_nom - center) / sigma
    lo, hi = (u_min - center) / sigma, (u_max - center) / sigma
    active = torch.isfinite(l)
    norm = torch.linalg.vector_norm(A, dim=2)
    zero = norm == 0
    b = (l - torch.einsum("icn,in->ic", A, center)) / sigma[:, :1]
    b = torch.where(active, b, torch.full_like(b, -math.inf))
    zero_violated = (zero & active & (b > 0)).any(dim=1)
    b = torch.where(zero, torch.full_like(b, -math.inf), b)
    safe_norm = torch.where(zero, torch.ones_like(norm), norm)
    a_hat = A / safe_norm[..., None]
    l_hat = b / safe_norm
    box_max = torch.maximum(a_hat * lo[:, None, :], a_hat * hi[:, None, :]).sum(dim=2)
    row_unreachable = (box_max < l_hat - 1e-12).any(dim=1)
    return _Scaled(center, sigma, vn, lo, hi, a_hat, l_hat, A, b, zero_violated | row_unreachable)


# ----------------------------------------------------------------------------- closed form


def _one_row_root(vn, a, b, lo, hi, w):
    """Exact λ ≥ 0 of aᵀclip(vn + λa, lo, hi) + wλ = b (λ = 0 when already ≥ b).

    vn, a, lo, hi [N,n]; b [N] (-inf allowed); w [N] ≥ 0 (0: hard row). A world with w = 0 whose
    row is unreachable gets the last breakpoint (caller handles it as infeasible). Returns λ [N].
    """
    safe_a = torch.where(a == 0, torch.ones_like(a), a)
    t1, t2 = (lo - vn) / safe_a, (hi - vn) / safe_a
    t = torch.cat([torch.zeros_like(vn[:, :1]), t1, t2], dim=1)
    t = torch.where(torch.cat([torch.ones_like(a[:, :1], dtype=torch.bool), a != 0, a != 0], 1), t, 0)
    t = t.clamp_min(0).sort(dim=1).values  # [N, 2n+1]
    u_at = torch.minimum(torch.maximum(vn[:, None] + t[..., None] * a[:, None], lo[:, None]), hi[:, None])
    psi = (u_at * a[:, None]).sum(-1) + w[:, None] * t
    psi = torch.cummax(psi, dim=1).values  # remove rounding wiggles; psi is nondecreasing
    k = (psi < b[:, None]).sum(dim=1)  # first breakpoint with psi >= b
    last = t.shape[1] - 1
    k_hi = k.clamp(max=last)
    k_lo = (k - 1).clamp(min=0)
    t_lo = t.gather(1, k_lo[:, None])[:, 0]
    t_hi = t.gather(1, k_hi[:, None])[:, 0]
    # on (t_lo, t_hi) the free set is fixed: solve the linear piece exactly
    t_mid = torch.where(k > last, t_lo + 1.0, 0.5 * (t_lo + t_hi))
    u_mid = vn + t_mid[:, None] * a
    free = (u_mid > lo) & (u_mid < hi)
    fixed_part = torch.where(free, torch.zeros_like(a), a * u_mid.clamp(lo, hi)).sum(1)
    free_part = torch.where(free, a * vn, torch.zeros_like(a)).sum(1)
    slope = torch.where(free, a * a, torch.zeros_like(a)).sum(1) + w
    lam = torch.where(slope > 0, (b - fixed_part - free_part) / torch.where(slope > 0, slope, 1.0), t_hi)
    beyond = torch.where(w > 0, lam.clamp_min(t_lo), t_lo)  # past the last breakpoint only w grows
    lam = torch.where(k > last, beyond, torch.minimum(torch.maximum(lam, t_lo), t_hi))
    return torch.where(k == 0, torch.zeros_like(lam), lam)


def _solve_closed_form(filt: "SafetyFilter", p: _Scaled):
    active = torch.isfinite(p.l_hat) | torch.isfinite(p.b)
    if p.l_hat.shape[1] > 0 and int(active.sum(1).max()) > 1:
        raise ValueError(
            "l: backend 'closed_form' accepts at most one active row (finite l, nonzero a) per world; "
            f"got up to {int(active.sum(1).max())}; use backend 'proxsuite', 'daqp' or 'auto'"
        )
    N, n = p.vn.shape
    if p.l_hat.shape[1] == 0:
        a_hat = a = torch.zeros_like(p.vn)
        l_hat = b = torch.full_like(p.vn[:, 0], -math.inf)
    else:
        j = active.to(torch.int64).argmax(dim=1)[:, None]
        a_hat = p.a_hat.gather(1, j[..., None].expand(N, 1, n))[:, 0]
        a = p.a.gather(1, j[..., None].expand(N, 1, n))[:, 0]
        l_hat, b = p.l_hat.gather(1, j)[:, 0], p.b.gather(1, j)[:, 0]
    box_max = torch.maximum(a_hat * p.lo, a_hat * p.hi).sum(1)
    infeasible = p.pre_infeasible | (box_max < l_hat)
    zero_w = torch.zeros_like(l_hat)
    lam = _one_row_root(p.vn, a_hat, l_hat, p.lo, p.hi, zero_w)
    v_hard = (p.vn + lam[:, None] * a_hat).clamp(p.lo, p.hi)
    w_slack = torch.full_like(l_hat, 1.0 / filt.slack_penalty)
    lam_s = _one_row_root(p.vn, a, b, p.lo, p.hi, w_slack)
    v_slack = (p.vn + lam_s[:, None] * a).clamp(p.lo, p.hi)
    v = torch.where(infeasible[:, None], v_slack, v_hard)
    status = torch.where(infeasible, SLACK, SOLVED).to(torch.int8)
    zeros = torch.zeros(N, dtype=torch.int32, device=v.device)
    return v, status, zeros, torch.zeros(N, dtype=torch.bool, device=v.device)


# ----------------------------------------------------------------------------- DAQP


def _daqp_world(vn, a_hat, l_hat, a, b, lo, hi, rho, known_infeasible):
    """Solve one rescaled world with DAQP (numpy float64). Returns (v [n], status, iterations).

    Coordinates with lo == hi are fixed and eliminated first (DAQP can cycle on equal bounds).
    """
    v = np.clip(vn, lo, hi)
    free = lo < hi
    shift = a_hat[:, ~free] @ lo[~free]
    A_f, vn_f, lo_f, hi_f = np.ascontiguousarray(a_hat[:, free]), vn[free], lo[free], hi[free]
    n = int(free.sum())
    iterations = 0
    if not known_infeasible:
        act = np.isfinite(l_hat)
        m = int(act.sum())
        x, _, flag, info = daqp.solve(
            np.eye(n), -vn_f, np.ascontiguousarray(A_f[act]),
            np.concatenate([hi_f, np.full(m, np.inf)]), np.concatenate([lo_f, l_hat[act] - shift[act]]),
            **_DAQP_SETTINGS,
        )
        iterations = int(info["iterations"])
        if flag == 1:
            v[free] = np.clip(x, lo_f, hi_f)
            return v, SOLVED, iterations
        if flag != -1:  # anything but a certificate of infeasibility: no trustworthy answer
            return v, FAILED, iterations
    # slack rows on the unit rows: â·v + ŝ ≥ l̂ with s' = ‖a‖ŝ, so the weight of ŝ is ρ‖a‖²
    act = np.isfinite(b) & np.isfinite(l_hat)
    m = int(act.sum())
    rows = np.ascontiguousarray(np.hstack([A_f[act], np.eye(m)]))
    bounds = np.concatenate([hi_f, np.full(2 * m, np.inf)]), np.concatenate([lo_f, np.zeros(m), l_hat[act] - shift[act]])
    weight = rho * (a[act] ** 2).sum(1)
    for cap in _SLACK_WEIGHT_CAPS:
        H = np.diag(np.concatenate([np.ones(n), np.minimum(weight, cap)]))
        x, _, flag, info = daqp.solve(H, np.concatenate([-vn_f, np.zeros(m)]), rows, *bounds, **_DAQP_SLACK_SETTINGS)
        iterations += int(info["iterations"])
        if flag == 1:
            v[free] = np.clip(x[:n], lo_f, hi_f)
            return v, SLACK, iterations
    return v, FAILED, iterations


def _numpy(p: _Scaled):
    return [t.detach().cpu().numpy() for t in (p.vn, p.a_hat, p.l_hat, p.a, p.b, p.lo, p.hi, p.pre_infeasible)]


def _daqp_loop(filt, arrays, worlds, v, status, iterations):
    vn, a_hat, l_hat, a, b, lo, hi, pre = arrays
    for i in worlds:
        v[i], status[i], iterations[i] = _daqp_world(
            vn[i], a_hat[i], l_hat[i], a[i], b[i], lo[i], hi[i], filt.slack_penalty, bool(pre[i])
        )


def _from_numpy(p: _Scaled, v, status, iterations, fallback):
    dev = p.vn.device
    return (
        torch.from_numpy(v).to(dev),
        torch.from_numpy(status).to(dev),
        torch.from_numpy(iterations).to(dev),
        torch.from_numpy(fallback).to(dev),
    )


def _solve_daqp(filt: "SafetyFilter", p: _Scaled):
    N, n = p.vn.shape
    v = np.empty((N, n))
    status = np.empty(N, dtype=np.int8)
    iterations = np.zeros(N, dtype=np.int32)
    _daqp_loop(filt, _numpy(p), range(N), v, status, iterations)
    return _from_numpy(p, v, status, iterations, np.zeros(N, dtype=bool))


# ----------------------------------------------------------------------------- ProxSuite


def _proxsuite_settings(s, max_iter: int):
    s.eps_abs = 1e-9
    s.eps_rel = 0.0
    s.check_duality_gap = True
    s.eps_duality_gap_abs = 1e-8
    s.eps_duality_gap_rel = 0.0
    s.eps_primal_inf = 1e-12
    s.max_iter = max_iter


def _solve_proxsuite(filt: "SafetyFilter", p: _Scaled):
    arrays = _numpy(p)
    vn, a_hat, l_hat, _, _, lo, hi, pre = arrays
    N, c, n = a_hat.shape
    # known-infeasible worlds get a trivial problem (no rows) and go to the slack path below
    l_rows = np.where(pre[:, None], -np.inf, l_hat)
    C = np.concatenate([np.where(np.isfinite(l_rows)[..., None], a_hat, 0.0), np.broadcast_to(np.eye(n), (N, n, n))], 1)
    C = np.ascontiguousarray(C)
    lower = np.ascontiguousarray(np.concatenate([l_rows, lo], 1))
    upper = np.ascontiguousarray(np.concatenate([np.full((N, c), np.inf), hi], 1))
    key = (N, n, c)
    fresh = filt._batch_key != key
    if fresh:
        filt._batch, filt._batch_key = proxsuite.proxqp.dense.BatchQP(N), key
        eye = np.eye(n)
        for i in range(N):
            qp = filt._batch.init_qp_in_place(n, 0, c + n)
            _proxsuite_settings(qp.settings, filt.max_iter)
            qp.init(eye, -vn[i], None, None, C[i], lower[i], upper[i])
    else:
        for i in range(N):
            filt._batch.get(i).update(g=-vn[i], C=C[i], l=lower[i], u=upper[i])
    # the process's thread budget (torch follows OMP_NUM_THREADS): OpenMP threads spinning on a
    # core another process needs stalled a contended run 10-20x
    cores = min(len(os.sched_getaffinity(0)), torch.get_num_threads())
    threads = filt.num_threads or (1 if N < _PARALLEL_MIN_WORLDS else cores)
    proxsuite.proxqp.dense.solve_in_parallel(filt._batch, threads)
    x = np.empty((N, n))
    z = np.empty((N, c + n))
    ok = np.empty(N, dtype=bool)
    iterations = np.empty(N, dtype=np.int32)
    solved = proxsuite.proxqp.PROXQP_SOLVED
    for i in range(N):
        r = filt._batch.get(i).results
        x[i], z[i], ok[i], iterations[i] = r.x, r.z, r.info.status == solved, r.info.iter
    ok &= ~pre & _kkt_ok(x, z, vn, C, lower, upper)
    v = np.clip(x, lo, hi)
    status = np.zeros(N, dtype=np.int8)
    redo = np.flatnonzero(~ok)
    _daqp_loop(filt, arrays, redo, v, status, iterations)
    fallback = ~ok & ~pre  # known-infeasible worlds were never ProxSuite's to solve
    return _from_numpy(p, v, status, iterations, fallback)


def _kkt_ok(x, z, vn, C, lower, upper):
    """KKT check of ProxSuite results for min ½‖x − vn‖², lower ≤ Cx ≤ upper (z < 0: lower active)."""
    stationarity = np.abs(x - vn + np.einsum("imn,im->in", C, z)).max(1)
    Cx = np.einsum("imn,in->im", C, x)
    primal = np.maximum(lower - Cx, Cx - upper).max(1)
    # a multiplier on an infinite bound must vanish: measure it against a unit distance there
    dist_lo = np.where(np.isfinite(lower), Cx - np.where(np.isfinite(lower), lower, 0.0), 1.0)
    dist_hi = np.where(np.isfinite(upper), np.where(np.isfinite(upper), upper, 0.0) - Cx, 1.0)
    complementarity = np.maximum(np.maximum(-z, 0) * np.abs(dist_lo), np.maximum(z, 0) * np.abs(dist_hi)).max(1)
    finite = np.isfinite(x).all(1) & np.isfinite(z).all(1)
    return finite & (stationarity <= _KKT_TOL) & (primal <= _ROW_TOL) & (complementarity <= _KKT_TOL)


# ----------------------------------------------------------------------------- registry


def _solve_auto(filt: "SafetyFilter", p: _Scaled):
    active = torch.isfinite(p.l_hat) | torch.isfinite(p.b)
    if p.l_hat.shape[1] == 0 or int(active.sum(1).max()) <= 1:
        return _solve_closed_form(filt, p)
    return _solve_proxsuite(filt, p)


BACKENDS: dict[str, Callable] = {
    "proxsuite": _solve_proxsuite,
    "closed_form": _solve_closed_form,
    "daqp": _solve_daqp,
    "auto": _solve_auto,
}


# ----------------------------------------------------------------------------- public class


def _check(u_nom, A, l, u_min, u_max):
    named = {"u_nom": u_nom, "A": A, "l": l, "u_min": u_min, "u_max": u_max}
    for name, t in named.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if u_nom.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"u_nom: dtype must be torch.float32 or torch.float64, got {u_nom.dtype}")
    for name, t in named.items():
        if t.dtype != u_nom.dtype:
            raise ValueError(f"{name}: dtype {t.dtype} differs from u_nom's {u_nom.dtype}; use one dtype")
        if t.device != u_nom.device:
            raise ValueError(f"{name}: device {t.device} differs from u_nom's {u_nom.device}; use one device")
    if u_nom.dim() != 2:
        raise ValueError(f"u_nom: expected shape [N, n], got {tuple(u_nom.shape)}")
    N, n = u_nom.shape
    if n < 1:
        raise ValueError("u_nom: need n >= 1 controls")
    if A.dim() != 3 or A.shape[0] != N or A.shape[2] != n:
        raise ValueError(f"A: expected shape [N={N}, c, n={n}], got {tuple(A.shape)}")
    c = A.shape[1]
    if tuple(l.shape) != (N, c):
        raise ValueError(f"l: expected shape [N={N}, c={c}], got {tuple(l.shape)}")
    bounds = []
    for name, t in (("u_min", u_min), ("u_max", u_max)):
        if tuple(t.shape) not in ((n,), (N, n)):
            raise ValueError(f"{name}: expected shape [n={n}] or [N={N}, n={n}], got {tuple(t.shape)}")
        bounds.append(t.expand(N, n))
    for name, t in (("u_nom", u_nom), ("A", A), ("u_min", u_min), ("u_max", u_max)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name}: must be finite (no NaN or inf)")
    if torch.isnan(l).any() or (l == math.inf).any():
        raise ValueError("l: must be finite or -inf (an inactive row); got NaN or +inf")
    if (bounds[0] > bounds[1]).any():
        raise ValueError("u_min, u_max: need u_min <= u_max elementwise")
    return bounds


def _check_scale(scale, u_nom) -> torch.Tensor:
    """``scale`` as ``[N, n]`` in u_nom's dtype and device, or a ValueError naming the problem."""
    N, n = u_nom.shape
    if not isinstance(scale, torch.Tensor) or scale.dtype != u_nom.dtype or scale.device != u_nom.device:
        raise ValueError(f"scale: expected a torch.Tensor of u_nom's dtype {u_nom.dtype} on {u_nom.device}")
    if tuple(scale.shape) not in ((n,), (N, n)):
        raise ValueError(f"scale: expected shape [n={n}] or [N={N}, n={n}], got {tuple(scale.shape)}")
    if not (torch.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError("scale: must be finite and > 0")
    return scale.expand(N, n)


def _row_gap(A, l, u) -> torch.Tensor:
    """``[N]``: the largest row violation ``max_j (l_j − a_jᵀu)⁺`` (0 without active rows)."""
    gap = torch.where(torch.isfinite(l), l - torch.einsum("icn,in->ic", A, u), torch.zeros_like(l))
    return gap.clamp_min(0).amax(1) if gap.shape[1] else torch.zeros(u.shape[0], dtype=u.dtype, device=u.device)


class SafetyFilter:
    """Batched projection of nominal controls onto ``{u : A u ≥ l, u_min ≤ u ≤ u_max}``.

    backend: a key of :data:`BACKENDS` ("auto", "proxsuite", "closed_form", "daqp").
    slack_penalty: ρ > 0 of the slack-relaxed problem used for infeasible worlds.
    num_threads: ProxSuite threads; None: 1 below 64 worlds, else the process's thread budget
        (the available cores, capped by ``torch.get_num_threads()``, which follows OMP_NUM_THREADS).
    max_iter: ProxSuite iteration cap per QP (a world that hits it is re-solved exactly by DAQP).
    """

    def __init__(self, backend: str = "auto", slack_penalty: float = 1e6, num_threads: int | None = None,
                 max_iter: int = 100):
        if backend not in BACKENDS:
            raise ValueError(f"backend: unknown {backend!r}; accepted: {sorted(BACKENDS)}")
        if not (isinstance(slack_penalty, (int, float)) and math.isfinite(slack_penalty) and slack_penalty > 0):
            raise ValueError(f"slack_penalty: must be a finite number > 0, got {slack_penalty!r}")
        if num_threads is not None and (not isinstance(num_threads, int) or num_threads < 1):
            raise ValueError(f"num_threads: must be None or an int >= 1, got {num_threads!r}")
        if not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter: must be an int >= 1, got {max_iter!r}")
        self.backend = backend
        self.slack_penalty = float(slack_penalty)
        self.num_threads = num_threads
        self.max_iter = max_iter
        self._batch = None
        self._batch_key = None

    def solve(self, u_nom, A, l, u_min, u_max, scale=None) -> tuple[torch.Tensor, FilterInfo]:
        """Filter a batch. u_nom [N,n], A [N,c,n], l [N,c] (-inf: inactive row), u_min/u_max [n] or
        [N,n], all one float dtype and device; scale [n] or [N,n] > 0 (optional): the unit of each
        input's change in the objective. Returns u [N,n] (input dtype) and a :class:`FilterInfo`.
        """
        lo, hi = _check(u_nom, A, l, u_min, u_max)
        if scale is not None:
            s = _check_scale(scale, u_nom)
            u, info = self.solve(u_nom / s, A * s[:, None, :], l, lo / s, hi / s)
            return torch.minimum(torch.maximum(u * s, lo), hi), info  # the box exactly, after rounding u·s
        dtype = u_nom.dtype
        f64 = [t.detach().to(torch.float64) for t in (u_nom, A, l, lo, hi)]
        u_nom64, A64, l64, lo64, hi64 = f64
        N = u_nom.shape[0]
        dev = u_nom.device
        if N == 0:
            empty = torch.zeros(0, device=dev)
            return u_nom.detach().clone(), FilterInfo(
                empty.to(torch.int8), empty.bool(), empty.bool(), empty.to(dtype), empty.to(torch.int32), empty.bool()
            )
        p = _scale(u_nom64, A64, l64, lo64, hi64)
        v, status, iterations, fallback = BACKENDS[self.backend](self, p)
        u64 = torch.minimum(torch.maximum(p.center + p.sigma * v, lo64), hi64)
        # truthfulness guard: SOLVED must satisfy every row to tolerance
        residual = torch.einsum("icn,in->ic", p.a_hat, (u64 - p.center) / p.sigma) - p.l_hat
        worst = torch.where(torch.isfinite(p.l_hat), -residual, torch.zeros_like(residual))
        worst = worst.amax(1) if worst.shape[1] else torch.zeros(N, dtype=torch.float64, device=dev)
        status = torch.where((status == SOLVED) & (worst > _ROW_TOL), FAILED, status).to(torch.int8)
        u = u64.to(dtype)
        slack = _row_gap(A64, l64, u.to(torch.float64))
        info = FilterInfo(
            status=status,
            solved=status == SOLVED,
            infeasible=status == SLACK,
            slack=slack.to(dtype),
            iterations=iterations.to(torch.int32),
            exact_fallback=fallback,
        )
        return u, info
