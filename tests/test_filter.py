"""SafetyFilter: every backend against an exact reference, KKT certificates, status truthfulness."""

import functools
import itertools
import math

import daqp

import numpy as np
import pytest
import torch
from scipy.optimize import linprog, nnls

from bundlewarp.filter import BACKENDS, FAILED, SLACK, SOLVED, FilterInfo, SafetyFilter
from bundlewarp.kernels import qp as qpk

F64 = torch.float64


def feasible_batch(N, n, c, seed, margin=0.5, spread=3.0):
    """Random rows through a point inside a random per-world box; u_nom pushed well outside."""
    g = torch.Generator().manual_seed(seed)
    lo = -0.5 - 1.5 * torch.rand(N, n, generator=g, dtype=F64)
    hi = 0.5 + 1.5 * torch.rand(N, n, generator=g, dtype=F64)
    inside = lo + (hi - lo) * (0.1 + 0.8 * torch.rand(N, n, generator=g, dtype=F64))
    A = torch.randn(N, c, n, generator=g, dtype=F64)
    l = torch.einsum("icn,in->ic", A, inside) - margin * torch.rand(N, c, generator=g, dtype=F64)
    u_nom = inside + spread * torch.randn(N, n, generator=g, dtype=F64)
    return u_nom, A, l, lo, hi


def exact_by_enumeration(u_nom, A, l, lo, hi):
    """Exact projection by enumerating every face: each subset of rows held with equality and each
    coordinate free / at its lower / at its upper bound. The optimum is the cheapest feasible
    projection of u_nom onto a face's affine hull. numpy, one world: u_nom [n], A [c,n], l [c]."""
    act = np.isfinite(l)
    Aa, la = A[act], l[act]
    m, n = Aa.shape
    S = np.array(list(itertools.product([0.0, 1.0], repeat=m))).reshape(-1, m)  # [P1, m]
    B = np.array(list(itertools.product([0, 1, 2], repeat=n)))  # [P2, n]
    free = (B == 0).astype(float)
    fixed = np.where(B == 1, lo, hi) * (1 - free)
    A_S = Aa[None] * S[:, :, None]  # [P1, m, n]
    A_SF = A_S[:, None] * free[None, :, None, :]  # [P1, P2, m, n]
    rhs = S[:, None] * (la[None, None] - np.einsum("pmn,qn->pqm", A_S, fixed))
    r = rhs - np.einsum("pqmn,n->pqm", A_SF, u_nom)
    G = A_SF @ np.swapaxes(A_SF, -1, -2)
    mu = np.einsum("pqij,pqj->pqi", np.linalg.pinv(G), r)
    u = free * (u_nom + np.einsum("pqmn,pqm->pqn", A_SF, mu)) + fixed
    ok = (u >= lo - 1e-10).all(-1) & (u <= hi + 1e-10).all(-1)
    if m:
        ok &= (np.einsum("mn,pqn->pqm", Aa, u) >= la - 1e-10).all(-1)
    cost = np.where(ok, ((u - u_nom) ** 2).sum(-1), np.inf)
    return u.reshape(-1, n)[np.argmin(cost)]


def exact_by_daqp(u_nom, A, l, lo, hi):
    """DAQP (dual active set, exact) on the raw, unscaled problem of one world."""
    act = np.isfinite(l)
    n, m = len(u_nom), int(act.sum())
    x, _, flag, _ = daqp.solve(np.eye(n), -u_nom, np.ascontiguousarray(A[act]), np.r_[hi, np.full(m, np.inf)],
                               np.r_[lo, l[act]], primal_tol=1e-12)
    assert flag == 1
    return x


def reference(u_nom, A, l, lo, hi):
    """Enumeration where it is affordable (2^c 3^n faces), DAQP beyond."""
    n, c = A.shape[2], A.shape[1]
    exact = exact_by_enumeration if 2**c * 3**n <= 40_000 else exact_by_daqp
    arrays = [t.numpy() for t in (u_nom, A, l, lo, hi)]
    return torch.from_numpy(np.stack([exact(*(x[i] for x in arrays)) for i in range(len(arrays[0]))]))


