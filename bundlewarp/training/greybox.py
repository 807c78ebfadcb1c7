"""Grey-box identification: a scene's physics with learnable physical parameters, fitted to measured
trajectories; a Neural ODE then learns only the residual.

:class:`PhysicalPrior` evaluates ``ż = fn(z, u, θ)`` with every parameter positive, ``θ = θ₀ ·
exp(s)`` (``θ₀`` the published nominal value, ``s`` learned), one value for all worlds or one per
data world (``worlds=N``: rows are taken to be ordered ``(time, world)``, as the datasets of
:mod:`bundlewarp.training.data` and :mod:`bundlewarp.training.rollout` are). :func:`identify` fits
``s`` by full-batch L-BFGS on the bundle-weighted derivative loss (or the rollout loss). The priors
know the published constants only; what they fit is what the learner cannot read.

Priors (:data:`GREYBOX_PRIORS`, by scene name):

* ``quadrotor``: the closed loop of the onboard controller with perfect attitude tracking,
  ``ż = [v, (g_lat a_xy, g_T (a_z + g₀)) − g₀ e₃ − c v]`` with the thrust gain ``g_T = (k_f/k_f0)
  (m₀/m)`` (the firmware computes the rotor speeds for ``m₀ (a_cmd + g₀ e₃)`` with its nominal
  k_f0, m₀, g₀; only the ratio k_f/m acts on the translation, so k_f and m are not separately
  identifiable from a trajectory), drag per mass ``c = c_d/m`` (1/s) and an effective lateral
  gain ``g_lat`` (the thrust gain seen through the ~30 ms attitude lag: no single true value).
  Gravity stays at the nominal g₀ = 9.81 m/s² (the worlds' 9.71–9.91 is 1 %): with it free, g and
  g_T trade off along the hover offset ``g_T g₀ − g`` (the data's ±1.5 m/s² of a_z do not
  separate them; measured: g fitted 8.9 m/s²). The attitude lag and the gusts are the residual.
* ``worm``: the crawl model on the learned state (:func:`worm_prior`): crawl speed at full drive
  (what the muscle gain shows at this level), yaw rate at full steer and two relaxation times. μ
  and λ (±10 %) do not reach the cycle-mean pose and rate separately (fitting them needs the MPM in
  the loop, not done); no prior parameter has a per-world true value (:func:`true_parameters` gives
  none).
* ``reactor``: the balances of :mod:`bundlewarp.scenes.reactor` with learnable rate constant
  ``k0``, jacket ``UA``, reaction heat ``−ΔH``, feed temperature and feed concentration (E_a/R,
  V, ρc_p fixed at their published values).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from ..losses import bundle_weighted_loss
from .data import DynamicsDataset
from .rollout import RolloutWindows, rollout_loss

__all__ = ["PhysicalPrior", "identify", "quadrotor_prior", "reactor_prior", "worm_prior", "GREYBOX_PRIORS",
           "greybox_prior", "true_parameters"]

Fn = Callable[[torch.Tensor, torch.Tensor, dict], torch.Tensor]


class PhysicalPrior(nn.Module):
    """``prior(z [B, d], u [B, m]) -> ż [B, d]`` from ``fn(z, u, params)`` with positive learnable
    parameters ``params[name] [B, 1]`` (each row's world's value).

    nominal: ``{name: θ₀ > 0}`` in SI units (the starting point and the scale of each parameter).
    worlds: 1 (one value for every row) or N (row ``r`` belongs to world ``r mod N``).
    """

    def __init__(self, fn: Fn, nominal: dict[str, float], worlds: int = 1):
        super().__init__()
        if not nominal or any(not (v > 0) for v in nominal.values()):
            raise ValueError(f"nominal: got {nominal}; accepted: a non-empty dict of values > 0")
        if int(worlds) < 1:
            raise ValueError(f"worlds: got {worlds}; accepted: an int >= 1")
        self.fn, self.names, self.worlds = fn, tuple(nominal), int(worlds)
        self.register_buffer("nominal", torch.tensor([float(nominal[k]) for k in self.names]))
        self.log_scale = nn.Parameter(torch.zeros(self.worlds, len(self.names)))

    @torch.no_grad()
    def values(self) -> dict[str, torch.Tensor]:
        """``{name: [worlds]}`` the current parameter values (SI units), detached."""
        v = self.nominal * torch.exp(self.log_scale)
        return {k: v[:, i] for i, k in enumerate(self.names)}

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        B = z.shape[0]
        if B % self.worlds:
            raise ValueError(f"z: {B} rows do not split into {self.worlds} worlds (rows ordered (time, world))")
        v = (self.nominal * torch.exp(self.log_scale)).to(z.dtype)
        rows = v.repeat(B // self.worlds, 1) if self.worlds > 1 else v.expand(B, -1)
        return self.fn(z, u, {k: rows[:, i:i + 1] for i, k in enumerate(self.names)})


def identify(prior: PhysicalPrior, data: DynamicsDataset | RolloutWindows, dt: float | None = None,
             max_iter: int = 200) -> float:
    """Fit ``prior``'s parameters by full-batch L-BFGS (strong-Wolfe line search) to ``data``: a
    :class:`DynamicsDataset` (the bundle-weighted derivative loss) or :class:`RolloutWindows`
    (the rollout loss, which needs ``dt``). Returns the final loss. Deterministic."""
    if isinstance(data, RolloutWindows):
        if dt is None:
            raise ValueError("dt: needed to fit on rollout windows")
        loss_fn = lambda: rollout_loss(prior, data, dt)  # noqa: E731
    elif isinstance(data, DynamicsDataset):
        loss_fn = lambda: bundle_weighted_loss(prior(data.z, data.u), data.zdot, data.sigma)  # noqa: E731
    else:
        raise ValueError(f"data: got {type(data).__name__}; accepted: DynamicsDataset or RolloutWindows")
    opt = torch.optim.LBFGS([prior.log_scale], lr=1.0, max_iter=int(max_iter), line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-14)

    def closure():
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return float(loss_fn())


# -- scene priors ----------------------------------------------------------------------------------

def _quadrotor_fn(g0: float):
    def fn(z, u, p):
        v = z[:, 3:6]
        acc = torch.cat([p["lateral_gain"] * u[:, 0:2], p["thrust_gain"] * (u[:, 2:3] + g0) - g0], 1)
        return torch.cat([v, acc - p["drag_per_mass"] * v], 1)
    return fn


def quadrotor_prior(worlds: int = 1) -> PhysicalPrior:
    """The quadrotor's translational closed loop (module docstring); ``z = [p, v]``, ``u = a_cmd``."""
    from ..scenes.quadrotor import GRAVITY
    return PhysicalPrior(_quadrotor_fn(GRAVITY), {"thrust_gain": 1.0, "lateral_gain": 1.0, "drag_per_mass": 0.2},
                         worlds)


