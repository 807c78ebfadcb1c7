"""The comparison's safety layers on small cases with known answers: robust-cbf's constant margin,
mr-cbf's second-order cone program (against a closed form and a brute-force search) and its
Lipschitz constants, and the method registry's recipes."""

import math
import sys
from types import SimpleNamespace

import pytest
import torch

from bundlewarp.experiments.methods import METHODS, ModelVariant, get_method
from bundlewarp.loop import Observation
from bundlewarp.mcbf import sphere_barrier
from bundlewarp.safety import FilterSettings
from bundlewarp.safety.cbf import CBFLayer
from bundlewarp.safety.mrcbf import cone_residual, lipschitz_constants, solve_socp
from bundlewarp.safety.region import OperatingRegion
from bundlewarp.safety.registry import LAYERS, SafetyContext, make_layer
from bundlewarp.safety.robust import RobustCBFLayer, constant_margin
from bundlewarp.scenes.base import SceneSpec

@pytest.fixture(autouse=True)
def float64_default():
    """float64 by default inside this module's tests only (set at import, it leaked into the
    module-level tensors of every test module collected after this one)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def plane_scene(barrier):
    """A 2-D single integrator ż = u (relative degree 1) with one barrier row."""
    spec = SceneSpec("plane", 2, 2, 2, 2, 2, dt=0.01, horizon=10, control_min=(-5.0, -5.0),
                     control_max=(5.0, 5.0), constraint_names=("wall",), goal_tolerance=0.1, relative_degree=1)
    return SimpleNamespace(spec=spec, device=torch.device("cpu"), barrier=barrier)


def wall(z, env):  # the half-plane p_0 ≥ env_0
    return (z[:, :1] - env[:, :1])


def model(z, u):
    return u


def obs_at(z, z_radius, env, env_radius):
    n = z.shape[0]
    return Observation(t=0, z_hat=z, z_meas=z, z_radius=z_radius, env=env, env_radius=env_radius, env_now=env,
                       env_now_radius=env_radius, goal=torch.zeros(n, 2), y=z, radius=z_radius)


def test_robust_margin_is_the_closed_form_constant_and_dominates_mcbf():
    # wall at env_0 = 0; state radius grows with the distance to it (γ = 0.1): mcbf's rise of l is
    # α1·(δz_0(x) + δe) + model_error_0; robust-cbf's is the same with the region's largest δz_0
    scene, s = plane_scene(wall), FilterSettings(alpha1=3.0)
    me = torch.tensor([0.05, 0.0])
    g = torch.Generator().manual_seed(0)
    zs = torch.rand(64, 2, generator=g) * torch.tensor([2.0, 1.0]) - torch.tensor([0.1, 0.5])
    rs = 0.1 * zs[:, :1].abs().expand(-1, 2).clone()
    region = OperatingRegion(zs, rs)
    env = torch.zeros(64, 1)
    want = 3.0 * (rs[:, 0].max() + 0.02) + 0.05
    got = constant_margin(scene, model, s, zs, env, region.max_radius(), torch.tensor([0.02]), me)
    assert got.shape == (1,) and torch.allclose(got, want.reshape(1), atol=1e-9)
    robust = RobustCBFLayer(scene, model, region, s, model_error=me)
    aware = CBFLayer(scene, model, s, measurement_aware=True, model_error=me)
    blind = CBFLayer(scene, model, s, measurement_aware=False)
    u_nom = torch.full((8, 2), -4.0)  # every world drives into the wall
    margins = []
    for part in (slice(0, 8), slice(8, 16)):  # two batches of states of the region
        z = zs[part]
        o = obs_at(z, 0.1 * z[:, :1].abs().expand(-1, 2).clone(), torch.zeros(8, 1), torch.full((8, 1), 0.02))
        _, info = robust.act(o, u_nom)
        margins.append(info.margin)
        mcbf_rise = aware.rows(o, u_nom).l - blind.rows(o, u_nom, fused=True).l
        assert (info.margin >= mcbf_rise - 1e-12).all() and (info.margin > mcbf_rise + 1e-3).any()
    assert torch.equal(margins[0], margins[1]) and (margins[0] == margins[0][0, 0]).all()  # constant
    assert torch.allclose(margins[0][0, 0], want)
    # the filtered control keeps the raised row: u_0 ≥ (M − α1·b)/1 at every world
    o = obs_at(zs[:8], torch.zeros(8, 2), torch.zeros(8, 1), torch.full((8, 1), 0.02))
    u, info = robust.act(o, u_nom)
    assert (u[:, 0] >= want - 3.0 * o.z_meas[:, 0] - 1e-6).all() and (info.status == 0).all()


def test_socp_matches_the_closed_form_in_one_dimension():
    # u − 1 ≥ (1 + 2|u|)·0.1 from u_nom = 0: u* = 1.1 / 0.8, the cone row active
    A, l = torch.ones(1, 1, 1), torch.ones(1, 1)
    a, b = torch.tensor([1.0]), torch.tensor([2.0])
    u, st = solve_socp(torch.zeros(1, 1), A, l, a, b, 0.1, torch.tensor([-5.0]), torch.tensor([5.0]))
    assert st.tolist() == [0] and abs(float(u) - 1.375) < 1e-6
    assert abs(float(cone_residual(u, A, l, a, b, 0.1))) < 1e-6
    # the same row from the other side is met by u_nom: no change, no solve
    u2, st2 = solve_socp(torch.full((1, 1), 3.0), A, l, a, b, 0.1, torch.tensor([-5.0]), torch.tensor([5.0]))
    assert float(u2) == 3.0 and st2.tolist() == [0]
    # ε so large that no u in the box holds: u − 1 − 2(1 + 2|u|) is largest (−3) at u = 0, which
    # the slack stage returns from u_nom = 2 (status 1)
    u3, st3 = solve_socp(torch.full((1, 1), 2.0), A, l, a, b, 2.0, torch.tensor([-5.0]), torch.tensor([5.0]))
    assert st3.tolist() == [1] and abs(float(u3)) < 1e-5


def test_socp_matches_brute_force_in_two_dimensions():
    g = torch.Generator().manual_seed(3)
    lo, hi, scale = torch.tensor([-2.0, -1.0]), torch.tensor([2.0, 3.0]), torch.tensor([1.0, 2.0])
    grid = torch.stack(torch.meshgrid(torch.linspace(-2, 2, 801), torch.linspace(-1, 3, 801), indexing="ij"), -1).reshape(-1, 2)
    checked = 0
    for _ in range(12):
        A = torch.randn(1, 2, 2, generator=g)
        u_nom = torch.randn(1, 2, generator=g)
        l = (A[0] @ u_nom[0]) + 0.2 + 0.3 * torch.rand(2, generator=g)  # u_nom violates both rows
        a, b = torch.rand(2, generator=g), 0.5 * torch.rand(2, generator=g)
        ok = cone_residual(grid, A.expand(len(grid), -1, -1), l.expand(len(grid), -1), a, b, 0.2).amin(1) >= 0
        if not ok.any():
            continue
        cost = (((grid - u_nom) / scale) ** 2).sum(1)
        u, st = solve_socp(u_nom, A, l[None], a, b, 0.2, lo, hi, scale)
        assert st.tolist() == [0]
        res = cone_residual(u, A, l[None], a, b, 0.2)
        assert res.min() > -1e-6 and res.min() < 1e-5  # feasible, and a cone row holds with equality
        mine = (((u[0] - u_nom[0]) / scale) ** 2).sum()
        assert mine <= cost[ok].min() + 1e-6  # no feasible grid point is better ...
        assert cost[ok].min() <= mine + 0.02 * (1 + mine.sqrt())  # ... and the grid's best is near (spacing 0.005)
        checked += 1
    assert checked >= 4


def test_lipschitz_constants_of_a_sphere_row():
    # b = ‖p − c‖ − r, ż = u: D = α1·b has ‖∇_(p,c) D‖ = √2·α1; A = ∇_p b = n has ‖∂A/∂(p,c)‖ = √2/‖p − c‖
    r = 0.5
    scene = plane_scene(lambda z, env: (sphere_barrier(z, env, r))[:, None])
    g = torch.Generator().manual_seed(1)
    ang = torch.rand(40, generator=g) * 2 * math.pi
    rho = 0.6 + 1.5 * torch.rand(40, generator=g)
    z = torch.stack([rho * ang.cos(), rho * ang.sin()], 1)
    env = torch.zeros(40, 2)
    a, b = lipschitz_constants(scene, model, FilterSettings(alpha1=2.0), z, env, rel_step=1e-4)
    assert torch.allclose(a, torch.tensor([2.0 * math.sqrt(2)]), rtol=1e-4)
    assert torch.allclose(b, math.sqrt(2) / rho.min().reshape(1), rtol=1e-3)


def test_recipes_and_registry():
    assert {"none", "cbf", "mcbf", "mcbf-mse", "robust-cbf", "mr-cbf", "mcbf-nofilter", "mcbf-nolie"} <= set(METHODS)
    m = get_method("mcbf")
    assert get_method("mcbf-nofilter").safety == "pass" and get_method("mcbf-nofilter").model == m.model
    assert get_method("mcbf-nofilter").monitor == m.monitor
    assert get_method("mcbf-mse").model == ModelVariant("mse") and get_method("mcbf-mse").loss == "mse"
    assert get_method("mcbf-nolie").model.key == "bundle-nosym" and not get_method("mcbf-nolie").applies_to("grid")
    for meth in METHODS.values():
        assert callable(meth.safety) or meth.safety in LAYERS
    with pytest.raises(ValueError, match="region"):
        make_layer("robust-cbf", plane_scene(wall), model, SafetyContext())
    with pytest.raises(ValueError, match="safety"):
        make_layer("nope", plane_scene(wall), model, SafetyContext())
    with pytest.raises(ValueError, match="loss"):
        ModelVariant("l1")


def test_baselines_run_in_the_episode_loop_and_keep_the_point_mass_safe():
    """robust-cbf and mr-cbf through ``run_episode`` on the point-mass double (relative degree 2,
    per-world obstacle radii): the true state stays safe where the nominal policy's does not;
    ``mcbf-nofilter`` without a monitor is the nominal policy with the same estimator (= ``none``)."""
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from point_scene import PointScene

    from bundlewarp.experiments.episode import run_episode

    torch.set_default_dtype(torch.float32)
    try:
        def go(name, region=None):
            scene = PointScene(6, gamma_max=0.15)
            return run_episode(scene, scene.reset(0), get_method(name), scene.true_model, torch.full((6,), 1e-3),
                               seed=1, settings=FilterSettings(4.0, 4.0), steps=150, progress=False, region=region)
        free = go("none")
        region = OperatingRegion(free["z_hat"].reshape(-1, 6), free["z_hat"].reshape(-1, 6) * 0
                                 + torch.tensor([0.002] * 3 + [0.01] * 3))
        assert free["h"].amin() < -0.05
        for name in ("robust-cbf", "mr-cbf"):
            rec = go(name, region)
            assert rec["h"].amin() >= 0, name
            assert (rec["status"] >= 0).all() and (rec["margin"] > 0).all()
            assert (rec["margin"] == rec["margin"][0, 0, 0]).all() or name == "mr-cbf"  # robust: one constant
        if not get_method("mcbf-nofilter").monitor:
            same = go("mcbf-nofilter")
            assert torch.equal(same["x"], free["x"]) and torch.equal(same["u"], free["u"])
    finally:
        torch.set_default_dtype(torch.float64)


def test_a_run_refuses_a_method_where_it_does_not_apply():
    from bundlewarp.experiments.runner import RunConfig

    with pytest.raises(ValueError, match="does not apply to scene 'grid'"):
        RunConfig(scene="grid", methods=("mcbf-nolie",), trials=2, scale="quick").validate()
    RunConfig(scene="quadrotor", methods=("mcbf-nolie", "robust-cbf", "mr-cbf"), trials=2, scale="quick").validate()
