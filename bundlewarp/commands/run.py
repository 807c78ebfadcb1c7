"""``bundlewarp run``: collect data, train the Neural ODE, run trials per method, report metrics."""

from __future__ import annotations

from ..experiments.methods import METHODS
from ..experiments.runner import SCALES, RunConfig, run
from ..policies import NOMINALS
from ..scenes import REGISTRY
from ..training.learning import LEARNING
from . import add_output_arguments

NAME = "run"
ORDER = 0
HELP = "collect data, train the Neural ODE, run trials per method, report metrics"


#: What ``--fault`` accepts (bundlewarp.sensors.parse_fault); sizes in each channel's nominal scale.
FAULT_HELP = ("a measurement fault, applied after the sensors' own noise; repeat the option for several, "
              "applied in order. Kinds: gaussian:A (extra white noise, sigma = A scales), bias:A (constant offset "
              "of A scales), drift:A (offset growing linearly from 0 to A scales at the end of the horizon), "
              "delay:S (transport delay of S seconds), failure:T[:stuck|zero|max] (every sensed channel fails from "
              "T seconds on; default stuck), failure:random[:MODE] (at a time drawn per trial), dropout:P (each "
              "sample lost with probability P in [0, 1]). One scale is each channel's nominal radius bound at the "
              "first reading (3 sigma for the Gaussian process sensors), so a number means the same on every "
              "scene; e.g. --fault bias:0.5 --fault delay:0.05")


def add_arguments(r) -> None:
    sizes = "; ".join(f"{k}: {v['data_worlds']} worlds x {v['data_steps']} steps of data, up to {v['max_epochs']} epochs"
                      for k, v in sorted(SCALES.items()))
    r.add_argument("scene", help=f"one of {sorted(REGISTRY)}")
    r.add_argument("--method", action="append", default=None,
                   help=f"repeatable or comma-separated; one of {sorted(METHODS)} (default: none,cbf,mcbf)")
    r.add_argument("--trials", type=int, default=100, help="trials (worlds, run in one batch), >= 1")
    r.add_argument("--seed", type=int, default=0,
                   help="seeds everything (data, training, trials, noise), 0 <= seed < 2**32; runs with the same "
                        "seed give the same metrics.json byte for byte")
    r.add_argument("--scale", default="paper", choices=sorted(SCALES),
                   help=f"data and training size, the protocol unchanged ({sizes}; scenes override some)")
    r.add_argument("--device", default="cpu", help="cpu, or cuda / cuda:K where CUDA is present")
    r.add_argument("--fault", action="append", default=[], metavar="KIND:SIZE", help=FAULT_HELP + " (default: none)")
    r.add_argument("--horizon", type=int, default=None, help="control steps per trial (default: the protocol's)")
    r.add_argument("--model", default="affine", choices=("affine", "general"),
                   help="Neural ODE form: a(z) + B(z) u (affine: exact QP rows) or a general f(z, u)")
    r.add_argument("--learning", default="fd", choices=LEARNING,
                   help="how the Neural ODE is fitted: fd (finite-difference derivatives, default), rollout "
                        "(multi-step rollout loss), jacobian (plus the simulator tape's Jacobians), greybox "
                        "(identified physical prior + residual network; quadrotor, reactor, worm)")
    r.add_argument("--nominal", default=None, choices=NOMINALS,
                   help="nominal policy: obstacle-aware guidance, straight at the goal, or a trained SAC policy "
                        "(default: the scene's: guidance for the quadrotor and the Franka, straight otherwise)")
    r.add_argument("--policy", default=None, help="SAC checkpoint file for --nominal sac (bundlewarp train-policy)")
    r.add_argument("--obstacles", type=int, default=None,
                   help="obstacles per trial (quadrotor, franka, worm; default: the protocol's 1)")
    r.add_argument("--noise-scale", type=float, default=1.0,
                   help="multiply the sensors' nominal noise sigma (grid, reactor, building)")
    r.add_argument("--out", default="runs",
                   help="parent folder: results in OUT/<scene>-<scale>-seed<S>-n<N>-<digest>/, data and models "
                        "in OUT/models/")
    r.add_argument("--models", default=None, metavar="FOLDER",
                   help="use the data and learned models in this existing model folder (OUT/models/<id>/ of an "
                        "earlier run of the same scene, scale, seed and --learning) instead of the one keyed by "
                        "this config and source code: evaluate new methods or code against a fixed model; its "
                        "files are reused as they are, and missing models are trained into it")
    add_output_arguments(r)


def main(args) -> int:
    if args.scene not in REGISTRY:
        raise ValueError(f"scene: unknown scene {args.scene!r}; accepted: {sorted(REGISTRY)}")
    methods = tuple(x for item in (args.method or ["none,cbf,mcbf"]) for x in item.split(",") if x)
    cfg = RunConfig(scene=args.scene, methods=methods, trials=args.trials, seed=args.seed, scale=args.scale,
                    device=args.device, faults=tuple(args.fault), horizon=args.horizon,
                    control_affine=args.model == "affine", nominal=args.nominal, policy_checkpoint=args.policy,
                    scene_params={} if args.obstacles is None else {"obstacles": args.obstacles},
                    noise_scale=args.noise_scale, learning=args.learning, models=args.models)
    run(cfg, root=args.out, tensorboard=not args.no_tensorboard)
    return 0