@functools.lru_cache(maxsize=None)
def reference_case(n, c):
    """The batch of test_backend_matches_exact_reference and its exact solution, shared by backends."""
    args = feasible_batch(12, n, c, seed=100 * n + c)
    return args, reference(*args)


def kkt_residual(u, u_nom, A, l, lo, hi, active_tol=1e-7):
    """Independent KKT certificate for one world (numpy): primal violation and the best
    stationarity residual with nonnegative multipliers on the active constraints only (so dual
    feasibility and complementarity hold by construction)."""
    act = np.isfinite(l)
    Aa, la = A[act], l[act]
    scale = 1.0 + np.abs(lo).max() + np.abs(hi).max()
    norms = np.linalg.norm(Aa, axis=1) if len(la) else np.zeros(0)
    row_gap = Aa @ u - la
    primal = max(np.max(-row_gap / np.maximum(norms, 1e-300), initial=0.0), np.max(lo - u, initial=0), np.max(u - hi, initial=0))
    cols = [-Aa[j] for j in range(len(la)) if row_gap[j] <= active_tol * scale * norms[j]]
    n = len(u)
    cols += [np.eye(n)[i] for i in range(n) if u[i] >= hi[i] - active_tol * scale]
    cols += [-np.eye(n)[i] for i in range(n) if u[i] <= lo[i] + active_tol * scale]
    target = u_nom - u
    if not cols:
        return primal, np.abs(target).max()
    _, res = nnls(np.stack(cols, 1), target)
    return primal, res


BACKEND_CASES = [
    (backend, n, c)
    for backend in ("qp_kernel", "proxsuite", "daqp", "closed_form", "auto")
    for n in (4, 7)
    for c in (1, 4, 8)
    if not (backend == "closed_form" and c > 1)
]


@pytest.mark.parametrize("backend,n,c", BACKEND_CASES)
def test_backend_matches_exact_reference(backend, n, c):
    args, u_ref = reference_case(n, c)
    u, info = SafetyFilter(backend).solve(*args)
    assert info.solved.all()
    assert (u - u_ref).abs().max() < 1e-9
    assert not info.infeasible.any()


@pytest.mark.parametrize("backend,n,c", BACKEND_CASES)
def test_kkt_conditions_hold_at_returned_u(backend, n, c):
    args = feasible_batch(32, n, c, seed=7 * n + c)
    u, info = SafetyFilter(backend).solve(*args)
    assert info.solved.all()
    for i in range(32):
        primal, stationarity = kkt_residual(u[i].numpy(), *(t[i].numpy() for t in args))
        assert primal < 1e-8 and stationarity < 1e-7, (i, primal, stationarity)


def test_kkt_certificate_rejects_project_then_clip():
    # a·u >= 1 with a = (1, 1), u_nom = (-2, 0), box [-1, 1]^2: projecting first gives (-0.5, 1.5),
    # clipping that gives (-0.5, 1) with a·u = 0.5 < 1: infeasible. The exact answer is (0, 1).
    u_nom = torch.tensor([[-2.0, 0.0]], dtype=F64)
    A = torch.tensor([[[1.0, 1.0]]], dtype=F64)
    l = torch.tensor([[1.0]], dtype=F64)
    lo, hi = -torch.ones(2, dtype=F64), torch.ones(2, dtype=F64)
    clipped = np.array([-0.5, 1.0])
    primal, _ = kkt_residual(clipped, u_nom[0].numpy(), A[0].numpy(), l[0].numpy(), lo.numpy(), hi.numpy())
    assert primal > 0.1
    for backend in BACKENDS:
        u, info = SafetyFilter(backend).solve(u_nom, A, l, lo, hi)
        assert info.solved.all()
        torch.testing.assert_close(u, torch.tensor([[0.0, 1.0]], dtype=F64), atol=1e-8, rtol=0)


def test_closed_form_picks_the_one_active_row_of_many():
    u_nom, A, l, lo, hi = feasible_batch(40, 7, 5, seed=3)
    keep = torch.arange(40) % 5
    l = torch.where(torch.arange(5)[None] == keep[:, None], l, -math.inf)
    u_cf, info_cf = SafetyFilter("closed_form").solve(u_nom, A, l, lo, hi)
    u_ref, info_ref = SafetyFilter("daqp").solve(u_nom, A, l, lo, hi)
    assert (u_cf - u_ref).abs().max() < 1e-9
    assert info_cf.solved.all() and (info_cf.iterations == 0).all() and (info_ref.iterations > 0).any()


