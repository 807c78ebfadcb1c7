"""SAC and its replay buffer: learning on a task with a known answer, the update formulas, the
ring buffer, seeding and checkpoints."""

from __future__ import annotations

import math

import pytest
import torch

from bundlewarp.policies.replay import Batch, ReplayBuffer
from bundlewarp.policies.sac import SAC, SACConfig, polyak_update


# --- a batched point mass: 2-D double integrator reaching a goal ----------------------------------
class PointMass:
    """N worlds of ``p̈ = u``, ``u ∈ [−1, 1]²`` m/s², dt 0.1 s, 40 steps; start and goal uniform in
    [−1, 1]² m, start at rest. Observation ``[p − goal, v]``; reward ``−‖p' − goal‖`` per step.

    Known answers on the evaluation seed (256 worlds): doing nothing returns −43.1, the clipped PD
    law ``u = −2 (p − goal) − 2 v`` returns −12.3, ``−4 (p − goal) − 3 v`` returns −10.9."""

    dt, horizon = 0.1, 40

    def __init__(self, n: int, seed: int):
        self.n, self.generator = n, torch.Generator().manual_seed(seed)

    def reset(self) -> torch.Tensor:
        self.p = torch.rand(self.n, 2, generator=self.generator) * 2 - 1
        self.v = torch.zeros(self.n, 2)
        self.goal = torch.rand(self.n, 2, generator=self.generator) * 2 - 1
        self.t = 0
        return self.obs()

    def obs(self) -> torch.Tensor:
        return torch.cat([self.p - self.goal, self.v], dim=1)

    def step(self, u: torch.Tensor):
        self.v = self.v + self.dt * u
        self.p = self.p + self.dt * self.v
        self.t += 1
        return self.obs(), -(self.p - self.goal).norm(dim=1), self.t >= self.horizon


def evaluate(policy, seed: int = 123, n: int = 256) -> float:
    env = PointMass(n, seed)
    obs, total, truncated = env.reset(), torch.zeros(n), False
    while not truncated:
        obs, reward, truncated = env.step(policy(obs))
        total += reward
    return total.mean().item()


def train_point_mass(updates: int, seed: int = 0, worlds: int = 64, learning_starts: int = 1280) -> SAC:
    """One env step of all worlds (one replay add) then one update, after a random warm-up."""
    agent = SAC(4, [-1.0, -1.0], [1.0, 1.0], SACConfig(learning_starts=learning_starts), seed=seed)
    buffer, env = ReplayBuffer(100_000), PointMass(worlds, seed)
    sampler = torch.Generator().manual_seed(seed)
    obs = env.reset()
    while agent.updates < updates:
        action = agent.random_action(worlds) if buffer.added < learning_starts else agent.act(obs)
        next_obs, reward, truncated = env.step(action)
        buffer.add(obs, action, reward, next_obs, torch.zeros(worlds))  # time limit: not terminal
        obs = env.reset() if truncated else next_obs
        if buffer.added >= learning_starts:
            agent.update(buffer.sample(agent.config.batch_size, sampler))
    return agent


def test_point_mass_return_crosses_minus_20_within_3000_updates():
    # measured: −16.3 ± 0.1 after 3000 updates for seeds 0, 1, 2 (≈ 25 s on one CPU thread)
    zero = evaluate(lambda o: torch.zeros(o.shape[0], 2))
    pd = evaluate(lambda o: (-2.0 * o[:, :2] - 2.0 * o[:, 2:]).clamp(-1.0, 1.0))
    assert zero == pytest.approx(-43.05, abs=0.05) and pd == pytest.approx(-12.33, abs=0.05)
    agent = train_point_mass(3000, seed=0)
    learned = evaluate(lambda o: agent.act(o, deterministic=True))
    assert learned > -20.0, f"mean return {learned:.2f} after 3000 updates (doing nothing: {zero:.2f}, PD: {pd:.2f})"


# --- the update formulas -----------------------------------------------------------------------------
def _random_batch(n: int = 256, obs_dim: int = 4, m: int = 2, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(n, obs_dim, generator=g),
        torch.rand(n, m, generator=g) * 2 - 1,
        torch.randn(n, generator=g),
        torch.randn(n, obs_dim, generator=g),
        (torch.rand(n, generator=g) < 0.1).float(),
    )


