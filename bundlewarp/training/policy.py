"""Training a SAC policy inside the closed loop, with the safety layer in it.

    ẑ, fused obstacles (+ radii), goal --policy--> u_nom --safety layer--> u --plant--> x'
                                                    │                       │
                                  replay: (o, u_nom, r, o')     r from the TRUE x' (simulation)

All N worlds of one scene step in the same launch and all their transitions enter one replay
buffer per decision (:mod:`bundlewarp.policies.replay`). The policy observes only
measurement-derived quantities, :func:`bundlewarp.policies.policy_observation` (state estimate,
goal, fused obstacle estimates and their certified radii); it outputs ``u_nom``, the safety layer
(by default the measurement-aware HOCBF filter on the learned model, ``mcbf``) executes ``u``.

What the replay stores: ``u_nom``, the policy's own action, so that the critic learns
``Q(o, u_nom)`` of the environment "safety layer + plant" and the actor's gradient is taken at
the actions it produces (the reasons in :mod:`bundlewarp.policies.sac`).

Reward per decision (true state; ``d = ‖position(x) − goal‖``; sums over the decision's control
steps; weights in :class:`RewardWeights`, per metre or per second so that the reward does not depend
on ``dt`` or the action repeat):

    r = w_progress (d_before − d_after)                          progress toward the goal
      + Σ_steps dt [ w_goal 1(d ≤ goal_tolerance)                being at the goal
                     − w_violation 1(min_c h(x) < 0)             a true constraint violated
                     − λ Σ_j ((u_j − u_nom,j) / (u_max,j − u_min,j))² ]   filter intervention

The intervention penalty makes the filter's corrections cost something: without it, the filter
hides the consequences of unsafe proposals (it turns them into safe controls), so the policy has
no reason to stop proposing them and ends up relying on the filter, which then also shapes its
path (chattering along the barrier, deadlocks in front of obstacles). With it, the policy learns
to propose controls the filter accepts; violations that the filter fails to prevent (model error,
measurement error beyond the certified radii) still cost ``w_violation``.

Decisions: the policy acts every ``action_repeat`` control steps (default: the step count nearest
a 20-ms decision period: 10 on the 2-ms quadrotor), holding ``u_nom`` while the safety layer
filters every control step. With γ = 0.99 per decision the discount's horizon is ~100 decisions (2 s
at 20 ms); per 2-ms control step it would be 0.2 s, shorter than a manoeuvre.

Episodes: all worlds run the protocol horizon together and then restart with a fresh
``scene.reset(seed)``; the horizon is a time limit, not a termination (``done = 0``: the critic
bootstraps through it). Nothing terminates an episode early.

Files in ``out``: ``checkpoints/step-<updates>.pt`` (agent, optimisers, replay, random streams,
learning curve; written at the first episode end after every ``checkpoint_every`` updates, the
newest two kept), ``policy.pt`` (the agent and what ``bundlewarp run --nominal sac`` needs),
``learning_curve.csv`` and ``learning_curve.png`` (per training episode, i.e. the stochastic
policy while it learns: mean return, SR and CSR by :mod:`bundlewarp.metrics` on the true state,
the share of control steps the safety layer changed, losses), ``train_config.json``. A second call with the same ``out`` resumes from the newest
checkpoint and continues exactly as an uninterrupted run would.
"""

from __future__ import annotations

import csv
import glob
import json
import os
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field

import torch

from .. import metrics as metrics_mod
from ..atomic import read_or_discard, write_atomic, write_torch_atomic
from ..loop import ClosedLoop
from ..progress import progress as progress_bar
from ..policies.base import policy_observation
from ..policies.replay import ReplayBuffer
from ..policies.sac import SAC, SACConfig
from ..safety import CBFLayer, FilterSettings, SafetyLayer
from ..scenes.base import Scene
from .tensorboard import policy_writer