def test_closed_form_rejects_two_active_rows():
    args = feasible_batch(3, 4, 2, seed=0)
    with pytest.raises(ValueError, match="closed_form"):
        SafetyFilter("closed_form").solve(*args)


def test_auto_uses_the_kernel_within_its_sizes_and_proxsuite_beyond():
    args = feasible_batch(8, 4, 4, seed=1)
    u_auto, info = SafetyFilter("auto").solve(*args)
    u_kernel, _ = SafetyFilter("qp_kernel").solve(*args)
    assert info.solved.all() and torch.equal(u_auto, u_kernel)
    wide = feasible_batch(4, 3, 17, seed=1)  # 17 rows: beyond the kernel
    u_auto, info = SafetyFilter("auto").solve(*wide)
    u_px, _ = SafetyFilter("proxsuite").solve(*wide)
    assert info.solved.all() and torch.equal(u_auto, u_px)
    assert (u_auto - SafetyFilter("daqp").solve(*wide)[0]).abs().max() < 1e-9


def test_kernel_worlds_without_a_certificate_are_resolved_by_daqp():
    f = SafetyFilter("qp_kernel")
    args = feasible_batch(16, 7, 4, seed=5)
    f.solve(*args)
    ws = next(iter(f._workspaces.values()))
    ws.solve.set_param_at_index(4, 0)  # no active-set iterations: only worlds optimal at the start certify
    ws.run_solve = qpk.cpu_invoker(ws.solve)
    u, info = f.solve(*args)
    assert info.exact_fallback.any() and info.solved.all()
    assert (u - SafetyFilter("daqp").solve(*args)[0]).abs().max() < 1e-12


def test_cpu_invoker_runs_the_recorded_launch():
    """The cached-struct CPU invoker writes exactly what Warp's own launch writes, and follows a
    rebuilt parameter."""
    f = SafetyFilter("qp_kernel")
    args = feasible_batch(32, 7, 4, seed=9)
    u_fast, info_fast = f.solve(*args)
    ws = next(iter(f._workspaces.values()))
    assert ws.run_solve != ws.solve.launch  # the fast path is in use on CPU
    ws.load(*args, None)
    ws.solve.launch()
    u_warp, info_warp = ws.outputs(torch.float64, None)
    assert torch.equal(u_fast, u_warp) and torch.equal(info_fast.iterations, info_warp.iterations)
    assert torch.equal(info_fast.status, info_warp.status)
    ws.solve.set_param_at_index(4, 0)
    ws.run_solve = qpk.cpu_invoker(ws.solve)
    ws.load(*args, None)
    ws.run_solve()
    assert ws.counts()[1] > 0  # no iterations allowed: uncertified worlds counted


def test_kernel_rejects_sizes_beyond_its_range():
    with pytest.raises(ValueError, match="qp_kernel.*c <= 16"):
        SafetyFilter("qp_kernel").solve(*feasible_batch(2, 3, 17, seed=0))


def infeasible_batch(N, n, c, seed):
    """Rows whose bounds exceed what the box allows for most worlds: l_j > max over the box jointly."""
    u_nom, A, l, lo, hi = feasible_batch(N, n, c, seed)
    g = torch.Generator().manual_seed(seed + 1)
    return u_nom, A, l + 2.0 * A.norm(dim=2) * (1 + torch.rand(N, c, generator=g, dtype=F64)), lo, hi


def lp_margin(A, l, lo, hi):
    """min t s.t. â_j·u + t ≥ l_j/‖a_j‖, lo ≤ u ≤ hi (scipy HiGHS). t < 0: strictly feasible; t > 0:
    infeasible. Zero rows count as +inf if l > 0. None when there is no active row."""
    act = np.isfinite(l)
    norms = np.linalg.norm(A, axis=1)
    if (act & (norms == 0) & (l > 0)).any():
        return math.inf
    act &= norms > 0
    if not act.any():
        return None
    Aa, la = A[act] / norms[act, None], l[act] / norms[act]
    n = A.shape[1]
    res = linprog(
        np.r_[np.zeros(n), 1.0],
        A_ub=-np.hstack([Aa, np.ones((len(la), 1))]),
        b_ub=-la,
        bounds=[(lo[i], hi[i]) for i in range(n)] + [(None, None)],
        method="highs",
    )
    assert res.status == 0, res.message
    return res.fun


