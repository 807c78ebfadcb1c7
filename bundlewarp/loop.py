"""The closed loop every episode runs (../shared/DESIGN.md), one control step at a time:

    x (true) --h, faults--> y, δ̂ --estimator--> ẑ, fused environment --> Observation
    Observation --policy--> u_nom --safety layer--> u --ClosedLoop.step--> x'

:class:`ClosedLoop` owns the true state, the measurement process, the state estimator and the
fused environment estimate; it hands out :class:`Observation` (what a controller may know) and
steps the true plant with whatever control it is given. Policies (``bundlewarp.policies``) and
safety layers (``bundlewarp.safety``) see only observations; the episode runner, the policy
trainer and the Gymnasium view drive the same loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from .bundle import ConnectionEstimator
from .monitor import FaultMonitor
from .scenes.base import Episode, Scene
from .sensors import Fault, MeasurementProcess

__all__ = ["Observation", "ClosedLoop", "fuse_static"]


@dataclass
class Observation:
    """What a controller may know at step ``t``; every tensor ``[N, …]`` on the scene's device.

    z_hat: state estimate (the connection estimator). z_meas, z_radius: this step's reading of the
        learned state and its certified per-component radius.
    env, env_radius ``[N, e]``, ``[N, B]``: the fused environment estimate (e.g. K obstacle centres,
        one block of e/B columns each) and its certified radius per block (never grows).
    env_now, env_now_radius: this step's environment reading alone (what a measurement-blind
        layer takes as exact).
    goal: the task's goal (``Episode.goal``). y, radius: the raw readings and their radius bounds.
    trusted ``[N, B]`` bool: per sensor block (``scene.sensors.blocks``), whether the fault monitor
        trusts it this step (all True without a monitor; ``None`` only in a hand-built observation,
        meaning all trusted).
    degraded ``[N]`` bool: a sensor block feeding the state is isolated in that world
        (:attr:`~bundlewarp.monitor.FaultMonitor.degraded`; all False without a monitor).
    tube ``[N]``: the largest dead-reckoning radius in use in ``z_radius``, a late reading's radius
        carried over its lag included (state units; 0 when none).
    """

    t: int
    z_hat: torch.Tensor
    z_meas: torch.Tensor
    z_radius: torch.Tensor
    env: torch.Tensor
    env_radius: torch.Tensor
    env_now: torch.Tensor
    env_now_radius: torch.Tensor
    goal: torch.Tensor
    y: torch.Tensor
    radius: torch.Tensor
    trusted: torch.Tensor | None = None
    degraded: torch.Tensor | None = None
    tube: torch.Tensor | None = None

    def __post_init__(self):
        n, dev = self.z_hat.shape[0], self.z_hat.device
        if self.degraded is None:
            self.degraded = torch.zeros(n, dtype=torch.bool, device=dev)
        if self.tube is None:
            self.tube = torch.zeros(n, dtype=self.z_hat.dtype, device=dev)


def fuse_static(env: torch.Tensor | None, env_radius: torch.Tensor | None, new: torch.Tensor,
                new_radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep, per world and block, the tighter of two certified estimates of a static environment.

    Both balls contain the truth, so the one with the smaller radius is a valid (and better)
    estimate; the fused radius never grows. ``env [N, e]``, ``env_radius [N, B]`` (B blocks of
    e/B columns; ``[N]`` is one block).
    """
    new_radius = new_radius[:, None] if new_radius.ndim == 1 else new_radius
    if env is None:
        return new, new_radius
    take = new_radius < env_radius                                     # [N, B]
    cols = take.repeat_interleave(new.shape[1] // take.shape[1], dim=1)  # [N, e]
    return torch.where(cols, new, env), torch.where(take, new_radius, env_radius)


class ClosedLoop:
    """Measure, estimate and step ``scene`` for every world of an episode.

    Args:
        scene: the scene (its ``num_worlds`` worlds step together).
        model: the learned ``f̂(z, u) -> ż`` the state estimator predicts with.
        process_var: ``[d]`` variance rate of the model's error per learned-state channel (units²/s).
        seed: seeds the measurement noise (identical across methods for paired comparison).
        faults: measurement faults (``bundlewarp.sensors``), applied after the nominal noise.
        steps: the horizon the faults are laid out over (default the scene's protocol horizon).
        monitor: a :class:`~bundlewarp.monitor.FaultMonitor` in the measurement path (``None``:
            every reading trusted). Blocks it does not trust are read with radius +inf; the state
            channels they fed take the monitor's widened or carried reading, or are dead-reckoned
            (``Observation.z_radius`` is then that radius or the tube; the estimator stops fusing
            dead-reckoned channels); ``loop.monitor.record()`` holds detection times and causes.

    After :meth:`reset` and each :meth:`step`: ``x`` the true state ``[N, n]``, ``h`` the true
    margins ``[N, c]``, ``t`` the step index.
    """

    def __init__(self, scene: Scene, model, process_var: torch.Tensor, seed: int,
                 faults: Sequence[Fault] = (), steps: int | None = None, monitor: FaultMonitor | None = None):
        self.scene = scene
        self.steps = scene.spec.horizon if steps is None else int(steps)
        if self.steps < 1:
            raise ValueError(f"steps: got {self.steps}; accepted: >= 1")
        self.model, self.process_var = model, process_var
        self.seed, self.faults = int(seed), tuple(faults)
        self.estimator = ConnectionEstimator(model, scene.spec.dt, process_var=process_var)
        self.monitor = monitor

    def reset(self, episode: Episode) -> Observation:
        """Start every world at ``episode.x0`` with fresh measurement processes; the first reading."""
        scene, spec = self.scene, self.scene.spec
        self.episode = episode
        self.process = MeasurementProcess(scene.sensors, scene.num_worlds, spec.dt, seed=self.seed,
                                          device=scene.device, faults=self.faults,
                                          duration=self.steps * spec.dt)
        self.t = 0
        self.x = episode.x0
        self._env = self._env_radius = None
        self._measure(None)
        self.z_hat = self._z_meas.clone()
        return self.observation()

    def step(self, u: torch.Tensor, restart: torch.Tensor | None = None,
             episode: Episode | None = None) -> Observation:
        """Apply ``u [N, m]`` to the true plant for one control step; the new observation.

        ``restart [N]`` (bool, with ``episode``): those worlds then start ``episode`` (already
        installed in the scene; elsewhere equal to the running one, see
        ``bundlewarp.envs.loop.splice_episode``) from ``episode.x0`` instead, in the same batched
        step (a vector environment's autoreset): their estimates start from this reading and their
        fused environment estimates from this step's reading alone, as :meth:`reset` does."""
        restarting = restart is not None and bool(restart.any())
        if restarting and episode is None:
            raise ValueError("episode: restart needs the episode the restarting worlds start")
        with torch.no_grad():
            x = self.scene.step(self.x, u)
            if restarting:
                self.episode = episode
                x = torch.where(restart[:, None], episode.x0, x)
                self._env_radius = torch.where(restart[:, None], torch.full_like(self._env_radius, math.inf),
                                               self._env_radius)
            self.x = x
            self._measure(u)
            z_hat = self.estimator.update(self.z_hat, u, self._z_meas, self._est_radius)
            self.z_hat = torch.where(restart[:, None], self._z_meas, z_hat) if restarting else z_hat
        self.t += 1
        return self.observation()

    def _measure(self, u: torch.Tensor | None) -> None:
        """Read the sensors (``u``: the control applied since the last reading, ``None`` at reset)."""
        scene = self.scene
        n, nb, dev = self.x.shape[0], len(scene.sensors.blocks), self.x.device
        with torch.no_grad():
            y, radius = self.process.measure(self.x)
            z_meas, z_radius = scene.state_measurement(y, radius)
            if self.monitor is None:
                self._trusted = torch.ones(n, nb, dtype=torch.bool, device=dev)
                self._degraded = torch.zeros(n, dtype=torch.bool, device=dev)
                self._tube = torch.zeros(n, dtype=z_meas.dtype, device=dev)
                self._est_radius = scene.estimator_radius(z_radius)
                read = radius
            else:
                mon = self.monitor
                if u is None:
                    mon.reset(y, radius, self.process.stamp, scene.spec.dt, self.steps)
                iso = mon.detect(y, radius, self.process.stamp, z_meas, z_radius, u, self._env, self._env_radius)
                read = torch.where(scene.sensors.expand(iso), torch.full_like(radius, math.inf), radius)
                z_iso, r_iso = scene.state_measurement(y, read)
                z_meas, z_radius, lost, self._tube = mon.dead_reckon(z_iso, r_iso, u)
                self._est_radius = torch.where(lost, torch.full_like(z_radius, math.inf),
                                               scene.estimator_radius(torch.minimum(z_radius, mon.noise_radius)))
                self._trusted, self._degraded = ~iso, mon.degraded
            self._y, self._radius = y, radius
            self._z_meas, self._z_radius = z_meas, z_radius
            env_now, r_now = scene.environment_estimate(y, read, z_meas)
            r_now = r_now[:, None] if r_now.ndim == 1 else r_now
            self._env_now, self._env_now_radius = env_now, torch.nan_to_num(r_now, nan=math.inf, posinf=math.inf)
            self._env, self._env_radius = fuse_static(self._env, self._env_radius, env_now, self._env_now_radius)
            self.h = scene.constraints(self.x)

    def observation(self) -> Observation:
        """The current :class:`Observation` (no true state in it)."""
        return Observation(t=self.t, z_hat=self.z_hat, z_meas=self._z_meas, z_radius=self._z_radius,
                           env=self._env, env_radius=self._env_radius, env_now=self._env_now,
                           env_now_radius=self._env_now_radius, goal=self.episode.goal,
                           y=self._y, radius=self._radius, trusted=self._trusted,
                           degraded=self._degraded, tube=self._tube)
