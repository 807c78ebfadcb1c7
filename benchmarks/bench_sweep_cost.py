"""CPU cost per control step of every registry method on one scene, and what that makes the quick
sweep (``bundlewarp reproduce --scale quick``) cost on an idle machine.

    python benchmarks/bench_sweep_cost.py SCENE MODEL_DIR [STEPS] [TRIALS] [METHOD,...]

Seed 0, quick scale, ``TRIALS`` worlds (default: the quick sweep's), ``STEPS`` control steps
(default 30) from the protocol's start, every method of the sweep (or the ``METHOD`` list), the
run built by the sweep's own planner (its horizon and sizes); the learned models from
``MODEL_DIR`` (collected and trained there if missing, then reused). CPU seconds are
``time.process_time`` of this process
(one thread): a loaded machine stretches the wall time far more than the CPU time, so the CPU
figure is the one to scale from. The reference measured in the same process: the scene's bare
``step`` (the plant alone, no sensing, estimation or policy). A layer's one-time cost (its
construction: fits, Lipschitz constants; ``build_cpu_s``) is timed on its own and the episode
then runs on that layer, so the per-step figure holds none of it. One JSON line per method
(``build_cpu_s``, ``cpu_ms_per_step``, ``wall_ms_per_step``, ``x_bare_step``) and a last line
with the sweep's estimate for this scene: Σ over the plan's runs of this scene of its horizon × CPU per step plus the one-time cost of each
of its methods (a faulted run costed as the fault-free one), in CPU minutes.
"""
import json
import os
import sys
import time

import torch

from bundlewarp.experiments import reproduce as rp
from bundlewarp.experiments import episode as episode_module
from bundlewarp.experiments.episode import FilterSettings, run_episode, safety_layer
from bundlewarp.experiments.methods import get_method
from bundlewarp.experiments.runner import RunConfig, _stage_data, _stage_model
from bundlewarp.policies import make_policy
from bundlewarp.progress import warp_to_stderr
from bundlewarp.safety.region import OperatingRegion
from bundlewarp.scenes import make


def plan(scene_name: str, trials: int | None = None, methods: list[str] | None = None
         ) -> tuple[RunConfig, list[RunConfig]]:
    """``(the costed run, the quick sweep's runs of the scene)``: both from the sweep's planner
    (:func:`~bundlewarp.experiments.reproduce.plan_runs`, :meth:`~bundlewarp.experiments.reproduce.Plan.config`),
    so the costed run has the sweep's horizon and sizes; seed 0, ``trials`` worlds (default the
    sweep's), ``methods`` (default every method of the sweep's runs)."""
    sweep = rp.Plan(scale="quick", scenes=(scene_name,))
    configs = rp.plan_runs(rp.experiments(), sweep)
    methods = methods or list(dict.fromkeys(m for c in configs for m in c.methods))
    costed = rp.Plan(scale="quick", scenes=(scene_name,), trials=trials).config(scene_name, 0, methods)
    return costed, configs


def sweep_cpu_seconds(configs: list[RunConfig], per_step: dict[str, float], protocol_horizon: int,
                      once: dict[str, float] | None = None) -> float:
    """Σ over ``configs`` of each run's horizon (steps; its own, else ``protocol_horizon``) × the CPU
    seconds per step ``per_step`` of each of its methods, plus each method's one-time CPU seconds
    ``once`` (a method not costed counts 0)."""
    once = once or {}
    return sum((c.sizes()["horizon"] or protocol_horizon) * per_step.get(m, 0.0) + once.get(m, 0.0)
               for c in configs for m in c.methods)


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    warp_to_stderr()  # stdout carries only the JSON lines
    scene_name, model_dir = argv[0], argv[1]
    steps = int(argv[2]) if len(argv) > 2 else 30
    cfg, configs = plan(scene_name, int(argv[3]) if len(argv) > 3 else None,
                        argv[4].split(",") if len(argv) > 4 else None)
    trials, sizes = cfg.trials, cfg.sizes()
    os.makedirs(model_dir, exist_ok=True)
    data = _stage_data(cfg, model_dir)
    region = OperatingRegion.from_data(data, seed=0)
    scene = make(scene_name, trials, "cpu", seed=0, **sizes["scene_params"])
    episode = scene.reset(0)

    u = torch.zeros(trials, scene.spec.control_dim)
    x = episode.x0
    c0 = time.process_time()
    with torch.no_grad():
        for _ in range(steps):
            x = scene.step(x, u)
    bare = (time.process_time() - c0) / steps
    print(json.dumps({"scene": scene_name, "reference": "scene.step alone", "trials": trials,
                      "cpu_ms_per_step": round(1e3 * bare, 3)}), flush=True)

    models, per_step, once = {}, {}, {}
    settings = FilterSettings(*cfg.gains())
    for name in cfg.methods:
        method = get_method(name)
        try:
            if method.model not in models:
                models[method.model] = _stage_model(cfg, model_dir, data, method.model, scene, tensorboard=False)
            model, process_var, model_error, innovation_error = models[method.model]
            episode = scene.reset(0)
            policy = make_policy(method.policy or cfg.nominal_policy(), scene, episode, model_error=model_error)
            c0 = time.process_time()
            layer = episode_module.safety_layer(scene, method, model, settings, model_error, region, data)
            build = time.process_time() - c0
            episode_module.safety_layer = lambda *args: layer  # the episode runs on the layer just timed
            try:
                t0, c0 = time.time(), time.process_time()
                run_episode(scene, episode, method, model, process_var, seed=2000, settings=settings,
                            steps=steps, progress=False, model_error=model_error, policy=policy, region=region,
                            innovation_error=innovation_error, data=data)
                cpu, wall = (time.process_time() - c0) / steps, (time.time() - t0) / steps
            finally:
                episode_module.safety_layer = safety_layer
        except Exception as err:  # a method that cannot run here is reported, not costed
            print(json.dumps({"method": name, "error": f"{type(err).__name__}: {err}"[:300]}), flush=True)
            continue
        per_step[name], once[name] = cpu, build
        print(json.dumps({"method": name, "build_cpu_s": round(build, 2), "cpu_ms_per_step": round(1e3 * cpu, 2),
                          "wall_ms_per_step": round(1e3 * wall, 2), "x_bare_step": round(cpu / bare, 1)}), flush=True)

    sweep = sweep_cpu_seconds(configs, per_step, scene.spec.horizon, once)
    print(json.dumps({"scene": scene_name, "sweep_runs": len(configs),
                      "horizon": sizes["horizon"] or scene.spec.horizon,
                      "sweep_eval_cpu_min": round(sweep / 60, 1),
                      "not_costed": sorted({m for c in configs for m in c.methods} - set(per_step)),
                      "load_average": os.getloadavg()[0]}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
