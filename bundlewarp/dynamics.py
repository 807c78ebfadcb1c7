"""Learned continuous-time dynamics ``f̂θ(x, u) -> ẋ`` and fixed-step integrators.

:class:`NeuralODE` is the paper's model: an MLP (hidden 128-64-32, LayerNorm after each hidden
layer, ReLU) on normalised inputs, optionally fed invariant coordinates of a symmetry
(:mod:`bundlewarp.symmetry`) so the model is exactly equivariant, optionally added to a physics
prior with learnable parameters (the MLP then learns the residual):

    f̂(x, u) = to_world(x, μ_out + σ_out ⊙ MLP((z − μ_in) / σ_in)) + prior(x, u),
    z = [invariant(x), u].

With ``control_affine=True`` the MLP sees only the state features and outputs a drift and an input
matrix, ``MLP(s) = [a(s), B(s)]`` with ``f̂ = to_world(x, μ_out + σ_out ⊙ (a + B ũ))``, ``ũ`` the
normalised control: exactly affine in ``u``, the structure a CBF quadratic program assumes (its
affine rows are then exact for the model, not a linearisation at the nominal control). An
``input_mask`` (known actuator wiring: which state derivatives each input can move) zeroes the
network's ``B`` elsewhere, so the learner cannot invent couplings the plant does not have.

Integrators hold ``u`` constant over a step (zero-order hold) and are chosen by name from
:data:`INTEGRATORS`: ``"euler"`` (forward Euler) or ``"rk4"`` (classical Runge-Kutta, the default).
Everything is differentiable with ``torch.autograd``.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import nn

from .symmetry import GroupAction

__all__ = ["NeuralODE", "LinearPrior", "INTEGRATORS", "euler_step", "rk4_step"]

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def euler_step(f: Field, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """Forward Euler: ``x + dt f(x, u)``."""
    return x + dt * f(x, u)


def rk4_step(f: Field, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """Classical fourth-order Runge-Kutta with ``u`` held over the step."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


INTEGRATORS: dict[str, Callable[[Field, torch.Tensor, torch.Tensor, float], torch.Tensor]] = {
    "euler": euler_step,
    "rk4": rk4_step,
}


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt: expected a finite step > 0 s, got {dt}")
    return dt


def _integrator(method: str):
    if method not in INTEGRATORS:
        raise ValueError(f"method: unknown integrator {method!r}; accepted: {sorted(INTEGRATORS)}")
    return INTEGRATORS[method]


