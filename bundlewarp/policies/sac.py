"""Soft Actor-Critic (Haarnoja et al. 2018) with the paper's settings, batched over worlds.

Reads top to bottom: the settings, the networks (a squashed-Gaussian actor and twin Q critics),
then :class:`SAC`, which owns the targets, the temperature and one gradient :meth:`SAC.update`.
The one twist against a single-environment SAC is the data: N worlds step in one launch and
all their transitions enter one :class:`~bundlewarp.policies.replay.ReplayBuffer` per step.

The paper's appendix (Reinforcement Learning Framework, Neural Network Details):

* twin critics ``Q1, Q2`` with target copies updated by Polyak averaging after every update,
  ``θ' ← τ θ + (1 − τ) θ'``, ``τ = 0.005``; discount ``γ = 0.99``;
* automatic entropy tuning with target entropy ``H̄ = −dim(u)``;
* Adam, learning rate 3e-4 for actor, critics and temperature; replay of 1e6 transitions;
* MLPs with hidden layers 128-64-32, ReLU, LayerNorm after each hidden layer.

The losses, for a batch ``(s, a, r, s', d)`` and ``ã ~ π(·|s)``, ``ã' ~ π(·|s')`` (reparameterised):

    y       = r + γ (1 − d) [min_j Q'_j(s', ã') − α log π(ã'|s')]
    L_Q     = Σ_j mean (Q_j(s, a) − y)²
    L_π     = mean [α log π(ã|s) − min_j Q_j(s, ã)]
    L_α     = mean [−α (log π(ã|s) + H̄)],  α = exp(log α), the gradient taken in log α:
              ∂L_α/∂log α = −α · mean(log π(ã|s) + H̄)

Actions are in control units: the actor's Gaussian sample ``ξ`` is squashed and rescaled onto the
control box, ``u = c + s tanh(ξ)`` with ``c = (u_max + u_min)/2``, ``s = (u_max − u_min)/2``, and
its log-density carries the change of variables, ``log π(u) = log N(ξ) − Σ log(s (1 − tanh² ξ))``.
The critics see actions mapped back to ``[−1, 1]`` so that rotor speeds (hundreds of rad/s) and
valve openings look alike to them. Observations may be normalised by fixed ``obs_shift`` /
``obs_scale`` supplied by the caller (kept with the networks, saved in checkpoints).

Which action the replay stores, and the safety filter: the policy outputs the nominal control
``u_nom`` and the safety layer executes the filtered ``u``. The replay stores ``u_nom``, the
policy's own action. The policy then acts in a well-defined environment, "safety layer + plant",
whose transition is a function of ``u_nom``; the critic learns ``Q(s, u_nom)`` for that
environment and the actor's reparameterised gradient ``∂Q/∂u_nom`` is taken at the actions the
actor actually produces. Storing the filtered ``u`` instead would train the critic on actions the
actor never proposes (the filter's projection onto the safe set is not invertible, so many ``u_nom``
map to one ``u``) and give the actor a gradient through actions it did not choose. Because the
filter hides the consequences of unsafe proposals, the trainer's reward adds an intervention
penalty ``−λ ‖u − u_nom‖² / range²`` (see :mod:`bundlewarp.training.policy`), so the policy
learns to propose controls the filter accepts, and stays useful (and the filter idle) where it
would be safe anyway.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from .replay import Batch

__all__ = ["SACConfig", "Actor", "TwinQ", "SAC", "SACPolicy", "load_policy", "mlp", "polyak_update"]


# --- settings ---------------------------------------------------------------------------------
@dataclass
class SACConfig:
    """SAC hyper-parameters; the defaults are the paper's (``batch_size`` from its training
    process, ``log_std`` bounds, initial temperature and ``learning_starts`` are common practice)."""

    hidden: tuple[int, ...] = (128, 64, 32)
    layer_norm: bool = True
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    batch_size: int = 256
    buffer_capacity: int = 1_000_000
    autotune: bool = True  # automatic entropy tuning
    initial_alpha: float = 1.0  # α at the start (kept fixed when autotune is False)
    target_entropy: float | None = None  # None: −dim(u)
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    learning_starts: int = 5_000  # transitions collected with uniform random actions before updates

    def __post_init__(self):
        self.hidden = tuple(int(h) for h in self.hidden)
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau: expected 0 < tau <= 1, got {self.tau}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma: expected 0 <= gamma < 1, got {self.gamma}")
        if self.initial_alpha <= 0.0:
            raise ValueError(f"initial_alpha: expected > 0, got {self.initial_alpha}")


# --- networks -----------------------------------------------------------------------------------
def mlp(inputs: int, outputs: int, hidden: tuple[int, ...], layer_norm: bool = True) -> nn.Sequential:
    """Linear → (LayerNorm) → ReLU per hidden layer, then a linear output."""
    layers, width = [], inputs
    for h in hidden:
        layers += [nn.Linear(width, h)] + ([nn.LayerNorm(h)] if layer_norm else []) + [nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, outputs))
    return nn.Sequential(*layers)


class _Normaliser(nn.Module):
    """``(obs − shift) / scale`` with fixed buffers (identity when none are given)."""

    def __init__(self, obs_dim: int, shift=None, scale=None):
        super().__init__()
        shift = torch.zeros(obs_dim) if shift is None else torch.as_tensor(shift, dtype=torch.float32).reshape(obs_dim)
        scale = torch.ones(obs_dim) if scale is None else torch.as_tensor(scale, dtype=torch.float32).reshape(obs_dim)
        if not bool((scale > 0).all()):
            raise ValueError("obs_scale: expected every scale > 0")
        self.register_buffer("shift", shift.clone())
        self.register_buffer("scale", scale.clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.shift) / self.scale


class Actor(nn.Module):
    """Squashed Gaussian ``u = c + s tanh(ξ)``, ``ξ ~ N(μ(o), σ(o)²)``, onto the box [u_min, u_max]."""

    def __init__(self, obs_dim: int, u_min: torch.Tensor, u_max: torch.Tensor, config: SACConfig, obs_shift=None, obs_scale=None):
        super().__init__()
        m = u_min.numel()
        self.norm = _Normaliser(obs_dim, obs_shift, obs_scale)
        self.net = mlp(obs_dim, 2 * m, config.hidden, config.layer_norm)
        self.register_buffer("centre", (u_max + u_min) / 2.0)
        self.register_buffer("half_range", (u_max - u_min) / 2.0)
        self.log_std_min, self.log_std_max = config.log_std_min, config.log_std_max

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log standard deviation of ``ξ``, each ``[N, m]``."""
        mean, raw = self.net(self.norm(obs)).chunk(2, dim=-1)
        # a smooth squash of log σ into [log_std_min, log_std_max]
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1.0)
        return mean, log_std

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action in control units ``[N, m]`` and its log-density ``[N]``."""
        mean, log_std = self(obs)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        xi = mean + log_std.exp() * noise
        # log N(ξ; μ, σ) with (ξ − μ)/σ = noise
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
        # change of variables u = c + s tanh(ξ): log|du/dξ| = log s + log(1 − tanh² ξ),
        # log(1 − tanh² ξ) = 2 (log 2 − ξ − softplus(−2ξ)) without cancellation for large |ξ|
        log_det = torch.log(self.half_range) + 2.0 * (math.log(2.0) - xi - nn.functional.softplus(-2.0 * xi))
        log_prob = log_prob - log_det.sum(-1)
        return self.centre + self.half_range * torch.tanh(xi), log_prob

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action ``c + s tanh(μ)``."""
        mean, _ = self(obs)
        return self.centre + self.half_range * torch.tanh(mean)


