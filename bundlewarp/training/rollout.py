"""Multi-step rollout loss: the model integrated over K steps from a measured start, scored against
the measured states along the window with the bundle-weighted norm.

For a window starting at step t of a measured trajectory,

    ẑ₀ = z_meas(t),   ẑₖ = Φ(ẑₖ₋₁, u(t+k−1)),   k = 1 … K   (Φ: RK4 over the scene's dt, u held)
    L = (1/K) Σₖ (ẑₖ − z_meas(t+k))ᵀ Σₖ⁻¹ (ẑₖ − z_meas(t+k)),   Σₖ = diag(δ(t+k)² / 3)

averaged over windows, with δ the measured state's fiber radius (the same per-component variance
δ²/3 as :func:`~bundlewarp.training.data.finite_difference_dataset` uses: conservative for every
block size). Gradients flow through the integrator (plain backpropagation, no adjoint). The noise
of the measured start is not in Σₖ: it inflates the loss but, for a model near linear over the
window, does not bias its minimiser. A curriculum (:func:`curriculum_steps`) grows K from 1 to
``max_steps`` over the first epochs, so the model is fitted on short horizons before long ones,
where an untrained model's rollouts drift far.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..dynamics import INTEGRATORS
from .data import check_trajectories
from .fit import FitConfig, FitResult, fit_objective

__all__ = ["RolloutWindows", "rollout_windows", "model_rollout", "rollout_loss", "curriculum_steps",
           "train_rollout"]


@dataclass
class RolloutWindows:
    """``z0 [B, d]`` measured window starts, ``u [K, B, m]`` the controls held over each step,
    ``z [K, B, d]`` the measured states after each step and ``sigma [K, B, d]`` their variances
    (diagonal of Σₖ, units of z squared)."""

    z0: torch.Tensor
    u: torch.Tensor
    z: torch.Tensor
    sigma: torch.Tensor

    def __len__(self) -> int:
        return self.z0.shape[0]

    @property
    def steps(self) -> int:
        return self.u.shape[0]

    def subset(self, index: torch.Tensor) -> "RolloutWindows":
        """Windows ``index`` (a long tensor)."""
        return RolloutWindows(self.z0[index], self.u[:, index], self.z[:, index], self.sigma[:, index])


def rollout_windows(z_meas: torch.Tensor, z_radius: torch.Tensor, u: torch.Tensor, steps: int,
                    stride: int = 1, min_variance: float = 1e-12) -> RolloutWindows:
    """Windows of ``steps`` steps from measured trajectories, one every ``stride`` steps per world.

    Inputs as :func:`~bundlewarp.training.data.finite_difference_dataset`: ``z_meas [T+1, N, d]``,
    ``z_radius [T+1, N, d]`` (fiber radius per component, units of z), ``u [T, N, m]``. Windows
    start at ``t = 0, stride, … ≤ T − steps``; windows with NaN or inf anywhere are dropped.
    Variances are ``δ²/3`` floored at ``min_variance``. Rows are ordered start-major (start, world).
    """
    T1, N, d = check_trajectories(z_meas, z_radius, u)
    steps, stride = int(steps), int(stride)
    if not 1 <= steps <= T1 - 1:
        raise ValueError(f"steps: got {steps}; accepted: an int in [1, {T1 - 1}] (the trajectory's steps)")
    if stride < 1:
        raise ValueError(f"stride: got {stride}; accepted: an int >= 1")
    if not min_variance > 0:
        raise ValueError(f"min_variance: got {min_variance}; accepted: > 0")
    starts = torch.arange(0, T1 - steps, stride, device=z_meas.device)            # [S]
    k = torch.arange(steps + 1, device=z_meas.device)
    t = starts[:, None] + k[None, :]                                               # [S, K+1]
    zw = z_meas[t].permute(1, 0, 2, 3).reshape(steps + 1, -1, d)                   # [K+1, S·N, d]
    var = (z_radius[t] ** 2 / 3.0).permute(1, 0, 2, 3).reshape(steps + 1, -1, d).clamp_min(min_variance)
    uw = u[t[:, :-1]].permute(1, 0, 2, 3).reshape(steps, -1, u.shape[2])          # [K, S·N, m]
    ok = torch.isfinite(zw).all(-1).all(0) & torch.isfinite(var).all(-1).all(0) & torch.isfinite(uw).all(-1).all(0)
    return RolloutWindows(zw[0, ok], uw[:, ok], zw[1:, ok], var[1:, ok])


def model_rollout(model: nn.Module, z0: torch.Tensor, us: torch.Tensor, dt: float, method: str = "rk4") -> torch.Tensor:
    """States ``[K, B, d]`` after each of the ``K`` steps of ``us [K, B, m]`` from ``z0 [B, d]``,
    integrating ``model(z, u) -> ż`` (any module; a :class:`~bundlewarp.dynamics.NeuralODE` uses
    its own checked ``rollout``). Differentiable in the model's parameters and the inputs."""
    if hasattr(model, "rollout"):
        return model.rollout(z0, us, dt, method)[1:]
    if method not in INTEGRATORS:
        raise ValueError(f"method: unknown integrator {method!r}; accepted: {sorted(INTEGRATORS)}")
    step, xs, x = INTEGRATORS[method], [], z0
    for t in range(us.shape[0]):
        x = step(model, x, us[t], dt)
        xs.append(x)
    return torch.stack(xs)


