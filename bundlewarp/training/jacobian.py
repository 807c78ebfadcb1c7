"""Jacobian-aware training: the simulator's tape gives the exact sensitivities of the learned state
to the control (and to the state) along the collected rollouts; a loss term matches the model's.

What the tape reveals that a robot's log would not: the TRUE state along the rollout (the replay
of the recorded controls from the episode's true start) and the exact derivatives
``Ju = ∂z(t+K)/∂u`` (``u`` held over K steps) and ``Jz = ∂z(t+K)/∂z(t)`` at it, at the learned-state
level ``z = learn_state(x)``. No physical constant is read: the derivatives are the plant's
response, as a finite-difference experiment on the real robot would measure it with perfect
repeatability. ``Jz`` exists only where the learned state is the full state (``learn_state(x) ==
x``): for a reduced state (the quadrotor's ``[p, v]`` without attitude, the worm's pose) the
derivative with the hidden part held is not the model's.

The model's counterparts are the same derivatives of its own K-step RK4 rollout from the same
``z`` (``torch.func.jacrev``, differentiable in the parameters). The term is

    L_J = (1/B) Σ_b Σ_ij ((Ĵu − Ju)_bij s_j / (K dt))² / w_i   [+ the same for Jz with state scales],

the ż error (units of z per second) a control excursion of one standard deviation ``s_j`` would
cause, Σ-weighted per output channel by ``w_i`` (the derivative targets' mean variance), so it is
on the scale of the bundle-weighted derivative loss it is added to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from ..losses import bundle_weighted_loss
from .data import DynamicsDataset
from .fit import FitConfig, FitResult, fit_objective
from .rollout import model_rollout

__all__ = ["TapeJacobians", "tape_jacobians", "central_jacobians", "SENSITIVITIES", "replay_tape_jacobians",
           "model_jacobians", "jacobian_loss", "input_matrix_error", "train_jacobian"]

Step = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class TapeJacobians:
    """``z [B, d]`` learned state at each linearisation point, ``u [B, m]`` the control held over
    ``steps`` steps of ``dt`` s, ``Ju [B, d, m]`` and (or ``None``) ``Jz [B, d, d]``."""

    z: torch.Tensor
    u: torch.Tensor
    Ju: torch.Tensor
    Jz: torch.Tensor | None
    steps: int
    dt: float

    def __len__(self) -> int:
        return self.z.shape[0]

    def subset(self, index: torch.Tensor) -> "TapeJacobians":
        return TapeJacobians(self.z[index], self.u[index], self.Ju[index],
                             None if self.Jz is None else self.Jz[index], self.steps, self.dt)

    @staticmethod
    def concat(parts: list["TapeJacobians"]) -> "TapeJacobians":
        if not parts:
            raise ValueError("parts: need at least one TapeJacobians")
        jz = None if parts[0].Jz is None else torch.cat([p.Jz for p in parts])
        return TapeJacobians(torch.cat([p.z for p in parts]), torch.cat([p.u for p in parts]),
                             torch.cat([p.Ju for p in parts]), jz, parts[0].steps, parts[0].dt)


def tape_jacobians(step: Step, learn_state: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor,
                   u: torch.Tensor, steps: int = 1, state_jacobian: bool = False
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(z [N, d], Ju [N, d, m], Jz [N, d, d] or None)`` of ``z(K) = learn_state(step^K(x, u))``
    with ``u [N, m]`` held, by one reverse pass per output channel (every world at once: the worlds
    are independent). ``step`` is differentiable (a scene's Warp tape, or any torch function);
    ``state_jacobian`` requires ``learn_state(x) == x``."""
    if int(steps) < 1:
        raise ValueError(f"steps: got {steps}; accepted: an int >= 1")
    z = learn_state(x).detach()
    if state_jacobian and not (z.shape == x.shape and torch.equal(z, x)):
        raise ValueError("state_jacobian: accepted only where learn_state(x) is x itself (a reduced "
                         "state has no state Jacobian with the hidden part held)")
    rows_u, rows_z = [], []
    for i in range(z.shape[1]):
        uu = u.detach().clone().requires_grad_(True)
        xx = x.detach().clone().requires_grad_(state_jacobian)
        xk = xx
        for _ in range(int(steps)):
            xk = step(xk, uu)
        out = learn_state(xk)[:, i].sum()
        grads = torch.autograd.grad(out, [uu, xx] if state_jacobian else [uu])
        rows_u.append(grads[0])
        if state_jacobian:
            rows_z.append(grads[1])
    Ju = torch.stack(rows_u, 1)
    Jz = torch.stack(rows_z, 1) if state_jacobian else None
    return z, Ju, Jz


