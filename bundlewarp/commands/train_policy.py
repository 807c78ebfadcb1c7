"""``bundlewarp train-policy``: train a SAC nominal policy inside the closed loop with a safety layer."""

from __future__ import annotations

import json

from ..atomic import check_writable_folder
from ..experiments.runner import RunConfig
from ..scenes import REGISTRY
from ..training.policy import POLICY_SCALES
from . import add_output_arguments

NAME = "train-policy"
ORDER = 30
HELP = "train a SAC nominal policy inside the closed loop with a safety layer"


def add_arguments(t) -> None:
    t.add_argument("scene", help=f"one of {sorted(REGISTRY)}")
    sizes = "; ".join(f"{k}: {v['num_worlds']} worlds, {v['updates']} updates, a checkpoint every "
                      f"{v['checkpoint_every']}" for k, v in POLICY_SCALES.items())
    t.add_argument("--scale", default="quick", choices=("quick", "paper"),
                   help=f"worlds, updates and checkpoint spacing ({sizes}); the dynamics model is made at the "
                        "same scale")
    t.add_argument("--updates", type=int, default=None, help="gradient updates in all, >= 1 (default: the scale's)")
    t.add_argument("--worlds", type=int, default=None, help="parallel worlds, >= 1 (default: the scale's)")
    t.add_argument("--method", default="mcbf", help="safety layer inside the loop: a method of `bundlewarp list` "
                                                    "(none, cbf, mcbf (default), safe-rl: RL-CBF's compensator, ...)")
    t.add_argument("--horizon", type=int, default=None, help="control steps per episode (default: the protocol's)")
    t.add_argument("--action-repeat", type=int, default=None,
                   help="control steps per decision (default: the count nearest 20 ms)")
    t.add_argument("--model-run", default=None,
                   help="a `bundlewarp run` folder (its shared model folder is used) or a folder with data.pt / "
                        "model-bundle.pt (default: made in the "
                        "policy folder at --scale)")
    t.add_argument("--seed", type=int, default=0,
                   help="seeds the agent, its episodes and the model's data, 0 <= seed < 2**32")
    t.add_argument("--device", default="cpu", help="cpu, or cuda / cuda:K where CUDA is present")
    t.add_argument("--out", default="runs", help="parent folder; results in OUT/policy-SCENE-SCALE-seedK/ "
                                                 "(TensorBoard log in its tensorboard/)")
    add_output_arguments(t)


def main(args) -> int:
    """``bundlewarp train-policy``: the learned model from the runner's stages, then the trainer."""
    import os

    from ..experiments.episode import FilterSettings, safety_layer
    from ..experiments.methods import get_method
    from ..experiments.runner import _stage_data, learned_model
    from ..progress import say
    from ..scenes import make
    from ..training.policy import PolicyTrainConfig, train_policy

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
    run_cfg.validate(checkpoint=False)  # the checkpoint is what this command makes (safe-rl's policy is SAC)
    check_writable_folder(args.out, "out")
    out = os.path.join(args.out, f"policy-{args.scene}-{args.scale}-seed{args.seed}")
    model_dir = args.model_run or out
    if args.model_run is not None and not os.path.isdir(args.model_run):
        raise ValueError(f"model-run: {args.model_run!r} is not a folder (a `bundlewarp run` result)")
    run_config = os.path.join(model_dir, "config.json")
    if args.model_run is not None and os.path.isfile(run_config):  # a run folder: its shared model folder
        try:
            with open(run_config) as f:
                model_dir = json.load(f).get("model_folder", model_dir)
        except json.JSONDecodeError as err:
            raise ValueError(f"model-run: {run_config} is unreadable ({err}); rerun that `bundlewarp run` "
                             "command") from None
    os.makedirs(model_dir, exist_ok=True)
    scene = make(args.scene, config.num_worlds, args.device, seed=args.seed, **run_cfg.sizes()["scene_params"])
    data = _stage_data(run_cfg, model_dir)  # the model's training data (read once: the model and the layer)
    model, process_var, model_error = learned_model(run_cfg, model_dir, scene, method.loss,
                                                    tensorboard=not args.no_tensorboard, data=data)
    layer = safety_layer(scene, method, model, FilterSettings(*run_cfg.gains()), model_error, data=data)
    say(f"policy folder: {out}")
    row = train_policy(scene, model, process_var, out, config, model_error=model_error, safety=layer,
                       tensorboard=not args.no_tensorboard)
    print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
    print(f"policy: {os.path.join(out, 'policy.pt')}  curve: {os.path.join(out, 'learning_curve.csv')}")
    return 0
