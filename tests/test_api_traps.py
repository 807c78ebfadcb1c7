"""The traps a new user met in the Python API (issue 17), each closed: channel masks and block
names for ``which``, the fault lifecycle, NotImplementedErrors that say what to implement, shape
errors that name the argument, float filter bounds, the documented units and accepted values, and
the gradient at the control bounds (smooth saturation)."""

import pytest
import torch

from bundlewarp.sensors import (Bias, Delay, DriftingBias, Dropout, Failure, Fault, Gaussian, SensorArray,
                                SensorBlock, apply_faults)

FAULTS_WITH_WHICH = [
    lambda which: Gaussian(0.3, which=which),
    lambda which: Bias(0.5, which=which),
    lambda which: DriftingBias(2.0, which=which),
    lambda which: Failure(which=which, when=0.0, mode="max", value=7.0),
]


def _touched(fault, k=3, blocks=None):
    """Which channels a fault changed over a few steps of constant readings 1.0."""
    y = torch.ones(4, 2, k)
    out = apply_faults(y, [fault], dt=0.1, seed=0, blocks=blocks)
    return (out != y).any(dim=(0, 1))


# -- which: boolean masks, block names, indices ------------------------------------------------------
@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_boolean_mask_selects_exactly_its_true_channels(make):
    assert _touched(make([True, False, False])).tolist() == [True, False, False]
    assert _touched(make(torch.tensor([False, True, True]))).tolist() == [False, True, True]


@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_block_names_select_their_blocks(make):
    blocks = [SensorBlock("gps", 2), SensorBlock("baro", 1)]
    assert _touched(make("baro"), blocks=blocks).tolist() == [False, False, True]
    assert _touched(make(["gps"]), blocks=blocks).tolist() == [True, True, False]


@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_indices_still_select_channels(make):
    assert _touched(make([2])).tolist() == [False, False, True]


@pytest.mark.parametrize("which, words", [([True, False], "bool mask of shape (2,)"), (["lidar"], "lidar"),
                                          ([0.5], "0.5"), ([5], "out of range")])
@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_bad_which_is_rejected_naming_the_accepted_forms(make, which, words):
    with pytest.raises(ValueError, match=r"which: .*accepted: None, channel indices") as e:
        _touched(make(which))
    assert words in str(e.value)


def test_relative_failure_refuses_a_which_it_would_ignore():
    with pytest.raises(ValueError, match="which: .*relative=True"):
        Failure(which=[0], relative=True)


def test_per_channel_amplitude_of_the_wrong_length_is_rejected():
    with pytest.raises(ValueError, match=r"bias: shape \(2,\); accepted: a scalar or \[3\]"):
        apply_faults(torch.zeros(2, 1, 3), [Bias([0.1, 0.2])], dt=0.1)


# -- the fault lifecycle ---------------------------------------------------------------------------
@pytest.mark.parametrize("fault", [Gaussian(0.1), Bias(0.1), DriftingBias(0.1), Delay(0.2), Failure(), Dropout(0.5)])
def test_apply_before_reset_names_the_missing_step(fault):
    with pytest.raises(RuntimeError, match=r"call reset\(num_worlds, dim, dt, device, generator\) first"):
        fault.apply(torch.zeros(2, 3), 0.0)


@pytest.mark.parametrize("fault", [Bias(0.1, relative=True), Failure(when="random")])
def test_apply_before_calibrate_names_the_missing_step(fault):
    fault.reset(2, 3, 0.1, "cpu", torch.Generator().manual_seed(0))
    with pytest.raises(RuntimeError, match=r"call calibrate\(scale \[N, k\], duration\)"):
        fault.apply(torch.zeros(2, 3), 0.0)


def test_by_hand_lifecycle_matches_apply_faults():
    """reset -> calibrate -> apply per step, by hand, gives what apply_faults gives."""
    y = torch.randn(5, 2, 3, generator=torch.Generator().manual_seed(1))
    scale = torch.tensor([1.0, 2.0, 0.5])
    expected = apply_faults(y, [Gaussian(0.2, relative=True), Delay(0.1)], dt=0.05, seed=3, scale=scale)
    g = torch.Generator().manual_seed(3)
    faults = [Gaussian(0.2, relative=True), Delay(0.1)]
    for f in faults:
        f.reset(2, 3, 0.05, torch.device("cpu"), g)
        f.calibrate(scale.expand(2, 3), 0.25)
    out = []
    for t in range(5):
        yt = y[t]
        for f in faults:
            yt = f.apply(yt, t * 0.05)
        out.append(yt)
    torch.testing.assert_close(torch.stack(out), expected)
    assert not torch.equal(expected, y)


