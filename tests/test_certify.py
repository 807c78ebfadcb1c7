"""certify_action: the one-call certificate. Its control meets the barrier rows and is the QP
optimum (against Clarabel, an independent interior-point solver); relative degree 2 gives the
closed-form HOCBF bound of a double integrator; the measured fiber keeps the true state safe; a
scene's barrier and a NeuralODE plug in; bad input is named."""

import clarabel
import numpy as np
import pytest
import torch
from scipy import sparse

from bundlewarp import NeuralODE, certify_action
from bundlewarp.certify import ControlAffine
from point_scene import PointScene


@pytest.fixture(autouse=True)
def float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def clarabel_projection(u_nom, A, l, lo, hi):
    """``argmin ‖u − u_nom‖² s.t. A u ≥ l, lo ≤ u ≤ hi`` for one world (numpy), by Clarabel."""
    m = u_nom.shape[0]
    G = np.vstack([-A, np.eye(m), -np.eye(m)])
    h = np.r_[-l, hi, -lo]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    sol = clarabel.DefaultSolver(sparse.csc_matrix(np.eye(m)), -u_nom, sparse.csc_matrix(G), h,
                                 [clarabel.NonnegativeConeT(G.shape[0])], settings).solve()
    assert str(sol.status) == "Solved"
    return np.array(sol.x)


def double_integrator(dims=1):
    """ẋ = [v, u] for x = [p, v] (``dims`` axes), as drift and input matrix."""
    B = torch.cat([torch.zeros(dims, dims), torch.eye(dims)])
    return ControlAffine(lambda x: torch.cat([x[:, dims:], torch.zeros_like(x[:, dims:])], 1),
                         lambda x: B.expand(x.shape[0], 2 * dims, dims))


def test_relative_degree_two_gives_the_closed_form_hocbf_bound():
    """Wall at p = 1 for ẍ = u: the measurement-aware HOCBF row is
    u ≤ α1α2(1 − p − δp) − (α1 + α2)(v + δv); the certified u is u_nom capped there, then boxed."""
    g = torch.Generator().manual_seed(0)
    n, a1, a2, dp, dv = 64, 2.0, 3.0, 0.01, 0.05
    x = torch.stack([torch.rand(n, generator=g) * 0.9, 2 * torch.randn(n, generator=g)], 1)
    u_nom = 4 * torch.randn(n, 1, generator=g)
    u, info = certify_action(double_integrator(), lambda x: 1.0 - x[:, 0], x, u_nom, radius=[dp, dv],
                             u_min=-5.0, u_max=5.0, relative_degree=2, alpha1=a1, alpha2=a2)
    cap = a1 * a2 * (1 - x[:, 0] - dp) - (a1 + a2) * (x[:, 1] + dv)
    want = torch.minimum(u_nom[:, 0], cap)
    feasible = cap >= -5.0
    torch.testing.assert_close(u[feasible, 0], want[feasible].clamp(-5.0, 5.0), rtol=0, atol=1e-10)
    assert info.success[feasible].all() and (info.status[~feasible] == 1).all()
    assert (info.active[:, 0] == (u_nom[:, 0].clamp(-5.0, 5.0) > cap)).all()  # binding, or violated (slack)
    torch.testing.assert_close(info.margin[:, 0], torch.full((n,), a1 * a2 * dp + (a1 + a2) * dv))
    torch.testing.assert_close(info.b0[:, 0], 1.0 - x[:, 0])


def test_solution_meets_its_rows_and_is_the_qp_optimum():
    """A 2-D double integrator with two circular obstacles (c = 2 rows, m = 2): every solved world
    satisfies A u ≥ l and matches Clarabel's projection."""
    g = torch.Generator().manual_seed(1)
    n = 32
    centres = torch.tensor([[1.0, 0.0], [0.0, 1.2]])

    def barrier(x):
        return (x[:, None, :2] - centres).norm(dim=-1) - 0.3

    x = torch.cat([0.4 * torch.randn(n, 2, generator=g), torch.randn(n, 2, generator=g)], 1)
    u_nom = 3 * torch.randn(n, 2, generator=g)
    lo, hi = torch.tensor([-4.0, -3.0]), torch.tensor([4.0, 3.0])
    u, info = certify_action(double_integrator(2), barrier, x, u_nom, radius=0.02, u_min=lo, u_max=hi,
                             relative_degree=2, alpha1=1.5, alpha2=2.5)
    A, l = info.rows.A, info.rows.l
    assert A.shape == (n, 2, 2) and info.active.shape == (n, 2)
    ok = info.success
    assert ok.sum() >= n // 2 and info.active[ok].any()
    assert ((A @ u[:, :, None])[:, :, 0] - l)[ok].min() >= -1e-9
    for i in torch.nonzero(ok).flatten().tolist():
        ref = clarabel_projection(u_nom[i].numpy(), A[i].numpy(), l[i].numpy(), lo.numpy(), hi.numpy())
        np.testing.assert_allclose(u[i].numpy(), ref, atol=1e-6)


