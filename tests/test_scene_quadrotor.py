"""Quadrotor scene: physics vs closed forms, onboard controller, gradients vs finite differences,
sensors and their bounds, protocol sampling, bad inputs."""

import math

import pytest
import torch

from bundlewarp.scenes import make
from bundlewarp.scenes.quadrotor import ARM, K_F, K_M, MASS, QuadrotorScene, braking_barrier, quat_rotate, yaw_quat
from bundlewarp.sensors import MeasurementProcess, ball_noise

# nominal constants == true constants, no drag, no gust
EXACT = dict(gust_max=0.0, mass_spread=0.0, k_f_spread=0.0, gravity_range=(9.81, 9.81), drag_range=(0.0, 0.0))


@pytest.fixture(scope="module")
def exact():
    return QuadrotorScene(3, seed=0, **EXACT)


@pytest.fixture(scope="module")
def randomised():
    return QuadrotorScene(4, seed=0, drag_range=(0.0, 0.0), gust_max=0.0)


@pytest.fixture(scope="module")
def default():
    return QuadrotorScene(2, seed=0)


def _level(scene, p, yaw=None):
    n = p.shape[0]
    yaw = torch.zeros(n) if yaw is None else yaw
    return torch.cat([p, yaw_quat(yaw), torch.zeros(n, 6)], dim=1)


def _roll(scene, x, u, steps, rotors=False):
    xs = [x]
    for _ in range(steps):
        x = scene.step_rotors(x, u) if rotors else scene.step(x, u)
        xs.append(x)
    return torch.stack(xs)