@torch.no_grad()
def central_jacobians(step: Step, learn_state: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor,
                      u: torch.Tensor, u_min: torch.Tensor, u_max: torch.Tensor, steps: int = 1,
                      eps: float = 0.05) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(z [N, d], Ju [N, d, m], u_c [N, m])``: central differences of the simulator's forward,
    ``Ju[:, :, j] = (z(K; u_c + ε h_j e_j) − z(K; u_c − ε h_j e_j)) / (2 ε h_j)`` with ``h_j`` the
    half range of control ``j`` (``u_min, u_max [m]``) and ``u`` held over ``K = steps`` steps; the
    centre ``u_c`` is ``u`` moved inside ``[u_min + ε h, u_max − ε h]`` so that no probe is clipped
    (the Jacobian belongs to ``u_c``, returned). ``2m`` forward rollouts instead of ``d`` reverse
    passes: for a plant with few controls whose reverse pass costs many forwards (the worm's MPM:
    6 reverse passes ~10x a forward each, against 4 forwards). ``eps`` in (0, 0.5]: the probe as a
    share of the half range."""
    if int(steps) < 1:
        raise ValueError(f"steps: got {steps}; accepted: an int >= 1")
    if not 0.0 < float(eps) <= 0.5:
        raise ValueError(f"eps: got {eps}; accepted: in (0, 0.5] (a share of each control's half range)")
    lo, hi = u_min.to(u), u_max.to(u)
    h = float(eps) * 0.5 * (hi - lo)
    if not bool((h > 0).all()):
        raise ValueError(f"u_min, u_max: need u_min < u_max per control; got {u_min.tolist()}, {u_max.tolist()}")
    uc = torch.maximum(torch.minimum(u, hi - h), lo + h)

    def final(uu):
        xk = x
        for _ in range(int(steps)):
            xk = step(xk, uu)
        return learn_state(xk)

    cols = []
    for j in range(u.shape[1]):
        e = torch.zeros_like(uc)
        e[:, j] = h[j]
        cols.append((final(uc + e) - final(uc - e)) / (2.0 * h[j]))
    return learn_state(x), torch.stack(cols, -1), uc


#: Where the linearisations come from (:func:`replay_tape_jacobians`).
SENSITIVITIES = ("tape", "central")


def replay_tape_jacobians(scene, seed: int, u: torch.Tensor, every: int = 10, steps: int = 1,
                          state_jacobian: bool = False, z_meas: torch.Tensor | None = None,
                          z_radius: torch.Tensor | None = None, sensitivity: str = "tape",
                          eps: float = 0.05) -> TapeJacobians:
    """Tape Jacobians along a collected rollout: ``scene.reset(seed)`` (the collection's seed),
    the recorded controls ``u [T, N, m]`` replayed from the true start, one linearisation every
    ``every`` steps (``t + steps ≤ T``). With ``z_meas, z_radius [T+1, N, d]`` (the record) the
    replay is checked against the measurements (``|learn_state(x) − z_meas| ≤ z_radius``), so a
    replay that does not reproduce the collected rollout raises instead of teaching wrong slopes.
    ``sensitivity``: ``"tape"`` (reverse passes, :func:`tape_jacobians`) or ``"central"``
    (:func:`central_jacobians` of the simulator's forward with probe ``eps``; no state Jacobian)."""
    if int(every) < 1:
        raise ValueError(f"every: got {every}; accepted: an int >= 1")
    if sensitivity not in SENSITIVITIES:
        raise ValueError(f"sensitivity: got {sensitivity!r}; accepted: {list(SENSITIVITIES)}")
    if sensitivity == "central" and state_jacobian:
        raise ValueError("state_jacobian: accepted only with sensitivity='tape'")
    T = u.shape[0]
    dev = scene.device
    bounds = [torch.tensor(b, dtype=torch.float32, device=dev) for b in (scene.spec.control_min, scene.spec.control_max)]
    x = scene.reset(seed).x0
    parts = []
    for t in range(T + 1):
        if z_meas is not None:
            err = (scene.learn_state(x).cpu() - z_meas[t]).abs() - z_radius[t]
            if bool((err > 1e-4 * (1.0 + z_radius[t])).any()):
                raise ValueError(f"u: the replay leaves the recorded measurements at step {t} (by "
                                 f"{float(err.max()):.3g}); accepted: the controls of a collection with seed {seed}")
        if t % int(every) == 0 and t + int(steps) <= T:
            ut, Jz = u[t].to(dev), None
            if sensitivity == "tape":
                z, Ju, Jz = tape_jacobians(scene.step, scene.learn_state, x, ut, steps, state_jacobian)
            else:
                z, Ju, ut = central_jacobians(scene.step, scene.learn_state, x, ut, bounds[0], bounds[1], steps, eps)
            parts.append(TapeJacobians(z.cpu(), ut.cpu(), Ju.cpu(), None if Jz is None else Jz.cpu(),
                                       int(steps), float(scene.spec.dt)))
        if t < T:
            with torch.no_grad():
                x = scene.step(x, u[t].to(dev))
    return TapeJacobians.concat(parts)


def model_jacobians(model: nn.Module, z: torch.Tensor, u: torch.Tensor, dt: float, steps: int = 1,
                    state_jacobian: bool = False, method: str = "rk4"
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The model's ``(Ĵu [B, d, m], Ĵz [B, d, d] or None)`` of its ``steps``-step rollout from
    ``z [B, d]`` with ``u [B, m]`` held; differentiable in the model's parameters. The samples are
    independent, so the Jacobian of the batch sum is every sample's Jacobian."""

    def final(zz, uu):
        return model_rollout(model, zz, uu.expand(int(steps), *uu.shape), dt, method)[-1].sum(0)

    argnums = (0, 1) if state_jacobian else (1,)
    jac = torch.func.jacrev(final, argnums=argnums)(z, u)            # each [d, B, ·]
    Ju = jac[-1].permute(1, 0, 2)
    return Ju, (jac[0].permute(1, 0, 2) if state_jacobian else None)


def jacobian_loss(model: nn.Module, tape: TapeJacobians, weight: torch.Tensor, control_scale: torch.Tensor,
                  state_scale: torch.Tensor | None = None, method: str = "rk4") -> torch.Tensor:
    """``L_J`` (module docstring): ``weight [d]`` variances (units of ż squared), ``control_scale
    [m]`` and, when the tape has ``Jz``, ``state_scale [d]`` (units of u and z). Dimensionless."""
    use_z = tape.Jz is not None
    if use_z and state_scale is None:
        raise ValueError("state_scale: needed when the tape holds state Jacobians (Jz)")
    Ju, Jz = model_jacobians(model, tape.z, tape.u, tape.dt, tape.steps, use_z, method)
    span = tape.steps * tape.dt
    err = (((Ju - tape.Ju) * control_scale / span) ** 2).sum(-1)        # [B, d]
    if use_z:
        err = err + (((Jz - tape.Jz) * state_scale / span) ** 2).sum(-1)
    return (err / weight).sum(-1).mean()


@torch.no_grad()
def input_matrix_error(model: nn.Module, tape: TapeJacobians, rows: slice | None = None,
                       method: str = "rk4") -> float:
    """Relative Frobenius error ``‖Ĵu − Ju‖ / ‖Ju‖`` over all samples (output ``rows`` only, e.g.
    the rate channels), the model's K-step input sensitivity against the tape's."""
    Ju, _ = model_jacobians(model, tape.z, tape.u, tape.dt, tape.steps, False, method)
    rows = slice(None) if rows is None else rows
    return float((Ju[:, rows] - tape.Ju[:, rows]).norm() / tape.Ju[:, rows].norm().clamp_min(1e-30))


def train_jacobian(model: nn.Module, ds: DynamicsDataset, tape: TapeJacobians, config: FitConfig | None = None,
                   jacobian_weight: float = 1.0, seed: int = 0, method: str = "rk4",
                   progress: bool | int = False, jacobian_batch: int = 64) -> FitResult:
    """Fit ``model`` to the bundle-weighted derivative loss on ``ds`` plus ``jacobian_weight × L_J``
    on ``tape``: a batch of derivative samples ``idx`` is paired with the tape samples
    ``idx[:jacobian_batch] mod len(tape)`` (the model's K-step Jacobians cost about K times a
    derivative sample each). Scales: ``w`` the mean of ``ds.sigma``, ``s`` the standard deviations
    of ``ds.u`` and ``ds.z``. ``jacobian_weight = 0`` is the plain derivative fit."""
    if not jacobian_weight >= 0:
        raise ValueError(f"jacobian_weight: got {jacobian_weight}; accepted: >= 0")
    if int(jacobian_batch) < 1:
        raise ValueError(f"jacobian_batch: got {jacobian_batch}; accepted: an int >= 1")
    if len(tape) == 0:
        raise ValueError("tape: empty")
    dev = ds.z.device
    tape = TapeJacobians(tape.z.to(dev, ds.z.dtype), tape.u.to(dev, ds.z.dtype), tape.Ju.to(dev, ds.z.dtype),
                         None if tape.Jz is None else tape.Jz.to(dev, ds.z.dtype), tape.steps, tape.dt)
    weight, us, zs = ds.sigma.mean(0), ds.u.std(0).clamp_min(1e-12), ds.z.std(0).clamp_min(1e-12)

    def objective(m, idx, epoch):
        fit = bundle_weighted_loss(m(ds.z[idx], ds.u[idx]), ds.zdot[idx], ds.sigma[idx])
        if jacobian_weight == 0:
            return fit
        return fit + jacobian_weight * jacobian_loss(m, tape.subset(idx[:jacobian_batch] % len(tape)), weight, us, zs,
                                                        method)

    return fit_objective(model, objective, len(ds), config, seed=seed, progress=progress)
