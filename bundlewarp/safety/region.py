"""The operating region a fixed-bound safety layer is certified over, and its constants.

Baselines with state-independent bounds (``robust-cbf``, ``mr-cbf``) need the worst case of some
quantity over the states the system will visit. We take that region from the run's training data
(the measured learned states the data collection visited, with their certified radii) and the
environment estimate of the episode's first observation (the fused estimate's radius never grows,
so the first one is the episode's largest). Restricted to the safe set (``b0 ≥ 0``) where a
barrier's derivative is the point.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..loop import Observation

__all__ = ["OperatingRegion", "check_region", "region_samples", "by_worlds"]


@dataclass(frozen=True)
class OperatingRegion:
    """Samples of the operating region: learned states ``z [S, d]`` and their certified radii
    ``z_radius [S, d]`` (state units), e.g. from the training data's readings."""

    z: torch.Tensor
    z_radius: torch.Tensor

    def __post_init__(self):
        if self.z.ndim != 2 or self.z.shape != self.z_radius.shape or self.z.shape[0] < 1:
            raise ValueError(f"z/z_radius: shapes {tuple(self.z.shape)}, {tuple(self.z_radius.shape)}; "
                             "accepted: equal [S, d] with S >= 1")
        if not (torch.isfinite(self.z).all() and torch.isfinite(self.z_radius).all()) or (self.z_radius < 0).any():
            raise ValueError("z/z_radius: accepted: finite values, radii >= 0")

    @classmethod
    def from_data(cls, data: dict, max_samples: int = 512, seed: int = 0) -> "OperatingRegion":
        """Up to ``max_samples`` finite samples (drawn without replacement under ``seed``) of the
        training data ``{"z_meas": [T, N, d], "z_radius": [T, N, d]}`` (``collect_transitions``)."""
        if max_samples < 1:
            raise ValueError(f"max_samples: got {max_samples}; accepted: >= 1")
        z = data["z_meas"].reshape(-1, data["z_meas"].shape[-1]).float()
        r = data["z_radius"].reshape(-1, z.shape[-1]).float()
        ok = torch.isfinite(z).all(1) & torch.isfinite(r).all(1)
        z, r = z[ok], r[ok]
        pick = torch.randperm(len(z), generator=torch.Generator().manual_seed(seed))[:max_samples]
        return cls(z[pick], r[pick])

    def max_radius(self) -> torch.Tensor:
        """``[d]`` the largest certified radius per component over the region."""
        return self.z_radius.amax(0)

    def to(self, device) -> "OperatingRegion":
        return OperatingRegion(self.z.to(device), self.z_radius.to(device))


def check_region(region, scene) -> None:
    """Raise unless ``region`` is an :class:`OperatingRegion` over ``scene``'s learned state."""
    if not isinstance(region, OperatingRegion):
        raise ValueError(f"region: got {type(region).__name__}; accepted: an OperatingRegion (the training data)")
    if region.z.shape[1] != scene.spec.learn_dim:
        raise ValueError(f"region: state dim {region.z.shape[1]}; accepted: the scene's {scene.spec.learn_dim}")


def region_samples(region: OperatingRegion, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(z [k·N, d], env [k·N, e], env_radius_max [B])``: the region's states (cycled to a multiple
    of the N worlds of ``obs``), sample ``s`` paired with the environment estimate of world
    ``s mod N`` (the episode's obstacles, bands, …), and the largest environment radius per block
    over the worlds of ``obs``. Evaluate scene functions on them in chunks of N
    (:func:`by_worlds`): a scene's barrier may read per-world data."""
    dev = obs.z_hat.device
    n = obs.env.shape[0]
    k = -(-len(region.z) // n)
    idx = torch.arange(k * n, device=dev)
    z = region.z.to(dev)[idx % len(region.z)]
    return z, obs.env[idx % n], obs.env_radius.amax(0)


def by_worlds(fn, n: int, *tensors: torch.Tensor):
    """``fn`` on consecutive chunks of ``n`` items of ``tensors`` (each ``[k·n, …]``), its outputs
    (a tensor or a tuple of tensors) concatenated along the first dimension."""
    outs = [fn(*(t[i:i + n] for t in tensors)) for i in range(0, tensors[0].shape[0], n)]
    if isinstance(outs[0], tuple):
        return tuple(torch.cat(parts) for parts in zip(*outs))
    return torch.cat(outs)