# -- physics ------------------------------------------------------------------------------------
def test_free_fall_matches_closed_form(randomised):
    ep = randomised.reset(1)
    n, steps, dt = 4, 100, randomised.physics_dt
    X = _roll(randomised, ep.x0, torch.zeros(n, 4), steps, rotors=True)
    g = ep.params["gravity"]
    t = steps * dt
    dz = X[-1, :, 2] - ep.x0[:, 2]
    # symplectic Euler: z_n = z0 − g dt² n(n+1)/2 = −½ g t² − ½ g t dt
    torch.testing.assert_close(dz, -g * dt * dt * steps * (steps + 1) / 2, rtol=1e-4, atol=1e-6)
    assert torch.all((dz + 0.5 * g * t * t).abs() <= 0.5 * g * t * dt + 1e-5)
    torch.testing.assert_close(X[-1, :, 9], -g * t, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(X[-1, :, :2], ep.x0[:, :2])


def test_true_hover_speed_keeps_body_still(randomised):
    ep = randomised.reset(2)
    p = ep.params
    omega = torch.sqrt(p["mass"] * p["gravity"] / (4.0 * p["k_f"]))[:, None].expand(4, 4).contiguous()
    X = _roll(randomised, ep.x0, omega, 500, rotors=True)
    assert (X[-1, :, :3] - ep.x0[:, :3]).abs().max() < 1e-4
    assert X[:, :, 7:].abs().max() < 1e-4


def test_wrench_matches_hand_computation():
    scene = QuadrotorScene(3, seed=0, gust_max=0.0, drag_range=(0.02, 0.03))
    ep = scene.reset(3)
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(3, 4, generator=gen)
    q = q / q.norm(dim=1, keepdim=True)
    v = torch.randn(3, 3, generator=gen)
    x = torch.cat([ep.x0[:, :3], q, v, torch.randn(3, 3, generator=gen)], dim=1)
    omega = 10000.0 + 8000.0 * torch.rand(3, 4, generator=gen)
    force, torque = scene.wrench(x, omega)
    k_f, c_d = ep.params["k_f"], ep.params["drag"]
    w = omega.double() ** 2
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    ang = torch.tensor([45.0, 135.0, 225.0, 315.0], dtype=torch.float64) * math.pi / 180
    rotor_pos = ARM * torch.stack([torch.cos(ang), torch.sin(ang), torch.zeros(4, dtype=torch.float64)], 1)
    spin = torch.tensor([1.0, -1.0, 1.0, -1.0], dtype=torch.float64)  # CW rotors 0, 2 yaw the body +z
    thrust_i = k_f.double()[:, None] * w  # [N, 4]
    tau_b = (torch.cross(rotor_pos.expand(3, 4, 3), thrust_i[..., None] * ez, dim=-1).sum(1)
             + (K_M * w * spin).sum(1)[:, None] * ez)
    qd = q.double()
    f_ref = quat_rotate(qd, thrust_i.sum(1)[:, None] * ez.expand(3, 3)) - c_d.double()[:, None] * v.double()
    torch.testing.assert_close(force.double(), f_ref, rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(torque.double(), quat_rotate(qd, tau_b), rtol=1e-5, atol=1e-11)


def test_yaw_torque_sign(exact):
    ep = exact.reset(0)
    hover = math.sqrt(MASS * 9.81 / (4 * K_F))
    omega = torch.tensor([[hover + 500, hover - 500, hover + 500, hover - 500]]).expand(3, 4).contiguous()
    x = _level(exact, ep.x0[:, :3])
    X = _roll(exact, x, omega, 50, rotors=True)
    wz = X[-1, :, 12]
    # τ_z = k_m Σ s_i ω_i² = k_m · 2 · 4 · hover · 500
    expected = K_M * 8 * hover * 500 / 2.17e-5 * 50 * exact.physics_dt
    torch.testing.assert_close(wz, torch.full((3,), expected), rtol=1e-3, atol=0.0)
    assert X[-1, :, 10:12].abs().max() < 1e-5 * wz.abs().min()
    yaw = 2 * torch.atan2(X[-1, :, 5], X[-1, :, 6])
    assert (yaw > 0).all()


def test_gust_field_bounded_and_zero_at_start_and_goal(default):
    ep = default.reset(4)
    p = ep.params
    zero = torch.zeros(2, 4)
    gen = torch.Generator().manual_seed(1)
    norms = []
    for _ in range(20):
        pts = p["gust_centre"] + p["gust_radius"][:, None] * (2 * torch.rand(2, 3, generator=gen) - 1)
        f, _ = default.wrench(_level(default, pts), zero)
        norms.append(f.norm(dim=1))
    norms = torch.stack(norms)
    bound = p["gust_const"].norm(dim=1) + p["gust_wave"].norm(dim=1)
    assert (norms <= 0.2 + 1e-6).all() and (norms <= bound + 1e-6).all()
    assert (norms.max(0).values > 0).all()
    for pts in (ep.x0[:, :3], ep.goal[:, :3]):
        f, _ = default.wrench(_level(default, pts), zero)
        assert f.abs().max() == 0.0


def test_mass_randomisation_changes_per_world_response(randomised):
    ep = randomised.reset(5)
    omega = torch.full((4, 4), 16000.0)
    X = _roll(randomised, ep.x0, omega, 20, rotors=True)
    az = (X[-1, :, 9] - X[0, :, 9]) / (20 * randomised.physics_dt)
    p = ep.params
    expected = 4 * p["k_f"] * 16000.0 ** 2 / p["mass"] - p["gravity"]
    torch.testing.assert_close(az, expected, rtol=1e-4, atol=1e-4)
    assert p["mass"].std() > 1e-4 and az.std() > 0.05
    torch.testing.assert_close(randomised.model.body_mass.numpy(), p["mass"].numpy())


# -- onboard controller -----------------------------------------------------------------------------
def test_controller_holds_hover(exact):
    ep = exact.reset(6)
    x = _level(exact, ep.x0[:, :3], ep.goal[:, 3])
    hover = math.sqrt(MASS * 9.81 / (4 * K_F))
    omega = exact.rotor_command(x, torch.zeros(3, 3))
    torch.testing.assert_close(omega, torch.full((3, 4), hover), rtol=1e-5, atol=0.0)
    X = _roll(exact, x, torch.zeros(3, 3), 250)
    assert (X[-1] - x).abs().max() < 1e-4


def test_controller_tracks_commanded_acceleration_and_yaw(exact):
    ep = exact.reset(7)
    yaw0 = ep.goal[:, 3] - torch.tensor([1.0, -1.5, 2.5])  # start up to 2.5 rad off the goal yaw
    x = _level(exact, ep.x0[:, :3], yaw0)
    u = torch.tensor([[1.0, -0.5, 0.8], [-2.0, 1.0, -1.0], [0.0, 3.0, 2.0]])
    X = _roll(exact, x, u, 700)
    dt = exact.spec.dt
    acc = (X[500, :, 7:10] - X[300, :, 7:10]) / (200 * dt)
    torch.testing.assert_close(acc, u, rtol=0.01, atol=0.01)
    # yaw converges to the goal while tilted (within 1.4 s): Lee's desired frame has the body y axis
    # normal to the heading direction b1c = (cos ψ, sin ψ, 0)
    by = quat_rotate(X[-1, :, 3:7], torch.tensor([0.0, 1.0, 0.0]).expand(3, 3))
    b1c = torch.stack([torch.cos(ep.goal[:, 3]), torch.sin(ep.goal[:, 3]), torch.zeros(3)], 1)
    assert (by * b1c).sum(1).abs().max() < math.sin(math.radians(0.5))
    bx = quat_rotate(X[-1, :, 3:7], torch.tensor([1.0, 0.0, 0.0]).expand(3, 3))
    assert (bx * b1c).sum(1).min() > 0.5  # facing the goal heading, not opposite


def test_substeps_equal_repeated_physics_steps():
    one = QuadrotorScene(2, seed=3, dt=2e-3)
    two = QuadrotorScene(2, seed=3, dt=4e-3, substeps=2)
    ep = one.reset(8)
    two.reset(8)
    u = torch.tensor([[1.0, 0.0, 0.5], [0.0, -1.0, 0.0]])
    # equal up to float32 rounding (a wrong substep would differ by O(dt) ~ 1e-3)
    torch.testing.assert_close(two.step(ep.x0, u), one.step(one.step(ep.x0, u), u), rtol=1e-5, atol=1e-5)


# -- gradients vs central finite differences (float32) ---------------------------------------------
def _loss(scene, x0, u, weights, steps=60):
    x = x0
    for _ in range(steps):
        x = scene.step(x, u)
    return (x * weights).sum()


def test_rollout_gradient_wrt_command_matches_finite_differences(default):
    ep = default.reset(9)
    w = torch.randn(2, 13, generator=torch.Generator().manual_seed(0))
    u0 = torch.tensor([[1.0, -0.5, 0.8], [-0.7, 0.3, -0.4]])
    u = u0.clone().requires_grad_()
    _loss(default, ep.x0, u, w).backward()
    eps = 0.05
    fd = torch.zeros_like(u0)
    for i in range(2):
        for j in range(3):
            d = torch.zeros_like(u0)
            d[i, j] = eps
            fd[i, j] = (_loss(default, ep.x0, u0 + d, w) - _loss(default, ep.x0, u0 - d, w)) / (2 * eps)
    assert u.grad.abs().min() > 1e-3
    torch.testing.assert_close(u.grad, fd, rtol=0.02, atol=2e-3)


def test_rollout_gradient_wrt_initial_state_matches_finite_differences(default):
    ep = default.reset(10)
    gen = torch.Generator().manual_seed(1)
    w = torch.randn(2, 13, generator=gen)
    w[:, 3:7] = 0.0
    u = torch.tensor([[0.5, 0.5, 0.5], [-0.5, 1.0, 0.0]])
    x0 = ep.x0.clone().requires_grad_()
    _loss(default, x0, u, w).backward()
    assert x0.grad.abs().sum() > 0
    for k in range(3):
        d = torch.randn(2, 13, generator=gen)
        d[:, 3:7] = 0.0
        eps = 3e-3
        fd = (_loss(default, ep.x0 + eps * d, u, w) - _loss(default, ep.x0 - eps * d, u, w)) / (2 * eps)
        ad = (x0.grad * d).sum()
        assert abs(ad) > 1e-2
        assert abs(fd - ad) <= 0.02 * abs(ad) + 1e-3


def test_rotor_rollout_gradient_matches_finite_differences(default):
    ep = default.reset(11)
    w = torch.randn(2, 13, generator=torch.Generator().manual_seed(2))
    hover = math.sqrt(MASS * 9.81 / (4 * K_F))
    om0 = hover + torch.tensor([[300.0, -200.0, 100.0, 0.0], [-100.0, 200.0, 0.0, 300.0]])

    def loss(om):
        x = ep.x0
        for _ in range(50):
            x = default.step_rotors(x, om)
        return (x * w).sum()

    om = om0.clone().requires_grad_()
    loss(om).backward()
    d = torch.randn(2, 4, generator=torch.Generator().manual_seed(3))
    eps = 20.0
    fd = (loss(om0 + eps * d) - loss(om0 - eps * d)) / (2 * eps)
    ad = (om.grad * d).sum()
    assert abs(ad) > 1e-5
    assert abs(fd - ad) <= 0.03 * abs(ad)


# -- sensors ----------------------------------------------------------------------------------------
def _random_states(scene, n, gen):
    p = torch.cat([2 * torch.rand(n, 2, generator=gen) - 1, 2 * torch.rand(n, 1, generator=gen)], 1)
    q = torch.randn(n, 4, generator=gen)
    q = q / q.norm(dim=1, keepdim=True)
    return torch.cat([p, q, torch.randn(n, 6, generator=gen)], 1)


def _boundary_noise(sensors, radius_blocks, gen):
    """Noise ON each block's sphere (the worst case of the fiber)."""
    out = []
    for i, b in enumerate(sensors.blocks):
        v = torch.randn(radius_blocks.shape[0], b.dim, generator=gen)
        out.append(v / v.norm(dim=1, keepdim=True) * radius_blocks[:, i:i + 1])
    return torch.cat(out, 1)


@pytest.fixture(scope="module")
def many():
    scene = QuadrotorScene(256, seed=0, obstacles=3)
    scene.reset(12)
    return scene


def test_sensor_layout_and_shapes(many):
    s = many.sensors
    depth = [f"depth_{side}_{k}" for k in range(3) for side in ("front", "back", "left", "right")]
    assert [b.name for b in s.blocks] == ["loc_p", "loc_v", "att"] + depth
    x = _random_states(many, 256, torch.Generator().manual_seed(0))
    assert s.h(x).shape == (256, 58) == s.radius(x).shape and s.dim == many.spec.measurement_dim
    assert s.block_radius(x).shape == (256, 15)
    # clean depth block: vector from the arm tip to each obstacle centre and its norm
    y = s.h(x)
    tip = x[:, :3] + quat_rotate(x[:, 3:7], torch.tensor([0.0, -ARM, 0.0]).expand(256, 3))
    for k in range(3):
        block = y[:, s.block_slice(f"depth_right_{k}")]
        torch.testing.assert_close(block[:, :3], many.episode.obstacles[:, k, :3] - tip)
        torch.testing.assert_close(block[:, 3], (many.episode.obstacles[:, k, :3] - tip).norm(dim=1))


def test_radius_bound_dominates_true_radius_over_the_fiber(many):
    s = many.sensors
    gen = torch.Generator().manual_seed(1)
    for k in range(10):
        x = _random_states(many, 256, gen)
        rb = s.block_radius(x)
        noise = _boundary_noise(s, rb, gen) if k % 2 else ball_noise(s, rb, gen)
        y = s.h(x) + noise
        bound = s.block_radius_bound(y)
        assert (bound >= rb * (1 - 1e-5)).all()
        # not vacuous: localisation within 1 % of the truth, depth within γ_max(1 + γ_max)/(1 − γ_max)
        assert (bound[:, :2] <= rb[:, :2] * 1.01).all()
        depth = (many.episode.obstacles[:, :, None, :3] - s.mount_points(x[:, :3], x[:, 3:7])[:, None]).norm(dim=3)
        assert (bound[:, 3:] <= 0.03 * 1.03 / 0.97 * depth.reshape(256, -1) * (1 + 1e-5)).all()


def test_measurement_noise_stays_in_the_fiber(many):
    s = many.sensors
    x = _random_states(many, 256, torch.Generator().manual_seed(2))
    mp = MeasurementProcess(s, 256, many.spec.dt, seed=3)
    y, _ = mp.measure(x)
    v, rb = y - s.h(x), s.block_radius(x)
    for i, b in enumerate(s.blocks):
        assert (v[:, s.block_slice(b.name)].norm(dim=1) <= rb[:, i] * (1 + 1e-5) + 1e-7).all()
    gamma = many.params["gamma"]
    assert ((gamma >= 0.01) & (gamma <= 0.03)).all()


def test_state_measurement_and_obstacle_estimates_are_bounded(many):
    s = many.sensors
    gen = torch.Generator().manual_seed(4)
    x = _random_states(many, 256, gen)
    y = s.h(x) + _boundary_noise(s, s.block_radius(x), gen)
    radius = s.expand(s.block_radius_bound(y))
    z_meas, z_radius = many.state_measurement(y, radius)
    z = many.learn_state(x)
    assert ((z_meas - z).abs() <= z_radius + 1e-6).all()
    env, env_radius = many.environment_estimate(y, radius, z_meas)
    assert env.shape == (256, 9) and env_radius.shape == (256, 3)
    err = (env.reshape(256, 3, 3) - many.episode.obstacles[..., :3]).norm(dim=2)
    assert (err <= env_radius * (1 + 1e-4) + 1e-6).all()
    # each obstacle's radius is its own: the nearer obstacle gets the tighter estimate
    near = (x[:, None, :3] - many.episode.obstacles[..., :3]).norm(dim=2)
    order_ok = (near[:, 0] < 0.5 * near[:, 1]) <= (env_radius[:, 0] < env_radius[:, 1])
    assert order_ok.all()
    # noise-free: the barrier of the true state equals the true constraints, every row
    y0 = s.h(x)
    env0, _ = many.environment_estimate(y0, s.expand(s.block_radius_bound(y0)), z)
    h, k = many.constraints(x), many.num_obstacles
    expected = torch.cat([h[:, :k], braking_barrier(h[:, k:], many.brake_reach)], 1)
    torch.testing.assert_close(many.barrier(z, env0), expected, rtol=1e-4, atol=1e-5)


def test_barrier_gradients_are_unit_directions(many):
    z = torch.randn(256, 6, generator=torch.Generator().manual_seed(5)).requires_grad_()
    env = many.episode.obstacles[..., :3].reshape(256, 9).clone().requires_grad_()
    b = many.barrier(z, env)
    assert b.shape == (256, 9)
    b[:, 1].sum().backward()  # the second obstacle's row
    n = (z[:, :3] - env[:, 3:6]).detach()
    n = n / n.norm(dim=1, keepdim=True)
    torch.testing.assert_close(z.grad[:, :3], n, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(env.grad[:, 3:6], -n, rtol=1e-4, atol=1e-5)
    assert z.grad[:, 3:].abs().max() == 0 and env.grad[:, :3].abs().max() == 0
    # each face's row: its shape's slope (by finite differences) times the face's inward normal
    inward = torch.tensor([[-1.0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]])
    d = many.constraints(torch.cat([z[:, :3].detach(), torch.zeros(256, 10)], 1))[:, 3:]
    eps = 1e-3
    slope = (braking_barrier(d + eps, many.brake_reach) - braking_barrier(d - eps, many.brake_reach)) / (2 * eps)
    for j in range(6):
        z.grad = None
        many.barrier(z, env)[:, 3 + j].sum().backward()
        torch.testing.assert_close(z.grad[:, :3], slope[:, j, None] * inward[j], rtol=2e-3, atol=1e-4)


def test_arena_margins_by_hand():
    scene = QuadrotorScene(3, seed=0)
    p = torch.tensor([[0.0, 0.0, 0.05], [0.9, -0.2, 1.0], [-0.3, -0.99, 1.97]])
    x = _level(scene, p)
    torch.testing.assert_close(scene.constraints(x)[:, 1:], torch.tensor(
        [[0.95, 0.95, 0.95, 0.95, 1.9, 0.0], [0.05, 1.85, 1.15, 0.75, 0.95, 0.95],
         [1.25, 0.65, 1.94, -0.04, -0.02, 1.92]]), rtol=0, atol=1e-6)
    assert scene.spec.constraint_names == ("obstacle_0", "wall_+x", "wall_-x", "wall_+y", "wall_-y", "ceiling", "floor")


# -- protocol ---------------------------------------------------------------------------------------
def test_reset_is_deterministic_and_follows_the_protocol():
    scene = QuadrotorScene(256, seed=0)
    c, a, b = scene.reset(22), scene.reset(21), scene.reset(21)  # the scene keeps the last episode
    for k in a.params:
        torch.testing.assert_close(a.params[k], b.params[k], rtol=0, atol=0)
    torch.testing.assert_close(a.x0, b.x0, rtol=0, atol=0)
    assert not torch.equal(a.goal, c.goal)
    p0, pg, obs = a.x0[:, :3], a.goal[:, :3], a.obstacles[:, 0]
    assert a.obstacles.shape == (256, 1, 4)
    assert ((p0[:, 2] >= 0.05) & (p0[:, 2] <= 0.15)).all() and ((pg[:, 2] >= 0.5) & (pg[:, 2] <= 0.7)).all()
    assert ((pg[:, :2] - p0[:, :2]).norm(dim=1) <= 0.5 + 1e-6).all()
    assert (p0[:, :2].abs() < 1).all() and (pg[:, :2].abs() < 1).all()
    assert (obs[:, 3] == 0.07).all()
    path = pg - p0
    f = ((obs[:, :3] - p0) * path).sum(1) / (path * path).sum(1)
    lateral = (obs[:, :3] - p0 - f[:, None] * path).norm(dim=1)
    assert ((f >= 0.4 - 1e-5) & (f <= 0.6 + 1e-5)).all() and (lateral <= 0.03 + 1e-6).all()
    assert (scene.constraints(a.x0)[:, 0] > 0.03).all() and (scene.constraints(_level(scene, pg))[:, 0] > 0.03).all()
    assert (scene.constraints(a.x0) >= 0).all() and (scene.constraints(_level(scene, pg)) >= 0).all()
    # the straight path crosses the safety zone, so avoidance is needed
    assert (lateral < scene.obstacle_radius + scene.d_safe).all()
    m = a.params["mass"] / MASS
    assert ((m >= 0.95 - 1e-6) & (m <= 1.05 + 1e-6)).all() and m.std() > 0.01
    assert (a.x0[:, 7:] == 0).all() and torch.allclose(a.x0[:, 3:5], torch.zeros(256, 2))


@pytest.mark.parametrize("k", [3, 5])
def test_several_obstacles_are_placed_apart_inside_the_arena(k):
    scene = QuadrotorScene(256, seed=0, obstacles=k)
    ep = scene.reset(23)
    centres = ep.obstacles[..., :3]
    assert ep.obstacles.shape == (256, k, 4) and (ep.obstacles[..., 3] == 0.07).all()
    assert scene.constraints(ep.x0).shape == (256, k + 6) and scene.spec.measurement_dim == 10 + 16 * k
    # start and goal clear of every safety zone (by 4 cm), the arena's rows satisfied at both
    for p in (ep.x0, _level(scene, ep.goal[:, :3])):
        assert (scene.constraints(p)[:, :k] > 0.04 - 1e-5).all() and (scene.constraints(p) >= 0).all()
    # a passage of at least 0.1 m between any two safety zones, spheres inside the arena
    gap = (centres[:, :, None] - centres[:, None]).norm(dim=3) + 10 * torch.eye(k)
    assert (gap >= 2 * (0.07 + 0.15) + 0.1 - 1e-5).all()
    assert (centres[..., :2].abs() <= 1 - 0.07).all() and (centres[..., 2] >= 0.07).all()
    # the first obstacle blocks the straight path as with one; the others are not all in one place
    one = QuadrotorScene(256, seed=0).reset(23)
    torch.testing.assert_close(centres[:, 0], one.obstacles[:, 0, :3])
    assert centres[:, 1:].std(0).min() > 0.1


def test_too_many_obstacles_raise():
    with pytest.raises(ValueError, match="obstacles"):
        QuadrotorScene(1, seed=0, obstacles=9)
    with pytest.raises(ValueError, match="obstacles"):
        QuadrotorScene(1, seed=0, obstacles=0)


def test_nominal_controller_reaches_goal_without_obstacle():
    scene = make("quadrotor", num_worlds=8, seed=0)
    ep = scene.reset(30)
    x, xs = ep.x0, [ep.x0]
    for _ in range(1500):
        x = scene.step(x, scene.nominal_controller(scene.learn_state(x), ep))
        xs.append(x)
    X = torch.stack(xs)
    assert scene.success({"x": X}).all()
    assert (X[:, :, 7:10].norm(dim=2).max() < 1.5)
    h = torch.stack([scene.constraints(xt) for xt in X])  # [T+1, N, 7]
    assert (h[..., 0].min(0).values < 0).all()  # straight at the goal: through the obstacle's safety zone


def test_success_criteria():
    scene = QuadrotorScene(4, seed=0)
    ep = scene.reset(31)
    pg, yaw = ep.goal[:, :3], ep.goal[:, 3]
    off = torch.tensor([[0.0, 0.0, 0.0], [0.095, 0.0, 0.0], [0.0, 0.105, 0.0], [0.0, 0.0, 0.0]])
    yaw_off = torch.tensor([0.0, 0.0, 0.0, math.radians(5.5)])
    x = _level(scene, pg + off, yaw + yaw_off)
    assert scene.success({"x": x[None]}).tolist() == [True, True, False, False]


# -- bad input --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, name", [
    (dict(num_worlds=0), "num_worlds"), (dict(dt=0.0), "dt"), (dict(dt=-1e-3), "dt"), (dict(dt=0.02), "dt"),
    (dict(substeps=0), "substeps"), (dict(horizon=0), "horizon"), (dict(gust_max=-0.1), "gust_max"),
    (dict(mass_spread=0.7), "mass_spread"), (dict(accel_limit=(4, 4, 9)), "accel_limit"),
    (dict(gamma_range=(0.01, 0.05)), "gamma_range"), (dict(device="tpu"), "device"),
])
def test_bad_parameters_raise(kwargs, name):
    args = dict(num_worlds=1, seed=0) | kwargs
    with pytest.raises(ValueError, match=name):
        QuadrotorScene(**args)


def test_bad_step_inputs_raise(default):
    x, u = default.episode.x0, torch.zeros(2, 3)
    with pytest.raises(ValueError, match="x"):
        default.step(x[:, :12], u)
    with pytest.raises(ValueError, match="u"):
        default.step(x, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="x"):
        default.step(x.double(), u)
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="x"):
        default.step(bad, u)
    with pytest.raises(ValueError, match="omega_rpm"):
        default.step_rotors(x, torch.zeros(2, 3))
    ep = default.reset(0)
    ep.params["mass"] = ep.params["mass"][:1]
    with pytest.raises(ValueError, match="mass"):
        default.set_episode(ep)
    default.reset(0)


