"""Detection latency and false alarms of the fault monitor (issue 12), mcbf with the monitor.

    python benchmarks/bench_monitor.py SCENE TRIALS FAULT[,FAULT...] [MODEL_DIR] [detail]

Seed 0, quick scale, true state; the run's learned model from MODEL_DIR (default
``runs/models/<model_id>``, collected and trained there if missing). Per fault (``none`` for a
fault-free run): worlds with a detection after the fault's onset, the median and largest latency
(first detection of a faulted block minus its onset step, samples), false alarms (a block flagged
before its own fault, or at all without one), the detectors that fired first, violating worlds and
the share of steps in the fallback; with ``detail`` each violating world's onset, detection,
fallback start and first violation. A detection study, not a speed benchmark: it has no
reference to run beside it, so ``bundlewarp bench`` does not run it (no ``run``).
"""
import math
import os
import sys
import time

import torch

from bundlewarp.experiments.runner import RunConfig, learned_model
from bundlewarp.experiments.episode import run_episode, FilterSettings
from bundlewarp.experiments.methods import get_method
from bundlewarp.policies import make_policy
from bundlewarp.scenes import make
from bundlewarp.sensors import parse_fault


def main(argv=None) -> int:
    """The study (module docstring); ``argv`` as on the command line (default ``sys.argv[1:]``)."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 3:
        raise SystemExit(__doc__)
    torch.set_num_threads(1)
    scene_name, trials = argv[0], int(argv[1])
    faults = argv[2].split(",")
    cfg = RunConfig(scene=scene_name, methods=("mcbf",), scale="quick", seed=0)
    sizes = cfg.sizes()
    scene = make(scene_name, trials, "cpu", seed=0, **sizes["scene_params"])
    model_dir = argv[3] if len(argv) > 3 and argv[3] != "detail" else os.path.join("runs", "models", cfg.model_id())
    os.makedirs(model_dir, exist_ok=True)
    model, process_var, model_error = learned_model(cfg, model_dir, scene)
    steps = sizes.get("horizon") or scene.spec.horizon
    method = get_method("mcbf")
    for fault in faults:
        episode = scene.reset(cfg.seed + 1000)
        policy = make_policy(cfg.nominal_policy(), scene, episode, model_error=model_error)
        t0 = time.time()
        fl = [] if fault == "none" else [parse_fault(fault)]
        rec = run_episode(scene, episode, method, model, process_var, seed=cfg.seed + 2000, faults=fl,
                          settings=FilterSettings(*cfg.gains()), steps=steps, progress=False, model_error=model_error, policy=policy)
        first = rec["monitor_first_detection"]               # [N, B]
        onset = rec["fault_onset"]                            # [N, B] s (inf none)
        dt = scene.spec.dt
        onset_step = torch.where(torch.isfinite(onset), torch.ceil(onset / dt - 1e-6), torch.full_like(onset, math.inf))
        det = first >= 0
        fa = det & (first < onset_step)                      # flagged before its fault
        lat = torch.where(det & ~fa & torch.isfinite(onset_step), first - onset_step, torch.full_like(onset, math.nan))
        # per world: first detection among the faulted blocks after onset
        world_lat = torch.nan_to_num(lat, nan=math.inf).min(1).values
        found = torch.isfinite(world_lat)
        viol = (rec["h"][1:].amin(dim=(0, 2)) < 0)
        causes = torch.bincount(rec["monitor_cause"][det].long(), minlength=5).tolist()
        print(f"{scene_name} {fault}: N={trials} steps={steps} detected worlds {int(found.sum())}/{trials}, "
              f"median latency {world_lat[found].median().item() if found.any() else float('nan'):.0f} samples "
              f"(max {world_lat[found].max().item() if found.any() else float('nan'):.0f}), false-alarm worlds {int(fa.any(1).sum())}, "
              f"false-alarm blocks {int(fa.sum())}, causes[stuck,range,innov,stale]={causes[1:]}, violating worlds {int(viol.sum())}, "
              f"fallback share {rec['fallback'].float().mean().item():.3f}, {time.time() - t0:.0f}s", flush=True)
        if argv[-1] == "detail":
            h = rec["h"][1:]                                   # [T, N, c]
            for w in viol.nonzero()[:, 0].tolist():
                tv = int((h[:, w].amin(1) < 0).float().argmax()) + 1
                c = int(h[:, w].amin(0).argmin())
                fb = rec["fallback"][:, w]
                print(f"  world {w}: onset step {float(onset_step[w].min()):.0f}, detected {int(first[w][first[w] >= 0].min()) if det[w].any() else -1}, "
                      f"fallback from {int(fb.float().argmax()) if fb.any() else -1}, first violation step {tv} "
                      f"constraint {scene.spec.constraint_names[c]} min {float(h[:, w, c].min()):.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
