"""mCBF rows: analytic HOCBF rows for a double integrator, and the robust rows certify the true
constraint for every state and environment in the fiber."""

import pytest
import torch

from bundlewarp.mcbf import barrier_rows, box_barrier, linear_class_k, sphere_barrier

R = 0.2


def double_integrator(z, u):
    return torch.cat([z[:, 3:], u], dim=1)


def sphere(z, env):
    return sphere_barrier(z[:, :3], env, R).unsqueeze(1)


def sample(n, seed):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64)
    p = p / p.norm(dim=1, keepdim=True) * (R + 0.05 + 0.5 * torch.rand(n, 1, generator=g, dtype=torch.float64))
    v = 0.5 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    env = 0.02 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    u = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return torch.cat([p + env, v], 1), env, u


def test_hocbf_rows_match_closed_form_for_double_integrator():
    z, env, u = sample(64, 0)
    a1, a2 = 2.0, 3.0
    rows = barrier_rows(sphere, double_integrator, z, env, u, config_dim=3, alpha1=a1, alpha2=a2)
    r = z[:, :3] - env
    d = r.norm(dim=1, keepdim=True)
    nrm, v = r / d, z[:, 3:]
    nv = (nrm * v).sum(1)
    b = d.squeeze(1) - R
    psi1 = nv + a1 * b
    drift = ((v * v).sum(1) - nv**2) / d.squeeze(1) + a1 * nv + a2 * psi1
    torch.testing.assert_close(rows.A[:, 0], nrm, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(rows.l[:, 0], -drift, atol=1e-10, rtol=1e-10)
    assert torch.all(rows.margin == 0)


def test_relative_degree_one_rows():
    """Single integrator ṗ = u: ∇b·u + α b ≥ 0."""
    g = torch.Generator().manual_seed(1)
    p = torch.randn(32, 3, generator=g, dtype=torch.float64) + 1.0
    env = torch.zeros(32, 3, dtype=torch.float64)
    rows = barrier_rows(sphere, lambda z, u: u, p, env, torch.zeros(32, 3, dtype=torch.float64),
                        config_dim=3, relative_degree=1, alpha1=0.5)
    nrm = p / p.norm(dim=1, keepdim=True)
    torch.testing.assert_close(rows.A[:, 0], nrm)
    torch.testing.assert_close(rows.l[:, 0], -0.5 * (p.norm(dim=1) - R))


def true_constraint(z, env, u, a1, a2):
    """The HOCBF condition of the true barrier (no measurement margin) at the true point."""
    r = z[:, :3] - env
    d = r.norm(dim=1)
    nrm, v = r / d.unsqueeze(1), z[:, 3:]
    nv = (nrm * v).sum(1)
    psi1 = nv + a1 * (d - R)
    return (nrm * u).sum(1) + ((v * v).sum(1) - nv**2) / d + a1 * nv + a2 * psi1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_robust_rows_certify_every_point_in_the_fiber(seed):
    """Any u satisfying the robust row satisfies the true HOCBF condition at every fiber point
    (box on z, ball on env), sampled densely, including the box corners."""
    n, a1, a2 = 256, 2.0, 2.0
    z_meas, env_meas, _ = sample(n, seed)
    z_rad = torch.cat([torch.full((n, 3), 0.01), torch.full((n, 3), 0.03)], 1).double()
    env_rad = torch.full((n,), 0.01, dtype=torch.float64)
    rows = barrier_rows(sphere, double_integrator, z_meas, env_meas, torch.zeros(n, 3, dtype=torch.float64),
                        config_dim=3, alpha1=a1, alpha2=a2, z_radius=z_rad, env_radius=env_rad)
    a, l = rows.A[:, 0], rows.l[:, 0]
    u = a * (l / (a * a).sum(1)).unsqueeze(1)  # on the robust row's boundary: the hardest admissible u
    g = torch.Generator().manual_seed(100 + seed)
    worst = torch.full((n,), float("inf"), dtype=torch.float64)
    for _ in range(200):
        corner = torch.sign(torch.randn(n, 6, generator=g, dtype=torch.float64))
        z_true = z_meas + corner * z_rad
        e = torch.randn(n, 3, generator=g, dtype=torch.float64)
        env_true = env_meas + e / e.norm(dim=1, keepdim=True) * env_rad.unsqueeze(1)
        worst = torch.minimum(worst, true_constraint(z_true, env_true, u, a1, a2))
    assert (worst >= -1e-9).all(), worst.min()
    # and the margin is not vacuous: it is of the order of the radii times the gradients
    assert (rows.margin[:, 0] > 0).all() and (rows.margin[:, 0] < 10.0).all()


def test_margin_grows_with_radius():
    z, env, u = sample(16, 3)
    small = barrier_rows(sphere, double_integrator, z, env, u, 3, z_radius=torch.full_like(z, 1e-3),
                         env_radius=torch.full((16,), 1e-3, dtype=torch.float64))
    big = barrier_rows(sphere, double_integrator, z, env, u, 3, z_radius=torch.full_like(z, 1e-2),
                       env_radius=torch.full((16,), 1e-2, dtype=torch.float64))
    assert (big.l > small.l).all()
    assert (big.margin > small.margin).all()


def test_box_barrier_signed_distance():
    c = torch.zeros(4, 3)
    half = torch.tensor([0.05, 0.05, 0.05])
    p = torch.tensor([[0.15, 0.0, 0.0], [0.0, 0.0, 0.0], [0.15, 0.15, 0.0], [0.03, 0.0, 0.0]])
    d = box_barrier(p, c, half, margin=0.05)
    expected = torch.tensor([0.10, -0.05, (2 * 0.1**2) ** 0.5, -0.02]) - 0.05
    torch.testing.assert_close(d, expected)


def test_class_k_and_bad_inputs():
    with pytest.raises(ValueError, match="gain"):
        linear_class_k(0.0)
    z, env, u = sample(4, 0)
    with pytest.raises(ValueError, match="config_dim"):
        barrier_rows(sphere, double_integrator, z, env, u, config_dim=2)
    with pytest.raises(ValueError, match="relative_degree"):
        barrier_rows(sphere, double_integrator, z, env, u, 3, relative_degree=3)
    bad = z.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="z"):
        barrier_rows(sphere, double_integrator, bad, env, u, 3)
    with pytest.raises(ValueError, match="u_nom"):
        barrier_rows(sphere, double_integrator, z, env, u[:2], 3)


def test_model_error_lowers_the_row_by_its_worst_case():
    """For the double integrator ∂C/∂q̈ = n, so a bound ρ on |q̈ − f̂| lowers the row by Σ|n_j|ρ_j;
    the position-rate part of the bound is irrelevant (q̇ is read from the state, not the model)."""
    z, env, u = sample(32, 4)
    kw = dict(z_radius=torch.full_like(z, 1e-3), env_radius=torch.full((32,), 1e-3, dtype=torch.float64))
    base = barrier_rows(sphere, double_integrator, z, env, u, 3, **kw)
    rho = torch.tensor([5.0, 5.0, 5.0, 0.1, 0.2, 0.3], dtype=torch.float64)
    tight = barrier_rows(sphere, double_integrator, z, env, u, 3, model_error=rho, **kw)
    nrm = (z[:, :3] - env) / (z[:, :3] - env).norm(dim=1, keepdim=True)
    torch.testing.assert_close(tight.l[:, 0] - base.l[:, 0], (nrm.abs() * rho[3:]).sum(1))
