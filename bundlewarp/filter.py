"""Batched safety filter: for every world i, the projection QP

    minimise ‖u − u_nom‖²  subject to  A u ≥ l  (c rows),  u_min ≤ u ≤ u_max,

or with a per-input ``scale`` s, ``minimise Σ_j ((u_j − u_nom,j)/s_j)²`` (solved as the first form in
the variable w = u/s).

Rows with ``l = -inf`` are inactive. Every backend solves in float64 on a per-world rescaled problem
(w = center + σ v: box centred, widest half-width 1; rows of unit norm â_j = a_j/‖a_j‖, computed
safely by dividing by max |a_j| first, l̂_j the matching bound), which leaves the minimiser unchanged
and makes the tolerances scale-free. When the rows are infeasible together with the box, the world
gets the slack problem instead, with its status saying so:

    minimise ‖v − v_nom‖² + ρ Σ_j max(0, l̂_j − â_j·v)²  over the box,

i.e. ρ weighs each row's violation in units of the box (distance of u from the row's half-space
over the widest box half-width), the same for every row whatever its length (ρ = ``slack_penalty``).

Backends are chosen by name from :data:`BACKENDS`:

- ``"qp_kernel"``: the batched Warp kernel of :mod:`bundlewarp.kernels.qp` (Goldfarb–Idnani dual
  active set, one QP per thread, n ≤ 16 controls and c ≤ 16 rows); every world ends with an exact
  KKT certificate (and a Farkas certificate of infeasibility before slack); a world whose
  certificate fails is re-solved by DAQP (``FilterInfo.exact_fallback``).
- ``"closed_form"``: exact and vectorised for at most one active row per world. The dual scalar
  λ ≥ 0 gives v(λ) = clip(v_nom + λ â, lo, hi); â·v(λ) is piecewise linear and nondecreasing, so the
  root of â·v(λ) = l̂ is found exactly between sorted breakpoints (slack: â·v(λ) + λ/ρ = l̂).
- ``"proxsuite"``: ProxSuite ``BatchQP`` + ``solve_in_parallel`` with exact settings, any size: the
  box stacked into C, the batch kept per (N, n, c) shape and warm-started from each world's previous
  solution. Each result is polished by an exact re-solve on its active set and accepted only with a
  KKT certificate; a world that fails is re-solved by DAQP (``FilterInfo.exact_fallback``).
- ``"daqp"``: DAQP (dual active set, exact) in a Python loop over worlds: the reference path.
- ``"auto"``: ``qp_kernel`` where it applies (n ≤ 16, c ≤ 16), else ``proxsuite``.

A world reported SOLVED satisfies every row to 1e-8 in rescaled units (row norm 1, widest box
half-width 1) at the returned u, checked after the cast to the output dtype (float32 outputs are
solved against rows tightened by their rounding), and the box exactly; any result that does not is
reported FAILED. Every output is finite. The optimum is exact to the rounding of the inputs:
a nominal far outside the box (|v_nom| ≫ 1) costs |v_nom|·1e-16 of accuracy.

Gradients: by default the outputs are detached. ``solve(..., differentiable=True)`` returns the
same ``u`` carrying the exact derivative with respect to every input that requires grad, by
implicit differentiation of the KKT system on the solution's active set
(:mod:`bundlewarp.filter_grad`; the slack optimum likewise on its violated rows), with
``FilterInfo.exact_grad`` marking the worlds it covers (FAILED worlds, or a world whose
active-set formula does not reproduce its solution, get a zero gradient and False).
"""

from __future__ import annotations

import ctypes
import math
import os
from dataclasses import dataclass
from typing import Callable

import daqp
import numpy as np
import proxsuite
import torch
import warp as wp

from .filter_grad import attach_gradient
from .kernels import qp as qpk

__all__ = ["FilterInfo", "SafetyFilter", "BACKENDS", "SOLVED", "SLACK", "FAILED"]

SOLVED, SLACK, FAILED = 0, 1, 2
_REDO = 3  # a backend's world without a verified optimum: re-solved by DAQP

_ROW_TOL = 1e-8  # accepted row violation in rescaled units (row norm 1, widest box half-width 1)
_DAQP_SETTINGS = {"primal_tol": 1e-12, "dual_tol": 1e-12}
_POLISH_TOL = 1e-11  # primal / dual residual accepted from a polished ProxSuite result (rescaled units)
_DUAL_TOL, _ACTIVE_TOL = 1e-10, 1e-6  # ProxSuite's active set: |z| above, gap below (rescaled units)
_PARALLEL_MIN_WORLDS = 64  # below this ProxSuite runs on one thread (PLATFORM.md)
_CACHED_SHAPES = 8  # workspaces / ProxSuite batches kept per filter, one per (N, n, c) shape