class TwinQ(nn.Module):
    """Two independent critics ``Q_j(o, a)``, actions seen in ``[−1, 1]``."""

    def __init__(self, obs_dim: int, u_min: torch.Tensor, u_max: torch.Tensor, config: SACConfig, obs_shift=None, obs_scale=None):
        super().__init__()
        m = u_min.numel()
        self.norm = _Normaliser(obs_dim, obs_shift, obs_scale)
        self.register_buffer("centre", (u_max + u_min) / 2.0)
        self.register_buffer("half_range", (u_max - u_min) / 2.0)
        self.q1 = mlp(obs_dim + m, 1, config.hidden, config.layer_norm)
        self.q2 = mlp(obs_dim + m, 1, config.hidden, config.layer_norm)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.norm(obs), (action - self.centre) / self.half_range], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``θ' ← τ θ + (1 − τ) θ'`` for every parameter (buffers are copied)."""
    t_params, s_params = list(target.parameters()), list(source.parameters())
    torch._foreach_lerp_(t_params, s_params, tau)
    for tb, sb in zip(target.buffers(), source.buffers()):
        tb.copy_(sb)


# --- the agent ----------------------------------------------------------------------------------
class SAC:
    """Soft Actor-Critic on observations ``[N, obs_dim]`` and actions in the box ``[u_min, u_max]``.

    ``seed`` fixes the network initialisation (the global random stream is left untouched) and
    the agent's own generators for exploration noise (``act``) and for the update's samples.
    """

    def __init__(
        self,
        obs_dim: int,
        u_min,
        u_max,
        config: SACConfig | None = None,
        obs_shift=None,
        obs_scale=None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ):
        self.config = config = config or SACConfig()
        self.device = torch.device(device)
        self.obs_dim, self.seed = int(obs_dim), int(seed)
        u_min = torch.as_tensor(u_min, dtype=torch.float32).reshape(-1).cpu()
        u_max = torch.as_tensor(u_max, dtype=torch.float32).reshape(-1).cpu()
        if u_min.shape != u_max.shape or not bool((u_max > u_min).all()):
            raise ValueError(f"u_min, u_max: expected two vectors of one length with u_max > u_min, got {u_min}, {u_max}")
        self.u_min, self.u_max = u_min.to(self.device), u_max.to(self.device)
        self.action_dim = u_min.numel()
        self._norm_args = (obs_shift, obs_scale)

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.actor = Actor(self.obs_dim, u_min, u_max, config, obs_shift, obs_scale).to(self.device)
            self.critic = TwinQ(self.obs_dim, u_min, u_max, config, obs_shift, obs_scale).to(self.device)
        self.critic_target = TwinQ(self.obs_dim, u_min, u_max, config, obs_shift, obs_scale).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)

        self.target_entropy = float(-self.action_dim if config.target_entropy is None else config.target_entropy)
        self.log_alpha = torch.tensor(math.log(config.initial_alpha), device=self.device, requires_grad=config.autotune)

        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr) if config.autotune else None

        self.act_generator = torch.Generator(self.device).manual_seed(self.seed + 1)
        self.update_generator = torch.Generator(self.device).manual_seed(self.seed + 2)
        self.updates = 0

    @property
    def alpha(self) -> float:
        return self.log_alpha.detach().exp().item()

    # --- acting -----------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions ``[N, m]`` in control units for observations ``[N, obs_dim]``; stochastic
        (from ``generator``, default the agent's own) unless ``deterministic``."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if deterministic:
            return self.actor.mode(obs)
        return self.actor.sample(obs, generator if generator is not None else self.act_generator)[0]

    @torch.no_grad()
    def random_action(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[n, m]`` uniform in the control box (the warm-up before ``learning_starts``)."""
        g = generator if generator is not None else self.act_generator
        r = torch.rand(n, self.action_dim, generator=g, device=self.device)
        return self.u_min + (self.u_max - self.u_min) * r

    # --- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step on critics, actor and temperature, then the Polyak target update."""
        cfg, g = self.config, self.update_generator
        obs, action, reward, next_obs, done = (t.to(self.device) for t in batch)
        alpha = self.log_alpha.exp().detach()

        # critics: soft Bellman target from the target networks
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(next_obs, g)
            q1_next, q2_next = self.critic_target(next_obs, next_action)
            soft_value = torch.min(q1_next, q2_next) - alpha * next_log_prob
            target = reward + cfg.gamma * (1.0 - done) * soft_value
        q1, q2 = self.critic(obs, action)
        critic_loss = (q1 - target).pow(2).mean() + (q2 - target).pow(2).mean()
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        # actor: maximise the soft value of its own reparameterised action
        new_action, log_prob = self.actor.sample(obs, g)
        q1_pi, q2_pi = self.critic(obs, new_action)
        actor_loss = (alpha * log_prob - torch.min(q1_pi, q2_pi)).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.critic_optimizer.zero_grad(set_to_none=True)  # drop the actor's gradients on the critics

        # temperature: keep the policy's entropy near the target −dim(u)
        alpha_loss = self.temperature_loss(log_prob.detach())
        if self.alpha_optimizer is not None:
            self.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optimizer.step()

        polyak_update(self.critic_target, self.critic, cfg.tau)
        self.updates += 1
        return {
            "critic_loss": critic_loss.item() / 2.0,
            "actor_loss": actor_loss.item(),
            "alpha_loss": alpha_loss.item(),
            "alpha": float(alpha),
            "entropy": -log_prob.mean().item(),
            "q": torch.min(q1, q2).mean().item(),
        }

    def temperature_loss(self, log_prob: torch.Tensor) -> torch.Tensor:
        """``L_α = mean[−α (log π + H̄)]`` with ``α = exp(log α)``; ``log_prob`` detached ``[B]``."""
        return -(self.log_alpha.exp() * (log_prob + self.target_entropy)).mean()

    # --- checkpoints ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to rebuild the agent and continue training bit for bit."""
        shift, scale = self._norm_args
        return {
            "obs_dim": self.obs_dim,
            "u_min": self.u_min.cpu(),
            "u_max": self.u_max.cpu(),
            "config": asdict(self.config),
            "obs_shift": None if shift is None else torch.as_tensor(shift, dtype=torch.float32).cpu(),
            "obs_scale": None if scale is None else torch.as_tensor(scale, dtype=torch.float32).cpu(),
            "seed": self.seed,
            "updates": self.updates,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().cpu(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": None if self.alpha_optimizer is None else self.alpha_optimizer.state_dict(),
            "act_generator": self.act_generator.get_state(),
            "update_generator": self.update_generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"].to(self.device))
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        if self.alpha_optimizer is not None and state.get("alpha_optimizer") is not None:
            self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        try:
            self.act_generator.set_state(state["act_generator"])
            self.update_generator.set_state(state["update_generator"])
        except RuntimeError:  # saved on another kind of device: keep this agent's seeded streams
            pass
        self.updates = int(state["updates"])

    @classmethod
    def from_state_dict(cls, state: dict, device: str | torch.device = "cpu") -> "SAC":
        """Rebuild an agent saved by :meth:`state_dict` (for evaluation or to resume)."""
        agent = cls(
            state["obs_dim"],
            state["u_min"],
            state["u_max"],
            SACConfig(**state["config"]),
            obs_shift=state["obs_shift"],
            obs_scale=state["obs_scale"],
            seed=state["seed"],
            device=device,
        )
        agent.load_state_dict(state)
        return agent


# --- the trained policy as a nominal controller ----------------------------------------------------
from .base import Policy, policy_observation  # noqa: E402 (after the algorithm, which needs neither)


class SACPolicy(Policy):
    """A trained agent as a nominal policy: ``u_nom = c + s tanh(μ(o))`` (the deterministic mode)
    on ``o = policy_observation(obs)``, recomputed every ``action_repeat`` control steps (as in
    training) and held in between."""

    def __init__(self, agent: SAC, action_repeat: int = 1):
        self.agent, self.action_repeat = agent, max(1, int(action_repeat))
        self._held: torch.Tensor | None = None

    def reset(self, goal: torch.Tensor) -> None:
        self._held = None

    def act(self, obs) -> torch.Tensor:
        if self._held is None or obs.t % self.action_repeat == 0:
            o = policy_observation(obs)
            if o.shape[1] != self.agent.obs_dim:
                raise ValueError(f"observation: {o.shape[1]} policy inputs here, the policy was trained on "
                                 f"{self.agent.obs_dim} (another obstacle count or scene setting?)")
            self._held = self.agent.act(o, deterministic=True)
        return self._held


def load_policy(checkpoint: str, scene) -> SACPolicy:
    """The policy in ``checkpoint`` (``policy.pt`` or a training checkpoint of
    ``bundlewarp train-policy``) for ``scene``, on the scene's device."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if "agent" not in state or state["agent"] is None:
        raise ValueError(f"checkpoint: {checkpoint} holds no trained agent (made by bundlewarp train-policy?)")
    saved_scene = state.get("scene", state.get("settings", {}).get("scene"))
    if saved_scene is not None and saved_scene != scene.spec.name:
        raise ValueError(f"checkpoint: {checkpoint} was trained on {saved_scene!r}, not {scene.spec.name!r}")
    agent = SAC.from_state_dict(state["agent"], device=scene.device)
    repeat = state.get("action_repeat", state.get("settings", {}).get("resolved_action_repeat", 1))
    return SACPolicy(agent, repeat)