__all__ = ["RewardWeights", "PolicyTrainConfig", "POLICY_SCALES", "train_policy", "decision_reward",
           "default_action_repeat", "plot_curve", "CURVE_COLUMNS"]

#: Sizes per scale (``PolicyTrainConfig`` fields). quick: a first policy in minutes on a CPU (the
#: 2-ms quadrotor: 32 worlds, 1-4 min per 4-s episode with the mcbf filter, 1600 updates each);
#: paper: the paper's settings are its SAC hyper-parameters (``SACConfig``); its training length
#: is not stated, this one is ours.
POLICY_SCALES: dict[str, dict] = {
    "quick": {"num_worlds": 32, "updates": 8_000, "updates_per_step": 8, "checkpoint_every": 1_000},
    "paper": {"num_worlds": 128, "updates": 200_000, "updates_per_step": 1, "checkpoint_every": 5_000},
}

#: Columns of ``learning_curve.csv``, one row per training episode.
CURVE_COLUMNS = ("episode", "updates", "transitions", "seconds", "return", "SR", "CSR", "intervention_rate",
                 "violation_rate", "final_distance", "alpha", "critic_loss", "actor_loss", "entropy")


@dataclass(frozen=True)
class RewardWeights:
    """Reward weights (see the module docstring). progress: per metre of progress toward the goal;
    goal: per second within the goal tolerance; violation: per second with a true margin < 0;
    intervention (λ): per second per unit of ``Σ_j (Δu_j / range_j)²``.

    The defaults put a decision's reward near 1 on the robot scenes (0.5 m/s toward the goal for
    20 ms earns 1), the scale on which SAC's temperature, starting at α = 1 against an entropy of a
    few nats, lets the task's reward be seen within a few thousand updates."""

    progress: float = 100.0
    goal: float = 50.0
    violation: float = 200.0
    intervention: float = 50.0


@dataclass(frozen=True)
class PolicyTrainConfig:
    """How long and how wide to train.

    updates: gradient updates in all. num_worlds: N parallel worlds. horizon: control steps per
    episode (None: the scene's protocol horizon). action_repeat: control steps per decision (None:
    :func:`default_action_repeat`). updates_per_step: gradient updates per decision (one replay add
    of N transitions). checkpoint_every: updates between checkpoints. seed: the agent's seed, and the
    episodes' (episode ``i`` resets the scene with ``10**6 + 1000 seed + i``, away from the
    runner's evaluation seeds).
    """

    updates: int = 5_000
    num_worlds: int = 32
    horizon: int | None = None
    action_repeat: int | None = None
    updates_per_step: int = 1
    checkpoint_every: int = 1_000
    seed: int = 0
    sac: SACConfig = field(default_factory=SACConfig)
    reward: RewardWeights = field(default_factory=RewardWeights)

    def validate(self) -> None:
        for name in ("updates", "num_worlds", "updates_per_step", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: got {getattr(self, name)}; accepted: an int >= 1")
        for name in ("horizon", "action_repeat"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                raise ValueError(f"{name}: got {v}; accepted: None or an int >= 1")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**32):
            raise ValueError(f"seed: got {self.seed!r}; accepted: an int with 0 <= seed < 2**32")

    def to_json(self) -> dict:
        d = asdict(self)
        d["sac"]["hidden"] = list(d["sac"]["hidden"])
        return d


def default_action_repeat(dt: float, decision_period: float = 0.02) -> int:
    """Control steps per decision nearest ``decision_period`` seconds (at least 1)."""
    return max(1, int(round(decision_period / float(dt))))


def decision_reward(distance_before: torch.Tensor, distance_after: torch.Tensor, at_goal: torch.Tensor,
                    violated: torch.Tensor, u: torch.Tensor, u_nom: torch.Tensor, u_min: torch.Tensor,
                    u_max: torch.Tensor, dt: float, weights: RewardWeights) -> torch.Tensor:
    """The reward of ONE control step ``[N]`` (a decision's reward is the sum over its steps).

    distance_before/after ``[N]`` m; at_goal, violated ``[N]`` bool after the step; u, u_nom ``[N, m]``.
    """
    intervention = (((u - u_nom) / (u_max - u_min)) ** 2).sum(-1)
    return (weights.progress * (distance_before - distance_after)
            + dt * (weights.goal * at_goal.float() - weights.violation * violated.float()
                    - weights.intervention * intervention))


# --- checkpoints and outputs ----------------------------------------------------------------------
def _checkpoints(out: str) -> list[str]:
    return sorted(glob.glob(os.path.join(out, "checkpoints", "step-*.pt")))


def _write_curve(out: str, rows: list[dict]) -> None:
    def write(f):
        w = csv.DictWriter(f, fieldnames=CURVE_COLUMNS)
        w.writeheader()
        for row in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})

    write_atomic(os.path.join(out, "learning_curve.csv"), write)