def test_target_networks_follow_polyak_formula_after_each_update():
    agent = SAC(4, [-1.0, -1.0], [1.0, 1.0], seed=3)
    tau = agent.config.tau
    assert tau == 0.005 and agent.config.gamma == 0.99
    for step in range(3):
        before = [p.clone() for p in agent.critic_target.parameters()]
        agent.update(_random_batch(seed=step))
        for old, online, new in zip(before, agent.critic.parameters(), agent.critic_target.parameters()):
            torch.testing.assert_close(new, tau * online.detach() + (1.0 - tau) * old, rtol=0, atol=1e-6)
    # the critic moved, so the targets are no longer equal to it, but trail it
    assert any(not torch.equal(a, b) for a, b in zip(agent.critic.parameters(), agent.critic_target.parameters()))


def test_polyak_update_with_tau_one_copies():
    a, b = SAC(3, [0.0], [1.0], seed=0), SAC(3, [0.0], [1.0], seed=1)
    polyak_update(a.critic_target, b.critic, 1.0)
    for p, q in zip(a.critic_target.parameters(), b.critic.parameters()):
        assert torch.equal(p, q)


def test_temperature_loss_gradient_is_minus_alpha_times_mean_of_log_prob_plus_target_entropy():
    agent = SAC(5, [-2.0, 0.0, -1.0], [2.0, 1.0, 3.0], SACConfig(initial_alpha=0.3), seed=0)
    assert agent.target_entropy == -3.0  # −dim(u)
    log_prob = torch.randn(128, generator=torch.Generator().manual_seed(1)) * 2.0
    loss = agent.temperature_loss(log_prob)
    loss.backward()
    expected = -0.3 * (log_prob + agent.target_entropy).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert agent.log_alpha.grad.item() == pytest.approx(expected.item(), rel=1e-5)  # ∂L/∂log α = L here


def test_temperature_rises_when_entropy_is_below_target_and_falls_above():
    for shift, direction in ((+5.0, +1), (-5.0, -1)):  # log π high = entropy low → α must grow
        agent = SAC(4, [-1.0, -1.0], [1.0, 1.0], seed=0)
        agent.alpha_optimizer.zero_grad()
        agent.temperature_loss(torch.full((64,), -agent.target_entropy + shift)).backward()
        agent.alpha_optimizer.step()
        assert (agent.alpha - 1.0) * direction > 0


def test_actor_log_prob_is_the_squashed_and_rescaled_gaussian_density():
    agent = SAC(3, [-2.0, 10.0], [4.0, 30.0], seed=0)
    obs = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        u, log_prob = agent.actor.sample(obs, torch.Generator().manual_seed(1))
        mean, log_std = agent.actor(obs)
        dist = torch.distributions.TransformedDistribution(
            torch.distributions.Independent(torch.distributions.Normal(mean, log_std.exp()), 1),
            [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(agent.actor.centre, agent.actor.half_range)],
        )
        # invert away from the tanh saturation, where float32 atanh is inaccurate
        inside = ((u - agent.actor.centre) / agent.actor.half_range).abs().amax(-1) < 0.99
        torch.testing.assert_close(log_prob[inside], dist.log_prob(u)[inside], rtol=1e-4, atol=1e-3)
    assert bool((u >= agent.u_min).all() and (u <= agent.u_max).all())
    assert agent.act(obs, deterministic=True).shape == (500, 2)


# --- replay --------------------------------------------------------------------------------------------
def _transitions(start: int, n: int):
    v = torch.arange(start, start + n, dtype=torch.float32)
    return v[:, None].repeat(1, 3), v[:, None].repeat(1, 2), v, v[:, None].repeat(1, 3) + 0.5, torch.zeros(n)


def test_replay_wrap_around_keeps_the_newest_transitions():
    buffer = ReplayBuffer(capacity=10)
    for k in range(5):  # 5 adds of 3 worlds: 15 transitions into 10 rows
        buffer.add(*_transitions(3 * k, 3))
    assert len(buffer) == 10 and buffer.added == 15
    stored = sorted(buffer.state_dict()["data"]["reward"].tolist())
    assert stored == [float(v) for v in range(5, 15)]
    batch = buffer.sample(1000, torch.Generator().manual_seed(0))
    assert set(batch.reward.tolist()) == set(float(v) for v in range(5, 15))
    torch.testing.assert_close(batch.obs[:, 0], batch.reward)  # rows stay together
    torch.testing.assert_close(batch.next_obs[:, 0], batch.reward + 0.5)