@pytest.mark.parametrize("n,c", [(4, 1), (7, 4), (7, 8)])
def test_infeasible_worlds_get_slack_and_all_backends_agree(n, c):
    args = infeasible_batch(24, n, c, seed=11 * n + c)
    results = {b: SafetyFilter(b).solve(*args) for b in BACKENDS if not (b == "closed_form" and c > 1)}
    u_ref, info_ref = results["daqp"]
    margins = [lp_margin(*(t[i].numpy() for t in args[1:])) for i in range(24)]
    assert sum(m > 1e-6 for m in margins) >= 12  # the batch really is mostly infeasible
    for i, m in enumerate(margins):
        assert info_ref.status[i] == (SLACK if m > 1e-6 else SOLVED), (i, m)
    for b, (u, info) in results.items():
        assert torch.equal(info.status, info_ref.status), b
        assert (u - u_ref).abs().max() < 1e-9, b
        assert torch.isfinite(u).all() and (info.slack[info.infeasible] > 0).all()


def test_slack_solution_is_the_penalised_optimum():
    # one world, one row a = (1, 0), l = 3, box [-1, 1]^2, u_nom = (0, 0.5): the rows cannot hold;
    # minimise (u1)^2 + (u2 - 0.5)^2 + ρ s^2 with u1 + s >= 3: u1 = 1 (box), s = 2.
    u_nom = torch.tensor([[0.0, 0.5]], dtype=F64)
    A = torch.tensor([[[1.0, 0.0]]], dtype=F64)
    l = torch.tensor([[3.0]], dtype=F64)
    lo, hi = -torch.ones(2, dtype=F64), torch.ones(2, dtype=F64)
    for backend in BACKENDS:
        u, info = SafetyFilter(backend, slack_penalty=1e6).solve(u_nom, A, l, lo, hi)
        assert info.status.tolist() == [SLACK] and info.infeasible.all() and not info.solved.any()
        torch.testing.assert_close(u, torch.tensor([[1.0, 0.5]], dtype=F64), atol=1e-9, rtol=0)
        torch.testing.assert_close(info.slack, torch.tensor([2.0], dtype=F64), atol=1e-9, rtol=0)
    # box [-2, 2]^2, ρ = 4: unboxed the split would be u1 = 2.4, s = 0.6; the box caps u1 at 2, so
    # s = 1 (multiplier λ = ρ s = 4, u1 = clip(0 + λ) = 2)
    narrow = torch.tensor([2.0, 2.0], dtype=F64)
    for backend in BACKENDS:
        u, info = SafetyFilter(backend, slack_penalty=4.0).solve(u_nom, A, l, -narrow, narrow)
        assert info.status.tolist() == [SLACK]
        torch.testing.assert_close(u, torch.tensor([[2.0, 0.5]], dtype=F64), atol=1e-8, rtol=0)
        torch.testing.assert_close(info.slack, torch.tensor([1.0], dtype=F64), atol=1e-8, rtol=0)


def test_slack_penalty_trades_control_against_violation():
    # one row u1 + u2 >= 8 over the box [-1, 3]^2 (at most 6) at u_nom = (0, 0): infeasible. The slack
    # problem weighs the unit row's violation: min 2t² + ρ (8 − 2t)²/2 at u = (t, t). ρ = 0.5:
    # 4t = 8 − 2t, t = 4/3, slack 8 − 8/3 = 16/3. A large ρ pushes u to the box corner (3, 3).
    u_nom = torch.zeros(1, 2, dtype=F64)
    A = torch.tensor([[[1.0, 1.0]]], dtype=F64)
    lo, hi = -torch.ones(2, dtype=F64), 3 * torch.ones(2, dtype=F64)
    l = torch.tensor([[8.0]], dtype=F64)
    for backend in BACKENDS:
        u_small, info_small = SafetyFilter(backend, slack_penalty=0.5).solve(u_nom, A, l, lo, hi)
        u_big, _ = SafetyFilter(backend, slack_penalty=1e6).solve(u_nom, A, l, lo, hi)
        torch.testing.assert_close(u_small, torch.full((1, 2), 4 / 3, dtype=F64), atol=1e-9, rtol=0)
        torch.testing.assert_close(info_small.slack, torch.tensor([16 / 3], dtype=F64), atol=1e-9, rtol=0)
        torch.testing.assert_close(u_big, torch.tensor([[3.0, 3.0]], dtype=F64), atol=1e-9, rtol=0)


