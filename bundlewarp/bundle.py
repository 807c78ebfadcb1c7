"""The measurement bundle π: E = M × Y → M and what it gives a learner and a controller.

- :class:`MeasurementBundle`: the fiber ``π⁻¹(x) = {h(x) + v : ‖v_b‖ ≤ δ_b(x)}`` (centre, radius,
  membership) and its covariance Σ(x), which weights the learning loss.
- :class:`ConnectionEstimator`: the connection's feedback term as an observer,
  ``x̂' = f̂(x̂, u) + K(x̂)(y − h(x̂))``, integrated with forward Euler over ``dt``; the default gain is
  the steady-state Kalman gain of each channel, so it is large where the fiber is thin (good
  sensing) and small where it is wide.
- :func:`uncertainty_tube`: the Gronwall bound ε(t) on the estimation error and the measurement tube
  ``T_ε = {y : ‖y − h(φ_t(x))‖ ≤ L_h ε(t) + δ}``.
- :func:`channel_tube`: the per-channel form of ε(t) with no feedback (dead reckoning from a
  certified reading), used by the fault monitor when a sensor is isolated.
- :func:`lipschitz_estimate`, :func:`log_norm_estimate`: the local Lipschitz constant and the
  one-sided (logarithmic-norm) one of a map from its Jacobians (computed, not assumed).
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from .dynamics import INTEGRATORS
from .sensors import SensorArray

__all__ = ["MeasurementBundle", "ConnectionEstimator", "kalman_gain", "uncertainty_tube", "channel_tube",
           "model_jacobian", "log_norm_estimate", "lipschitz_estimate"]


class MeasurementBundle:
    """Fibers of a sensor array over a batch of states ``x [N, n]``."""

    def __init__(self, sensors: SensorArray):
        self.sensors = sensors

    def fiber(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(centre h(x) [N, k], radius δ(x) [N, k])``."""
        return self.sensors.h(x), self.sensors.radius(x)

    def contains(self, x: torch.Tensor, y: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
        """``[N] bool``: ``y`` lies in the fiber of ``x`` (every block within its ball)."""
        centre = self.sensors.h(x)
        if y.shape != centre.shape:
            raise ValueError(f"y: shape {tuple(y.shape)}; accepted: {tuple(centre.shape)} (= h(x))")
        rb = self.sensors.block_radius(x)
        ok = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        for i, b in enumerate(self.sensors.blocks):
            s = self.sensors.block_slice(b.name)
            ok &= (y[:, s] - centre[:, s]).norm(dim=1) <= rb[:, i] * (1.0 + tol) + tol
        return ok

    def covariance(self, x: torch.Tensor) -> torch.Tensor:
        """Σ(x) ``[N, k, k]``: covariance of the nominal in-fiber noise."""
        return self.sensors.covariance(x)


def kalman_gain(measurement_var: torch.Tensor, process_var: torch.Tensor | float, dt: float) -> torch.Tensor:
    """Continuous-time steady-state Kalman gain per channel (units 1/s).

    For a random walk with process variance ``process_var·dt`` per step and measurement variance
    ``measurement_var``, the steady-state discrete gain ``L`` solves ``L² R / (1 − L) = Q``:
    ``L = (−Q + sqrt(Q² + 4 Q R)) / (2 R) = 2Q / (Q + sqrt(Q² + 4 Q R))`` (the second form has no
    cancellation); the continuous gain is ``L / dt``. ``R → 0`` gives ``L → 1`` (trust the sensor),
    ``R → ∞`` gives ``L → 0``.
    """
    q = torch.as_tensor(process_var, dtype=measurement_var.dtype, device=measurement_var.device) * dt
    r = measurement_var.clamp_min(0.0)
    gain = 2.0 * q / (q + torch.sqrt(q * q + 4.0 * q * r))
    return gain.clamp(0.0, 1.0) / dt


class ConnectionEstimator:
    """Observer ``x̂_{t+dt} = Φ_dt(x̂_t, u_t) + dt·K(x̂_t)(y_t − h(x̂_t))``, the discrete form of
    ``x̂' = f̂(x̂, u) + K(x̂)(y − h(x̂))`` with ``Φ_dt`` one step of ``f̂`` with u held.

    Args:
        model: ``f̂(x, u) -> ẋ`` (e.g. a :class:`bundlewarp.dynamics.NeuralODE`).
        dt: seconds per :meth:`update`.
        process_var: variance rate per state channel (units² / s) of what ``f̂`` misses; sets the
            default gain together with the fiber radius.
        h: measurement map of the estimated state (default identity: ``y`` measures ``x``).
        gain: optional ``K(x̂, radius) -> [N, n, k]``; default diagonal :func:`kalman_gain` with
            measurement variance δ²/3 per channel (conservative for a ball of dim ≥ 1).
        integrator: ``Φ_dt``, ``"rk4"`` (default) or ``"euler"``. Forward Euler amplifies an
            undamped mode of frequency ω by ``√(1 + (ω dt)²)`` per step (1.8 % at ω dt = 0.19, the
            grid's inter-node mode at 20 ms), which a small gain cannot hold back; RK4 does not.
    """

    def __init__(self, model: Callable, dt: float, process_var: torch.Tensor | float,
                 h: Callable | None = None, gain: Callable | None = None, integrator: str = "rk4"):
        if not (dt > 0.0):
            raise ValueError(f"dt: got {dt}; accepted: > 0 seconds")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator: got {integrator!r}; accepted: {sorted(INTEGRATORS)}")
        self.step = INTEGRATORS[integrator]
        self.model, self.dt, self.process_var = model, float(dt), process_var
        self.h = h if h is not None else (lambda x: x)
        self.gain = gain

    def K(self, x_hat: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        """The connection gain ``[N, n, k]`` at ``x̂`` given the fiber radius ``[N, k]``."""
        if self.gain is not None:
            return self.gain(x_hat, radius)
        if radius.shape != x_hat.shape:
            raise ValueError(f"radius: shape {tuple(radius.shape)}; accepted: {tuple(x_hat.shape)} with the identity h")
        return torch.diag_embed(kalman_gain(radius**2 / 3.0, self.process_var, self.dt))

    def update(self, x_hat: torch.Tensor, u: torch.Tensor, y: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        """One observer step; returns ``x̂`` at ``t + dt``."""
        if not torch.isfinite(y).all():
            raise ValueError("y: contains NaN or inf; accepted: finite measurements")
        innovation = y - self.h(x_hat)
        correction = torch.einsum("nik,nk->ni", self.K(x_hat, radius), innovation)
        return self.step(self.model, x_hat, u, self.dt) + self.dt * correction


def uncertainty_tube(t: torch.Tensor, eps0: float, lipschitz_f: float, gain: float, radius: float,
                     model_error: float = 0.0, lipschitz_h: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Gronwall bound on the observer error and the measurement tube radius.

    With error ``e = x̂ − x`` obeying ``‖e‖' ≤ (L_f − k)‖e‖ + k·δ + ρ`` (``L_f`` Lipschitz constant of
    f̂ in x, ``k`` the smallest gain eigenvalue, δ the fiber radius, ρ the model-error bound),
    Gronwall's inequality gives ``ε(t) = ε0·e^{a t} + (kδ + ρ)(e^{a t} − 1)/a`` with ``a = L_f − k``
    (``a = 0``: ``ε0 + (kδ + ρ)t``). The tube in measurement space has radius ``L_h·ε(t) + δ``.

    Returns ``(eps [T], tube_radius [T])`` for times ``t [T]`` (seconds).
    """
    for name, v in (("eps0", eps0), ("lipschitz_f", lipschitz_f), ("gain", gain), ("radius", radius),
                    ("model_error", model_error), ("lipschitz_h", lipschitz_h)):
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"{name}: got {v}; accepted: finite, >= 0")
    t = torch.as_tensor(t, dtype=torch.float64)
    a = lipschitz_f - gain
    forcing = gain * radius + model_error
    if abs(a) < 1e-12:
        eps = eps0 + forcing * t
    else:
        growth = torch.exp(a * t)
        eps = eps0 * growth + forcing * (growth - 1.0) / a
    return eps, lipschitz_h * eps + radius


def channel_tube(t: torch.Tensor, eps0: torch.Tensor, lipschitz_f, model_error: torch.Tensor,
                 growth: float | None = None) -> torch.Tensor:
    """Per-channel bound on the error of a dead-reckoned state ``[N, d]`` after ``t [N]`` seconds.

    Dead reckoning from a certified reading (``|e_i(0)| ≤ eps0_i``, ``eps0 [N, d]``) with the
    learned ``f̂`` whose error is ``|f̂_i − f_i| ≤ ρ_i`` (``model_error [d]``). With ``μ``
    (``growth``, 1/s, may be negative) a bound on the logarithmic norm ``μ₂(∂f̂/∂z)`` (one-sided
    Lipschitz constant; default the Lipschitz constant, ``μ₂ ≤ ‖·‖₂``), ``‖e‖' ≤ μ‖e‖ + ‖ρ‖`` gives
    the norm bound ``ε(t)``: :func:`uncertainty_tube` with ``a = μ`` (gain 0 when μ ≥ 0) from
    ``‖eps0‖`` forced by ``‖ρ‖``. Channel by channel, with ``L_i`` (``lipschitz_f``, scalar or
    ``[d]``) bounding ``‖∇f̂_i‖``, ``|e_i|' ≤ |f̂_i(ẑ) − f̂_i(z)| + ρ_i ≤ L_i ε + ρ_i``, so

        ``c_i(t) = min(ε(t), eps0_i + ρ_i t + L_i ∫₀ᵗ ε)``,  ``∫₀ᵗ ε = ‖eps0‖ G(t) + ‖ρ‖ (G(t) − t)/μ``,

    ``G(t) = (e^{μt} − 1)/μ``. A position channel thus grows by ``ρ_q t`` plus the integral of the
    whole tube (the velocity error in it): for a double integrator it is ``e_q0 + e_v0 t + a t²/2``
    to first order. (With μ = L_i = L the channel bound is never looser than ε.) Returns ``[N, d]``;
    ``t = 0`` gives ``eps0``."""
    t = torch.as_tensor(t, dtype=eps0.dtype, device=eps0.device)
    rows = torch.as_tensor(lipschitz_f, dtype=eps0.dtype, device=eps0.device)
    if not (torch.isfinite(rows).all() and (rows >= 0).all()) or rows.ndim > 1 or rows.numel() not in (1, eps0.shape[1]):
        raise ValueError(f"lipschitz_f: got {lipschitz_f}; accepted: finite, >= 0, a scalar or [{eps0.shape[1]}]")
    mu = float(rows.max()) if growth is None else float(growth)
    if not math.isfinite(mu):
        raise ValueError(f"growth: got {growth}; accepted: finite (1/s)")
    rho = torch.as_tensor(model_error, dtype=eps0.dtype, device=eps0.device)
    if rho.ndim != 1 or rho.shape[0] != eps0.shape[1] or (rho < 0).any() or not torch.isfinite(rho).all():
        raise ValueError(f"model_error: need [{eps0.shape[1]}] finite values >= 0; got {tuple(rho.shape)}")
    e0, r = eps0.norm(dim=1), rho.norm()
    mt = mu * t
    # G = (e^{μt} − 1)/μ and H = (G − t)/μ = (e^{μt} − 1 − μt)/μ², both stable as μ t -> 0
    small = mt.abs() < 1e-4
    safe = mu if abs(mu) > 1e-30 else 1e-30
    g = torch.where(small, t * (1 + mt / 2), torch.expm1(mt) / safe)
    h = torch.where(small, t * t * (0.5 + mt / 6), (torch.expm1(mt) - mt) / (safe * safe))
    eps = e0 * torch.exp(mt) + r * g                                            # [N]
    integral = e0 * g + r * h                                                   # ∫₀ᵗ ε  [N]
    per_channel = eps0 + rho * t[:, None] + rows * integral[:, None]
    return torch.minimum(per_channel, eps[:, None])


def model_jacobian(fn: Callable[..., torch.Tensor], x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``∂fn/∂x [B, n_out, n]`` of ``x ↦ fn(x, u)`` at each sample ``x [B, n]``, ``u [B, m]``, by one
    backward pass per output over the whole batch (``fn`` must treat samples independently, e.g. a
    :class:`~bundlewarp.dynamics.NeuralODE`, whose input checks ``vmap`` cannot trace)."""
    with torch.enable_grad():
        xg = x.detach().clone().requires_grad_(True)
        out = fn(xg, u.detach())
        return torch.stack([torch.autograd.grad(out[:, i].sum(), xg, retain_graph=True)[0]
                            for i in range(out.shape[1])], dim=1)


def log_norm_estimate(jac: torch.Tensor) -> torch.Tensor:
    """Largest logarithmic norm ``μ₂(J) = λ_max((J + Jᵀ)/2)`` over a batch of square Jacobians
    ``[B, n, n]``: the local one-sided Lipschitz constant (``⟨f(a) − f(b), a − b⟩ ≤ μ‖a − b‖²``),
    the growth rate of ``‖e‖`` for ``e' = f(a) − f(b)``; negative for a contraction."""
    return torch.linalg.eigvalsh(0.5 * (jac + jac.transpose(1, 2)))[:, -1].max()


def lipschitz_estimate(fn: Callable[..., torch.Tensor], x: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
    """Largest spectral norm of the Jacobian ``∂fn/∂x`` over the sample ``x [B, n]`` (with
    ``u [B, m]``: of ``x ↦ fn(x, u)``, each sample with its own input).

    A local Lipschitz constant of ``fn`` on the sampled region (a lower bound of the global one;
    sample the region the tube must cover). With ``u`` the Jacobian is :func:`model_jacobian`'s.
    """
    if u is None:
        jac = torch.func.vmap(torch.func.jacrev(lambda xi: fn(xi.unsqueeze(0)).squeeze(0)))(x)
    else:
        jac = model_jacobian(fn, x, u)
    return torch.linalg.matrix_norm(jac, ord=2).max()