def test_replay_single_add_larger_than_capacity_keeps_its_last_rows():
    buffer = ReplayBuffer(capacity=4)
    buffer.add(*_transitions(0, 3))
    buffer.add(*_transitions(3, 9))
    assert sorted(buffer.state_dict()["data"]["reward"].tolist()) == [8.0, 9.0, 10.0, 11.0]
    buffer.add(*_transitions(12, 1))  # the oldest (8) goes next
    assert sorted(buffer.state_dict()["data"]["reward"].tolist()) == [9.0, 10.0, 11.0, 12.0]


def test_replay_allocates_lazily_and_checks_shapes():
    buffer = ReplayBuffer()
    assert buffer.capacity == 1_000_000 and buffer._data is None
    with pytest.raises(RuntimeError, match="empty"):
        buffer.sample(4)
    buffer.add(*_transitions(0, 2))
    with pytest.raises(ValueError, match="widths"):
        buffer.add(torch.zeros(2, 4), torch.zeros(2, 2), torch.zeros(2), torch.zeros(2, 4), torch.zeros(2))
    with pytest.raises(ValueError, match="rows"):
        buffer.add(torch.zeros(2, 3), torch.zeros(1, 2), torch.zeros(2), torch.zeros(2, 3), torch.zeros(2))


def test_replay_state_dict_round_trip():
    buffer = ReplayBuffer(capacity=7)
    for k in range(4):
        buffer.add(*_transitions(2 * k, 2))
    copy = ReplayBuffer(capacity=7)
    copy.load_state_dict(buffer.state_dict())
    a, b = buffer.sample(50, torch.Generator().manual_seed(2)), copy.sample(50, torch.Generator().manual_seed(2))
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    buffer.add(*_transitions(100, 3))
    copy.add(*_transitions(100, 3))
    assert torch.equal(buffer._data["reward"], copy._data["reward"])


# --- seeding and checkpoints ------------------------------------------------------------------------------
def _train_briefly(seed: int, updates: int = 20, agent: SAC | None = None, start: int = 0) -> SAC:
    agent = agent or SAC(4, [-1.0, -1.0], [1.0, 1.0], seed=seed)
    for k in range(start, updates):
        agent.update(_random_batch(seed=k))
    return agent


def test_same_seed_gives_identical_policy_after_updates_whatever_the_global_stream():
    torch.manual_seed(1)
    a = _train_briefly(7)
    torch.manual_seed(2)
    torch.rand(10)
    b = _train_briefly(7)
    c = _train_briefly(8)
    for p, q in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(p, q)
    assert any(not torch.equal(p, q) for p, q in zip(a.actor.parameters(), c.actor.parameters()))
    obs = torch.randn(16, 4)
    assert torch.equal(a.act(obs), b.act(obs))


def test_checkpoint_resume_continues_bit_for_bit():
    straight = _train_briefly(5, updates=20)
    first = _train_briefly(5, updates=10)
    resumed = SAC.from_state_dict(first.state_dict())
    _train_briefly(5, updates=20, agent=resumed, start=10)
    assert resumed.updates == straight.updates == 20
    for p, q in zip(straight.actor.parameters(), resumed.actor.parameters()):
        assert torch.equal(p, q)
    for p, q in zip(straight.critic_target.parameters(), resumed.critic_target.parameters()):
        assert torch.equal(p, q)
    assert straight.alpha == resumed.alpha


def test_observation_normalisation_is_applied_and_saved():
    shift, scale = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([10.0, 10.0, 0.5, 0.5])
    agent = SAC(4, [-1.0, -1.0], [1.0, 1.0], obs_shift=shift, obs_scale=scale, seed=0)
    plain = SAC(4, [-1.0, -1.0], [1.0, 1.0], seed=0)
    obs = torch.randn(8, 4)
    torch.testing.assert_close(agent.act(obs, deterministic=True), plain.act((obs - shift) / scale, deterministic=True))
    again = SAC.from_state_dict(agent.state_dict())
    torch.testing.assert_close(again.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    with pytest.raises(ValueError, match="obs_scale"):
        SAC(4, [-1.0, -1.0], [1.0, 1.0], obs_scale=torch.zeros(4))
