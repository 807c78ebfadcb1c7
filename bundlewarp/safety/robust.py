"""``robust-cbf`` (RobustSafe; Gurriet et al. 2020): the CBF with one constant, worst-case
uncertainty margin instead of a state-dependent one.

The rows are the measurement-blind HOCBF rows at the measured state and the fused environment
estimate (the same rows and QP as ``cbf``), each raised by a constant ``M_j`` (the rows' units, ``C_j ≥ M_j``): the largest amount by
which the measurement-aware rows of ``mcbf`` would raise row ``j`` anywhere in the operating region
(:mod:`bundlewarp.safety.region`) with the largest fiber radii found there (the training data's
largest state radius per component, the episode's largest environment radius per block) and the
same model-error bound. So ``M`` does not depend on the state, and it is at least mcbf's margin at
every sampled state whose radii are within those maxima.
"""

from __future__ import annotations

import torch

from ..loop import Observation
from ..mcbf import barrier_rows
from ..scenes.base import Episode, Scene
from .base import SafetyInfo
from .cbf import CBFLayer, FilterSettings
from .region import OperatingRegion, by_worlds, check_region, region_samples

__all__ = ["RobustCBFLayer", "constant_margin"]


def constant_margin(scene: Scene, model, settings: FilterSettings, z: torch.Tensor, env: torch.Tensor,
                    z_radius: torch.Tensor, env_radius: torch.Tensor, model_error: torch.Tensor | None,
                    chunk: int | None = None) -> torch.Tensor:
    """``[c]``: per row, the largest rise of the measurement-aware rows' bound ``l`` over the blind
    one on the samples ``z [S, d]``, ``env [S, e]`` with the constant radii ``z_radius [d]``,
    ``env_radius [B]``, taken over the samples in the safe set (``b0 ≥ 0``; all samples for a row
    with none there). Never negative. ``chunk``: evaluate in chunks of that many samples (the
    scene's world count, :func:`~bundlewarp.safety.region.by_worlds`; default all at once)."""
    spec, s = scene.spec, settings
    mid = (0.5 * (torch.tensor(spec.control_min) + torch.tensor(spec.control_max))).to(z)
    kw = dict(config_dim=spec.config_dim, relative_degree=spec.relative_degree, alpha1=s.alpha1, alpha2=s.alpha2)

    def rise(zz, ee):
        n = zz.shape[0]
        u = mid.expand(n, -1)
        blind = barrier_rows(scene.barrier, model, zz, ee, u, **kw)
        aware = barrier_rows(scene.barrier, model, zz, ee, u, z_radius=z_radius.expand(n, -1),
                             env_radius=env_radius.expand(n, -1), model_error=model_error, **kw)
        return aware.l - blind.l, blind.b0

    gap, b0 = by_worlds(rise, chunk or z.shape[0], z, env)                         # [S, c]
    safe = b0 >= 0
    none_safe = ~safe.any(0, keepdim=True)
    gap = torch.where(safe | none_safe, gap, torch.full_like(gap, -torch.inf))
    return gap.amax(0).clamp_min(0.0)


class RobustCBFLayer(CBFLayer):
    """The blind HOCBF rows raised by one constant worst-case margin (module docstring).

    Args:
        region: the operating region's samples (e.g. ``OperatingRegion.from_data`` of the training
            data). The margin is computed at the episode's first observation.
    """

    def __init__(self, scene: Scene, model, region: OperatingRegion, settings: FilterSettings = FilterSettings(),
                 model_error: torch.Tensor | None = None):
        super().__init__(scene, model, settings, measurement_aware=False, model_error=model_error)
        check_region(region, scene)
        self.region = region
        self.margin: torch.Tensor | None = None

    def reset(self, episode: Episode) -> None:
        self.margin = None

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        u_nom = self.clamp(u_nom)
        if self.margin is None:
            z, env, env_radius = region_samples(self.region, obs)
            self.margin = constant_margin(self.scene, self.model, self.settings, z, env,
                                          self.region.max_radius().to(z), env_radius, self.model_error,
                                          chunk=obs.env.shape[0])
        rows = self.rows(obs, u_nom, aware=False, fused=True)
        margin = self.margin.expand_as(rows.l)
        return self.solve(u_nom, rows.A, rows.l + margin, margin)
