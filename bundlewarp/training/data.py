"""Datasets of (state, control, state derivative, derivative variance) built from measurements.

Measured trajectories carry a fiber radius per component. :func:`finite_difference_dataset`
turns them into derivative targets by differencing over a window and propagates the fiber into a
per-sample diagonal covariance Σᵢ for the bundle-weighted loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["DynamicsDataset", "finite_difference_dataset", "check_trajectories"]


@dataclass
class DynamicsDataset:
    """``z [B, d]`` states, ``u [B, m]`` controls, ``zdot [B, d]`` derivative targets (units of z
    per second) and ``sigma [B, d]`` their variances (diagonal of Σᵢ, (units of z / s)²)."""

    z: torch.Tensor
    u: torch.Tensor
    zdot: torch.Tensor
    sigma: torch.Tensor

    def __post_init__(self):
        for name in ("z", "u", "zdot", "sigma"):
            t = getattr(self, name)
            if not (torch.is_tensor(t) and t.is_floating_point() and t.dim() == 2):
                raise ValueError(f"{name}: expected a floating-point tensor [B, ·], got {getattr(t, 'shape', t)}")
        B, d = self.z.shape
        if self.u.shape[0] != B:
            raise ValueError(f"u: expected {B} rows like z, got shape {tuple(self.u.shape)}")
        for name in ("zdot", "sigma"):
            if getattr(self, name).shape != (B, d):
                raise ValueError(f"{name}: expected shape {(B, d)}, got {tuple(getattr(self, name).shape)}")
        if B and not bool((self.sigma > 0).all()):
            raise ValueError("sigma: variances must be > 0")

    def __len__(self) -> int:
        return self.z.shape[0]

    @property
    def state_dim(self) -> int:
        return self.z.shape[1]

    @property
    def control_dim(self) -> int:
        return self.u.shape[1]

    def subset(self, index: torch.Tensor) -> "DynamicsDataset":
        """Rows ``index`` (a long or bool tensor)."""
        return DynamicsDataset(self.z[index], self.u[index], self.zdot[index], self.sigma[index])

    def split(self, val_fraction: float, seed: int) -> tuple["DynamicsDataset", "DynamicsDataset"]:
        """Random ``(train, val)`` split with ``round(val_fraction · B)`` validation rows
        (at least one of each), reproducible under ``seed``."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction: expected in (0, 1), got {val_fraction}")
        B = len(self)
        if B < 2:
            raise ValueError(f"dataset: need at least 2 samples to split, got {B}")
        n_val = min(max(int(round(val_fraction * B)), 1), B - 1)
        perm = torch.randperm(B, generator=torch.Generator().manual_seed(int(seed))).to(self.z.device)
        return self.subset(perm[n_val:]), self.subset(perm[:n_val])

    def to(self, device) -> "DynamicsDataset":
        return DynamicsDataset(*(t.to(device) for t in (self.z, self.u, self.zdot, self.sigma)))

    @staticmethod
    def concat(parts: list["DynamicsDataset"]) -> "DynamicsDataset":
        """Stack several datasets (e.g. one per episode) row-wise."""
        if not parts:
            raise ValueError("parts: need at least one dataset")
        return DynamicsDataset(*(torch.cat([getattr(p, k) for p in parts]) for k in ("z", "u", "zdot", "sigma")))


def check_trajectories(z_meas: torch.Tensor, z_radius: torch.Tensor, u: torch.Tensor) -> tuple[int, int, int]:
    """Check a measured record ``z_meas, z_radius [T+1, N, d]``, ``u [T, N, m]``; returns ``(T+1, N, d)``."""
    for name, t in (("z_meas", z_meas), ("z_radius", z_radius), ("u", u)):
        if not (torch.is_tensor(t) and t.is_floating_point() and t.dim() == 3):
            raise ValueError(f"{name}: expected a floating-point tensor of rank 3, got {getattr(t, 'shape', t)}")
    T1, N, d = z_meas.shape
    if z_radius.shape != z_meas.shape:
        raise ValueError(f"z_radius: expected shape {tuple(z_meas.shape)}, got {tuple(z_radius.shape)}")
    if u.shape[:2] != (T1 - 1, N):
        raise ValueError(f"u: expected shape [{T1 - 1}, {N}, m], got {tuple(u.shape)}")
    return T1, N, d


def finite_difference_dataset(z_meas: torch.Tensor, z_radius: torch.Tensor, u: torch.Tensor, dt: float,
                              window: int = 1, min_variance: float = 1e-12) -> DynamicsDataset:
    """Derivative targets from measured trajectories by differences over ``window`` steps.

    Inputs: ``z_meas [T+1, N, d]`` measured (or estimated) states, ``z_radius [T+1, N, d]`` their
    per-component fiber radius δ (same units), ``u [T, N, m]`` the control applied over each step
    of ``dt`` s (zero-order hold).

    For ``t = 0 … T−w`` (``w = window``), one sample per world:

    * ``zdot = (z(t+w) − z(t)) / (w·dt)``: the mean of ż over the window, a second-order
      (central) estimate of ż at the window's midpoint;
    * ``z`` = the measurement at the midpoint (the mean of the two middle ones when ``w`` is odd);
    * ``u`` = the mean control over the window (exact for ``u`` held, first order otherwise);
    * ``sigma = (var(t) + var(t+w)) / (w·dt)²`` with ``var = δ²/3`` per component. Noise uniform
      in a k-dimensional ball of radius δ has per-component variance δ²/(k+2); δ²/3 (k = 1) is the
      largest, so Σᵢ is conservative for every block size. Noise at different times is taken as
      independent. Variances are floored at ``min_variance``.

    Not in Σᵢ: the truncation error of the difference and the noise on the state ``z`` itself.
    Samples with NaN or inf anywhere (state, control, radius, target) are dropped. Rows are
    ordered time-major: sample ``t·N + n`` (before dropping).
    """
    T1, N, d = check_trajectories(z_meas, z_radius, u)
    window = int(window)
    if not 1 <= window <= T1 - 1:
        raise ValueError(f"window: expected an int in [1, {T1 - 1}] (number of steps), got {window}")
    dt = float(dt)
    if not (dt > 0 and dt < float("inf")):
        raise ValueError(f"dt: expected a finite step > 0 s, got {dt}")
    if not min_variance > 0:
        raise ValueError(f"min_variance: expected > 0, got {min_variance}")
    w, S = window, T1 - window
    span = w * dt
    zdot = (z_meas[w:] - z_meas[:S]) / span
    var = z_radius ** 2 / 3.0
    sigma = ((var[:S] + var[w:]) / span ** 2).clamp_min(min_variance)
    lo, hi = w // 2, (w + 1) // 2
    z = 0.5 * (z_meas[lo:lo + S] + z_meas[hi:hi + S])
    uu = u.unfold(0, w, 1).mean(dim=-1)  # [S, N, m]: mean over steps t .. t+w-1
    z, uu, zdot, sigma = (a.reshape(S * N, -1) for a in (z, uu, zdot, sigma))
    rad_ok = torch.isfinite(z_radius[:S]).all(-1) & torch.isfinite(z_radius[w:]).all(-1)
    ok = rad_ok.reshape(-1)
    for a in (z, uu, zdot, sigma):
        ok = ok & torch.isfinite(a).all(dim=1)
    return DynamicsDataset(z[ok], uu[ok], zdot[ok], sigma[ok])
