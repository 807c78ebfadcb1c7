"""Data collection: excite a scene in many worlds and record what its sensors say.

The learner only ever sees measurements: the record holds the learned state as read from the
sensors (``z_meas``), the per-component radius bound of that reading (``z_radius``) and the applied
controls. No physical constant of the scene is read.
"""

from __future__ import annotations

import os

import torch

from ..atomic import read_or_discard, write_torch_atomic
from ..progress import progress as progress_bar, say
from ..scenes.base import Scene
from ..sensors import MeasurementProcess


#: File names: a run's collection state while it is under way (``checkpoint`` argument).
PARTIAL_NAME = "data.partial.pt"


def collect_transitions(scene: Scene, steps: int, seed: int, excitation: float = 0.5,
                        correlation_time: float = 1.0, feedback: float = 1.0,
                        progress: bool = True, checkpoint: str | os.PathLike | None = None,
                        chunk: int | None = None) -> dict[str, torch.Tensor]:
    """Roll the scene's nominal controller with exploratory noise and record measurements.

    The applied control is ``clip(feedback · u_nom(z_meas) + e)`` where ``e`` is an Ornstein–Uhlenbeck process
    per channel with stationary standard deviation ``excitation × (u_max − u_min) / 2`` and
    correlation time ``correlation_time`` seconds, so the data cover the input range, not only the
    nominal controller's manifold. ``feedback`` in [0, 1] weakens the nominal controller: under
    strong state feedback the control is nearly a function of the state, and a plant with lag then
    looks, to a static model, as if its input gain were smaller than it is (the fit splits the
    response between u and the state); weaker feedback keeps the input identifiable. The world
    count is the scene's ``num_worlds``.

    ``progress``: a bar over the steps (:mod:`bundlewarp.progress`). ``checkpoint``: a file that
    every ``chunk`` steps (default a tenth of ``steps``) receives, atomically, the collection so far
    and every random stream's state; a call with the same arguments resumes from it and returns
    exactly what an uninterrupted call returns (the caller removes the file once the result is
    kept). An unreadable file is named on stderr, moved to ``<file>.corrupt`` and collection starts
    over; one written with other arguments is refused (ValueError).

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
    chunk = max(steps // 10, 1) if chunk is None else chunk
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk: got {chunk!r}; accepted: None or an int >= 1 (steps between checkpoints)")
    spec, dev, n = scene.spec, scene.device, scene.num_worlds
    meta = {"scene": spec.name, "num_worlds": n, "steps": int(steps), "seed": int(seed),
            "excitation": float(excitation), "correlation_time": float(correlation_time),
            "feedback": float(feedback)}
    episode = scene.reset(seed)
    process = MeasurementProcess(scene.sensors, n, spec.dt, seed=seed + 1, device=dev, duration=steps * spec.dt)
    u_min = torch.tensor(spec.control_min, device=dev)
    u_max = torch.tensor(spec.control_max, device=dev)
    sigma = excitation * (u_max - u_min) / 2.0
    decay = float(torch.exp(torch.tensor(-spec.dt / correlation_time)))
    gen = torch.Generator(device=dev).manual_seed(seed + 2)
    noise = sigma * torch.randn(n, spec.control_dim, generator=gen, device=dev)

    saved = None if checkpoint is None else read_or_discard(checkpoint, lambda f: torch.load(f, map_location=dev))
    if saved is not None:
        if saved["meta"] != meta:
            raise ValueError(f"checkpoint: {checkpoint} was written by a collection with {saved['meta']}; this "
                             f"one has {meta}. Accepted: the same arguments, or no file there.")
        x, noise, start = saved["x"], saved["noise"], saved["t"]
        zs, zrs, us = (list(saved[k].unbind(0)) for k in ("z_meas", "z_radius", "u"))
        gen.set_state(saved["generator"])
        _restore_process(process, saved["process"])
        z = zs[-1]
        if progress:
            say(f"[data] resuming {checkpoint} at step {start}/{steps}")
    else:
        x, start = episode.x0, 0
        y, radius = process.measure(x)
        z, zr = scene.state_measurement(y, radius)
        zs, zrs, us = [z], [zr], []
    with torch.no_grad(), progress_bar(steps, f"collect {spec.name}", unit="step", initial=start,
                                       enabled=progress) as bar:
        for t in range(start, steps):
            u = torch.clamp(feedback * scene.nominal_controller(z, episode) + noise, u_min, u_max)
            x = scene.step(x, u)
            y, radius = process.measure(x)
            z, zr = scene.state_measurement(y, radius)
            zs.append(z)
            zrs.append(zr)
            us.append(u)
            noise = decay * noise + (1.0 - decay**2) ** 0.5 * sigma * torch.randn(
                n, spec.control_dim, generator=gen, device=dev)
            bar.update()
            if checkpoint is not None and (t + 1) % chunk == 0 and t + 1 < steps:
                write_torch_atomic(checkpoint, {"meta": meta, "t": t + 1, "x": x, "noise": noise,
                                                "generator": gen.get_state(), "process": _process_state(process),
                                                "z_meas": torch.stack(zs), "z_radius": torch.stack(zrs),
                                                "u": torch.stack(us)})
    if not torch.isfinite(torch.stack(zs)).all():
        raise FloatingPointError(f"collect_transitions: the {spec.name} scene produced non-finite states")
    return {"z_meas": torch.stack(zs), "z_radius": torch.stack(zrs), "u": torch.stack(us),
            "dt": torch.tensor(spec.dt)}


def _process_state(process: MeasurementProcess) -> dict:
    """What a fault-free :class:`MeasurementProcess` carries from one step to the next."""
    return {"generator": process.generator.get_state(), "step_count": process.step_count,
            "calibrated": process.calibrated, "stamp": process.stamp}


def _restore_process(process: MeasurementProcess, state: dict) -> None:
    process.generator.set_state(state["generator"])
    process.step_count, process.calibrated, process.stamp = state["step_count"], state["calibrated"], state["stamp"]
