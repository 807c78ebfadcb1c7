"""``data-filter`` (Wabersich et al. 2023, the data-driven predictive safety filter): at every
control step a short-horizon MPC on the learned model finds the input closest to the nominal
one whose predicted trajectory stays in the tightened constraint set and ends in a safe terminal
set; the nominal input passes unchanged when a safe backup trajectory follows it.

The plan is ``U [N, B, m]``: ``B`` input blocks, each held over ``steps / B`` of the ``steps``
prediction intervals of ``horizon / steps`` seconds (zero-order hold, RK4 on the model). Per world:

    minimise ‖(u_0 − u_nom)/s‖² + w_tail Σ_{b≥1} ‖(u_b − ū_b)/s‖²
    subject to  b_j(z_k) ≥ τ_jk  (every barrier row j, every interval end k = 1..steps),
                ψ_j(z_H) = ∇_q b_j·q̇ + α1·b_j ≥ τ_jH  (relative degree 2: the terminal set),
                u_min ≤ u_b ≤ u_max,

``s`` the scene's ``control_scale``, ``ū`` the current iterate (a proximal term that keeps the
problem strictly convex; ``w_tail`` small), ``τ`` the tightening (:class:`ModelErrorTightening`:
the learned model's error bound carried along the prediction). The terminal set is the HOCBF's
safe set ``{b ≥ 0, ψ ≥ 0}``, which the CBF condition keeps invariant where the inputs suffice
(relative degree 1: ``b ≥ 0`` itself, the last path row).

Solved by sequential quadratic programming, batched over worlds: linearise the predicted
trajectory at the iterate (one batched Jacobian of the RK4 step per interval, sensitivities
``∂z_k/∂U`` by the chain rule), one QP over the horizon with the shared backends
(:class:`~bundlewarp.filter.SafetyFilter`) on the 16 rows nearest their bounds (the batched
kernel's size; every row is checked on the nonlinear prediction), repeat. A step:

1. the candidate ``[u_nom, the previous plan shifted by the time since it was made]`` (at an
   episode's start the tail is ``u_nom``) is predicted; where it is safe, ``u_nom`` is applied
   unchanged and the candidate becomes the plan;
2. elsewhere one QP with the first block held at ``u_nom`` looks for a safe backup after it
   (the optimum keeps ``u_nom`` exactly whenever one exists: no trade against the proximal term);
   where its prediction is safe, ``u_nom`` is applied;
3. elsewhere up to ``iterations`` SQP steps on every input, a world stopping once its iterate is
   safe and moves less than ``tol`` of the input range; of its iterates whose nonlinear
   prediction is safe, the one whose first input is closest to ``u_nom`` becomes the plan;
4. where none is, the previous plan, shifted, is applied (Wabersich's fallback: a plan that was
   safe stays safe under the nominal prediction) with status 1; with no previous plan, the last
   iterate (status 1 too).

The layer sees what a controller sees: the measured learned state and the fused environment
estimate are taken as exact (the published filter's robustness is to model error); the model's
error bound is its data-driven part. ``gp-mpc`` (:mod:`bundlewarp.safety.gpmpc`) is the same
solver with a Gaussian-process-corrected model and chance-constraint tightening.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from ..dynamics import rk4_step
from ..filter import SafetyFilter
from ..kernels import qp as qpk
from ..loop import Observation
from ..mcbf import _batch_independent, _row_grads
from ..scenes.base import Episode, Scene
from .base import SafetyInfo, SafetyLayer
from .cbf import FilterSettings

__all__ = ["PredictiveSettings", "Prediction", "predict", "ModelErrorTightening", "PredictiveFilter"]

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class PredictiveSettings:
    """The MPC's size. ``horizon`` (s; ``None``: 4/α1 of the filter gains, the barrier's own
    response time); ``steps`` prediction intervals (constraint checks); ``blocks`` input blocks
    (``steps`` a multiple of it; ``blocks·m`` up to 16 keeps the QP on the batched kernel);
    ``substeps`` RK4 steps per interval; ``iterations`` SQP steps
    per control step; ``tail_weight`` the proximal weight of the later blocks; ``tol`` accepted
    row violation of a plan (relative: ``tol·(1 + |b|)``, the rows' units)."""

    horizon: float | None = None
    steps: int = 10
    blocks: int = 5
    substeps: int = 1
    iterations: int = 3
    tail_weight: float = 1e-4
    tol: float = 1e-5

    def __post_init__(self):
        if self.horizon is not None and not (math.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon: got {self.horizon}; accepted: None or a finite time > 0 s")
        for name in ("steps", "blocks", "substeps", "iterations"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: got {v!r}; accepted: an int >= 1")
        if self.steps % self.blocks:
            raise ValueError(f"steps/blocks: {self.steps} intervals do not split into {self.blocks} blocks; "
                             "accepted: steps a multiple of blocks")
        if not (0 < self.tail_weight <= 1):
            raise ValueError(f"tail_weight: got {self.tail_weight}; accepted: in (0, 1]")
        if not (0 < self.tol < 1):
            raise ValueError(f"tol: got {self.tol}; accepted: in (0, 1)")

    def horizon_for(self, filter_settings: FilterSettings) -> float:
        """The horizon in seconds (``horizon``, else 4/α1)."""
        return self.horizon if self.horizon is not None else 4.0 / filter_settings.alpha1


@dataclass
class Prediction:
    """A predicted trajectory and its linearisation. ``z [H+1, N, d]`` states at the interval
    ends (``z[0]`` the start); ``u [H, N, m]`` the input held over each interval; ``jz [H, N, d, d]``,
    ``jw [H, N, d, d]`` the Jacobians of each interval's step map with respect to the state and to
    an additive error ``w`` of the model's output ``ż`` (state units per unit of ż); ``sens
    [H+1, N, d, B·m]`` ``∂z_k/∂U`` (the plan flattened block by block)."""

    z: torch.Tensor
    u: torch.Tensor
    jz: torch.Tensor
    jw: torch.Tensor
    sens: torch.Tensor

    def worlds(self, idx: torch.Tensor) -> "Prediction":
        """The prediction of the worlds ``idx [K]`` (long)."""
        return Prediction(*(t[:, idx] for t in (self.z, self.u, self.jz, self.jw, self.sens)))


def _step(f: Field, z: torch.Tensor, u: torch.Tensor, w: torch.Tensor, dt: float, substeps: int) -> torch.Tensor:
    """``substeps`` RK4 steps of ``ż = f(z, u) + w`` over ``dt`` seconds, ``u`` and ``w`` held."""
    def field(zz, uu):
        return f(zz, uu) + w
    for _ in range(substeps):
        z = rk4_step(field, z, u, dt / substeps)
    return z


def _linear_step(f: Field, z: torch.Tensor, u: torch.Tensor, dt: float, substeps: int):
    """One interval: ``z_next [N, d]`` and its Jacobians ``∂/∂z``, ``∂/∂u``, ``∂/∂w`` (``[N, d, ·]``)
    by one batched backward pass over the d outputs (the worlds are independent)."""
    with torch.enable_grad():
        zz = z.detach().requires_grad_(True)
        uu = u.detach().requires_grad_(True)
        ww = torch.zeros_like(zz, requires_grad=True)
        out = _step(f, zz, uu, ww, dt, substeps)
        jz, ju, jw = _row_grads(out, (zz, uu, ww))
    return out.detach(), jz.transpose(0, 1), ju.transpose(0, 1), jw.transpose(0, 1)


def predict(f: Field, z0: torch.Tensor, plan: torch.Tensor, horizon: float, steps: int, substeps: int = 1
            ) -> Prediction:
    """The :class:`Prediction` of ``plan [N, B, m]`` from ``z0 [N, d]`` over ``horizon`` seconds in
    ``steps`` intervals (block ``b`` held over intervals ``b·steps/B .. (b+1)·steps/B − 1``).
    ``f`` must treat the items of a batch independently (a learned model does): the intervals'
    Jacobians are taken in one pass over all ``steps·N`` (state, input) pairs."""
    n, blocks, m = plan.shape
    d, per = z0.shape[1], steps // blocks
    dt = horizon / steps
    us = plan.detach().repeat_interleave(per, dim=1).transpose(0, 1)           # [H, N, m]
    zs = [z0.detach()]
    with torch.no_grad():
        zero = torch.zeros_like(zs[0])
        for k in range(steps):
            zs.append(_step(f, zs[-1], us[k], zero, dt, substeps))
    z = torch.stack(zs)
    _, jz, ju, jw = _linear_step(f, z[:-1].reshape(-1, d), us.reshape(-1, m), dt, substeps)
    jz, ju, jw = (j.reshape(steps, n, d, -1) for j in (jz, ju, jw))
    sens = [z0.new_zeros(n, d, blocks * m)]
    for k in range(steps):
        s = jz[k] @ sens[-1]
        b = k // per
        s[:, :, b * m:(b + 1) * m] += ju[k]
        sens.append(s)
    return Prediction(z, us, jz, jw, torch.stack(sens))


class ModelErrorTightening:
    """``τ = Σ_i |(∇_z r · ∂z_k/∂w)_i|·e_i``: the first-order worst case of a row ``r`` at interval
    end ``k`` under a constant error ``|w_i| ≤ e_i`` of the model's output ``ż`` (the run's model
    error bound, a per-world bias the learner cannot see), ``∂z_k/∂w`` from the prediction's
    Jacobians. ``model_error [d]`` (state units per second); ``None``: no tightening."""

    def __init__(self, model_error: torch.Tensor | None):
        if model_error is not None and not (model_error.ndim == 1 and torch.isfinite(model_error).all()
                                            and (model_error >= 0).all()):
            raise ValueError("model_error: accepted: None or a finite tensor [d] >= 0")
        self.model_error = model_error

    def __call__(self, pred: Prediction, grads: torch.Tensor, steps: list[int]) -> torch.Tensor:
        """``grads [K, N, c, d]``: a row set's gradients in z, entry ``i`` at interval end
        ``steps[i]`` -> ``τ [K, N, c]``."""
        if self.model_error is None:
            return torch.zeros(grads.shape[:3], dtype=grads.dtype, device=grads.device)
        sens = [torch.zeros_like(pred.jw[0])]
        for k in range(pred.jz.shape[0]):
            sens.append(pred.jz[k] @ sens[-1] + pred.jw[k])
        w = torch.stack(sens)[steps]                                        # [K, N, d, d]
        return ((grads @ w).abs() * self.model_error.to(grads)).sum(-1)


@dataclass
class _Rows:
    """The constraints of one plan: ``value [K, N, c]`` rows at interval ends 1..H (and the
    terminal rows last), ``grad [K, N, c, d]``, ``tight [K, N, c]``, ``step [K]`` each entry's
    interval end; ``violation [N]`` the plan's largest relative violation (≤ 0: safe)."""

    value: torch.Tensor
    grad: torch.Tensor
    tight: torch.Tensor
    step: list
    violation: torch.Tensor

    def worlds(self, idx: torch.Tensor) -> "_Rows":
        """The rows of the worlds ``idx [K]`` (long)."""
        return _Rows(self.value[:, idx], self.grad[:, idx], self.tight[:, idx], self.step, self.violation[idx])


class PredictiveFilter(SafetyLayer):
    """The predictive safety filter (module docstring).

    Args:
        model: the learned ``f̂(z, u) -> ż`` (the prediction model unless ``prediction`` is given).
        settings: the HOCBF gains (α1 for the terminal set and the default horizon) and QP backend.
        predictive: the MPC's size (:class:`PredictiveSettings`).
        tightening: ``(Prediction, grads [K, N, c, d], steps) -> τ [K, N, c]`` (the rows'
            gradients at the interval ends ``steps``)
            (:class:`ModelErrorTightening` by default, with no bound).
        prediction: the field the MPC predicts with (default ``model``; ``gp-mpc`` passes the
            Gaussian-process-corrected model).
    """

    def __init__(self, scene: Scene, model, settings: FilterSettings = FilterSettings(),
                 predictive: PredictiveSettings = PredictiveSettings(), tightening=None,
                 prediction: Field | None = None):
        super().__init__(scene)
        spec = scene.spec
        self.f = model if prediction is None else prediction
        self.settings, self.predictive = settings, predictive
        self.tightening = ModelErrorTightening(None) if tightening is None else tightening
        self.horizon = predictive.horizon_for(settings)
        self.block_time = self.horizon / predictive.blocks
        scale = torch.ones(spec.control_dim) if spec.control_scale is None else torch.tensor(spec.control_scale)
        self.scale = scale.to(scene.device)
        self.filter = SafetyFilter(backend=settings.backend)
        self.plan: torch.Tensor | None = None
        self.age: torch.Tensor | None = None
        self.stacked: bool | None = None  # barrier batch-independent (decided at the first step)

    def reset(self, episode: Episode) -> None:
        self.plan = self.age = None

    # -- the plan -----------------------------------------------------------------------------
    def shifted(self) -> torch.Tensor | None:
        """The previous plan re-timed to now (block ``b`` starts ``b·τ`` from now; the last block
        held), ``[N, B, m]``, or ``None`` at an episode's start."""
        if self.plan is None:
            return None
        B = self.predictive.blocks
        idx = torch.floor(self.age[:, None] / self.block_time) + torch.arange(B, device=self.age.device)
        idx = idx.long().clamp_max(B - 1)
        return self.plan.gather(1, idx[:, :, None].expand_as(self.plan))

    # -- the constraints of a plan ------------------------------------------------------------
    def rows(self, z0: torch.Tensor, env: torch.Tensor, plan: torch.Tensor) -> tuple[Prediction, _Rows]:
        """Predict ``plan`` from ``z0`` and evaluate every row with its gradient and tightening."""
        spec, p = self.scene.spec, self.predictive
        pred = predict(self.f, z0, plan, self.horizon, p.steps, p.substeps)
        n, H = z0.shape[0], p.steps
        if self.stacked is None:  # may the barrier see every interval end in one batch?
            self.stacked = _batch_independent(self.scene.barrier, self.f, z0, env, plan[:, 0]) is not None
        if self.stacked:
            v, g = self._barrier(pred.z[1:].reshape(H * n, -1), env.repeat(H, 1), terminal=False)
            vals, grads = [v.reshape(H, n, -1)], [g.reshape(H, n, *g.shape[1:])]
        else:
            vals, grads = zip(*(self._barrier(pred.z[k], env, terminal=False) for k in range(1, H + 1)))
            vals, grads = [torch.stack(vals)], [torch.stack(grads)]
        steps = list(range(1, H + 1))
        if spec.relative_degree == 2:
            v, g = self._barrier(pred.z[-1], env, terminal=True)
            vals.append(v[None])
            grads.append(g[None])
            steps.append(H)
        value, grad = torch.cat(vals), torch.cat(grads)
        tight = self.tightening(pred, grad, steps)
        slack = (tight - value) / (1.0 + value.abs())
        return pred, _Rows(value, grad, tight, steps, slack.amax(dim=(0, 2)))

    def _barrier(self, z: torch.Tensor, env: torch.Tensor, terminal: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """The barrier rows ``b [N, c]`` (or the terminal ``ψ = ∇_q b·q̇ + α1·b``) at ``z [N, d]``
        and their gradients in z ``[N, c, d]``."""
        cd = self.scene.spec.config_dim
        with torch.enable_grad():
            zz = z.detach().requires_grad_(True)
            b = self.scene.barrier(zz, env)
            b = b[:, None] if b.ndim == 1 else b
            if not terminal:
                g = _row_grads(b, (zz,))[0]
                return b.detach(), g.transpose(0, 1).detach()
            gb = _row_grads(b, (zz,), create_graph=True)[0]                      # [c, N, d]
            psi = (gb[..., :cd] * zz[:, cd:]).sum(-1).T + self.settings.alpha1 * b
            g = _row_grads(psi, (zz,))[0]
        return psi.detach(), g.transpose(0, 1).detach()

    # -- one SQP step -------------------------------------------------------------------------
    def qp_step(self, pred: Prediction, rows: _Rows, plan: torch.Tensor, u_nom: torch.Tensor, pin: bool = False
                ) -> torch.Tensor:
        """The QP on the rows linearised at ``plan [N, B, m]``: the next iterate ``[N, B, m]``.
        ``pin``: the first block held at ``u_nom`` (is there a safe backup after ``u_nom``?)."""
        n, B, m = plan.shape
        sens = pred.sens[rows.step]                                              # [K, N, d, B·m]
        A = (rows.grad @ sens).permute(1, 0, 2, 3).reshape(n, -1, B * m)         # [N, K·c, B·m]
        flat = plan.reshape(n, B * m)
        l = ((rows.tight - rows.value).permute(1, 0, 2).reshape(n, -1) + (A * flat[:, None]).sum(-1))
        lo, hi = self.u_min.repeat(n, B), self.u_max.repeat(n, B)
        if pin:
            lo, hi = torch.cat([u_nom, lo[:, m:]], 1), torch.cat([u_nom, hi[:, m:]], 1)
        # the QP keeps the rows nearest their bounds at the iterate, at most the batched kernel's
        # row count (rows left out are still checked on the nonlinear prediction; a plan that
        # breaks one is not accepted, and the next iteration takes it in)
        gap = ((rows.value - rows.tight) / (1.0 + rows.value.abs())).permute(1, 0, 2).reshape(n, -1)
        if gap.shape[1] > qpk.MAX_ROWS:
            keep = gap.topk(qpk.MAX_ROWS, dim=1, largest=False).indices
            A, l = A.gather(1, keep[:, :, None].expand(-1, -1, A.shape[2])), l.gather(1, keep)
        target = torch.cat([u_nom, flat[:, m:]], 1)
        tail = self.scale / math.sqrt(self.predictive.tail_weight)
        scale = torch.cat([self.scale, tail.repeat(B - 1)])
        u, _ = self.filter.solve(target, A, l, lo, hi, scale=scale)
        u = u.reshape(n, B, m)
        if pin:
            u[:, 0] = u_nom
        return u

    def _search(self, z0, env, plan, u_nom, pred, rows, kept):
        """Steps 2 and 3 (module docstring) on a batch whose worlds ``kept`` already have their
        plan (``pred``, ``rows``: the linearisation at ``plan``). Returns
        the chosen plans, the last iterates, which worlds found a safe plan, and each last
        iterate's largest row excess (rows' units)."""
        p, n = self.predictive, plan.shape[0]
        # 2. u_nom with the best backup the QP finds after it
        plan = torch.where(kept[:, None, None], plan, self.qp_step(pred, rows, plan, u_nom, pin=True))
        pred, rows = self.rows(z0, env, plan)
        kept = kept | (rows.violation <= p.tol)
        chosen = plan
        # 3. the SQP on every input until each world's iterate is safe and settled; the safe
        # iterate with the first input closest to u_nom is kept
        best = torch.full((n,), math.inf, device=plan.device)
        settled = kept.clone()
        span = (self.u_max - self.u_min).clamp_min(1e-12)
        for _ in range(p.iterations):
            if bool(settled.all()):
                break
            new = self.qp_step(pred, rows, plan, u_nom)
            moved = ((new - plan).abs() / span).amax(dim=(1, 2))
            plan = torch.where(settled[:, None, None], plan, new)
            pred, rows = self.rows(z0, env, plan)
            safe = (rows.violation <= p.tol) & ~settled
            cost = (((plan[:, 0] - u_nom) / self.scale) ** 2).sum(-1)
            better = safe & (cost < best)
            chosen = torch.where(better[:, None, None], plan, chosen)
            best = torch.where(better, cost, best)
            settled |= safe & (moved <= p.tol)
        excess = (rows.tight - rows.value).amax(dim=(0, 2)).clamp_min(0.0)
        return chosen, plan, kept | torch.isfinite(best), excess

    def act(self, obs: Observation, u_nom: torch.Tensor) -> tuple[torch.Tensor, SafetyInfo]:
        p, dev = self.predictive, u_nom.device
        n, m = u_nom.shape
        u_nom = self.clamp(u_nom)
        z0, env = obs.z_meas, obs.env
        prev = self.shifted()
        tail = u_nom[:, None].expand(n, p.blocks, m) if prev is None else prev
        plan = torch.cat([u_nom[:, None], tail[:, 1:]], 1)
        pred, rows = self.rows(z0, env, plan)
        tight1 = rows.tight[0]
        # 1. the candidate
        kept = rows.violation <= p.tol
        chosen, last, accepted = plan.clone(), plan.clone(), kept.clone()
        excess = torch.zeros(n, dtype=rows.value.dtype, device=dev)
        if not bool(kept.all()):
            if self.stacked:  # the rest on the worlds whose candidate failed (padded to a power of 2)
                idx = torch.nonzero(~kept)[:, 0]
                size = min(n, 1 << (len(idx) - 1).bit_length())
                idx = torch.cat([idx, idx[:1].expand(size - len(idx))])
                sub = self._search(z0[idx], env[idx], plan[idx], u_nom[idx], pred.worlds(idx), rows.worlds(idx),
                                   torch.zeros(size, dtype=torch.bool, device=dev))
                for full, part in zip((chosen, last, accepted, excess), sub):
                    full[idx] = part
            else:
                chosen, last, accepted, excess = self._search(z0, env, plan, u_nom, pred, rows, kept)
        # the fallback: the previous plan, shifted (its own timing kept), or the last iterate
        keep_plan = last if prev is None else self.plan
        keep_age = torch.zeros(n, device=dev) if prev is None else self.age
        backup = last if prev is None else prev
        u = torch.where(accepted[:, None], chosen[:, 0], backup[:, 0])
        self.plan = torch.where(accepted[:, None, None], chosen, keep_plan)
        self.age = torch.where(accepted, torch.zeros_like(keep_age), keep_age) + self.scene.spec.dt
        status = torch.where(accepted, 0, 1).to(torch.int8)
        slack = torch.where(accepted, torch.zeros_like(excess), excess)
        return u, SafetyInfo(status, slack.float(), tight1.float())
