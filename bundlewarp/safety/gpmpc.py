"""``gp-mpc`` (Hewing et al. 2020; Bonzanini et al. 2021): a Gaussian process on the learned
model's residual and a chance-constrained MPC on the corrected model.

The GP (:class:`ResidualGP`, GPyTorch exact inference, one independent GP per driven channel,
RBF kernel with one length scale per input, initialised at 1.0 on standardised inputs as in the
paper) is fitted to ``r = ż_fd − f̂(z, u)`` from the run's training trajectories
(:func:`~bundlewarp.safety.residual_data.residual_samples`). The MPC predicts with
``f̂(z, u) + μ_GP(z, u)`` (the driven channels) and propagates the state covariance along the
prediction by linearisation (Hewing et al. 2020):

    Σ_0 = 0,   Σ_{k+1} = J_z,k Σ_k J_z,kᵀ + J_w,k diag(σ²_GP(z_k, u_k)) J_w,kᵀ,

``J_w,k`` the interval's sensitivity to an error of ``ż`` held over it, ``σ²_GP`` the GP's
predictive variance (latent plus noise). Each row ``r`` (barrier or terminal, its gradient
``g``) is then required with probability ``1 − p`` under the Gaussian approximation:
``r(z̄_k) ≥ z_{1−p}·√(g Σ_k gᵀ)`` (:class:`ChanceTightening`). The optimisation is the predictive
filter's (:class:`~bundlewarp.safety.predictive.PredictiveFilter`: the input closest to the
nominal policy's, SQP batched over worlds, terminal set, shifted-plan fallback): the stage cost
is the distance to the nominal input, so the MPC tracks the same goal as every other method.
"""

from __future__ import annotations

import math

import gpytorch
import torch

from ..scenes.base import Scene
from .cbf import FilterSettings
from .predictive import Prediction, PredictiveFilter, PredictiveSettings
from .residual_data import residual_samples

__all__ = ["ResidualGP", "Corrected", "ChanceTightening", "fit_residual_gp", "gp_mpc_layer"]


