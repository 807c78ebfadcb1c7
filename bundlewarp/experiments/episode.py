"""One batch of trials of a method: the closed loop (``bundlewarp.loop``) driven by a nominal
policy and the method's safety layer, recorded for the metrics.

    x (true) --h, faults--> y, δ̂ --estimator--> ẑ --policy--> u_nom --safety layer--> u --> x'

Controllers see only observations; the record keeps the true states for the metrics.
"""

from __future__ import annotations

from typing import Sequence

import torch

from ..loop import ClosedLoop
from ..monitor import FaultMonitor
from ..policies import Policy, StraightPolicy
from ..progress import progress as progress_bar
from ..safety import FallbackLayer, FilterSettings, SafetyLayer
from ..safety.region import OperatingRegion
from ..safety.registry import SafetyContext, make_layer
from ..scenes.base import Episode, Scene
from ..sensors import Failure, Fault
from .methods import Method
from .variants import constant_connection

__all__ = ["FilterSettings", "safety_layer", "run_episode", "fault_onset", "ENV_KEYS"]

#: The observation's environment estimates a record keeps per step (drawn by ``bundlewarp render``).
ENV_KEYS = ("env", "env_radius", "env_now", "env_now_radius")


def fault_onset(loop: ClosedLoop) -> torch.Tensor:
    """``[N, B]`` seconds from which the loop's faults act on each sensor block (``inf``: never).
    A :class:`~bundlewarp.sensors.Failure` strikes the blocks of its channels at its (per-world)
    time; every other fault (noise, bias, drift, delay, dropout) acts from the start."""
    s, n = loop.scene.sensors, loop.scene.num_worlds
    onset = torch.full((n, len(s.blocks)), float("inf"), device=loop.scene.device)
    for f in loop.process.faults:
        if isinstance(f, Failure):
            mask = f.mask if f.mask.ndim == 2 else f.mask.expand(n, -1)
            hit = s.block_any(mask.bool())
            onset = torch.where(hit, torch.minimum(onset, f.when_w.float()[:, None].expand_as(onset)), onset)
        else:
            onset = torch.zeros_like(onset)
    return onset


def safety_layer(scene: Scene, method: Method, model, settings: FilterSettings,
                 model_error: torch.Tensor | None, region: OperatingRegion | None = None,
                 data: dict | None = None) -> SafetyLayer:
    """The safety layer of ``method`` (its ``safety``: a name in ``bundlewarp.safety.registry.LAYERS``
    or a factory), built on ``model`` with the filter ``settings``, the model-error bound and the
    operating ``region`` (the training data; needed by the fixed-bound baselines) and the training
    trajectories ``data`` (needed by the layers that learn from earlier episodes)."""
    return make_layer(method.safety, scene, model, SafetyContext(settings, model_error, region, data))


