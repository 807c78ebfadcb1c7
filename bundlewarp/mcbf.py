"""Measurement-aware control barrier functions and their affine rows in u.

Barriers ``b0`` (:func:`sphere_barrier`, :func:`box_barrier`) are safe where ``b0 ≥ 0``. The
measurement-aware barrier is the robust, computable form of ``b(x, y) = b0(x, h(x)) − L_b‖y − h(x)‖``:
evaluated at the measured state with fiber radius δ it is ``b = b0 − α(L_b·δ)`` (α class-K, linear
by default), where ``L_b·δ`` is the first-order worst case of ``b0`` over the fiber, computed by
autograd (so ``L_b`` is computed, never assumed).

:func:`barrier_rows` turns a barrier into affine constraints ``A u ≥ l`` for the safety filter from
any dynamics model ``f̂(z, u) -> ż`` on the learned state ``z = [q, q̇]`` (``q`` the ``config_dim``
configuration coordinates). ``∂f̂/∂u`` comes from autograd at ``u_nom`` (exact for control-affine
models, first order otherwise).

- relative degree 1 (``b0`` sees a state that ``u`` moves directly):
  ``∇b·f̂(z, u) + α1·b ≥ 0``.
- relative degree 2 (position constraints under force/acceleration control, a HOCBF):
  ``ψ1 = ∇_q b·q̇ + α1·b``, constraint ``∇_z ψ1 · [q̇, q̈(z, u)] + α2·ψ1 ≥ 0`` with ``q̈`` the model's
  acceleration output and ``q̇`` read from z (the kinematic identity is exact, so it is not learned).

Measurement awareness (radii given): the condition is made to hold for every state and environment
in the fiber. Write the final condition as ``C = κ·b + R(z, env, u)`` with ``κ = α1`` (degree 1)
or ``α1·α2`` (degree 2) and ``R`` the Lie-derivative terms. ``b`` is the measurement-aware barrier
``b0 − α(M_b)``, a certified lower bound of the true ``b0``; ``R`` is lowered by its own first-order
worst case ``M_R = Σ_j |∂R/∂z_j|·δz_j + Σ_b ‖∂R/∂env_b‖·δ_b`` (a box bound per state component, a
ball bound per block of the environment estimate, e.g. per obstacle), taken at the measured point and at the first-order worst
point, whichever is larger. So ``C_true ≥ κ·b + R − M_R``: the filter's row implies the true
condition to first order, without counting the barrier's own uncertainty twice.

Two ways to the same rows. The general path (any model, any barrier) takes each row's gradients
by batched autograd over the rows and evaluates each row's worst point one row at a time. The
row-stacked path (:func:`_stacked_rows`; taken automatically for a control-affine model, e.g.
``NeuralODE(control_affine=True)``, whose barrier and model pass a batch-independence probe) treats
every (row, world) pair as one item of a batch of ``c·N``: the item for row ``j`` of world ``i``
keeps only that row, so every derivative (∇b, ∇ψ1, ∇_z R, ∂C/∂u) is one sum-then-grad reverse
pass over the whole batch, and all rows' worst points are evaluated together as one more such
batch. A fixed number of passes whatever the row count, no Python loop over rows: the model once on
the N measured worlds with its Jacobians (one batched backward; C is linear in the model's output,
so ``∂C/∂u`` and the model's part of ``∇_z R`` follow exactly), the measured point, b's worst points
and R's worst points (the last two only with radii; the model runs at every row's own worst point,
c·N items, which dominates when the model is expensive, e.g. a rigid-body prior). Reverse mode, not
torch.func: scene barriers may use custom ``torch.autograd.Function`` s (the Franka's
screw-Jacobian FK) that have no forward-mode or vmap rule. Both paths give the same rows (tests:
1e-10 in float64).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

__all__ = ["sphere_barrier", "box_barrier", "linear_class_k", "BarrierRows", "barrier_rows"]


def sphere_barrier(p: torch.Tensor, centre: torch.Tensor, radius: torch.Tensor | float) -> torch.Tensor:
    """``‖p − c‖ − r`` (m) for points ``p [N, 3]``, centres ``[N, 3]``, radii scalar or ``[N]``. ``[N]``
    (one row: :func:`barrier_rows` takes a barrier of ``[N]`` or ``[N, c]``)."""
    return (p - centre).norm(dim=-1) - radius


def box_barrier(p: torch.Tensor, centre: torch.Tensor, half_extents: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """Signed distance from ``p [N, 3]`` to an axis-aligned box (centre ``[N, 3]``, half extents
    ``[N, 3]`` or ``[3]``) minus ``margin``: positive outside, negative inside. ``[N]`` (m)."""
    q = (p - centre).abs() - half_extents
    outside = q.clamp_min(0.0).norm(dim=-1)
    inside = q.max(dim=-1).values.clamp_max(0.0)
    return outside + inside - margin


def linear_class_k(gain: float = 1.0) -> Callable[[torch.Tensor], torch.Tensor]:
    """α(s) = gain·s, the standard extended class-K function."""
    if not gain > 0:
        raise ValueError(f"gain: got {gain}; accepted: > 0")
    return lambda s: gain * s


@dataclass
class BarrierRows:
    """Affine safety constraints ``A u ≥ l`` and what went into them (all batched ``[N, c, …]``).

    A: ``[N, c, m]`` each row's coefficients in u (``∂C/∂u``, units of C per unit of u).
    l: ``[N, c]`` each row's bound (units of C: the barrier's units per second at relative degree
        1, per second² at degree 2); ``-inf`` never occurs here (every barrier row is active).
    b0: ``[N, c]`` the nominal barrier ``b0(z, env)`` at the measured point (the barrier's units,
        e.g. metres; ≥ 0 where the measured state is safe).
    margin: ``[N, c]`` the total margin taken off each row's condition C (units of C; so ``l``
        exceeds the measurement-blind row's bound by exactly ``margin``): ``κ·α(L_b·δ)`` (the
        barrier's fiber worst case through the class-K α, κ = ``α1`` or ``α1·α2``), plus the
        first-order worst case of the Lie-derivative terms over the fiber, plus the model-error
        term; 0 without radii (the measurement-blind CBF). A row reads ``C(u) − margin ≥ 0``.
    """

    A: torch.Tensor
    l: torch.Tensor
    b0: torch.Tensor
    margin: torch.Tensor


def _as_rows(barrier: Callable) -> Callable:
    """``barrier`` with its output checked and shaped ``[N, c]`` (an ``[N]`` output is one row)."""

    def rows(zz: torch.Tensor, ee: torch.Tensor) -> torch.Tensor:
        val = barrier(zz, ee)
        if isinstance(val, torch.Tensor) and val.ndim == 1 and val.shape[0] == zz.shape[0]:
            return val[:, None]
        if not (isinstance(val, torch.Tensor) and val.ndim == 2 and val.shape[0] == zz.shape[0]):
            raise ValueError(f"barrier: returned {tuple(getattr(val, 'shape', ()))} for z of shape "
                             f"{tuple(zz.shape)}; accepted: a tensor [N] (one row) or [N, c] (c rows), "
                             f"N = {zz.shape[0]}")
        return val

    return rows


class _CheckedModel:
    """``model`` with its output checked to be ``ż [N, d]`` (``control_affine`` forwarded)."""

    def __init__(self, model: Callable):
        self.model = model
        self.control_affine = getattr(model, "control_affine", False)

    def __call__(self, zz: torch.Tensor, uu: torch.Tensor) -> torch.Tensor:
        out = self.model(zz, uu)
        if not (isinstance(out, torch.Tensor) and out.shape == zz.shape):
            raise ValueError(f"model: returned {tuple(getattr(out, 'shape', ()))} for z {tuple(zz.shape)}, "
                             f"u {tuple(uu.shape)}; accepted: ż of z's shape [N, {zz.shape[1]}]")
        return out


def _row_grads(val: torch.Tensor, inputs: tuple[torch.Tensor, ...], create_graph: bool = False
               ) -> tuple[torch.Tensor, ...]:
    """Gradients of every row of ``val [N, c]`` (each row summed over worlds) with respect to
    each of ``inputs``: ``[c, N, ·]`` per input (zeros where unused). Up to two rows take one
    backward pass each; more rows take one batched (vmapped) pass, which costs a fixed overhead
    but grows slowly with c."""
    c = val.shape[1]
    if c <= 2:
        per_row = [torch.autograd.grad(val[:, j].sum(), inputs, retain_graph=True, create_graph=create_graph,
                                       allow_unused=True) for j in range(c)]
        return tuple(torch.stack([torch.zeros_like(x) if g[i] is None else g[i] for g in per_row])
                     for i, x in enumerate(inputs))
    eye = torch.eye(c, dtype=val.dtype, device=val.device)[:, None, :].expand(c, val.shape[0], c)
    grads = torch.autograd.grad(val, inputs, grad_outputs=eye, is_grads_batched=True, retain_graph=True,
                                create_graph=create_graph, allow_unused=True)
    return tuple(torch.zeros(c, *x.shape, dtype=x.dtype, device=x.device) if g is None else g
                 for g, x in zip(grads, inputs))


def _lie_terms(b: torch.Tensor, gb: torch.Tensor, qd: torch.Tensor, grad: Callable, config_dim: int,
               relative_degree: int, alpha1: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(h, ∇_z h)``: the function whose derivative a row constrains, ``h = b`` at relative degree 1
    or the HOCBF's ``h = ψ1 = ∇_q b·q̇ + α1·b`` at degree 2, and its gradient.

    ``b`` is any batch of barrier values (``[M]`` stacked items or ``[N, c]`` rows) with its gradient
    ``gb = ∇_z b`` (a trailing ``d``), ``grad(v)`` gives ``∇_z v`` in the same layout (built on the
    graph where further derivatives are wanted) and ``qd`` the velocity ``z[:, config_dim:]``
    broadcastable against ``∇_q b``. Every row path (stacked, general,
    :func:`bundlewarp.safety.lie.lie_rows`) builds its rows from these terms."""
    if relative_degree == 1:
        return b, gb
    psi1 = (gb[..., :config_dim] * qd).sum(-1) + alpha1 * b
    return psi1, grad(psi1)


