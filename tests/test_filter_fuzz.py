"""SafetyFilter fuzz (issue #11): adversarial batches against DAQP and Clarabel.

Every world of every batch is checked for: finite u inside the box; a status that tells the truth
(SOLVED: every row holds to 1e-8 in rescaled units; SLACK: the LP margin says the rows and the
box have no common point; a clearly infeasible world is never SOLVED and a clearly feasible one
never SLACK; FAILED only for a feasible set thinner than the rounding of a float32 output or the
cancellation of a far nominal); and the optimum of the problem its status names (projection, or
the documented slack problem on unit rows) against DAQP (exact, dual active set: the minimiser
itself) and Clarabel (interior point with an active-set polish, an independent formulation: our
objective must be no worse), except for nominals more than 1e3 box widths away, where both
references lose accuracy (status and feasibility only; tests/test_filter.py checks such a case
against extended precision). ``FUZZ_N`` sets the number of hypothesis examples (CI default 250);
``benchmarks/bench_filter.py --fuzz K`` runs the same checks on about K QPs.
"""

from __future__ import annotations

import math
import os

import clarabel
import daqp
import numpy as np
import scipy.sparse as sp
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from bundlewarp.filter import BACKENDS, FAILED, SLACK, SOLVED, SafetyFilter

ROW_KINDS = ("random", "zero", "duplicate", "opposite", "parallel", "inactive", "tiny", "huge", "overflow",
             "underflow", "long")
"""Row classes: random; zero (l in {-1, 0, 1}); duplicate / opposite / nearly parallel (1e-7 apart)
to the previous row; inactive (l = -inf); tiny (norm ~1e-7); huge (1e6); overflow (1e200, norms
overflow a plain ‖a‖); underflow (1e-200); long (1e6 times longer, same half-space scale)."""
ROW_SCALE = {"tiny": 1e-7, "huge": 1e6, "overflow": 1e200, "underflow": 1e-200, "long": 1e6}
FLOAT32_KIND = {"overflow": "huge", "underflow": "tiny"}  # float32 cannot hold 1e±200


def kinds_for(kinds, dtype):
    """The row classes a dtype can represent."""
    return [FLOAT32_KIND.get(k, k) for k in kinds] if dtype == torch.float32 else list(kinds)
ROW_TOL = 1e-8  # rescaled units, as the filter
CLARABEL_TOL = 1e-9  # objective above Clarabel's accepted, relative (its optimum is inexact, ours is exact)
FAR = 1e3  # |v_nom| beyond this (box half-widths): the references are not exact, status checks only
CLEAR = 1e-6  # an LP margin beyond this is clearly feasible / infeasible (rescaled units)


def fuzz_batch(rng: np.random.Generator, N: int, n: int, kinds: list[str], box_scale: float, nominal: float,
               shift: float, degenerate_box: bool):
    """One batch (numpy float64): u_nom [N,n], A [N,c,n], l [N,c], lo, hi [N,n]. Rows pass near a
    point inside the box; shift > 0 pushes their bounds past it (often infeasible); nominal is how
    many box widths u_nom lies away (1e12: the far-nominal class)."""
    c = len(kinds)
    center = box_scale * rng.normal(size=(N, n))
    half = box_scale * rng.uniform(0.1, 1.0, size=(N, n))
    if degenerate_box:
        half[:, 0] = 0.0
    lo, hi = center - half, center + half
    inside = lo + (hi - lo) * rng.uniform(size=(N, n))
    A = rng.normal(size=(N, c, n))
    for j, kind in enumerate(kinds):
        if kind == "zero":
            A[:, j] = 0.0
        elif kind in ("duplicate", "opposite", "parallel") and j > 0:
            A[:, j] = A[:, j - 1] * (-1.0 if kind == "opposite" else 1.0)
            if kind == "parallel":
                A[:, j] += 1e-7 * rng.normal(size=(N, n)) * np.abs(A[:, j - 1]).max(1, keepdims=True)
    unit = A / np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-300)
    l_unit = np.einsum("icn,in->ic", unit, inside) + shift * box_scale * rng.uniform(-0.5, 1, size=(N, c))
    scale = np.array([ROW_SCALE.get(k, 1.0) for k in kinds])
    A = unit * scale[None, :, None] * (np.linalg.norm(A, axis=2, keepdims=True) > 0)
    l = l_unit * scale[None, :]
    for j, kind in enumerate(kinds):
        if kind == "inactive":
            l[:, j] = -np.inf
        elif kind == "zero":
            l[:, j] = rng.choice([-1.0, 0.0, 1.0], size=N)
    u_nom = inside + nominal * box_scale * rng.normal(size=(N, n))
    return u_nom, A, l, lo, hi


