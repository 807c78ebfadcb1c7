"""Train Stable-Baselines3's SAC on ``bundlewarp/Quadrotor-v0`` with the measurement-aware safety
filter (mcbf) between the agent and the plant; write its learning curve.

    python examples/sb3_sac_quadrotor.py --worlds 8 --steps 40000 --out runs/sb3-sac
    python examples/sb3_sac_quadrotor.py --tiny          # a smoke run (the test suite runs this)

Batched: SB3 sees one ``VecEnv`` of ``--worlds`` sub-environments (``bundlewarp.envs.sb3.SB3VecEnv``
over the Gymnasium vector env), and all of them step in one batched ``scene.step``; episodes run
the horizon together (``terminate_on_success=False``: the horizon is a time limit SAC bootstraps
through). The filter needs a learned model: the runner's quick-scale Neural ODE, trained once into
``--model-dir`` (about half a minute here) and reused.

Files in ``--out``: ``learning_curve.csv`` (one row per episode of all worlds: SB3 timesteps,
seconds, mean return and mean cost per episode, the smallest true margin, success rate, share of
decisions the filter changed) and ``learning_curve.png``.
"""

import argparse
import csv
import os
import time

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from bundlewarp.envs import BundleVectorEnv, SafetyFilter, quick_model
from bundlewarp.envs.sb3 import SB3VecEnv

COLUMNS = ("episode", "timesteps", "seconds", "return", "cost", "min_margin", "success_rate", "intervention_rate")


class EpisodeCurve(BaseCallback):
    """Per episode: mean return, mean cost (decisions with a true violation), the smallest true
    margin of any world at the decisions' ends (m), success rate, share of decisions the filter changed."""

    def __init__(self, max_seconds: float = float("inf")):
        super().__init__()
        self.max_seconds, self.start = max_seconds, time.time()
        self.rows, self.ret, self.cost, self.intervened, self.steps = [], 0.0, 0.0, 0.0, 0
        self.worst = np.inf

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        self.ret = self.ret + self.locals["rewards"]
        self.cost = self.cost + np.array([i["cost"] for i in infos])
        self.intervened = self.intervened + np.array([i.get("intervened", False) for i in infos], float)
        self.steps += 1
        self.worst = min(self.worst, min(float(i["margin"].min()) for i in infos))
        if self.locals["dones"].all():
            self.rows.append({"episode": len(self.rows), "timesteps": self.num_timesteps,
                              "seconds": round(time.time() - self.start, 1),
                              "return": float(np.mean(self.ret)), "cost": float(np.mean(self.cost)),
                              "min_margin": self.worst,
                              "success_rate": float(np.mean([i["success"] for i in infos])),
                              "intervention_rate": float(np.mean(self.intervened) / self.steps)})
            print(", ".join(f"{k} {v:.4g}" for k, v in self.rows[-1].items()), flush=True)
            self.ret, self.cost, self.intervened, self.steps, self.worst = 0.0, 0.0, 0.0, 0, np.inf
            return time.time() - self.start < self.max_seconds  # stop at an episode's end
        return True


def write_curve(out: str, rows: list[dict]) -> None:
    with open(os.path.join(out, "learning_curve.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in r.items()} for r in rows)
    try:
        import matplotlib
    except ImportError:  # the plot extra is not installed: the CSV has the same numbers
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    x = [r["timesteps"] for r in rows]
    for ax, key, label in zip(axes, ("return", "cost", "success_rate"),
                              ("mean return per episode", "mean cost per episode (decisions violating)",
                               "success rate")):
        ax.plot(x, [r[key] for r in rows], marker=".")
        ax.set_xlabel("SB3 timesteps (worlds x decisions)")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "learning_curve.png"), dpi=110)
    plt.close(fig)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=8, help="parallel worlds (SB3 n_envs)")
    ap.add_argument("--steps", type=int, default=40_000, help="SB3 timesteps in all (worlds x decisions)")
    ap.add_argument("--horizon", type=int, default=2000, help="control steps per episode (2 ms each)")
    ap.add_argument("--max-minutes", type=float, default=float("inf"),
                    help="stop at the first episode end after this many minutes")
    ap.add_argument("--no-filter", action="store_true", help="train without the safety filter (a baseline)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/sb3-sac", help="folder for the learning curve")
    ap.add_argument("--model-dir", default="runs/sb3-sac/model", help="folder of the filter's learned model")
    ap.add_argument("--tiny", action="store_true", help="2 worlds, 10-decision episodes, 200 timesteps")
    args = ap.parse_args(argv)
    if args.tiny:
        args.worlds, args.steps, args.horizon = 2, 200, 100
    env = BundleVectorEnv("quadrotor", num_envs=args.worlds, horizon=args.horizon, terminate_on_success=False,
                          seed=args.seed)
    if not args.no_filter:
        model, process_var, model_error = quick_model(env.scene, folder=args.model_dir, seed=args.seed)
        env = SafetyFilter(env, model, process_var, model_error)
    venv = SB3VecEnv(env)
    venv.seed(args.seed)
    small = args.tiny
    agent = SAC("MlpPolicy", venv, learning_starts=40 if small else 2_000, batch_size=32 if small else 256,
                seed=args.seed, device="cpu", verbose=0)
    curve = EpisodeCurve(60.0 * args.max_minutes)
    agent.learn(total_timesteps=args.steps, callback=curve)
    os.makedirs(args.out, exist_ok=True)
    write_curve(args.out, curve.rows)
    print(f"curve: {os.path.join(args.out, 'learning_curve.csv')}")
    return curve.rows


if __name__ == "__main__":
    main()
