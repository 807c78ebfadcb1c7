"""gp-mpc's parts on small cases with known answers: the GP recovers a known residual and matches
GPyTorch's own posterior, the chance tightening grows with the GP's variance, and on a single
integrator the MPC's first input is the closed form that keeps the chance constraint (checked by
Monte Carlo)."""

import dataclasses
from types import SimpleNamespace

import gpytorch
import pytest
import torch

from bundlewarp.loop import Observation
from bundlewarp.safety import FilterSettings
from bundlewarp.safety.gpmpc import ChanceTightening, Corrected, ResidualGP, gp_mpc_layer
from bundlewarp.safety.predictive import PredictiveFilter, PredictiveSettings, predict
from bundlewarp.scenes.base import SceneSpec
from test_baselines import float64_default  # noqa: F401 (the autouse float64 fixture of these modules)


def samples(n, noise, seed=0, fn=lambda x: 0.5 * torch.sin(2.0 * x[:, :1]) + 0.2 * x[:, 1:2]):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g) * 2 - 1
    return x, fn(x) + noise * torch.randn(n, 1, generator=g)


def test_gp_recovers_a_known_residual_and_matches_gpytorch():
    x, y = samples(100, 0.02)
    gp = ResidualGP(x, y, iterations=50)
    test = torch.rand(50, 2, generator=torch.Generator().manual_seed(9)) * 1.6 - 0.8
    mean, var = gp.mean_var(test)
    truth = 0.5 * torch.sin(2.0 * test[:, :1]) + 0.2 * test[:, 1:2]
    assert (mean - truth).abs().max() < 0.03
    assert 0.5 < float(gp.noise.sqrt() * gp.y_std) / 0.02 < 2.0  # the noise level is learned
    # GPyTorch's own posterior with the same hyperparameters
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        xs = (test - gp.x_mean) / gp.x_std
        post = gp.likelihood(gp.gp(xs.expand(1, *xs.shape)))
    assert torch.allclose(mean[:, 0], post.mean[0] * gp.y_std + gp.y_mean, atol=1e-6)
    assert torch.allclose(var[:, 0], post.variance[0] * gp.y_std ** 2, rtol=1e-4, atol=1e-10)
    # far from the data the posterior falls back to the prior: a larger variance
    far = torch.tensor([[4.0, 4.0]])
    assert float(gp.mean_var(far)[1]) > 10 * float(var.max())


def integrator_scene():
    """ż = u, |u| ≤ 1, the constraint z ≤ 1 (relative degree 1)."""
    spec = SceneSpec("line", 1, 1, 1, 1, 1, dt=0.01, horizon=10, control_min=(-1.0,), control_max=(1.0,),
                     constraint_names=("wall",), goal_tolerance=0.1, relative_degree=1)
    return SimpleNamespace(spec=spec, device=torch.device("cpu"), barrier=lambda z, env: 1.0 - z)


def obs_at(z):
    zero = torch.zeros(z.shape[0], 1)
    return Observation(t=0, z_hat=z, z_meas=z, z_radius=torch.zeros_like(z), env=zero, env_radius=zero,
                       env_now=zero, env_now_radius=zero, goal=zero, y=z, radius=torch.zeros_like(z))


def test_tightening_grows_with_the_gp_variance():
    x, y = samples(100, 0.05)
    gp = ResidualGP(x * torch.tensor([0.5, 1.0]), y, iterations=40)  # data on z in [-0.5, 0.5]
    tight = ChanceTightening(gp, first=0, p=0.05)
    plan = torch.zeros(2, 2, 1)
    pred = predict(lambda z, u: u, torch.tensor([[0.0], [3.0]]), plan, 1.0, 4)  # inside / far outside the data
    grads = -torch.ones(4, 2, 1, 1)
    tau = tight(pred, grads, [1, 2, 3, 4])
    assert (tau[1:] > tau[:-1]).all()                   # grows along the horizon ...
    assert (tau[:, 1] > 2 * tau[:, 0]).all()            # ... and with the GP's variance
    # the closed form at the first interval end: z · dt · σ(z0, u0)
    _, var = gp.mean_var(torch.tensor([[0.0, 0.0], [3.0, 0.0]]))
    assert torch.allclose(tau[0, :, 0], tight.quantile * 0.25 * var[:, 0].sqrt(), rtol=1e-9)