@dataclass
class FilterInfo:
    """Per-world outcome of :meth:`SafetyFilter.solve`; every field is an ``[N]`` tensor on the
    input device.

    status: int8, 0 = SOLVED (rows and box satisfied), 1 = SLACK (rows infeasible together with the
        box; the slack problem was solved), 2 = FAILED (no trustworthy solution; ``u`` is the
        backend's best effort, always finite and inside the box).
    solved: bool, ``status == 0``.
    infeasible: bool, ``status == 1``: rows and box have no common point (slack was needed).
    slack: input dtype, max row violation ``max_j (l_j − a_jᵀu)⁺`` at the returned ``u``, in the
        rows' units (zero up to rounding when solved).
    iterations: int32, solver iterations (0 for the closed form).
    exact_fallback: bool, the world was re-solved by the exact DAQP path because the backend did not
        return a certified optimum (always False for ``daqp`` and ``closed_form``).
    exact_grad: bool, with ``differentiable=True`` only (else None): ``u`` of this world carries the
        exact active-set gradient (False: FAILED, or the formula did not reproduce ``u``; zero gradient).
    """

    status: torch.Tensor
    solved: torch.Tensor
    infeasible: torch.Tensor
    slack: torch.Tensor
    iterations: torch.Tensor
    exact_fallback: torch.Tensor
    exact_grad: torch.Tensor | None = None


@dataclass
class _Scaled:
    """One batch in rescaled units (float64 views into the workspace): vn [N,n] nominal, lo/hi
    [N,n] box (widest half-width 1), a_hat [N,c,n] unit rows, l_hat [N,c] bounds (-inf: inactive or
    zero row; for float32 outputs tightened by the rounding of u), pre_infeasible [N] bool (a zero
    row with l > 0, or a row the box alone cannot meet)."""

    vn: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    a_hat: torch.Tensor
    l_hat: torch.Tensor
    pre_infeasible: torch.Tensor


