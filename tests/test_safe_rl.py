"""safe-rl (RL-CBF, Cheng et al. 2019): the GP-bounded CBF compensator against its closed form on a
single integrator, in the closed loop on the point-mass double (safe where the nominal is not), and
SAC trained with it by the project's trainer, its checkpoint run as the ``safe-rl`` method."""

import dataclasses

import pytest
import torch

from bundlewarp.experiments.episode import run_episode
from bundlewarp.experiments.methods import get_method
from bundlewarp.policies.sac import SACConfig, load_policy
from bundlewarp.safety import FilterSettings
from bundlewarp.safety.cbf import CBFLayer
from bundlewarp.safety.gpmpc import ResidualGP
from bundlewarp.safety.registry import SafetyContext, make_layer
from bundlewarp.safety.rlcbf import GPCBFLayer, safe_rl_layer
from bundlewarp.training.policy import PolicyTrainConfig, train_policy
from point_scene import PointScene
from test_gpmpc import integrator_scene, no_drag, obs_at, point_data


def test_compensator_is_the_closed_form_with_the_gp_mean_and_bound():
    torch.set_default_dtype(torch.float64)
    try:
        g = torch.Generator().manual_seed(2)
        x = torch.rand(200, 2, generator=g) * 2 - 1
        gp = ResidualGP(x, 0.1 + 0.3 * torch.randn(200, 1, generator=g), iterations=10, lengthscale=10.0)
        layer = GPCBFLayer(integrator_scene(), lambda z, u: u, gp, 0, FilterSettings(alpha1=2.0), confidence=0.95)
        assert abs(layer.k_delta - 1.959964) < 1e-5
        z = torch.tensor([[0.8], [0.0]])
        u_nom = torch.tensor([[1.0], [0.2]])
        u, info = layer.act(obs_at(z), u_nom)
        mean, var = gp.mean_var(torch.cat([z, u_nom], 1))
        h = 1e-5
        slope = (gp.mean(torch.cat([z, u_nom + h], 1)) - gp.mean(torch.cat([z, u_nom - h], 1))) / (2 * h)
        # −(u + μ(u)) + α1 (1 − z) − k_δ σ ≥ 0 (the wall's CBF condition on ż = u + μ ± k_δ σ), μ
        # linearised at the policy's action (as the rows are): the largest u holds it with equality
        limit = (2.0 * (1.0 - z) - mean - layer.k_delta * var.sqrt() + slope * u_nom) / (1.0 + slope)
        assert float(limit[0]) < 1.0 and abs(float(u[0]) - float(limit[0])) < 1e-6
        assert float(u[1]) == 0.2 and float(limit[1]) > 0.2           # met: the policy's action is kept
        assert torch.allclose(info.margin[:, 0], (layer.k_delta * var.sqrt())[:, 0])
        with pytest.raises(ValueError, match="confidence"):
            GPCBFLayer(integrator_scene(), lambda z, u: u, gp, 0, confidence=1.5)
    finally:
        torch.set_default_dtype(torch.float32)


def test_compensator_reads_the_fused_environment_estimate_and_blind_cbf_this_steps_reading():
    g = torch.Generator().manual_seed(3)
    x = torch.rand(50, 2, generator=g) * 2 - 1
    gp = ResidualGP(x, 0.1 * torch.randn(50, 1, generator=g), iterations=5)
    scene = integrator_scene()
    scene.barrier = lambda z, env: env - z                                   # the wall at env
    z = torch.tensor([[0.5]])
    fused = dataclasses.replace(obs_at(z), env=torch.tensor([[1.0]]), env_now=torch.tensor([[0.7]]))
    for layer, read in ((GPCBFLayer(scene, lambda z, u: u, gp, 0), "env"),
                        (CBFLayer(scene, lambda z, u: u, measurement_aware=False), "env_now")):
        other = "env_now" if read == "env" else "env"
        rows = layer.rows(fused, torch.zeros(1, 1))
        same = layer.rows(dataclasses.replace(fused, **{other: getattr(fused, read)}), torch.zeros(1, 1))
        moved = layer.rows(dataclasses.replace(fused, **{read: getattr(fused, other)}), torch.zeros(1, 1))
        assert torch.equal(rows.l, same.l) and not torch.allclose(rows.l, moved.l)


def test_safe_rl_trains_sac_with_the_compensator_and_runs_its_checkpoint(tmp_path):
    scene = PointScene(8, gamma_max=0.05)
    data = point_data(scene)
    layer = safe_rl_layer(scene, no_drag, data, FilterSettings(4.0, 4.0), samples=100)
    with pytest.raises(ValueError, match="data"):
        make_layer("safe-rl", scene, no_drag, SafetyContext())
    # the compensator in the loop behind the straight nominal: safe where the nominal alone is not
    straight = dataclasses.replace(get_method("safe-rl"), policy=None, safety=lambda s, m, ctx: layer)
    free = run_episode(scene, scene.reset(0), get_method("none"), no_drag, torch.full((6,), 1e-3), seed=1,
                       settings=FilterSettings(4.0, 4.0), steps=120, progress=False)
    rec = run_episode(scene, scene.reset(0), straight, no_drag, torch.full((6,), 1e-3), seed=1,
                      settings=FilterSettings(4.0, 4.0), steps=120, progress=False)
    assert free["h"].amin() < -0.05 and rec["h"].amin() > -0.005
    assert (rec["u"] != rec["u_nom"]).any(-1).float().mean() > 0.05
    # SAC trained with the compensator in the loop (the project's trainer), then run as safe-rl
    cfg = PolicyTrainConfig(updates=20, num_worlds=8, horizon=40, action_repeat=2, checkpoint_every=20, seed=0,
                            sac=SACConfig(learning_starts=100, batch_size=32))
    row = train_policy(scene, no_drag, torch.full((6,), 1e-3), str(tmp_path), cfg, safety=layer, progress=False,
                       tensorboard=False)
    assert row["updates"] == 20 and row["CSR"] == 1.0
    policy = load_policy(str(tmp_path / "policy.pt"), scene)
    out = run_episode(scene, scene.reset(0), dataclasses.replace(get_method("safe-rl"), safety=lambda s, m, ctx: layer),
                      no_drag, torch.full((6,), 1e-3), seed=1, settings=FilterSettings(4.0, 4.0), steps=40,
                      progress=False, policy=policy)
    assert out["h"].amin() > -0.005 and get_method("safe-rl").policy == "sac"


def test_a_run_of_safe_rl_without_a_checkpoint_stops_before_any_work():
    from bundlewarp.experiments.runner import RunConfig

    with pytest.raises(ValueError, match=r"policy_checkpoint: the 'sac' nominal \(safe-rl\)"):
        RunConfig(scene="reactor", methods=("none", "safe-rl"), trials=2, scale="quick").validate()
