"""Gait optimisation for the soft worm by gradient through the differentiable MPM rollout.

Gait parameters ``θ = [hind_lag, lower_lag, amp_fore, amp_hind]``: the wave phases of the four
paper groups are ``φ = (0, hind_lag, lower_lag, lower_lag + hind_lag)`` (uf, uh, lf, lh; rad) and
their peak activations ``A = (amp_fore, amp_hind, amp_fore, amp_hind)`` (the left and right halves
of ``lateral8`` share them). The scene's nominal gait is ``θ₀ = [−π/2, π, 0.7, 0.7]``.

Objective: mean forward distance [m] of the centre of mass along the start heading after
``cycles`` control steps (gait cycles) at full drive and zero steer, from rest, over the scene's
worlds (each with its own material sample). Gradients come from :func:`bundlewarp.scenes.worm.simulate`
(Warp tapes, checkpointed segments). Contact makes the objective non-smooth, so the ascent uses
the normalised gradient with a fixed step and keeps the best iterate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..scenes.worm import WormScene

__all__ = ["GaitResult", "apply_gait", "gait_distance", "nominal_gait", "optimise_gait"]

AMP_RANGE = (0.2, 1.0)


def nominal_gait() -> torch.Tensor:
    """``θ₀ = [−π/2, π, 0.7, 0.7]`` (the scene's default gait)."""
    return torch.tensor([-0.5 * math.pi, math.pi, 0.7, 0.7])


def apply_gait(scene: WormScene, theta: torch.Tensor) -> None:
    """Install ``theta [4]`` (module docstring) as ``scene.gait_phase`` / ``scene.gait_amplitude``;
    differentiable in ``theta``."""
    if theta.shape != (4,) or not torch.isfinite(theta).all():
        raise ValueError(f"theta: need a finite tensor of shape (4,); got {tuple(theta.shape)}")
    if ((theta[2:] < AMP_RANGE[0]) | (theta[2:] > AMP_RANGE[1])).any():
        raise ValueError(f"theta[2:]: amplitudes must lie in {list(AMP_RANGE)}; got {theta[2:].tolist()}")
    hind, lower, af, ah = theta[0], theta[1], theta[2], theta[3]
    zero = torch.zeros_like(hind)
    scene.gait_phase = torch.stack([zero, hind, lower, lower + hind]).to(scene.device)
    scene.gait_amplitude = torch.stack([af, ah, af, ah]).to(scene.device)


def gait_distance(scene: WormScene, theta: torch.Tensor, cycles: int) -> torch.Tensor:
    """Mean forward distance [m] (scalar tensor, differentiable in ``theta``) after ``cycles``
    control steps from rest at heading 0, drive 1, steer 0."""
    if not isinstance(cycles, int) or cycles < 1:
        raise ValueError(f"cycles: got {cycles!r}; accepted: an int >= 1")
    n = scene.num_worlds
    apply_gait(scene, theta)
    x = scene.rest_state(torch.zeros(n, 2, device=scene.device), torch.zeros(n, device=scene.device))
    x0 = scene.learn_state(x)[:, 0]
    u = torch.tensor([[1.0, 0.0]], device=scene.device).expand(n, 2).contiguous()
    for _ in range(cycles):
        x = scene.step(x, u)
    return (scene.learn_state(x)[:, 0] - x0).mean()


@dataclass
class GaitResult:
    """``theta``: best parameters [4]; ``distance``: its objective [m]; ``initial_distance`` [m];
    ``history``: ``(theta, distance, grad)`` per iteration."""

    theta: torch.Tensor
    distance: float
    initial_distance: float
    history: list


def optimise_gait(scene: WormScene, cycles: int = 2, iters: int = 6, step: float = 0.1,
                  theta0: torch.Tensor | None = None, verbose: bool = True) -> GaitResult:
    """Normalised gradient ascent on :func:`gait_distance`.

    Args:
        scene: a :class:`WormScene` (its worlds' material samples are averaged over).
        cycles: horizon in gait cycles (0.16 s each). iters: gradient evaluations.
        step: length of each ascent step in θ-space (phases in rad, amplitudes clipped to [0.2, 1]).
        theta0: start (default :func:`nominal_gait`). verbose: print one line per iteration.
    Returns a :class:`GaitResult`; leaves the best gait installed on ``scene``. Deterministic.
    """
    if not isinstance(iters, int) or iters < 1:
        raise ValueError(f"iters: got {iters!r}; accepted: an int >= 1")
    if not (step > 0):
        raise ValueError(f"step: got {step!r}; accepted: > 0")
    theta = (nominal_gait() if theta0 is None else theta0.detach().clone()).float()
    history = []
    best_theta, best = theta.clone(), -math.inf
    initial = None
    for it in range(iters):
        th = theta.clone().requires_grad_(True)
        d = gait_distance(scene, th, cycles)
        (g,) = torch.autograd.grad(d, th)
        dist = float(d.detach())
        initial = dist if initial is None else initial
        history.append((theta.clone(), dist, g.clone()))
        if dist > best:
            best_theta, best = theta.clone(), dist
        if verbose:
            print(f"[gait] iter {it + 1}/{iters} distance {dist:.4f} m theta "
                  f"{[round(v, 3) for v in theta.tolist()]} |grad| {float(g.norm()):.3g}", flush=True)
        if not torch.isfinite(g).all() or float(g.norm()) == 0.0:
            break
        theta = theta + step * g / g.norm()
        theta[2:] = theta[2:].clamp(*AMP_RANGE)
    if len(history) == iters:  # evaluate the last step too
        with torch.no_grad():
            dist = float(gait_distance(scene, theta, cycles))
        history.append((theta.clone(), dist, None))
        if dist > best:
            best_theta, best = theta.clone(), dist
        if verbose:
            print(f"[gait] final distance {dist:.4f} m theta {[round(v, 3) for v in theta.tolist()]}", flush=True)
    with torch.no_grad():
        apply_gait(scene, best_theta)
    return GaitResult(theta=best_theta, distance=best, initial_distance=initial, history=history)
