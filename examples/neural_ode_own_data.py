"""Fit a Neural ODE to YOUR OWN measured trajectories with the bundle-weighted loss.

The "own data" here: a damped, driven pendulum simulated in numpy, measured by a sensor whose
noise bound grows with speed (|v| ≤ δ(x), uniform; e.g. motion blur), which is where weighting
each sample by its fiber's covariance Σᵢ pays: the loss Σᵢ ‖f̂(xᵢ,uᵢ) − ẋᵢ‖²_{Σᵢ⁻¹} trusts the
slow, precise samples more. Replace ``simulate`` with your logs: ``z_meas [T+1, N, d]``, their
radii ``z_radius [T+1, N, d]`` (same units) and the controls ``u [T, N, m]`` held over ``dt`` s.

    python examples/neural_ode_own_data.py            # 32 trajectories x 400 steps, ~1 min
    python examples/neural_ode_own_data.py --tiny     # the test suite's size

Prints the RMS error of ``f̂`` against the true vector field on clean held-out states, for the
bundle-weighted loss and for plain MSE, and the zero predictor's for scale.
"""

import argparse

import numpy as np
import torch

from bundlewarp import NeuralODE
from bundlewarp.training.data import finite_difference_dataset
from bundlewarp.training.dynamics import TrainConfig, train_dynamics

G_OVER_L, DAMPING, DT = 9.81, 0.3, 0.01  # 1/s², 1/s, s


def pendulum(z: np.ndarray, u: np.ndarray) -> np.ndarray:
    """True ``ż [.., 2]`` of ``z = [θ rad, ω rad/s]`` under torque-per-inertia ``u [.., 1]`` (rad/s²)."""
    return np.stack([z[..., 1], -G_OVER_L * np.sin(z[..., 0]) - DAMPING * z[..., 1] + u[..., 0]], -1)


def simulate(worlds: int, steps: int, rng: np.random.Generator):
    """Measured trajectories: RK4 truth, random held torques, noise uniform in ±δ(x) per channel,
    ``δ = 0.002 + 0.05 |ω|`` (rad and rad/s alike). Returns ``(z_meas, z_radius, u)`` tensors."""
    z = np.stack([rng.uniform(-2, 2, worlds), rng.uniform(-2, 2, worlds)], -1)
    u = rng.uniform(-3, 3, (steps, worlds, 1))
    zs = [z]
    for t in range(steps):
        k1 = pendulum(z, u[t]); k2 = pendulum(z + 0.5 * DT * k1, u[t])
        k3 = pendulum(z + 0.5 * DT * k2, u[t]); k4 = pendulum(z + DT * k3, u[t])
        z = z + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        zs.append(z)
    truth = np.stack(zs)                                         # [T+1, N, 2]
    radius = np.repeat(0.002 + 0.05 * np.abs(truth[..., 1:2]), 2, axis=-1)
    meas = truth + radius * rng.uniform(-1, 1, truth.shape)
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return f32(meas), f32(radius), f32(u)


def field_error(model: torch.nn.Module, rng: np.random.Generator, n: int = 2000) -> float:
    """RMS of ``f̂ − f`` on the acceleration channel at clean random states and torques (rad/s²)."""
    z = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n)], -1)
    u = rng.uniform(-3, 3, (n, 1))
    with torch.no_grad():
        pred = model(torch.tensor(z, dtype=torch.float32), torch.tensor(u, dtype=torch.float32)).numpy()
    return float(np.sqrt(np.mean((pred[:, 1] - pendulum(z, u)[:, 1]) ** 2)))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=32)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tiny", action="store_true", help="8 trajectories x 150 steps, 8 epochs")
    args = ap.parse_args(argv)
    if args.tiny:
        args.worlds, args.steps, args.epochs = 8, 150, 8
    z_meas, z_radius, u = simulate(args.worlds, args.steps, np.random.default_rng(args.seed))
    data = finite_difference_dataset(z_meas, z_radius, u, DT, window=4)  # Σᵢ from the radii
    result = {"zero_predictor": field_error(lambda z, u: torch.zeros_like(z), np.random.default_rng(99))}
    for loss in ("bundle", "mse"):
        torch.manual_seed(args.seed)
        model = NeuralODE(2, 1, hidden=(64, 64), control_affine=True)
        train_dynamics(model, data, TrainConfig(max_epochs=args.epochs, loss=loss, lr=2e-3), seed=args.seed,
                       progress=False)
        result[loss] = field_error(model.eval(), np.random.default_rng(99))
    print(f"RMS error of the learned angular acceleration (rad/s²) on clean held-out states: "
          f"bundle-weighted {result['bundle']:.3f}, MSE {result['mse']:.3f}, zero predictor "
          f"{result['zero_predictor']:.3f}")
    return result


if __name__ == "__main__":
    main()
