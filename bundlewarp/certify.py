"""One call from a model, a barrier and a measurement to a certified control: the measurement-aware
safety filter as safe-control-gym's ``certify_action(state, unsafe_action) -> (action, success)``.

:func:`certify_action` builds the barrier's affine rows ``A u ≥ l`` on the model at the measured
state with its fiber radius (:func:`bundlewarp.mcbf.barrier_rows`) and projects ``u_nom`` onto
them and the input bounds (:class:`bundlewarp.filter.SafetyFilter`): the returned ``u`` is the
closest control (least squares in ``u``, or in ``control_scale`` units) whose barrier condition
holds for every state in the fiber, to first order. Relative degree 2 (a position barrier under
acceleration or force control, state ``x = [q, q̇]``) builds the HOCBF rows.

:class:`ControlAffine` turns a drift ``a(x) -> [N, n]`` and an input matrix ``B(x) -> [N, n, m]``
into the model ``f(x, u) = a(x) + B(x) u``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import torch

from .filter import SOLVED, FilterInfo, SafetyFilter
from .mcbf import BarrierRows, barrier_rows

__all__ = ["certify_action", "Certificate", "ControlAffine"]


class ControlAffine:
    """``f(x [N, n], u [N, m]) = a(x) + B(x) u -> ẋ [N, n]`` from callables ``drift(x) -> [N, n]``
    and ``input_matrix(x) -> [N, n, m]`` (differentiable in x for the rows' gradients)."""

    control_affine = True

    def __init__(self, drift: Callable[[torch.Tensor], torch.Tensor],
                 input_matrix: Callable[[torch.Tensor], torch.Tensor]):
        if not (callable(drift) and callable(input_matrix)):
            raise ValueError("drift, input_matrix: accepted: two callables a(x) -> [N, n], B(x) -> [N, n, m]")
        self.drift, self.input_matrix = drift, input_matrix

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        a, B = self.drift(x), self.input_matrix(x)
        n, m = x.shape[0], u.shape[1]
        if a.shape != x.shape:
            raise ValueError(f"drift: returned {tuple(a.shape)}; accepted: [N, n] = {tuple(x.shape)}")
        if B.shape != (n, x.shape[1], m):
            raise ValueError(f"input_matrix: returned {tuple(B.shape)}; accepted: [N, n, m] = {(n, x.shape[1], m)}")
        return a + (B @ u[:, :, None])[:, :, 0]


@dataclass
class Certificate:
    """What :func:`certify_action` certified, per world (``N = 1`` for an unbatched call).

    status: ``[N]`` int8, 0 SOLVED (``u`` meets every row and bound), 1 SLACK (the rows and the
        bounds have no common point; ``u`` minimises the weighted violation), 2 FAILED.
    success: ``[N]`` bool, ``status == 0`` (safe-control-gym's ``success``).
    slack: ``[N]`` the largest row violation at ``u`` (rows' units; 0 when solved).
    active: ``[N, c]`` bool, the rows binding at ``u`` (``A u − l`` at most max(√eps, 1e-6) of the
        row's scale), or violated (SLACK worlds): the rows that moved ``u`` away from ``u_nom``.
    margin: ``[N, c]`` the measurement margin taken off each row (:class:`~bundlewarp.mcbf.BarrierRows`;
        0 with zero radii).
    b0: ``[N, c]`` the nominal barrier at the measured state (its units; ≥ 0 where the reading is safe).
    rows: the :class:`~bundlewarp.mcbf.BarrierRows` the filter solved (``A u ≥ l``).
    filter: the :class:`~bundlewarp.filter.FilterInfo` of the solve.
    """

    status: torch.Tensor
    success: torch.Tensor
    slack: torch.Tensor
    active: torch.Tensor
    margin: torch.Tensor
    b0: torch.Tensor
    rows: BarrierRows
    filter: FilterInfo


def _batched(name: str, value, n: int, width: int, like: torch.Tensor, nonnegative: bool) -> torch.Tensor:
    """A float, ``[width]`` or ``[N, width]`` value as a finite ``[N, width]`` tensor like ``like``."""
    t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if t.shape not in ((), (width,), (n, width)):
        raise ValueError(f"{name}: shape {tuple(t.shape)}; accepted: a float, [{width}] or [{n}, {width}]")
    if not (torch.isfinite(t).all() and (not nonnegative or (t >= 0).all())):
        raise ValueError(f"{name}: accepted: finite values" + (" >= 0" if nonnegative else ""))
    return t.expand(n, width)


def _active(A: torch.Tensor, l: torch.Tensor, u: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``[N, c]`` bool: rows at equality at ``u``, within max(√eps, 1e-6) in the filter's rescaled
    units (distance to the row's boundary over the widest box half-width); zero rows never bind."""
    norm = A.norm(dim=-1)
    width = 0.5 * (hi - lo).amax(dim=1, keepdim=True)
    resid = (A @ u[:, :, None])[:, :, 0] - l
    tol = max(torch.finfo(u.dtype).eps ** 0.5, 1e-6)
    return (norm > 0) & (resid <= tol * norm * width)


@functools.lru_cache(maxsize=1)
def _shared_filter() -> SafetyFilter:
    """The :class:`SafetyFilter` of calls that pass none (its workspaces are kept per shape)."""
    return SafetyFilter()


def certify_action(model: Callable, barrier, x: torch.Tensor, u_nom: torch.Tensor, radius=0.0, *,
                   env: torch.Tensor | None = None, env_radius=None, u_min=None, u_max=None,
                   relative_degree: int | None = None, config_dim: int | None = None,
                   alpha1: float | None = None, alpha2: float | None = None,
                   model_error: torch.Tensor | None = None, safety_filter: SafetyFilter | None = None
                   ) -> tuple[torch.Tensor, Certificate]:
    """The safe control closest to ``u_nom`` given a measured state: ``(u [N, m], Certificate)``.

    Args:
        model: ``f(x [N, n], u [N, m]) -> ẋ [N, n]``, affine in u (a ``NeuralODE(control_affine=True)``,
            a :class:`ControlAffine`, or a pair ``(a, B)`` of callables ``a(x) -> [N, n]``,
            ``B(x) -> [N, n, m]``). A model not affine in u gets rows linearised at ``u_nom``.
        barrier: ``b0(x) -> [N]`` or ``[N, c]`` (safe where ≥ 0), or ``b0(x, env)`` when ``env`` is
            given, or a scene (:class:`~bundlewarp.scenes.base.Scene`: its ``barrier(z, env)``, and its
            ``spec`` for the defaults below; ``x`` is then the learned state ``z``).
        x: the measured state ``[N, n]`` (or ``[n]``: one world; ``u`` is then ``[m]``).
        u_nom: the controller's action ``[N, m]`` (or ``[m]``).
        radius: bound on ``|x_meas − x_true|`` per component (the fiber radius: a float, ``[n]``
            or ``[N, n]``, state units); 0: the reading taken as exact (the measurement-blind CBF).
        env, env_radius: an environment estimate ``[N, e]`` the barrier reads (e.g. an obstacle
            centre) and its certified radius (a float, ``[N]`` or ``[N, B]``: one ball per block).
        u_min, u_max: input bounds (a float, ``[m]`` or ``[N, m]``, finite); default the scene's.
        relative_degree: 1 (the barrier sees what u moves directly) or 2 (``x = [q, q̇]``, the
            barrier on ``q``); default the scene's, else 1.
        config_dim: size of ``q`` (default ``n // 2`` at degree 2, ``n`` at degree 1).
        alpha1, alpha2: the (HO)CBF gains, 1/s (default the scene's ``CBF_GAINS``, else 1).
        model_error: ``[n]`` or ``[N, n]`` bound on ``|ẋ − f(x, u)|`` (lowers the rows; radii needed).
        safety_filter: the :class:`~bundlewarp.filter.SafetyFilter` to solve with (default one
            shared ``SafetyFilter()``, backend ``auto``).

    Raises ValueError (naming the argument) for bad shapes, and when at relative degree 1 no row
    depends on u in any world (a position barrier of a second-order system: pass
    ``relative_degree=2``).
    """
    scene = barrier if hasattr(barrier, "spec") and hasattr(barrier, "barrier") else None
    spec = scene.spec if scene is not None else None
    if isinstance(model, tuple) and len(model) == 2:
        model = ControlAffine(*model)
    if not callable(model):
        raise ValueError(f"model: got {type(model).__name__}; accepted: f(x, u) -> ẋ, or a pair (a, B) of callables")
    if not (isinstance(x, torch.Tensor) and x.is_floating_point() and x.ndim in (1, 2)):
        raise ValueError(f"x: got {tuple(getattr(x, 'shape', ()))}; accepted: a float tensor [N, n] or [n]")
    single = x.ndim == 1
    x = x[None] if single else x
    u_nom = torch.as_tensor(u_nom, dtype=x.dtype, device=x.device)
    u_nom = u_nom[None] if single and u_nom.ndim == 1 else u_nom
    n, d = x.shape
    if u_nom.ndim != 2 or u_nom.shape[0] != n:
        raise ValueError(f"u_nom: shape {tuple(u_nom.shape)}; accepted: [{n}, m]" + (" or [m]" if single else ""))
    m = u_nom.shape[1]

    degree = relative_degree if relative_degree is not None else (spec.relative_degree if spec else 1)
    if degree not in (1, 2):
        raise ValueError(f"relative_degree: got {degree}; accepted: 1 or 2")
    q_dim = config_dim if config_dim is not None else (spec.config_dim if spec else (d if degree == 1 else d // 2))
    gains = scene.CBF_GAINS if scene is not None else {}
    a1 = alpha1 if alpha1 is not None else gains.get("alpha1", 1.0)
    a2 = alpha2 if alpha2 is not None else gains.get("alpha2", 1.0)
    if u_min is None or u_max is None:
        if spec is None:
            raise ValueError("u_min, u_max: accepted: finite bounds (a float, [m] or [N, m]); required "
                             "unless the barrier is a scene")
        u_min = spec.control_min if u_min is None else u_min
        u_max = spec.control_max if u_max is None else u_max
    lo, hi = _batched("u_min", u_min, n, m, x, False), _batched("u_max", u_max, n, m, x, False)

    if scene is not None:
        if env is None:
            raise ValueError("env: a scene's barrier reads the environment estimate; accepted: [N, e] "
                             "(scene.environment_estimate)")
        fn = scene.barrier
    elif env is None:
        fn = lambda z, e: barrier(z)  # noqa: E731
    else:
        fn = barrier
    env = x.new_zeros(n, 1) if env is None else (env[None] if single and env.ndim == 1 else env)
    z_radius = _batched("radius", radius, n, d, x, True)
    er = None if env_radius is None else torch.as_tensor(env_radius, dtype=x.dtype, device=x.device)
    if er is not None and er.ndim == 0:
        er = er.expand(n)
    robust = bool((z_radius > 0).any()) or (er is not None and bool((er > 0).any())) or model_error is not None
    u0 = torch.minimum(torch.maximum(u_nom.detach(), lo), hi)  # the rows' linearisation point
    rows = barrier_rows(fn, model, x.detach(), env.detach(), u0, q_dim, degree, alpha1=a1, alpha2=a2,
                        z_radius=z_radius if robust else None,
                        env_radius=(er if er is not None else x.new_zeros(n)) if robust else None,
                        model_error=model_error)
    if degree == 1 and relative_degree is None and spec is None and not bool(rows.A.any()):
        raise ValueError("relative_degree: at relative degree 1 no row depends on u in any world (∂ḃ/∂u = 0); "
                         "for a position barrier under acceleration or force control (x = [q, q̇]) pass "
                         "relative_degree=2")

    safety_filter = _shared_filter() if safety_filter is None else safety_filter
    scale = None if spec is None or spec.control_scale is None else torch.tensor(spec.control_scale, dtype=x.dtype,
                                                                                 device=x.device)
    A, l = rows.A.to(x.dtype), rows.l.to(x.dtype)
    u, info = safety_filter.solve(u_nom.detach(), A, l, lo, hi, scale=scale)
    cert = Certificate(status=info.status, success=info.status == SOLVED, slack=info.slack,
                       active=_active(A, l, u, lo, hi),
                       margin=rows.margin, b0=rows.b0, rows=rows, filter=info)
    return (u[0] if single else u), cert