def test_relative_fault_on_own_readings_needs_a_scale():
    with pytest.raises(ValueError, match="scale: a relative fault needs"):
        apply_faults(torch.zeros(2, 1, 3), [Bias(0.1, relative=True)], dt=0.1)
    out = apply_faults(torch.zeros(2, 1, 3), [Bias(2.0, relative=True)], dt=0.1, scale=torch.tensor([1.0, 0.5, 0.0]))
    assert out[1, 0].tolist() == [2.0, 1.0, 0.0]


# -- NotImplementedError says what to implement ----------------------------------------------------
class _Half(SensorArray):
    """A subclass that forgot block_radius and block_radius_bound."""

    def h(self, x):
        return x


@pytest.mark.parametrize("method, words", [("block_radius", "block_radius(x [N, n]) -> [N, B]"),
                                           ("block_radius_bound", "block_radius_bound(y [N, k]) -> [N, B]")])
def test_sensor_subclass_missing_a_method_is_told_what_to_implement(method, words):
    s = _Half([SensorBlock("a", 2)])
    with pytest.raises(NotImplementedError, match=r"_Half must implement") as e:
        getattr(s, method)(torch.zeros(1, 2))
    assert words in str(e.value)


def test_fault_subclass_missing_apply_is_told_what_to_implement():
    class Silent(Fault):
        pass

    f = Silent()
    f.reset(1, 2, 0.1, "cpu", torch.Generator())
    with pytest.raises(NotImplementedError, match=r"Silent must implement apply\(y \[N, k\], t seconds\)"):
        f.apply(torch.zeros(1, 2), 0.0)


# -- barrier rows: [N] barriers, shapes named, the margin documented ---------------------------------
def _double_integrator(z, u):
    return torch.cat([z[:, 1:], u], 1)


def test_barrier_of_shape_n_is_one_row():
    from bundlewarp.mcbf import barrier_rows, sphere_barrier
    z = torch.tensor([[0.2, 0.5], [0.6, -1.0]])
    env, u = torch.zeros(2, 1), torch.zeros(2, 1)
    flat = barrier_rows(lambda z, e: sphere_barrier(z[:, :1], torch.ones(2, 1), 0.1), _double_integrator, z, env, u,
                        config_dim=1, z_radius=torch.full((2, 2), 0.01))
    rows = barrier_rows(lambda z, e: sphere_barrier(z[:, :1], torch.ones(2, 1), 0.1)[:, None], _double_integrator,
                        z, env, u, config_dim=1, z_radius=torch.full((2, 2), 0.01))
    assert flat.A.shape == (2, 1, 1)
    for a, b in ((flat.A, rows.A), (flat.l, rows.l), (flat.b0, rows.b0), (flat.margin, rows.margin)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("barrier, model, words", [
    (lambda z, e: z[:, :1, None], _double_integrator, r"barrier: returned \(2, 1, 1\) .*accepted: a tensor \[N\]"),
    (lambda z, e: z[:, :1], lambda z, u: z[:, 1:], r"model: returned \(2, 1\) .*accepted: ż of z's shape \[N, 2\]"),
])
def test_barrier_rows_names_a_wrongly_shaped_function(barrier, model, words):
    from bundlewarp.mcbf import barrier_rows
    with pytest.raises(ValueError, match=words):
        barrier_rows(barrier, model, torch.zeros(2, 2), torch.zeros(2, 1), torch.zeros(2, 1), config_dim=1)


@pytest.mark.parametrize("stacked", [False, True])
def test_margin_is_what_the_measurement_costs_the_row(stacked):
    """BarrierRows.margin (units of the row) is exactly how much higher the measurement-aware row's
    bound is than the blind row's, at gains whose product is not 1."""
    from bundlewarp.mcbf import barrier_rows
    g = torch.Generator().manual_seed(0)
    z = torch.randn(5, 2, generator=g, dtype=torch.float64)
    env, u = torch.zeros(5, 1, dtype=torch.float64), torch.zeros(5, 1, dtype=torch.float64)

    def rows(radius):
        return barrier_rows(lambda z, e: (1.0 - z[:, 0]) * (1.5 + z[:, 0] ** 2), _double_integrator, z, env, u,
                            config_dim=1, alpha1=2.0, alpha2=3.0, z_radius=radius, stacked=stacked)

    aware, blind = rows(torch.full((5, 2), 0.02, dtype=torch.float64)), rows(None)
    assert (aware.margin > 0).all() and (blind.margin == 0).all()
    torch.testing.assert_close(aware.l - blind.l, aware.margin, rtol=0, atol=1e-12)


# -- the filter takes float bounds -------------------------------------------------------------------
def test_filter_accepts_float_and_list_bounds():
    from bundlewarp import SafetyFilter
    u_nom, A, l = torch.tensor([[2.0, -3.0]]), torch.tensor([[[1.0, 1.0]]]), torch.tensor([[0.5]])
    f = SafetyFilter()
    u_t, _ = f.solve(u_nom, A, l, torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0]))
    u_f, info = f.solve(u_nom, A, l, [-1.0, -2.0], [1, 2.0])
    assert torch.equal(u_t, u_f) and info.solved.all()
    u_s, _ = f.solve(u_nom, A, l, -1.0, 1.0)
    torch.testing.assert_close(u_s, torch.tensor([[1.0, -0.5]]))
    with pytest.raises(ValueError, match="u_max: got 'big'; accepted: a float"):
        f.solve(u_nom, A, l, -1.0, "big")


