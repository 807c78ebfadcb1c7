"""The ``bundlewarp`` command.

    bundlewarp run quadrotor --method none --method cbf --method mcbf --trials 100 --seed 0
    bundlewarp train-policy quadrotor --scale quick
    bundlewarp list
"""

from __future__ import annotations

import argparse
import json
import sys

from .experiments.methods import METHODS
from .experiments.runner import SCALES, RunConfig, run
from .policies import NOMINALS
from .scenes import REGISTRY


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bundlewarp", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="collect data, train the Neural ODE, run trials per method, report metrics")
    r.add_argument("scene", help=f"one of {sorted(REGISTRY)}")
    r.add_argument("--method", action="append", default=None,
                   help=f"repeatable or comma-separated; one of {sorted(METHODS)} (default: none,cbf,mcbf)")
    r.add_argument("--trials", type=int, default=100, help="trials (worlds, run in one batch)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--scale", default="paper", choices=sorted(SCALES), help="data/training size (protocol unchanged)")
    r.add_argument("--device", default="cpu", help="cpu or cuda")
    r.add_argument("--fault", action="append", default=[], help="e.g. gaussian:0.01, bias:0.02, drift:0.005, delay:0.05, failure:1.0")
    r.add_argument("--horizon", type=int, default=None, help="steps per trial (default: the protocol's)")
    r.add_argument("--model", default="affine", choices=("affine", "general"),
                   help="Neural ODE form: a(z) + B(z) u (affine: exact QP rows) or a general f(z, u)")
    r.add_argument("--nominal", default=None, choices=NOMINALS,
                   help="nominal policy: obstacle-aware guidance, straight at the goal, or a trained SAC policy "
                        "(default: the scene's: guidance for the quadrotor and the Franka, straight otherwise)")
    r.add_argument("--policy", default=None, help="SAC checkpoint file for --nominal sac (bundlewarp train-policy)")
    r.add_argument("--obstacles", type=int, default=None,
                   help="obstacles per trial (quadrotor, franka, worm; default: the protocol's 1)")
    r.add_argument("--out", default="runs", help="folder for run results")
    sub.add_parser("list", help="list scenes and methods")
    tb = sub.add_parser("table", help="one scene's methods over several runs (seeds): mean ± 95 % CI")
    tb.add_argument("runs", nargs="+", help="`bundlewarp run` folders of one scene (one per seed)")
    tb.add_argument("--metrics", default="SR,CSR,MMC,ACM,CS", help="comma-separated metric names")
    t = sub.add_parser("train-policy", help="train a SAC nominal policy inside the closed loop with a safety layer")
    t.add_argument("scene", help=f"one of {sorted(REGISTRY)}")
    t.add_argument("--scale", default="quick", choices=("quick", "paper"),
                   help="worlds, updates and checkpoint spacing (bundlewarp.training.policy.POLICY_SCALES); the "
                        "dynamics model is made at the same scale")
    t.add_argument("--updates", type=int, default=None, help="gradient updates in all (default: the scale's)")
    t.add_argument("--worlds", type=int, default=None, help="parallel worlds (default: the scale's)")
    t.add_argument("--method", default="mcbf", help="safety layer inside the loop: none, cbf, mcbf (default)")
    t.add_argument("--horizon", type=int, default=None, help="control steps per episode (default: the protocol's)")
    t.add_argument("--action-repeat", type=int, default=None, help="control steps per decision (default: ~20 ms)")
    t.add_argument("--model-run", default=None,
                   help="a `bundlewarp run` folder (its shared model folder is used) or a folder with data.pt / "
                        "model-bundle.pt (default: made in the "
                        "policy folder at --scale)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", default="cpu", help="cpu or cuda")
    t.add_argument("--out", default="runs", help="parent folder; results in OUT/policy-SCENE-SCALE-seedK/")
    return p


def _train_policy(args) -> int:
    """``bundlewarp train-policy``: the learned model from the runner's stages, then the trainer."""
    import os

    from .experiments.episode import FilterSettings, safety_layer
    from .experiments.methods import get_method
    from .experiments.runner import learned_model
    from .scenes import make
    from .training.policy import POLICY_SCALES, PolicyTrainConfig, train_policy

    if args.scene not in REGISTRY:
        raise ValueError(f"scene: unknown scene {args.scene!r}; accepted: {sorted(REGISTRY)}")
    method = get_method(args.method)
    sizes = dict(POLICY_SCALES[args.scale])
    for key, value in (("updates", args.updates), ("num_worlds", args.worlds)):
        if value is not None:
            sizes[key] = value
    config = PolicyTrainConfig(**sizes, horizon=args.horizon, action_repeat=args.action_repeat, seed=args.seed)
    config.validate()
    run_cfg = RunConfig(scene=args.scene, methods=(method.name,), seed=args.seed, scale=args.scale, device=args.device)
    run_cfg.validate()
    out = os.path.join(args.out, f"policy-{args.scene}-{args.scale}-seed{args.seed}")
    model_dir = args.model_run or out
    if args.model_run is not None and not os.path.isdir(args.model_run):
        raise ValueError(f"model-run: {args.model_run!r} is not a folder (a `bundlewarp run` result)")
    run_config = os.path.join(model_dir, "config.json")
    if args.model_run is not None and os.path.isfile(run_config):  # a run folder: its shared model folder
        model_dir = json.load(open(run_config)).get("model_folder", model_dir)
    os.makedirs(model_dir, exist_ok=True)
    scene = make(args.scene, config.num_worlds, args.device, seed=args.seed, **run_cfg.sizes()["scene_params"])
    model, process_var, model_error = learned_model(run_cfg, model_dir, scene, method.loss)
    layer = safety_layer(scene, method, model, FilterSettings(*run_cfg.gains()), model_error)
    print(f"policy folder: {out}", file=sys.stderr, flush=True)
    row = train_policy(scene, model, process_var, out, config, model_error=model_error, safety=layer)
    print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
    print(f"policy: {os.path.join(out, 'policy.pt')}  curve: {os.path.join(out, 'learning_curve.csv')}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "train-policy":
        try:
            return _train_policy(args)
        except ValueError as err:
            print(f"bundlewarp: error: {err}", file=sys.stderr)
            return 2
    if args.command == "table":
        from .experiments.compare import seed_table
        try:
            print(seed_table(args.runs, tuple(x for x in args.metrics.split(",") if x)))
        except ValueError as err:
            print(f"bundlewarp: error: {err}", file=sys.stderr)
            return 2
        return 0
    if args.command == "list":
        print("scenes: " + ", ".join(sorted(REGISTRY)))
        for m in METHODS.values():
            where = "all scenes" if m.scenes is None else ", ".join(m.scenes)
            print(f"method {m.name:14s} [{where}] {m.description}")
        return 0
    methods = tuple(x for item in (args.method or ["none,cbf,mcbf"]) for x in item.split(",") if x)
    cfg = RunConfig(scene=args.scene, methods=methods, trials=args.trials, seed=args.seed, scale=args.scale,
                    device=args.device, faults=tuple(args.fault), horizon=args.horizon,
                    control_affine=args.model == "affine", nominal=args.nominal, policy_checkpoint=args.policy,
                    scene_params={} if args.obstacles is None else {"obstacles": args.obstacles})
    try:
        if args.scene not in REGISTRY:
            raise ValueError(f"scene: unknown scene {args.scene!r}; accepted: {sorted(REGISTRY)}")
        run(cfg, root=args.out)
    except ValueError as err:
        print(f"bundlewarp: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
