"""MPM worm: tape gradients vs finite differences (free flight and ground contact), checkpointed
segments vs one tape, mirror symmetry, unstable inputs caught (flag / error, never a segfault)."""

import math

import pytest
import torch

from bundlewarp.scenes.worm import MPM_DT, WormScene, simulate


@pytest.fixture(scope="module")
def scene():
    return WormScene(2, resolution="quick", control_dt=4 * MPM_DT, seed=0)


def _state(scene, lift):
    x = scene.rest_state(torch.tensor([[0.0, 0.0], [0.3, -0.2]]), torch.tensor([0.0, 0.7]))
    _, _, pos, vel, C, F = scene.unpack(x)
    pos = pos + torch.tensor([0.0, 0.0, lift])
    gen = torch.Generator().manual_seed(0)
    vel = vel + 0.05 * torch.randn(vel.shape, generator=gen)
    return pos.contiguous(), vel.contiguous(), C.contiguous(), F.contiguous()


def _loss(scene, pos, vel, C, F, acts, params, weights):
    p, v, _, _ = simulate(scene, pos, vel, C, F, acts, params)
    return (weights * p).sum() + 0.1 * (weights * v).sum()


def _setup(scene, lift, steps):
    gen = torch.Generator().manual_seed(1)
    state = _state(scene, lift)
    acts = 0.3 + 0.4 * torch.rand(steps, 2, scene.num_groups, generator=gen)
    params = {k: scene.params[k].clone() for k in ("mu", "lam", "muscle")}
    weights = torch.randn(state[0].shape, generator=gen)
    return state, acts, params, weights


def _grads(scene, state, acts, params, weights):
    acts = acts.clone().requires_grad_(True)
    pr = {k: v.clone().requires_grad_(True) for k, v in params.items()}
    vel = state[1].clone().requires_grad_(True)
    loss = _loss(scene, state[0], vel, state[2], state[3], acts, pr, weights)
    loss.backward()
    return acts.grad, {k: v.grad for k, v in pr.items()}, vel.grad


def _fd(scene, state, acts, params, weights, which, eps):
    def f(sign):
        a, pr, v = acts.clone(), {k: t.clone() for k, t in params.items()}, state[1].clone()
        kind, idx = which
        if kind == "act":
            a[idx] += sign * eps
        elif kind == "vel":
            v[idx] += sign * eps
        else:
            pr[kind][idx] += sign * eps * params[kind][idx]
        with torch.no_grad():
            return float(_loss(scene, state[0], v, state[2], state[3], a, pr, weights).double())
    return (f(1) - f(-1)) / (2 * eps)


def test_gradients_match_finite_differences_in_free_flight(scene):
    state, acts, params, weights = _setup(scene, lift=0.12, steps=6)
    g_act, g_par, g_vel = _grads(scene, state, acts, params, weights)
    assert torch.isfinite(g_act).all() and g_act.abs().sum() > 0
    checks = [(("act", (0, 0, 0)), g_act[0, 0, 0], 0.05), (("act", (3, 1, 2)), g_act[3, 1, 2], 0.05),
              (("mu", 0), g_par["mu"][0] * params["mu"][0], 0.05), (("lam", 1), g_par["lam"][1] * params["lam"][1], 0.05),
              (("muscle", 0), g_par["muscle"][0] * params["muscle"][0], 0.05),
              (("vel", (10, 2)), g_vel[10, 2], 0.1)]
    for which, tape, eps in checks:
        fd = _fd(scene, state, acts, params, weights, which, eps)
        assert abs(float(tape) - fd) <= 0.01 * abs(fd) + 1e-6, (which, float(tape), fd)
        assert abs(fd) > 1e-4, which  # the check has something to compare


def test_gradients_with_ground_contact_agree_in_sign_and_size(scene):
    state, acts, params, weights = _setup(scene, lift=0.0, steps=6)
    g_act, g_par, _ = _grads(scene, state, acts, params, weights)
    assert torch.isfinite(g_act).all() and all(torch.isfinite(g).all() for g in g_par.values())
    for which, tape in ((("act", (0, 0, 2)), g_act[0, 0, 2]), (("act", (2, 1, 6)), g_act[2, 1, 6]),
                        (("mu", 1), g_par["mu"][1] * params["mu"][1])):
        fd = _fd(scene, state, acts, params, weights, which, 0.05)
        assert math.copysign(1, float(tape)) == math.copysign(1, fd), (which, float(tape), fd)
        assert 0.5 <= float(tape) / fd <= 2.0, (which, float(tape), fd)


def test_checkpointed_segments_give_the_same_gradient(scene):
    state, acts, params, weights = _setup(scene, lift=0.0, steps=4)
    scene.checkpoint_every = 1
    g1 = _grads(scene, state, acts, params, weights)[0]
    scene.checkpoint_every = 4
    g4 = _grads(scene, state, acts, params, weights)[0]
    scene.checkpoint_every = 5
    torch.testing.assert_close(g1, g4, rtol=1e-4, atol=1e-6)


def test_scene_step_is_differentiable_in_the_gait_command(scene):
    x = scene.rest_state(torch.zeros(2, 2), torch.zeros(2))
    u = torch.tensor([[0.8, 0.0], [0.6, 0.3]], requires_grad=True)
    z = scene.learn_state(scene.step(x, u))
    z[:, 0].sum().backward()
    assert torch.isfinite(u.grad).all() and u.grad[:, 0].abs().min() > 0


def test_mirror_symmetric_body_cannot_turn():
    s = WormScene(1, resolution="quick", control_dt=40 * MPM_DT, muscle_layout="paper4")
    x = s.rest_state(torch.zeros(1, 2), torch.zeros(1))
    for u in ([1.0, 0.0], [1.0, 1.0]):
        x = s.step(x, torch.tensor([u]))
    z = s.learn_state(x)
    assert abs(float(z[0, 2])) < 1e-4 and abs(float(z[0, 1])) < 1e-5
    assert float(s.particles(x)[0, :, 1].mean()) == pytest.approx(0.0, abs=1e-5)


def test_unstable_inputs_are_flagged_or_raise_never_crash():
    with pytest.raises(ValueError, match="substep_dt"):
        WormScene(1, resolution="paper", substep_dt=5e-4)
    with pytest.raises(ValueError, match="substep_dt"):
        WormScene(1, resolution="quick", youngs=5e7)
    with pytest.raises(ValueError, match="muscle_factor"):
        WormScene(1, resolution="quick", muscle_factor=50.0)
    s = WormScene(2, resolution="quick", control_dt=2 * MPM_DT, on_failure="flag")
    x = s.rest_state(torch.zeros(2, 2), torch.zeros(2))
    P = s.num_particles
    bad = x.clone()
    bad[0, 5 + 3 * P + 2] = 1.0e4  # one particle of world 0 flies upward at 10 km/s
    bad[1, 5 + 2] = 50.0  # one particle of world 1 far above its grid window
    x1 = s.step(bad, torch.tensor([[1.0, 0.0], [1.0, 0.0]]))
    assert s.failed.tolist() == [True, True]
    torch.testing.assert_close(x1, bad)  # failed worlds are frozen
    s.on_failure = "raise"
    with pytest.raises(FloatingPointError, match="unstable"):
        s.step(bad, torch.tensor([[1.0, 0.0], [1.0, 0.0]]))
    ok = s.step(x, torch.tensor([[1.0, 0.0], [1.0, 0.0]]))
    assert torch.isfinite(ok).all() and not s.last_fail.any()