def test_zero_rows_are_ignored_or_force_slack():
    u_nom, A, l, lo, hi = feasible_batch(4, 4, 2, seed=5)
    A[:, 1] = 0.0
    l[:2, 1] = -0.5  # 0 ≥ -0.5 always holds
    l[2:, 1] = 0.25  # 0 ≥ 0.25 never holds
    for backend in ("qp_kernel", "proxsuite", "daqp", "auto"):
        u, info = SafetyFilter(backend).solve(u_nom, A, l, lo, hi)
        assert info.status.tolist() == [SOLVED, SOLVED, SLACK, SLACK], backend
        torch.testing.assert_close(info.slack[2:], torch.full((2,), 0.25, dtype=F64), atol=1e-9, rtol=0)
        one_row, _ = SafetyFilter("closed_form").solve(u_nom, A[:, :1], l[:, :1], lo, hi)
        # the zero row changes nothing about u (solved) and only adds its constant slack otherwise
        assert (u[:2] - one_row[:2]).abs().max() < 1e-6
        assert (A[2:, 0] * u[2:]).sum(1).ge(l[2:, 0] - 1e-6).all()


def test_batchqp_is_kept_per_shape_and_updated_in_place():
    f = SafetyFilter("proxsuite")
    f.solve(*feasible_batch(16, 7, 4, seed=21))
    batch = f._batches[(16, 7, 4)]
    second = feasible_batch(16, 7, 4, seed=22)
    u, info = f.solve(*second)
    assert f._batches[(16, 7, 4)] is batch
    assert info.solved.all() and not info.exact_fallback.any()
    assert (u - reference(*second)).abs().max() < 1e-9
    f.solve(*feasible_batch(8, 7, 4, seed=23))
    assert f._batches[(16, 7, 4)] is batch and (8, 7, 4) in f._batches  # a new shape adds a batch


def test_float32_in_float32_out_and_shared_box():
    u_nom, A, l, lo, hi = feasible_batch(16, 4, 4, seed=9)
    box_lo, box_hi = lo[0], hi[0]
    u64, info64 = SafetyFilter("proxsuite").solve(u_nom, A, l, box_lo, box_hi)
    u64_rows, _ = SafetyFilter("proxsuite").solve(u_nom, A, l, box_lo.expand(16, 4), box_hi.expand(16, 4))
    assert (u64 - u64_rows).abs().max() < 1e-9
    args32 = [t.float() for t in (u_nom, A, l, box_lo, box_hi)]
    for backend in ("qp_kernel", "proxsuite", "daqp", "auto"):
        u32, info32 = SafetyFilter(backend).solve(*args32)
        assert u32.dtype == torch.float32 and info32.slack.dtype == torch.float32
        assert info32.status.dtype == torch.int8 and info32.iterations.dtype == torch.int32
        # float32 rounding of the inputs, and (kernel) rows tightened by the rounding of u
        assert (u32.double() - SafetyFilter(backend).solve(*[t.double() for t in args32])[0]).abs().max() < 1e-5
        assert info32.solved.all(), backend


def test_filter_info_fields_are_per_world_tensors():
    args = feasible_batch(5, 4, 4, seed=2)
    _, info = SafetyFilter().solve(*args)
    assert isinstance(info, FilterInfo)
    for name in ("status", "solved", "infeasible", "slack", "iterations", "exact_fallback"):
        assert getattr(info, name).shape == (5,), name
    assert info.solved.dtype == torch.bool and torch.equal(info.solved, info.status == SOLVED)


