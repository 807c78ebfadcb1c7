"""Violating trials, SR, CSR and fallback share per method under a fault, on one fixed model folder
(issue 12's widened level: a live sensor that is noisier or later than stated).

    python benchmarks/bench_monitor_levels.py SCENE TRIALS FAULT[,FAULT...] METHOD[,METHOD...] MODEL_DIR

Seed 0, quick scale, the protocol horizon, true state; the learned model from MODEL_DIR (collected
and trained there if missing, then reused: a ``bundlewarp run`` retrains whenever a source file
changes, so runs before and after a change can only share a model this way). ``none`` is the
fault-free run. One JSON line per fault and method: violating trials and the constraints they broke,
SR, CSR, the smallest true margin, the share of steps on the fallback, false-alarm worlds (fault-free
runs with the monitor), the median detection latency (s, over the detected faulted worlds), seconds.
"""
import json, os, sys, time
import torch
from bundlewarp.experiments.runner import RunConfig, _stage_data, _stage_model
from bundlewarp.experiments.episode import run_episode, FilterSettings
from bundlewarp.experiments.methods import get_method
from bundlewarp.metrics import monitor_metrics
from bundlewarp.policies import make_policy
from bundlewarp.scenes import make
from bundlewarp.sensors import parse_fault

torch.set_num_threads(1)
scene_name, trials = sys.argv[1], int(sys.argv[2])
faults, methods, model_dir = sys.argv[3].split(","), sys.argv[4].split(","), sys.argv[5]
cfg = RunConfig(scene=scene_name, methods=tuple(methods), scale="quick", seed=0, trials=trials)
sizes = cfg.sizes()
os.makedirs(model_dir, exist_ok=True)
data = _stage_data(cfg, model_dir)
scene = make(scene_name, trials, "cpu", seed=0, **sizes["scene_params"])
model, process_var, model_error, innovation_error = _stage_model(cfg, model_dir, data, "bundle", scene)
steps = sizes.get("horizon") or scene.spec.horizon
for fault in faults:
    for name in methods:
        episode = scene.reset(cfg.seed)
        policy = make_policy(cfg.nominal_policy(), scene, episode, model_error=model_error)
        t0 = time.time()
        rec = run_episode(scene, episode, get_method(name), model, process_var, seed=cfg.seed + 2000,
                          faults=[] if fault == "none" else [parse_fault(fault)],
                          settings=FilterSettings(*cfg.gains()), steps=steps, progress=False,
                          model_error=model_error, policy=policy, innovation_error=innovation_error)
        h = rec["h"][1:]                                                   # [T, N, c]
        broke = h.amin(0) < 0                                              # [N, c]
        first = rec.get("monitor_first_detection")
        latency = None
        if first is not None:
            lat = monitor_metrics(first, rec["fault_onset"], rec["fallback"], scene.spec.dt)["detect_latency"]
            lat = lat[~torch.isnan(lat)]
            latency = round(float(lat.median()), 4) if lat.numel() else None
        print(json.dumps({
            "scene": scene_name, "trials": trials, "fault": fault, "method": name, "steps": steps,
            "violating": int(broke.any(1).sum()),
            "violated": {scene.spec.constraint_names[c]: int(broke[:, c].sum()) for c in range(h.shape[2]) if broke[:, c].any()},
            "SR": float(scene.success(rec).float().mean()), "CSR": float((h.amin(2) >= 0).float().mean()),
            "min_margin": float(h.min()), "fallback": float(rec["fallback"].float().mean()),
            "false_alarm_worlds": int((first >= 0).any(1).sum()) if first is not None and fault == "none" else None,
            "detect_latency_median_s": latency,
            "seconds": round(time.time() - t0)}), flush=True)
