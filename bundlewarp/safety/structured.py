"""``struct-cbf`` (Taylor, Singletary, Yue & Ames 2020, learning for safety-critical control with
CBFs): episodic learning of the residual of the barrier condition's time derivative, which is
affine in the control, ``ḣ_true − ḣ_model = a(x) + b(x)·u``, used in the CBF-QP.

The residual of every row is taken through the structure of :mod:`bundlewarp.safety.lie`: the
model's error acts on ḣ_j only through the driven channels, ``a_j = grad_j·φ(z)``,
``b_j = grad_j·Φ(z)`` with ``φ(z) [k]`` and ``Φ(z) [k, m]`` one small network (:class:`Residual`).
So one learned residual serves every row, obstacle and episode, and a fit on the coordinates'
ḣ residuals (the barriers ``h = z_i`` of the driven channels) fits every row's. Targets: finite
differences of the measured trajectories minus the model (:mod:`bundlewarp.safety.residual_data`).

Episodes: the first fit uses the run's training data (the data-collection episodes); the layer
records every episode it filters and refits on all data so far at the next ``reset`` (the
paper's episodic loop: run, collect, learn, run again). Rows, measurement-blind:
``drift_j + a_j + (A_j + b_j)·u + α h_j ≥ 0`` on the measured state and the fused environment estimate.
"""

from __future__ import annotations

import torch
from torch import nn

from ..loop import Observation
from ..scenes.base import Episode, Scene
from .base import SafetyInfo
from .cbf import CBFLayer, FilterSettings
from .lie import lie_rows
from .residual_data import ResidualSamples, residual_samples

__all__ = ["Residual", "fit_residual", "StructuredCBFLayer"]


class Residual(nn.Module):
    """``(φ [N, k], Φ [N, k, m])`` of ``z [N, d]``: a tanh MLP (``hidden`` widths) on the
    normalised state; outputs in the residual's units (driven channels per second, per unit u)."""

    def __init__(self, d: int, k: int, m: int, hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.k, self.m = k, m
        layers, width = [], d
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, k * (1 + m)))
        self.net = nn.Sequential(*layers)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        for name in ("z_mean", "z_std", "r_std"):
            self.register_buffer(name, torch.zeros(0))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net((z - self.z_mean) / self.z_std)
        out = out.reshape(z.shape[0], self.k, 1 + self.m) * self.r_std[:, None]
        return out[..., 0], out[..., 1:]

    def predict(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``φ(z) + Φ(z) u`` ``[N, k]``."""
        phi, Phi = self(z)
        return phi + (Phi * u[:, None]).sum(-1)


def fit_residual(samples: ResidualSamples, hidden: tuple[int, ...] = (64, 64), iters: int = 1000,
                 batch: int = 4096, lr: float = 1e-2, weight_decay: float = 1e-5, seed: int = 0) -> Residual:
    """A :class:`Residual` fitted by Adam to ``samples`` (mean squared error per channel over each
    channel's variance), ``iters`` steps of minibatches of ``batch`` drawn under ``seed``."""
    if iters < 1 or batch < 1:
        raise ValueError(f"iters/batch: got {iters}, {batch}; accepted: >= 1")
    z, u, r = samples.z, samples.u, samples.residual
    g = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = Residual(z.shape[1], r.shape[1], u.shape[1], hidden).to(z)
    net.z_mean, net.z_std = z.mean(0), z.std(0).clamp_min(1e-6)
    net.r_std = r.std(0).clamp_min(1e-9) if len(r) > 1 else r.abs().mean(0).clamp_min(1e-9)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    with torch.enable_grad():
        for _ in range(iters):
            pick = torch.randint(len(z), (min(batch, len(z)),), generator=g).to(z.device)
            err = (net.predict(z[pick], u[pick]) - r[pick]) / net.r_std
            loss = (err ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return net.eval()


class StructuredCBFLayer(CBFLayer):
    """The learned-residual CBF filter (module docstring).

    Args:
        data: the training trajectories (``collect_transitions``): the first episodes' data.
        window: finite-difference window (steps) of the derivative targets.
        fit: keyword arguments of :func:`fit_residual`.

    ``residual`` is the current :class:`Residual`; ``episodes`` the number of its own episodes
    it has learned from.
    """

    def __init__(self, scene: Scene, model, data: dict, settings: FilterSettings = FilterSettings(),
                 window: int = 10, max_per_world: int = 2048, **fit):
        super().__init__(scene, model, settings, measurement_aware=False)
        spec = scene.spec
        self.first = spec.config_dim if spec.relative_degree == 2 else 0
        self.window, self.max_per_world, self.fit = int(window), int(max_per_world), fit
        self.samples = [self._samples(data)]
        self.residual = fit_residual(self._all(), **fit)
        self.episodes, self._record = 0, None

    def _samples(self, data: dict) -> ResidualSamples:
        return residual_samples(data, self.model, self.first, self.window, self.max_per_world)

    def _all(self) -> ResidualSamples:
        return ResidualSamples(*(torch.cat([getattr(s, k) for s in self.samples])
                                 for k in ("z", "u", "world", "residual")))

    def reset(self, episode: Episode) -> None:
        rec = self._record
        if rec is not None and len(rec["u"]) > self.window:  # learn from the episode just run
            # z at steps 0..T−1 with the controls applied there: the last control has no next state
            data = {"z_meas": torch.stack(rec["z"]), "u": torch.stack(rec["u"][:-1]),
                    "dt": torch.tensor(self.scene.spec.dt)}
            self.samples.append(self._samples(data))
            self.residual = fit_residual(self._all(), **self.fit)
            self.episodes += 1
        self._record = {"z": [], "u": []}

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        u_nom = self.clamp(u_nom)
        s = self.settings
        rows = lie_rows(self.scene, self.model, obs.z_meas, obs.env, u_nom, s.alpha1, s.alpha2)
        with torch.no_grad():
            phi, Phi = self.residual(obs.z_meas)
        a = (rows.grad * phi[:, None]).sum(-1)                                  # [N, c]
        b = torch.einsum("nck,nkm->ncm", rows.grad, Phi)
        u, info = self.solve(u_nom, rows.A + b, rows.bound(a), torch.zeros_like(a))
        if self._record is not None:
            self._record["z"].append(obs.z_meas)
            self._record["u"].append(u.detach())
        return u, info