def _bad_inputs():
    u_nom, A, l, lo, hi = feasible_batch(3, 4, 2, seed=0)
    nan_A = A.clone()
    nan_A[0, 0, 0] = math.nan
    plus_inf_l = l.clone()
    plus_inf_l[1, 0] = math.inf
    return [
        ("u_nom", (u_nom[0], A, l, lo, hi)),
        ("A", (u_nom, A[:, :, :3], l, lo, hi)),
        ("l", (u_nom, A, l[:, :1], lo, hi)),
        ("u_min", (u_nom, A, l, lo[:, :2], hi)),
        ("u_max", (u_nom, A, l, lo, hi[:2])),
        ("A", (u_nom, nan_A, l, lo, hi)),
        ("l", (u_nom, A, plus_inf_l, lo, hi)),
        ("u_min, u_max", (u_nom, A, l, hi, lo)),
        ("dtype", (u_nom.int(), A, l, lo, hi)),
        ("A: dtype", (u_nom, A.float(), l, lo, hi)),
        ("u_max", (u_nom, A, l, lo, "wide")),
        ("u_max", (u_nom, A, l, lo, [1.0, 2.0])),  # floats are accepted, n of them
    ]


@pytest.mark.parametrize("name,args", _bad_inputs())
def test_bad_inputs_raise_value_error_naming_the_parameter(name, args):
    with pytest.raises(ValueError, match=name):
        SafetyFilter().solve(*args)


@pytest.mark.parametrize("kwargs,name", [
    ({"backend": "osqp"}, "backend"), ({"slack_penalty": 0.0}, "slack_penalty"),
    ({"slack_penalty": math.inf}, "slack_penalty"), ({"num_threads": 0}, "num_threads"),
])
def test_bad_settings_raise_value_error(kwargs, name):
    with pytest.raises(ValueError, match=name):
        SafetyFilter(**kwargs)


def test_unknown_backend_message_lists_accepted_names():
    with pytest.raises(ValueError, match="closed_form.*daqp.*proxsuite.*qp_kernel"):
        SafetyFilter("osqp")


def test_no_rows_gives_clipped_nominal_and_empty_batch_is_fine():
    u_nom, A, l, lo, hi = feasible_batch(6, 4, 0, seed=4)
    for backend in BACKENDS:
        u, info = SafetyFilter(backend).solve(u_nom, A, l, lo, hi)
        assert (u - torch.minimum(torch.maximum(u_nom, lo), hi)).abs().max() < 1e-8 and info.solved.all(), backend
    u, info = SafetyFilter().solve(*feasible_batch(0, 4, 2, seed=4))
    assert u.shape == (0, 4) and info.status.shape == (0,)


def weighted_by_daqp(u_nom, A, l, lo, hi, s):
    """DAQP on min Σ ((u − u_nom)/s)² directly (Hessian diag(1/s²)), one world, numpy."""
    act = np.isfinite(l)
    H = np.diag(1.0 / s**2)
    x, _, flag, _ = daqp.solve(H, -H @ u_nom, np.ascontiguousarray(A[act]), np.r_[hi, np.full(int(act.sum()), np.inf)],
                               np.r_[lo, l[act]], primal_tol=1e-12)
    assert flag == 1
    return x


@pytest.mark.parametrize("backend,c", [("closed_form", 1), ("proxsuite", 1), ("proxsuite", 4), ("daqp", 4),
                                       ("qp_kernel", 4), ("auto", 4)])
def test_scaled_objective_matches_a_direct_weighted_solve(backend, c):
    u_nom, A, l, lo, hi = feasible_batch(16, 4, c, seed=31 + c)
    s = torch.tensor([70.0, 1.0, 5.0, 0.2], dtype=F64)  # inputs in very different units
    lo, hi, u_nom = lo * s, hi * s, u_nom * s  # a box and nominal on those scales
    A = A / s  # rows of comparable authority per unit range
    u, info = SafetyFilter(backend).solve(u_nom, A, l, lo, hi, scale=s)
    assert info.solved.all()
    ref = torch.from_numpy(np.stack([weighted_by_daqp(*(t[i].numpy() for t in (u_nom, A, l, lo, hi)), s.numpy())
                                     for i in range(16)]))
    assert ((u - ref) / s).abs().max() < 1e-9
    # the unweighted projection is a different point: the scale matters
    u_plain, _ = SafetyFilter(backend).solve(u_nom, A, l, lo, hi)
    assert ((u_plain - ref) / s).abs().max() > 1e-2


