"""MPM speed: forward time per substep and backward time per 5e-4 s MPM step at paper scale
(3 584 particles, grid dx = 1/64 m, 44x44x16 window per world), one world and batched, printed
beside the paper simulator's figure measured on this machine (Genesis 1.4.5: 7.4 ms per substep
forward, ~0.45 s per 5e-4 s step backward; ../shared/PLATFORM.md). Wall and process CPU time
are both reported: Warp CPU kernels run single-threaded in this process, so CPU time is the
compute cost when other jobs share the cores (wall time then includes waiting). If ``genesis`` is importable it
is not run here (not installed on this machine); the reference is the measured figure.

Usage: python benchmarks/bench_mpm.py [--worlds 1 4] [--steps 4]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import time

import torch

from bundlewarp.scenes.worm import MPM_DT, WormScene, simulate

GENESIS = {"forward_ms_per_substep": 7.4, "backward_s_per_step": 0.45, "particles": 3750,
           "source": "Genesis 1.4.5, measured on this CPU (PLATFORM.md)"}


def bench(worlds: int, steps: int) -> dict:
    scene = WormScene(worlds, resolution="paper", control_dt=steps * MPM_DT, checkpoint_every=steps,
                      muscle_layout="paper4")  # the paper's four groups, as Genesis
    x = scene.rest_state(torch.zeros(worlds, 2), torch.zeros(worlds))
    _, _, pos, vel, C, F = scene.unpack(x)
    acts = torch.full((steps, worlds, 4), 0.5)
    simulate(scene, pos, vel, C, F, acts[:1])  # warm-up (compile, allocations)
    with torch.no_grad():
        t0, c0 = time.perf_counter(), time.process_time()
        simulate(scene, pos, vel, C, F, acts)
        fwd, fwd_cpu = time.perf_counter() - t0, time.process_time() - c0
    a = acts.clone().requires_grad_(True)
    t0 = time.perf_counter()
    p, *_ = simulate(scene, pos, vel, C, F, a)
    p.sum().backward()
    fb = time.perf_counter() - t0
    sub = steps * scene.substeps
    return {"worlds": worlds, "particles_per_world": scene.num_particles, "dx": 1 / 64,
            "substeps_per_step": scene.substeps, "forward_ms_per_substep": 1e3 * fwd / sub,
            "forward_ms_per_substep_per_world": 1e3 * fwd / sub / worlds,
            "forward_cpu_ms_per_substep_per_world": 1e3 * fwd_cpu / sub / worlds,
            "speedup_forward_cpu_time_vs_genesis": GENESIS["forward_ms_per_substep"] / (1e3 * fwd_cpu / sub / worlds),
            "backward_s_per_step": (fb - fwd) / steps, "forward_plus_backward_s_per_step": fb / steps,
            "speedup_forward_vs_genesis": GENESIS["forward_ms_per_substep"] / (1e3 * fwd / sub / worlds)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--steps", type=int, default=4)
    args = ap.parse_args()
    rows = [bench(n, args.steps) for n in args.worlds]
    out = {"ours": rows, "reference": GENESIS,
           "genesis_installed": importlib.util.find_spec("genesis") is not None}
    print(json.dumps(out, indent=2))
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results", "bench_mpm.json"), "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