class _BatchGP(gpytorch.models.ExactGP):
    """k independent exact GPs (batch ``[k]``) on shared inputs: constant mean, scaled ARD RBF."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor, likelihood, lengthscale: float):
        super().__init__(x, y, likelihood)
        k, p = y.shape[0], x.shape[-1]
        self.mean_module = gpytorch.means.ConstantMean(batch_shape=torch.Size([k]))
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=p, batch_shape=torch.Size([k])), batch_shape=torch.Size([k]))
        self.covar_module.base_kernel.lengthscale = lengthscale

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


class ResidualGP:
    """Exact GPs on a residual ``r(x) [k]`` of inputs ``x [p]``, fitted with GPyTorch.

    Args:
        x ``[S, p]``, y ``[S, k]``: the samples (inputs and residuals are standardised inside).
        iterations, lr: Adam steps and rate on the exact marginal likelihood (every channel's
            hyperparameters: constant mean, output scale, length scales, noise).
        lengthscale: the initial length scale (standardised input units).

    After fitting, :meth:`mean_var` gives the posterior in plain torch (the exact formulas with
    the fitted hyperparameters, a Cholesky factor of ``K + σ²I`` kept), differentiable and cheap
    inside the MPC's batched Jacobians; it equals GPyTorch's own prediction (tests).
    """

    def __init__(self, x: torch.Tensor, y: torch.Tensor, iterations: int = 60, lr: float = 0.1,
                 lengthscale: float = 1.0, seed: int = 0):
        if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] < 2:
            raise ValueError(f"x/y: shapes {tuple(x.shape)}, {tuple(y.shape)}; accepted: [S, p], [S, k] with S >= 2")
        if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
            raise ValueError("x/y: accepted: finite samples")
        if not isinstance(iterations, int) or iterations < 0:
            raise ValueError(f"iterations: got {iterations!r}; accepted: an int >= 0")
        x, y = x.detach().double(), y.detach().double()
        self.x_mean, self.x_std = x.mean(0), x.std(0).clamp_min(1e-9)
        self.y_mean, self.y_std = y.mean(0), y.std(0).clamp_min(1e-9)
        xs = (x - self.x_mean) / self.x_std
        ys = ((y - self.y_mean) / self.y_std).T.contiguous()                       # [k, S]
        k = ys.shape[0]
        torch.manual_seed(seed)
        self.likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([k])).double()
        self.gp = _BatchGP(xs.expand(k, *xs.shape), ys, self.likelihood, lengthscale).double()
        self.gp.train()
        self.likelihood.train()
        opt = torch.optim.Adam(self.gp.parameters(), lr=lr)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(self.likelihood, self.gp)
        for _ in range(iterations):
            opt.zero_grad()
            loss = -mll(self.gp(*self.gp.train_inputs), ys).sum()
            loss.backward()
            opt.step()
        self.gp.eval()
        self.likelihood.eval()
        with torch.no_grad():
            kern = self.gp.covar_module
            self.lengthscale = kern.base_kernel.lengthscale.detach().clone()       # [k, 1, p]
            self.outputscale = kern.outputscale.detach().clone()                   # [k]
            self.noise = self.likelihood.noise.detach().clone().reshape(k)         # [k]
            self.const = self.gp.mean_module.constant.detach().clone().reshape(k)  # [k]
            self.xs = xs
            K = self._kernel(xs) + self.noise[:, None, None] * torch.eye(len(xs), dtype=xs.dtype)
            self.chol = torch.linalg.cholesky(K)                                   # [k, S, S]
            self.alpha = torch.cholesky_solve((ys - self.const[:, None])[..., None], self.chol)[..., 0]

    def _kernel(self, a: torch.Tensor) -> torch.Tensor:
        """``[k, M, S]``: the scaled RBF between standardised inputs ``a [M, p]`` and the samples."""
        sa = a[None] / self.lengthscale                                             # [k, M, p]
        sb = self.xs[None] / self.lengthscale                                       # [k, S, p]
        d2 = (sa.pow(2).sum(-1)[..., None] + sb.pow(2).sum(-1)[:, None, :] - 2.0 * sa @ sb.transpose(1, 2))
        d2 = d2.clamp_min(0.0)
        return self.outputscale[:, None, None] * torch.exp(-0.5 * d2)

    def _standardised(self, x: torch.Tensor) -> torch.Tensor:
        """Inputs ``x [M, p]`` (checked) standardised as the samples were, float64."""
        if x.ndim != 2 or x.shape[1] != self.xs.shape[1]:
            raise ValueError(f"x: shape {tuple(x.shape)}; accepted: [M, {self.xs.shape[1]}] (the GP's inputs)")
        return (x.double() - self.x_mean) / self.x_std

    def _cross(self, x: torch.Tensor) -> torch.Tensor:
        """``[k, M, S]``: the kernel between inputs ``x [M, p]`` (checked) and the samples."""
        return self._kernel(self._standardised(x))

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior mean of the residual at ``x [M, p]``: ``[M, k]`` in the residual's units,
        differentiable in ``x`` by the closed-form gradient (:class:`_PosteriorMean`)."""
        return self._mean(_PosteriorMean.apply(self._standardised(x), self)).to(x.dtype)

    def _weighted(self, ks: torch.Tensor) -> torch.Tensor:
        """``Σ_s α_s k(·, x_s) [k, M]`` of a kernel ``ks [k, M, S]``."""
        return (ks @ self.alpha[..., None])[..., 0]

    def _mean(self, weighted: torch.Tensor) -> torch.Tensor:
        """``[M, k]`` residual units from the kernel-weighted sum ``Σ_s α_s k(·, x_s) [k, M]``."""
        return (self.const[:, None] + weighted).T * self.y_std + self.y_mean

    def mean_var(self, x: torch.Tensor, latent: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and variance of the residual at ``x [M, p]``: ``([M, k], [M, k])`` in the
        residual's units (and squared), in ``x``'s dtype. The variance is the predictive one (latent
        plus noise) unless ``latent``."""
        ks = self._cross(x)                                                         # [k, M, S]
        v = torch.linalg.solve_triangular(self.chol, ks.transpose(1, 2), upper=False)  # [k, S, M]
        var = (self.outputscale[:, None] - v.pow(2).sum(1)).clamp_min(0.0)
        if not latent:
            var = var + self.noise[:, None]
        return self._mean(self._weighted(ks)).to(x.dtype), (var.T * self.y_std ** 2).to(x.dtype)


class _PosteriorMean(torch.autograd.Function):
    """``Σ_s α_js k_j(a, x_s) [k, M]`` at standardised inputs ``a [M, p]`` (the posterior mean less
    its constant, standardised units), with the RBF's closed-form gradient
    ``∂k_j(a, x_s)/∂a = k_j(a, x_s)·(x_s − a)/ℓ_j²``: the same derivative autograd takes through
    :meth:`ResidualGP._kernel`. Where ``a`` needs a gradient the forward keeps the Jacobian
    ``[k, M, p]``, so the backward of each output direction (the predictive filter's batched
    Jacobians) is a product with it, not a pass over ``[k, M, S]``."""

    @staticmethod
    def forward(ctx, a: torch.Tensor, gp: ResidualGP) -> torch.Tensor:
        ks = gp._kernel(a)                                                          # [k, M, S]
        if ctx.needs_input_grad[0]:
            w = ks * gp.alpha[:, None, :]
            ctx.save_for_backward((w @ gp.xs - w.sum(-1, keepdim=True) * a) * gp.lengthscale.pow(-2))
        return gp._weighted(ks)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        jac, = ctx.saved_tensors                                                    # [k, M, p]
        return (grad[..., None] * jac).sum(-3), None


class Corrected:
    """``f̂(z, u) + [0, μ_GP(z, u)]`` (the GP on channels ``first:``); batch-independent."""

    def __init__(self, model, gp: ResidualGP, first: int):
        self.model, self.gp, self.first = model, gp, first

    def __call__(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        out = self.model(z, u)
        mean = self.gp.mean(torch.cat([z, u], 1))
        return torch.cat([out[:, :self.first], out[:, self.first:] + mean], 1)


class ChanceTightening:
    """``τ = z_{1−p}·√(g Σ_k gᵀ)`` with the linearised covariance propagation of the module
    docstring; ``gp`` on channels ``first:`` of a ``d``-dim learned state, ``p`` the allowed
    violation probability per row and interval end, in (0, 0.5)."""

    def __init__(self, gp: ResidualGP, first: int, p: float = 0.05):
        if not (0.0 < p < 0.5):
            raise ValueError(f"p: got {p}; accepted: a violation probability in (0, 0.5)")
        self.gp, self.first, self.p = gp, first, p
        self.quantile = math.sqrt(2.0) * torch.erfinv(torch.tensor(1.0 - 2.0 * p, dtype=torch.float64)).item()

    def covariances(self, pred: Prediction) -> torch.Tensor:
        """``Σ_k [H+1, N, d, d]`` along the prediction (state units²)."""
        H, n, d = pred.jz.shape[0], pred.jz.shape[1], pred.jz.shape[2]
        with torch.no_grad():
            _, var = self.gp.mean_var(torch.cat([pred.z[:-1], pred.u], -1).reshape(H * n, -1))
        full = torch.zeros(H, n, d, dtype=pred.z.dtype, device=pred.z.device)
        full[..., self.first:] = var.reshape(H, n, -1)
        sig = [torch.zeros(n, d, d, dtype=pred.z.dtype, device=pred.z.device)]
        for k in range(H):
            jw = pred.jw[k]
            noise = (jw * full[k][:, None, :]) @ jw.transpose(1, 2)                  # J_w diag(σ²) J_wᵀ
            sig.append(pred.jz[k] @ sig[-1] @ pred.jz[k].transpose(1, 2) + noise)
        return torch.stack(sig)

    def __call__(self, pred: Prediction, grads: torch.Tensor, steps: list[int]) -> torch.Tensor:
        """``grads [K, N, c, d]`` at interval ends ``steps`` -> ``τ [K, N, c]``."""
        sig = self.covariances(pred)[steps]                                         # [K, N, d, d]
        var = ((grads @ sig) * grads).sum(-1).clamp_min(0.0)
        return self.quantile * var.sqrt()


def fit_residual_gp(scene: Scene, model, data: dict, samples: int = 400, seed: int = 0) -> tuple[ResidualGP, int]:
    """A :class:`ResidualGP` on at most ``samples`` residuals of ``data`` (the run's training
    trajectories, drawn evenly over its worlds under ``seed``), inputs ``[z, u]``, and the first
    driven channel (``config_dim`` at relative degree 2, else 0)."""
    if not isinstance(samples, int) or samples < 2:
        raise ValueError(f"samples: got {samples!r}; accepted: an int >= 2")
    spec = scene.spec
    first = 0 if spec.relative_degree == 1 else spec.config_dim
    worlds = data["u"].shape[1]
    res = residual_samples(data, model, first, max_per_world=max(1, samples // worlds), seed=seed)
    return ResidualGP(torch.cat([res.z, res.u], 1), res.residual, seed=seed), first


def gp_mpc_layer(scene: Scene, model, data: dict, settings: FilterSettings = FilterSettings(),
                 predictive: PredictiveSettings = PredictiveSettings(), p: float = 0.05, samples: int = 400,
                 seed: int = 0) -> PredictiveFilter:
    """The ``gp-mpc`` layer: the GP of :func:`fit_residual_gp`, chance level ``p`` per row, on the
    predictive filter."""
    gp, first = fit_residual_gp(scene, model, data, samples, seed)
    return PredictiveFilter(scene, model, settings, predictive, tightening=ChanceTightening(gp, first, p),
                            prediction=Corrected(model, gp, first))
