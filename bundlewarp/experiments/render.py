"""Animations of one trial (:class:`~bundlewarp.experiments.trial_view.TrialView`), one column
per method, written as GIF (Pillow) or MP4 (an ffmpeg writer, if installed).

Robot scenes: a top view (x–y, metres) and, unless planar, a side view (x–z) of the true path and position (blue), the estimate
(orange ×), the true obstacle (grey) with its safety zone (dotted), the obstacle as the filter
saw it (red dashed: the fused estimate inflated by its certified radius, with the certified ball
of the centre shaded; for the measurement-blind ``cbf`` the raw reading taken as exact), the
steps where the filter changed the nominal control (red dots) or the fallback acted (magenta),
and below it the true margin to the obstacles (beyond the safety distance) over time. Process scenes have no spatial
obstacle: each constraint's true margin over time (the tighter side of a band), with the same
intervention marks, is animated instead.
"""

from __future__ import annotations

import shutil

import numpy as np

from ..atomic import atomic_path
from .trial_view import Track, TrialView

__all__ = ["FORMATS", "frame_steps", "planes", "render_animation"]

FORMATS = ("gif", "mp4", "usd")
TRUE, ESTIMATE, FILTER, FALLBACK = "tab:blue", "tab:orange", "tab:red", "tab:purple"


def frame_steps(steps: int, frames: int) -> np.ndarray:
    """``[F]`` step indices (0…``steps``) of ``frames`` evenly spaced frames (all when fewer)."""
    if frames < 2:
        raise ValueError(f"frames: got {frames}; accepted: >= 2")
    return np.unique(np.linspace(0, steps, min(frames, steps + 1)).round().astype(int))


def _obstacle_rows(view: TrialView) -> list[int]:
    return [i for i, n in enumerate(view.constraint_names) if n.startswith(("obstacle", "cube"))]


def _margin_groups(view: TrialView) -> list[tuple[str, list[int]]]:
    """Process scenes: constraints grouped by name without ``_min``/``_max`` (one band each),
    labelled with their unit."""
    groups: dict[str, list[int]] = {}
    for i, (n, unit) in enumerate(zip(view.constraint_names, view.constraint_units)):
        groups.setdefault(f"{n.removesuffix('_min').removesuffix('_max')} ({unit})", []).append(i)
    return list(groups.items())


def _shape(ax, shape: str, centre, size: float, **kw):
    """A circle (sphere) or square (cube) of radius / half side ``size`` at ``centre [2]``."""
    from matplotlib.patches import Circle, Rectangle

    if shape == "cube":
        patch = Rectangle((centre[0] - size, centre[1] - size), 2 * size, 2 * size, **kw)
    else:
        patch = Circle(centre, size, **kw)
    ax.add_patch(patch)
    return patch


def _move(patch, shape: str, centre, size: float) -> None:
    if shape == "cube":
        patch.set_xy((centre[0] - size, centre[1] - size))
        patch.set_width(2 * size)
        patch.set_height(2 * size)
    else:
        patch.center, patch.radius = (centre[0], centre[1]), size


def planes(view: TrialView) -> list[tuple[int, int]]:
    """The projections drawn: the top view (x, y), and the side view (x, z) unless the scene is
    planar (every position at z = 0, e.g. the worm)."""
    planar = all(np.abs(t.pos[:, 2]).max() == 0.0 for t in view.tracks)
    return [(0, 1)] if planar else [(0, 1), (0, 2)]


def _limits(view: TrialView, plane) -> tuple[tuple[float, float], tuple[float, float]]:
    ij = list(plane)
    pts = [t.pos[:, ij] for t in view.tracks] + [view.goal[None, ij]]
    reach = view.obstacles[:, 3:4] + view.safety_distance
    pts += [view.obstacles[:, ij] - reach, view.obstacles[:, ij] + reach]
    lo, hi = np.min([p.min(0) for p in pts], 0), np.max([p.max(0) for p in pts], 0)
    mid, half = 0.5 * (lo + hi), 0.55 * float((hi - lo).max()) + 0.05
    return (mid[0] - half, mid[0] + half), (mid[1] - half, mid[1] + half)