def rescaled(u_nom, A, l, lo, hi):
    """One world in the filter's documented units: v = (u − center)/σ, unit rows (max|a| first).
    Returns vn, â [m,n], l̂ [m] (active nonzero rows only), vlo, vhi, center, σ, zero_violated."""
    center = 0.5 * (lo + hi)
    sigma = max(float((0.5 * (hi - lo)).max()), 0.0) or 1.0
    big = np.abs(A).max(1) if A.shape[0] else np.zeros(0)
    act = np.isfinite(l) & (big > 0)
    zero_violated = bool((np.isfinite(l) & (big == 0) & (l > 0)).any())
    a = A[act] / big[act, None]
    norm = np.linalg.norm(a, axis=1)
    a_hat = a / norm[:, None]
    l_hat = (l[act] / big[act] - a @ center) / (sigma * norm)
    return (u_nom - center) / sigma, a_hat, l_hat, (lo - center) / sigma, (hi - center) / sigma, center, sigma, zero_violated


def lp_margin(a_hat, l_hat, vlo, vhi):
    """min t s.t. â v + t ≥ l̂ over the box (HiGHS); None without rows."""
    if len(l_hat) == 0:
        return None
    n = len(vlo)
    res = linprog(np.r_[np.zeros(n), 1.0], A_ub=-np.hstack([a_hat, np.ones((len(l_hat), 1))]), b_ub=-l_hat,
                  bounds=[(vlo[i], vhi[i]) for i in range(n)] + [(None, None)], method="highs")
    assert res.status == 0, res.message
    return float(res.fun)


def daqp_reference(vn, a_hat, l_hat, vlo, vhi, rho, slack):
    """DAQP on the rescaled projection, or on the slack problem in (v, t) with t = √ρ s."""
    n, m = len(vn), len(l_hat)
    if not slack:
        x, _, flag, _ = daqp.solve(np.eye(n), -vn, np.ascontiguousarray(a_hat), np.r_[vhi, np.full(m, np.inf)],
                                   np.r_[vlo, l_hat], primal_tol=1e-12, dual_tol=1e-12)
        return x if flag == 1 else None
    rows = np.ascontiguousarray(np.hstack([a_hat, np.eye(m) / math.sqrt(rho)]))
    x, _, flag, _ = daqp.solve(np.eye(n + m), np.r_[-vn, np.zeros(m)], rows, np.r_[vhi, np.full(2 * m, np.inf)],
                               np.r_[vlo, np.zeros(m), l_hat], primal_tol=1e-12, dual_tol=1e-12)
    return x[:n] if flag == 1 else None