def rollout_loss(model: nn.Module, windows: RolloutWindows, dt: float, steps: int | None = None,
                 method: str = "rk4") -> torch.Tensor:
    """The bundle-weighted K-step rollout loss (module docstring) over ``windows``, using their
    first ``steps`` steps (``None``: all). Dimensionless; 0-d tensor."""
    K = windows.steps if steps is None else int(steps)
    if not 1 <= K <= windows.steps:
        raise ValueError(f"steps: got {steps}; accepted: None or an int in [1, {windows.steps}]")
    if len(windows) == 0:
        raise ValueError("windows: empty (no finite window)")
    pred = model_rollout(model, windows.z0, windows.u[:K], dt, method)
    r = pred - windows.z[:K]
    return (r.pow(2) / windows.sigma[:K]).sum(-1).mean()


def curriculum_steps(epoch: int | None, max_steps: int, ramp_epochs: int) -> int:
    """Rollout length at ``epoch`` (0-based): 1 at epoch 0, growing linearly to ``max_steps`` at
    ``ramp_epochs`` and held there; ``epoch=None`` (validation) gives ``max_steps``."""
    if int(max_steps) < 1:
        raise ValueError(f"max_steps: got {max_steps}; accepted: an int >= 1")
    if int(ramp_epochs) < 0:
        raise ValueError(f"ramp_epochs: got {ramp_epochs}; accepted: an int >= 0")
    if epoch is None or epoch >= ramp_epochs:
        return int(max_steps)
    return 1 + (int(max_steps) - 1) * int(epoch) // int(ramp_epochs)


def train_rollout(model: nn.Module, windows: RolloutWindows, dt: float, config: FitConfig | None = None,
                  ramp_epochs: int = 10, seed: int = 0, method: str = "rk4", progress: bool | int = False
                  ) -> FitResult:
    """Fit ``model`` by the rollout loss with the curriculum ``curriculum_steps(epoch,
    windows.steps, ramp_epochs)``; the history records each epoch's rollout length ``steps``."""
    K = windows.steps

    def objective(m, idx, epoch):
        return rollout_loss(m, windows.subset(idx), dt, curriculum_steps(epoch, K, ramp_epochs), method)

    return fit_objective(model, objective, len(windows), config, seed=seed, progress=progress,
                         describe=lambda e: {"steps": curriculum_steps(e, K, ramp_epochs)})
