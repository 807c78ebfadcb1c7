"""Group actions on the state space and the invariant coordinates they induce.

A :class:`GroupAction` ``Ψ: G × M → M`` acts on states ``x [N, n]``. The paper's compatibility
condition for the dynamics is ``f(Ψ(g, x), u) = dΨ_g(x) f(x, u)`` (group elements act on the
state, not on the control). A model is made exactly equivariant by

    f(x, u) = to_world(x, F(invariant(x), u))

where ``invariant(Ψ(g, x)) = invariant(x)`` and ``to_world(Ψ(g, x), w) = dΨ_g(x) to_world(x, w)``:
``F`` sees only invariant coordinates and predicts the tangent vector in a frame that moves with
the state (the body frame); :meth:`GroupAction.to_world` carries it back. ``from_world`` is its
inverse (used to normalise targets).

Group elements are tensors ``g [N, p]`` (one per world) or ``[p]`` (shared), ``p = group_dim``.
"""

from __future__ import annotations

import math
import operator
from typing import Sequence

import torch

__all__ = ["GroupAction", "Translation", "PlanarSE2"]


def _indices(value, param: str) -> tuple[int, ...]:
    if isinstance(value, int):
        value = (value,)
    try:
        if any(isinstance(i, bool) for i in value):
            raise TypeError
        idx = tuple(operator.index(i) for i in value)
    except TypeError:
        raise ValueError(f"{param}: expected an int or a sequence of ints, got {value!r}") from None
    if any(i < 0 for i in idx):
        raise ValueError(f"{param}: indices must be ints >= 0, got {value!r}")
    if len(set(idx)) != len(idx):
        raise ValueError(f"{param}: indices must be distinct, got {value!r}")
    return idx


def _rotate(c: torch.Tensor, s: torch.Tensor, a: torch.Tensor, b: torch.Tensor):
    """Rotate the planar vector ``(a, b)`` by the angle with cosine ``c`` and sine ``s``."""
    return c * a - s * b, s * a + c * b


