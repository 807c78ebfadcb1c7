"""``mr-cbf`` (Dean et al. 2020, measurement-robust CBF): the barrier condition at the perceived
state, tightened by the perception error bound through Lipschitz constants of its Lie derivatives,

    L_f b(x̂) + L_g b(x̂) u + α(b(x̂)) ≥ (a + b_u‖u‖)·ε,

which is a second-order cone constraint in u, solved exactly per world (Clarabel), not linearised.
Here the condition is each HOCBF row of ``cbf`` (``A(x̂) u − l(x̂) ≥ 0``, its drift part
``D = −l``, on the measured state and the fused environment estimate x̂ = (z, env)); ``a_j`` and
``b_j`` are the local Lipschitz constants of ``D_j`` and of ``A_j`` (operator norm) in x̂ over the
operating region (:mod:`bundlewarp.safety.region`: the largest Jacobian norm over its safe
samples, Jacobians by central differences of the rows), and ``ε = ‖(δz_max, δenv_max)‖₂`` bounds
the perception error ‖x̂ − x‖ (the region's largest radius per state component, the episode's
largest radius per environment block). No model-error term: the method robustifies perception only.

Per world: ``minimise Σ_k ((u_k − u_nom,k)/s_k)²`` subject to the c cone rows and the input box.
Worlds where ``u_nom`` already satisfies every row keep it without a solve. Rows that cannot hold
together with the box are lowered by the smallest uniform violation the box allows (each row over
its norm, in box units; a feasibility cone program first), then solved; status 0 solved, 1 slack,
2 failed (``u_nom`` clamped to the box is returned).
"""

from __future__ import annotations

import numpy as np
import torch

from ..loop import Observation
from ..mcbf import barrier_rows
from ..scenes.base import Episode, Scene
from .base import SafetyInfo
from .cbf import CBFLayer, FilterSettings
from .region import OperatingRegion, by_worlds, check_region, region_samples

__all__ = ["MRCBFLayer", "lipschitz_constants", "solve_socp"]


