"""A Gymnasium 1.x vector environment over any scene: every world of the scene is one
sub-environment, and all of them step in one batched ``scene.step`` (no loop over worlds).

One env step = ``action_repeat`` control steps (default ~20 ms, as ``bundlewarp train-policy``)
with the action held; the env runs the project's closed loop (:class:`bundlewarp.loop.ClosedLoop`):

    x (true) --sensors--> y, δ̂ --estimator--> ẑ --> observation --agent--> action
    action (clipped to the control bounds) = u_nom --safety layer (if any)--> u --scene.step--> x'

Observation ``[N, 2d + g + e + B]`` float32 (what a controller may know, never the true state):
``[z, z_radius, goal, env, env_radius]`` with ``z`` the learned state as read from the sensors
(``observe="measurement"``, the default) or the state estimate ẑ (``observe="estimate"``, needs a
model), ``z_radius`` its certified per-component radius (the fiber radius in state units), the
goal, the fused environment estimate (e.g. obstacle centres) and its certified radii.

Action ``[N, m]``: the nominal input in the scene's own units (``spec.control_min/max``; not
normalised), clipped to the bounds.

Reward per env step (true state, :func:`bundlewarp.training.policy.decision_reward` summed over
the control steps; weights :class:`~bundlewarp.training.policy.RewardWeights`): progress toward
the goal (per metre, or the scene's goal units), a bonus per second at the goal, a penalty per
second with a true margin below 0, and a penalty for the safety layer's change of the action.

``info["cost"] [N]``: 1.0 where a TRUE constraint was violated (min margin < 0) at some control
step of this env step, else 0.0 (Safety-Gymnasium's convention). ``info["margin"] [N, c]``: the
true margins at the end of the step (m or rad; names in ``spec.constraint_names``).
``info["success"] [N]``: the scene's success test on the current state.

Episodes: ``terminated`` where the goal is reached (robot scenes: ``scene.success`` of the
current state; the process scenes' success is a property of the whole day, so they never
terminate early), ``truncated`` after ``ceil(horizon / action_repeat)`` env steps. Autoreset
``NEXT_STEP``: the step after a world ended ignores its action and returns the first observation
of its next trial (reward 0, not terminated or truncated). Trials are drawn by the scene's
protocol (``scene.reset``) from seeds drawn from ``reset(seed=)``: deterministic under a seed.

Measurement faults (``faults``, the ``--fault`` spec strings of :mod:`bundlewarp.sensors`) run on
the sensors' clock, which restarts with a fresh draw every episode period
(``ceil(horizon / action_repeat) + 1`` env steps, from the last ``reset()``): exactly each
episode when the worlds stay in step (``terminate_on_success=False``); a world that restarts
early joins the clock mid-period.
"""

from __future__ import annotations

import math
from typing import Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv

from ..loop import ClosedLoop, Observation
from ..safety.base import PassThrough, SafetyLayer
from ..scenes import make, scene_class
from ..sensors import Fault, parse_fault
from ..training.policy import RewardWeights, decision_reward, default_action_repeat
from .loop import splice_episode

__all__ = ["BundleVectorEnv", "TERMINATING_SCENES", "observation_vector"]

#: Scenes whose success is reaching a place (checked on the current state): they terminate there.
TERMINATING_SCENES = ("quadrotor", "franka", "worm")
OBSERVE = ("measurement", "estimate")


def observation_vector(obs: Observation, observe: str) -> torch.Tensor:
    """``[N, 2d + g + e + B]``: ``[z, z_radius, goal, env, env_radius]`` (module docstring)."""
    z = obs.z_meas if observe == "measurement" else obs.z_hat
    return torch.cat([z, obs.z_radius, obs.goal, obs.env, obs.env_radius], dim=1)