class _PlaneView:
    """One method's trial projected on ``plane`` (two coordinate indices) in ``ax``."""

    def __init__(self, ax, plane, view: TrialView, track: Track):
        self.ij, self.view, self.track = list(plane), view, track
        ij, shape, d = self.ij, view.obstacle_shape, view.safety_distance
        xlim, ylim = _limits(view, plane)
        ax.set(xlim=xlim, ylim=ylim, aspect="equal", xlabel=f"{'xyz'[ij[0]]} (m)")
        ax.set_ylabel(f"{'xyz'[ij[1]]} (m)")
        for ob in view.obstacles:
            _shape(ax, shape, ob[ij], ob[3], color="0.6", zorder=1)
            _shape(ax, shape, ob[ij], ob[3] + d, fill=False, ls=":", color="0.4", zorder=1)
        ax.plot(*view.goal[ij], "*", color="tab:green", ms=12, zorder=3)
        ax.plot(*track.pos[0, ij], "o", color="k", ms=3, zorder=3)
        self.path, = ax.plot([], [], "-", color=TRUE, lw=1.2, zorder=2)
        self.hits, = ax.plot([], [], ".", color=FILTER, ms=4, zorder=3)
        self.falls, = ax.plot([], [], ".", color=FALLBACK, ms=5, zorder=3)
        self.now, = ax.plot([], [], "o", color=TRUE, ms=6, zorder=4)
        self.est, = ax.plot([], [], "x", color=ESTIMATE, ms=7, mew=2, zorder=5)
        self.seen, self.balls = [], []
        if track.filtered and (track.env.shape[-1] > max(ij)):  # a planar estimate has no side view
            for ob in view.obstacles:
                self.seen.append(_shape(ax, shape, ob[ij], ob[3], fill=False, ls="--", color=FILTER, lw=1.2, zorder=2))
                if not track.blind:
                    self.balls.append(_shape(ax, "sphere", ob[ij], 0.0, color=FILTER, alpha=0.35, zorder=2))

    def draw(self, t: int) -> None:
        tr, shape, ij = self.track, self.view.obstacle_shape, self.ij
        pos = tr.pos[:, ij]
        self.path.set_data(pos[:t + 1, 0], pos[:t + 1, 1])
        hit, fall = np.flatnonzero(tr.intervene[:t] & ~tr.fallback[:t]), np.flatnonzero(tr.fallback[:t])
        self.hits.set_data(pos[hit, 0], pos[hit, 1])
        self.falls.set_data(pos[fall, 0], pos[fall, 1])
        self.now.set_data([pos[t, 0]], [pos[t, 1]])
        self.est.set_data([tr.pos_hat[t, ij[0]]], [tr.pos_hat[t, ij[1]]])
        env, rad = (tr.env_now, np.zeros_like(tr.env_now_radius)) if tr.blind else (tr.env, tr.env_radius)
        for k, patch in enumerate(self.seen):
            r = rad[t, k] if np.isfinite(rad[t, k]) else 0.0
            patch.set_visible(bool(np.isfinite(env[t, k]).all()))
            if patch.get_visible():
                _move(patch, shape, env[t, k, ij], self.view.obstacles[k, 3] + r)
        for k, ball in enumerate(self.balls):
            ok = bool(np.isfinite(env[t, k]).all() and np.isfinite(rad[t, k]))
            ball.set_visible(ok)
            if ok:
                _move(ball, "sphere", env[t, k, ij], rad[t, k])


class _SpatialPanel:
    """One method's column: a :class:`_PlaneView` per projection and the true clearance to the
    obstacles over time; :meth:`draw` sets step ``t``."""

    def __init__(self, axes, strip, view: TrialView, track: Track):
        self.view, self.track = view, track
        self.views = [_PlaneView(ax, plane, view, track) for ax, plane in zip(axes, planes(view))]
        axes[0].set_title(track.method)
        self.label = axes[0].text(0.02, 0.97, "", transform=axes[0].transAxes, va="top", fontsize=8)
        clear = track.h[:, _obstacle_rows(view)].min(1)
        steps = np.arange(len(clear)) * view.dt
        strip.plot(steps, clear, color="0.8", lw=1)
        strip.axhline(0.0, color="k", lw=0.8)
        strip.set(xlim=(0, steps[-1]), xlabel="t (s)")
        strip.set_ylabel("obstacle margin (m)")
        self.clear, self.steps = clear, steps
        self.line, = strip.plot([], [], color=TRUE, lw=1.2)
        self.cursor = strip.axvline(0.0, color="k", lw=0.6, ls=":")

    def draw(self, t: int) -> None:
        tr = self.track
        for v in self.views:
            v.draw(t)
        state = "fallback" if t < len(tr.fallback) and tr.fallback[t] else (
            "filter acting" if t < len(tr.intervene) and tr.intervene[t] else "")
        self.label.set_text(f"t = {t * self.view.dt:.2f} s  {state}")
        self.line.set_data(self.steps[:t + 1], self.clear[:t + 1])
        self.cursor.set_xdata([self.steps[t]] * 2)


