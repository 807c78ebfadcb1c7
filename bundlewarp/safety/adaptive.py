"""``adapt-safe`` (Taylor & Ames 2020, adaptive control barrier functions, aCBF): the learned model
plus unknown physical parameters that enter linearly, ``ż_driven = f̂(z, u) + Y(z, u)·θ``, an
online estimate θ̂ per world and barrier row, and the adaptive safety condition.

Parameters (``θ``: the deviation of the world's true constants from those the learned model
averages over), with the regressor in the model's driven channels (:mod:`bundlewarp.safety.lie`):

- one input gain per input ``k`` (``Y = ∂f̂/∂u_k · u_k``): the quadrotor's mass and thrust
  coefficient (the thrust per commanded acceleration), the reactor's jacket heat transfer per
  coolant degree and the feed's per litre;
- one constant bias per driven channel (``Y = e_i``): the quadrotor's gravity (and its hover
  thrust error), the reactor's heat-release and feed-temperature offsets about the operating point;
- one linear damping per driven channel on its own rate (``Y = rate_i e_i``: q̇ at relative degree
  2, z at degree 1): the quadrotor's drag per kg, the reactor's heat transfer per degree of T.

The kinetic constant enters through the Arrhenius rate, which no learned-model regressor isolates:
its per-world spread is absorbed by the bias' bounds. The parameter set Θ (a box on θ, containing
0) is the range of the per-world least-squares fits of θ on the training data (each data world has
its own constants; ridge-regularised), widened by ``widen`` of its width on each side, the input
gains kept above −1 (:func:`parameter_set`).

The adaptive CBF for row ``j`` is ``h_a = h_j`` (``b0`` or the HOCBF's ``ψ1``; it does not depend
on θ̂, so the tuning function is ``Λ = θ̂ − Γ(∂h_a/∂θ̂)ᵀ = θ̂``). Update law and condition:

    θ̂_j' = −Γ_j (∂h_j/∂x · Y)ᵀ,           ∂h_j/∂x (f̂ + Y Λ_j + g u) ≥ −α (h_j − c_j),

projected onto Θ (a box and a diagonal Γ: clamping; the projection only raises Ḣ). With
``H_j = h_j − ½ θ̃ᵀ Γ_j⁻¹ θ̃`` the law cancels the unknown ``∂h_j/∂x Y θ̃`` term, so ``Ḣ_j`` is the
left side of the condition. Taylor & Ames's condition is ``≥ 0`` (``relaxed=False``: H never
decreases); the default adds the class-K term on ``h − c_j`` with ``c_j = max_Θ ½ θ̃ᵀΓ_j⁻¹θ̃``
(Lopez, Slotine & How 2021's robust aCBF), which keeps ``Ḣ ≥ −α H`` for every θ in Θ. Either way
``H_j(0) ≥ 0`` is needed, for every θ in Θ: Γ_j = κ_j diag(Δ²) with Δ the width of Θ, so that
``c_j = p/(2κ_j) = ρ·h_j(x0)`` (``ρ = budget``), and then ``h_j ≥ H_j ≥ 0`` along the whole episode:
safe for any θ in Θ, in continuous time and on the true state. A row with ``h_j(x0) ≤ h_floor``
gets κ for ``h_floor`` (its H(0) may then be negative: no guarantee for that row; counted in
``unguaranteed``). Measurement-blind: the measured state and the fused environment estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..loop import Observation
from ..mcbf import _model_jacobians
from ..scenes.base import Episode, Scene
from .base import SafetyInfo
from .cbf import CBFLayer, FilterSettings
from .lie import LieRows, lie_rows
from .residual_data import residual_samples

__all__ = ["ParameterLayout", "ParameterSet", "parameter_set", "regressor", "AdaptiveCBFLayer"]


@dataclass(frozen=True)
class ParameterLayout:
    """The order of θ, defined here once: ``[gain per input (m), bias per driven channel (k),
    damping per driven channel on its rate (k)]``, ``p = m + 2k``."""

    inputs: int
    channels: int

    @classmethod
    def of(cls, spec) -> "ParameterLayout":
        """The layout of a scene: its inputs and the channels the model drives (q̈ at relative
        degree 2, every channel at degree 1)."""
        k = spec.learn_dim - spec.config_dim if spec.relative_degree == 2 else spec.learn_dim
        return cls(spec.control_dim, k)

    @property
    def size(self) -> int:
        return self.inputs + 2 * self.channels

    @staticmethod
    def columns(input_terms: torch.Tensor, channel: torch.Tensor, rate: torch.Tensor) -> torch.Tensor:
        """The regressor's columns ``[..., p]`` in this order: ``input_terms [..., m]`` (each input's
        term of the model, ``∂f̂/∂u_k·u_k``, as seen through ``channel``), ``channel [..., k]`` (what a
        unit error of each driven channel adds: the identity for ``Y`` itself, a row's gradient for
        ``∂h/∂x·Y``) and ``rate [..., k]`` (broadcast against ``channel``)."""
        return torch.cat([input_terms, channel, channel * rate], -1)

    def gains(self, theta: torch.Tensor) -> torch.Tensor:
        """The input gains ``[..., m]`` of ``theta [..., p]``."""
        return theta[..., :self.inputs]


class ParameterSet:
    """A box ``lo ≤ θ ≤ hi`` (``[p]`` each, ``lo ≤ 0 ≤ hi``) of the unknown parameters, in the order
    of :class:`ParameterLayout`."""

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor):
        if lo.shape != hi.shape or lo.ndim != 1 or not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            raise ValueError(f"lo/hi: shapes {tuple(lo.shape)}, {tuple(hi.shape)}; accepted: equal [p], finite")
        if (lo > 0).any() or (hi < 0).any():
            raise ValueError("lo/hi: accepted: lo <= 0 <= hi (the model's own parameters, θ = 0, inside the set)")
        self.lo, self.hi = lo, hi

    @property
    def width(self) -> torch.Tensor:
        """``[p]`` the largest |θ − θ̂| for θ, θ̂ both in the box (at least 1e-9)."""
        return (self.hi - self.lo).clamp_min(1e-9)


def regressor(rows: LieRows, u: torch.Tensor) -> torch.Tensor:
    """``∂h/∂x · Y(z, u)`` ``[N, c, p]`` (:class:`ParameterLayout`), from the rows' input terms ``A``,
    gradients and rates, at the control ``u [N, m]``."""
    return ParameterLayout.columns(rows.A * u[:, None], rows.grad, rows.rate[:, None])


def parameter_set(data: dict, model, scene: Scene, widen: float = 0.25, ridge: float = 0.1, min_gain: float = -0.5,
                  window: int = 10, max_per_world: int = 512) -> ParameterSet:
    """Θ from the training ``data`` (module docstring): per data world, the ridge-regularised
    least-squares θ of the model's residual on the regressor (all driven channels stacked; the
    columns scaled to unit norm, ``ridge`` the penalty there, which shrinks directions the data
    barely excite, e.g. damping at low speed, toward the model's own value instead of fitting
    the derivative targets' noise), then the range over worlds, widened by ``widen`` of its width
    on each side, extended to contain 0, and the gains kept at or above ``min_gain`` (> −1: every
    input acts in the direction the learned model says, with at least ``1 + min_gain`` of its
    strength; a gain estimate below −1 would flip the filter's rows)."""
    if not widen >= 0 or not ridge >= 0:
        raise ValueError(f"widen/ridge: got {widen}, {ridge}; accepted: >= 0")
    if not -1.0 < min_gain <= 0.0:
        raise ValueError(f"min_gain: got {min_gain}; accepted: -1 < min_gain <= 0")
    spec = scene.spec
    first = spec.config_dim if spec.relative_degree == 2 else 0
    rs = residual_samples(data, model, first, window=window, max_per_world=max_per_world)
    _, _, ju = _model_jacobians(model, rs.z, rs.u, first, wrt_z=False)          # [S, k, m]
    layout = ParameterLayout.of(spec)
    k = layout.channels
    rate = rs.z[:, spec.config_dim:] if spec.relative_degree == 2 else rs.z
    eye = torch.eye(k, dtype=rs.z.dtype, device=rs.z.device).expand(len(rs.z), k, k)
    Y = layout.columns(ju * rs.u[:, None], eye, rate[:, None])                  # [S, k, p]
    n = int(rs.world.max()) + 1
    fits = []
    for w in range(n):  # one small least-squares problem per data world (a fit, not a rollout)
        pick = rs.world == w
        Yw, rw = Y[pick].reshape(-1, Y.shape[-1]).double(), rs.residual[pick].reshape(-1, 1).double()
        scale = Yw.norm(dim=0).clamp_min(1e-12)
        Yn = Yw / scale
        gram = Yn.T @ Yn + ridge * torch.eye(Yn.shape[1], dtype=Yn.dtype)
        fits.append((torch.linalg.solve(gram, Yn.T @ rw)[:, 0] / scale).to(rs.z.dtype))
    th = torch.stack(fits)
    lo, hi = th.amin(0), th.amax(0)
    pad = widen * (hi - lo)
    lo, hi = (lo - pad).clamp_max(0.0), (hi + pad).clamp_min(0.0)
    lo = torch.cat([layout.gains(lo).clamp_min(min_gain), lo[layout.inputs:]])
    return ParameterSet(lo, hi)


class AdaptiveCBFLayer(CBFLayer):
    """The adaptive CBF filter (module docstring).

    Args:
        params: the parameter set Θ (:func:`parameter_set`).
        relaxed: the class-K term on ``h − c`` (default) or Taylor & Ames's ``Ḣ ≥ 0``.
        budget: ρ in (0, 1), the share of ``h_j(x0)`` the parameter term ``c_j`` may take.
        h_floor: smallest ``h_j(x0)`` that κ_j is sized for (h's units).

    After each ``act``: ``theta [N, c, p]`` the estimates, ``gamma [N, c, p]`` the diagonal of Γ,
    ``offset [N, c]`` the c_j, ``unguaranteed [N, c]`` bool (rows with ``h_j(x0) ≤ h_floor``).
    """

    def __init__(self, scene: Scene, model, params: ParameterSet, settings: FilterSettings = FilterSettings(),
                 relaxed: bool = True, budget: float = 0.5, h_floor: float = 1e-3):
        super().__init__(scene, model, settings, measurement_aware=False)
        if not 0.0 < budget < 1.0:
            raise ValueError(f"budget: got {budget}; accepted: 0 < budget < 1")
        if not h_floor > 0:
            raise ValueError(f"h_floor: got {h_floor}; accepted: > 0")
        self.layout = ParameterLayout.of(scene.spec)
        if (self.layout.gains(params.lo) <= -1).any():
            raise ValueError("params: a gain bound <= -1 would flip the input's sign; accepted: lo > -1 for the gains")
        if params.lo.shape[0] != self.layout.size:
            raise ValueError(f"params: {params.lo.shape[0]} parameters; accepted: {self.layout.size} "
                             f"(gain per input, bias and damping per driven channel)")
        dev = scene.device
        self.params = ParameterSet(params.lo.to(dev), params.hi.to(dev))
        self.relaxed, self.budget, self.h_floor = relaxed, float(budget), float(h_floor)
        self.theta = None

    def reset(self, episode: Episode) -> None:
        self.theta = None

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        u_nom = self.clamp(u_nom)
        s = self.settings
        rows = lie_rows(self.scene, self.model, obs.z_meas, obs.env, u_nom, s.alpha1, s.alpha2)
        p = self.params.lo.shape[0]
        if self.theta is None:  # Γ_j sized so that c_j = ρ h_j(x0): H_j(0) ≥ 0 for every θ in Θ
            n, c = rows.h.shape
            self.unguaranteed = rows.h <= self.h_floor
            kappa = p / (2.0 * self.budget * rows.h.clamp_min(self.h_floor))        # [N, c]
            self.gamma = kappa[..., None] * self.params.width ** 2                  # [N, c, p]
            self.offset = p / (2.0 * kappa)
            self.theta = torch.zeros(n, c, p, dtype=rows.h.dtype, device=rows.h.device)
        lam = self.theta                                   # Λ = θ̂: h_a does not depend on θ̂
        # ∂h/∂x·Y·Λ = (A ∘ gains)·u + the regressor's u-free columns (bias, damping)·Λ
        A = rows.A * (1.0 + self.layout.gains(lam))
        extra = (regressor(rows, torch.zeros_like(u_nom)) * lam).sum(-1)
        if self.relaxed:
            l, raised = rows.bound(extra, self.offset), rows.gain * self.offset
        else:
            l, raised = -(rows.drift + extra), rows.gain * rows.h   # Ḣ ≥ 0: no class-K term
        u, info = self.solve(u_nom, A, l, raised)
        with torch.no_grad():  # the law, one Euler step over the control period, projected onto Θ
            step = -self.gamma * regressor(rows, u)
            self.theta = torch.clamp(self.theta + self.scene.spec.dt * step, self.params.lo, self.params.hi)
        return u, info
