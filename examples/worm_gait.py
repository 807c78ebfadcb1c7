"""Optimise the worm's gait (fore/hind and upper/lower phase lags, fore/hind amplitudes) by
gradient through the differentiable MPM rollout; print the forward distance before and after.

Usage: python examples/worm_gait.py [--resolution quick] [--worlds 2] [--cycles 2] [--iters 6]
       python examples/worm_gait.py --tiny     # one world, one cycle, one ascent step (the test suite's)
"""

import argparse

from bundlewarp.scenes.worm import WormScene
from bundlewarp.training.gait import optimise_gait


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolution", default="quick", choices=["quick", "paper"])
    ap.add_argument("--worlds", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=2)
    ap.add_argument("--iters", type=int, default=6)
    ap.add_argument("--step", type=float, default=0.1)
    ap.add_argument("--tiny", action="store_true", help="1 world, 1 cycle, 1 iteration")
    args = ap.parse_args(argv)
    if args.tiny:
        args.worlds, args.cycles, args.iters = 1, 1, 1
    scene = WormScene(args.worlds, resolution=args.resolution, seed=0)
    r = optimise_gait(scene, cycles=args.cycles, iters=args.iters, step=args.step)
    T = args.cycles * scene.spec.dt
    print(f"before: {r.initial_distance:.4f} m in {T:.2f} s ({r.initial_distance / T:.4f} m/s)")
    print(f"after:  {r.distance:.4f} m in {T:.2f} s ({r.distance / T:.4f} m/s), theta = {r.theta.tolist()}")
    return r


if __name__ == "__main__":
    main()