def clarabel_reference(vn, a_hat, l_hat, vlo, vhi, rho, slack):
    """Clarabel (tolerances 1e-12, then an active-set polish with its KKT certificate) on the same
    problem, written with an explicit slack s ≥ 0 weighed by ρ (an independent formulation)."""
    n, m = len(vn), len(l_hat)
    k = m if slack else 0
    P = sp.block_diag([2 * sp.eye(n), 2 * rho * sp.eye(k)], format="csc") if k else sp.csc_matrix(2 * np.eye(n))
    q = np.r_[-2 * vn, np.zeros(k)]
    blocks = [np.hstack([-a_hat, -np.eye(m)[:, :k]]), np.hstack([np.eye(n), np.zeros((n, k))]),
              np.hstack([-np.eye(n), np.zeros((n, k))])]
    rhs = [-l_hat, vhi, -vlo]
    if k:
        blocks.append(np.hstack([np.zeros((k, n)), -np.eye(k)]))
        rhs.append(np.zeros(k))
    G = sp.csc_matrix(np.vstack(blocks))
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-12
    s.max_iter = 400
    h = np.concatenate(rhs)
    sol = clarabel.DefaultSolver(P, q, G, h, [clarabel.NonnegativeConeT(G.shape[0])], s).solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        return None
    x = np.array(sol.x)
    # active-set polish: re-solve the KKT system on the constraints Clarabel holds tight; keep it
    # when its certificate holds (primal feasible, multipliers >= 0), else the interior point
    G, P = G.toarray(), P.toarray()
    tight = h - G @ x <= 1e-7 * (1 + np.abs(h))
    Ga = G[tight]
    kkt = np.block([[P, Ga.T], [Ga, np.zeros((len(Ga), len(Ga)))]])
    rhs = np.r_[-q, h[tight]]
    try:  # a direct solve: lstsq's SVD cut-off loses ~1e-5 on the rho = 1e6 systems (condition ~4e12)
        sol_kkt = np.linalg.solve(kkt, rhs)
    except np.linalg.LinAlgError:  # dependent tight constraints
        sol_kkt = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
    x_p, y = sol_kkt[: len(x)], sol_kkt[len(x):]
    if (G @ x_p <= h + 1e-10).all() and (y >= -1e-10 * (1 + np.abs(y).max(initial=0))).all():
        x = x_p
    return x[:n]


def check_batch(batch, backends, rho=1e6, dtype=torch.float64):
    """Run every backend on one batch and return the problems found, as (kind, backend, detail)
    tuples: kind is "nan", "outside_box", "untruthful", "failed", "wrong_optimum" or "wrong_slack"."""
    u_nom, A, l, lo, hi = batch
    N, n = u_nom.shape
    worlds = [rescaled(*(x[i] for x in batch)) for i in range(N)]
    margins = [math.inf if w[7] else lp_margin(w[1], w[2], w[3], w[4]) for w in worlds]
    refs = {}
    problems = []
    tensors = [torch.from_numpy(x).to(dtype) for x in batch]
    # the float32 inputs are the problem: reference them rounded as the filter sees them
    rounded = [t.double().numpy() for t in tensors]
    if dtype != torch.float64:
        worlds = [rescaled(*(x[i] for x in rounded)) for i in range(N)]
        margins = [math.inf if w[7] else lp_margin(w[1], w[2], w[3], w[4]) for w in worlds]
    for backend in backends:
        u, info = SafetyFilter(backend, slack_penalty=rho).solve(*tensors)
        u = u.double().numpy()
        for i in range(N):
            vn, a_hat, l_hat, vlo, vhi, center, sigma, _ = worlds[i]
            st, m = int(info.status[i]), margins[i]
            if not (np.isfinite(u[i]).all() and math.isfinite(float(info.slack[i]))):
                problems.append(("nan", backend, i))
                continue
            if ((u[i] < rounded[3][i]) | (u[i] > rounded[4][i])).any():
                problems.append(("outside_box", backend, i))
            if st == FAILED:
                detail = (i, m, str(dtype))
                # a feasible set thinner than the rounding of u (float32), or than the cancellation of a
                # far nominal (|v_nom|·eps), may have no representable point that certifies
                thin = m is not None and abs(m) <= 1e-5 * (1 + np.abs(np.r_[vlo, vhi]).max() + abs(center).max() / sigma)
                if not (thin and (dtype == torch.float32 or np.abs(vn).max() > FAR)):
                    problems.append(("failed", backend, detail))
                continue
            v = (u[i] - center) / sigma
            if st == SOLVED and len(l_hat) and (l_hat - a_hat @ v).max() > ROW_TOL:
                problems.append(("untruthful", backend, (i, "SOLVED violates a row")))
            if st == SOLVED and m is not None and m > CLEAR:
                problems.append(("untruthful", backend, (i, f"SOLVED with LP margin {m}")))
            if st == SLACK and (m is None or m < -CLEAR):
                problems.append(("untruthful", backend, (i, f"SLACK with LP margin {m}")))
            if m is not None and abs(m) <= CLEAR:
                continue  # borderline worlds: either status is truthful, either optimum is fine
            key = (i, st)
            if key not in refs:
                refs[key] = (daqp_reference(vn, a_hat, l_hat, vlo, vhi, rho, st == SLACK),
                             clarabel_reference(vn, a_hat, l_hat, vlo, vhi, rho, st == SLACK))
            exact, ipm = refs[key]
            if np.abs(vn).max() > FAR:
                continue  # DAQP and Clarabel lose |v_nom|·eps and more there (tests/test_filter.py has an exact case)
            # the slack problem's rows [â, e/√ρ] of duplicate rows are √ρ-conditioned; float32 outputs
            # solve rows tightened by their rounding, which nearly parallel rows amplify
            tol = (1e-9 if dtype == torch.float64 else 1e-3) * (max(1.0, math.sqrt(rho) * 1e-3) if st == SLACK else 1.0)
            kind = "wrong_slack" if st == SLACK else "wrong_optimum"
            if exact is not None and np.abs(v - exact).max() > tol:
                problems.append((kind, backend, (i, "vs DAQP", float(np.abs(v - exact).max()), rho, str(dtype))))
            if ipm is not None:  # an interior point is inexact: ask for its objective or better
                def objective(x):
                    gap = np.maximum(l_hat - a_hat @ x, 0.0) if st == SLACK else np.zeros(0)
                    return float(((x - vn) ** 2).sum() + rho * (gap**2).sum())
                rel = CLARABEL_TOL if dtype == torch.float64 else 1e-3  # float32: u rounded, rows tightened
                if objective(v) > objective(ipm) + rel * (1 + objective(ipm)):
                    problems.append((kind, backend, (i, "vs Clarabel", objective(v), objective(ipm), rho, str(dtype))))
    return problems