class _MarginPanel:
    """One method's margins per constraint group over time (process scenes)."""

    def __init__(self, axes, view: TrialView, track: Track):
        self.track, self.lines, self.steps = track, [], np.arange(len(track.h)) * view.dt
        for i, (ax, (name, rows)) in enumerate(zip(axes, _margin_groups(view))):
            m = track.h[:, rows].min(1)
            ax.plot(self.steps, m, color="0.8", lw=1)
            ax.axhline(0.0, color="k", lw=0.8)
            ax.set_xlim(0, self.steps[-1])
            ax.set_ylabel(f"margin {name}", fontsize=8)
            if i == 0:
                ax.set_title(track.method)
            line, = ax.plot([], [], color=TRUE, lw=1.2)
            hit, = ax.plot([], [], ".", color=FILTER, ms=3)
            fall, = ax.plot([], [], ".", color=FALLBACK, ms=3)
            self.lines.append((m, line, hit, fall, ax.axvline(0.0, color="k", lw=0.6, ls=":")))
        axes[-1].set_xlabel("t (s)")

    def draw(self, t: int) -> None:
        tr = self.track
        hit, fall = np.flatnonzero(tr.intervene[:t] & ~tr.fallback[:t]), np.flatnonzero(tr.fallback[:t])
        for m, line, hits, falls, cursor in self.lines:
            line.set_data(self.steps[:t + 1], m[:t + 1])
            hits.set_data(self.steps[hit], m[hit])
            falls.set_data(self.steps[fall], m[fall])
            cursor.set_xdata([self.steps[t]] * 2)


def _legend(view: TrialView) -> list:
    from matplotlib.lines import Line2D

    dot = {"ls": "none", "marker": "."}
    marks = [Line2D([], [], color=FILTER, label="filter changed u_nom", **dot),
             Line2D([], [], color=FALLBACK, label="fallback acting", **dot)]
    if not view.spatial:
        return [Line2D([], [], color=TRUE, label="true margin")] + marks
    return [Line2D([], [], color=TRUE, marker="o", label="true position"),
            Line2D([], [], color=ESTIMATE, marker="x", ls="none", label="estimate"),
            Line2D([], [], color="0.6", marker="s", ls="none", label="obstacle (true), safety zone dotted"),
            Line2D([], [], color=FILTER, ls="--", label="obstacle as filtered: estimate + certified radius (cbf: reading)")
            ] + marks


def _figure(view: TrialView, dpi: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = len(view.tracks)
    if view.spatial:
        k = len(planes(view))
        fig, axes = plt.subplots(k + 1, cols, figsize=(3.6 * cols, 1.3 + 3.0 * k), dpi=dpi, squeeze=False,
                                 gridspec_kw={"height_ratios": [3] * k + [1]})
        panels = [_SpatialPanel(axes[:k, j], axes[k, j], view, tr) for j, tr in enumerate(view.tracks)]
    else:
        rows = len(_margin_groups(view))
        fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 1.4 * rows + 1.4), dpi=dpi, squeeze=False,
                                 sharex=True)
        panels = [_MarginPanel(axes[:, j], view, tr) for j, tr in enumerate(view.tracks)]
    what = "" if view.spatial else " (not a spatial scene: true margins per constraint)"
    fig.suptitle(f"{view.scene}, trial {view.trial}{what}", fontsize=9)
    fig.legend(handles=_legend(view), loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.7 / fig.get_figheight(), 1, 1))  # room for the legend (~0.7 in)
    return fig, panels


def _writer(path: str, fmt: str, fps: float):
    import imageio.v2 as imageio

    if fmt == "mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            if shutil.which("ffmpeg") is None:
                raise ValueError("format: mp4 needs an ffmpeg writer, none is installed: "
                                 "pip install imageio-ffmpeg (or use --format gif)") from None
        return imageio.get_writer(path, format="FFMPEG", fps=fps, macro_block_size=1)
    return imageio.get_writer(path, format="GIF", duration=1000.0 / fps, loop=0)


def render_animation(view: TrialView, path: str, fmt: str = "gif", frames: int = 60, fps: float = 12.0,
                     dpi: int = 80) -> str:
    """Write the animation of ``view`` to ``path`` (``fmt`` ``gif`` or ``mp4``); ``frames``
    evenly spaced steps of the trial at ``fps`` frames per second, ``dpi`` dots per inch."""
    if fmt not in ("gif", "mp4"):
        raise ValueError(f"format: got {fmt!r}; accepted: gif, mp4 (usd: bundlewarp.experiments.usd_stage)")
    if fps <= 0 or dpi < 10:
        raise ValueError(f"fps, dpi: got {fps}, {dpi}; accepted: fps > 0, dpi >= 10")
    fig, panels = _figure(view, dpi)
    steps = frame_steps(len(view.tracks[0].h) - 1, frames)
    try:
        with atomic_path(path) as tmp, _writer(tmp, fmt, fps) as out:
            for t in steps:
                for p in panels:
                    p.draw(int(t))
                fig.canvas.draw()
                out.append_data(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path