@pytest.mark.parametrize("scale,match", [
    (torch.ones(3, dtype=F64), r"scale: expected shape \[n=4\]"),
    (torch.tensor([1.0, 0.0, 1.0, 1.0], dtype=F64), "scale: must be finite and > 0"),
    (torch.ones(4), "scale: expected a torch.Tensor of u_nom's dtype"),
])
def test_bad_scale_raises_value_error(scale, match):
    u_nom, A, l, lo, hi = feasible_batch(2, 4, 1, seed=0)
    with pytest.raises(ValueError, match=match):
        SafetyFilter().solve(u_nom, A, l, lo, hi, scale=scale)


# ----------------------------------------------------------------------------- regressions (issue #11)

MULTI_ROW = [b for b in BACKENDS if b != "closed_form"]


def one_world(u_nom, A, l, lo, hi, dtype=F64):
    return [torch.tensor(x, dtype=dtype)[None] for x in (u_nom, A, l)] + [torch.tensor(x, dtype=dtype) for x in (lo, hi)]


@pytest.mark.parametrize("backend", MULTI_ROW)
def test_slack_weighs_unit_rows_whatever_their_length(backend):
    # n = 1, box [-10, 10], u_nom = 0, rows 1e6 u >= 1e6 (u >= 1) and -u >= 0 (u <= 0): infeasible.
    # The slack problem u² + ρ (1 − u)² + ρ u² has its minimum at u = ρ / (1 + 2ρ); a cap on the
    # weight of the long row (the old behaviour) gave 0.990099 at every ρ.
    rho = 1e6
    args = one_world([0.0], [[1e6], [-1.0]], [1e6, 0.0], [-10.0], [10.0])
    u, info = SafetyFilter(backend, slack_penalty=rho).solve(*args)
    assert info.status.tolist() == [SLACK]
    assert abs(float(u[0, 0]) - rho / (1 + 2 * rho)) < 1e-12
    assert abs(float(info.slack[0]) - 1e6 * (1 - rho / (1 + 2 * rho))) < 1e-3


@pytest.mark.parametrize("backend", MULTI_ROW)
def test_tiny_rows_give_a_finite_slack_optimum(backend):
    # rows of norm ~1e-7 (DAQP once returned x = NaN with "solved" on the capped slack weight)
    args = one_world([0.0, 0.0], [[1e-7, 0.0], [-1e-7, 0.0]], [2e-7, 0.5e-7], [-1.0, -1.0], [1.0, 1.0])
    u, info = SafetyFilter(backend, slack_penalty=1e6).solve(*args)
    # unit rows u1 >= 2 and u1 <= -0.5, box [-1, 1]: min u1² + ρ (2 − u1)² + ρ (u1 + 0.5)² over the box
    rho = 1e6
    assert info.status.tolist() == [SLACK] and torch.isfinite(u).all()
    assert abs(float(u[0, 0]) - 1.5 * rho / (1 + 2 * rho)) < 1e-12 and float(u[0, 1]) == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("magnitude", [1e200, 1e-200])