class _Workspace:
    """Warp arrays of one (N, n, c, device) shape, aliased by torch tensors, with the recorded
    kernel launches (so a call costs a few copies and one launch, no allocation beyond outputs)."""

    def __init__(self, N: int, n: int, c: int, device: torch.device):
        wp.init()
        K = n + c
        f64 = dict(dtype=torch.float64, device=device)
        t = self.t = {
            "u_nom": torch.zeros(N, n, **f64), "A": torch.zeros(N, c, n, **f64), "l": torch.zeros(N, c, **f64),
            "u_min": torch.zeros(N, n, **f64), "u_max": torch.zeros(N, n, **f64), "scale": torch.ones(N, n, **f64),
            "center": torch.zeros(N, n, **f64), "sigma": torch.zeros(N, **f64), "x0": torch.zeros(N, K, **f64),
            "lo": torch.zeros(N, n, **f64), "hi": torch.zeros(N, n, **f64), "ah": torch.zeros(N, c, n, **f64),
            "lh": torch.zeros(N, c, **f64), "lt": torch.zeros(N, c, **f64), "x": torch.zeros(N, K, **f64),
            "J": torch.zeros(N, K, K, **f64), "R": torch.zeros(N, K, K, **f64),
            "act": torch.zeros(N, K, dtype=torch.int32, device=device), "lam": torch.zeros(N, K, **f64),
            "d": torch.zeros(N, K, **f64), "z": torch.zeros(N, K, **f64), "r": torch.zeros(N, K, **f64),
            "info": torch.zeros(N, 4, dtype=torch.int32, device=device), "v": torch.zeros(N, K, **f64),
            "prestatus": torch.zeros(N, dtype=torch.int32, device=device),
            "pre": torch.zeros(N, dtype=torch.int32, device=device),
            "bad": torch.zeros(1, dtype=torch.int32, device=device), "redo": torch.zeros(1, dtype=torch.int32, device=device),
        }
        # the outputs packed in three buffers (u_out | slack, status | solved | infeasible, iterations)
        self.fout = torch.zeros(N * n + N, **f64)
        self.bout = torch.zeros(3 * N, dtype=torch.int8, device=device)
        t["iterations"] = torch.zeros(N, dtype=torch.int32, device=device)
        t["u_out"], t["slack"] = self.fout[: N * n].view(N, n), self.fout[N * n:]
        t["status"] = self.bout[:N]
        t["solved"], t["infeasible"] = self.bout[N: 2 * N].view(torch.bool), self.bout[2 * N:].view(torch.bool)
        w = {k: wp.from_torch(v) for k, v in t.items()}
        t["no_fallback"] = torch.zeros(N, dtype=torch.bool, device=device)
        self.w = w  # keeps the Warp arrays alive for the recorded launches
        dev = str(device)
        cpu = device.type == "cpu"
        self.counters = t["bad"].numpy() if cpu else None
        self.redo_count = t["redo"].numpy() if cpu else None
        # CPU: raw pointers and sizes of the float64 inputs, for one memmove per contiguous input
        self.dst = {k: (t[k].data_ptr(), t[k].numel(), 8 * t[k].numel())
                    for k in ("u_nom", "A", "l", "u_min", "u_max", "scale")} if cpu else None
        self.host = (self.fout.numpy(), self.bout.numpy(), t["iterations"].numpy(),
                     t["no_fallback"].numpy()) if cpu else None
        batch = qpk.Batch()
        for k, arr in w.items():
            setattr(batch, k, arr)
        self.solve = wp.launch(qpk.solve_kernel, dim=N, device=dev, record_cmd=True,
                               inputs=[n, c, 1.0, 0, 10 * (2 * c + 2 * n) + 20, batch])
        self.rescale = wp.launch(qpk.rescale_kernel, dim=N, device=dev, record_cmd=True, inputs=[n, c, 0, batch])
        self.finish = wp.launch(qpk.finish_kernel, dim=N, device=dev, record_cmd=True, inputs=[n, c, 0, batch])
        self._bind_invokers()
        self.params = (1.0, 0)  # (rho, out_f32) the recorded launches hold
        self.scaled_input = False  # whether "scale" holds a caller's scale (else ones)
        self.n, self.c, self.N = n, c, N
        self.raw = ()

    def set_params(self, rho: float, out_f32: int):
        if self.params != (rho, out_f32):
            self.solve.set_param_at_index(2, rho)
            self.solve.set_param_at_index(3, out_f32)
            self.finish.set_param_at_index(2, out_f32)
            self.rescale.set_param_at_index(2, out_f32)
            self._bind_invokers()
            self.params = (rho, out_f32)

    def _bind_invokers(self):
        """The fast CPU launchers of the recorded launches (``qp.cpu_invoker``): rebuilt whenever a
        recorded launch's parameters change."""
        self.run_solve, self.run_rescale, self.run_finish = (qpk.cpu_invoker(cmd) for cmd in (
            self.solve, self.rescale, self.finish))

    def load(self, u_nom, A, l, u_min, u_max, scale):
        """Copy one batch in (float64, boxes broadcast to [N,n]) and zero the counters: on CPU one
        memmove per contiguous float64 input of the workspace's size, else a (broadcasting,
        converting) copy."""
        self.raw = (u_nom, A, l, u_min, u_max, scale)
        t, dst = self.t, self.dst
        inputs = (("u_nom", u_nom), ("A", A), ("l", l), ("u_min", u_min), ("u_max", u_max))
        if scale is not None:
            inputs += (("scale", scale),)
        for name, x in inputs:
            if dst is not None and x.dtype is torch.float64 and x.is_contiguous():
                ptr, numel, nbytes = dst[name]
                if x.numel() == numel:
                    ctypes.memmove(ptr, x.data_ptr(), nbytes)
                    continue
            t[name].copy_(x.detach() if x.requires_grad else x)
        if scale is not None:
            self.scaled_input = True
        elif self.scaled_input:
            t["scale"].fill_(1.0)
            self.scaled_input = False
        if self.counters is not None:
            self.counters[0] = 0
            self.redo_count[0] = 0
        else:
            t["bad"].zero_()
            t["redo"].zero_()

    def counts(self) -> tuple[int, int]:
        """(invalid-input worlds, worlds to re-solve) of the last launch (a host sync on CUDA)."""
        if self.counters is not None:
            return int(self.counters[0]), int(self.redo_count[0])
        return int(self.t["bad"][0]), int(self.t["redo"][0])

    def check_input(self):
        """Raise the ValueError naming the invalid input if the last launch counted one."""
        if self.counts()[0]:
            _check_values(*self.raw)

    def scaled(self) -> _Scaled:
        t, n = self.t, self.n
        return _Scaled(t["x0"][:, :n], t["lo"], t["hi"], t["ah"], t["lt"], t["pre"] == 1)

    def rescaled(self) -> _Scaled:
        """Run the rescaling kernel alone (for the torch / numpy backends) and return its views."""
        self.run_rescale()
        self.check_input()
        return self.scaled()

    def outputs(self, dtype: torch.dtype, fallback: torch.Tensor | None) -> tuple[torch.Tensor, "FilterInfo"]:
        """Fresh copies of the outputs: u [N,n] and a FilterInfo (float32 outputs were rounded in
        the kernel; the float64 buffer is cast and copied in one step); fallback [N] bool, or None
        for no world re-solved. On CPU the packed buffers are copied by numpy and wrapped (a torch
        clone per field costs twice as much at N = 1)."""
        N, n = self.N, self.n
        if self.host is not None:
            fout = self.host[0].astype(np.float64 if dtype is torch.float64 else np.float32)  # one copy, cast
            bout, iterations, no_fallback = (a.copy() for a in self.host[1:])
            u, slack = fout[: N * n].reshape(N, n), fout[N * n:]
            flags = bout[N:].view(np.bool_)
            info = FilterInfo(
                status=torch.from_numpy(bout[:N]), solved=torch.from_numpy(flags[:N]),
                infeasible=torch.from_numpy(flags[N:]), slack=torch.from_numpy(slack),
                iterations=torch.from_numpy(iterations),
                exact_fallback=torch.from_numpy(no_fallback) if fallback is None else fallback)
            return torch.from_numpy(u), info
        fout, bout = self.fout.to(dtype, copy=True), self.bout.clone()  # one copy, cast
        u, slack = fout[: N * n].view(N, n), fout[N * n:]
        flags = bout[N:].view(torch.bool)
        info = FilterInfo(status=bout[:N], solved=flags[:N], infeasible=flags[N:], slack=slack,
                          iterations=self.t["iterations"].clone(),
                          exact_fallback=self.t["no_fallback"].clone() if fallback is None else fallback)
        return u, info

    def store(self, v, status, iterations):
        """A backend's rescaled solution v [N,n], status [N] and iterations into the outputs."""
        t = self.t
        t["v"][:, : self.n].copy_(v)
        t["prestatus"].copy_(status)
        t["iterations"].copy_(iterations)
        self.run_finish()

    def redo_by_daqp(self, filt: "SafetyFilter") -> torch.Tensor:
        """Re-solve the worlds marked REDO with DAQP; returns their mask [N] bool."""
        t = self.t
        redo = t["prestatus"] == _REDO
        worlds = torch.nonzero(redo).flatten().tolist()
        v, status, iterations = _daqp_loop(filt, self.scaled(), worlds)
        idx = torch.tensor(worlds, dtype=torch.int64, device=redo.device)
        t["v"][idx, : self.n] = torch.from_numpy(v).to(redo.device)
        t["prestatus"][idx] = torch.from_numpy(status).to(redo.device)
        t["iterations"][idx] += torch.from_numpy(iterations).to(redo.device)
        self.run_finish()
        return redo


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


