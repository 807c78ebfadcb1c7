"""The closed loop with per-world restarts: what a vector environment's autoreset needs.

:class:`RestartLoop` is :class:`bundlewarp.loop.ClosedLoop` whose :meth:`step` can start chosen
worlds on a new trial in the same batched step: the plant steps every world (one
``scene.step``), then the restarting worlds' states are replaced by their new start states
before the sensors read, their estimates start from that reading and their fused environment
estimates from this step's reading alone (what ``ClosedLoop.reset`` does for every world).
"""

from __future__ import annotations

import math

import torch

from ..loop import ClosedLoop, Observation
from ..scenes.base import Episode

__all__ = ["RestartLoop", "splice_episode"]


def splice_episode(old: Episode, new: Episode, mask: torch.Tensor) -> Episode:
    """``new`` where ``mask [N]`` (bool) holds, ``old`` elsewhere, field by field and per parameter."""

    def pick(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.where(mask.reshape(-1, *([1] * (a.ndim - 1))), b, a)

    return Episode(x0=pick(old.x0, new.x0), goal=pick(old.goal, new.goal),
                   obstacles=pick(old.obstacles, new.obstacles),
                   params={k: pick(v, new.params[k]) for k, v in old.params.items()}, seed=new.seed)


class RestartLoop(ClosedLoop):
    """:class:`~bundlewarp.loop.ClosedLoop` plus restarts of single worlds inside :meth:`step`."""

    def step(self, u: torch.Tensor, restart: torch.Tensor | None = None,
             episode: Episode | None = None) -> Observation:
        """Apply ``u [N, m]`` for one control step; worlds where ``restart [N]`` (bool) holds then
        start ``episode`` (already spliced, see :func:`splice_episode`, and installed in the scene)
        from ``episode.x0`` instead. Without ``restart`` this is ``ClosedLoop.step``."""
        if restart is None or not bool(restart.any()):
            return super().step(u)
        with torch.no_grad():
            x = self.scene.step(self.x, u)
            self.episode = episode
            self.x = torch.where(restart[:, None], episode.x0, x)
            # a restarting world's fused environment estimate starts from this reading alone
            self._env_radius = torch.where(restart[:, None], torch.full_like(self._env_radius, math.inf),
                                           self._env_radius)
            self._measure(u)
            z_hat = self.estimator.update(self.z_hat, u, self._z_meas, self._est_radius)
            self.z_hat = torch.where(restart[:, None], self._z_meas, z_hat)
        self.t += 1
        return self.observation()
