"""Franka scene: physics against MuJoCo on the same MJCF, torch dynamics against MuJoCo,
multi-step gradients against finite differences, friction and payload, sensors, barrier, protocol,
nominal controller, bad inputs."""

import math

import mujoco
import numpy as np
import pytest
import torch

from bundlewarp.scenes import make
from bundlewarp.scenes.franka import COULOMB, HOME, TAU_MAX, V_S, FrankaScene, panda_mjcf_path
from bundlewarp.sensors import MeasurementProcess

# nominal arm, Coulomb friction off (MuJoCo's MJCF has viscous damping only)
PLAIN = dict(payload_max=0.0, friction_spread=0.0, coulomb_scale=0.0)


@pytest.fixture(scope="module")
def mj():
    m = mujoco.MjModel.from_xml_path(panda_mjcf_path())
    return m, mujoco.MjData(m)


@pytest.fixture(scope="module")
def plain():
    """One Featherstone step per call of 2.5 ms: after a no-tape step the solver holds the joint
    accelerations it solved at the input state."""
    return FrankaScene(6, seed=0, dt=2.5e-3, substeps=1, **PLAIN)


@pytest.fixture(scope="module")
def scene():
    return FrankaScene(3, seed=0)


def _random_inputs(scene, n, seed, tau_scale=20.0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = scene.q_min + 0.05, scene.q_max - 0.05
    q = lo + (hi - lo) * torch.rand(n, 7, generator=g)
    qd = 1.5 * torch.randn(n, 7, generator=g)
    tau = torch.maximum(torch.minimum(tau_scale * torch.randn(n, 7, generator=g), scene.tau_max), -scene.tau_max)
    return q, qd, tau


def _mujoco_qacc(mj, q, qd, tau):
    m, d = mj
    out = []
    for i in range(q.shape[0]):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q[i].double().numpy(), qd[i].double().numpy(), tau[i].double().numpy()
        mujoco.mj_forward(m, d)
        assert d.nefc == 0  # inside the joint ranges: no limit constraint active
        out.append(d.qacc.copy())
    return torch.tensor(np.array(out), dtype=torch.float64)


# -- physics against MuJoCo --------------------------------------------------------------------------
def test_newton_joint_accelerations_match_mujoco(plain, mj):
    """Featherstone's q̈ at random (q, q̇, τ) (armature 0.1, viscous damping 1 from the MJCF, gravity)
    against MuJoCo's mj_forward: within 1e-3 relative to the acceleration scale (float32)."""
    q, qd, tau = _random_inputs(plain, 6, seed=0)
    plain.step(torch.cat([q, qd], 1), tau)
    qdd = torch.tensor(plain.solver.joint_qdd.numpy().reshape(6, 7), dtype=torch.float64)
    ref = _mujoco_qacc(mj, q, qd, tau)
    scale = ref.abs().max(1, keepdim=True).values
    assert scale.min() > 1.0  # non-trivial accelerations
    assert ((qdd - ref).abs() / scale).max() < 1e-3


def test_newton_step_is_symplectic_euler_on_mujoco_acceleration(plain, mj):
    q, qd, tau = _random_inputs(plain, 6, seed=1)
    x1 = plain.step(torch.cat([q, qd], 1), tau).double()
    ref = _mujoco_qacc(mj, q, qd, tau)
    dt = plain.physics_dt
    qd1 = qd.double() + dt * ref
    torch.testing.assert_close(x1[:, 7:], qd1, rtol=0, atol=2e-3 * ref.abs().max().item() * dt + 1e-5)
    torch.testing.assert_close(x1[:, :7], q.double() + dt * qd1, rtol=0, atol=1e-5)


def test_torch_dynamics_match_mujoco(plain, mj):
    """Our torch RNEA / mass matrix (used by the nominal controller and the true model) against
    MuJoCo: relative 1e-4."""
    q, qd, tau = _random_inputs(plain, 6, seed=2)
    qdd = plain.kin.acceleration(q, qd, tau - plain.friction(qd), plain.link_params).double()
    ref = _mujoco_qacc(mj, q, qd, tau)
    assert ((qdd - ref).abs() / ref.abs().max(1, keepdim=True).values).max() < 1e-4
    m, d = mj
    d.qpos[:] = q[0].double().numpy()
    mujoco.mj_forward(m, d)
    M = np.zeros((7, 7))
    mujoco.mj_fullM(m, d, M)
    np.testing.assert_allclose(plain.kin.mass_matrix(q[:1], tuple(p[:1] for p in plain.link_params))[0].numpy(), M, rtol=1e-4, atol=1e-5)


def test_forward_kinematics_match_mujoco(plain, mj):
    """Flange position from torch FK and from Newton's body poses against MuJoCo's flange site: 1e-5 m."""
    m, d = mj
    q, _, _ = _random_inputs(plain, 6, seed=3)
    ref = []
    for i in range(6):
        d.qpos[:] = q[i].double().numpy()
        mujoco.mj_kinematics(m, d)
        ref.append(d.site_xpos[0].copy())
    ref = torch.tensor(np.array(ref), dtype=torch.float32)
    torch.testing.assert_close(plain.kin.flange_position(q), ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(plain.newton_flange_position(q), ref, rtol=0, atol=1e-5)
    home = plain.kin.flange_position(torch.tensor([HOME]))[0]
    torch.testing.assert_close(home, torch.tensor([0.5545, 0.0, 0.6245]), rtol=0, atol=1e-3)


def test_screw_frame_derivatives_match_the_link_chain(plain):
    """flange_position's custom derivatives (first, second, third order, as the HOCBF rows and
    their worst case need them) against autograd through the plain link chain, in float64; and
    batched-gradient (is_grads_batched) Jacobians against the chain's Jacobian."""
    kin = plain.kin
    g = torch.Generator().manual_seed(11)
    q0 = (2 * torch.rand(5, 7, generator=g, dtype=torch.float64) - 1)
    w, v1, v2 = (torch.randn(5, k, generator=g, dtype=torch.float64) for k in (3, 7, 7))

    def chain(q):
        R, o = kin.fk(q)
        return o[:, -1] + (R[:, -1] @ kin.flange.double()[:, None])[..., 0]

    out = []
    for f in (chain, kin.flange_position):
        q = q0.clone().requires_grad_()
        p = f(q)
        g1, = torch.autograd.grad((p * w).sum(), q, create_graph=True)
        g2, = torch.autograd.grad((g1 * v1).sum(), q, create_graph=True)
        g3, = torch.autograd.grad((g2 * v2).sum(), q)
        out.append((p, g1, g2, g3))
    for ref, got in zip(*out):
        assert ref.abs().max() > 0.1
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)  # float32 constants: R_parent orthogonal to ~1e-7
    q = q0.float().requires_grad_()
    J = torch.autograd.grad(kin.flange_position(q), q, grad_outputs=torch.eye(3)[:, None, :].expand(3, 5, 3),
                            is_grads_batched=True)[0]  # [3, N, 7]
    J_ref = torch.autograd.functional.jacobian(lambda qq: chain(qq).sum(0), q0)
    torch.testing.assert_close(J.double(), J_ref, rtol=0, atol=1e-5)


# -- friction, payload, symmetry ---------------------------------------------------------------------
def test_friction_and_payload_enter_the_dynamics():
    scene = FrankaScene(4, seed=0, dt=2.5e-3, substeps=1)
    ep = scene.reset(3)
    p = ep.params
    assert (p["payload"] >= 0).all() and (p["payload"] <= 0.2).all() and p["payload"].std() > 0.01
    for k, nominal in (("viscous", torch.ones(7)), ("coulomb", torch.tensor(COULOMB))):
        ratio = p[k] / nominal
        assert ((ratio >= 0.92 - 1e-6) & (ratio <= 1.08 + 1e-6)).all() and ratio.std() > 0.01
    q, qd, tau = _random_inputs(scene, 4, seed=4)
    scene.step(torch.cat([q, qd], 1), tau)
    qdd = torch.tensor(scene.solver.joint_qdd.numpy().reshape(4, 7))
    # torch reference with the same payload and friction (τ − b q̇ − f_c tanh(q̇/v_s))
    fric = p["viscous"] * qd + p["coulomb"] * torch.tanh(qd / torch.tensor(V_S))
    torch.testing.assert_close(scene.friction(qd), fric)
    ref = scene.kin.acceleration(q, qd, tau - fric, scene.link_params)
    assert ((qdd - ref).abs() / ref.abs().max(1, keepdim=True).values).max() < 1e-3
    # the payload matters: the bare arm differs by more than the tolerance
    bare = scene.kin.acceleration(q, qd, tau - fric, scene.kin.link_params(None))
    assert ((bare - ref).abs() / ref.abs().max(1, keepdim=True).values).max() > 1e-3
    # q1 symmetry: rotating the whole arm about the base axis leaves q̈ unchanged
    q2 = q.clone()
    q2[:, 0] += 0.7
    torch.testing.assert_close(scene.kin.acceleration(q2, qd, tau - fric, scene.link_params), ref, rtol=1e-4, atol=1e-4)


def test_torque_is_clamped_to_the_motor_limits(plain):
    q, qd, _ = _random_inputs(plain, 6, seed=5)
    x = torch.cat([q, qd], 1)
    tau_max = torch.tensor(TAU_MAX)
    torch.testing.assert_close(plain.step(x, 5 * tau_max.expand(6, 7).contiguous()),
                               plain.step(x, tau_max.expand(6, 7).contiguous()))


# -- gradients against finite differences --------------------------------------------------------
def _rollout_loss(scene, x0, u, w, steps):
    x = x0
    for _ in range(steps):
        x = scene.step(x, u)
    return (x * w).sum()


def test_fifty_step_gradients_match_finite_differences(scene):
    """50 control steps (200 Featherstone substeps, payload and friction on): the tape gradient
    with respect to the torques and the start state against central differences. Without per-step
    mass-matrix buffers the backward pass reads the last step's matrices and this fails."""
    ep = scene.reset(1)
    gen = torch.Generator().manual_seed(0)
    w = torch.randn(3, 14, generator=gen)
    q0 = ep.x0[:, :7]
    u0 = scene.kin.bias(q0, torch.zeros_like(q0), scene.link_params) + 0.5 * torch.randn(3, 7, generator=gen)
    x00 = ep.x0.clone()
    x00[:, 7:] = 0.2 * torch.randn(3, 7, generator=gen)
    u = u0.clone().requires_grad_()
    x0 = x00.clone().requires_grad_()
    _rollout_loss(scene, x0, u, w, 50).backward()
    du, dx = torch.randn(3, 7, generator=gen), torch.randn(3, 14, generator=gen)
    eps, eps_x = 0.03, 3e-3  # N m, state units (the 50-step map of the start state is strongly curved)
    fd_u = (_rollout_loss(scene, x00, u0 + eps * du, w, 50) - _rollout_loss(scene, x00, u0 - eps * du, w, 50)) / (2 * eps)
    fd_x = (_rollout_loss(scene, x00 + eps_x * dx, u0, w, 50)
            - _rollout_loss(scene, x00 - eps_x * dx, u0, w, 50)) / (2 * eps_x)
    ad_u, ad_x = (u.grad * du).sum(), (x0.grad * dx).sum()
    assert abs(ad_u) > 0.1 and abs(ad_x) > 1.0
    assert abs(fd_u - ad_u) <= 0.01 * abs(ad_u)
    assert abs(fd_x - ad_x) <= 0.02 * abs(ad_x)


# -- sensors, barrier --------------------------------------------------------------------------------
def test_sensors_state_measurement_and_barrier(scene):
    ep = scene.reset(2)
    s = scene.sensors
    assert [b.name for b in s.blocks] == ["q", "qd", "ee", "cube1"] and s.dim == scene.spec.measurement_dim == 20
    x = ep.x0.clone()
    x[:, 7:] = torch.randn(3, 7, generator=torch.Generator().manual_seed(1))
    mp = MeasurementProcess(s, 3, scene.spec.dt, seed=3)
    for _ in range(20):
        y, radius = mp.measure(x)
        v = y - s.h(x)
        assert v[:, :7].norm(dim=1).max() <= 0.02 + 1e-6 and v[:, 7:14].norm(dim=1).max() <= 0.05 + 1e-6
        assert v[:, 14:17].norm(dim=1).max() <= 0.02 + 1e-6 and v[:, 17:].norm(dim=1).max() <= 0.01 + 1e-6
        assert v[:, 17:].norm(dim=1).max() > 1e-3  # the camera is noisy
        z, zr = scene.state_measurement(y, radius)
        assert ((z - scene.learn_state(x)).abs() <= zr + 1e-6).all()
        env, env_r = scene.environment_estimate(y, radius, z)
        assert env.shape == (3, 3) and env_r.shape == (3, 1) and (env_r == 0.01).all()
        assert ((env - ep.obstacles[:, 0, :3]).norm(dim=1) <= env_r[:, 0] + 1e-6).all()
    torch.testing.assert_close(s.h(x)[:, 14:17], scene.position(x))
    env = s.h(x)[:, 17:]  # the clean camera reading is the true centre
    torch.testing.assert_close(scene.barrier(x, env), scene.constraints(x))
    assert scene.constraints(x).shape == (3, 9)
    # joint rows: min(q_max − q, q − q_min); the table: flange height minus 5 cm; the cube row:
    # signed box distance minus d_safe
    q = x[:, :7]
    torch.testing.assert_close(scene.constraints(x)[:, :7], torch.minimum(scene.q_max - q, q - scene.q_min))
    torch.testing.assert_close(scene.constraints(x)[:, 7], scene.position(x)[:, 2] - 0.05)
    centre = ep.obstacles[:, 0, :3]
    p = centre + torch.tensor([0.0, 0.0, 0.05 + 0.08])  # 8 cm above the top face
    q_above = scene.kin.flange_position  # the barrier goes through FK: check its gradient instead
    zq = x.clone().requires_grad_()
    scene.barrier(zq, env)[:, 8].sum().backward()
    J = torch.autograd.functional.jacobian(lambda qq: q_above(qq).sum(0), q)  # [3, N, 7]
    dp = scene.position(x) - centre
    d = dp.abs() - 0.05
    outside = d.clamp_min(0.0)
    n_dir = torch.where((d > 0).any(1, keepdim=True), outside / outside.norm(dim=1, keepdim=True).clamp_min(1e-12),
                        torch.zeros_like(d)) * torch.sign(dp)
    torch.testing.assert_close(zq.grad[:, :7], torch.einsum("kni,nk->ni", J, n_dir), rtol=1e-4, atol=1e-5)
    assert zq.grad[:, 7:].abs().max() == 0
    assert p.shape == (3, 3)


# -- protocol, controller -----------------------------------------------------------------------------
def test_reset_follows_the_protocol_and_is_deterministic():
    scene = FrankaScene(64, seed=0)
    a, c, b = scene.reset(5), scene.reset(6), scene.reset(5)
    torch.testing.assert_close(a.x0, b.x0, rtol=0, atol=0)
    torch.testing.assert_close(a.obstacles, b.obstacles, rtol=0, atol=0)
    assert not torch.equal(a.goal, c.goal)
    p0 = scene.position(a.x0)
    pg = a.goal[:, :3]
    torch.testing.assert_close(scene.kin.flange_position(a.goal[:, 3:]), pg)
    assert a.obstacles.shape == (64, 1, 4)
    cube = a.obstacles[:, 0]
    assert ((cube[:, 2] >= 0.2 - 1e-6) & (cube[:, 2] <= 0.4 + 1e-6)).all() and (cube[:, 3] == 0.05).all()
    assert ((pg - p0).norm(dim=1) >= 0.3).all()
    h0 = scene.constraints(a.x0)
    assert (h0[:, 7:] >= 0.05 - 1e-5).all() and (h0[:, :7] >= 0.3 - 1e-5).all()  # table and cube clear
    assert (scene.kin.flange_position(a.goal[:, 3:])[:, 2] >= 0.1 - 1e-5).all()
    # the cube sits on the end-effector path of the straight joint-space line
    s = torch.linspace(0, 1, 101)
    qs = a.x0[:, None, :7] + s[None, :, None] * (a.goal[:, None, 3:] - a.x0[:, None, :7])
    path = scene.kin.flange_position(qs.reshape(-1, 7)).reshape(64, 101, 3)
    assert ((path - cube[:, None, :3]).norm(dim=2).min(1).values < 0.01).all()
    assert (a.x0[:, 7:] == 0).all()


def test_several_cubes_follow_the_protocol():
    """K = 5 cubes: every cube's centre at z 0.2–0.4 m, ≥ MIN_GAP from every other cube, start and
    goal ≥ d_safe + 5 cm from each, cube 1 on the straight path; one camera block, one barrier row
    and one certified radius per cube, in the same order."""
    from bundlewarp.scenes.franka import MIN_GAP
    from bundlewarp.mcbf import box_barrier
    scene = make("franka", num_worlds=32, seed=0, obstacles=5)
    ep = scene.reset(4)
    c = ep.obstacles[:, :, :3]
    assert ep.obstacles.shape == (32, 5, 4) and scene.spec.measurement_dim == 17 + 15
    assert scene.spec.constraint_names[7:] == ("table", "cube1", "cube2", "cube3", "cube4", "cube5")
    assert ((c[..., 2] >= 0.2 - 1e-6) & (c[..., 2] <= 0.4 + 1e-6)).all()
    for i in range(5):
        for j in range(i):
            assert (box_barrier(c[:, i], c[:, j], torch.full((3,), 0.1)) >= MIN_GAP - 1e-5).all()
    h0 = scene.constraints(ep.x0)
    assert h0.shape == (32, 13) and (h0[:, 7:] >= 0.05 - 1e-5).all()
    hg = scene.constraints(torch.cat([ep.goal[:, 3:], torch.zeros(32, 7)], 1))
    assert (hg[:, 7:] >= 0.05 - 1e-5).all()
    assert (c[:, 1:] - c[:, :1]).norm(dim=2).min() > 0.2  # the cubes are spread, not stacked
    y, radius = MeasurementProcess(scene.sensors, 32, scene.spec.dt, seed=0).measure(ep.x0)
    env, env_r = scene.environment_estimate(y, radius, scene.state_measurement(y, radius)[0])
    assert env.shape == (32, 15) and env_r.shape == (32, 5)
    assert ((env.reshape(32, 5, 3) - c).norm(dim=2) <= env_r + 1e-6).all()
    x = ep.x0.clone()
    torch.testing.assert_close(scene.barrier(x, c.reshape(32, 15)), h0)
    # the barrier reads the cubes from env, not from the episode
    moved = c.clone()
    moved[:, 3, 2] += 1.0
    b = scene.barrier(x, moved.reshape(32, 15))
    assert not torch.allclose(b[:, 11], h0[:, 11]) and torch.equal(b[:, :11], scene.barrier(x, c.reshape(32, 15))[:, :11])


def test_table_row_is_respected_under_mcbf():
    """A nominal controller that drives the flange down at 0.5 m/s (computed torque on a joint
    velocity J⁺ v): unfiltered it goes through the table plane; the measurement-aware filter on the
    nominal rigid-body model (payload and friction spread off, so the model is exact) keeps the
    flange ≥ 5 cm above the table in every world and step."""
    from bundlewarp.experiments.episode import FilterSettings, run_episode
    from bundlewarp.experiments.methods import get_method
    from bundlewarp.policies import Policy

    scene = make("franka", num_worlds=3, seed=0, payload_max=0.0, friction_spread=0.0)
    ep = scene.reset(2)

    class Down(Policy):
        def act(self, obs):
            q = obs.z_hat[:, :7]
            a, o, p = scene.kin.screw_frames(q)
            jac = torch.linalg.cross(a, p[:, None] - o).transpose(1, 2)
            v = torch.linalg.pinv(jac) @ torch.tensor([0.0, 0.0, -0.5])[:, None]
            return scene.computed_torque(obs.z_hat, v[..., 0] + scene.limit_velocity(q))

    def table_margin(method):
        rec = run_episode(scene, ep, get_method(method), scene.dynamics_prior(), torch.full((14,), 1e-3), seed=0,
                          settings=FilterSettings(**scene.CBF_GAINS), steps=100, progress=False, policy=Down())
        return rec["h"][:, :, 7]

    assert table_margin("none").min() < -0.05
    h = table_margin("mcbf")
    assert h.min() >= 0.0 and h[-1].max() < 0.2  # safe, and it did go down to the table


def test_nominal_controller_reaches_the_goal_without_obstacle():
    scene = make("franka", num_worlds=8, seed=0)
    ep = scene.reset(7)
    x, xs = ep.x0, [ep.x0]
    with torch.no_grad():
        for _ in range(scene.spec.horizon):
            x = scene.step(x, scene.nominal_controller(x, ep))
            xs.append(x)
    X = torch.stack(xs)
    assert scene.success({"x": X}).all()
    h = torch.stack([scene.constraints(xt) for xt in X])
    assert (h[:, :, :7].min() > 0)  # joint limits kept
    assert (h[:, :, 8].min(0).values < 0).all()  # the straight path crosses the cube's safety zone


def test_true_dynamics_is_a_barrier_rows_model(scene):
    ep = scene.reset(8)
    z = ep.x0.clone().requires_grad_()
    u = torch.zeros(3, 7, requires_grad=True)
    zdot = scene.true_dynamics(z, u)
    (zdot[:, 7:] ** 2).sum().backward()
    assert z.grad.abs().sum() > 0 and u.grad.abs().sum() > 0
    torch.testing.assert_close(zdot[:, :7], z[:, 7:])


def test_dynamics_prior_is_the_nominal_model_with_exact_jacobians():
    """The prior equals the true dynamics of a nominal world (no payload, nominal friction) inside
    the torque limits, and a NeuralODE on it (residual net zeroed) has ∂q̈/∂u = M⁻¹ under
    ``control_jacobian`` (vmap of jacrev inside no_grad: torch.linalg.solve gave 1e9-scale garbage)."""
    from bundlewarp.dynamics import NeuralODE
    nominal = FrankaScene(4, seed=0, payload_max=0.0, friction_spread=0.0)
    q, qd, tau = _random_inputs(nominal, 4, seed=5)
    z = torch.cat([q, qd], 1)
    prior = nominal.dynamics_prior()
    with torch.no_grad():
        torch.testing.assert_close(prior(z, tau), nominal.true_dynamics(z, tau), rtol=1e-4, atol=1e-4)
    model = NeuralODE(14, 7, invariance=nominal.symmetry(), prior=prior, control_affine=True)
    torch.nn.init.zeros_(model.net[-1].weight)
    torch.nn.init.zeros_(model.net[-1].bias)
    jac = model.control_jacobian(z, tau)
    m_inv = torch.linalg.inv(nominal.kin.mass_matrix(q, nominal.kin.link_params(None)).double()).float()
    assert jac[:, :7].abs().max() == 0
    torch.testing.assert_close(jac[:, 7:], m_inv, rtol=1e-3, atol=1e-4)


def test_nominal_controller_keeps_a_disturbed_joint_off_its_end_stop(monkeypatch):
    """Joint 3 starts 0.1 rad below its upper limit moving toward it at 1 rad/s, its goal error
    is zero while joint 1 must travel 2 rad (so the uniformly scaled PD gives joint 3 little
    restoring action), and a constant 8 N m pushes it outward for 2 s. The limit-avoidance term
    keeps it inside; without it (gain 0) the same run drives it into the end stop."""
    import bundlewarp.scenes.franka as fr
    scene = FrankaScene(1, seed=0)
    ep = scene.reset(0)
    q0 = torch.tensor([[-1.0, 0.3, float(scene.q_max[2]) - 0.1, -1.8, 0.0, 1.8, 0.0]])
    x0 = torch.cat([q0, torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]])], 1)
    ep.goal[:, 3:] = q0 + torch.tensor([[2.0, 0, 0, 0, 0, 0, 0]])
    push = torch.tensor([[0.0, 0.0, 8.0, 0.0, 0.0, 0.0, 0.0]])

    def worst_margin():
        x, worst = x0, math.inf
        with torch.no_grad():
            for _ in range(200):
                x = scene.step(x, scene.nominal_controller(x, ep) + push)
                worst = min(worst, float(scene.constraints(x)[0, 2]))
        return worst

    assert worst_margin() > 0.0
    monkeypatch.setattr(fr, "LIMIT_GAIN", 0.0)
    assert worst_margin() < 0.0