def _solve_closed_form(filt: "SafetyFilter", ws: _Workspace):
    p = ws.rescaled()
    active = torch.isfinite(p.l_hat)
    N, c, n = p.a_hat.shape
    if c > 0 and int(active.sum(1).max()) > 1:
        raise ValueError(
            "l: backend 'closed_form' accepts at most one active row (finite l, nonzero a) per world; "
            f"got up to {int(active.sum(1).max())}; use backend 'qp_kernel', 'proxsuite', 'daqp' or 'auto'"
        )
    if c == 0:
        a = torch.zeros_like(p.vn)
        b = torch.full_like(p.vn[:, 0], -math.inf)
    else:
        j = active.to(torch.int64).argmax(dim=1)[:, None]
        a = p.a_hat.gather(1, j[..., None].expand(N, 1, n))[:, 0]
        b = p.l_hat.gather(1, j)[:, 0]
    box_max = torch.maximum(a * p.lo, a * p.hi).sum(1)
    infeasible = p.pre_infeasible | (box_max < b)
    w = torch.where(infeasible, 1.0 / filt.slack_penalty, 0.0).to(b.dtype)
    lam = _one_row_root(p.vn, a, b, p.lo, p.hi, w)
    v = (p.vn + lam[:, None] * a).clamp(p.lo, p.hi)
    # one refinement on the free coordinates puts a hard active row back on its bound: with a far
    # nominal (|v_nom| ≫ 1) v_nom + λa cancels to O(|v_nom|·eps)
    a_free = torch.where((v > p.lo) & (v < p.hi), a, 0.0)
    norm2 = (a_free * a_free).sum(1)
    gap = torch.where((lam > 0) & ~infeasible & (norm2 > 0), (b - (a * v).sum(1)) / norm2.clamp_min(1e-300), 0.0)
    v = (v + gap[:, None] * a_free).clamp(p.lo, p.hi)
    ws.store(v, torch.where(infeasible, SLACK, SOLVED), 0)


# ----------------------------------------------------------------------------- DAQP