def test_chance_constrained_mpc_matches_the_closed_form_and_keeps_the_constraint():
    # residual: a constant 0.1 plus noise σ = 0.3 (GP input z and u)
    g = torch.Generator().manual_seed(2)
    x = torch.rand(200, 2, generator=g) * 2 - 1
    y = 0.1 + 0.3 * torch.randn(200, 1, generator=g)
    gp = ResidualGP(x, y, iterations=10, lengthscale=10.0)  # long length scales: a flat fitted mean
    p, x0 = 0.05, 0.6
    ps = PredictiveSettings(horizon=1.0, steps=4, blocks=4, iterations=6)
    scene = integrator_scene()
    model = lambda z, u: u  # noqa: E731
    layer = PredictiveFilter(scene, model, FilterSettings(), ps, tightening=ChanceTightening(gp, 0, p),
                             prediction=Corrected(model, gp, 0))
    u, info = layer.act(obs_at(torch.tensor([[x0]])), torch.ones(1, 1))
    assert info.status.tolist() == [0]
    u0, dt = float(u), 0.25
    mean, var = gp.mean_var(torch.tensor([[x0, u0]]))
    q = ChanceTightening(gp, 0, p).quantile
    # binding at the first interval end: x0 + dt (u0 + μ) = 1 − q dt σ (μ, σ at the chosen input)
    closed = (1.0 - x0 - dt * float(mean) - q * dt * float(var.sqrt())) / dt
    assert abs(u0 - closed) < 5e-4 and u0 < 1.0
    # Monte Carlo on the GP's own model of the residual: the violation rate is p
    w = float(mean) + float(var.sqrt()) * torch.randn(200_000, generator=torch.Generator().manual_seed(5))
    rate = float((x0 + dt * (u0 + w) > 1.0).double().mean())
    assert abs(rate - p) < 0.003


def test_chance_level_is_checked():
    x, y = samples(10, 0.1)
    with pytest.raises(ValueError, match="p:"):
        ChanceTightening(ResidualGP(x, y, iterations=0), 0, p=0.7)
    with pytest.raises(ValueError, match="x/y"):
        ResidualGP(x, y[:5])
    with pytest.raises(ValueError, match="x:"):
        ResidualGP(x, y, iterations=0).mean_var(x[:, :1])


def no_drag(z, u):
    """The point mass's model without its drag ``−0.5 v`` (what the GP must learn)."""
    return torch.cat([z[:, 3:], u], 1)


def point_data(scene) -> dict:
    """Training trajectories of the point-mass double's true plant (exact readings, 40 steps per
    world), inputs held 10 steps (the finite-difference window), as ``collect_transitions`` lays
    them out."""
    g = torch.Generator().manual_seed(0)
    n = scene.num_worlds
    z = torch.randn(41, n, 6, generator=g) * 0.5
    u = (torch.rand(4, n, 3, generator=g) * 6 - 3).repeat_interleave(10, 0)
    for t in range(40):
        z[t + 1] = scene.step(z[t], u[t])
    return {"z_meas": z, "z_radius": torch.full_like(z, 1e-4), "u": u, "dt": scene.spec.dt}


