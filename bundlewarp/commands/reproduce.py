"""``bundlewarp reproduce``: every table and figure of the paper, and the theorem evidence, from one
command (runs reused and resumed through their folders; ``--backend ray`` runs them as Ray tasks)."""

from __future__ import annotations

import shlex
import sys

from . import add_output_arguments

NAME = "reproduce"
ORDER = 30
HELP = "run (or reuse) every experiment of the paper and write DIR/REPORT.md with tables and figures"


def add_arguments(p) -> None:
    p.add_argument("--scale", default="quick", choices=("quick", "paper"),
                   help="quick: fewer trials and seeds, quick data; paper: the paper's protocol sizes")
    p.add_argument("--scenes", default="grid,reactor,building", help="comma-separated scene names")
    p.add_argument("--seeds", type=int, default=None, help="runs per cell, seeds 0..K-1 (default: quick 2, paper 10)")
    p.add_argument("--trials", type=int, default=None, help="trials per run (default: the scale's, per scene)")
    p.add_argument("--methods", default=None, help="comma-separated subset of the registry (default: all)")
    p.add_argument("--experiments", default=None,
                   help="comma-separated subset of main,noise,patterns,variants,convergence,theorems (default: all)")
    p.add_argument("--policy-curves", default=None,
                   help="comma-separated bundlewarp train-policy learning_curve.csv files: their return curves "
                        "go into the convergence section")
    p.add_argument("--backend", default="local", choices=("local", "ray"),
                   help="local: on this machine, --jobs runs at a time; ray: one Ray task per run")
    p.add_argument("--jobs", type=int, default=1,
                   help="runs at a time with the local backend (1: in this process; more: worker processes)")
    p.add_argument("--address", default=None, help="Ray cluster to join (default: start a local one)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray cluster (default: all)")
    p.add_argument("--runs", default=None, help="folder of the run folders (default: DIR/runs)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: report the finished runs found in the runs folder (any code version), list the missing")
    p.add_argument("--out", required=True, help="report folder DIR")
    add_output_arguments(p, tensorboard=False)


def main(args) -> int:
    from ..experiments.reproduce import SEEDS, Plan, reproduce

    def names(text):
        return None if text is None else tuple(x for x in text.split(",") if x)

    plan = Plan(scale=args.scale, scenes=names(args.scenes), seeds=SEEDS[args.scale] if args.seeds is None else args.seeds,
                trials=args.trials, methods=names(args.methods), policy_curves=names(args.policy_curves) or ())
    path = reproduce(plan, args.out, root=args.runs, backend=args.backend, address=args.address,
                     names=names(args.experiments), num_cpus=args.num_cpus, report_only=args.report_only, jobs=args.jobs,
                     invocation=" ".join(["bundlewarp", *map(shlex.quote, sys.argv[1:])]))
    print(path)
    return 0
