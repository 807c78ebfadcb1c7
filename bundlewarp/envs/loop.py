"""Per-world restarts for a vector environment's autoreset: :func:`splice_episode` builds the
episode that :meth:`bundlewarp.loop.ClosedLoop.step` (``restart=``) starts the chosen worlds on,
the other worlds keeping their running trial."""

from __future__ import annotations

import torch

from ..scenes.base import Episode

__all__ = ["splice_episode"]


def splice_episode(old: Episode, new: Episode, mask: torch.Tensor) -> Episode:
    """``new`` where ``mask [N]`` (bool) holds, ``old`` elsewhere, field by field and per parameter."""

    def pick(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.where(mask.reshape(-1, *([1] * (a.ndim - 1))), b, a)

    return Episode(x0=pick(old.x0, new.x0), goal=pick(old.goal, new.goal),
                   obstacles=pick(old.obstacles, new.obstacles),
                   params={k: pick(v, new.params[k]) for k, v in old.params.items()}, seed=new.seed)