def test_gp_mpc_learns_the_drag_from_the_run_data_and_keeps_the_point_mass_safe():
    """``gp-mpc`` through the registry and ``run_episode`` on the point-mass double, its model
    missing the drag ``−0.5 v``: the GP fitted to the data recovers it, and the filtered point stays
    within the sensing error of the obstacle where the nominal policy hits it."""
    import sys

    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from point_scene import PointScene

    from bundlewarp.experiments.episode import run_episode
    from bundlewarp.experiments.methods import get_method
    from bundlewarp.safety.registry import SafetyContext, make_layer

    torch.set_default_dtype(torch.float32)
    scene = PointScene(4, gamma_max=0.05)
    data = point_data(scene)
    z, u = data["z_meas"], data["u"]
    layer = make_layer("gp-mpc", scene, no_drag, SafetyContext(FilterSettings(4.0, 4.0), data=data))
    gp = layer.tightening.gp
    with pytest.raises(ValueError, match="data"):
        make_layer("gp-mpc", scene, no_drag, SafetyContext())
    mean, _ = gp.mean_var(torch.cat([z[5:30], u[5:30]], -1).reshape(-1, 9))
    truth = -0.5 * z[5:30, :, 3:].reshape(-1, 3)
    slope = float((mean * truth).sum() / (truth * truth).sum())
    assert 0.8 < slope < 1.2 and float((mean - truth).pow(2).mean() / truth.pow(2).mean()) < 0.1  # the drag

    small = dataclasses.replace(get_method("gp-mpc"), safety=lambda s, m, ctx: gp_mpc_layer(
        s, m, ctx.need_data("gp-mpc"), ctx.settings, samples=100))  # a smaller GP: a fast test

    def go(method):
        scene2 = PointScene(2, gamma_max=0.05)
        return run_episode(scene2, scene2.reset(0), method, no_drag, torch.full((6,), 1e-3), seed=1,
                           settings=FilterSettings(4.0, 4.0), steps=120, progress=False, data=data)

    free, rec = go(get_method("none")), go(small)
    assert free["h"].amin() < -0.05 and rec["h"].amin() > -0.005
    assert (rec["u"] == rec["u_nom"]).all(-1).float().mean() > 0.3


def autograd_mean(gp, x):
    """The posterior mean by autograd through the kernel (the reference for the closed-form one)."""
    return gp._mean(gp._weighted(gp._cross(x))).to(x.dtype)


def test_the_posterior_means_closed_form_gradient_is_autograds_and_leaves_gp_mpc_unchanged(monkeypatch):
    """The GP mean's closed-form backward: the batched Jacobians the MPC takes equal autograd's
    through the kernel (float64), and a seeded gp-mpc episode on the point mass (float32, as the
    sweep runs) applies the same inputs either way."""
    import sys

    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from point_scene import PointScene

    from bundlewarp.experiments.episode import run_episode
    from bundlewarp.experiments.methods import get_method
    from bundlewarp.mcbf import _row_grads

    x, y = samples(100, 0.05)
    gp = ResidualGP(x, torch.cat([y, y ** 2], 1), iterations=20)
    t = (torch.rand(30, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1).requires_grad_(True)
    fast, slow = (_row_grads(mean(t), (t,))[0] for mean in (gp.mean, lambda a: autograd_mean(gp, a)))
    assert torch.allclose(fast, slow, rtol=1e-12, atol=1e-14) and fast.abs().amax() > 0.1

    torch.set_default_dtype(torch.float32)
    data = point_data(PointScene(4, gamma_max=0.05))
    method = dataclasses.replace(get_method("gp-mpc"), safety=lambda s, m, ctx: gp_mpc_layer(
        s, m, ctx.need_data("gp-mpc"), ctx.settings, samples=100))

    def go():
        scene = PointScene(2, gamma_max=0.05)
        return run_episode(scene, scene.reset(0), method, no_drag, torch.full((6,), 1e-3), seed=1,
                           settings=FilterSettings(4.0, 4.0), steps=60, progress=False, data=data)

    new = go()
    monkeypatch.setattr(ResidualGP, "mean", autograd_mean)
    old = go()
    assert (old["u"] != old["u_nom"]).any()  # the filter acted
    assert torch.allclose(new["u"], old["u"], rtol=1e-6, atol=1e-6) and torch.equal(new["status"], old["status"])