class LinearPrior(nn.Module):
    """Physics prior ``ẋ = A x + B u`` with learnable ``A [n, n]`` and ``B [n, m]``.

    ``A`` and ``B`` default to zeros; pass known values to start from them.
    ``learnable=False`` keeps them fixed (buffers).
    """

    def __init__(self, state_dim: int, control_dim: int, A=None, B=None, learnable: bool = True):
        super().__init__()
        A = torch.zeros(state_dim, state_dim) if A is None else torch.as_tensor(A, dtype=torch.float32)
        B = torch.zeros(state_dim, control_dim) if B is None else torch.as_tensor(B, dtype=torch.float32)
        if A.shape != (state_dim, state_dim):
            raise ValueError(f"A: expected shape {(state_dim, state_dim)}, got {tuple(A.shape)}")
        if B.shape != (state_dim, control_dim):
            raise ValueError(f"B: expected shape {(state_dim, control_dim)}, got {tuple(B.shape)}")
        if learnable:
            self.A = nn.Parameter(A.clone())
            self.B = nn.Parameter(B.clone())
        else:
            self.register_buffer("A", A.clone())
            self.register_buffer("B", B.clone())

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[N, n], [N, m] -> [N, n]``."""
        return x @ self.A.T + u @ self.B.T


class NeuralODE(nn.Module):
    """``f̂θ(x [N, n], u [N, m]) -> ẋ [N, n]``.

    Parameters
    ----------
    state_dim, control_dim: ``n`` and ``m``.
    hidden: widths of the hidden layers (paper: 128-64-32). Each is Linear → LayerNorm → ReLU.
    invariance: a :class:`~bundlewarp.symmetry.GroupAction`; the MLP then sees
        ``invariant(x)`` and its output is mapped back with ``to_world`` (exactly equivariant
        when the prior is too).
    prior: an ``nn.Module`` with ``forward(x, u) -> [N, n]`` whose output is added to the
        neural residual; its parameters are trained with the MLP.
    control_affine: the affine-in-u form ``a(x) + B(x) u`` (see the module docstring).
    input_mask: ``[n, m]`` bool (control-affine only): where the network's ``B`` may be nonzero,
        in its output coordinates (the world's when there is no invariance); the prior keeps its own.

    The normalisation buffers ``in_mean, in_std [k + m]`` and ``out_mean, out_std [n]`` start at
    0 and 1; :meth:`fit_normalisation` sets them from data. They live in the ``state_dict``.
    """

    def __init__(self, state_dim: int, control_dim: int, hidden: Sequence[int] = (128, 64, 32),
                 invariance: GroupAction | None = None, prior: nn.Module | None = None,
                 control_affine: bool = False, input_mask: torch.Tensor | None = None):
        super().__init__()
        if int(state_dim) < 1:
            raise ValueError(f"state_dim: expected >= 1, got {state_dim}")
        if int(control_dim) < 1:
            raise ValueError(f"control_dim: expected >= 1, got {control_dim}")
        hidden = tuple(int(h) for h in hidden)
        if not hidden or any(h < 1 for h in hidden):
            raise ValueError(f"hidden: expected one or more widths >= 1, got {hidden}")
        self.state_dim, self.control_dim = int(state_dim), int(control_dim)
        self.invariance = invariance
        self.control_affine = bool(control_affine)
        feat = invariance.invariant_dim(self.state_dim) if invariance is not None else self.state_dim
        layers: list[nn.Module] = []
        width = feat if self.control_affine else feat + self.control_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, self.state_dim * (1 + self.control_dim) if self.control_affine else self.state_dim))
        self.net = nn.Sequential(*layers)
        self.prior = prior
        if input_mask is not None:
            input_mask = torch.as_tensor(input_mask)
            if not self.control_affine:
                raise ValueError("input_mask: accepted only with control_affine=True (the general form has no input matrix)")
            if input_mask.dtype != torch.bool or input_mask.shape != (self.state_dim, self.control_dim):
                raise ValueError(f"input_mask: got {input_mask.dtype} {tuple(input_mask.shape)}; "
                                 f"accepted: bool [{self.state_dim}, {self.control_dim}]")
            self.register_buffer("input_mask", input_mask.clone())
        else:
            self.input_mask = None
        self.register_buffer("in_mean", torch.zeros(feat + self.control_dim))
        self.register_buffer("in_std", torch.ones(feat + self.control_dim))
        self.register_buffer("out_mean", torch.zeros(self.state_dim))
        self.register_buffer("out_std", torch.ones(self.state_dim))

    # -- checks ---------------------------------------------------------------------------------
    def _check_xu(self, x: torch.Tensor, u: torch.Tensor, xname: str = "x", uname: str = "u",
                  time_major: bool = False):
        if not (torch.is_tensor(x) and x.is_floating_point()):
            raise ValueError(f"{xname}: expected a floating-point tensor [N, {self.state_dim}]")
        if not (torch.is_tensor(u) and u.is_floating_point()):
            raise ValueError(f"{uname}: expected a floating-point tensor [N, {self.control_dim}]")
        if x.dim() != 2 or x.shape[1] != self.state_dim:
            raise ValueError(f"{xname}: expected shape [N, {self.state_dim}], got {tuple(x.shape)}")
        lead = "T, " if time_major else ""
        if u.dim() != (3 if time_major else 2) or u.shape[-2:] != (x.shape[0], self.control_dim):
            raise ValueError(
                f"{uname}: expected shape [{lead}{x.shape[0]}, {self.control_dim}], got {tuple(u.shape)}"
            )
        if x.dtype != self.in_mean.dtype or u.dtype != x.dtype:
            raise ValueError(
                f"{xname}, {uname}: dtypes {x.dtype}, {u.dtype} must both match the model's "
                f"{self.in_mean.dtype} (cast them, or call model.to(dtype))"
            )
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{xname}: contains NaN or inf")
        if not bool(torch.isfinite(u).all()):
            raise ValueError(f"{uname}: contains NaN or inf")

    # -- the vector field -----------------------------------------------------------------------
    def _features(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        z = self.invariance.invariant(x) if self.invariance is not None else x
        return torch.cat([z, u], dim=-1)

    def _f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The vector field without input checks (safe under ``torch.func`` transforms)."""
        z = (self._features(x, u) - self.in_mean) / self.in_std
        if self.control_affine:
            k = z.shape[-1] - self.control_dim
            out = self.net(z[..., :k])
            drift, gain = out[..., :self.state_dim], out[..., self.state_dim:]
            gain = gain.reshape(*gain.shape[:-1], self.state_dim, self.control_dim)
            if self.input_mask is not None:
                gain = gain * self.input_mask
            w = drift + (gain @ z[..., k:, None])[..., 0]
        else:
            w = self.net(z)
        w = w * self.out_std + self.out_mean
        if self.invariance is not None:
            w = self.invariance.to_world(x, w)
        if self.prior is not None:
            w = w + self.prior(x, u)
        return w

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``ẋ = f̂(x [N, n], u [N, m]) -> [N, n]`` (state units per second)."""
        self._check_xu(x, u)
        return self._f(x, u)

    @torch.no_grad()
    def fit_normalisation(self, x: torch.Tensor, u: torch.Tensor, xdot: torch.Tensor) -> None:
        """Set the normalisation buffers from data ``x [B, n], u [B, m], xdot [B, n]``.

        Inputs are standardised in the MLP's coordinates ``[invariant(x), u]``; outputs in its
        target coordinates ``from_world(x, xdot − prior(x, u))``. Components with (near) zero
        spread get std 1 so they are not blown up at test time.
        """
        self._check_xu(x, u)
        if xdot.shape != x.shape:
            raise ValueError(f"xdot: expected shape {tuple(x.shape)}, got {tuple(xdot.shape)}")
        if not bool(torch.isfinite(xdot).all()):
            raise ValueError("xdot: contains NaN or inf")
        if x.shape[0] < 2:
            raise ValueError(f"x: need at least 2 samples to fit the normalisation, got {x.shape[0]}")
        target = xdot - self.prior(x, u) if self.prior is not None else xdot
        if self.invariance is not None:
            target = self.invariance.from_world(x, target)
        for src, mean, std in ((self._features(x, u), self.in_mean, self.in_std),
                               (target, self.out_mean, self.out_std)):
            m, s = src.mean(0), src.std(0)
            s = torch.where(s > 1e-6 * (1.0 + m.abs()), s, torch.ones_like(s))
            mean.copy_(m.to(mean))
            std.copy_(s.to(std))

    # -- integration ----------------------------------------------------------------------------
    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float, method: str = "rk4") -> torch.Tensor:
        """One step of length ``dt`` s with ``u`` held: ``[N, n], [N, m] -> [N, n]``; ``method``:
        ``"rk4"`` (default) or ``"euler"`` (the keys of :data:`INTEGRATORS`)."""
        self._check_xu(x, u)
        return _integrator(method)(self._f, x, u, _check_dt(dt))

    def rollout(self, x0: torch.Tensor, us: torch.Tensor, dt: float, method: str = "rk4") -> torch.Tensor:
        """Integrate from ``x0 [N, n]`` under ``us [T, N, m]`` -> states ``[T+1, N, n]``
        (``x0`` first), ``method`` ``"rk4"`` (default) or ``"euler"``. Differentiable in ``x0``, ``us``
        and the parameters."""
        self._check_xu(x0, us, "x0", "us", time_major=True)
        step = _integrator(method)
        dt = _check_dt(dt)
        xs = [x0]
        for t in range(us.shape[0]):
            xs.append(step(self._f, xs[-1], us[t], dt))
        return torch.stack(xs)

    # -- derivatives ----------------------------------------------------------------------------
    def _jacobian(self, x, u, argnum: int, create_graph: bool) -> torch.Tensor:
        self._check_xu(x, u)

        def f1(xi, ui):
            return self._f(xi[None], ui[None])[0]

        jac = torch.func.vmap(torch.func.jacrev(f1, argnums=argnum))
        if create_graph:
            return jac(x, u)
        with torch.no_grad():
            return jac(x, u)

    def control_jacobian(self, x: torch.Tensor, u: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
        """``∂f̂/∂u [N, n, m]`` at each world's ``(x, u)``, batched (vmap of jacrev).

        ``create_graph=True`` keeps the result differentiable in the parameters and inputs.
        """
        return self._jacobian(x, u, 1, create_graph)

    def state_jacobian(self, x: torch.Tensor, u: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
        """``∂f̂/∂x [N, n, n]``, as :meth:`control_jacobian`."""
        return self._jacobian(x, u, 0, create_graph)

    def extra_repr(self) -> str:
        return (f"state_dim={self.state_dim}, control_dim={self.control_dim}, invariance={self.invariance!r}, "
                f"control_affine={self.control_affine}")