# -- units, accepted values, the public face ---------------------------------------------------------
def test_loss_units_bundle_is_dimensionless_mse_is_squared_units():
    """Changing the state's units by c leaves the bundle loss unchanged and scales the MSE by c²,
    as their docstrings say."""
    from bundlewarp import losses
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(8, 3, generator=g), torch.randn(8, 3, generator=g)
    sigma = torch.rand(8, 3, generator=g) + 0.1
    c = 100.0  # metres -> centimetres
    torch.testing.assert_close(losses.bundle_weighted_loss(c * pred, c * target, c ** 2 * sigma),
                               losses.bundle_weighted_loss(pred, target, sigma))
    torch.testing.assert_close(losses.mse_loss(c * pred, c * target), c ** 2 * losses.mse_loss(pred, target))
    assert "dimensionless" in losses.__doc__ and "squared units" in losses.mse_loss.__doc__


def test_integrator_names_are_listed_where_they_are_chosen():
    from bundlewarp.dynamics import INTEGRATORS, NeuralODE
    for name in INTEGRATORS:
        assert f'"{name}"' in NeuralODE.step.__doc__ and f'"{name}"' in NeuralODE.rollout.__doc__


def test_public_face_is_small_and_subpackages_list_their_names():
    import bundlewarp
    import bundlewarp.safety
    import bundlewarp.scenes
    import bundlewarp.sensors
    import bundlewarp.training
    assert len(bundlewarp.__all__) <= 15 and all(hasattr(bundlewarp, n) for n in bundlewarp.__all__)
    for module in (bundlewarp.training, bundlewarp.safety, bundlewarp.sensors, bundlewarp.scenes):
        assert module.__doc__ and all(n in module.__doc__ for n in module.__all__ if not n.isupper()), module


# -- the gradient at the control bounds: clip (zero there) or smooth ------------------------------------
def test_smooth_clip_is_the_identity_inside_c1_and_open_at_the_bounds():
    from bundlewarp.scenes import smooth_clip
    lo, hi = torch.tensor([-2.0, 0.0], dtype=torch.float64), torch.tensor([2.0, 1.0], dtype=torch.float64)
    u = torch.stack([torch.linspace(-4, 4, 401, dtype=torch.float64), torch.linspace(-1, 2, 401, dtype=torch.float64)], 1)
    u.requires_grad_(True)
    out = smooth_clip(u, lo, hi)
    (grad,) = torch.autograd.grad(out.sum(), u)
    inner = ((u - 0.5 * (lo + hi)).abs() <= 0.9 * 0.5 * (hi - lo)).detach()
    near = ((u - 0.5 * (lo + hi)).abs() <= 1.5 * 0.5 * (hi - lo)).detach()  # up to half a half range out
    assert torch.equal(out[inner], u[inner]) and (out >= lo).all() and (out <= hi).all()
    assert (out[near] > lo.expand_as(u)[near]).all() and (out[near] < hi.expand_as(u)[near]).all()
    assert (grad[near] > 0).all() and (grad <= 1).all()
    knee = (0.5 * (lo + hi) + 0.9 * 0.5 * (hi - lo))[None] + torch.tensor([[-1e-9], [1e-9]], dtype=torch.float64)
    knee.requires_grad_(True)
    (at_knee,) = torch.autograd.grad(smooth_clip(knee, lo, hi).sum(), knee)
    torch.testing.assert_close(at_knee, torch.ones(2, 2, dtype=torch.float64))  # no jump in the derivative (C¹)
    slope = (smooth_clip(hi[None] + 1e-6, lo, hi) - smooth_clip(hi[None] - 1e-6, lo, hi)) / 2e-6
    torch.testing.assert_close(slope, torch.full((1, 2), 0.41997, dtype=torch.float64), atol=1e-4, rtol=0)  # sech²(1)