def lipschitz_constants(scene: Scene, model, settings: FilterSettings, z: torch.Tensor, env: torch.Tensor,
                        rel_step: float = 1e-2, chunk: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(a [c], b [c])``: per row, the largest ‖∇D_j‖₂ and ‖∂A_j/∂x̂‖₂ (spectral norm, ``[m, d+e]``)
    over the samples ``z [S, d]``, ``env [S, e]`` in the safe set (all samples for a row with none
    there), for the blind rows ``A u ≥ l`` (``D = −l``) in x̂ = (z, env). Central differences with a
    step of ``rel_step`` times each coordinate's spread over the samples (at least ``rel_step`` of
    1 % of its magnitude, or of 1e-2). ``chunk``: evaluate in chunks of that many samples (the
    scene's world count, :func:`~bundlewarp.safety.region.by_worlds`; default all at once)."""
    spec, s = scene.spec, settings
    n, d = z.shape
    u = (0.5 * (torch.tensor(spec.control_min) + torch.tensor(spec.control_max))).to(z).expand(n, -1)
    kw = dict(config_dim=spec.config_dim, relative_degree=spec.relative_degree, alpha1=s.alpha1, alpha2=s.alpha2)
    x = torch.cat([z, env], 1)
    spread = torch.maximum(x.std(0) if n > 1 else torch.zeros_like(x[0]), 1e-2 * x.abs().mean(0)).clamp_min(1e-2)
    step = rel_step * spread

    def rows_chunk(xx):
        r = barrier_rows(scene.barrier, model, xx[:, :d], xx[:, d:], u[:xx.shape[0]], **kw)
        return r.l, r.A, r.b0

    rows = lambda xx: by_worlds(rows_chunk, chunk or n, xx)  # noqa: E731

    l0, _, b0 = rows(x)
    jd, ja = [], []
    for k in range(x.shape[1]):
        e = torch.zeros_like(x)
        e[:, k] = step[k]
        lp, ap, _ = rows(x + e)
        lm, am, _ = rows(x - e)
        jd.append(-(lp - lm) / (2 * step[k]))                                     # [S, c]
        ja.append((ap - am) / (2 * step[k]))                                      # [S, c, m]
    grad_d = torch.stack(jd, -1)                                                  # [S, c, d+e]
    jac_a = torch.stack(ja, -1)                                                   # [S, c, m, d+e]
    a = grad_d.norm(dim=-1)
    b = torch.linalg.matrix_norm(jac_a, ord=2)
    safe = b0 >= 0
    keep = safe | ~safe.any(0, keepdim=True)
    mask = lambda t: torch.where(keep, t, torch.zeros_like(t))  # noqa: E731
    return mask(a).amax(0), mask(b).amax(0)


def _socp_world(u_nom, A, l, a_lip, b_lip, eps, lo, hi, scale, relax: float | None = None):
    """One world (numpy float64) in v = (u − centre)/σ, each row divided by its norm ‖σ a_j‖ (so a
    row's violation is in units of the box). ``relax=None``: the feasibility stage, the smallest
    uniform violation ``s ≥ 0`` of the rows, returns ``(s, status)``; ``relax = s``: the rows
    lowered by ``s``, the closest input, returns ``(u [m], status)``."""
    import clarabel
    import scipy.sparse as sp

    m, c = len(u_nom), len(l)
    centre, sigma = 0.5 * (lo + hi), max(float(np.max(0.5 * (hi - lo))), 1e-12)
    w = (sigma / scale) ** 2
    w = w / w.max()
    vn = (u_nom - centre) / sigma
    norms = np.maximum(np.linalg.norm(A, axis=1) * sigma, 1e-12)
    feas = relax is None
    nx = m + 1 + int(feas)                                          # [v, t, (s)]
    P = sp.csc_matrix((nx, nx)) if feas else sp.diags(np.r_[w, 0.0]).tocsc()
    q = np.r_[np.zeros(m), 0.0, 1.0] if feas else np.r_[-w * vn, 1e-8]
    # row j / n_j: σ a_j·v − ε b_j t (+ s) ≥ (l_j + ε a_j − a_j·centre) (− relax), as −(…) + s_cone = −rhs
    rows = np.hstack([sigma * A, -eps * b_lip[:, None]]) / norms[:, None]
    rhs = (l + eps * a_lip - A @ centre) / norms - (0.0 if feas else relax)
    if feas:
        rows = np.hstack([rows, np.ones((c, 1))])
    pad = np.zeros((m, nx - m))
    G = [-rows, np.hstack([np.eye(m), pad]), np.hstack([-np.eye(m), pad])]
    h = [-rhs, (hi - centre) / sigma, -(lo - centre) / sigma]
    if feas:
        G.append(np.r_[np.zeros(m + 1), -1.0][None])
        h.append(np.zeros(1))
    soc = np.zeros((m + 1, nx))                                     # (t, centre + σ v) ∈ SOC_{m+1}
    soc[0, m] = -1.0
    soc[1:, :m] = -sigma * np.eye(m)
    G.append(soc)
    h.append(np.r_[0.0, centre])
    cones = [clarabel.NonnegativeConeT(c + 2 * m + int(feas)), clarabel.SecondOrderConeT(m + 1)]
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-9
    st.max_iter = 200
    sol = clarabel.DefaultSolver(P, q, sp.csc_matrix(np.vstack(G)), np.concatenate(h), cones, st).solve()
    ok = str(sol.status) in ("Solved", "AlmostSolved")
    if feas:
        return float(sol.x[m + 1]) if ok else None, ok
    return np.clip(centre + sigma * np.asarray(sol.x[:m]), lo, hi), ok


def solve_socp(u_nom: torch.Tensor, A: torch.Tensor, l: torch.Tensor, a_lip: torch.Tensor, b_lip: torch.Tensor,
               eps: float, u_min: torch.Tensor, u_max: torch.Tensor, scale: torch.Tensor | None = None,
               tol: float = 1e-7) -> tuple[torch.Tensor, torch.Tensor]:
    """Per world ``minimise Σ_k ((u_k − u_nom,k)/s_k)²`` s.t. ``A_j u − l_j ≥ (a_j + b_j‖u‖)·ε`` for
    every row and ``u_min ≤ u ≤ u_max``. ``u_nom [N, m]``, ``A [N, c, m]``, ``l [N, c]``, ``a_lip``,
    ``b_lip [c]`` ≥ 0, ``eps`` ≥ 0, bounds ``[m]``, ``scale [m]`` > 0 (default 1). Returns
    ``u [N, m]`` and ``status [N]`` int8 (0 solved, 1 slack, 2 failed: ``u_nom`` clamped).
    Each world that ``u_nom`` does not satisfy takes two cone programs: the smallest uniform
    violation s of the rows (each over its norm, in box units) that the box allows, then the
    closest input with the rows lowered by s (s = 0: the exact problem; s > 0: status 1)."""
    if not (eps >= 0 and np.isfinite(eps)):
        raise ValueError(f"eps: got {eps}; accepted: finite >= 0")
    if (a_lip < 0).any() or (b_lip < 0).any():
        raise ValueError("a_lip/b_lip: accepted: >= 0")
    u0 = torch.minimum(torch.maximum(u_nom, u_min), u_max)
    need = cone_residual(u0, A, l, a_lip, b_lip, eps).amin(1) < -tol * (1 + l.abs().amax(1))
    u, status = u0.clone(), torch.zeros(u0.shape[0], dtype=torch.int8, device=u0.device)
    if not need.any():
        return u, status
    f = lambda t: t.detach().double().cpu().numpy()  # noqa: E731
    lo, hi = f(u_min), f(u_max)
    sc = np.ones_like(lo) if scale is None else f(scale)
    al, bl = f(a_lip), f(b_lip)
    for i in torch.nonzero(need)[:, 0].tolist():
        args = (f(u0[i]), f(A[i]), f(l[i]), al, bl, float(eps), lo, hi, sc)
        slack, ok = _socp_world(*args)                  # the smallest uniform violation (0: feasible)
        code = 2
        if ok:
            tight = slack <= 1e-9
            ui, ok = _socp_world(*args, relax=0.0 if tight else slack * (1 + 1e-6) + 1e-9)
            if ok:
                u[i], code = torch.from_numpy(ui).to(u), 0 if tight else 1
        status[i] = code
    return u, status


def cone_residual(u: torch.Tensor, A: torch.Tensor, l: torch.Tensor, a_lip: torch.Tensor, b_lip: torch.Tensor,
                  eps: float) -> torch.Tensor:
    """``[N, c]``: ``A_j u − l_j − (a_j + b_j‖u‖)·ε``, ≥ 0 where the condition holds."""
    return (A * u[:, None]).sum(-1) - l - (a_lip + b_lip * u.norm(dim=-1, keepdim=True)) * eps


class MRCBFLayer(CBFLayer):
    """The measurement-robust CBF filter (module docstring).

    Args:
        region: the operating region's samples (e.g. ``OperatingRegion.from_data`` of the training
            data); ε and the Lipschitz constants are computed at the episode's first observation.
    """

    def __init__(self, scene: Scene, model, region: OperatingRegion, settings: FilterSettings = FilterSettings()):
        super().__init__(scene, model, settings, measurement_aware=False)
        check_region(region, scene)
        self.region = region
        self.constants = None

    def reset(self, episode: Episode) -> None:
        self.constants = None

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        u_nom = self.clamp(u_nom)
        if self.constants is None:
            z, env, env_radius = region_samples(self.region, obs)
            a, b = lipschitz_constants(self.scene, self.model, self.settings, z, env, chunk=obs.env.shape[0])
            eps = float(torch.cat([self.region.max_radius().to(z), env_radius]).norm())
            self.constants = (a, b, eps)
        a, b, eps = self.constants
        rows = self.rows(obs, u_nom, aware=False, fused=True)
        u, status = solve_socp(u_nom, rows.A, rows.l, a, b, eps, self.u_min, self.u_max, self.scale)
        res = cone_residual(u, rows.A, rows.l, a, b, eps)
        margin = (a + b * u.norm(dim=-1, keepdim=True)) * eps
        return u, SafetyInfo(status, (-res).clamp_min(0).amax(1).float(), margin.float())