def _daqp_world(vn, a_hat, l_hat, lo, hi, rho, known_infeasible):
    """Solve one rescaled world with DAQP (numpy float64). Returns (v [n], status, iterations).

    Coordinates with lo == hi are fixed and eliminated first (DAQP can cycle on equal bounds). The
    slack problem is the QP in (v, s') with s' = √ρ s ≥ 0, rows â v + s'/√ρ ≥ l̂ and H = I.
    """
    v = np.clip(vn, lo, hi)
    free = lo < hi
    act = np.isfinite(l_hat)
    A_f = np.ascontiguousarray(a_hat[act][:, free])
    b = l_hat[act] - a_hat[act][:, ~free] @ lo[~free]
    vn_f, lo_f, hi_f = vn[free], lo[free], hi[free]
    n, m = int(free.sum()), int(act.sum())
    if n == 0:  # every coordinate fixed by the box
        return v, (SLACK if known_infeasible or (b > _ROW_TOL).any() else SOLVED), 0
    iterations = 0
    if not known_infeasible:
        bounds = np.r_[hi_f, np.full(m, np.inf)], np.r_[lo_f, b]
        x, _, flag, info = daqp.solve(np.eye(n), -vn_f, A_f, *bounds, **_DAQP_SETTINGS)
        iterations = int(info["iterations"])
        if flag == 1 and np.isfinite(x).all():
            x = np.clip(x, lo_f, hi_f)
            if m and (A_f @ x - b).min() < -0.1 * _ROW_TOL:
                # a far nominal (|v_nom| ≫ 1) cancels to O(|v_nom|·eps) off the rows: projecting that
                # point again is well scaled and, the projection being nonexpansive, no less accurate
                x2, _, flag, info = daqp.solve(np.eye(n), -x, A_f, *bounds, **_DAQP_SETTINGS)
                iterations += int(info["iterations"])
                x = np.clip(x2, lo_f, hi_f) if flag == 1 and np.isfinite(x2).all() else x
            v[free] = x
            return v, SOLVED, iterations
        if flag != -1:  # anything but a certificate of infeasibility: no trustworthy answer
            return v, FAILED, iterations
    rows = np.ascontiguousarray(np.hstack([A_f, np.eye(m) / math.sqrt(rho)]))
    x, _, flag, info = daqp.solve(
        np.eye(n + m), np.r_[-vn_f, np.zeros(m)], rows,
        np.r_[hi_f, np.full(2 * m, np.inf)], np.r_[lo_f, np.zeros(m), b], **_DAQP_SETTINGS,
    )
    iterations += int(info["iterations"])
    if flag == 1 and np.isfinite(x).all():
        v[free] = np.clip(x[:n], lo_f, hi_f)
        return v, SLACK, iterations
    return v, FAILED, iterations