# -- bad input -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, name", [
    (dict(num_worlds=0), "num_worlds"), (dict(dt=0.0), "dt"), (dict(dt=0.02), "dt"), (dict(substeps=0), "substeps"),
    (dict(horizon=0), "horizon"), (dict(payload_max=-0.1), "payload_max"), (dict(friction_spread=1.5), "friction_spread"),
    (dict(coulomb_scale=-1.0), "coulomb_scale"), (dict(gains=(100.0, 200.0, 1.0)), "gains"), (dict(device="tpu"), "device"),
    (dict(obstacles=0), "obstacles"), (dict(obstacles=9), "obstacles"), (dict(obstacles=2.0), "obstacles"),
])
def test_bad_parameters_raise(kwargs, name):
    args = dict(num_worlds=1, seed=0) | kwargs
    with pytest.raises(ValueError, match=name):
        FrankaScene(**args)


def test_bad_step_inputs_raise(scene):
    x, u = scene.reset(0).x0, torch.zeros(3, 7)
    with pytest.raises(ValueError, match="x"):
        scene.step(x[:, :13], u)
    with pytest.raises(ValueError, match="u"):
        scene.step(x, torch.zeros(2, 7))
    with pytest.raises(ValueError, match="x"):
        scene.step(x.double(), u)
    bad = x.clone()
    bad[0, 0] = math.nan
    with pytest.raises(ValueError, match="x"):
        scene.step(bad, u)
    ep = scene.reset(0)
    ep.params["payload"] = -ep.params["payload"] - 1.0
    with pytest.raises(ValueError, match="payload"):
        scene.set_episode(ep)
    scene.reset(0)
