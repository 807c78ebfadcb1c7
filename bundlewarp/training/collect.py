"""Data collection: excite a scene in many worlds and record what its sensors say.

The learner only ever sees measurements: the record holds the learned state as read from the
sensors (``z_meas``), the per-component radius bound of that reading (``z_radius``) and the applied
controls. No physical constant of the scene is read.
"""

from __future__ import annotations

import sys

import torch

from ..scenes.base import Scene
from ..sensors import MeasurementProcess


def collect_transitions(scene: Scene, steps: int, seed: int, excitation: float = 0.5,
                        correlation_time: float = 1.0, feedback: float = 1.0,
                        progress: bool = True) -> dict[str, torch.Tensor]:
    """Roll the scene's nominal controller with exploratory noise and record measurements.

    The applied control is ``clip(feedback · u_nom(z_meas) + e)`` where ``e`` is an Ornstein–Uhlenbeck process
    per channel with stationary standard deviation ``excitation × (u_max − u_min) / 2`` and
    correlation time ``correlation_time`` seconds, so the data cover the input range, not only the
    nominal controller's manifold. ``feedback`` in [0, 1] weakens the nominal controller: under
    strong state feedback the control is nearly a function of the state, and a plant with lag then
    looks, to a static model, as if its input gain were smaller than it is (the fit splits the
    response between u and the state); weaker feedback keeps the input identifiable. The world
    count is the scene's ``num_worlds``.

    Returns ``{"z_meas": [T+1, N, d], "z_radius": [T+1, N, d], "u": [T, N, m]}`` (float32, scene
    device) and ``"dt"`` (a 0-d tensor, seconds).
    """
    if steps < 2:
        raise ValueError(f"steps: got {steps}; accepted: >= 2")
    if not (0.0 <= excitation <= 2.0):
        raise ValueError(f"excitation: got {excitation}; accepted: 0..2 (fraction of the half input range)")
    if not (0.0 <= feedback <= 1.0):
        raise ValueError(f"feedback: got {feedback}; accepted: 0..1 (weight of the nominal controller)")
    if not (correlation_time > 0.0):
        raise ValueError(f"correlation_time: got {correlation_time}; accepted: > 0 seconds")
    spec, dev, n = scene.spec, scene.device, scene.num_worlds
    episode = scene.reset(seed)
    process = MeasurementProcess(scene.sensors, n, spec.dt, seed=seed + 1, device=dev, duration=steps * spec.dt)
    u_min = torch.tensor(spec.control_min, device=dev)
    u_max = torch.tensor(spec.control_max, device=dev)
    sigma = excitation * (u_max - u_min) / 2.0
    decay = float(torch.exp(torch.tensor(-spec.dt / correlation_time)))
    gen = torch.Generator(device=dev).manual_seed(seed + 2)
    noise = sigma * torch.randn(n, spec.control_dim, generator=gen, device=dev)

    x = episode.x0
    y, radius = process.measure(x)
    z, zr = scene.state_measurement(y, radius)
    zs, zrs, us = [z], [zr], []
    report_every = max(steps // 10, 1)
    with torch.no_grad():
        for t in range(steps):
            u = torch.clamp(feedback * scene.nominal_controller(z, episode) + noise, u_min, u_max)
            x = scene.step(x, u)
            y, radius = process.measure(x)
            z, zr = scene.state_measurement(y, radius)
            zs.append(z)
            zrs.append(zr)
            us.append(u)
            noise = decay * noise + (1.0 - decay**2) ** 0.5 * sigma * torch.randn(
                n, spec.control_dim, generator=gen, device=dev)
            if progress and (t + 1) % report_every == 0:
                print(f"  collect {spec.name}: step {t + 1}/{steps}", file=sys.stderr, flush=True)
    if not torch.isfinite(torch.stack(zs)).all():
        raise FloatingPointError(f"collect_transitions: the {spec.name} scene produced non-finite states")
    return {"z_meas": torch.stack(zs), "z_radius": torch.stack(zrs), "u": torch.stack(us),
            "dt": torch.tensor(spec.dt)}