def _daqp_loop(filt: "SafetyFilter", p: _Scaled, worlds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DAQP on the given worlds of p: (v [k,n], status [k], iterations [k]) numpy."""
    arrays = [t.cpu().numpy() for t in (p.vn, p.a_hat, p.l_hat, p.lo, p.hi, p.pre_infeasible)]
    out = [_daqp_world(*(x[i] for x in arrays[:5]), filt.slack_penalty, bool(arrays[5][i])) for i in worlds]
    k, n = len(out), p.vn.shape[1]
    v = np.stack([o[0] for o in out]) if k else np.zeros((0, n))
    return v, np.array([o[1] for o in out], dtype=np.int32), np.array([o[2] for o in out], dtype=np.int32)


def _solve_daqp(filt: "SafetyFilter", ws: _Workspace):
    p = ws.rescaled()
    v, status, iterations = _daqp_loop(filt, p, range(p.vn.shape[0]))
    ws.store(torch.from_numpy(v), torch.from_numpy(status), torch.from_numpy(iterations))


# ----------------------------------------------------------------------------- ProxSuite


def _proxsuite_settings(s, max_iter: int):
    s.eps_abs = 1e-9
    s.eps_rel = 0.0
    s.check_duality_gap = True
    s.eps_duality_gap_abs = 1e-8
    s.eps_duality_gap_rel = 0.0
    s.eps_primal_inf = 1e-12
    s.max_iter = max_iter
    s.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT


def _polish_on_active_set(x, z, vn, C, lower, upper):
    """Exact re-solve of ``min ½‖v − vn‖², lower ≤ C v ≤ upper`` on the active set that ProxSuite's
    duals z name (z < 0: lower bound, z > 0: upper; at the bound by x), with its KKT certificate. numpy, batched:
    x, vn [N,n]; z, lower, upper [N,m]; C [N,m,n]. Returns (v [N,n], ok [N] bool)."""
    Cx = np.einsum("imn,in->im", C, x)
    with np.errstate(invalid="ignore"):  # inf - inf on unbounded sides
        at_lower = (z < -_DUAL_TOL) & (Cx - lower <= _ACTIVE_TOL)
        at_upper = (z > _DUAL_TOL) & (upper - Cx <= _ACTIVE_TOL)
    sign = np.where(at_lower, 1.0, np.where(at_upper, -1.0, 0.0))
    bound = np.where(at_lower, lower, np.where(at_upper, -upper, 0.0))
    G = C * sign[..., None]  # active constraints as G v ≥ bound (inactive: zero rows)
    active = (sign != 0).astype(float)
    gram = G @ np.swapaxes(G, 1, 2) + np.eye(G.shape[1]) * (1.0 - active)[:, None, :]
    rhs = (np.nan_to_num(bound, posinf=0.0, neginf=0.0) - np.einsum("imn,in->im", G, vn)) * active
    mu = np.einsum("imk,ik->im", np.linalg.pinv(gram), rhs)
    v = vn + np.einsum("imn,im->in", G, mu)
    Cv = np.einsum("imn,in->im", C, v)
    with np.errstate(invalid="ignore"):
        primal = np.maximum(lower - Cv, Cv - upper).max(1)
        on_face = np.abs(np.einsum("imn,in->im", G, v) - bound) * active
    # tight: on the right active set both hold to rounding; a wrong set within looser tolerances
    # can sit far from the optimum when rows are nearly parallel
    ok = np.isfinite(v).all(1) & (primal <= _POLISH_TOL) & (mu.min(1, initial=0.0) >= -_POLISH_TOL)
    ok &= np.nan_to_num(on_face, nan=np.inf).max(1, initial=0.0) <= _POLISH_TOL
    return np.where(ok[:, None], v, x), ok


def _solve_proxsuite(filt: "SafetyFilter", ws: _Workspace):
    p = ws.rescaled()
    vn, a_hat, l_hat, lo, hi, pre = (t.cpu().numpy() for t in (p.vn, p.a_hat, p.l_hat, p.lo, p.hi, p.pre_infeasible))
    N, c, n = a_hat.shape
    # known-infeasible worlds get a trivial problem (no rows) and go to DAQP's slack path below
    l_rows = np.where(pre[:, None], -np.inf, l_hat)
    C = np.ascontiguousarray(np.concatenate(
        [np.where(np.isfinite(l_rows)[..., None], a_hat, 0.0), np.broadcast_to(np.eye(n), (N, n, n))], 1))
    lower = np.ascontiguousarray(np.concatenate([l_rows, lo], 1))
    upper = np.ascontiguousarray(np.concatenate([np.full((N, c), np.inf), hi], 1))
    key = (N, n, c)
    batch = filt._batches.get(key)
    if batch is None:
        if len(filt._batches) >= _CACHED_SHAPES:  # drop the oldest shape
            filt._batches.pop(next(iter(filt._batches)))
        batch = filt._batches[key] = proxsuite.proxqp.dense.BatchQP(N)
        eye = np.eye(n)
        for i in range(N):
            qp = batch.init_qp_in_place(n, 0, c + n)
            _proxsuite_settings(qp.settings, filt.max_iter)
            qp.init(eye, -vn[i], None, None, C[i], lower[i], upper[i])
    else:
        for i in range(N):
            batch.get(i).update(g=-vn[i], C=C[i], l=lower[i], u=upper[i])
    # the process's thread budget (torch follows OMP_NUM_THREADS): OpenMP threads spinning on a
    # core another process needs stalled a contended run 10-20x
    cores = min(len(os.sched_getaffinity(0)), torch.get_num_threads())
    threads = filt.num_threads or (1 if N < _PARALLEL_MIN_WORLDS else cores)
    proxsuite.proxqp.dense.solve_in_parallel(batch, threads)
    x = np.empty((N, n))
    z = np.empty((N, c + n))
    iterations = np.empty(N, dtype=np.int32)
    for i in range(N):
        r = batch.get(i).results
        x[i], z[i], iterations[i] = r.x, r.z, r.info.iter
    v, ok = _polish_on_active_set(x, z, vn, C, lower, upper)
    status = np.where(ok, SOLVED, _REDO).astype(np.int32)
    known = np.flatnonzero(pre)
    v[known], status[known], iterations[known] = _daqp_loop(filt, p, known)
    ws.store(torch.from_numpy(np.clip(v, lo, hi)), torch.from_numpy(status), torch.from_numpy(iterations))


# ----------------------------------------------------------------------------- Warp kernel and registry


def _kernel_fits(ws: _Workspace) -> bool:
    return ws.n <= qpk.MAX_CONTROLS and ws.c <= qpk.MAX_ROWS


def _solve_kernel(filt: "SafetyFilter", ws: _Workspace):
    if not _kernel_fits(ws):
        raise ValueError(f"A: backend 'qp_kernel' accepts n <= {qpk.MAX_CONTROLS} controls and c <= {qpk.MAX_ROWS} "
                         f"rows; got n={ws.n}, c={ws.c}; use backend 'auto' or 'proxsuite'")
    ws.run_solve()
    ws.check_input()


def _solve_auto(filt: "SafetyFilter", ws: _Workspace):
    (_solve_kernel if _kernel_fits(ws) else _solve_proxsuite)(filt, ws)


BACKENDS: dict[str, Callable] = {
    "qp_kernel": _solve_kernel,
    "proxsuite": _solve_proxsuite,
    "closed_form": _solve_closed_form,
    "daqp": _solve_daqp,
    "auto": _solve_auto,
}
"""name -> backend(filter, workspace): fills the workspace's outputs for the loaded batch."""


# ----------------------------------------------------------------------------- public class


_FLOATS = (torch.float32, torch.float64)


def _shapes(u_nom, A, l, u_min, u_max, scale):
    """(N, n, c) of a well-formed call in a few attribute reads; anything unusual takes
    :func:`_check_structure`, which names the problem (values are checked in the kernels)."""
    T = torch.Tensor
    if type(u_nom) is T and type(A) is T and type(l) is T and type(u_min) is T and type(u_max) is T:
        dtype, dev = u_nom.dtype, u_nom.device
        shape, a_shape = u_nom.shape, A.shape
        if dtype in _FLOATS and len(shape) == 2 and len(a_shape) == 3 and shape[1] >= 1:
            N, n = shape
            c = a_shape[1]
            if (A.dtype is dtype and l.dtype is dtype and u_min.dtype is dtype and u_max.dtype is dtype
                    and a_shape[0] == N and a_shape[2] == n and l.shape == (N, c)
                    and u_min.shape[-1] == n and u_max.shape[-1] == n
                    and u_min.shape in ((n,), (N, n)) and u_max.shape in ((n,), (N, n))
                    and (scale is None or (type(scale) is T and scale.dtype is dtype and scale.shape in ((n,), (N, n))
                                           and scale.device == dev))
                    and A.device == dev and l.device == dev and u_min.device == dev and u_max.device == dev):
                return N, n, c
    return _check_structure(u_nom, A, l, u_min, u_max, scale)


def _as_bound(value, name: str, u_nom):
    """A float, a sequence of n floats or a 0-d tensor as a bound tensor ``[n]`` of ``u_nom``'s dtype
    and device (tensors ``[n]`` / ``[N, n]`` pass through unchanged)."""
    if not isinstance(u_nom, torch.Tensor) or u_nom.ndim != 2 or (isinstance(value, torch.Tensor) and value.ndim):
        return value
    try:
        t = torch.as_tensor(value, dtype=u_nom.dtype, device=u_nom.device)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name}: got {value!r}; accepted: a float, n = {u_nom.shape[1]} floats, "
                         f"or a tensor [n] / [N, n]") from None
    return t.expand(u_nom.shape[1]) if t.ndim == 0 else t


