"""``safe-rl`` (Cheng, Orosz, Murray & Burdick 2019, RL-CBF): a SAC policy trained and run with a
CBF compensator whose model uncertainty is learned by a Gaussian process.

The compensator is the CBF quadratic program on the learned model corrected by the GP's mean,
its condition made to hold for every residual within ``k_δ·σ_GP`` of that mean (Cheng et al.'s
high-confidence bound on the unknown dynamics, ``|d(x) − μ_d(x)| ≤ k_δ σ_d(x)`` with probability
``confidence``):

    minimise ‖(u − u_RL)/s‖²  subject to  C(z, u; f̂ + μ_GP) − Σ_j |∂C/∂ż_j|·k_δ σ_GP,j(z, u_RL) ≥ 0,

``C`` the HOCBF condition of :func:`bundlewarp.mcbf.barrier_rows` (its ``model_error`` term with a
per-world bound), ``u_RL`` the policy's action, the GP of :func:`~bundlewarp.safety.gpmpc.fit_residual_gp`
fitted on the run's training trajectories. As in RL-CBF the readings are taken as exact.

The reinforcement-learning half is the project's SAC trainer with this layer in the loop
(``bundlewarp train-policy SCENE --method safe-rl``): it stores the policy's own action and charges
the compensator's interventions in the reward (:mod:`bundlewarp.training.policy`), which plays the
part of RL-CBF's learned prior compensator ``ū_φ`` (the policy learns to propose what the
compensator accepts); the fitted ``ū_φ`` network itself is not reproduced. The ``safe-rl`` method
then runs that trained policy (``bundlewarp run SCENE --method safe-rl --policy POLICY.pt``) through
the same compensator.
"""

from __future__ import annotations

import math

import torch

from ..loop import Observation
from ..scenes.base import Scene
from .cbf import CBFLayer, FilterSettings
from .gpmpc import Corrected, ResidualGP, fit_residual_gp

__all__ = ["GPCBFLayer", "safe_rl_layer"]


class GPCBFLayer(CBFLayer):
    """The RL-CBF compensator (module docstring). ``gp`` on the driven channels ``first:`` of the
    learned state; ``confidence`` in (0, 1): the two-sided level of ``k_δ`` (0.95: 1.96). The
    environment is the fused estimate taken as exact, as in the other model-based baselines."""

    blind_reads_fused = True

    def __init__(self, scene: Scene, model, gp: ResidualGP, first: int, settings: FilterSettings = FilterSettings(),
                 confidence: float = 0.95):
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence: got {confidence}; accepted: in (0, 1)")
        super().__init__(scene, Corrected(model, gp, first), settings, measurement_aware=False)
        self.gp, self.first = gp, first
        self.k_delta = math.sqrt(2.0) * torch.erfinv(torch.tensor(confidence, dtype=torch.float64)).item()

    def bound(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[N, d]``: ``k_δ σ_GP(z, u)`` on the driven channels, 0 elsewhere (state units per second)."""
        with torch.no_grad():
            _, var = self.gp.mean_var(torch.cat([z, u], 1))
        out = torch.zeros_like(z)
        out[:, self.first:] = self.k_delta * var.sqrt()
        return out

    def uncertainty(self, obs: Observation, u_nom: torch.Tensor, aware: bool
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The readings exact (zero radii, with which :func:`~bundlewarp.mcbf.barrier_rows` keeps the
        model-error term) and the GP's bound :meth:`bound` at the policy's action."""
        z = obs.z_meas
        return torch.zeros_like(z), torch.zeros_like(obs.env_radius), self.bound(z, u_nom)


def safe_rl_layer(scene: Scene, model, data: dict, settings: FilterSettings = FilterSettings(),
                  confidence: float = 0.95, samples: int = 400, seed: int = 0) -> GPCBFLayer:
    """The ``safe-rl`` compensator with the GP of :func:`~bundlewarp.safety.gpmpc.fit_residual_gp`."""
    gp, first = fit_residual_gp(scene, model, data, samples, seed)
    return GPCBFLayer(scene, model, gp, first, settings, confidence)