def _reactor_fn(n: dict, kelvin: float):
    def fn(z, u, p):
        T, ca, cb = z[:, 0:1], z[:, 1:2], z[:, 2:3]
        f_v = u[:, 1:2] / n["V"]
        r = p["k0"] * torch.exp(-n["EoR"] / (T + kelvin)) * ca
        dT = f_v * (p["T_feed"] - T) - p["UA"] / (n["rho_cp"] * n["V"]) * (T - u[:, 0:1]) + p["heat"] / n["rho_cp"] * r
        return torch.cat([dT, f_v * (p["C_A0"] - ca) - r, -f_v * cb + r], 1)
    return fn


def reactor_prior(worlds: int = 1) -> PhysicalPrior:
    """The reactor's balances (module docstring); ``z = [T °C, C_A, C_B mol/L]``, ``u = [T_c °C, F L/s]``."""
    from ..kernels.process import KELVIN
    from ..scenes.reactor import NOMINAL
    return PhysicalPrior(_reactor_fn(NOMINAL, KELVIN), {"k0": NOMINAL["k0"], "UA": NOMINAL["UA"], "heat": -NOMINAL["dH"],
                                                        "T_feed": NOMINAL["T_feed"], "C_A0": NOMINAL["C_A0"]}, worlds)


def worm_prior(worlds: int = 1) -> PhysicalPrior:
    """The worm's crawl model (:class:`~bundlewarp.scenes.worm.GaitPrior`) with its constants
    learnable: ``speed`` (m/s at full drive: the muscle gain's effect on the crawl), ``yaw`` (rad/s
    at full steer), ``tau_v``, ``tau_w`` (s, the velocity's and the yaw rate's relaxation); ``z = [p,
    ψ, v, ψ̇]``, ``u = [drive, steer]``. Starts at the nominal body's measured values."""
    from ..scenes.worm import PRIOR_SPEED, PRIOR_TAU, PRIOR_YAW, crawl_rates
    return PhysicalPrior(lambda z, u, p: crawl_rates(z, u, p["speed"], p["yaw"], p["tau_v"], p["tau_w"]),
                         {"speed": PRIOR_SPEED, "yaw": PRIOR_YAW, "tau_v": PRIOR_TAU, "tau_w": PRIOR_TAU}, worlds)


#: Grey-box priors by scene name: ``factory(worlds) -> PhysicalPrior``.
GREYBOX_PRIORS: dict[str, Callable[[int], PhysicalPrior]] = {"quadrotor": quadrotor_prior, "reactor": reactor_prior,
                                                            "worm": worm_prior}


def greybox_prior(scene: str, worlds: int = 1) -> PhysicalPrior:
    """The grey-box prior of ``scene`` (:data:`GREYBOX_PRIORS`)."""
    if scene not in GREYBOX_PRIORS:
        raise ValueError(f"scene: no grey-box prior for {scene!r}; accepted: {sorted(GREYBOX_PRIORS)}")
    return GREYBOX_PRIORS[scene](worlds)


def true_parameters(scene: str, params: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The true values ``[N]`` of the prior's parameters that have one, from an episode's
    ``params`` (for reports and tests only: the learner never reads them)."""
    if scene == "quadrotor":
        from ..scenes.quadrotor import K_F, MASS
        m = params["mass"]
        return {"thrust_gain": params["k_f"] / K_F * MASS / m, "drag_per_mass": params["drag"] / m}
    if scene == "reactor":
        return {"k0": params["k0"], "UA": params["UA"], "heat": -params["dH"], "T_feed": params["T_feed"],
                "C_A0": params["C_A0"]}
    if scene == "worm":  # crawl-level constants: no per-world truth (module docstring)
        return {}
    raise ValueError(f"scene: no grey-box prior for {scene!r}; accepted: {sorted(GREYBOX_PRIORS)}")