def _check_structure(u_nom, A, l, u_min, u_max, scale):
    """Types, dtypes, devices and shapes, with a ValueError naming the first problem."""
    named = (("u_nom", u_nom), ("A", A), ("l", l), ("u_min", u_min), ("u_max", u_max))
    for name, t in named:
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    dtype, dev = u_nom.dtype, u_nom.device
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"u_nom: dtype must be torch.float32 or torch.float64, got {dtype}")
    for name, t in named:
        if t.dtype != dtype:
            raise ValueError(f"{name}: dtype {t.dtype} differs from u_nom's {dtype}; use one dtype")
        if t.device != dev:
            raise ValueError(f"{name}: device {t.device} differs from u_nom's {dev}; use one device")
    if u_nom.dim() != 2:
        raise ValueError(f"u_nom: expected shape [N, n], got {tuple(u_nom.shape)}")
    N, n = u_nom.shape
    if n < 1:
        raise ValueError("u_nom: need n >= 1 controls")
    if A.dim() != 3 or A.shape[0] != N or A.shape[2] != n:
        raise ValueError(f"A: expected shape [N={N}, c, n={n}], got {tuple(A.shape)}")
    c = A.shape[1]
    if l.shape != (N, c):
        raise ValueError(f"l: expected shape [N={N}, c={c}], got {tuple(l.shape)}")
    for name, t in (("u_min", u_min), ("u_max", u_max)):
        if t.shape != (n,) and t.shape != (N, n):
            raise ValueError(f"{name}: expected shape [n={n}] or [N={N}, n={n}], got {tuple(t.shape)}")
    if scale is not None:
        if not isinstance(scale, torch.Tensor) or scale.dtype != dtype or scale.device != dev:
            raise ValueError(f"scale: expected a torch.Tensor of u_nom's dtype {dtype} on {dev}")
        if scale.shape != (n,) and scale.shape != (N, n):
            raise ValueError(f"scale: expected shape [n={n}] or [N={N}, n={n}], got {tuple(scale.shape)}")
    return N, n, c


