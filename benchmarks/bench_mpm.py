"""MPM speed: forward time per substep and backward time per 5e-4 s MPM step at paper scale
(3 584 particles, grid dx = 1/64 m, 44x44x16 window per world), one world and batched, printed
beside the paper simulator's figure measured on this machine (Genesis 1.4.5: 7.4 ms per substep
forward, ~0.45 s per 5e-4 s step backward; ../shared/PLATFORM.md). Wall and process CPU time
are both reported: Warp CPU kernels run single-threaded in this process, so CPU time is the
compute cost when other jobs share the cores (wall time then includes waiting). Genesis is not
run by this script (not installed on this machine, and its worm set-up is not scripted here): the
reference is the recorded figure, marked as such.

Usage: python benchmarks/bench_mpm.py [--quick] [--out FILE]
"""

from __future__ import annotations

import importlib.util
import time

import torch

from benchlib import row, script_main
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


def run(quick: bool = False) -> list[dict]:
    """``bundlewarp bench`` rows: our substep forward (process CPU time per world; wall time in the
    extras) and our backward per 5e-4 s step beside Genesis's figures. Genesis is not run here
    (its worm set-up is not scripted in this repository): the rows say so (``reference_measured``
    false) whether or not it is installed. Quick: one world, one step; else 1 and 4 worlds, 4 steps."""
    worlds, steps = ((1,), 1) if quick else ((1, 4), 4)
    source = {"reference_source": GENESIS["source"], "genesis_installed": importlib.util.find_spec("genesis") is not None}
    rows = []
    for n in worlds:
        r = bench(n, steps)
        case = f"worm paper scale, {r['particles_per_world']} particles, N={n}"
        rows.append(row("mpm", case, "MLS-MPM substep forward (CPU time)", 1e-3 * r["forward_cpu_ms_per_substep_per_world"],
                        "per substep per world", "Genesis 1.4.5 substep", 1e-3 * GENESIS["forward_ms_per_substep"], False,
                        wall_s=1e-3 * r["forward_ms_per_substep_per_world"], **source))
        rows.append(row("mpm", case, "MLS-MPM backward (tape)", r["backward_s_per_step"], "per 5e-4 s step",
                        "Genesis 1.4.5 backward", GENESIS["backward_s_per_step"], False, **source))
    return rows


if __name__ == "__main__":
    raise SystemExit(script_main("bench_mpm", run, __doc__, "one world, one step (a smoke run)", reference=GENESIS))