class GroupAction:
    """Base class: a Lie group acting on states ``[..., n]``.

    Subclasses set ``group_dim`` and implement :meth:`act`, :meth:`act_tangent`,
    :meth:`invariant`, :meth:`invariant_dim` and :meth:`used_indices`; :meth:`to_world` and
    :meth:`from_world` default to the identity (right for groups whose differential is the
    identity, e.g. translations).
    """

    group_dim: int

    def used_indices(self) -> tuple[int, ...]:
        """State indices the action reads or writes (for checking against a state dimension)."""
        raise NotImplementedError

    def check_state_dim(self, state_dim: int) -> None:
        """Raise ``ValueError`` if the action's indices do not fit a state of ``state_dim``."""
        top = max(self.used_indices(), default=-1)
        if top >= state_dim:
            raise ValueError(
                f"state_dim: {type(self).__name__} uses state index {top}; "
                f"accepted: state_dim > {top}, got {state_dim}"
            )

    def _check(self, x: torch.Tensor, param: str = "x") -> None:
        if x.dim() < 1:
            raise ValueError(f"{param}: expected shape [..., n], got a scalar")
        self.check_state_dim(x.shape[-1])

    def _group(self, g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        g = torch.as_tensor(g, dtype=x.dtype, device=x.device)
        if g.shape[-1] != self.group_dim:
            raise ValueError(f"g: expected last dimension {self.group_dim}, got shape {tuple(g.shape)}")
        return g

    def sample(self, num: int, generator: torch.Generator | None = None, scale: float = 1.0,
               device="cpu") -> torch.Tensor:
        """Random group elements ``[num, group_dim]``, every coordinate uniform in
        ``[-scale, scale]`` (subclasses with angles override this)."""
        if num < 1:
            raise ValueError(f"num: expected >= 1, got {num}")
        r = torch.rand(num, self.group_dim, generator=generator, dtype=torch.float32)
        return ((2.0 * r - 1.0) * scale).to(device)

    def act(self, g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``Ψ(g, x) -> [..., n]``."""
        raise NotImplementedError

    def act_tangent(self, g: torch.Tensor, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Differential ``dΨ_g(x) v``: pushes a tangent vector ``v [..., n]`` at ``x`` forward."""
        raise NotImplementedError

    def invariant(self, x: torch.Tensor) -> torch.Tensor:
        """Invariant coordinates ``[..., k]`` with ``invariant(Ψ(g, x)) = invariant(x)``."""
        raise NotImplementedError

    def invariant_dim(self, state_dim: int) -> int:
        """``k``, the number of invariant coordinates of a state of dimension ``state_dim``."""
        raise NotImplementedError

    def to_world(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Map a body-frame tangent vector ``w [..., n]`` at ``x`` to the world frame."""
        return w

    def from_world(self, x: torch.Tensor, xdot: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_world`: world-frame ``xdot [..., n]`` to the body frame."""
        return xdot


class Translation(GroupAction):
    """Translations of ``R^d`` acting on the position components of ``x``.

    ``Ψ(g, x)``: ``x[position_index] += g`` (``g [.., d]`` in metres); every other component
    (velocities, angles, …) is unchanged, so ``dΨ_g`` is the identity. Invariant coordinates are
    the state with the position components dropped.
    """

    def __init__(self, position_index: int | Sequence[int]):
        self.position_index = _indices(position_index, "position_index")
        if not self.position_index:
            raise ValueError("position_index: need at least one index")
        self.group_dim = len(self.position_index)

    def used_indices(self):
        return self.position_index

    def _rest(self, n: int) -> list[int]:
        return [i for i in range(n) if i not in self.position_index]

    def act(self, g, x):
        self._check(x)
        g = self._group(g, x)
        cols = list(x.unbind(-1))
        for j, i in enumerate(self.position_index):
            cols[i] = cols[i] + g[..., j]
        return torch.stack(cols, dim=-1)

    def act_tangent(self, g, x, v):
        self._check(x)
        self._group(g, x)
        if v.shape != x.shape:
            raise ValueError(f"v: expected the shape of x {tuple(x.shape)}, got {tuple(v.shape)}")
        return v

    def invariant(self, x):
        self._check(x)
        return x[..., self._rest(x.shape[-1])]

    def invariant_dim(self, state_dim):
        self.check_state_dim(state_dim)
        return state_dim - self.group_dim

    def __repr__(self):
        return f"Translation(position_index={self.position_index})"


class PlanarSE2(GroupAction):
    """Rotations and translations of the plane, ``g = (θ [rad], t_x [m], t_y [m])``.

    State layout (indices into ``x``): a planar position ``p = x[position_index]``, a heading
    ``ψ = x[heading_index]`` and any number of world-frame planar vectors (velocities,
    accelerations) ``x[vector_index[j]]``; all other components are scalars the group leaves
    alone (height, yaw rate, joint angles, …).

    ``Ψ(g, x)``: ``p → R(θ) p + t``, ``ψ → ψ + θ`` (not wrapped), ``v → R(θ) v``. Hence ``dΨ_g`` rotates the
    position rate and the vector rates by ``R(θ)`` and leaves the heading rate and scalars alone.
    Invariant coordinates: the vectors rotated into the body frame, ``R(-ψ) v``, followed by the
    scalars (position and heading are absorbed by the group). :meth:`to_world` rotates the
    position-rate and vector-rate parts of a body-frame tangent vector by ``R(ψ)``.
    """

    group_dim = 3

    def __init__(self, position_index: Sequence[int] = (0, 1), heading_index: int = 2,
                 vector_index: Sequence[Sequence[int]] = ()):
        self.position_index = _indices(position_index, "position_index")
        if len(self.position_index) != 2:
            raise ValueError(f"position_index: expected two indices (x, y), got {position_index!r}")
        self.heading_index = _indices(heading_index, "heading_index")
        if len(self.heading_index) != 1:
            raise ValueError(f"heading_index: expected one index, got {heading_index!r}")
        vecs = tuple(_indices(v, "vector_index") for v in vector_index)
        if any(len(v) != 2 for v in vecs):
            raise ValueError(f"vector_index: expected pairs of indices, got {vector_index!r}")
        self.vector_index = vecs
        used = self.position_index + self.heading_index + tuple(i for v in vecs for i in v)
        if len(set(used)) != len(used):
            raise ValueError(
                f"position_index, heading_index, vector_index: indices must be disjoint, got {used}"
            )
        self._used = used

    def used_indices(self):
        return self._used

    def _scalars(self, n: int) -> list[int]:
        return [i for i in range(n) if i not in self._used]

    def sample(self, num, generator=None, scale=1.0, device="cpu"):
        """``[num, 3]``: θ uniform in ``[-π, π)``, translations uniform in ``[-scale, scale]`` m."""
        if num < 1:
            raise ValueError(f"num: expected >= 1, got {num}")
        r = 2.0 * torch.rand(num, 3, generator=generator, dtype=torch.float32) - 1.0
        return torch.cat([r[:, :1] * math.pi, r[:, 1:] * scale], dim=1).to(device)

    def _pairs(self) -> tuple[tuple[int, int], ...]:
        return (self.position_index,) + self.vector_index

    def _rotate_pairs(self, x, c, s, pairs, shift=None) -> torch.Tensor:
        """Rotate the listed index pairs of ``x`` (optionally translate the first pair)."""
        n = x.shape[-1]
        cols = [x[..., i] for i in range(n)]
        for j, (a, b) in enumerate(pairs):
            ra, rb = _rotate(c, s, x[..., a], x[..., b])
            if shift is not None and j == 0:
                ra, rb = ra + shift[..., 0], rb + shift[..., 1]
            cols[a], cols[b] = ra, rb
        return torch.stack(cols, dim=-1)

    def act(self, g, x):
        self._check(x)
        g = self._group(g, x)
        th = g[..., 0]
        c, s = torch.cos(th), torch.sin(th)
        out = self._rotate_pairs(x, c, s, self._pairs(), shift=g[..., 1:3])
        h = self.heading_index[0]
        return torch.cat([out[..., :h], (x[..., h] + th)[..., None], out[..., h + 1:]], dim=-1)

    def act_tangent(self, g, x, v):
        self._check(x)
        g = self._group(g, x)
        if v.shape[-1] != x.shape[-1]:
            raise ValueError(f"v: expected last dimension {x.shape[-1]}, got {tuple(v.shape)}")
        th = g[..., 0]
        return self._rotate_pairs(v, torch.cos(th), torch.sin(th), self._pairs())

    def invariant(self, x):
        self._check(x)
        psi = x[..., self.heading_index[0]]
        c, s = torch.cos(psi), -torch.sin(psi)
        parts = []
        for a, b in self.vector_index:
            ra, rb = _rotate(c, s, x[..., a], x[..., b])
            parts += [ra, rb]
        parts += [x[..., i] for i in self._scalars(x.shape[-1])]
        if not parts:
            return x[..., :0]
        return torch.stack(parts, dim=-1)

    def invariant_dim(self, state_dim):
        self.check_state_dim(state_dim)
        return state_dim - 3

    def to_world(self, x, w):
        self._check(x)
        psi = x[..., self.heading_index[0]]
        return self._rotate_pairs(w, torch.cos(psi), torch.sin(psi), self._pairs())

    def from_world(self, x, xdot):
        self._check(x)
        psi = x[..., self.heading_index[0]]
        return self._rotate_pairs(xdot, torch.cos(psi), -torch.sin(psi), self._pairs())

    def __repr__(self):
        return (f"PlanarSE2(position_index={self.position_index}, heading_index="
                f"{self.heading_index[0]}, vector_index={self.vector_index})")