def test_make_rejects_an_unknown_saturation():
    from bundlewarp import make
    with pytest.raises(ValueError, match=r"saturation: got 'soft'; accepted: \('clip', 'smooth'\)"):
        make("grid", saturation="soft")


def test_control_bounds_are_made_once_per_device_and_dtype_and_used_by_saturate_and_clamp():
    from bundlewarp import make
    from bundlewarp.scenes import smooth_clip
    scene = make("grid", num_worlds=3, saturation="smooth")
    spec = scene.spec
    lo, hi = torch.tensor(spec.control_min), torch.tensor(spec.control_max)
    u = 2.0 * hi * torch.linspace(-1.0, 1.0, 3 * spec.control_dim).reshape(3, -1)
    first = scene.control_bounds(u)
    assert all(a is b for a, b in zip(first, scene.control_bounds(u)))             # kept, not rebuilt
    assert torch.equal(first[0], lo) and torch.equal(first[1], hi)
    wide = scene.control_bounds(u.double())
    assert wide[0].dtype == torch.float64 and torch.equal(wide[1], hi.double())
    assert torch.equal(scene.saturate(u), smooth_clip(u, lo, hi))
    assert torch.equal(scene.clamp_control(u), torch.maximum(torch.minimum(u, hi), lo))
    # on the base Scene: every scene has them, not only the process scenes
    from bundlewarp.scenes.base import Scene, SceneSpec

    class Bare(Scene):
        spec = SceneSpec("bare", 1, 2, 1, 2, 1, dt=0.1, horizon=1, control_min=(-1.0, 0.0), control_max=(1.0, 2.0),
                         constraint_names=("c",), goal_tolerance=0.1)

    clamped = Bare().clamp_control(torch.tensor([[-3.0, 3.0], [0.5, 1.0]]))
    assert torch.equal(clamped, torch.tensor([[-1.0, 2.0], [0.5, 1.0]]))


@pytest.fixture(scope="module")
def rollout_cost():
    """A 10-step quadrotor rollout cost of commands ``us [T, 2, 3]``, two worlds, one channel each
    on its bound (world 0 channel 0, world 1 channel 1), for a given saturation."""
    from bundlewarp import make
    scene = make("quadrotor", num_worlds=2, seed=0)
    ep = scene.reset(0)
    hi = torch.tensor(scene.spec.control_max)
    u0 = torch.stack([hi * torch.tensor([1.0, -0.3, 0.5]), hi * torch.tensor([0.2, 1.0, 0.3])])[None].repeat(10, 1, 1)

    def build(saturation):
        def cost(us):
            scene.set_saturation(saturation)
            x = ep.x0
            for t in range(us.shape[0]):
                x = scene.step(x, us[t])
            return (x[:, :3] - ep.goal[:, :3]).pow(2).sum()

        return cost, u0

    return build


def test_clipped_controls_on_their_bounds_get_zero_gradient(rollout_cost):
    cost, u0 = rollout_cost("clip")
    u = u0.clone().requires_grad_(True)
    cost(u).backward()
    on_bound = torch.zeros(2, 3, dtype=torch.bool)
    on_bound[0, 0] = on_bound[1, 1] = True
    assert (u.grad[:, on_bound] == 0).all() and (u.grad[:, ~on_bound] != 0).all()


def test_smooth_saturation_gradient_matches_finite_differences_along_it(rollout_cost):
    cost, u0 = rollout_cost("smooth")
    u = u0.clone().requires_grad_(True)
    cost(u).backward()
    g = u.grad
    assert (g != 0).all()
    d = g / g.norm()
    eps = 1e-2 * float(u0.abs().max())
    fd = (cost(u0 + eps * d) - cost(u0 - eps * d)) / (2 * eps)
    torch.testing.assert_close(fd, (g * d).sum(), rtol=0.02, atol=0.0)


def test_scene_subclass_missing_a_method_is_told_what_to_implement():
    from bundlewarp.scenes import Scene

    class Bare(Scene):
        pass

    with pytest.raises(NotImplementedError, match=r"Bare must implement step\(x \[N, n\], u \[N, m\]\)"):
        Bare().step(torch.zeros(1, 2), torch.zeros(1, 1))