def run_episode(scene: Scene, episode: Episode, method: Method, model, process_var: torch.Tensor,
                seed: int, faults: Sequence[Fault] = (), settings: FilterSettings = FilterSettings(),
                steps: int | None = None, progress: bool = True,
                model_error: torch.Tensor | None = None, policy: Policy | None = None,
                region: OperatingRegion | None = None,
                innovation_error: torch.Tensor | None = None, data: dict | None = None) -> dict[str, torch.Tensor]:
    """Run ``method`` on every world of ``episode`` for ``steps`` (default the protocol horizon).

    Args:
        model: the learned ``f̂(z, u) -> ż`` used by the estimator and (if filtering) the barrier.
        process_var: ``[d]`` variance rate of the model's error per learned-state channel, for the
            estimator gain (units² / s).
        seed: seeds the measurement noise, identical across methods for paired comparison.
        model_error: ``[d]`` bound on the model's error per learned-state channel, used by the
            measurement-aware filter (see :func:`bundlewarp.mcbf.barrier_rows`).
        policy: the nominal policy (default the scene's straight-line nominal controller).
        region: the operating region (training data) for layers with fixed bounds (robust-cbf, mr-cbf).
        innovation_error: ``[d]`` pointwise error bound for the monitor's innovation test
            (default ``model_error``; see :class:`~bundlewarp.monitor.FaultMonitor`).
        data: the run's training trajectories, for layers that learn from them (struct-cbf, adapt-safe).

    With ``method.monitor`` the loop runs a :class:`~bundlewarp.monitor.FaultMonitor` (on
    ``model`` and ``model_error``, zero if ``None``) and the layer is wrapped in
    :class:`~bundlewarp.safety.FallbackLayer` (the scene's fallback where a degraded world cannot
    be certified).

    Returns the record: ``x [T+1, N, n]`` true states, ``z_hat [T+1, N, d]`` estimates,
    ``u_nom, u [T, N, m]``, ``status [T, N]`` (filter status, −1 where no filter ran),
    ``slack [T, N]``, ``margin [T, N, c]`` (measurement margin used), ``h [T+1, N, c]``,
    ``fallback [T, N]`` bool, ``env, env_now [T+1, N, e]`` and ``env_radius, env_now_radius
    [T+1, N, B]`` (the fused and this step's environment estimates with their certified radii, as
    the layer saw them before each step), ``fault_onset [N, B]`` (s, :func:`fault_onset`), and with the monitor
    its record as ``monitor_<key>`` (``first_detection``, ``cause``, ``isolated_steps`` ``[N, B]``,
    ``degraded_steps [N]``).
    """
    monitor = None
    if method.monitor:  # no bound given: the model is taken as exact, as the filter then takes it
        monitor = FaultMonitor(scene, model, torch.zeros(scene.spec.learn_dim, device=scene.device)
                               if model_error is None else model_error, innovation_error=innovation_error)
    loop = ClosedLoop(scene, model, process_var, seed=seed, faults=faults, steps=steps, monitor=monitor)
    if method.connection == "constant":  # the simple connection (variants); needs the region's radii
        radius = scene.estimator_radius(SafetyContext(region=region).need_region(method.name).max_radius()[None])[0]
        loop.estimator = constant_connection(model, scene.spec.dt, process_var, radius)
    policy = StraightPolicy(scene, episode) if policy is None else policy
    layer = safety_layer(scene, method, model, settings, model_error, region, data)
    if method.monitor:
        layer = FallbackLayer(layer, scene)
    layer.reset(episode)
    obs = loop.reset(episode)
    u_min = torch.tensor(scene.spec.control_min, device=scene.device)
    u_max = torch.tensor(scene.spec.control_max, device=scene.device)
    keys = ("x", "h", "z_hat", "u_nom", "u", "status", "slack", "margin", "fallback") + ENV_KEYS
    rec: dict[str, list] = {k: [] for k in keys}
    rec["x"].append(loop.x)
    rec["h"].append(loop.h)
    rec["z_hat"].append(obs.z_hat)
    for k in ENV_KEYS:
        rec[k].append(getattr(obs, k))
    with progress_bar(loop.steps, f"eval {scene.spec.name}/{method.name}", unit="step", enabled=progress) as bar:
        for t in range(loop.steps):
            with torch.no_grad():
                u_nom = torch.minimum(torch.maximum(policy.act(obs), u_min), u_max)
            u, info = layer.act(obs, u_nom)
            obs = loop.step(u.detach())
            for k, v in (("x", loop.x), ("h", loop.h), ("z_hat", obs.z_hat), ("u_nom", u_nom), ("u", u.detach()),
                         ("status", info.status), ("slack", info.slack), ("margin", info.margin),
                         ("fallback", info.fallback)) + tuple((k, getattr(obs, k)) for k in ENV_KEYS):
                rec[k].append(v)
            bar.update()
    out = {k: torch.stack(v) for k, v in rec.items()}
    out["fault_onset"] = fault_onset(loop)
    if monitor is not None:
        out.update({f"monitor_{k}": v for k, v in monitor.record().items()})
    return out
