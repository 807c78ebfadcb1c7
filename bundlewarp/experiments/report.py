"""Results on disk and on screen: the metrics table, atomic JSON/CSV writers, trajectory plots.

Every writer creates a temporary file in the target's directory and moves it into place with
``os.replace``, so a reader never sees a half-written file and an interrupted run leaves none.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence

import torch

from ..atomic import write_atomic, write_torch_atomic
from ..metrics import METRICS, PERCENT, UNITS

__all__ = ["format_table", "format_safety_table", "write_json_atomic", "write_csv_atomic", "write_trials_csv_atomic",
           "write_torch_atomic", "write_npz_atomic", "plot_trajectories", "plot_margins"]

Summary = Mapping[str, Mapping[str, float]]  # metric -> {"mean", "std", "n"}, as metrics.summarize


def _fmt(value: float, decimals: int) -> str:
    if math.isnan(value):
        return "nan"
    if value != 0 and abs(value) < 10.0 ** -decimals:
        return f"{value:.1e}"
    return f"{value:.{decimals}f}"


def format_table(rows: Mapping[str, Summary]) -> str:
    """A fixed-width text table: one row per method, ``mean±std`` per metric of :data:`METRICS`.

    ``rows``: ``{method: metrics.summarize(...)}``. Column ``n`` is the number of trials (SR's n);
    a metric summarised over a different count (GRS: only the trials that reached the goal)
    shows it as ``[n]``. A metric missing from a summary shows ``-``.
    """
    if not isinstance(rows, Mapping) or not rows:
        raise ValueError("rows: expected a non-empty dict method -> summary")
    header = ["method", "n"] + [f"{k} ({UNITS[k]})" if UNITS[k] else k for k in METRICS]
    body = []
    for method, summary in rows.items():
        if not isinstance(summary, Mapping):
            raise ValueError(f"rows[{method!r}]: expected a summary dict metric -> {{mean, std, n}}")
        trials = summary["SR"]["n"] if "SR" in summary else max((s["n"] for s in summary.values()), default=0)
        cells = [str(method), str(trials)]
        for k in METRICS:
            if k not in summary:
                cells.append("-")
                continue
            s = summary[k]
            decimals = 1 if k in PERCENT or k == "GRS" else 3
            cell = f"{_fmt(s['mean'], decimals)}±{_fmt(s['std'], decimals)}"
            cells.append(cell if s["n"] == trials else f"{cell} [{s['n']}]")
        body.append(cells)
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    rule = "-" * len(line(header))
    return "\n".join([line(header), rule] + [line(r) for r in body])


def format_safety_table(rows: Mapping[str, Mapping], filtered: set[str] | frozenset = frozenset()) -> str:
    """Per method how safety held and how it degraded, then a ``WARNING`` line for every method in
    ``filtered`` (a safety filter ran) that violated a constraint in any trial.

    ``rows``: ``{method: summary}`` with the runner's safety entries (each ``{"mean", "std", "n"}``):
    ``violating_trials`` (count; n the trials), ``MMC``, ``slack_applied_steps`` (else
    ``filter_slack_steps``) and ``fallback_steps`` (shares 0..1), ``false_alarm_trials`` (count), ``detected_trials``
    (count), ``detect_latency`` (median seconds over the detected trials). Missing entries show ``-``.
    """
    if not isinstance(rows, Mapping) or not rows:
        raise ValueError("rows: expected a non-empty dict method -> summary")
    header = ["method", "violating", "min margin", "on slack", "on fallback", "detected", "false alarms",
              "median latency (s)"]

    def count(s, key):
        return "-" if key not in s else f"{int(s[key]['mean'])}/{s[key]['n']}"

    def share(s, key):
        return "-" if key not in s else f"{100.0 * s[key]['mean']:.2f} %"

    body, warnings = [], []
    for method, s in rows.items():
        lat = s.get("detect_latency")
        body.append([str(method), count(s, "violating_trials"),
                     "-" if "MMC" not in s else _fmt(s["MMC"].get("min", s["MMC"]["mean"]), 3),
                     share(s, "slack_applied_steps" if "slack_applied_steps" in s else "filter_slack_steps"),
                     share(s, "fallback_steps"), count(s, "detected_trials"),
                     count(s, "false_alarm_trials"), "-" if lat is None or math.isnan(lat["mean"]) else f"{lat['mean']:.3f}"])
        v = s.get("violating_trials")
        if method in filtered and v is not None and v["mean"] > 0:
            worst = s["MMC"].get("min", math.nan) if "MMC" in s else math.nan
            warnings.append(f"WARNING: {method} (a safety filter) violated a constraint in {int(v['mean'])} of "
                            f"{v['n']} trials (smallest true margin {_fmt(worst, 4)})")
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(header), "-" * len(line(header))] + [line(r) for r in body] + warnings)


def _plain(obj):
    """JSON-ready copy: tensors and numpy values to lists/numbers, non-finite floats to None."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return _plain(obj.detach().cpu().tolist())
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _plain(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as strict JSON (indent 2) atomically. Tensors and numpy arrays become lists;
    NaN and ±inf become ``null`` (strict JSON has no NaN); other non-JSON types raise TypeError."""
    text = json.dumps(_plain(obj), indent=2, allow_nan=False) + "\n"
    write_atomic(path, lambda f: f.write(text))


def write_npz_atomic(path: str | os.PathLike, arrays: Mapping) -> None:
    """``numpy.savez_compressed(**arrays)`` atomically."""
    import numpy as np

    write_atomic(path, lambda f: np.savez_compressed(f, **arrays), binary=True)


def _write_csv(path, header: list[str], records: list[list]) -> None:
    def write(f):
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(records)
    write_atomic(path, write)


def write_csv_atomic(path: str | os.PathLike, rows: Mapping[str, Summary]) -> None:
    """Write ``metrics.csv``: columns ``method, metric, mean, std, n``, one row per method × metric
    (SR and CSR in percent, as summarised; NaN written as ``nan``); entries that are not
    ``{mean, std, n}`` summaries (e.g. per-block counts) stay in metrics.json only."""
    if not isinstance(rows, Mapping):
        raise ValueError("rows: expected a dict method -> summary")
    records = [[method, metric, s["mean"], s["std"], s["n"]]
               for method, summary in rows.items() for metric, s in summary.items()
               if isinstance(s, Mapping) and "mean" in s]
    _write_csv(path, ["method", "metric", "mean", "std", "n"], records)


def write_trials_csv_atomic(path: str | os.PathLike, per_trial: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
    """Write per-trial metrics: columns ``method, trial, <metric>...``, one row per method × trial.

    ``per_trial``: ``{method: metrics.compute(record)}``; every metric of a method must be ``[N]``
    with the same N. Metric columns are the union over methods in first-seen order (empty where a
    method lacks one); SR and CSR stay 0..1 shares here.
    """
    if not isinstance(per_trial, Mapping):
        raise ValueError("per_trial: expected a dict method -> {metric: [N] tensor}")
    names = list(dict.fromkeys(k for values in per_trial.values() for k in values))
    records = []
    for method, values in per_trial.items():
        sizes = {tuple(v.shape) for v in values.values()}
        if len(sizes) != 1 or len(next(iter(sizes))) != 1:
            raise ValueError(f"per_trial[{method!r}]: metric shapes {sorted(sizes)}; accepted: one common [N]")
        columns = [values[k].detach().cpu().tolist() if k in values else None for k in names]
        (n,) = sizes.pop()
        for i in range(n):
            records.append([method, i] + ["" if c is None else c[i] for c in columns])
    _write_csv(path, ["method", "trial"] + names, records)


def _check(name: str, t, shape: tuple) -> torch.Tensor:
    if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape:
        got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"{name}: got {got}; accepted: a tensor of shape {list(shape)}")
    return t.detach().cpu().double().numpy()


def plot_trajectories(path_png: str | os.PathLike, pos: Mapping[str, torch.Tensor], goal: torch.Tensor,
                      obstacle_centres: torch.Tensor, obstacle_radii: torch.Tensor, start: torch.Tensor,
                      margin: float = 0.0, max_trials: int = 6, title: str | None = None,
                      floor: float | None = 0.0, obstacle_half_extents: torch.Tensor | None = None):
    """Plot trajectories to a PNG: per method a top view (x–y) and a side view (x–z); returns the
    matplotlib ``Figure``.

    pos: ``{method: [T+1, N, 3]}`` positions (m); T may differ between methods, N may not.
    goal, start: ``[N, 3]`` (m). obstacle_centres ``[N, 3]`` or ``[N, K, 3]`` (m) and
    obstacle_radii ``[N]`` or ``[N, K]`` (m): K spheres per trial, each drawn as its true outline
    (solid) and, when ``margin > 0``, the outline grown by the safety margin (dashed).
    obstacle_half_extents ``[N, 3]`` or ``[N, K, 3]`` (m): the obstacles are axis-aligned boxes
    instead (drawn as rectangles; the margin outline is the box grown by ``margin``, with rounded
    corners; ``obstacle_radii`` is then not drawn). floor: the height (m) of the arena floor,
    drawn in the side views (``None``: no floor). Trial i keeps one colour in every panel. Only the
    first ``max_trials`` trials are drawn, and the title says how many of how many. Uses
    matplotlib's Agg canvas (no global backend change).
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D
        from matplotlib.colors import to_rgba
        from matplotlib.patches import Circle, FancyBboxPatch, Patch, Rectangle
    except ImportError as err:
        raise ImportError("plot_trajectories needs matplotlib: pip install 'bundlewarp[plot]'") from err
    if not isinstance(pos, Mapping) or not pos:
        raise ValueError("pos: expected a non-empty dict method -> [T+1, N, 3] tensor")
    n = goal.shape[0] if isinstance(goal, torch.Tensor) and goal.ndim == 2 else -1
    if n < 1:
        raise ValueError(f"goal: got {tuple(getattr(goal, 'shape', ()))}; accepted: [N, 3] with N >= 1")
    paths = {}
    for method, p in pos.items():
        if not isinstance(p, torch.Tensor) or p.ndim != 3 or tuple(p.shape[1:]) != (n, 3):
            raise ValueError(f"pos[{method!r}]: got {tuple(getattr(p, 'shape', ()))}; accepted: [T+1, {n}, 3] (N from goal)")
        paths[method] = p.detach().cpu().double().numpy()
    goal = _check("goal", goal, (n, 3))
    start = _check("start", start, (n, 3))
    k = obstacle_centres.shape[1] if isinstance(obstacle_centres, torch.Tensor) and obstacle_centres.ndim == 3 else 0
    centres = _check("obstacle_centres", obstacle_centres, (n, k, 3) if k else (n, 3)).reshape(n, -1, 3)
    radii = _check("obstacle_radii", obstacle_radii, (n, k) if k else (n,)).reshape(n, -1)
    halves = None if obstacle_half_extents is None else _check(
        "obstacle_half_extents", obstacle_half_extents, (n, k, 3) if k else (n, 3)).reshape(n, -1, 3)
    if not isinstance(max_trials, int) or max_trials < 1:
        raise ValueError(f"max_trials: got {max_trials!r}; accepted: an int >= 1")
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"margin: got {margin!r}; accepted: a finite number >= 0 (m)")
    if floor is not None and not math.isfinite(floor):
        raise ValueError(f"floor: got {floor!r}; accepted: a finite height (m) or None")

    shown = min(n, max_trials)
    colours = [f"C{i % 10}" for i in range(shown)]
    fig = Figure(figsize=(11, 4.6 * len(paths)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(paths), 2, squeeze=False)
    for row, (method, p) in zip(axes, paths.items()):
        for ax, (j, view) in zip(row, [(1, "top view (x–y)"), (2, "side view (x–z)")]):
            for i, c in enumerate(colours):
                for o, (centre, radius) in enumerate(zip(centres[i], radii[i])):
                    if halves is None:
                        ax.add_patch(Circle((centre[0], centre[j]), radius, facecolor=to_rgba(c, 0.2),
                                            edgecolor=c, linewidth=1.2))
                        if margin > 0:
                            ax.add_patch(Circle((centre[0], centre[j]), radius + margin, fill=False,
                                                edgecolor=c, linestyle="--", linewidth=1.0))
                        continue
                    hx, hy = halves[i, o, 0], halves[i, o, j]
                    corner = (centre[0] - hx, centre[j] - hy)
                    ax.add_patch(Rectangle(corner, 2 * hx, 2 * hy, facecolor=to_rgba(c, 0.2), edgecolor=c,
                                           linewidth=1.2))
                    if margin > 0:  # the box grown by the margin: its projection is a rounded rectangle
                        ax.add_patch(FancyBboxPatch(corner, 2 * hx, 2 * hy, boxstyle=f"round,pad={margin}",
                                                    fill=False, edgecolor=c, linestyle="--", linewidth=1.0))
                ax.plot(p[:, i, 0], p[:, i, j], color=c, linewidth=1.6)
                ax.plot(start[i, 0], start[i, j], "o", color=c, markeredgecolor="k", markersize=7)
                ax.plot(goal[i, 0], goal[i, j], "*", color=c, markeredgecolor="k", markersize=13)
            if j == 2 and floor is not None:
                ax.axhline(floor, color="0.25", linewidth=2.0)
                ax.axhspan(floor - 0.05, floor, facecolor="none", edgecolor="0.5", hatch="///", linewidth=0)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)" if j == 1 else "z (m)")
            ax.set_title(f"{method} — {view}")
            ax.grid(True, alpha=0.3)
    handles = [Line2D([], [], color="0.3", linewidth=1.6, label="trajectory"),
               Line2D([], [], marker="o", color="0.6", markeredgecolor="k", linestyle="", label="start"),
               Line2D([], [], marker="*", color="0.6", markeredgecolor="k", markersize=12, linestyle="",
                      label="goal"),
               Patch(facecolor=to_rgba("0.3", 0.2), edgecolor="0.3",
                     label="obstacle (box)" if halves is not None else "obstacle")]
    if margin > 0:
        handles.append(Line2D([], [], color="0.3", linestyle="--", label=f"obstacle + {margin:g} m margin"))
    if floor is not None:
        handles.append(Line2D([], [], color="0.25", linewidth=2.0, label=f"floor (z = {floor:g} m)"))
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
    drawn = f"{'all' if shown == n else f'the first {shown} of'} {n} trials drawn, one colour per trial"
    fig.suptitle(f"{title}\n{drawn}" if title else f"Trajectories ({drawn})")
    write_atomic(path_png, lambda f: fig.savefig(f, format="png", dpi=110), binary=True)
    return fig


def _mark_events(ax, ev: Mapping, h, dt: float, max_trials: int) -> None:
    """Detection markers and the fallback share on one margins panel (see :func:`plot_margins`)."""
    import numpy as np

    detect = ev.get("detect")
    if detect is not None:
        d = detect.detach().cpu().double().numpy()[:max_trials]
        for i, td in enumerate(d):
            if np.isfinite(td):
                k = min(int(round(td / dt)), h.shape[0] - 1)
                ax.plot(td, h[k, i], marker="v", color="C3", markersize=7, linestyle="",
                        label="fault detected" if i == int(np.argmax(np.isfinite(d))) else None)
    fb = ev.get("fallback")
    if fb is not None and bool(fb.any()):
        share = fb.float().mean(dim=1).cpu().numpy()
        twin = ax.twinx()
        tt = dt * (1 + np.arange(share.shape[0]))
        twin.fill_between(tt, 0.0, share, step="pre", color="C1", alpha=0.25, label="share in fallback")
        twin.set_ylim(0.0, 1.0)
        twin.set_ylabel("share in fallback")
        twin.legend(loc="lower right", frameon=False)


def _unit_groups(units: Sequence[str], names: Sequence[str]) -> list[tuple[str, list[int], str]]:
    """``[(unit, constraint indices, label)]`` in first-seen order of the units."""
    groups: dict[str, list[int]] = {}
    for i, unit in enumerate(units):
        groups.setdefault(unit, []).append(i)
    out = []
    for unit, rows in groups.items():
        picked = [names[i] for i in rows]
        label = ", ".join(picked) if len(picked) <= 3 else f"{picked[0]} … {picked[-1]} ({len(picked)} constraints)"
        out.append((unit, rows, label))
    return out


def plot_margins(path_png: str | os.PathLike, margins: Mapping[str, torch.Tensor], dt: float,
                 max_trials: int = 12, title: str | None = None, events: Mapping[str, Mapping] | None = None,
                 units: Sequence[str] | None = None, names: Sequence[str] | None = None):
    """Plot the true safety margins over time to a PNG, one row of panels per method and one panel
    per unit, so metres, radians, °C, mol/L or Hz never share an axis; returns the ``Figure``.

    margins: ``{method: [T+1, N, c]}`` true margins per constraint (or ``[T+1, N]``: one already
    reduced), safe when ``>= 0``; units: the unit of each of the c constraints (default: one
    unnamed unit); names: their names (for the panel titles). A panel draws, for the constraints of
    its unit, the smallest margin per step: the first ``max_trials`` trials thin, the minimum over
    all trials thick, the boundary ``h = 0`` dashed. dt: seconds per step.
    events: ``{method: {"detect": [N] s (NaN: none), "fallback": [T, N] bool}}`` (optional, per
    method): a marker on each drawn trial's curve at its first fault detection, and the share of
    all trials in fallback shaded against the right axis (0..1).
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError("plot_margins needs matplotlib: pip install 'bundlewarp[plot]'") from err
    if not isinstance(margins, Mapping) or not margins:
        raise ValueError("margins: expected a non-empty dict method -> [T+1, N, c] tensor")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: got {dt!r}; accepted: a finite number > 0 (s)")
    series = {}
    for method, h in margins.items():
        if not isinstance(h, torch.Tensor) or h.ndim not in (2, 3):
            raise ValueError(f"margins[{method!r}]: got {tuple(getattr(h, 'shape', ()))}; accepted: [T+1, N, c] "
                             "or [T+1, N]")
        series[method] = (h if h.ndim == 3 else h[..., None]).detach().cpu().double().numpy()
    widths = {h.shape[2] for h in series.values()}
    if len(widths) != 1:
        raise ValueError(f"margins: constraint counts {sorted(widths)} differ between methods; accepted: one c")
    (c,) = widths
    units = ("",) * c if units is None else tuple(units)
    names = tuple(f"h{i}" for i in range(c)) if names is None else tuple(names)
    if len(units) != c or len(names) != c:
        raise ValueError(f"units, names: got {len(units)} units and {len(names)} names for {c} constraints; "
                         "accepted: one each")
    groups = _unit_groups(units, names)
    fig = Figure(figsize=(10 if len(groups) == 1 else 6.5 * len(groups), 2.8 * len(series)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(series), len(groups), squeeze=False)
    for row, (method, hall) in zip(axes, series.items()):
        for ax, (unit, rows, label) in zip(row, groups):
            h = hall[:, :, rows].min(axis=2)
            t = dt * torch.arange(h.shape[0]).numpy()
            ax.plot(t, h[:, :max_trials], linewidth=0.8, alpha=0.6)
            ax.plot(t, h.min(axis=1), color="k", linewidth=1.8, label="min over trials")
            ev = (events or {}).get(method)
            if ev is not None:
                _mark_events(ax, ev, h, dt, max_trials)
            ax.axhline(0.0, color="r", linestyle="--", linewidth=1.0, label="h = 0 (boundary)")
            ax.set_title(f"{method}: smallest margin of {label}, {h.shape[1]} trials", fontsize=10)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"h ({unit})" if unit else "h")
            ax.grid(True, alpha=0.3)
            ax.legend(loc="upper right", frameon=False, fontsize=8)
    if title:
        fig.suptitle(title)
    write_atomic(path_png, lambda f: fig.savefig(f, format="png", dpi=110), binary=True)
    return fig
