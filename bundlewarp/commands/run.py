"""``bundlewarp run``: collect data, train the Neural ODE, run trials per method, report metrics."""

from __future__ import annotations

from ..experiments.methods import METHODS
from ..experiments.runner import SCALES, RunConfig, run
from ..policies import NOMINALS
from ..scenes import REGISTRY

NAME = "run"
ORDER = 0
HELP = "collect data, train the Neural ODE, run trials per method, report metrics"


def add_arguments(r) -> None:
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
    r.add_argument("--noise-scale", type=float, default=1.0,
                   help="multiply the sensors' nominal noise sigma (grid, reactor, building; default 1)")
    r.add_argument("--out", default="runs", help="folder for run results")


def main(args) -> int:
    if args.scene not in REGISTRY:
        raise ValueError(f"scene: unknown scene {args.scene!r}; accepted: {sorted(REGISTRY)}")
    methods = tuple(x for item in (args.method or ["none,cbf,mcbf"]) for x in item.split(",") if x)
    cfg = RunConfig(scene=args.scene, methods=methods, trials=args.trials, seed=args.seed, scale=args.scale,
                    device=args.device, faults=tuple(args.fault), horizon=args.horizon,
                    control_affine=args.model == "affine", nominal=args.nominal, policy_checkpoint=args.policy,
                    scene_params={} if args.obstacles is None else {"obstacles": args.obstacles},
                    noise_scale=args.noise_scale)
    run(cfg, root=args.out)
    return 0
