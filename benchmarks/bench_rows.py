"""Robust HOCBF barrier rows: the row-stacked path beside the general path, per world-step.

    python benchmarks/bench_rows.py [--quick] [--out benchmarks/results/bench_rows.json]

For the Franka (the scene's barrier: 7 joint-limit rows, the table row and one row per cube through
the screw-Jacobian FK; 14-D state) and the quadrotor (one row per obstacle + the arena rows; 6-D state), it builds the measurement-robust rows
``bundlewarp.mcbf.barrier_rows`` with radii and a model-error bound, on the learned model the
runs use (``NeuralODE`` control-affine with the scene's symmetry, prior and input mask; float32,
untrained weights: the cost does not depend on the weights), at N = 1, 64, 256 worlds. Each path is
timed on the same inputs (median of repeats after one warm-up call); it prints ms per call and
µs per world-step side by side, the speed-up (wall, and thread CPU time: on a shared machine what
a call costs on a core of its own), and the largest difference between the two paths'
rows (float32 here; the tests check 1e-10 in float64), and writes JSON atomically.
"""

from __future__ import annotations

import sys

import torch

from benchlib import row, script_main, timed
from bundlewarp.dynamics import NeuralODE
from bundlewarp.mcbf import barrier_rows
from bundlewarp.scenes import make

WORLDS = (1, 64, 256)


def obstacle_centres(obstacles: torch.Tensor) -> torch.Tensor:
    """``env [N, 3K]`` from ``Episode.obstacles`` ``[N, 4]`` or ``[N, K, 4+]`` (centre first)."""
    return obstacles[..., :3].reshape(obstacles.shape[0], -1)


