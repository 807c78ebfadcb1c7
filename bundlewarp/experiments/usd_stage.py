"""A USD stage of one trial (:class:`~bundlewarp.experiments.trial_view.TrialView`) through
usd-core (``pxr``), for usdview or Omniverse.

Time code = control step; ``timeCodesPerSecond = 1 / dt`` so the stage plays in real time;
samples every ``stride`` steps (and the last). Z up, metres. Per method, an ``Xform``
``/World/<method>`` offset along y so the methods stand side by side:

- ``robot`` (sphere at the true position; its ``displayColor`` is time-sampled: blue, red where
  the filter changed the nominal control, purple where the fallback acted) and ``path`` (the whole
  true path, a curve);
- ``estimate`` (small orange sphere at the estimated position);
- ``obstacle_k`` (the true obstacle: a sphere, or a cube for the Franka) and ``goal``;
- ``filtered_k`` (translucent red: the obstacle as the filter saw it, centred on the estimate
  and inflated by its certified radius; the raw reading for ``cbf``) and ``certified_k`` (the
  certified ball of the centre estimate, radius = certified radius), both time-sampled.
"""

from __future__ import annotations

import re

import numpy as np

from ..atomic import atomic_path
from .trial_view import Track, TrialView

__all__ = ["write_usd"]

COLOURS = {"true": (0.12, 0.47, 0.71), "estimate": (1.0, 0.5, 0.05), "filter": (0.84, 0.15, 0.16),
           "fallback": (0.58, 0.4, 0.74), "obstacle": (0.6, 0.6, 0.6), "goal": (0.17, 0.63, 0.17)}


def _prim_name(name: str) -> str:
    """A valid USD prim name from a method name (``mcbf-nomon`` -> ``mcbf_nomon``)."""
    clean = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return clean if clean[0].isalpha() or clean[0] == "_" else f"_{clean}"


def _sphere(stage, path: str, radius: float, colour, opacity: float = 1.0):
    from pxr import UsdGeom

    s = UsdGeom.Sphere.Define(stage, path)
    s.GetRadiusAttr().Set(float(radius))
    s.GetDisplayColorAttr().Set([colour])
    if opacity < 1.0:
        s.GetDisplayOpacityAttr().Set([opacity])
    return s


def _translate(prim, centre, time=None):
    from pxr import Gf, UsdGeom

    ops = UsdGeom.Xformable(prim).GetOrderedXformOps()
    op = ops[0] if ops else UsdGeom.Xformable(prim).AddTranslateOp()
    value = Gf.Vec3d(*[float(c) for c in centre])
    op.Set(value) if time is None else op.Set(value, time)


def _centre3(c: np.ndarray, z: float) -> np.ndarray:
    """A 3-D point from a planar (x, y) estimate at height ``z``, or the point itself."""
    return c if c.shape[-1] == 3 else np.array([c[0], c[1], z])


def _method(stage, root: str, view: TrialView, track: Track, offset: float, times: np.ndarray) -> None:
    from pxr import Gf, UsdGeom, Vt

    UsdGeom.Xform.Define(stage, root).AddTranslateOp().Set(Gf.Vec3d(0.0, offset, 0.0))
    robot = _sphere(stage, f"{root}/robot", 0.03, COLOURS["true"])
    estimate = _sphere(stage, f"{root}/estimate", 0.015, COLOURS["estimate"])
    colour = robot.GetDisplayColorAttr()
    steps = len(track.intervene)
    times = [int(t) for t in times]
    for t in times:
        _translate(robot, track.pos[t], t)
        _translate(estimate, track.pos_hat[t], t)
        k = min(t, steps - 1)
        key = "fallback" if track.fallback[k] else ("filter" if track.intervene[k] else "true")
        colour.Set([COLOURS[key]], float(t))
    path = UsdGeom.BasisCurves.Define(stage, f"{root}/path")
    path.CreateTypeAttr("linear")
    path.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, p)) for p in track.pos[times]]))
    path.CreateCurveVertexCountsAttr([len(times)])
    path.CreateWidthsAttr([0.006])
    path.GetDisplayColorAttr().Set([COLOURS["true"]])
    goal = _sphere(stage, f"{root}/goal", 0.02, COLOURS["goal"])
    _translate(goal, view.goal)
    for k, ob in enumerate(view.obstacles):
        if view.obstacle_shape == "cube":
            cube = UsdGeom.Cube.Define(stage, f"{root}/obstacle_{k}")
            cube.GetSizeAttr().Set(float(2 * ob[3]))
            cube.GetDisplayColorAttr().Set([COLOURS["obstacle"]])
            _translate(cube, ob[:3])
        else:
            _translate(_sphere(stage, f"{root}/obstacle_{k}", ob[3], COLOURS["obstacle"]), ob[:3])
        if not track.filtered:
            continue
        env, rad = (track.env_now, np.zeros_like(track.env_now_radius)) if track.blind else (track.env, track.env_radius)
        seen = _sphere(stage, f"{root}/filtered_{k}", ob[3], COLOURS["filter"], opacity=0.25)
        ball = None if track.blind else _sphere(stage, f"{root}/certified_{k}", 0.0, COLOURS["filter"], opacity=0.6)
        for t in times:
            if not (np.isfinite(env[t, k]).all() and np.isfinite(rad[t, k])):
                continue
            centre = _centre3(env[t, k], ob[2])
            _translate(seen, centre, t)
            seen.GetRadiusAttr().Set(float(ob[3] + rad[t, k]), float(t))
            if ball is not None:
                _translate(ball, centre, t)
                ball.GetRadiusAttr().Set(float(rad[t, k]), float(t))


def write_usd(view: TrialView, path: str, stride: int = 5) -> str:
    """Write the stage of ``view`` to ``path`` (``.usd``/``.usda``/``.usdc``), one time sample
    every ``stride`` control steps (and the last)."""
    if not view.spatial:
        raise ValueError(f"format: usd needs a spatial scene; {view.scene!r} has no spatial obstacle "
                         f"(use --format gif or mp4: an animation of its margins)")
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"stride: got {stride!r}; accepted: an int >= 1")
    steps = len(view.tracks[0].pos) - 1
    times = np.unique(np.r_[np.arange(0, steps + 1, stride), steps])
    with atomic_path(path) as tmp:
        _write(view, tmp, times)
    return path


def _write(view: TrialView, tmp: str, times: np.ndarray) -> None:
    from pxr import Usd, UsdGeom

    steps = int(times[-1])
    stage = Usd.Stage.CreateNew(tmp)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(1.0 / view.dt)
    stage.SetFramesPerSecond(1.0 / view.dt)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(int(steps))
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    world.GetPrim().SetDocumentation(f"bundlewarp render: {view.scene}, trial {view.trial}, methods "
                                     f"{[t.method for t in view.tracks]}, time code = control step of {view.dt} s")
    span = max(float(np.ptp(np.concatenate([t.pos[:, 1] for t in view.tracks]))), 0.5) + 0.5
    for j, track in enumerate(view.tracks):
        _method(stage, f"/World/{_prim_name(track.method)}", view, track, j * span, times)
    stage.GetRootLayer().Save()
