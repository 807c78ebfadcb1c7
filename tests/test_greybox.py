"""Grey-box identification: physical parameters fitted to noisy measured trajectories, per world,
against the true values the learner never reads."""

import math

import pytest
import torch

from bundlewarp.scenes import make
from bundlewarp.scenes.worm import crawl_rates
from bundlewarp.training.collect import collect_transitions
from bundlewarp.training.data import DynamicsDataset, finite_difference_dataset
from bundlewarp.training.greybox import (PhysicalPrior, greybox_prior, identify, quadrotor_prior, true_parameters,
                                         worm_prior)


def _per_world_fit(name, steps, window, **collect):
    """Collect ``steps`` steps in 8 worlds (seed 5) and fit one prior per world on the
    window-``window`` derivatives; returns the fitted, the true and the nominal values."""
    n, seed = 8, 5
    scene = make(name, n, "cpu", seed=seed)
    d = collect_transitions(scene, steps, seed=seed, progress=False, **collect)
    prior = greybox_prior(name, n)
    identify(prior, finite_difference_dataset(d["z_meas"], d["z_radius"], d["u"], float(d["dt"]), window=window))
    nominal = dict(zip(prior.names, prior.nominal.tolist()))
    return prior.values(), true_parameters(name, scene.reset(seed).params), nominal


def test_reactor_rate_constant_jacket_and_feed_recovered_per_world_from_noisy_readings():
    """8 reactors, one 3-h campaign each (30-s samples, thermometer σ 0.3 °C, analysers
    σ 0.02 mol/L, 5-s sensor lag): k0 and UA (±10 % spread) within 5 %, C_A0 within 4 %."""
    fitted, true, nominal = _per_world_fit("reactor", 360, 3, correlation_time=180.0)
    rel = {k: (fitted[k] / true[k] - 1).abs() for k in ("k0", "UA", "C_A0")}
    assert float(rel["k0"].max()) < 0.05 and float(rel["UA"].max()) < 0.05 and float(rel["C_A0"].max()) < 0.04
    # the nominal values are further off than the fit: the fit learned something
    assert all(float(rel[k].mean()) < 0.5 * float((nominal[k] / true[k] - 1).abs().mean()) for k in rel)


def test_quadrotor_thrust_gain_recovered_per_world_from_noisy_flights():
    """8 drones, 0.6 s of exploratory flight each (the runner's collection: weak nominal, OU
    excitation), gusts up to 0.2 N, localisation noise: the thrust gain (k_f/k_f0)(m0/m), spread
    about ±10 % over the worlds, within 3 % per world (measured: ≤ 2.0 %)."""
    fitted, true, _ = _per_world_fit("quadrotor", 300, 10, feedback=0.2)
    rel = (fitted["thrust_gain"] / true["thrust_gain"] - 1).abs()
    assert float(rel.max()) < 0.03 and float((true["thrust_gain"] - 1).abs().max()) > 0.05


def test_quadrotor_thrust_gain_and_drag_identified_on_data_from_the_prior():
    """Data from the prior itself (known per-world values) plus derivative noise: the per-world
    fit returns them (thrust gain within 1 %, drag per mass within 5 %)."""
    n, T = 4, 2000
    g = torch.Generator().manual_seed(0)
    truth = quadrotor_prior(n)
    with torch.no_grad():
        truth.log_scale.copy_(0.05 * torch.randn(truth.log_scale.shape, generator=g))
    z = torch.randn(T * n, 6, generator=g)
    u = 2.0 * torch.randn(T * n, 3, generator=g)
    sigma = torch.full((T * n, 6), 0.3 ** 2)
    with torch.no_grad():
        zdot = truth(z, u) + 0.3 * torch.randn(T * n, 6, generator=g)
    fit = quadrotor_prior(n)
    identify(fit, DynamicsDataset(z, u, zdot, sigma))
    want, got = truth.values(), fit.values()
    assert torch.allclose(got["thrust_gain"], want["thrust_gain"], rtol=0.01)
    assert torch.allclose(got["drag_per_mass"], want["drag_per_mass"], rtol=0.05)
    assert float((got["thrust_gain"] - want["thrust_gain"]).abs().max()) < 0.5 * float(
        (want["thrust_gain"] - 1.0).abs().max())


def test_prior_rejects_bad_input():
    with pytest.raises(ValueError, match="nominal"):
        PhysicalPrior(lambda z, u, p: z, {"a": 0.0})
    with pytest.raises(ValueError, match="worlds"):
        quadrotor_prior(4)(torch.zeros(6, 6), torch.zeros(6, 3))
    with pytest.raises(ValueError, match="scene"):
        greybox_prior("franka")


def test_learning_recipe_is_checked_and_keeps_models_apart():
    from bundlewarp.experiments.runner import RunConfig
    with pytest.raises(ValueError, match="learning"):
        RunConfig(scene="quadrotor", learning="adjoint").validate()
    with pytest.raises(ValueError, match="greybox"):
        RunConfig(scene="franka", learning="greybox").validate()
    ids = {RunConfig(scene="quadrotor", learning=m).model_id() for m in ("fd", "rollout", "jacobian", "greybox")}
    assert len(ids) == 4


def test_worm_crawl_constants_recovered_from_noisy_cycle_means():
    """Data from the crawl model itself with known constants (speed 0.085 m/s, yaw 0.3 rad/s,
    relaxation 0.3 / 0.5 s), read with the worm's sensor radii (pose 3 mm, rate 1 cm/s) every
    0.04 s, controls held 0.16 s (a gait cycle), 128 worlds: crawl speed, yaw gain and the yaw rate's
    relaxation within 3 %; the velocity's relaxation within 10 % (noise-free: 1.5 %, the fine Euler
    steps; the rate readings' noise on the state, not in Σ, biases it up by ~8 %)."""
    truth = {"speed": 0.085, "yaw": 0.3, "tau_v": 0.3, "tau_w": 0.5}
    g = torch.Generator().manual_seed(0)
    n, T, dt, sub, hold = 128, 250, 0.04, 4, 4
    z = torch.zeros(n, 6)
    z[:, 2] = 2 * math.pi * torch.rand(n, generator=g)
    zs, us = [z], []
    for t in range(T):
        if t % hold == 0:
            u = torch.stack([torch.rand(n, generator=g), 2 * torch.rand(n, generator=g) - 1], 1)
        for _ in range(sub):  # fine Euler steps: the 'plant'
            z = z + dt / sub * crawl_rates(z, u, *truth.values())
        zs.append(z)
        us.append(u)
    zs, us = torch.stack(zs), torch.stack(us)
    radius = torch.tensor([3e-3, 3e-3, 3e-3, 1e-2, 1e-2, 1e-2]).expand_as(zs)
    noisy = zs + radius * (2 * torch.rand(zs.shape, generator=g) - 1)
    prior = worm_prior()
    identify(prior, finite_difference_dataset(noisy, radius.contiguous(), us, dt, window=1))
    got = prior.values()
    for k, v in truth.items():
        assert abs(float(got[k][0]) / v - 1.0) < (0.10 if k == "tau_v" else 0.03), (k, float(got[k][0]))
