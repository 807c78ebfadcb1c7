"""The HOCBF safety filter on a learned model, measurement-blind (``cbf``) or measurement-aware
(``mcbf``, ours): rows from :func:`bundlewarp.mcbf.barrier_rows`, solved by
:class:`bundlewarp.filter.SafetyFilter` for the whole batch."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..filter import SafetyFilter
from ..loop import Observation
from ..mcbf import BarrierRows, barrier_rows
from ..scenes.base import Scene
from .base import SafetyInfo, SafetyLayer

__all__ = ["FilterSettings", "CBFLayer"]


@dataclass(frozen=True)
class FilterSettings:
    """HOCBF gains (1/s) and the QP backend."""

    alpha1: float = 4.0
    alpha2: float = 4.0
    backend: str = "auto"


class CBFLayer(SafetyLayer):
    """``min ‖u − u_nom‖²`` (in ``spec.control_scale`` units) subject to the scene's barrier rows.

    Args:
        model: the learned ``f̂(z, u) -> ż`` the rows are built from.
        measurement_aware: use the fiber radii, the fused environment estimate with its certified
            radii and ``model_error`` (mcbf); otherwise each reading is taken as exact (cbf).
        model_error: ``[d]`` bound on the model's error per learned-state channel (mcbf only).
    """

    def __init__(self, scene: Scene, model, settings: FilterSettings = FilterSettings(),
                 measurement_aware: bool = True, model_error: torch.Tensor | None = None):
        super().__init__(scene)
        self.model, self.settings = model, settings
        self.aware, self.model_error = measurement_aware, model_error
        spec = scene.spec
        self.scale = None if spec.control_scale is None else torch.tensor(spec.control_scale, device=scene.device)
        self.filter = SafetyFilter(backend=settings.backend)

    #: where a measurement-blind layer reads the environment: this step's reading (False, ``cbf``)
    #: or the fused estimate (True), in both cases taken as exact
    blind_reads_fused: bool = False

    def rows(self, obs: Observation, u_nom: torch.Tensor, aware: bool | None = None,
             fused: bool | None = None) -> BarrierRows:
        """The barrier rows at ``obs`` linearised at ``u_nom``: measurement-aware or blind (``aware``;
        default the layer's own), on the fused environment estimate or this step's reading
        (``fused``; default: fused when aware, else :attr:`blind_reads_fused`)."""
        s, spec = self.settings, self.scene.spec
        aware = self.aware if aware is None else aware
        fused = (aware or self.blind_reads_fused) if fused is None else fused
        z_radius, env_radius, model_error = self.uncertainty(obs, u_nom, aware)
        return barrier_rows(self.scene.barrier, self.model, obs.z_meas, obs.env if fused else obs.env_now, u_nom,
                            spec.config_dim, spec.relative_degree, alpha1=s.alpha1, alpha2=s.alpha2,
                            z_radius=z_radius, env_radius=env_radius, model_error=model_error)

    def uncertainty(self, obs: Observation, u_nom: torch.Tensor, aware: bool
                    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
        """What the rows carry, ``(z_radius [N, d], env_radius [N, B], model_error [d] or [N, d])``
        (:func:`~bundlewarp.mcbf.barrier_rows`): the fiber radii and the model's error bound when
        ``aware``, nothing (every reading exact) otherwise."""
        return (obs.z_radius, obs.env_radius, self.model_error) if aware else (None, None, None)

    def solve(self, u_nom: torch.Tensor, A: torch.Tensor, l: torch.Tensor, margin: torch.Tensor
              ) -> tuple[torch.Tensor, SafetyInfo]:
        """The QP on rows ``A [N, c, m] u ≥ l [N, c]``; ``margin [N, c]`` is reported as is."""
        u, info = self.filter.solve(u_nom, A, l, self.u_min, self.u_max, scale=self.scale)
        return u, SafetyInfo(info.status.to(torch.int8), info.slack.float(), margin)

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        u_nom = self.clamp(u_nom)
        rows = self.rows(obs, u_nom)
        return self.solve(u_nom, rows.A, rows.l, rows.margin)
