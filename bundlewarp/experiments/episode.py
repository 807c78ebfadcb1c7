"""The loop every episode runs (../shared/DESIGN.md):

    x (true) --h, faults--> y, δ̂ --estimator--> ẑ --nominal controller--> u_nom
    y, δ̂, f̂ --mCBF rows--> A u >= l --SafetyFilter--> u --scene.step--> x'

Controllers see only measurements; the record keeps the true states for the metrics.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Sequence

import torch

from ..bundle import ConnectionEstimator
from ..filter import SafetyFilter
from ..mcbf import barrier_rows
from ..scenes.base import Episode, Scene
from ..sensors import Fault, MeasurementProcess
from .methods import Method


@dataclass(frozen=True)
class FilterSettings:
    """HOCBF gains (1/s) and the QP backend."""

    alpha1: float = 4.0
    alpha2: float = 4.0
    backend: str = "auto"


def fuse_static(env: torch.Tensor | None, env_radius: torch.Tensor | None, new: torch.Tensor,
                new_radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep, per world, the tighter of two certified estimates of a static environment.

    Both balls contain the truth, so the one with the smaller radius is a valid (and better)
    estimate; the fused radius never grows. ``env [N, e]``, ``env_radius [N]``.
    """
    if env is None:
        return new, new_radius
    take = new_radius < env_radius
    return torch.where(take.unsqueeze(1), new, env), torch.where(take, new_radius, env_radius)


def run_episode(scene: Scene, episode: Episode, method: Method, model, process_var: torch.Tensor,
                seed: int, faults: Sequence[Fault] = (), settings: FilterSettings = FilterSettings(),
                steps: int | None = None, progress: bool = True,
                model_error: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Run ``method`` on every world of ``episode`` for ``steps`` (default the protocol horizon).

    Args:
        model: the learned ``f̂(z, u) -> ż`` used by the estimator and (if filtering) the barrier.
        process_var: ``[d]`` variance rate of the model's error per learned-state channel, for the
            estimator gain (units² / s).
        seed: seeds the measurement noise, identical across methods for paired comparison.
        model_error: ``[d]`` bound on the model's error per learned-state channel, used by the
            measurement-aware filter (see :func:`bundlewarp.mcbf.barrier_rows`).

    The obstacle is static, so the environment estimate is fused over time with
    :func:`fuse_static` (its certified radius never grows).

    Returns the record: ``x [T+1, N, n]`` true states, ``z_hat [T+1, N, d]`` estimates,
    ``u_nom, u [T, N, m]``, ``status [T, N]`` (filter status, −1 where no filter ran),
    ``slack [T, N]``, ``margin [T, N, c]`` (measurement margin used), ``h [T+1, N, c]``.
    """
    spec, dev = scene.spec, scene.device
    steps = spec.horizon if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps: got {steps}; accepted: >= 1")
    n = scene.num_worlds
    u_min = torch.tensor(spec.control_min, device=dev)
    u_max = torch.tensor(spec.control_max, device=dev)
    scale = None if spec.control_scale is None else torch.tensor(spec.control_scale, device=dev)
    process = MeasurementProcess(scene.sensors, n, spec.dt, seed=seed, device=dev, faults=faults,
                                 duration=steps * spec.dt)
    estimator = ConnectionEstimator(model, spec.dt, process_var=process_var)
    filt = SafetyFilter(backend=settings.backend) if method.filter else None

    x = episode.x0
    y, radius = process.measure(x)
    z_meas, z_radius = scene.state_measurement(y, radius)
    z_hat = z_meas.clone()
    env, env_radius = None, None
    xs, zs, hs, u_noms, us, statuses, slacks, margins = [x], [z_hat], [scene.constraints(x)], [], [], [], [], []
    report_every = max(steps // 5, 1)
    for t in range(steps):
        with torch.no_grad():
            u_nom = torch.clamp(scene.nominal_controller(z_hat, episode), u_min, u_max)
        if filt is not None:
            aware = method.measurement_aware
            if aware:
                env, env_radius = fuse_static(env, env_radius, *scene.environment_estimate(y, radius, z_meas))
            else:  # measurement-blind: each reading is taken as exact
                env, env_radius = scene.environment_estimate(y, radius, z_meas)
            rows = barrier_rows(scene.barrier, model, z_meas, env, u_nom, spec.config_dim, spec.relative_degree,
                                alpha1=settings.alpha1, alpha2=settings.alpha2,
                                z_radius=z_radius if aware else None, env_radius=env_radius if aware else None,
                                model_error=model_error if aware else None)
            u, info = filt.solve(u_nom, rows.A, rows.l, u_min, u_max, scale=scale)
            statuses.append(info.status.to(torch.int8))
            slacks.append(info.slack.float())
            margins.append(rows.margin)
        else:
            u = u_nom
            statuses.append(torch.full((n,), -1, dtype=torch.int8, device=dev))
            slacks.append(torch.zeros(n, device=dev))
            margins.append(torch.zeros(n, len(spec.constraint_names), device=dev))
        with torch.no_grad():
            x = scene.step(x, u)
            y, radius = process.measure(x)
            z_meas, z_radius = scene.state_measurement(y, radius)
            z_hat = estimator.update(z_hat, u, z_meas, scene.estimator_radius(z_radius))
            hs.append(scene.constraints(x))
        xs.append(x)
        zs.append(z_hat)
        u_noms.append(u_nom)
        us.append(u.detach())
        if progress and (t + 1) % report_every == 0:
            print(f"  {spec.name}/{method.name}: step {t + 1}/{steps}", file=sys.stderr, flush=True)
    return {"x": torch.stack(xs), "h": torch.stack(hs), "z_hat": torch.stack(zs), "u_nom": torch.stack(u_noms), "u": torch.stack(us),
            "status": torch.stack(statuses), "slack": torch.stack(slacks), "margin": torch.stack(margins)}
