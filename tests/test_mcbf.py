"""mCBF rows: analytic HOCBF rows for a double integrator, and the robust rows certify the true
constraint for every state and environment in the fiber."""

import pytest
import torch

from bundlewarp.mcbf import _worst_case, barrier_rows, box_barrier, linear_class_k, sphere_barrier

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


# -- the row-stacked path gives the general path's rows ------------------------------------------

from bundlewarp.dynamics import NeuralODE  # noqa: E402


def _rows_both(barrier, model, z, env, u, config_dim, relative_degree, **kw):
    """(general, stacked-auto) rows; records the batch sizes the barrier saw on the auto path."""
    seen = []

    def spy(zz, ee):
        seen.append(zz.shape[0])
        return barrier(zz, ee)

    general = barrier_rows(barrier, model, z, env, u, config_dim, relative_degree, stacked=False, **kw)
    auto = barrier_rows(spy, model, z, env, u, config_dim, relative_degree, **kw)
    return general, auto, seen


def _assert_same_rows(a, b, tol=1e-10):
    for name in ("A", "l", "b0", "margin"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        scale = max(x.abs().max().item(), 1.0)
        assert (x - y).abs().max().item() <= tol * scale, (name, (x - y).abs().max().item())


def _robust_kw(z, env, blocks, model_error=True, z_rad=0.02, env_rad=0.01):
    n, d = z.shape
    kw = dict(z_radius=torch.full_like(z, z_rad), env_radius=torch.full((n, blocks), env_rad, dtype=z.dtype))
    if model_error:
        kw["model_error"] = torch.linspace(0.01, 0.1, d, dtype=z.dtype)
    return kw


class _Affine:
    """The double integrator as a model that says it is control-affine."""
    control_affine = True

    def __call__(self, z, u):
        return double_integrator(z, u)


def _neural(state_dim, control_dim, affine=True, prior=None, invariance=None, mask=None, seed=0):
    torch.manual_seed(seed)
    return NeuralODE(state_dim, control_dim, hidden=(32, 16), control_affine=affine, prior=prior,
                     invariance=invariance, input_mask=mask).double().eval()


@pytest.mark.parametrize("robust", [False, True])
def test_stacked_rows_equal_general_double_integrator(robust):
    z, env, u = sample(64, 5)
    kw = _robust_kw(z, env, 1, z_rad=0.01) if robust else {}
    two = lambda zz, ee: torch.cat([sphere(zz, ee), sphere(zz, ee + 0.1)], 1)  # noqa: E731
    for rd, zz in ((2, z), (1, z[:, :3])):
        model = _Affine() if rd == 2 else type("M", (), {"control_affine": True, "__call__": lambda s, a, b: b})()
        k = dict(kw)
        if robust:
            k["z_radius"] = k["z_radius"][:, :zz.shape[1]]
            k["model_error"] = k["model_error"][:zz.shape[1]]
        g, a, seen = _rows_both(two, model, zz, env, u, 3, rd, alpha1=2.0, alpha2=3.0, **k)
        _assert_same_rows(g, a)
        assert 2 * zz.shape[0] in seen  # the stacked batch: 2 rows x N worlds


def test_stacked_rows_equal_general_neural_ode_with_env_blocks():
    """A learned control-affine model with an input mask, two obstacle blocks with their own radii."""
    n = 48
    g = torch.Generator().manual_seed(7)
    z = torch.cat([torch.randn(n, 3, generator=g), 0.5 * torch.randn(n, 3, generator=g)], 1).double()
    env = (z[:, :3].repeat(1, 2) + 0.4 * torch.randn(n, 6, generator=g).double())
    u = torch.randn(n, 3, generator=g).double()
    mask = torch.zeros(6, 3, dtype=torch.bool)
    mask[3:] = True
    model = _neural(6, 3, mask=mask)

    def two_spheres(zz, ee):
        c = ee.reshape(ee.shape[0], 2, 3)
        return (zz[:, None, :3] - c).norm(dim=-1) - R

    kw = _robust_kw(z, env, 2)
    kw["env_radius"] = kw["env_radius"] * torch.tensor([1.0, 2.0], dtype=torch.float64)
    gen, auto, seen = _rows_both(two_spheres, model, z, env, u, 3, 2, alpha1=4.0, alpha2=4.0, **kw)
    _assert_same_rows(gen, auto)
    assert 2 * n in seen


def test_general_model_keeps_the_general_path():
    """A model that is not control-affine takes the general path by default; forced onto the
    stacked path (its linearisation at u_nom is taken the same way) it gives the same rows."""
    z, env, u = sample(32, 6)
    model = _neural(6, 3, affine=False)
    kw = _robust_kw(z, env, 1)
    gen, auto, seen = _rows_both(sphere, model, z, env, u, 3, 2, alpha1=2.0, alpha2=2.0, **kw)
    assert set(seen) == {32}  # never stacked (one row: the stacked batch would also be 32; see below)
    _assert_same_rows(gen, auto, tol=0.0)
    two = lambda zz, ee: torch.cat([sphere(zz, ee), sphere(zz, ee - 0.1)], 1)  # noqa: E731
    gen, auto, seen = _rows_both(two, model, z, env, u, 3, 2, alpha1=2.0, alpha2=2.0, **kw)
    assert set(seen) == {32}
    forced = barrier_rows(two, model, z, env, u, 3, 2, alpha1=2.0, alpha2=2.0, stacked=True, **kw)
    _assert_same_rows(gen, forced)


def test_per_world_data_falls_back_to_the_general_path():
    """A barrier that reads per-world data besides (z, env) fails the batch-independence probe
    (it would be wrong on the stacked batch), so the rows come from the general path."""
    z, env, u = sample(16, 8)
    radius = 0.1 + 0.2 * torch.rand(16, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def per_world(zz, ee):
        d = (zz[:, :3] - ee).norm(dim=1, keepdim=True)
        return torch.cat([d - radius, d - 2 * radius], 1)

    gen, auto, seen = _rows_both(per_world, _Affine(), z, env, u, 3, 2, **_robust_kw(z, env, 1))
    assert 32 not in seen
    _assert_same_rows(gen, auto, tol=0.0)


@pytest.fixture(scope="module")
def franka():
    from bundlewarp.scenes import make
    return make("franka", 6, "cpu", seed=0)


def test_stacked_rows_equal_general_franka(franka):
    """The Franka's rows (joint limits, table, cubes through the screw-Jacobian FK) on a learned
    model with the nominal rigid-body prior, float64."""
    from bundlewarp.scenes.franka import DOF
    scene = franka
    ep = scene.reset(3)
    n = scene.num_worlds
    g = torch.Generator().manual_seed(1)
    z = scene.learn_state(ep.x0).double().clone()
    z[:, DOF:] = 0.5 * torch.randn(n, DOF, generator=g, dtype=torch.float64)
    env = ep.obstacles[..., :3].reshape(n, -1).double()
    u = 5.0 * torch.randn(n, DOF, generator=g, dtype=torch.float64)
    # half the worlds with the flange right above the (first) cube: the base rotation's derivative
    # of the cube row is then zero in exact arithmetic, rounding-level in practice
    with torch.no_grad():
        above = scene.kin.flange_position(z[: n // 2, :DOF].float()).double() - torch.tensor([0.0, 0.0, 0.2]).double()
    env[: n // 2, :3] = above
    import copy

    from bundlewarp.scenes.franka import NominalArmDynamics
    kin = copy.copy(scene.kin)  # the nominal rigid-body prior in float64
    for k in ("p_parent", "R_parent", "axis", "_K", "_K2", "mass", "com", "inertia", "armature", "flange"):
        setattr(kin, k, getattr(kin, k).double())
    kw = _robust_kw(z, env, env.shape[1] // 3)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        prior = NominalArmDynamics(kin, scene.viscous_nominal.double(), scene.coulomb_nominal.double())
        model = _neural(2 * DOF, DOF, prior=prior, invariance=scene.symmetry(), mask=scene.input_structure())
        gen, auto, seen = _rows_both(scene.barrier, model, z, env, u, DOF, 2, alpha1=10.0, alpha2=10.0, **kw)
    finally:
        torch.set_default_dtype(default)
    c = gen.l.shape[1]
    assert c >= 8 and c * n in seen
    assert (gen.margin > 0).all()
    _assert_same_rows(gen, auto)


def test_stacked_rows_equal_general_quadrotor():
    from bundlewarp.scenes import make
    scene = make("quadrotor", 8, "cpu", seed=0)
    ep = scene.reset(2)
    n = scene.num_worlds
    g = torch.Generator().manual_seed(2)
    z = scene.learn_state(ep.x0).double().clone()
    z[:, 3:] = 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    env = ep.obstacles[..., :3].reshape(n, -1).double()
    u = torch.randn(n, 3, generator=g, dtype=torch.float64)
    model = _neural(6, 3, invariance=scene.symmetry(), mask=scene.input_structure())
    kw = _robust_kw(z, env, env.shape[1] // 3, z_rad=0.005)
    gen, auto, seen = _rows_both(scene.barrier, model, z, env, u, 3, 2, alpha1=4.0, alpha2=4.0, **kw)
    c = gen.l.shape[1]
    assert (c == 1 or c * n in seen)
    _assert_same_rows(gen, auto)


def test_stacked_rows_equal_general_building():
    """Relative degree 1, twelve band rows on a clock read from z, env the occupancy calendar."""
    from bundlewarp.scenes import make
    scene = make("building", 8, "cpu", seed=0)
    n, spec = scene.num_worlds, scene.spec
    g = torch.Generator().manual_seed(3)
    z = torch.cat([22.0 + 3.0 * torch.randn(n, 3, generator=g), 50.0 + 15.0 * torch.randn(n, 3, generator=g),
                   torch.rand(n, 1, generator=g) * 86400.0, torch.randn(n, spec.learn_dim - 7, generator=g)], 1).double()
    env = torch.stack([torch.full((n,), 8 * 3600.0), torch.full((n,), 18 * 3600.0)], 1).double()
    z[:4, 6] = torch.tensor([8 * 3600.0 - 600.0, 8 * 3600.0 - 100.0, 18 * 3600.0 + 200.0, 12 * 3600.0])  # on the ramps
    u = torch.rand(n, spec.control_dim, generator=g).double()
    model = _neural(spec.learn_dim, spec.control_dim)
    kw = dict(z_radius=torch.full_like(z, 0.1), env_radius=torch.full((n,), 30.0, dtype=torch.float64),
              model_error=torch.full((spec.learn_dim,), 0.01, dtype=torch.float64))
    gen, auto, seen = _rows_both(scene.barrier, model, z, env, u, spec.config_dim, 1, alpha1=0.01, **kw)
    assert gen.l.shape[1] * n in seen
    _assert_same_rows(gen, auto)


def test_worst_point_ignores_rounding_level_derivatives():
    """A derivative whose share of the first-order margin is at rounding level (zero by a symmetry
    in exact arithmetic) does not move the worst point: its sign is noise, and following it made
    the two paths' margins differ by 1e-3 in float64 on a Franka state (flange above the cube)."""
    from bundlewarp.mcbf import _fiber_worst
    z = torch.zeros(1, 3, dtype=torch.float64)
    env = torch.zeros(1, 6, dtype=torch.float64)
    gz = torch.tensor([[1.0, 1e-17, -2.0]], dtype=torch.float64)
    ge = torch.tensor([[1e-18, 0.0, 0.0, 0.0, 3.0, 4.0]], dtype=torch.float64)
    zr, er = torch.full((1, 3), 0.1, dtype=torch.float64), torch.full((1, 2), 0.5, dtype=torch.float64)
    margin = (gz.abs() * zr).sum(-1) + (ge.reshape(1, 2, 3).norm(dim=-1) * er).sum(-1)
    zw, ew = _fiber_worst(z, env, gz, ge, zr, er, margin)
    torch.testing.assert_close(zw, torch.tensor([[-0.1, 0.0, 0.1]], dtype=torch.float64))
    torch.testing.assert_close(ew, torch.tensor([[0.0, 0.0, 0.0, 0.0, -0.3, -0.4]], dtype=torch.float64))


def test_environment_margin_is_one_ball_per_block():
    """A row that reads two obstacle-centre blocks of env: its first-order worst case is the sum of
    each block's gradient norm times that block's own radius (a ball per block), and one ball over
    all of env when the radius is ``[N]``."""
    w1, w2 = torch.tensor([3.0, 0.0, 4.0]), torch.tensor([0.0, 1.0, 0.0])
    env = torch.randn(2, 6, generator=torch.Generator().manual_seed(0))
    z = torch.zeros(2, 2)

    def fn(zz, ee):
        return (ee[:, :3] @ w1 + ee[:, 3:] @ w2)[:, None]

    _, per_block = _worst_case(fn, z, env, torch.zeros_like(z), torch.tensor([[0.1, 0.3], [0.2, 0.0]]))
    assert torch.allclose(per_block[:, 0], torch.tensor([5.0 * 0.1 + 1.0 * 0.3, 5.0 * 0.2]))
    _, one_ball = _worst_case(fn, z, env, torch.zeros_like(z), torch.tensor([[0.1], [0.2]]))
    assert torch.allclose(one_ball[:, 0], torch.tensor([0.1, 0.2]) * (26.0 ** 0.5))


def test_probe_tolerates_rounding_relative_to_each_items_size():
    """float32 rounding that changes with the batch size scales with the item's whole output (a
    solve mixes its entries): an error of 1e-7 of the item's largest entry on a small entry passes
    the probe; an O(1) per-world difference (per-world data) does not."""
    from bundlewarp.mcbf import _batch_independent
    z, env, u = (t.float() for t in sample(8, 9))

    def model(jitter):
        def f(zz, uu):  # entries of 300 and 0.1; the probe's second copies round their small entries differently
            out = torch.cat([300.0 + zz[:, :1], 0.1 + 0.01 * uu[:, :1]], 1)
            later = (torch.arange(zz.shape[0]) >= 2).float()[:, None]
            return out + jitter * later * torch.tensor([0.0, 1.0])
        return f

    assert _batch_independent(sphere, model(3e-5), z, env, u) == 1
    assert _batch_independent(sphere, model(1.0), z, env, u) is None


@pytest.mark.parametrize("n", [2, 4, 8])
def test_probe_detects_sliced_per_world_data(n):
    """A barrier that slices per-world data to its batch (``data[:batch]``) reads the wrong
    world's data on any other batch: the probe sees its copies disagree, at every N (also N = 4,
    the probe's usual batch size) and N = 2 (where the data cannot even be sliced to 4)."""
    from bundlewarp.mcbf import _batch_independent
    z, env, u = sample(n, 10)
    data = 0.1 + torch.rand(n, 1, generator=torch.Generator().manual_seed(1), dtype=torch.float64)

    def sliced(zz, ee):
        return sphere(zz, ee) - data[: zz.shape[0]]

    assert _batch_independent(sphere, _Affine(), z, env, u) == 1
    assert _batch_independent(sliced, _Affine(), z, env, u) is None
