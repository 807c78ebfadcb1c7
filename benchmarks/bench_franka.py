"""Franka step speed: our Newton Featherstone scene (``FrankaScene.step``, dt 1e-2 s = 4 substeps
of 2.5 ms) at 1, 16, 64 and 256 worlds, forward only and forward + backward (a 20-step tape
rollout), beside MuJoCo's own C step (``mujoco.mj_step``, CPU) on the same MJCF, in one run.

MuJoCo reference per row: ``mujoco_loop_ms`` = one MuJoCo world stepped for the same simulated
time (4 steps of 2.5 ms per control step) times N, i.e. MuJoCo looped over N worlds serially.
``ratio`` = our time / MuJoCo's (below 1: faster). Prints the table and writes
``benchmarks/results/bench_franka.json``.

    python benchmarks/bench_franka.py [--quick] [--out FILE]
"""

from __future__ import annotations

import time

import numpy as np
import torch

from benchlib import row, script_main
from bundlewarp.scenes.franka import FrankaScene, panda_mjcf_path

try:
    import mujoco
except ImportError:  # the reference is optional: its recorded figure is used instead
    mujoco = None


def _mujoco_ms_per_control_step(substeps: int, physics_dt: float, reps: int = 2000) -> float:
    m = mujoco.MjModel.from_xml_path(panda_mjcf_path())
    m.opt.timestep = physics_dt
    d = mujoco.MjData(m)
    d.qpos[:] = [0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, -0.7853]
    rng = np.random.default_rng(0)
    for _ in range(50):
        mujoco.mj_step(m, d)
    t0 = time.perf_counter()
    for _ in range(reps):
        d.qfrc_applied[:] = rng.normal(size=7)
        for _ in range(substeps):
            mujoco.mj_step(m, d)
    return (time.perf_counter() - t0) / reps * 1e3


def _bench_scene(n: int, steps: int) -> dict:
    scene = FrankaScene(n, seed=0)
    ep = scene.reset(0)
    u = scene.nominal_controller(ep.x0, ep)
    with torch.no_grad():  # warm-up (compiles, allocates)
        scene.step(ep.x0, u)
        t0 = time.perf_counter()
        x = ep.x0
        for _ in range(steps):
            x = scene.step(x, u)
        fwd = (time.perf_counter() - t0) / steps
    uu = u.clone().requires_grad_()
    x = ep.x0
    x = scene.step(x, uu)
    x.sum().backward()  # warm-up of the adjoint kernels
    uu.grad = None
    t0 = time.perf_counter()
    x = ep.x0
    for _ in range(steps):
        x = scene.step(x, uu)
    t1 = time.perf_counter()
    x.sum().backward()
    t2 = time.perf_counter()
    return {"fwd_ms": fwd * 1e3, "tape_fwd_ms": (t1 - t0) / steps * 1e3, "bwd_ms": (t2 - t1) / steps * 1e3,
            "fwd_bwd_ms": (t2 - t0) / steps * 1e3, "substeps": scene.substeps, "physics_dt": scene.physics_dt}


#: MuJoCo's figure when it is not installed: one world, ms per 10-ms control step (4 mj_step of
#: 2.5 ms), measured on this kind of machine (benchmarks/results/bench_franka.json, 2026-12-14).
MUJOCO_RECORDED_MS = 0.037


def run(quick: bool = False) -> list[dict]:
    """``bundlewarp bench`` rows: our Franka step for all N worlds, forward and forward + backward,
    beside MuJoCo looped over the N worlds (measured here when ``mujoco`` is installed, else its
    recorded figure), seconds per control step. Quick: N = 1, 16 and 5 steps; else N = 1, 16, 64,
    256 and 20 steps."""
    worlds, steps = ((1, 16), 5) if quick else ((1, 16, 64, 256), 20)
    probe = FrankaScene(1, seed=0)
    measured = mujoco is not None
    mj_ms = _mujoco_ms_per_control_step(probe.substeps, probe.physics_dt, 200 if quick else 2000) if measured \
        else MUJOCO_RECORDED_MS
    ref = "MuJoCo mj_step, looped over N" if measured else "MuJoCo mj_step, looped over N (recorded)"
    source = {} if measured else {"reference_source": "benchmarks/results/bench_franka.json, 2026-12-14"}
    rows = []
    for n in worlds:
        r = _bench_scene(n, steps)
        loop = mj_ms * n * 1e-3
        case = f"N={n}, dt 10 ms ({r['substeps']} substeps)"
        rows.append(row("franka", case, "FrankaScene.step forward", 1e-3 * r["fwd_ms"], "per control step", ref, loop,
                        measured, **source))
        rows.append(row("franka", case, "FrankaScene.step fwd+bwd (tape)", 1e-3 * r["fwd_bwd_ms"], "per control step",
                        ref + " (forward only)", loop, measured, backward_s=1e-3 * r["bwd_ms"], **source))
    return rows


if __name__ == "__main__":
    raise SystemExit(script_main("bench_franka", run, __doc__, "N = 1, 16 and 5 steps (a smoke run)",
                                 mujoco_version=getattr(mujoco, "__version__", None)))