def test_row_norms_neither_overflow_nor_underflow(backend, magnitude):
    # the same half-space u1 + u2 >= 1 written with huge or tiny coefficients: the same answer
    plain = one_world([-2.0, 0.0], [[1.0, 1.0]], [1.0], [-1.0, -1.0], [1.0, 1.0])
    scaled = one_world([-2.0, 0.0], [[magnitude, magnitude]], [magnitude], [-1.0, -1.0], [1.0, 1.0])
    u, info = SafetyFilter(backend).solve(*scaled)
    assert info.status.tolist() == [SOLVED]
    torch.testing.assert_close(u, SafetyFilter(backend).solve(*plain)[0], atol=1e-12, rtol=0)
    torch.testing.assert_close(u, torch.tensor([[0.0, 1.0]], dtype=F64), atol=1e-12, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_far_nominal_is_projected_to_rounding_of_its_size(backend):
    # u_nom 1e12 box widths away: the answer is exact up to |u_nom|·eps (the rounding of the input)
    u_nom = np.array([1e12, 3e12])
    args = one_world(u_nom, [[1.0, -1.0]], [0.5], [-1.0, -1.0], [1.0, 1.0])
    u, info = SafetyFilter(backend).solve(*args)
    exact = exact_by_enumeration(u_nom, np.array([[1.0, -1.0]]), np.array([0.5]), -np.ones(2), np.ones(2))
    assert info.status.tolist() == [SOLVED]
    assert np.abs(u[0].numpy() - exact).max() <= 4e12 * np.finfo(float).eps
    assert float(u[0, 0] - u[0, 1]) >= 0.5 - 1e-8


@pytest.mark.parametrize("backend", ["qp_kernel", "auto"])
def test_a_far_nominal_with_extreme_rows_matches_extended_precision(backend):
    # found by the fuzz: rows of norm 1e200, 1e6 and 1e-200, u_nom ~1e13 (1.8e12 box half-widths
    # away). The exact projection below was found by enumerating every face in 60-digit arithmetic;
    # DAQP returned a point 0.025 away and outside the box.
    u_nom = [-5662503531997.246, 12779597044986.188, -8038990730800.99, 1015836683113.2432, -15139096545203.508]
    A = [[-5.325139558795937e+199, -9.068808197747213e+198, 8.004061164857491e+199, 2.5013542477400323e+199,
          7.06178203150165e+198],
         [263476.63394013874, -624814.8213621601, -459297.75166487193, 515321.62853495945, 252340.43840299768],
         [-1.174995073370673e-201, 7.046459361976008e-202, 3.5339270383917334e-201, 5.861596598687639e-201,
          -7.160719634487317e-201]]
    l = [4.071580327254154e+199, 6830496.697121486, -4.1778299794032324e-200]
    lo = np.array([15.056709502016918, -3.011871336392731, -1.0398402937389042, -10.502192379237318, 6.711771103786807])
    hi = np.array([15.056709502016918, 6.127256992971448, 7.550012729019687, 6.614054827975006, 10.369072057504757])
    v_exact = np.array([0.0, -0.5087793301405008, 0.5018537602763214, 1.0, -0.21367423065593855])
    sigma = (0.5 * (hi - lo)).max()
    u, info = SafetyFilter(backend).solve(*one_world(u_nom, A, l, lo, hi))
    assert info.status.tolist() == [SOLVED]
    assert np.abs((u[0].numpy() - 0.5 * (lo + hi)) / sigma - v_exact).max() < 1e-12


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_solved_worlds_hold_their_rows_after_the_cast(backend):
    c = 1 if backend == "closed_form" else 4
    u_nom, A, l, lo, hi = (t.float() for t in feasible_batch(256, 7, c, seed=41))
    lo, hi = lo + 100.0, hi + 100.0  # a box away from zero: float32 rounding of u is ~1e-5 there
    l = l + torch.einsum("icn,n->ic", A, torch.full((7,), 100.0))
    u, info = SafetyFilter(backend).solve(u_nom, A, l, lo, hi)
    assert u.dtype == torch.float32 and info.solved.any()
    A64, u64, l64 = A.double(), u.double(), l.double()
    gap = (l64 - torch.einsum("icn,in->ic", A64, u64)) / A64.norm(dim=2)
    sigma = 0.5 * (hi - lo).double().amax(1, keepdim=True)
    assert ((gap / sigma)[info.solved] <= 1e-8).all()
    assert ((u >= lo) & (u <= hi)).all()


@pytest.mark.parametrize("backend", MULTI_ROW)
def test_nearly_parallel_rows_and_scale_are_exact(backend):
    u_nom, A, l, lo, hi = feasible_batch(32, 7, 4, seed=43)
    A[:, 1] = A[:, 0] + 1e-7 * torch.randn(32, 7, generator=torch.Generator().manual_seed(0), dtype=F64)
    l[:, 1] = l[:, 0]
    s = torch.tensor([70.0, 1.0, 5.0, 0.2, 1.0, 3.0, 0.5], dtype=F64)
    args = (u_nom * s, A / s, l, lo * s, hi * s)
    u, info = SafetyFilter(backend).solve(*args, scale=s)
    ref, _ = SafetyFilter("daqp").solve(*args, scale=s)
    assert info.solved.all()
    assert ((u - ref) / s).abs().max() < 1e-9