def test_certified_controls_keep_the_true_state_safe_under_measurement_noise():
    """Closed loop of a 1-D double integrator pushed at the wall p = 1, the filter seeing readings
    off by up to δ: the true position never crosses the wall (20 seeded worlds, 400 steps); with
    the measurement taken as exact (radius 0) some worlds cross."""
    def run(radius):
        g = torch.Generator().manual_seed(2)
        n, dt, delta = 20, 0.01, torch.tensor([0.05, 0.2])
        x = torch.zeros(n, 2)
        worst = torch.full((n,), float("inf"))
        for _ in range(400):
            y = x + delta * (2 * torch.rand(n, 2, generator=g) - 1)
            u, _ = certify_action(double_integrator(), lambda z: 1.0 - z[:, 0], y, torch.full((n, 1), 3.0),
                                  radius=radius, u_min=-6.0, u_max=6.0, relative_degree=2, alpha1=3.0, alpha2=3.0)
            x = torch.cat([x[:, :1] + dt * x[:, 1:] + 0.5 * dt ** 2 * u, x[:, 1:] + dt * u], 1)
            worst = torch.minimum(worst, 1.0 - x[:, 0])
        return worst

    assert run(torch.tensor([0.05, 0.2])).min() >= 0.0
    assert run(0.0).min() < 0.0


def test_one_world_unbatched_and_a_neural_ode():
    """An untrained control-affine NeuralODE on x = [p, v] (float64), one unbatched world: the
    result equals the batched call's, and meets the row."""
    torch.manual_seed(0)
    model = NeuralODE(2, 1, hidden=(8,), control_affine=True).double()
    x, u_nom = torch.tensor([0.8, 1.0]), torch.tensor([5.0])
    kw = dict(radius=[0.01, 0.01], u_min=-10.0, u_max=10.0, relative_degree=2)
    u1, info1 = certify_action(model, lambda z: 1.0 - z[:, 0], x, u_nom, **kw)
    uN, _ = certify_action(model, lambda z: 1.0 - z[:, 0], x[None], u_nom[None], **kw)
    assert u1.shape == (1,) and torch.equal(u1, uN[0])
    assert info1.success.all() and (info1.rows.A[0] @ u1 - info1.rows.l[0] >= -1e-9).all()


def test_a_scene_as_the_barrier_brings_its_bounds_and_degree():
    """PointScene (obstacle sphere, ṗ = v, v̇ = u − c v): the scene's barrier, bounds and relative
    degree are used; the rows match barrier_rows on its true model."""
    from bundlewarp.mcbf import barrier_rows
    scene = PointScene(6, seed=0)
    x = scene.reset(0).x0 + torch.tensor([0.3, 0.0, 0.0, 1.0, 0.0, 0.0])
    env = scene.obstacle[:, :3].to(x)
    u, info = certify_action(scene.true_model, scene, x.double(), torch.full((6, 3), 3.0), radius=0.01, env=env,
                             env_radius=0.02)
    rows = barrier_rows(scene.barrier, scene.true_model, x, env, torch.full((6, 3), 3.0), 3, 2,
                        z_radius=torch.full((6, 6), 0.01), env_radius=torch.full((6,), 0.02))
    torch.testing.assert_close(info.rows.l, rows.l)
    assert (u.abs() <= 3.0 + 1e-12).all() and info.success.all()


def test_position_barrier_at_relative_degree_one_is_refused_with_the_fix():
    with pytest.raises(ValueError, match="relative_degree: .*pass relative_degree=2"):
        certify_action(double_integrator(), lambda z: 1.0 - z[:, 0], torch.zeros(3, 2), torch.ones(3, 1),
                       u_min=-1.0, u_max=1.0)


@pytest.mark.parametrize("kwargs, words", [
    (dict(radius=[0.1, 0.1, 0.1]), r"radius: shape \(3,\); accepted: a float, \[2\] or \[3, 2\]"),
    (dict(radius=-0.1), "radius: accepted: finite values >= 0"),
    (dict(u_min=None), "u_min, u_max: accepted: finite bounds"),
    (dict(u_max=[1.0, 2.0]), r"u_max: shape \(2,\); accepted: a float, \[1\] or \[3, 1\]"),
    (dict(relative_degree=3), "relative_degree: got 3; accepted: 1 or 2"),
])
def test_bad_arguments_are_named(kwargs, words):
    args = dict(radius=0.0, u_min=-1.0, u_max=1.0, relative_degree=2)
    args.update(kwargs)
    with pytest.raises(ValueError, match=words):
        certify_action(double_integrator(), lambda z: 1.0 - z[:, 0], torch.zeros(3, 2), torch.ones(3, 1), **args)


def test_control_affine_checks_its_parts():
    model = ControlAffine(lambda x: x, lambda x: torch.zeros(x.shape[0], 2, 2))
    with pytest.raises(ValueError, match=r"input_matrix: returned \(3, 2, 2\); accepted: \[N, n, m\] = \(3, 2, 1\)"):
        model(torch.zeros(3, 2), torch.zeros(3, 1))
