"""The SAC trainer inside the closed loop (bundlewarp.training.policy) on the pure-torch point
scene: the reward formula, what the replay stores, files, checkpoints and an exact resume, and the
trained policy as a nominal controller."""

from __future__ import annotations

import csv
import os
import sys

import pytest
import torch

from bundlewarp.loop import ClosedLoop
from bundlewarp.policies import policy_observation
from bundlewarp.policies.sac import SAC, SACConfig, SACPolicy, load_policy
from bundlewarp.safety import PassThrough, SafetyInfo, SafetyLayer
from bundlewarp.training.policy import (CURVE_COLUMNS, PolicyTrainConfig, RewardWeights, decision_reward,
                                        default_action_repeat, train_policy)
from point_scene import PointScene

PROCESS_VAR = torch.full((6,), 1e-3)


def small_config(**kw) -> PolicyTrainConfig:
    """8 worlds, 40-step episodes, a decision every 2 steps: 20 decisions (160 transitions) per episode."""
    base = dict(updates=50, num_worlds=8, horizon=40, action_repeat=2, updates_per_step=1, checkpoint_every=20,
                seed=0, sac=SACConfig(learning_starts=100, batch_size=64))
    base.update(kw)
    return PolicyTrainConfig(**base)


class ZeroLayer(SafetyLayer):
    """A stand-in filter that always replaces the proposal by u = 0 (maximal intervention)."""

    def act(self, obs, u_nom):
        n = u_nom.shape[0]
        return torch.zeros_like(u_nom), SafetyInfo(torch.zeros(n, dtype=torch.int8), torch.zeros(n), torch.zeros(n, 1))


def test_decision_reward_is_the_stated_formula():
    w = RewardWeights(progress=10.0, goal=5.0, violation=20.0, intervention=3.0)
    u_nom = torch.tensor([[1.0, -2.0], [0.0, 0.0]])
    u = torch.tensor([[0.0, -2.0], [0.0, 0.0]])
    lo, hi = torch.tensor([-2.0, -4.0]), torch.tensor([2.0, 4.0])
    r = decision_reward(torch.tensor([1.0, 0.5]), torch.tensor([0.9, 0.55]), torch.tensor([False, True]),
                        torch.tensor([True, False]), u, u_nom, lo, hi, dt=0.01, weights=w)
    expected0 = 10.0 * 0.1 + 0.01 * (-20.0 - 3.0 * (1.0 / 4.0) ** 2)
    expected1 = 10.0 * (-0.05) + 0.01 * 5.0
    torch.testing.assert_close(r, torch.tensor([expected0, expected1]))


def test_default_action_repeat_is_about_20_ms():
    assert default_action_repeat(2e-3) == 10 and default_action_repeat(0.01) == 2 and default_action_repeat(0.1) == 1


def test_replay_stores_the_policy_action_and_the_reward_charges_the_intervention(tmp_path):
    scene = PointScene(8)
    # 10 decisions x 8 worlds per episode; the agent appears after the last one: one random episode
    cfg = small_config(updates=1, horizon=20, sac=SACConfig(learning_starts=80, batch_size=16))
    free = train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "free"), cfg,
                        safety=PassThrough(scene), progress=False)
    zero = train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "zero"), cfg,
                        safety=ZeroLayer(scene), progress=False)
    assert free["intervention_rate"] == 0.0 and zero["intervention_rate"] == 1.0
    # u = 0 never moves the point: no progress, and every step pays λ dt Σ (u_nom/range)²
    # with u_nom uniform in the box: E Σ_j (u_nom,j/range_j)² = 3 · 1/12
    per_step = RewardWeights().intervention * scene.spec.dt * 3.0 / 12.0
    assert zero["return"] == pytest.approx(-20 * per_step, rel=0.25)
    assert zero["final_distance"] == pytest.approx(scene.goal.norm(dim=1).mean().item(), abs=1e-6)


def test_replay_holds_u_nom_not_the_filtered_u(tmp_path):
    scene = PointScene(8)
    cfg = small_config(updates=5, sac=SACConfig(learning_starts=100, batch_size=32), checkpoint_every=5)
    train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path), cfg, safety=ZeroLayer(scene), progress=False)
    ckpt = sorted(os.listdir(tmp_path / "checkpoints"))[-1]
    state = torch.load(tmp_path / "checkpoints" / ckpt, weights_only=False)
    actions = state["replay"]["data"]["action"]
    assert actions.abs().amax() > 0.5  # the executed u was always 0
    obs = state["replay"]["data"]["obs"]
    assert obs.shape[1] == 6 + 3 + 3 + 1  # policy_observation: ẑ, goal, fused obstacle, its radius