def plot_curve(path: str, rows: list[dict], title: str = "") -> bool:
    """``learning_curve.png``: return, SR, CSR and intervention rate against updates; False when
    matplotlib is missing (the CSV has the same numbers)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    x = [r["updates"] for r in rows]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    for ax, key, label in zip(axes, ("return", "SR", "CSR", "intervention_rate"),
                              ("mean episode return", "SR (success, no violation)", "CSR (safe steps)",
                               "intervention rate (steps)")):
        ax.plot(x, [r[key] for r in rows], marker=".")
        ax.set_xlabel("gradient updates")
        ax.set_title(label, fontsize=10)
        if key != "return":
            ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110), binary=True)
    plt.close(fig)
    return True


def _policy_file(agent: SAC, scene: Scene, action_repeat: int) -> dict:
    return {"agent": agent.state_dict(), "action_repeat": action_repeat, "scene": scene.spec.name,
            "observation": "policy_observation", "control_min": list(scene.spec.control_min),
            "control_max": list(scene.spec.control_max)}


# --- the trainer ------------------------------------------------------------------------------------
def train_policy(scene: Scene, model, process_var: torch.Tensor, out: str,
                 config: PolicyTrainConfig = PolicyTrainConfig(), model_error: torch.Tensor | None = None,
                 safety: SafetyLayer | None = None, progress: bool = True, tensorboard: bool = True) -> dict:
    """Train (or resume) a SAC policy on ``scene`` (its ``num_worlds`` must equal
    ``config.num_worlds``) inside the closed loop; returns the last learning-curve row.

    Args:
        model, process_var: the learned ``f̂`` and its process variance, for the state estimator
            (and the default safety layer).
        model_error: ``[d]`` model error bound for the default ``mcbf`` layer.
        safety: the safety layer (default: the measurement-aware HOCBF filter on ``model`` with the
            scene's ``CBF_GAINS``); ``PassThrough(scene)`` trains without a filter.
        progress: a bar over the updates with the last episode's return, SR, CSR and intervention
            rate (:mod:`bundlewarp.progress`).
        tensorboard: log every episode's learning-curve row under ``out/tensorboard/``
            (:func:`bundlewarp.training.tensorboard.policy_writer`); changes no result.
    """
    config.validate()
    if scene.num_worlds != config.num_worlds:
        raise ValueError(f"scene: {scene.num_worlds} worlds, config.num_worlds {config.num_worlds}; they must agree")
    spec, dev, n = scene.spec, scene.device, scene.num_worlds
    horizon = spec.horizon if config.horizon is None else int(config.horizon)
    repeat = default_action_repeat(spec.dt) if config.action_repeat is None else int(config.action_repeat)
    if safety is None:
        safety = CBFLayer(scene, model, FilterSettings(**scene.CBF_GAINS), measurement_aware=True,
                          model_error=model_error)
    u_min = torch.tensor(spec.control_min, device=dev)
    u_max = torch.tensor(spec.control_max, device=dev)
    cfg, weights = config.sac, config.reward
    os.makedirs(out, exist_ok=True)
    settings = {**config.to_json(), "scene": spec.name, "resolved_horizon": horizon, "resolved_action_repeat": repeat}
    write_atomic(os.path.join(out, "train_config.json"), lambda f: json.dump(settings, f, indent=2))

    # --- state: fresh or from the newest checkpoint ---
    buffer = ReplayBuffer(cfg.buffer_capacity, device=dev)
    sampler = torch.Generator(dev).manual_seed(config.seed + 3)       # replay minibatch indices
    warmup = torch.Generator(dev).manual_seed(config.seed + 4)        # uniform actions before learning_starts
    agent: SAC | None = None
    rows: list[dict] = []
    episode_index, seconds = 0, 0.0
    state = None
    for found in reversed(_checkpoints(out)):  # the newest readable one (a damaged one is moved aside)
        state = read_or_discard(found, lambda f: torch.load(f, weights_only=False))
        if state is not None:
            break
    if state is not None:
        if state["settings"]["resolved_action_repeat"] != repeat or state["settings"]["num_worlds"] != n:
            raise ValueError(f"resume: {found} was made with other settings ({state['settings']}); "
                             "use another --out folder")
        buffer.load_state_dict(state["replay"])
        sampler.set_state(state["sampler"])
        warmup.set_state(state["warmup"])
        agent = None if state["agent"] is None else SAC.from_state_dict(state["agent"], device=dev)
        rows, episode_index, seconds = state["curve"], state["episodes"], state["seconds"]
    next_checkpoint = ((agent.updates if agent else 0) // config.checkpoint_every + 1) * config.checkpoint_every
    stages = ExitStack()
    bar = stages.enter_context(progress_bar(config.updates, "train-policy", unit="upd",
                                            initial=agent.updates if agent else 0, enabled=progress))
    log = stages.enter_context(policy_writer(os.path.join(out, "tensorboard"))) if tensorboard else None
    shown = agent.updates if agent else 0

    def save_checkpoint() -> None:
        updates = agent.updates if agent else 0
        state = {"settings": settings, "agent": agent.state_dict() if agent else None, "replay": buffer.state_dict(),
                 "sampler": sampler.get_state(), "warmup": warmup.get_state(), "curve": rows,
                 "episodes": episode_index, "seconds": seconds}
        path = os.path.join(out, "checkpoints", f"step-{updates:09d}.pt")
        write_torch_atomic(path, state)
        for old in _checkpoints(out)[:-2]:
            if old != path:
                os.remove(old)

    with stages:
        while agent is None or agent.updates < config.updates:
            t0 = time.time()
            ep_seed = 10**6 + 1000 * config.seed + episode_index
            episode = scene.reset(ep_seed)
            loop = ClosedLoop(scene, model, process_var, seed=ep_seed, steps=horizon)
            safety.reset(episode)
            obs = loop.reset(episode)
            o = policy_observation(obs)
            ps = [scene.position(loop.x)]
            goal_p = episode.goal[:, :ps[0].shape[1]]
            dist = (ps[0] - goal_p).norm(dim=1)
            xs, hs, us = [loop.x], [loop.h], []
            ret, intervened, losses = torch.zeros(n, device=dev), torch.zeros((), device=dev), []
            for start in range(0, horizon, repeat):
                if agent is None:
                    u_nom = u_min + (u_max - u_min) * torch.rand(n, u_min.numel(), generator=warmup, device=dev)
                else:
                    u_nom = agent.act(o)
                reward = torch.zeros(n, device=dev)
                for _ in range(min(repeat, horizon - start)):
                    u, _info = safety.act(obs, u_nom)
                    u = u.detach()
                    obs = loop.step(u)
                    ps.append(scene.position(loop.x))
                    new_dist = (ps[-1] - goal_p).norm(dim=1)
                    reward += decision_reward(dist, new_dist, new_dist <= spec.goal_tolerance, loop.h.amin(-1) < 0,
                                              u, u_nom, u_min, u_max, spec.dt, weights)
                    intervened += ((u - u_nom).abs() > 1e-4 * (u_max - u_min)).any(-1).float().mean()
                    dist = new_dist
                    xs.append(loop.x)
                    hs.append(loop.h)
                    us.append(u)
                o_next = policy_observation(obs)
                buffer.add(o, u_nom, reward, o_next, torch.zeros(n, device=dev))
                ret += reward
                o = o_next
                if agent is None and len(buffer) >= cfg.learning_starts:
                    agent = _make_agent(buffer, spec, config, dev)
                if agent is not None:
                    for _ in range(config.updates_per_step):
                        if agent.updates >= config.updates:
                            break
                        losses.append(agent.update(buffer.sample(cfg.batch_size, sampler)))
                    bar.update(agent.updates - shown)
                    shown = agent.updates
            # --- end of an episode: metrics on the true state, the curve, maybe a checkpoint ---
            x = torch.stack(xs)
            rec = {"x": x, "h": torch.stack(hs), "u": torch.stack(us), "goal": episode.goal}
            success = scene.success(rec)
            m = metrics_mod.compute({"pos": torch.stack(ps), "goal": goal_p,
                                     "h": rec["h"], "u": rec["u"], "u_min": u_min, "u_max": u_max,
                                     "success": success.bool(), "goal_tolerance": spec.goal_tolerance,
                                     "dt": spec.dt})
            seconds += time.time() - t0
            mean = (lambda k: sum(d[k] for d in losses) / len(losses)) if losses else (lambda k: float("nan"))
            row = {"episode": episode_index, "updates": agent.updates if agent else 0, "transitions": buffer.added,
                   "seconds": round(seconds, 2), "return": ret.mean().item(), "SR": m["SR"].mean().item(),
                   "CSR": m["CSR"].mean().item(), "intervention_rate": intervened.item() / len(us),
                   "violation_rate": 1.0 - m["CSR"].mean().item(), "final_distance": m["FSE"].mean().item(),
                   "alpha": agent.alpha if agent else float("nan"), "critic_loss": mean("critic_loss"),
                   "actor_loss": mean("actor_loss"), "entropy": mean("entropy")}
            rows.append(row)
            episode_index += 1
            bar.set_postfix(ret=f"{row['return']:.2f}", SR=f"{row['SR']:.2f}", CSR=f"{row['CSR']:.3f}",
                            intv=f"{row['intervention_rate']:.2f}")
            if log is not None:
                log.episode(row)
            _write_curve(out, rows)
            plot_curve(os.path.join(out, "learning_curve.png"), rows, title=f"SAC on {spec.name}, {n} worlds")
            if agent is not None and (agent.updates >= next_checkpoint or agent.updates >= config.updates):
                save_checkpoint()
                write_torch_atomic(os.path.join(out, "policy.pt"), _policy_file(agent, scene, repeat))
                next_checkpoint = (agent.updates // config.checkpoint_every + 1) * config.checkpoint_every
    return rows[-1] if rows else {}


def _make_agent(buffer: ReplayBuffer, spec, config: PolicyTrainConfig, device) -> SAC:
    """The agent, its observation normalisation fixed from the warm-up transitions: shift the mean,
    scale the standard deviation (at least 0.01 in the observation's units; 1 for a constant)."""
    obs = buffer.state_dict()["data"]["obs"]
    shift, std = obs.mean(0), obs.std(0)
    scale = torch.where(std > 1e-6, std.clamp_min(1e-2), torch.ones_like(std))
    return SAC(obs.shape[1], spec.control_min, spec.control_max, config.sac, obs_shift=shift, obs_scale=scale,
               seed=config.seed, device=device)