def _world_row_grad(zz: torch.Tensor, create_graph: bool) -> Callable:
    """``v [N, c] -> ∇_z v [N, c, d]`` row by row (batched over rows, :func:`_row_grads`)."""
    return lambda v: _row_grads(v, (zz,), create_graph=create_graph)[0].transpose(0, 1)


def _worst_case(fn: Callable, z: torch.Tensor, env: torch.Tensor, z_radius: torch.Tensor, env_radius: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """First-order worst case of ``fn(z, env) -> [N, c]`` over the fiber: a box on z, and on env
    one ball per block (``env_radius [N, B]``: env's columns split into B equal consecutive blocks,
    e.g. one obstacle centre each, block b within ``env_radius[:, b]`` of the truth).

    Returns ``(value [N, c], margin [N, c])``; the margin is the larger of the first-order bound at
    the measured point and at the worst point it predicts (a guard against curvature).
    """

    blocks = env_radius.shape[1]
    if env.shape[1] % blocks:
        raise ValueError(f"env_radius: {blocks} blocks do not split env's {env.shape[1]} columns evenly")

    def per_block(ge):  # [c, N, e] -> [c, N, B, e / B]
        return ge.reshape(*ge.shape[:2], blocks, -1)

    def bound_at(zz, ee, row=None):
        """(value [N, c], first-order margin, ∂/∂z, ∂/∂env) at (zz, ee), the last three
        ``[c, N, ·]`` stacked for every row, or ``[1, N, ·]`` for row ``row`` only."""
        with torch.enable_grad():
            zz = zz.detach().requires_grad_(True)
            ee = ee.detach().requires_grad_(True)
            val = fn(zz, ee)
            gz, ge = _row_grads(val if row is None else val[:, row:row + 1], (zz, ee))
        env_margin = (per_block(ge).norm(dim=-1) * env_radius).sum(-1)
        return val.detach(), ((gz.abs() * z_radius).sum(-1) + env_margin, gz, ge)

    val, (m0, gz, ge) = bound_at(z, env)
    z_worst, env_worst = _fiber_worst(z, env, gz, ge, z_radius, env_radius, m0)  # [c, N, ·]
    # each row's margin again at that row's own worst point (the functions may hold per-world
    # data, so the worst points are evaluated one row at a time, all worlds together; only that
    # row's gradient is taken there)
    m1 = torch.stack([bound_at(z_worst[j], env_worst[j], row=j)[1][0][0] for j in range(val.shape[1])])
    return val, torch.maximum(m0, m1).T


def _fiber_margin(gz: torch.Tensor, ge: torch.Tensor, z_radius: torch.Tensor, env_radius: torch.Tensor) -> torch.Tensor:
    """First-order bound ``Σ_j |g_z,j|·δz_j + Σ_b ‖g_env,b‖·δ_b`` for gradients ``gz [..., d]``,
    ``ge [..., e]`` and radii broadcastable to them (``env_radius [..., B]``)."""
    gb = ge.reshape(*ge.shape[:-1], env_radius.shape[-1], -1)
    return (gz.abs() * z_radius).sum(-1) + (gb.norm(dim=-1) * env_radius).sum(-1)


_NOISE = 1024  # rounding-level share of a first-order margin, in units of the dtype's eps


def _fiber_worst(z, env, gz, ge, z_radius, env_radius, margin):
    """The first-order worst point (lowest value) of a function with gradients ``gz``, ``ge`` over
    the fiber: ``z − sign(g_z)·δz`` and, per env block, ``env_b − δ_b g_b/‖g_b‖``. A component (or
    block) whose share of the first-order ``margin`` is at rounding level (below
    ``1024·eps·margin``) is left at the measured value: the sign of a rounding-level derivative
    (e.g. one zero by a symmetry, such as the base rotation for a flange right above a cube) is
    noise, and following it would make the worst point, and the margin there, depend on the
    order of floating-point operations."""
    floor = _NOISE * torch.finfo(gz.dtype).eps * margin[..., None]
    gb = ge.reshape(*ge.shape[:-1], env_radius.shape[-1], -1)
    gn = gb.norm(dim=-1, keepdim=True)
    step = torch.where(gn[..., 0] * env_radius > floor, env_radius, torch.zeros_like(env_radius))
    env_w = env - (gb / gn.clamp_min(1e-12) * step[..., None]).flatten(-2)
    z_step = torch.where(gz.abs() * z_radius > floor, z_radius, torch.zeros_like(z_radius))
    return z - torch.sign(gz) * z_step, env_w


class _Unsupported(Exception):
    """The stacked path cannot be used for these functions (the caller falls back)."""


def _batch_independent(barrier: Callable, model: Callable, z: torch.Tensor, env: torch.Tensor,
                       u: torch.Tensor) -> int | None:
    """The barrier's row count if ``barrier`` and ``model`` treat the items of a batch
    independently (read no per-world data beyond their arguments), else ``None``. A cheap probe,
    one call of each function on the first and last world repeated as ``[a, b, b, a]`` (or
    ``[a, b, b, a, a, b]`` when N = 4, so that the probe's batch size is never N): every copy of a
    world must give the same value (to rounding). A function that holds per-world data ``[N, …]``
    fails on a batch of another size (broadcasting), or gives its copies different values when it
    slices that data; with N = 1 any function is batch-independent for the stacked path (every
    stacked item belongs to that world). The tolerance is relative to each item's largest
    output: rounding that differs with the batch size (e.g. a float32 solve with M(q)⁻¹) scales
    with the whole output vector, not with its smallest entry (elementwise, 3e-5 on an entry of
    0.1 beside one of 300 sent a float32 Franka step to the general path)."""
    n = z.shape[0]
    rtol, atol = (1e-4, 1e-6) if z.dtype != torch.float64 else (1e-9, 1e-11)
    worlds = [0] if n == 1 else ([0, n - 1, n - 1, 0, 0, n - 1] if n == 4 else [0, n - 1, n - 1, 0])
    twin = [next(k for k in [*range(i + 1, len(worlds)), *range(i)] if worlds[k] == worlds[i])
            if worlds.count(worlds[i]) > 1 else i for i in range(len(worlds))]  # the next copy, cyclic
    idx = torch.tensor(worlds, device=z.device)
    c = None
    try:
        with torch.no_grad():
            for fn, a, b in ((barrier, z, env), (model, z, u)):
                out = fn(a[idx], b[idx])
                if out.ndim != 2 or out.shape[0] != len(worlds):
                    return None
                size = out.abs().amax(dim=1, keepdim=True)
                if not ((out - out[twin]).abs() <= atol + rtol * size).all():  # also False on NaN
                    return None
                c = out.shape[1] if c is None else c
    except (RuntimeError, IndexError, ValueError):
        return None
    return c


def _model_jacobians(model, z, u, first: int, wrt_z: bool = True):
    """The model's output ``ż[:, first:]`` ``[N, k]`` at ``(z, u)`` and its Jacobians ``∂/∂z
    [N, k, d]`` (``None`` unless ``wrt_z``), ``∂/∂u [N, k, m]``: one model evaluation and one
    batched (vmapped) backward over the k outputs. Without ``wrt_z`` the graph holds only what
    depends on u (for a control-affine model a small part: its z-dependent terms are constants)."""
    with torch.enable_grad():
        zz = z.detach().requires_grad_(wrt_z)
        uu = u.detach().requires_grad_(True)
        f = model(zz, uu)[:, first:]
        k = f.shape[1]
        if not f.requires_grad:                 # ż[:, first:] depends on neither input: zero Jacobians
            ju = torch.zeros(f.shape[0], k, uu.shape[1], dtype=uu.dtype, device=uu.device)
            jz = torch.zeros(f.shape[0], k, zz.shape[1], dtype=zz.dtype, device=zz.device) if wrt_z else None
            return f.detach(), jz, ju
        eye = torch.eye(k, dtype=f.dtype, device=f.device)[:, None, :].expand(k, *f.shape)
        inputs = (zz, uu) if wrt_z else (uu,)
        grads = torch.autograd.grad(f, inputs, grad_outputs=eye, is_grads_batched=True, allow_unused=True)
    jz, ju = grads if wrt_z else (None, grads[0])
    ju = torch.zeros(k, *uu.shape, dtype=uu.dtype, device=uu.device) if ju is None else ju
    if not wrt_z:
        return f.detach(), None, ju.transpose(0, 1)
    jz = torch.zeros(k, *zz.shape, dtype=zz.dtype, device=zz.device) if jz is None else jz
    return f.detach(), jz.transpose(0, 1), ju.transpose(0, 1)


def _row_terms(barrier, model, z, env, u, row, config_dim, relative_degree, alpha1, alpha2, full=True,
               lin=None, need_u=True):
    """One reverse-mode pass over a stacked batch ``[M, ·]`` whose item ``k`` keeps only row
    ``row[k]`` of the barrier: every quantity is one scalar per item, so each derivative is one
    ``grad`` of a sum (the items are independent).

    Returns ``b0 [M]``, ``∇_z b0 [M, d]``, ``∇_env b0 [M, e]`` and, with ``full``, also
    ``C' [M]`` (the barrier condition at ``u`` with the margin of ``b`` not yet subtracted),
    ``∇_z R``, ``∇_env R`` of ``R = C' − κ b0`` (the Lie-derivative terms), ``∂C/∂u [M, m]`` and
    ``∂C/∂ż [M, d]`` (the model-error weights). ``lin = (ż_used, ∂ż_used/∂z, ∂ż_used/∂u)`` per
    item (the model's output where C reads it, ``[M, k]``, and its Jacobians, e.g. from
    :func:`_model_jacobians` of the N measured worlds repeated for the c rows) replaces the model
    call: C is linear in that output, so its derivatives enter through the Jacobians exactly."""
    with torch.enable_grad():
        zz = z.detach().requires_grad_(True)
        ee = env.detach().requires_grad_(True)
        val = barrier(zz, ee)
        if val.ndim != 2 or val.shape[0] != zz.shape[0]:
            raise _Unsupported(f"barrier returned {tuple(val.shape)} for a batch of {zz.shape[0]}")
        b = val.gather(1, row[:, None])[:, 0]
        gz, ge = torch.autograd.grad(b.sum(), (zz, ee), create_graph=full, allow_unused=True)
        gz = torch.zeros_like(zz) if gz is None else gz
        ge = torch.zeros_like(ee) if ge is None else ge
        if not full:
            return b.detach(), gz.detach(), ge.detach()
        first = 0 if relative_degree == 1 else config_dim
        if lin is None:
            uu = u.detach().requires_grad_(need_u)
            used = model(zz, uu)[:, first:]
        else:
            used = lin[0]
        grad = lambda v: torch.autograd.grad(v.sum(), zz, create_graph=True)[0]  # noqa: E731
        h, gh = _lie_terms(b, gz, zz[:, config_dim:], grad, config_dim, relative_degree, alpha1)
        kin = used if relative_degree == 1 else torch.cat([zz[:, config_dim:], used], 1)
        # ∂C/∂ż: C reads the model's output through ∇h (degree 2: its q̈ part only)
        weight = gh if relative_degree == 1 else torch.cat([torch.zeros_like(gh[:, :config_dim]),
                                                             gh[:, config_dim:]], 1)
        c_val = (gh * kin).sum(-1) + (alpha1 if relative_degree == 1 else alpha2) * h
        coef = alpha1 if relative_degree == 1 else alpha1 * alpha2
        rest = c_val - coef * b
        inputs = (zz, ee, uu) if lin is None and need_u else (zz, ee)
        grads = torch.autograd.grad(rest.sum(), inputs, allow_unused=True)
    zero = lambda g, x: torch.zeros_like(x) if g is None else g  # noqa: E731
    gRz, gRe = zero(grads[0], zz), zero(grads[1], ee)
    w = weight[:, first:].detach()
    if lin is not None:
        gRz = gRz + (w[:, :, None] * lin[1]).sum(1)
        gu = (w[:, :, None] * lin[2]).sum(1)
    else:
        gu = zero(grads[2], uu) if need_u else None
    return b.detach(), gz.detach(), ge.detach(), c_val.detach(), gRz, gRe, gu, weight.detach()


def _stacked_rows(barrier, model, z, env, u0, c, config_dim, relative_degree, alpha1, alpha2,
                  zr, er, robust, alpha, model_error) -> BarrierRows:
    """:func:`barrier_rows` by the row-stacked path (see the module docstring): ``c·N`` items, row
    ``j`` of world ``i`` at item ``j·N + i``; same rows as the general path. At the measured point
    the model runs on the N worlds once (its Jacobians by one batched backward), not per row."""
    n = z.shape[0]
    row = torch.arange(c, device=z.device).repeat_interleave(n)

    def rep(t):  # [N, ·] -> [c·N, ·]
        return t.repeat(c, *([1] * (t.ndim - 1)))

    def rows(t):  # [c·N, ...] -> [N, c, ...]
        return t.reshape(c, n, *t.shape[1:]).transpose(0, 1)

    zs, es, us, zrs, ers = rep(z), rep(env), rep(u0), rep(zr), rep(er)
    kw = dict(config_dim=config_dim, relative_degree=relative_degree, alpha1=alpha1, alpha2=alpha2)
    lin = tuple(rep(t) for t in _model_jacobians(model, z, u0, 0 if relative_degree == 1 else config_dim))
    b0, gbz, gbe, c_val, gRz, gRe, A, weight = _row_terms(barrier, model, zs, es, us, row, lin=lin, **kw)
    coef = alpha1 if relative_degree == 1 else alpha1 * alpha2
    if robust:
        # b's margin: the larger of the first-order bounds at the measured point and at each row's
        # own worst point (all rows' worst points in one stacked pass)
        mb = _fiber_margin(gbz, gbe, zrs, ers)
        zw, ew = _fiber_worst(zs, es, gbz, gbe, zrs, ers, mb)
        _, gwz, gwe = _row_terms(barrier, model, zw, ew, us, row, full=False, **kw)
        b_margin = torch.maximum(mb, _fiber_margin(gwz, gwe, zrs, ers))
        shrink = alpha(rows(b_margin))                                           # [N, c]
        # R's margin by the same two-point rule (the model at every row's own worst point)
        mR = _fiber_margin(gRz, gRe, zrs, ers)
        zw, ew = _fiber_worst(zs, es, gRz, gRe, zrs, ers, mR)
        out = _row_terms(barrier, model, zw, ew, us, row, need_u=False, **kw)
        c_margin = torch.maximum(mR, _fiber_margin(out[4], out[5], zrs, ers))
        c_margin = rows(c_margin)
        if model_error is not None:
            c_margin = c_margin + (rows(weight).abs() * (model_error[:, None] if model_error.ndim == 2
                                                          else model_error)).sum(-1)
    else:
        shrink = torch.zeros(n, c, dtype=z.dtype, device=z.device)
        c_margin = torch.zeros_like(shrink)
    A = rows(A)
    c_val = rows(c_val) - coef * shrink
    l = -(c_val - c_margin) + (A * u0.unsqueeze(1)).sum(-1)
    return BarrierRows(A=A.detach(), l=l.detach(), b0=rows(b0), margin=c_margin + coef * shrink)


def barrier_rows(barrier: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], model: Callable,
                 z: torch.Tensor, env: torch.Tensor, u_nom: torch.Tensor, config_dim: int,
                 relative_degree: int = 2, alpha1: float = 1.0, alpha2: float = 1.0,
                 z_radius: torch.Tensor | None = None, env_radius: torch.Tensor | None = None,
                 class_k: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 model_error: torch.Tensor | None = None, stacked: bool | None = None) -> BarrierRows:
    """Affine CBF rows in u for every world.

    Returns a :class:`BarrierRows` (``A [N, c, m]``, ``l [N, c]``: the filter's rows ``A u ≥ l``).

    Args:
        barrier: ``b0(z [N, d], env [N, e]) -> [N, c]`` (or ``[N]``: one row), depends on the
            configuration ``z[:, :config_dim]`` at relative degree 2.
        model: ``f̂(z, u) -> ż [N, d]``; for relative degree 2 its ``[:, config_dim:]`` part is ``q̈``.
        z, env: the measured learned state ``[N, d]`` and environment estimate ``[N, e]`` (``e ≥ 1``;
            pass ``z.new_zeros(N, 1)`` when the barrier reads no environment).
        u_nom: ``[N, m]`` linearisation point (the nominal control).
        z_radius ``[N, d]``, env_radius ``[N]`` or ``[N, B]``: fiber radius bounds (``[N, B]``: env's
            columns in B equal consecutive blocks, each within its own radius, e.g. K obstacle
            centres); ``None`` = exact measurements (the measurement-blind CBF).
        class_k: α applied to the measurement margin of ``b`` (default identity, ``b = b0 − L_b δ``).
        model_error: ``[d]`` or ``[N, d]`` bound on ``|ż − f̂(z, u)|`` per component (the model's
            error, e.g. per-world bias the learner cannot see); lowers the row by
            ``Σ_j |∂C/∂ż_j|·model_error_j``. Only with radii given (the robust filter).
        stacked: the row-stacked path (module docstring). ``None`` (default): taken when the model
            says it is control-affine (``model.control_affine``) and the barrier and model pass
            the batch-independence probe (no per-world data read besides their arguments);
            ``True``: taken without the probe (the caller vouches for batch independence; any
            model); ``False``: the general path (the reference).
    """
    if not (isinstance(z, torch.Tensor) and z.ndim == 2):
        raise ValueError(f"z: shape {tuple(getattr(z, 'shape', ()))}; accepted: [N, d]")
    n, d = z.shape
    barrier, model = _as_rows(barrier), _CheckedModel(model)
    if u_nom.ndim != 2 or u_nom.shape[0] != n:
        raise ValueError(f"u_nom: shape {tuple(u_nom.shape)}; accepted: [{n}, m]")
    if env.ndim != 2 or env.shape[0] != n:
        raise ValueError(f"env: shape {tuple(env.shape)}; accepted: [{n}, e]")
    if relative_degree not in (1, 2):
        raise ValueError(f"relative_degree: got {relative_degree}; accepted: 1 or 2")
    if not (0 < config_dim <= d) or (relative_degree == 2 and 2 * config_dim != d):
        raise ValueError(f"config_dim: got {config_dim} for state dim {d}; accepted: z = [q, q̇] with 2·config_dim = {d}")
    for name, t in (("z", z), ("env", env), ("u_nom", u_nom)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name}: contains NaN or inf; accepted: finite values")
    robust = z_radius is not None
    zr = torch.zeros_like(z) if z_radius is None else z_radius
    er = torch.zeros(n, 1, dtype=z.dtype, device=z.device) if env_radius is None else env_radius
    er = er[:, None] if er.ndim == 1 else er
    if zr.shape != z.shape or er.ndim != 2 or er.shape[0] != n or env.shape[1] % er.shape[1]:
        raise ValueError(f"z_radius/env_radius: shapes {tuple(zr.shape)}, {tuple(er.shape)}; accepted: "
                         f"{tuple(z.shape)}, ({n},) or ({n}, B) with B dividing env's {env.shape[1]} columns")
    alpha = class_k if class_k is not None else (lambda s: s)
    if stacked is not False:
        if stacked:
            with torch.no_grad():
                c = barrier(z.detach(), env.detach()).shape[-1]
        else:
            c = (_batch_independent(barrier, model, z.detach(), env.detach(), u_nom.detach())
                 if getattr(model, "control_affine", False) is True else None)
        if c:
            me = model_error if robust else None
            try:
                return _stacked_rows(barrier, model, z.detach(), env.detach(), u_nom.detach(), c, config_dim,
                                     relative_degree, alpha1, alpha2, zr, er, robust, alpha, me)
            except _Unsupported:
                if stacked:
                    raise

    # The robust barrier b = b0 − α(L_b δ), its margin frozen at the measured point.
    b0_val, b_margin = _worst_case(barrier, z, env, zr, er)
    shrink = alpha(b_margin) if robust else torch.zeros_like(b0_val)

    u0 = u_nom.detach()

    def constraint(zz, ee, uu, dz=None):
        """C(z, env, u) >= 0 is the barrier condition (linear in the model's output ż + dz)."""
        with torch.enable_grad():
            zz = zz if zz.requires_grad else zz.detach().requires_grad_(True)
            b = barrier(zz, ee) - shrink
            zdot = model(zz, uu) if dz is None else model(zz, uu) + dz
            grad = _world_row_grad(zz, create_graph=True)
            h, gh = _lie_terms(b, grad(b), zz[:, None, config_dim:], grad, config_dim, relative_degree, alpha1)
            kin = zdot if relative_degree == 1 else torch.cat([zz[:, config_dim:], zdot[:, config_dim:]], dim=1)
            return (gh * kin[:, None]).sum(-1) + (alpha1 if relative_degree == 1 else alpha2) * h

    # Affine in u: C(u) ≈ C(u0) + (∂C/∂u)(u − u0). The same pass gives ∂C/∂ż for the model-error
    # term (C is linear in the model's output, so it is read at ż + dz with dz = 0).
    with torch.enable_grad():
        uu = u0.clone().requires_grad_(True)
        dz = torch.zeros_like(z).requires_grad_(True)
        c_val = constraint(z.detach(), env.detach(), uu, dz)
        g_u, g_dz = _row_grads(c_val, (uu, dz))                                    # [c, N, ·]
    A = g_u.transpose(0, 1)
    c_val = c_val.detach()
    coef = alpha1 if relative_degree == 1 else alpha1 * alpha2
    if robust:
        # C = coef·b + rest(z, env): the b term is already a certified lower bound (b ≤ b0_true),
        # so only the rest (the Lie-derivative terms) takes a worst case of its own.
        _, c_margin = _worst_case(lambda zz, ee: constraint(zz, ee, u0) - coef * barrier(zz, ee), z, env, zr, er)
        if model_error is not None:
            c_margin = c_margin + (g_dz.abs() * model_error).sum(-1).T
    else:
        c_margin = torch.zeros_like(c_val)
    l = -(c_val - c_margin) + (A * u0.unsqueeze(1)).sum(-1)
    return BarrierRows(A=A.detach(), l=l.detach(), b0=b0_val, margin=c_margin + coef * shrink)