def test_trainer_writes_its_files_and_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    scene = PointScene(8)
    # 10 decisions x 8 worlds per episode; updates from the 7th decision on: 4, 14, 24, 30 at the ends
    cfg = dict(horizon=20, checkpoint_every=10, sac=SACConfig(learning_starts=50, batch_size=32))
    straight = train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "a"), small_config(updates=30, **cfg),
                            model_error=torch.zeros(6), progress=False)  # default layer: mcbf on the model
    first = train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "b"), small_config(updates=14, **cfg),
                         model_error=torch.zeros(6), progress=False)
    assert first["updates"] == 14
    resumed = train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "b"), small_config(updates=30, **cfg),
                           model_error=torch.zeros(6), progress=False)
    for folder in ("a", "b"):
        names = set(os.listdir(tmp_path / folder))
        assert {"learning_curve.csv", "learning_curve.png", "policy.pt", "train_config.json", "checkpoints"} <= names
        assert len(os.listdir(tmp_path / folder / "checkpoints")) <= 2
    with open(tmp_path / "a" / "learning_curve.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CURVE_COLUMNS
    assert [int(r["updates"]) for r in rows] == [4, 14, 24, 30]
    assert all(0.0 <= float(r["intervention_rate"]) <= 1.0 and 0.0 <= float(r["CSR"]) <= 1.0 for r in rows)
    skip = {"seconds"}
    assert {k: v for k, v in straight.items() if k not in skip} == {k: v for k, v in resumed.items() if k not in skip}
    a = torch.load(tmp_path / "a" / "policy.pt", weights_only=False)["agent"]
    b = torch.load(tmp_path / "b" / "policy.pt", weights_only=False)["agent"]
    for k in a["actor"]:
        assert torch.equal(a["actor"][k], b["actor"][k]), k


def test_a_damaged_checkpoint_falls_back_to_the_older_one_with_the_same_result(tmp_path, capsys, monkeypatch):
    scene = PointScene(8)
    cfg = dict(horizon=20, checkpoint_every=10, sac=SACConfig(learning_starts=50, batch_size=32))
    straight = train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "a"), small_config(updates=30, **cfg),
                            model_error=torch.zeros(6), progress=False)
    train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "b"), small_config(updates=24, **cfg),
                 model_error=torch.zeros(6), progress=False)
    newest = sorted((tmp_path / "b" / "checkpoints").iterdir())[-1]
    assert newest.name == "step-000000024.pt"
    newest.write_bytes(newest.read_bytes()[:100])          # truncated, as by a full disk
    monkeypatch.setattr(type(sys.stderr), "isatty", lambda self: True, raising=False)
    resumed = train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path / "b"), small_config(updates=30, **cfg),
                           model_error=torch.zeros(6))
    err = capsys.readouterr().err
    assert f"{newest} is unreadable" in err and os.path.exists(f"{newest}.corrupt")
    assert "train-policy" in err and "30/30" in err        # the bar, drawn on a terminal
    skip = {"seconds"}
    assert {k: v for k, v in straight.items() if k not in skip} == {k: v for k, v in resumed.items() if k not in skip}
    # the TensorBoard log holds every episode's row at its update count
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "a" / "tensorboard")).Reload()
    assert [e.step for e in events.Scalars("policy/return")] == [4, 14, 24, 30]
    assert events.Scalars("policy/return")[-1].value == pytest.approx(straight["return"], rel=1e-6)
    assert events.Scalars("policy/cost")[-1].value == pytest.approx(straight["violation_rate"], rel=1e-6, abs=1e-9)
    assert not os.path.exists(tmp_path / "c")
    train_policy(PointScene(4), scene.true_model, PROCESS_VAR, str(tmp_path / "c"),
                 small_config(num_worlds=4, updates=1, sac=SACConfig(learning_starts=40, batch_size=16)),
                 safety=PassThrough(PointScene(4)), progress=False, tensorboard=False)
    assert "tensorboard" not in os.listdir(tmp_path / "c")


def test_loaded_policy_acts_on_observations_and_holds_its_action(tmp_path):
    scene = PointScene(4)
    cfg = small_config(num_worlds=4, updates=5, checkpoint_every=5, action_repeat=3,
                       sac=SACConfig(learning_starts=40, batch_size=16))
    train_policy(scene, scene.true_model, PROCESS_VAR, str(tmp_path), cfg, safety=PassThrough(scene), progress=False)
    policy = load_policy(str(tmp_path / "policy.pt"), scene)
    assert isinstance(policy, SACPolicy) and policy.action_repeat == 3
    episode = scene.reset(5)
    loop = ClosedLoop(scene, scene.true_model, PROCESS_VAR, seed=1, steps=10)
    obs = loop.reset(episode)
    policy.reset(episode.goal)
    first = policy.act(obs)
    torch.testing.assert_close(first, policy.agent.act(policy_observation(obs), deterministic=True))
    held = [policy.act(loop.step(first)) for _ in range(2)]
    assert all(torch.equal(h, first) for h in held)  # t = 1, 2: held
    again = policy.act(loop.step(first))  # t = 3: a new decision
    torch.testing.assert_close(again, policy.agent.act(policy_observation(loop.observation()), deterministic=True))
    with pytest.raises(ValueError, match="trained on"):
        other = PointScene(4)
        other.spec = type(other.spec)(**{**other.spec.__dict__, "name": "elsewhere"})
        load_policy(str(tmp_path / "policy.pt"), other)


def test_trainer_rejects_a_world_count_that_differs_from_the_scene(tmp_path):
    with pytest.raises(ValueError, match="num_worlds"):
        train_policy(PointScene(4), None, PROCESS_VAR, str(tmp_path), small_config(num_worlds=8), progress=False)
