"""One trial of a run folder as ``bundlewarp render`` draws it, read from the records that
``bundlewarp run`` writes (``config.json``, ``eval-<nominal>-<method>.pt``, ``trajectories.npz``).

Per method (:class:`Track`): the true and estimated positions, the fused obstacle estimates with
their certified radii (what a measurement-aware layer used) and this step's readings (what the
measurement-blind ``cbf`` layer took as exact), when the safety layer changed the nominal control
and when the fallback acted, and the true margins. The scene's own geometry (obstacles, goal,
safety distance) is shared by every method (:class:`TrialView`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import numpy as np
import torch

from ..scenes import make
from ..scenes.base import Scene
from .episode import ENV_KEYS
from .methods import get_method
from .runner import RunConfig

__all__ = ["INTERVENTION", "Track", "TrialView", "estimated_position", "load_trial", "track_from_record"]

#: A step counts as a filter intervention when some control channel moved by more than this share
#: of its actuator range (``|u − u_nom| / (u_max − u_min)``).
INTERVENTION = 1e-3


@dataclass
class Track:
    """One method's view of the trial; arrays are numpy float, ``T`` control steps.

    pos, pos_hat ``[T+1, 3]`` m: true and estimated positions (``None`` for a process scene).
    env, env_now ``[T+1, K, p]`` m: fused and this step's obstacle-centre estimates (p = 2 planar
    or 3); env_radius, env_now_radius ``[T+1, K]`` m: their certified radii (``inf`` where none).
    blind: the layer took each reading as exact (``cbf``). filtered: some safety layer acts.
    intervene ``[T]`` bool: the applied control differed from the nominal (:data:`INTERVENTION`).
    fallback ``[T]`` bool: the scene's fallback acted. h ``[T+1, c]``: true margins (m or rad).
    """

    method: str
    pos: np.ndarray | None
    pos_hat: np.ndarray | None
    env: np.ndarray | None
    env_radius: np.ndarray | None
    env_now: np.ndarray | None
    env_now_radius: np.ndarray | None
    blind: bool
    filtered: bool
    intervene: np.ndarray
    fallback: np.ndarray
    h: np.ndarray


@dataclass
class TrialView:
    """A trial of a run: ``scene`` name, ``trial`` index, ``dt`` s per control step, the
    constraint names and units, ``spatial`` (robot scene with obstacles), ``goal [3]`` m, ``obstacles [K, 4]``
    (centre m, then the radius of a sphere or the half side of a cube, ``obstacle_shape``),
    ``safety_distance`` m (kept from an obstacle's surface), and one :class:`Track` per method."""

    scene: str
    trial: int
    dt: float
    constraint_names: tuple[str, ...]
    constraint_units: tuple[str, ...]
    spatial: bool
    goal: np.ndarray | None
    obstacles: np.ndarray | None
    obstacle_shape: str
    safety_distance: float
    tracks: list[Track]


def estimated_position(scene: Scene, z_hat: torch.Tensor) -> torch.Tensor:
    """``[N, 3]`` m: where the learned-state estimate ``z_hat [N, d]`` puts what ``scene.position``
    measures: the Franka's flange by forward kinematics of the estimated joints, the worm's
    planar centre of mass (z = 0), the quadrotor's position."""
    if hasattr(scene, "kin"):
        return scene.kin.flange_position(z_hat[:, :scene.spec.config_dim])
    if scene.spec.name == "worm":
        return torch.cat([z_hat[:, :2], torch.zeros_like(z_hat[:, :1])], 1)
    return z_hat[:, :3]


def _is_spatial(scene: Scene) -> bool:
    return type(scene).obstacle_spheres is not Scene.obstacle_spheres


def _blocks(env: torch.Tensor, radius: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """``env [T+1, e]``, ``radius [T+1, B]`` -> ``[T+1, B, e/B]``, ``[T+1, B]`` numpy."""
    b = radius.shape[-1]
    return env.reshape(env.shape[0], b, -1).numpy(), radius.numpy()


def track_from_record(scene: Scene, method: str, rec: dict, trial: int) -> Track:
    """The :class:`Track` of world ``trial`` in a rollout record (``run_episode``'s keys; ``pos``
    as the runner stores it, else from ``x``)."""
    missing = [k for k in ENV_KEYS + ("z_hat", "u_nom", "u", "h") if k not in rec]
    if missing:
        raise ValueError(f"record: {method!r} lacks {missing}; it was written before `bundlewarp render` "
                         f"existed: rerun the same `bundlewarp run` command (a new run folder)")
    spec = scene.spec
    span = torch.tensor(spec.control_max) - torch.tensor(spec.control_min)
    du = ((rec["u"][:, trial] - rec["u_nom"][:, trial]).abs() / span).amax(-1)
    safety = get_method(method).safety
    fallback = rec.get("fallback")
    track = Track(method=method, pos=None, pos_hat=None, env=None, env_radius=None, env_now=None,
                  env_now_radius=None, blind=safety == "cbf", filtered=safety != "pass",
                  intervene=(du > INTERVENTION).numpy(),
                  fallback=(fallback[:, trial] if fallback is not None else torch.zeros_like(du, dtype=torch.bool)).numpy(),
                  h=rec["h"][:, trial].numpy())
    if _is_spatial(scene):
        pos = rec["pos"][:, trial] if "pos" in rec else torch.stack([scene.position(x[trial:trial + 1])[0]
                                                                     for x in rec["x"]])
        with torch.no_grad():
            track.pos_hat = estimated_position(scene, rec["z_hat"][:, trial].to(scene.device)).cpu().numpy()
        track.pos = pos.numpy()
        track.env, track.env_radius = _blocks(rec["env"][:, trial], rec["env_radius"][:, trial])
        track.env_now, track.env_now_radius = _blocks(rec["env_now"][:, trial], rec["env_now_radius"][:, trial])
    return track


def trial_view(scene: Scene, tracks: list[Track], trial: int, goal, obstacles) -> TrialView:
    """The :class:`TrialView` of ``tracks`` in ``scene`` (``goal [g]``, ``obstacles [K, 4]`` of that trial)."""
    spatial = _is_spatial(scene)
    obstacles = None if not spatial else np.asarray(obstacles, dtype=float).reshape(-1, 4)
    return TrialView(scene=scene.spec.name, trial=trial, dt=float(scene.spec.dt),
                     constraint_names=tuple(scene.spec.constraint_names),
                     constraint_units=tuple(scene.constraint_units()), spatial=spatial,
                     goal=np.asarray(goal, dtype=float)[:3] if spatial else None, obstacles=obstacles,
                     obstacle_shape="cube" if type(scene).obstacle_boxes is not Scene.obstacle_boxes else "sphere",
                     safety_distance=float(getattr(scene, "d_safe", getattr(scene, "safety_margin", 0.0))),
                     tracks=tracks)


def run_config(run_dir: str) -> RunConfig:
    """The :class:`RunConfig` a run folder was written with (its ``config.json``)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise ValueError(f"run_dir: {run_dir!r} has no config.json; accepted: a folder written by `bundlewarp run`")
    with open(path) as f:
        saved = json.load(f)
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in fields}
    return RunConfig(**kw)


def load_trial(run_dir: str, trial: int = 0, methods: tuple[str, ...] | None = None) -> TrialView:
    """Trial ``trial`` of the run folder ``run_dir`` for ``methods`` (default every method the run
    evaluated, in its order)."""
    cfg = run_config(run_dir)
    methods = cfg.methods if not methods else tuple(methods)
    if unknown := [m for m in methods if m not in cfg.methods]:
        raise ValueError(f"method: {unknown} were not run in {run_dir!r}; accepted: {list(cfg.methods)}")
    if not (isinstance(trial, int) and 0 <= trial < cfg.trials):
        raise ValueError(f"trial: got {trial!r}; accepted: an int in [0, {cfg.trials - 1}] ({cfg.trials} trials)")
    npz = os.path.join(run_dir, "trajectories.npz")
    if not os.path.isfile(npz):
        raise ValueError(f"run_dir: {run_dir!r} has no trajectories.npz (the run did not finish): "
                         f"rerun its `bundlewarp run` command to complete it")
    with np.load(npz) as saved:
        goal, obstacles = saved["goal"][trial], saved["obstacles"][trial]
    scene = make(cfg.scene, 1, "cpu", seed=cfg.seed, **cfg.sizes()["scene_params"])
    tracks = []
    for m in methods:
        nominal = get_method(m).policy or cfg.nominal_policy()
        path = os.path.join(run_dir, f"eval-{nominal}-{m}.pt")
        if not os.path.isfile(path):
            raise ValueError(f"method: no record {os.path.basename(path)} in {run_dir!r}: rerun its `bundlewarp run` command")
        tracks.append(track_from_record(scene, m, torch.load(path), trial))
    return trial_view(scene, tracks, trial, goal, obstacles)
