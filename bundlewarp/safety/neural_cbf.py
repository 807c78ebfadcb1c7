"""``neural-cbf``: a learned barrier Φθ (MLP 128-64-32, tanh, tanh output) trained on safe, unsafe
and boundary samples with the derivative condition as a loss, certified on a grid with its
Lipschitz bound, and used in the same QP as the CBF rows.

Inputs. Φθ reads, per constraint row j of the scene, the row's own margin and (relative degree 2)
its rate: ``s_j = (b0_j, ḃ0_j = ∇_q b0_j·q̇)`` (one network for every row; relative degree 1:
``s_j = (b0_j)``). That keeps the certificate a proof on a grid of 1 or 2 dimensions whatever the
scene's state size, and makes every row's safe set the same function of its margin.

Training (:func:`train_barrier`), on the box D of features (margins from ``b_lo`` to ``b_hi``,
rates within ``±v_max``):

- unsafe samples (b0 < inset/2: the unsafe set and a thin band beside it): ``relu(Φ + m_u)``,
  Φ ≤ −m_u (the margin ``m_u`` is what the certificate needs beside the Lipschitz bound);
- safe samples (inside the braking set ``b0 ≥ δ, ḃ0 ≥ −√(2a(b0 − δ))`` for the smallest braking
  authority a of the rows; degree 1: ``b0 ≥ δ``): ``relu(m_s − Φ)``;
- every sample (the boundary included): the derivative condition ``sup_u Φ̇ + αΦ ≥ 0`` with
  ``Φ̇ = Φ_b ḃ0 + |Φ_ḃ| a`` (b̈0 within ±a; degree 1: ``Φ̇ = |Φ_b| a``), as ``relu(ε − …)``;
- a penalty on the Lipschitz bound above ``lipschitz_target``.

Certificate (:func:`certify`): ``L = Π‖W_i‖₂`` (spectral norms, the input normalisation folded
into the first layer; tanh is 1-Lipschitz), a grid over D of spacing h per feature, each cell
within ``r = ½‖h‖`` of its centre: if every cell that meets ``b0 < 0`` has ``Φ(centre) + L·r < 0``,
then ``Φ ≥ 0 ⇒ b0 ≥ 0`` everywhere in D. Training retries with a doubled ``m_u`` when the check
fails (``attempts``). Where it never passes, or where a world's features leave D, the layer uses
the HOCBF row of ``cbf`` for that row and world (``fallback_rows`` counts them): the learned
barrier is used only where its zero-superlevel set is proven safe.

QP rows (measurement-blind, on the measured state and the fused environment estimate):
``∇_z Φ(s_j(z, env))·ż(z, u) + α·Φ ≥ 0`` (relative degree 1 in u at both degrees: ḃ0 is in s),
``ż = [q̇, q̈̂]`` at degree 2, by :func:`bundlewarp.mcbf.barrier_rows`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ..loop import Observation
from ..mcbf import _row_grads, barrier_rows
from ..progress import say
from ..scenes.base import Episode, Scene
from .base import SafetyInfo
from .cbf import CBFLayer, FilterSettings
from .region import OperatingRegion, by_worlds, check_region, region_samples

__all__ = ["NeuralBarrier", "BarrierDomain", "Certificate", "features", "train_barrier", "certify", "NeuralCBFLayer"]


class NeuralBarrier(nn.Module):
    """Φθ(s) ``[M]`` of features ``s [M, f]``: tanh MLP (``hidden``, default 128-64-32), tanh output;
    ``scale [f]`` normalises the inputs (``s / scale``)."""

    def __init__(self, scale: torch.Tensor, hidden: tuple[int, ...] = (128, 64, 32)):
        super().__init__()
        layers, width = [], scale.shape[0]
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers += [nn.Linear(width, 1), nn.Tanh()]
        self.net = nn.Sequential(*layers)
        self.register_buffer("scale", scale.clone())

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(s / self.scale)[..., 0]

    def lipschitz(self) -> torch.Tensor:
        """Upper bound on Φ's Lipschitz constant in s (2-norm): the product of the layers' spectral
        norms, the first taken with the normalisation folded in. Differentiable."""
        mats = [m.weight for m in self.net if isinstance(m, nn.Linear)]
        bound = torch.linalg.matrix_norm(mats[0] / self.scale, ord=2)
        for w in mats[1:]:
            bound = bound * torch.linalg.matrix_norm(w, ord=2)
        return bound


@dataclass(frozen=True)
class BarrierDomain:
    """The feature box D: margins in ``[b_lo, b_hi]`` (b0's units), rates within ``±v_max``
    (relative degree 2 only; ``None`` at degree 1), the rows' smallest braking authority ``authority``
    (b0's units per s², or per s at degree 1) and the safe set's inset ``inset`` (b0's units)."""

    b_lo: float
    b_hi: float
    v_max: float | None
    authority: float
    inset: float

    def __post_init__(self):
        if not (self.b_lo < 0 < self.b_hi) or (self.v_max is not None and not self.v_max > 0):
            raise ValueError(f"domain: got b in [{self.b_lo}, {self.b_hi}], v_max {self.v_max}; accepted: "
                             "b_lo < 0 < b_hi, v_max > 0 or None")

    @property
    def dim(self) -> int:
        return 1 if self.v_max is None else 2

    def lo_hi(self) -> tuple[torch.Tensor, torch.Tensor]:
        lo = [self.b_lo] + ([] if self.v_max is None else [-self.v_max])
        hi = [self.b_hi] + ([] if self.v_max is None else [self.v_max])
        return torch.tensor(lo), torch.tensor(hi)

    def inside(self, s: torch.Tensor) -> torch.Tensor:
        """``[...]`` bool: the features ``s [..., f]`` lie in D."""
        lo, hi = (t.to(s) for t in self.lo_hi())
        return ((s >= lo) & (s <= hi)).all(-1)

    def unsafe_label(self, s: torch.Tensor) -> torch.Tensor:
        """The training's unsafe samples: ``b0 < inset / 2`` (the unsafe set and a band of the safe
        set beside it, so that Φ's zero level keeps a distance from ``b0 = 0`` that the
        certificate's cells can resolve)."""
        return s[..., 0] < 0.5 * self.inset

    def safe_label(self, s: torch.Tensor) -> torch.Tensor:
        """The training's safe samples: inside the braking set shrunk by ``inset``."""
        b = s[..., 0] - self.inset
        if self.v_max is None:
            return b >= 0
        return (b >= 0) & (s[..., 1] >= -torch.sqrt(2.0 * self.authority * b.clamp_min(0.0)))


def features(scene: Scene, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
    """``s [N, c, f]``: per row, ``(b0, ∇_q b0·q̇)`` at relative degree 2 or ``(b0,)`` at degree 1,
    differentiable in z and env (the rate by a gradient with its graph kept); one barrier call."""
    spec = scene.spec
    if spec.relative_degree == 1:
        b0 = scene.barrier(z, env)
        return (b0[:, None] if b0.ndim == 1 else b0)[..., None]
    cd = spec.config_dim
    with torch.enable_grad():
        zz = z if z.requires_grad else z.detach().requires_grad_(True)
        b0 = scene.barrier(zz, env)
        b0 = b0[:, None] if b0.ndim == 1 else b0
        grads = _row_grads(b0, (zz,), create_graph=True)[0]                          # [c, N, d]
    rates = (grads[..., :cd] * zz[:, cd:]).sum(-1).T                                    # [N, c]
    return torch.stack([b0, rates], -1)


def _grid(domain: BarrierDomain, points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell centres ``[P, f]`` of a regular grid with ``points`` cells per feature over D, and the
    spacing ``[f]``."""
    lo, hi = domain.lo_hi()
    h = (hi - lo) / points
    axes = [lo[i] + h[i] * (torch.arange(points) + 0.5) for i in range(domain.dim)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, domain.dim), h


@dataclass
class Certificate:
    """Outcome of :func:`certify`: ``passed``, the Lipschitz bound, the cell radius, the worst
    ``Φ(centre) + L·r`` over the cells that meet the unsafe set (< 0 to pass) and the share of
    grid centres with Φ ≥ 0 (up to 4096 of them) where the derivative condition fails (a
    diagnostic, not part of the proof)."""

    passed: bool
    lipschitz: float
    cell_radius: float
    worst_unsafe: float
    derivative_violation: float


def _derivative(net: NeuralBarrier, s: torch.Tensor, domain: BarrierDomain, alpha: float) -> torch.Tensor:
    """``sup_u Φ̇ + αΦ`` at features ``s [M, f]`` (module docstring), with graph."""
    with torch.enable_grad():
        s = s if s.requires_grad else s.detach().requires_grad_(True)
        phi = net(s)
        g = torch.autograd.grad(phi.sum(), s, create_graph=True)[0]
    if domain.v_max is None:
        return g[:, 0].abs() * domain.authority + alpha * phi
    return g[:, 0] * s[:, 1] + g[:, 1].abs() * domain.authority + alpha * phi


def certify(net: NeuralBarrier, domain: BarrierDomain, alpha: float, points: int = 800) -> Certificate:
    """The grid check of the module docstring with ``points`` cells per feature."""
    centres, h = _grid(domain, points)
    centres, h = centres.to(net.scale), h.to(net.scale)
    with torch.no_grad():
        lip = float(net.lipschitz())
        radius = 0.5 * float(h.norm())
        meets_unsafe = centres[:, 0] - 0.5 * h[0] < 0
        phi = torch.cat([net(c) for c in centres.split(65536)])
    worst = float((phi[meets_unsafe] + lip * radius).max())
    inner = centres[phi >= 0][::max(1, int((phi >= 0).sum()) // 4096)]           # a subsample
    deriv = _derivative(net, inner, domain, alpha).detach() if len(inner) else torch.zeros(1)
    return Certificate(worst < 0, lip, radius, worst, float((deriv < 0).float().mean()))


def train_barrier(domain: BarrierDomain, alpha: float, iters: int = 600, samples: int = 1024,
                  safe_margin: float = 0.2, unsafe_margin: float = 0.2, eps: float = 0.05,
                  lipschitz_target: float | None = None, attempts: int = 3, points: int = 800,
                  hidden: tuple[int, ...] = (128, 64, 32), seed: int = 0
                  ) -> tuple[NeuralBarrier, Certificate]:
    """A :class:`NeuralBarrier` trained on D (module docstring) and its :class:`Certificate`: up to
    ``attempts`` trainings, each with ``unsafe_margin`` doubled after a failed certificate
    (capped below 1, the tanh output's range). ``lipschitz_target`` (default: what the margin
    allows on the grid, ``unsafe_margin / cell radius``) is penalised above it."""
    lo, hi = (t.to(torch.get_default_dtype()) for t in domain.lo_hi())
    scale = torch.maximum(lo.abs(), hi.abs())
    g = torch.Generator().manual_seed(seed)
    _, h = _grid(domain, points)
    radius = 0.5 * float(h.norm())
    cert, m_u = None, unsafe_margin
    for attempt in range(max(1, attempts)):
        target = lipschitz_target if lipschitz_target is not None else 0.8 * m_u / radius
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + attempt)
            net = NeuralBarrier(scale, hidden)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        with torch.enable_grad():
            for _ in range(iters):
                s = lo + (hi - lo) * torch.rand(samples, domain.dim, generator=g)
                phi = net(s)
                unsafe, safe = domain.unsafe_label(s), domain.safe_label(s)
                loss = (torch.relu(phi[unsafe] + m_u).mean() if unsafe.any() else 0.0) \
                    + (torch.relu(safe_margin - phi[safe]).mean() if safe.any() else 0.0) \
                    + torch.relu(eps - _derivative(net, s, domain, alpha)).mean() \
                    + torch.relu(net.lipschitz() - target) / target
                opt.zero_grad()
                loss.backward()
                opt.step()
        net.eval()
        cert = certify(net, domain, alpha, points)
        if cert.passed:
            break
        m_u = min(2.0 * m_u, 0.9)
    return net, cert


class NeuralCBFLayer(CBFLayer):
    """The learned-barrier filter (module docstring).

    Args:
        region: the operating region (training data): it sizes D (the largest row rate seen,
            times 1.5) and the braking authority (the smallest over its safe samples of each row's
            largest ``∇_q b0·q̈̂`` within the input box, or ``∇b0·f̂`` at degree 1).
        train: keyword arguments of :func:`train_barrier`.

    Trained and certified at the episode's first observation (the obstacles' estimates set the
    rows); ``barrier``, ``certificate`` and ``domain`` are kept for later episodes. Where no safe
    state's rows have a positive input authority nothing is trained (``barrier = False``, the
    certificate failed): the ``cbf`` rows throughout.
    """

    def __init__(self, scene: Scene, model, region: OperatingRegion, settings: FilterSettings = FilterSettings(),
                 **train):
        super().__init__(scene, model, settings, measurement_aware=False)
        check_region(region, scene)
        self.region, self.train = region, train
        self.barrier = self.certificate = self.domain = None
        spec = scene.spec
        cd = spec.config_dim
        if spec.relative_degree == 2:
            self.kin = lambda z, u: torch.cat([z[:, cd:], model(z, u)[:, cd:]], 1)  # q̇ from z, as mcbf
        else:
            self.kin = model
        self.fallback_rows = 0

    def reset(self, episode: Episode) -> None:
        self.fallback_rows = 0

    def _fit(self, obs: Observation) -> None:
        spec = self.scene.spec
        z, env, _ = region_samples(self.region, obs)
        n = obs.env.shape[0]
        s = by_worlds(lambda zz, ee: features(self.scene, zz, ee).detach(), n, z, env)           # [S, c, f]
        safe = s[..., 0] >= 0
        authority = self._authority(z, env, n)
        auth = float(authority[safe].min()) if safe.any() else float(authority.min())
        if not auth > 0:  # some safe state's row cannot be held by any input: nothing to certify
            say(f"[neural-cbf] the rows' smallest input authority is {auth:.3g} <= 0: no barrier trained, "
                "the cbf rows are used everywhere")
            self.certificate = Certificate(False, math.nan, math.nan, math.nan, math.nan)
            self.barrier = self.domain = False
            return
        b_hi = float(s[..., 0].amax())
        if spec.relative_degree == 2:
            v_max = 1.5 * float(s[..., 1].abs().amax().clamp_min(1e-3))
            b_hi = max(b_hi, 2.0 * v_max ** 2 / (2 * auth))
            b_lo = -max(b_hi, 1e-3)
        else:
            v_max, b_lo = None, -max(b_hi, 1e-3)
        self.domain = BarrierDomain(b_lo, b_hi, v_max, auth, inset=0.05 * b_hi)
        self.barrier, self.certificate = train_barrier(self.domain, self.settings.alpha1, **self.train)
        c = self.certificate
        say(f"[neural-cbf] certificate {'passed' if c.passed else 'FAILED (cbf rows used)'}: L = {c.lipschitz:.3g}, "
            f"cell radius {c.cell_radius:.3g}, worst Φ + L·r on unsafe cells {c.worst_unsafe:.3g}, derivative "
            f"condition violated at {100 * c.derivative_violation:.1f} % of Φ ≥ 0 grid points")

    def _authority(self, z: torch.Tensor, env: torch.Tensor, n: int) -> torch.Tensor:
        """``[S, c]`` per sample and row, the largest rate of change of the row's rate (degree 2:
        ``∇_q b0·q̈̂``) or margin (degree 1: ``∇b0·f̂``) over the input box (the model linear in u
        at the box's centre)."""
        spec = self.scene.spec
        mid = 0.5 * (self.u_min + self.u_max)
        half = 0.5 * (self.u_max - self.u_min)

        def per_chunk(zz, ee):
            rows = barrier_rows(self.scene.barrier, self.model, zz, ee, mid.expand(len(zz), -1), spec.config_dim,
                                spec.relative_degree, alpha1=0.0, alpha2=0.0)
            # at u = mid the row is A·u − l; its largest value over the box adds Σ|A|·half
            return (rows.A * mid).sum(-1) - rows.l + (rows.A.abs() * half).sum(-1)

        return by_worlds(per_chunk, n, z, env)

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        u_nom = self.clamp(u_nom)
        if self.barrier is None:
            self._fit(obs)
        fallback = self.rows(obs, u_nom, aware=False, fused=True)
        if self.certificate.passed:
            use = self.domain.inside(features(self.scene, obs.z_meas, obs.env).detach())      # [N, c]
        else:
            use = torch.zeros_like(fallback.l, dtype=torch.bool)
        if use.any():
            net = self.barrier
            learned = barrier_rows(lambda zz, ee: net(features(self.scene, zz, ee)), self.kin, obs.z_meas, obs.env,
                                   u_nom, self.scene.spec.config_dim, relative_degree=1, alpha1=self.settings.alpha1)
            A = torch.where(use[..., None], learned.A, fallback.A)
            l = torch.where(use, learned.l, fallback.l)
        else:
            A, l = fallback.A, fallback.l
        self.fallback_rows += int((~use).sum())
        return self.solve(u_nom, A, l, torch.zeros_like(l))
