"""Franka step speed: our Newton Featherstone scene (``FrankaScene.step``, dt 1e-2 s = 4 substeps
of 2.5 ms) at 1, 16, 64 and 256 worlds, forward only and forward + backward (a 20-step tape
rollout), beside MuJoCo's own C step (``mujoco.mj_step``, CPU) on the same MJCF, in one run.

MuJoCo reference per row: ``mujoco_loop_ms`` = one MuJoCo world stepped for the same simulated
time (4 steps of 2.5 ms per control step) times N, i.e. MuJoCo looped over N worlds serially.
Ratios ``*_vs_mujoco`` = our time / MuJoCo's (below 1: faster). Prints JSON and writes
``benchmarks/results/bench_franka.json``.

    python benchmarks/bench_franka.py [--worlds 1 16 64 256] [--steps 20]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import mujoco
import numpy as np
import torch

from bundlewarp.atomic import write_atomic
from bundlewarp.scenes.franka import FrankaScene, panda_mjcf_path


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    if args.steps < 1 or min(args.worlds) < 1:
        raise ValueError("--steps and --worlds: accepted: >= 1")
    probe = FrankaScene(1, seed=0)
    mj_ms = _mujoco_ms_per_control_step(probe.substeps, probe.physics_dt)
    rows = []
    for n in args.worlds:
        r = _bench_scene(n, args.steps)
        loop = mj_ms * n
        rows.append({"worlds": n, **{k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()},
                     "steps_per_s_fwd": round(n / (r["fwd_ms"] * 1e-3), 1),
                     "steps_per_s_fwd_bwd": round(n / (r["fwd_bwd_ms"] * 1e-3), 1),
                     "mujoco_loop_ms": round(loop, 4),
                     "fwd_vs_mujoco": round(r["fwd_ms"] / loop, 3),
                     "fwd_bwd_vs_mujoco": round(r["fwd_bwd_ms"] / loop, 3)})
    result = {"benchmark": "bench_franka", "unit": "ms per control step (dt 1e-2 s) for all N worlds",
              "reference": "MuJoCo C mj_step on the same MJCF (CPU), one world, looped N times",
              "mujoco_single_world_ms": round(mj_ms, 4),
              "mujoco_version": mujoco.__version__, "torch_threads": torch.get_num_threads(),
              "machine": platform.platform(), "rows": rows}
    text = json.dumps(result, indent=2)
    print(text)
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_franka.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    write_atomic(out, lambda f: f.write(text + "\n"))


if __name__ == "__main__":
    main()