# -- guidance and the arena under the filter -------------------------------------------------------
from bundlewarp.certify import ControlAffine  # noqa: E402
from bundlewarp.experiments.episode import run_episode  # noqa: E402
from bundlewarp.experiments.methods import get_method  # noqa: E402
from bundlewarp.loop import ClosedLoop  # noqa: E402
from bundlewarp.policies import Policy, make_policy  # noqa: E402
from bundlewarp.safety import FilterSettings  # noqa: E402
from bundlewarp.scenes.base import Episode  # noqa: E402

PROCESS_VAR = torch.full((6,), 1e-3)
MODEL_ERROR = torch.tensor([0.0, 0.0, 0.0, 0.5, 0.5, 0.5])  # m/s²: lag, drag, gusts, gravity the model omits


def _fly(scene, episode, method, policy, steps):
    return run_episode(scene, episode, get_method(method), scene.nominal_model, PROCESS_VAR, seed=7, steps=steps,
                       progress=False, policy=policy, model_error=MODEL_ERROR, settings=FilterSettings(**scene.CBF_GAINS))


def test_guidance_sees_only_the_observation():
    scene = QuadrotorScene(16, seed=0, obstacles=3)
    ep = scene.reset(40)
    loop = ClosedLoop(scene, scene.nominal_model, PROCESS_VAR, seed=1, steps=200)
    obs = loop.reset(ep)
    policy = make_policy("guidance", scene, ep)
    for _ in range(200):  # fly until the obstacles bend the field
        obs = loop.step(policy.act(obs))
    u = policy.act(obs)
    # other true obstacles, the same measurements: the same command, also from a fresh policy
    moved = Episode(x0=ep.x0, goal=ep.goal, obstacles=ep.obstacles + torch.tensor([0.3, -0.2, 0.1, 0.05]),
                    params=ep.params, seed=ep.seed)
    scene.set_episode(moved)
    torch.testing.assert_close(policy.act(obs), u, rtol=0, atol=0)
    torch.testing.assert_close(make_policy("guidance", scene, moved).act(obs), u, rtol=0, atol=0)
    # not vacuous: moving the ESTIMATES changes the command
    obs.env = obs.env + 0.1
    assert (policy.act(obs) - u).abs().max() > 0.1


