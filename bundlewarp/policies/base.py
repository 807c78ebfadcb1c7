"""The policy contract: ``act(obs) -> u_nom``, from an :class:`~bundlewarp.loop.Observation` only.

A policy never reads ``Episode.obstacles`` (the truth): obstacle knowledge comes from the fused
environment estimate in the observation. :class:`StraightPolicy` wraps a scene's own
``nominal_controller`` (straight at the goal through any obstacle: the classic deadlock case).
"""

from __future__ import annotations

import torch

from ..loop import Observation
from ..scenes.base import Episode, Scene

__all__ = ["Policy", "StraightPolicy", "policy_observation"]


class Policy:
    """Base class: ``reset(episode_goal)`` at the start of an episode, ``act(obs) -> u_nom [N, m]``."""

    def reset(self, goal: torch.Tensor) -> None:
        """Called with ``Episode.goal [N, g]`` before the first ``act``; default: nothing to reset."""

    def act(self, obs: Observation) -> torch.Tensor:
        raise NotImplementedError


class StraightPolicy(Policy):
    """The scene's ``nominal_controller(ẑ, episode)``: straight at the goal, blind to obstacles.

    It is given the episode for the goal and the schedule-like data the process scenes' nominal
    controllers read; the robot scenes' straight controllers read only ``episode.goal``."""

    def __init__(self, scene: Scene, episode: Episode):
        self.scene, self.episode = scene, episode

    def act(self, obs: Observation) -> torch.Tensor:
        return self.scene.nominal_controller(obs.z_hat, self.episode)


def policy_observation(obs: Observation) -> torch.Tensor:
    """Flat policy input ``[N, d + g + e + B]``: the state estimate, the goal, the fused
    environment estimate and its certified radii (measurement-derived only)."""
    return torch.cat([obs.z_hat, obs.goal, obs.env, obs.env_radius], dim=1)