def franka_case(n_max: int, seed: int = 0):
    from bundlewarp.scenes.franka import DOF, EE_RADIUS, Q_RADIUS, QD_RADIUS  # noqa: F401

    scene = make("franka", n_max, "cpu", seed=seed)
    ep = scene.reset(seed)
    g = torch.Generator().manual_seed(seed)
    z = scene.learn_state(ep.x0).clone()
    z[:, DOF:] = 0.5 * torch.randn(n_max, DOF, generator=g)  # moving, so every term of the rows is live
    env = obstacle_centres(ep.obstacles)
    z_radius = torch.tensor([Q_RADIUS] * DOF + [QD_RADIUS] * DOF).expand(n_max, -1)
    env_radius = torch.full((n_max, env.shape[1] // 3), 0.01)
    tau = torch.tensor(scene.spec.control_max)
    u = 0.3 * tau * (2 * torch.rand(n_max, DOF, generator=g) - 1)
    return scene, z, env, u, z_radius, env_radius


def quadrotor_case(n_max: int, seed: int = 0):
    scene = make("quadrotor", n_max, "cpu", seed=seed)
    ep = scene.reset(seed)
    g = torch.Generator().manual_seed(seed)
    z = scene.learn_state(ep.x0).clone()
    z[:, 3:] = 0.3 * torch.randn(n_max, 3, generator=g)
    env = obstacle_centres(ep.obstacles)
    blocks = env.shape[1] // 3
    z_radius = torch.tensor([0.002] * 3 + [0.01] * 3).expand(n_max, -1)
    env_radius = torch.full((n_max, blocks), 0.01)
    u = 0.5 * torch.randn(n_max, 3, generator=g)
    return scene, z, env, u, z_radius, env_radius


CASES = {"franka": franka_case, "quadrotor": quadrotor_case}


def learned_model(scene) -> NeuralODE:
    spec = scene.spec
    torch.manual_seed(0)
    return NeuralODE(spec.learn_dim, spec.control_dim, invariance=scene.symmetry(), prior=scene.dynamics_prior(),
                     control_affine=True, input_mask=scene.input_structure()).eval()


def bench_scene(name: str, worlds, repeats: int) -> list[dict]:
    scene, z_all, env_all, u_all, zr_all, er_all = CASES[name](max(worlds))
    model = learned_model(scene)
    spec = scene.spec
    a1, a2 = scene.CBF_GAINS.get("alpha1", 4.0), scene.CBF_GAINS.get("alpha2", 4.0)
    model_error = torch.full((spec.learn_dim,), 0.05)
    rows_out = []
    for n in worlds:
        z, env, u, zr, er = (t[:n].contiguous() for t in (z_all, env_all, u_all, zr_all, er_all))

        def call(stacked):
            return lambda: barrier_rows(scene.barrier, model, z, env, u, spec.config_dim, spec.relative_degree,
                                        alpha1=a1, alpha2=a2, z_radius=zr, env_radius=er,
                                        model_error=model_error, stacked=stacked)

        t_gen, c_gen, r_gen = timed(call(False), max(1, repeats // 2) if n > 64 else repeats)
        t_auto, c_auto, r_auto = timed(call(None), repeats)
        scale = max(r_gen.l.abs().max().item(), 1.0)
        r = {"scene": name, "worlds": n, "rows": int(r_gen.l.shape[1]), "state_dim": int(z.shape[1]),
             "general_ms": 1e3 * t_gen, "stacked_ms": 1e3 * t_auto,
             "general_us_per_world": 1e6 * t_gen / n, "stacked_us_per_world": 1e6 * t_auto / n,
             "speedup": t_gen / t_auto, "general_cpu_ms": 1e3 * c_gen, "stacked_cpu_ms": 1e3 * c_auto,
             "speedup_cpu": c_gen / c_auto,
             "max_abs_diff_A": (r_gen.A - r_auto.A).abs().max().item(),
             "max_rel_diff_l": (r_gen.l - r_auto.l).abs().max().item() / scale,
             "max_abs_diff_margin": (r_gen.margin - r_auto.margin).abs().max().item()}
        rows_out.append(r)
        print(f"{name:9s} N={n:4d} c={r['rows']:2d} | general {r['general_ms']:9.1f} ms "
              f"{r['general_us_per_world']:9.0f} µs/world | stacked {r['stacked_ms']:8.1f} ms "
              f"{r['stacked_us_per_world']:8.0f} µs/world | x{r['speedup']:6.1f} (CPU time "
              f"{r['general_cpu_ms']:.1f} -> {r['stacked_cpu_ms']:.1f} ms, x{r['speedup_cpu']:.1f}) | "
              f"|ΔA| {r['max_abs_diff_A']:.1e} |Δl|/|l| {r['max_rel_diff_l']:.1e}", file=sys.stderr, flush=True)
    return rows_out


def run(quick: bool = False) -> list[dict]:
    """``bundlewarp bench`` rows: the row-stacked barrier rows beside the general path (our own
    reference: one autograd pass per row) on the same inputs, seconds per world-step, Franka and
    quadrotor. Quick: N = 1, 16, one repeat; else N = 1, 64, 256, five repeats."""
    torch.set_num_threads(1)
    worlds, repeats = ((1, 16), 1) if quick else (WORLDS, 5)
    rows = []
    for name in CASES:
        for r in bench_scene(name, worlds, repeats):
            rows.append(row("rows", f"{name} N={r['worlds']} c={r['rows']}", "barrier_rows (stacked)",
                            1e-6 * r["stacked_us_per_world"], "per world-step", "barrier_rows (general path)",
                            1e-6 * r["general_us_per_world"], True,
                            ours_cpu_s=1e-3 * r["stacked_cpu_ms"] / r["worlds"],
                            reference_cpu_s=1e-3 * r["general_cpu_ms"] / r["worlds"], max_abs_diff_A=r["max_abs_diff_A"],
                            max_rel_diff_l=r["max_rel_diff_l"], max_abs_diff_margin=r["max_abs_diff_margin"]))
    return rows


if __name__ == "__main__":
    raise SystemExit(script_main("bench_rows", run, __doc__, "worlds 1, 16 and one repeat (a smoke test)",
                                 what="robust HOCBF rows (radii + model error), general path vs row-stacked "
                                      "path, float32, 1 thread"))