def _zero_model(z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``ż = 0``: the estimator's model when the env has none (its estimate is then not observed)."""
    return torch.zeros_like(z)


class BundleVectorEnv(VectorEnv):
    """``num_envs`` worlds of the scene ``scene`` (a name in ``bundlewarp.scenes.REGISTRY``).

    Args:
        num_envs: worlds (sub-environments), all in one batch. device: ``"cpu"`` or ``"cuda"``.
        seed: the scene's construction seed (trials come from ``reset(seed=)``).
        horizon: control steps per episode (None: the scene's protocol horizon, or the scale's).
        action_repeat: control steps per env step (None: ~20 ms, ``default_action_repeat``).
        scale: ``"paper"`` (the protocol's scene) or ``"quick"`` (the scene's quick-scale
            parameters and horizon from ``RUN_SCALES``, e.g. the worm's coarser particles).
        observe: ``"measurement"`` or ``"estimate"`` (the state part of the observation).
        model, process_var: a learned ``f̂(z, u) -> ż`` and its process variance ``[d]`` for the
            state estimator (None: no estimator; ``observe`` must then be ``"measurement"``).
        faults: ``--fault`` spec strings or :class:`~bundlewarp.sensors.Fault` objects.
        reward: reward weights. terminate_on_success: None: True for ``TERMINATING_SCENES``.
        scene_params: further scene constructor arguments.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}
    render_mode = None

    def __init__(self, scene: str, num_envs: int = 1, device: str = "cpu", seed: int = 0,
                 horizon: int | None = None, action_repeat: int | None = None, scale: str = "paper",
                 observe: str = "measurement", model=None, process_var: torch.Tensor | None = None,
                 faults: Sequence[str | Fault] = (), reward: RewardWeights = RewardWeights(),
                 terminate_on_success: bool | None = None, scene_params: dict | None = None):
        cls = scene_class(scene)
        if scale not in ("quick", "paper"):
            raise ValueError(f"scale: got {scale!r}; accepted: 'quick' or 'paper'")
        if observe not in OBSERVE:
            raise ValueError(f"observe: got {observe!r}; accepted: {OBSERVE}")
        own = cls.RUN_SCALES.get(scale, {}) if scale == "quick" else {}
        params = {**own.get("scene_params", {}), **(scene_params or {})}
        self.scene = make(scene, num_envs, device, seed=seed, **params)
        spec = self.scene.spec
        horizon = horizon if horizon is not None else own.get("horizon", spec.horizon)
        for name, v in (("horizon", horizon), ("action_repeat", action_repeat)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"{name}: got {v!r}; accepted: an int >= 1")
        self.action_repeat = default_action_repeat(spec.dt) if action_repeat is None else action_repeat
        self.episode_steps = math.ceil(horizon / self.action_repeat)  # env steps per episode
        self.num_envs, self.observe, self.reward_weights = num_envs, observe, reward
        self.terminate_on_success = (spec.name in TERMINATING_SCENES if terminate_on_success is None
                                     else bool(terminate_on_success))
        self.safety: SafetyLayer = PassThrough(self.scene)
        self.set_model(model, process_var)
        self.set_faults(faults)
        dev = self.scene.device
        self.u_min = torch.tensor(spec.control_min, device=dev)
        self.u_max = torch.tensor(spec.control_max, device=dev)

        self._np_random, self._np_random_seed = seeding.np_random(seed)
        self._start(int(self._np_random.integers(2**31)), int(self._np_random.integers(2**31)))
        dim = self._obs.shape[1]
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.single_action_space = gym.spaces.Box(np.array(spec.control_min, np.float32),
                                                  np.array(spec.control_max, np.float32), dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

    # -- configuration (the wrappers use these) --------------------------------------------------
    def set_model(self, model, process_var: torch.Tensor | None) -> None:
        """The state estimator's model (None: none); takes effect at the next ``reset()``."""
        if model is None and self.observe == "estimate":
            raise ValueError("model: observe='estimate' needs a learned model (and its process_var); got None")
        if model is not None and process_var is None:
            raise ValueError("process_var: a model needs its process variance [d] (units²/s); got None")
        d = self.scene.spec.learn_dim
        self.model = _zero_model if model is None else model
        self.process_var = (torch.ones(d, device=self.scene.device) if process_var is None
                            else torch.as_tensor(process_var, dtype=torch.float32, device=self.scene.device))
        self._stale = True

    def set_safety(self, layer: SafetyLayer) -> None:
        """The safety layer between the action and the plant, run at every control step."""
        if not isinstance(layer, SafetyLayer):
            raise ValueError(f"layer: got {type(layer).__name__}; accepted: a bundlewarp.safety SafetyLayer")
        self.safety = layer
        self.safety.reset(self.loop.episode)

    def set_faults(self, faults: Sequence[str | Fault]) -> None:
        """Measurement faults (``--fault`` strings or Fault objects); take effect at the next ``reset()``."""
        if isinstance(faults, str):
            raise ValueError(f"faults: got the string {faults!r}; accepted: a list of fault specs, e.g. [{faults!r}]")
        self.faults = tuple(parse_fault(f) if isinstance(f, str) else f for f in faults)
        self._stale = True

    # -- Gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Every world starts a new trial; ``(obs [N, D], info)``."""
        if options:
            raise ValueError(f"options: got {sorted(options)}; accepted: None (no reset options)")
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
        self._start(int(self.np_random.integers(2**31)), int(self.np_random.integers(2**31)))
        return self._obs.cpu().numpy(), self._info(torch.zeros(self.num_envs, device=self.scene.device),
                                                   self._success())

    def step(self, actions):
        """``actions [N, m]`` -> ``(obs, reward [N], terminated [N], truncated [N], info)``."""
        if self._stale:
            raise RuntimeError("step: the model or the faults changed; call reset() first")
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != self.action_space.shape or not np.isfinite(a).all():
            raise ValueError(f"actions: got shape {a.shape}; accepted: finite values of shape {self.action_space.shape}")
        dev, spec, loop = self.scene.device, self.scene.spec, self.loop
        u_nom = torch.minimum(torch.maximum(torch.from_numpy(a).to(dev), self.u_min), self.u_max)
        restart = self._done.clone()
        episode = None
        if restart.any():
            fresh = self.scene.reset(int(self.np_random.integers(2**31)))
            episode = splice_episode(loop.episode, fresh, restart)
            self.scene.set_episode(episode)
        reward = torch.zeros(self.num_envs, device=dev)
        violated = torch.zeros(self.num_envs, dtype=torch.bool, device=dev)
        intervened = torch.zeros(self.num_envs, dtype=torch.bool, device=dev)
        slack = torch.zeros(self.num_envs, device=dev)
        obs, dist = self._obs_full, self._distance()
        for k in range(self.action_repeat):
            u, safety_info = self.safety.act(obs, u_nom)
            u = u.detach()
            slack = torch.maximum(slack, safety_info.slack.detach())
            last = k == self.action_repeat - 1
            if last and self._count % (self.episode_steps + 1) == self.episode_steps:
                loop.process.reset(seed=int(self.np_random.integers(2**31)))  # the sensors' clock restarts
            obs = loop.step(u, restart, episode) if last and episode is not None else loop.step(u)
            new_dist = self._distance()
            bad = loop.h.amin(-1) < 0
            reward += decision_reward(dist, new_dist, new_dist <= spec.goal_tolerance, bad, u, u_nom,
                                      self.u_min, self.u_max, spec.dt, self.reward_weights)
            violated |= bad
            intervened |= ((u - u_nom).abs() > 1e-4 * (self.u_max - self.u_min)).any(-1)
            dist = new_dist
        self._count += 1
        self._obs_full, self._obs = obs, observation_vector(obs, self.observe)
        self._steps = torch.where(restart, 0, self._steps + 1)
        success = self._success()
        terminated = success & ~restart if self.terminate_on_success else torch.zeros_like(restart)
        truncated = (self._steps >= self.episode_steps) & ~terminated
        self._done = terminated | truncated
        cost = torch.where(restart, 0.0, violated.float())
        reward = torch.where(restart, 0.0, reward)
        info = self._info(cost, success, intervened & ~restart, torch.where(restart, 0.0, slack))
        return (self._obs.cpu().numpy(), reward.cpu().numpy().astype(np.float32), terminated.cpu().numpy(),
                truncated.cpu().numpy(), info)

    # -- internals -----------------------------------------------------------------------------------
    def _start(self, trial_seed: int, noise_seed: int) -> None:
        """A fresh trial in every world (full reset of the loop and the safety layer)."""
        episode = self.scene.reset(trial_seed)
        self.loop = ClosedLoop(self.scene, self.model, self.process_var, seed=noise_seed, faults=self.faults,
                                steps=self.episode_steps * self.action_repeat)
        self.safety.reset(episode)
        self._obs_full = self.loop.reset(episode)
        self._obs = observation_vector(self._obs_full, self.observe)
        n, dev = self.num_envs, self.scene.device
        self._done = torch.zeros(n, dtype=torch.bool, device=dev)
        self._steps = torch.zeros(n, dtype=torch.long, device=dev)
        self._count = 0  # env steps since this reset (the sensors' clock)
        self._stale = False

    def _distance(self) -> torch.Tensor:
        p = self.scene.position(self.loop.x)
        return (p - self.loop.episode.goal[:, :p.shape[1]]).norm(dim=1)

    def _success(self) -> torch.Tensor:
        """``[N]`` bool: the scene's success test on the current state alone (robot scenes; the
        process scenes' test needs the whole episode: all False)."""
        if self.scene.spec.name not in TERMINATING_SCENES:
            return torch.zeros(self.num_envs, dtype=torch.bool, device=self.scene.device)
        rec = {"x": self.loop.x[None], "h": self.loop.h[None], "goal": self.loop.episode.goal}
        return self.scene.success(rec).bool()

    def _info(self, cost: torch.Tensor, success: torch.Tensor, intervened: torch.Tensor | None = None,
              slack: torch.Tensor | None = None) -> dict:
        """Per-world arrays with Gymnasium's ``_key`` masks (every key is set for every world)."""
        info = {"cost": cost.float().cpu().numpy(), "margin": self.loop.h.float().cpu().numpy(),
                "success": success.cpu().numpy()}
        if intervened is not None and not isinstance(self.safety, PassThrough):
            info["intervened"] = intervened.cpu().numpy()
            info["slack"] = slack.float().cpu().numpy()
        mask = np.ones(self.num_envs, dtype=bool)
        info.update({f"_{k}": mask for k in list(info)})
        return info