@pytest.mark.parametrize("k", [1, 3])
def test_guidance_flies_around_the_estimates_to_the_goal(k):
    """No filter at all: the guidance alone keeps the TRUE margins (it inflates each estimate by its
    certified radius) and reaches the goal; straight at the goal crosses a safety zone."""
    scene = QuadrotorScene(24, seed=0, obstacles=k)
    ep = scene.reset(41)
    rec = _fly(scene, ep, "none", make_policy("guidance", scene, ep), steps=2000)
    assert (rec["h"][1:] >= 0).all()
    assert scene.success(rec).float().mean() >= 0.9
    straight = _fly(scene, ep, "none", make_policy("straight", scene, ep), steps=600)
    assert (straight["h"][1:, :, 0] < 0).any(0).all()


class _ToTheCorner(Policy):
    """Adversarial nominal: full acceleration down and out toward a corner of the arena."""

    def __init__(self, scene):
        self.u = torch.tensor(scene.spec.control_max) * torch.tensor([1.0, -1.0, -1.0])

    def act(self, obs):
        return self.u.expand(obs.z_hat.shape[0], 3)


def test_mcbf_keeps_every_trial_in_the_arena():
    scene = QuadrotorScene(12, seed=0, obstacles=2)
    ep = scene.reset(42)
    arena = slice(2, 8)
    free = _fly(scene, ep, "none", _ToTheCorner(scene), steps=350)
    assert (free["h"][1:, :, arena] < 0).any(0).any(1).all()  # unfiltered: every trial leaves
    rec = _fly(scene, ep, "mcbf", _ToTheCorner(scene), steps=350)
    assert (rec["h"][1:, :, arena] >= 0).all()
    assert (rec["h"][1:] >= 0).all()
    # pressed toward the boundary, not held far from it
    assert (rec["h"][1:, :, arena].amin(dim=(0, 2)) < 0.1).all()