@st.composite
def fuzz_cases(draw):
    N = draw(st.integers(1, 4))
    n = draw(st.integers(1, 8))
    c = draw(st.integers(0, 8))
    kinds = draw(st.lists(st.sampled_from(ROW_KINDS), min_size=c, max_size=c))
    box_scale = 10.0 ** draw(st.integers(-4, 4))
    nominal = draw(st.sampled_from([0.0, 0.3, 3.0, 100.0, 1e12]))
    shift = draw(st.sampled_from([0.0, 0.1, 1.0, 10.0]))
    degenerate_box = draw(st.booleans())
    dtype = draw(st.sampled_from([torch.float64, torch.float64, torch.float32]))
    rho = draw(st.sampled_from([1e6, 1.0, 1e3]))
    seed = draw(st.integers(0, 2**31 - 1))
    batch = fuzz_batch(np.random.default_rng(seed), N, n, kinds_for(kinds, dtype), box_scale, nominal, shift,
                       degenerate_box)
    return batch, dtype, rho


@settings(max_examples=int(os.environ.get("FUZZ_N", 250)), deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(fuzz_cases())
def test_fuzz_status_is_truthful_and_optima_are_exact(case):
    batch, dtype, rho = case
    single_row = (np.isfinite(batch[2]).sum(1) <= 1).all()
    backends = [b for b in BACKENDS if b != "closed_form" or single_row]
    assert check_batch(batch, backends, rho, dtype) == []


def test_fuzz_reference_catches_the_old_capped_slack():
    # the checker is not vacuous: the old slack optimum of the minimal case (0.990099) is flagged
    batch = (np.zeros((1, 1)), np.array([[[1e6], [-1.0]]]), np.array([[1e6, 0.0]]), np.full((1, 1), -10.0),
             np.full((1, 1), 10.0))
    vn, a_hat, l_hat, vlo, vhi, center, sigma, _ = rescaled(*(x[0] for x in batch))
    exact = daqp_reference(vn, a_hat, l_hat, vlo, vhi, 1e6, slack=True)
    ipm = clarabel_reference(vn, a_hat, l_hat, vlo, vhi, 1e6, slack=True)
    optimum = 1e6 / (1 + 2e6) / sigma
    assert abs(exact[0] - optimum) < 1e-12 and abs(ipm[0] - optimum) < 1e-6
    assert abs(0.990099 / sigma - optimum) * sigma > 0.4  # the old answer is far outside any tolerance
    assert check_batch(batch, ["auto", "daqp", "proxsuite", "qp_kernel"]) == []
