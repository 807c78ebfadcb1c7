"""Replay buffer for batched worlds: a torch ring buffer that takes N transitions per call.

Every world of a scene steps in the same launch, so one call of :meth:`ReplayBuffer.add` stores
the N transitions of one step at once (no Python loop over worlds). Storage is preallocated on the
first ``add`` (when the observation and action sizes are known) on the buffer's device; when it is
full the oldest transitions are overwritten first (a ring), so the buffer always holds the newest
``capacity`` transitions.

``done`` means *terminated* (the value of the next state is zero: goal reached, crash). A time-limit
truncation is not a termination: store ``done = 0`` with the true next observation, so the critic
still bootstraps through it.

Shapes: ``obs [N, o]``, ``action [N, m]``, ``reward [N]``, ``next_obs [N, o]``, ``done [N]``, all
``float32``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["Batch", "ReplayBuffer"]


class Batch(NamedTuple):
    """A sample of transitions: ``obs [B, o]``, ``action [B, m]``, ``reward [B]``,
    ``next_obs [B, o]``, ``done [B]`` (1.0 where the episode terminated)."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    done: torch.Tensor


_FIELDS = Batch._fields


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions on ``device``.

    ``len(buffer)`` is the number stored (at most ``capacity``); ``buffer.added`` counts every
    transition ever added.
    """

    def __init__(self, capacity: int = 1_000_000, device: str | torch.device = "cpu"):
        capacity = int(capacity)
        if capacity < 1:
            raise ValueError(f"capacity: expected a positive number of transitions, got {capacity}")
        self.capacity = capacity
        self.device = torch.device(device)
        self._data: dict[str, torch.Tensor] | None = None  # allocated on the first add
        self._next = 0  # row the next transition goes to
        self._size = 0
        self.added = 0

    def __len__(self) -> int:
        return self._size

    def _allocate(self, obs_dim: int, action_dim: int) -> None:
        c, kw = self.capacity, {"dtype": torch.float32, "device": self.device}
        self._data = {
            "obs": torch.empty(c, obs_dim, **kw),
            "action": torch.empty(c, action_dim, **kw),
            "reward": torch.empty(c, **kw),
            "next_obs": torch.empty(c, obs_dim, **kw),
            "done": torch.empty(c, **kw),
        }

    def add(self, obs, action, reward, next_obs, done) -> None:
        """Store N transitions (one per world); the oldest are overwritten once full."""
        new = dict(zip(_FIELDS, (obs, action, reward, next_obs, done)))
        new = {k: torch.as_tensor(v).to(device=self.device, dtype=torch.float32) for k, v in new.items()}
        n = new["obs"].shape[0]
        if new["obs"].dim() != 2 or new["action"].dim() != 2 or new["next_obs"].shape != new["obs"].shape:
            raise ValueError(
                "add: expected obs and next_obs [N, o] and action [N, m], got "
                f"{tuple(new['obs'].shape)}, {tuple(new['next_obs'].shape)}, {tuple(new['action'].shape)}"
            )
        for k in ("action", "reward", "done"):
            if new[k].shape[0] != n:
                raise ValueError(f"add: {k} has {new[k].shape[0]} rows, obs has {n}")
        for k in ("reward", "done"):
            new[k] = new[k].reshape(n)
        if self._data is None:
            self._allocate(new["obs"].shape[1], new["action"].shape[1])
        elif new["obs"].shape[1] != self._data["obs"].shape[1] or new["action"].shape[1] != self._data["action"].shape[1]:
            raise ValueError(
                f"add: obs/action widths {new['obs'].shape[1]}/{new['action'].shape[1]} differ from the stored "
                f"{self._data['obs'].shape[1]}/{self._data['action'].shape[1]}"
            )
        self.added += n
        if n > self.capacity:  # only the newest `capacity` survive a single oversize add
            start = self._next + n - self.capacity
            new = {k: v[-self.capacity :] for k, v in new.items()}
            n, self._next = self.capacity, start % self.capacity
        rows = (self._next + torch.arange(n, device=self.device)) % self.capacity
        for k, v in new.items():
            self._data[k][rows] = v
        self._next = (self._next + n) % self.capacity
        self._size = min(self._size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement from those stored."""
        if self._size == 0:
            raise RuntimeError("sample: the replay buffer is empty; add transitions first")
        gen_device = generator.device if generator is not None else self.device
        idx = torch.randint(0, self._size, (int(batch_size),), generator=generator, device=gen_device)
        idx = idx.to(self.device)
        return Batch(*(self._data[k][idx] for k in _FIELDS))

    # --- checkpoints: only the filled rows are saved ---------------------------------------------
    def state_dict(self) -> dict:
        data = None if self._data is None else {k: v[: self._size].clone() for k, v in self._data.items()}
        return {"capacity": self.capacity, "next": self._next, "size": self._size, "added": self.added, "data": data}

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(f"load_state_dict: capacity {state['capacity']} saved, {self.capacity} here")
        self._data, self._next, self._size, self.added = None, int(state["next"]), int(state["size"]), int(state["added"])
        if state["data"] is not None:
            d = state["data"]
            self._allocate(d["obs"].shape[1], d["action"].shape[1])
            for k in _FIELDS:
                self._data[k][: self._size] = d[k].to(self.device)
