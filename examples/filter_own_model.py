"""Put the measurement-aware safety filter around YOUR OWN dynamics model.

The "own model": a planar double integrator (a ground robot commanding its acceleration),
``z = [p (2) m, v (2) m/s]``, ``ż = [v, u]`` with ``|u_j| ≤ 2 m/s²``, written as a plain function.
Its sensor reads z with per-component error ≤ δ (uniform); a round obstacle's centre is
read with error ≤ δ_env. For every world and step the filter gets affine rows ``A u ≥ l`` from
:func:`bundlewarp.barrier_rows` (relative degree 2: the barrier ‖p − c‖ − r depends on p only;
with the radii it is the measurement-aware CBF, without them the measurement-blind one) and
:class:`bundlewarp.SafetyFilter` projects the nominal control (straight at the goal) onto them.

    python examples/filter_own_model.py            # 256 worlds x 300 steps
    python examples/filter_own_model.py --tiny     # the test suite's size

Prints the share of worlds whose TRUE distance ever went inside the obstacle, per filter.
"""

import argparse

import torch

from bundlewarp import SafetyFilter, barrier_rows

DT, U_MAX, OBSTACLE_R = 0.02, 2.0, 0.3  # s, m/s², m
DELTA_Z, DELTA_ENV = 0.05, 0.05         # m (and m/s): the sensors' error bounds


def my_model(z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``ż = [v, u]`` ``[N, 4]``: the model the filter trusts (here exact)."""
    return torch.cat([z[:, 2:4], u], dim=1)


def barrier(z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
    """``b0 [N]`` m: distance from the obstacle's surface (safe where ≥ 0)."""
    return (z[:, :2] - env).norm(dim=1) - OBSTACLE_R


def ball(shape, radius: float, g: torch.Generator) -> torch.Tensor:
    """Errors uniform in ``[-radius, radius]`` per component."""
    return radius * (2 * torch.rand(shape, generator=g) - 1)


def run(worlds: int, steps: int, aware: bool | None, seed: int) -> torch.Tensor:
    """Per world, the smallest TRUE barrier value over the run (m); ``aware=None``: no filter."""
    g = torch.Generator().manual_seed(seed)
    z = torch.zeros(worlds, 4)
    z[:, 0], z[:, 1] = -1.5, ball((worlds,), 0.2, g)      # start left, goal right, obstacle between
    goal = torch.tensor([1.5, 0.0])
    centre = torch.zeros(worlds, 2)
    filt = SafetyFilter()
    worst = barrier(z, centre)
    for _ in range(steps):
        z_meas = z + ball(z.shape, DELTA_Z, g)
        env = centre + ball(centre.shape, DELTA_ENV, g)
        u_nom = (2.0 * (goal - z_meas[:, :2]) - 2.5 * z_meas[:, 2:]).clamp(-U_MAX, U_MAX)
        if aware is None:
            u = u_nom
        else:
            radii = dict(z_radius=torch.full_like(z, DELTA_Z), env_radius=torch.full((worlds,), DELTA_ENV * 2 ** 0.5))
            rows = barrier_rows(barrier, my_model, z_meas, env, u_nom, config_dim=2, relative_degree=2,
                                alpha1=4.0, alpha2=4.0, **(radii if aware else {}))
            u, _info = filt.solve(u_nom, rows.A, rows.l, -U_MAX, U_MAX)
        z = z + DT * my_model(z + 0.5 * DT * my_model(z, u), u)  # the true plant (midpoint step)
        worst = torch.minimum(worst, barrier(z, centre))
    return worst


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=256)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tiny", action="store_true", help="32 worlds x 150 steps")
    args = ap.parse_args(argv)
    if args.tiny:
        args.worlds, args.steps = 32, 150
    result = {}
    for name, aware in (("no filter", None), ("measurement-blind CBF", False), ("measurement-aware CBF", True)):
        worst = run(args.worlds, args.steps, aware, args.seed)
        result[name] = {"violating": float((worst < 0).float().mean()), "min_margin": float(worst.min())}
        print(f"{name:>22}: {100 * result[name]['violating']:5.1f} % of worlds violated, "
              f"smallest true margin {result[name]['min_margin']:+.3f} m")
    return result


if __name__ == "__main__":
    main()
