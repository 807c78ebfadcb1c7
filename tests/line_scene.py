"""A test double for the layers that learn or adapt: a point on a line, ẍ = θ u (+ a push), with a
wall at x = 1 (``b0 = 1 − x``, relative degree 2) and |u| ≤ 3; the models believe ẍ = u. Pure torch,
exact measurements; not shipped as a scene."""

from types import SimpleNamespace

import torch

from bundlewarp.loop import Observation
from bundlewarp.scenes.base import SceneSpec

DT = 0.01


def line_scene():
    spec = SceneSpec("line", 2, 1, 2, 2, 1, dt=DT, horizon=300, control_min=(-3.0,), control_max=(3.0,),
                     constraint_names=("wall",), goal_tolerance=0.1, relative_degree=2)
    return SimpleNamespace(spec=spec, device=torch.device("cpu"), barrier=lambda z, env: 1.0 - z[:, :1])


def model(z, u):
    """The nominal model ẍ = u."""
    return torch.cat([z[:, 1:], u], 1)


model.control_affine = True


def obs_at(z):
    """An exact :class:`Observation` of ``z [N, 2]`` (no environment)."""
    n = z.shape[0]
    e = torch.zeros(n, 1)
    return Observation(t=0, z_hat=z, z_meas=z, z_radius=z * 0, env=e, env_radius=e, env_now=e,
                       env_now_radius=e, goal=torch.zeros(n, 2), y=z, radius=z * 0)


def step(z, u, gain, push=0.0):
    """Exact step of ẍ = gain·u + push over DT (``gain [N]``)."""
    acc = gain[:, None] * u + push
    return torch.cat([z[:, :1] + DT * z[:, 1:] + 0.5 * DT ** 2 * acc, z[:, 1:] + DT * acc], 1)


def push_at_wall(layer, gain, push=0.0, steps=300, episode=None):
    """From rest at x = 0 with u_nom = 3 toward the wall: ``(min true margin [N], per-step layer
    attribute ``theta`` or None)``; every filter step must solve."""
    layer.reset(episode)
    z = torch.zeros(len(gain), 2)
    hmin = torch.full((len(gain),), torch.inf)
    trace = []
    for _ in range(steps):
        u, info = layer.act(obs_at(z), torch.full((len(gain), 1), 3.0))
        assert (info.status == 0).all()
        z = step(z, u, gain, push)
        hmin = torch.minimum(hmin, 1 - z[:, 0])
        trace.append(getattr(layer, "theta", None))
    return hmin, trace