def _check_values(u_nom, A, l, u_min, u_max, scale):
    """The ValueError naming the first invalid input (run when a kernel counted one)."""
    for name, t in (("u_nom", u_nom), ("A", A), ("u_min", u_min), ("u_max", u_max)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name}: must be finite (no NaN or inf)")
    if torch.isnan(l).any() or (l == math.inf).any():
        raise ValueError("l: must be finite or -inf (an inactive row); got NaN or +inf")
    if scale is not None and not (torch.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError("scale: must be finite and > 0")
    if (u_min > u_max).any():
        raise ValueError("u_min, u_max: need u_min <= u_max elementwise")
    raise ValueError("u_min, u_max, scale: u_min/scale and u_max/scale must be finite")


class SafetyFilter:
    """Batched projection of nominal controls onto ``{u : A u ≥ l, u_min ≤ u ≤ u_max}``.

    backend: a key of :data:`BACKENDS` ("auto", "qp_kernel", "proxsuite", "closed_form", "daqp").
    slack_penalty: ρ > 0 of the slack problem used for infeasible worlds (module docstring).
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
        self._batches = {}  # (N, n, c) -> ProxSuite BatchQP, kept across calls (warm starts)
        self._workspaces = {}  # (N, n, c, device) -> _Workspace (kernel arrays and recorded launches)

    def solve(self, u_nom, A, l, u_min, u_max, scale=None, differentiable: bool = False
              ) -> tuple[torch.Tensor, FilterInfo]:
        """Filter a batch: ``min ‖u − u_nom‖²`` s.t. ``A u ≥ l``, ``u_min ≤ u ≤ u_max``, per world.

        Shapes (N worlds, n controls, c rows; tensors of one float dtype and device):
        ``u_nom [N, n]``; ``A [N, c, n]`` and ``l [N, c]`` (``l = -inf``: an inactive row; c may
        be 0), e.g. a :class:`~bundlewarp.mcbf.BarrierRows`' ``A`` and ``l``; ``u_min``, ``u_max``
        finite, each a float (every input), n floats, a tensor ``[n]`` or ``[N, n]``;
        ``scale [n]`` or ``[N, n]`` > 0 (optional): the unit of each input's change in the
        objective. Returns ``u [N, n]`` (input dtype) and a :class:`FilterInfo`.
        differentiable: u carries the exact active-set gradient with respect to the inputs that
        require grad (module docstring; ``FilterInfo.exact_grad`` says per world where it holds).
        """
        if not isinstance(differentiable, bool):
            raise ValueError(f"differentiable: must be a bool, got {differentiable!r}")
        if type(u_min) is not torch.Tensor or not u_min.ndim:
            u_min = _as_bound(u_min, "u_min", u_nom)
        if type(u_max) is not torch.Tensor or not u_max.ndim:
            u_max = _as_bound(u_max, "u_max", u_nom)
        N, n, c = _shapes(u_nom, A, l, u_min, u_max, scale)
        dtype, dev = u_nom.dtype, u_nom.device
        if N == 0:
            empty = torch.zeros(0, device=dev)
            return u_nom.detach().clone(), FilterInfo(
                empty.to(torch.int8), empty.bool(), empty.bool(), empty.to(dtype), empty.to(torch.int32), empty.bool(),
                empty.bool() if differentiable else None,
            )
        key = (N, n, c, dev)
        ws = self._workspaces.get(key)
        if ws is None:
            if len(self._workspaces) >= _CACHED_SHAPES:  # drop the oldest shape
                self._workspaces.pop(next(iter(self._workspaces)))
            ws = self._workspaces[key] = _Workspace(N, n, c, dev)
        ws.load(u_nom, A, l, u_min, u_max, scale)
        ws.set_params(self.slack_penalty, int(dtype == torch.float32))
        BACKENDS[self.backend](self, ws)
        t = ws.t
        fallback = ws.redo_by_daqp(self) if ws.counts()[1] else None
        u, info = ws.outputs(dtype, fallback)
        if differentiable:  # the active set from the float64 solution before any cast
            v = t["v"][:, :n]
            u_ref = (t["scale"] * (t["center"] + t["sigma"][:, None] * v)).clamp(t["u_min"], t["u_max"])
            u, info.exact_grad = attach_gradient(u, info.status, u_nom, A, l, u_min, u_max, scale,
                                                 self.slack_penalty, SOLVED, SLACK, u_ref=u_ref)
        return u, info