class _FullThrust(Policy):
    """Full acceleration along a fixed sign pattern ``[N, 3]`` (one per world), whatever is measured."""

    def __init__(self, scene, signs):
        self.u = torch.tensor(scene.spec.control_max) * signs

    def act(self, obs):
        return self.u


# driven toward each face (+x, −x, +y, −y, ceiling, floor), then two corners
DRIVES = torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
                       [1, -1, -1], [-1, 1, 1]], dtype=torch.float32)


def _double_integrator():
    """The scene's nominal model ``ż = [v, a_cmd]`` as a ControlAffine (the filter's stacked rows)."""
    eye = torch.cat([torch.zeros(3, 3), torch.eye(3)])
    return ControlAffine(lambda z: torch.cat([z[:, 3:6], torch.zeros_like(z[:, 3:6])], 1),
                         lambda z: eye.expand(z.shape[0], 6, 3))


def test_full_thrust_at_every_face_is_stopped_within_the_input_bound():
    """Each world starts at rest 0.1 m from one face and accelerates at the full a_cmd bound toward
    the opposite face (1.8 m away; two worlds toward a corner), so it arrives at > 1.2 m/s: mcbf
    with the nominal model brakes it with no true violation, every QP feasible without slack, and
    holds it within one braking reach of the driven face (of the corner's nearest face)."""
    scene = QuadrotorScene(8, seed=0)
    ep = scene.reset(43)
    centre = torch.tensor([0.0, 0.0, 1.0])
    side = torch.cross(DRIVES, torch.tensor([1.0, 2.0, 3.0]).expand(8, 3), dim=1)  # ⊥ the line of flight
    obstacle = centre + 0.6 * side / side.norm(dim=1, keepdim=True)              # clear of it by 0.38 m
    x0 = torch.cat([centre - 0.85 * DRIVES, ep.x0[:, 3:7], torch.zeros(8, 6)], 1)
    episode = Episode(x0=x0, goal=ep.goal, obstacles=torch.cat([obstacle[:, None], ep.obstacles[..., 3:]], 2),
                      params=ep.params, seed=ep.seed)
    scene.set_episode(episode)
    rec = run_episode(scene, episode, get_method("mcbf"), _double_integrator(), PROCESS_VAR, seed=7, steps=1100,
                      progress=False, policy=_FullThrust(scene, DRIVES), model_error=MODEL_ERROR,
                      settings=FilterSettings(**scene.CBF_GAINS))
    assert (rec["h"][1:] >= 0).all()
    assert (rec["slack"] == 0).all() and (rec["status"] == 0).all()
    assert (rec["x"][:, :, 7:10].norm(dim=2).amax(0) > 1.2).all()
    faces = DRIVES.repeat_interleave(2, dim=1) * torch.tensor([1.0, -1.0]).repeat(3) > 0  # [8, 6] driven faces
    final = scene.constraints(rec["x"][-1])[:, 1:]
    nearest = torch.where(faces, final, torch.full_like(final, math.inf)).amin(1)
    assert (nearest < scene.brake_reach).all()
