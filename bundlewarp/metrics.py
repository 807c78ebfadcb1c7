"""The paper's nine evaluation metrics (appendix "Performance Metrics Details"), computed per trial
on the TRUE state of a rollout, and their summary over trials. This module owns every metric.

A rollout record is a dict of torch tensors (T control steps, N trials):

- ``"pos"``  ``[T+1, N, p]`` positions the goal refers to (m), ``pos[0]`` the start.
- ``"goal"`` ``[N, p]`` goal positions (m).
- ``"h"``    ``[T+1, N, c]`` true constraint margins, safe when ``>= 0`` (m or rad), ``h[t]`` at ``pos[t]``.
- ``"u"``    ``[T, N, m]`` applied controls; ``u[t]`` drives ``pos[t] -> pos[t+1]``.
- ``"u_min"``, ``"u_max"`` ``[m]`` or ``[N, m]`` control bounds, ``u_max > u_min``.
- ``"success"`` ``[N]`` bool: the scene's protocol criteria (e.g. goal reached with attitude).
- ``"goal_tolerance"`` scalar (m): the goal ball used by GRS.

Other keys (``"dt"``, ``"x"``, ...) are ignored. Conventions, stated once:

- Safety is judged on the states the controller produced, ``t = 1..T`` (``h[1:]``), as in the
  paper's ``t ∈ {1, …, T}``; ``h[0]`` (the sampled start) is not scored. With several
  constraints, the margin at a step is the smallest one, ``min_c h[t, :, c]``.
- A NaN margin (a diverged simulation) counts as a violation.
- Controls are normalised per channel, ``ũ = (u − u_min) / (u_max − u_min)`` (in ``[0, 1]`` when
  ``u`` respects the bounds; not clipped, so a bound violation shows), so that ACM and CS compare
  across scenes. ``‖ũ‖`` lies in ``[0, √m]``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

__all__ = ["METRICS", "PERCENT", "UNITS", "MONITOR_METRICS", "compute", "monitor_metrics", "summarize"]

#: Metric names in table order.
METRICS = ("SR", "PL", "GRS", "FSE", "MMC", "AMC", "CSR", "ACM", "CS")
#: Metrics computed per trial as 0..1 shares and reported by :func:`summarize` in percent.
PERCENT = ("SR", "CSR")
#: Units of the summarised values (MMC and AMC carry the constraint's unit, m or rad; ACM and CS
#: are dimensionless).
UNITS = {"SR": "%", "PL": "m", "GRS": "steps", "FSE": "m", "MMC": "m|rad", "AMC": "m|rad",
         "CSR": "%", "ACM": "", "CS": ""}


def _tensor(record: Mapping, key: str) -> torch.Tensor:
    if key not in record:
        raise ValueError(f"record: missing key {key!r}; needed: pos, goal, h, u, u_min, u_max, success, goal_tolerance")
    value = record[key]
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"record[{key!r}]: expected a torch.Tensor, got {type(value).__name__}")
    return value


def _tolerance(record: Mapping) -> float:
    """``record["goal_tolerance"]`` as a float: a finite number >= 0 (m), Python or 1-element tensor."""
    value = record.get("goal_tolerance")
    try:
        if isinstance(value, (str, bytes, bool)):
            raise TypeError
        tol = float(value)
    except (TypeError, ValueError, RuntimeError):
        tol = float("nan")
    if not math.isfinite(tol) or tol < 0:
        raise ValueError(f"record['goal_tolerance']: got {value!r}; accepted: a finite scalar >= 0 (m)")
    return tol


def _shape_error(key: str, got: torch.Tensor, expected: str) -> ValueError:
    return ValueError(f"record[{key!r}]: shape {tuple(got.shape)}; accepted: {expected}")


def compute(record: Mapping) -> dict[str, torch.Tensor]:
    """Per-trial metrics of one rollout record (see the module docstring for its keys).

    Returns ``{name: [N] float32}`` for every name in :data:`METRICS`:

    - SR: 1 if ``success`` and every margin ``h[1:] >= 0``, else 0.
    - PL: path length ``Σ_t ‖pos[t+1] − pos[t]‖`` (m), the discrete ``∫‖ẋ‖dt``.
    - GRS: first step index ``t ∈ {0, …, T}`` with ``‖pos[t] − goal‖ <= goal_tolerance``
      (multiply by dt for seconds); **NaN where the goal ball is never reached**.
    - FSE: final error ``‖pos[T] − goal‖`` (m).
    - MMC: ``min_{t≥1} min_c h``; AMC: ``mean_{t≥1} min_c h`` (constraint units).
    - CSR: share of steps ``t = 1..T`` with every margin ``>= 0`` (0..1).
    - ACM: ``mean_t ‖ũ[t]‖`` over the T controls.
    - CS: ``mean_t ‖ũ[t+1] − ũ[t]‖`` over the T−1 changes; NaN when T = 1.
    """
    if not isinstance(record, Mapping):
        raise ValueError(f"record: expected a dict of tensors, got {type(record).__name__}")
    pos = _tensor(record, "pos").float()
    if pos.ndim != 3 or pos.shape[0] < 2 or pos.shape[1] < 1 or pos.shape[2] < 1:
        raise _shape_error("pos", pos, "[T+1, N, p] with T >= 1, N >= 1, p >= 1")
    steps, n, p = pos.shape[0] - 1, pos.shape[1], pos.shape[2]
    goal = _tensor(record, "goal").float()
    if goal.shape != (n, p):
        raise _shape_error("goal", goal, f"[N, p] = [{n}, {p}] matching pos")
    h = _tensor(record, "h").float()
    if h.ndim != 3 or h.shape[:2] != (steps + 1, n) or h.shape[2] < 1:
        raise _shape_error("h", h, f"[T+1, N, c] = [{steps + 1}, {n}, c >= 1] matching pos")
    u = _tensor(record, "u").float()
    if u.ndim != 3 or u.shape[:2] != (steps, n) or u.shape[2] < 1:
        raise _shape_error("u", u, f"[T, N, m] = [{steps}, {n}, m >= 1] (one control per step of pos)")
    m = u.shape[2]
    bounds = []
    for key in ("u_min", "u_max"):
        b = _tensor(record, key).float()
        if b.shape not in ((m,), (n, m)):
            raise _shape_error(key, b, f"[m] = [{m}] or [N, m] = [{n}, {m}] matching u")
        if not torch.isfinite(b).all():
            raise ValueError(f"record[{key!r}]: bounds must be finite")
        bounds.append(b)
    u_min, u_max = bounds
    if not (u_max > u_min).all():
        raise ValueError("record['u_max']: must exceed record['u_min'] in every channel")
    success = _tensor(record, "success")
    if success.shape != (n,) or success.dtype != torch.bool:
        raise ValueError(f"record['success']: shape {tuple(success.shape)}, dtype {success.dtype}; "
                         f"accepted: [N] = [{n}] torch.bool")
    tol = _tolerance(record)

    margin = h[1:].amin(dim=2)                       # [T, N], worst constraint per step
    safe = margin >= 0                               # NaN -> unsafe
    dist = torch.linalg.vector_norm(pos - goal, dim=2)   # [T+1, N]
    reached = dist <= tol
    first = torch.argmax(reached.to(torch.uint8), dim=0)  # first True (0 if none)
    u_norm = (u - u_min) / (u_max - u_min)            # [T, N, m]
    nan = torch.tensor(float("nan"), device=pos.device)
    return {
        "SR": (success & safe.all(dim=0)).float(),
        "PL": torch.linalg.vector_norm(pos[1:] - pos[:-1], dim=2).sum(dim=0),
        "GRS": torch.where(reached.any(dim=0), first.float(), nan),
        "FSE": dist[-1],
        "MMC": margin.amin(dim=0),
        "AMC": margin.mean(dim=0),
        "CSR": safe.float().mean(dim=0),
        "ACM": torch.linalg.vector_norm(u_norm, dim=2).mean(dim=0),
        "CS": torch.linalg.vector_norm(u_norm[1:] - u_norm[:-1], dim=2).mean(dim=0),
    }


#: Per-trial fault-monitor and fallback metrics (:func:`monitor_metrics`), in trials.csv order.
MONITOR_METRICS = ("detect_time", "detect_block", "detect_latency", "false_alarm", "fallback_share")


def monitor_metrics(first_detection: torch.Tensor, onset: torch.Tensor, fallback: torch.Tensor,
                    dt: float) -> dict[str, torch.Tensor]:
    """Per-trial detection and degradation metrics of one rollout.

    Args:
        first_detection: ``[N, B]`` int, the step at which the monitor first flagged each sensor
            block (its reading at time ``step·dt``), −1 where never.
        onset: ``[N, B]`` seconds from which a fault acts on each block, ``inf`` where none ever
            does (0: from the start, e.g. extra noise or a delay).
        fallback: ``[T, N]`` bool, the steps on which the scene's fallback action was applied.
        dt: seconds per step (> 0).

    Returns ``{name: [N] float32}`` for :data:`MONITOR_METRICS`:

    - detect_time: first detection over the blocks (s); NaN where nothing was flagged.
    - detect_block: the block flagged first (index into ``sensors.blocks``; the lowest index on a
      tie); −1 where none.
    - detect_latency: detect_time minus the first onset over the blocks (s), for a world with a
      fault and no false alarm; NaN otherwise.
    - false_alarm: 1 where some block was flagged before any fault acted on it (a flag on a
      block no fault ever strikes counts, at any time), else 0.
    - fallback_share: share of the T steps in fallback (0..1).
    """
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: got {dt!r}; accepted: a finite number > 0 (s)")
    if first_detection.ndim != 2 or onset.shape != first_detection.shape:
        raise ValueError(f"first_detection, onset: shapes {tuple(first_detection.shape)}, {tuple(onset.shape)}; "
                         "accepted: both [N, B]")
    n = first_detection.shape[0]
    if fallback.ndim != 2 or fallback.shape[1] != n or fallback.dtype != torch.bool:
        raise ValueError(f"fallback: got {fallback.dtype} {tuple(fallback.shape)}; accepted: [T, N={n}] torch.bool")
    flagged = first_detection >= 0
    t_flag = torch.where(flagged, first_detection.double() * dt, torch.full_like(onset, math.inf, dtype=torch.float64))
    first = t_flag.min(dim=1)
    any_flag = flagged.any(dim=1)
    nan = torch.full((n,), math.nan, dtype=torch.float64)
    false = (flagged & (t_flag < onset.double() - 1e-9 * dt)).any(dim=1)
    start = onset.double().min(dim=1).values
    latency = torch.where(any_flag & ~false & torch.isfinite(start), first.values - start, nan)
    return {
        "detect_time": torch.where(any_flag, first.values, nan).float(),
        "detect_block": torch.where(any_flag, first.indices, torch.full_like(first.indices, -1)).float(),
        "detect_latency": latency.float(),
        "false_alarm": false.float(),
        "fallback_share": fallback.float().mean(dim=0),
    }


def summarize(per_trial: Mapping[str, torch.Tensor]) -> dict[str, dict[str, float]]:
    """Mean and sample standard deviation (ddof 1) of each per-trial metric ``[N]``, ignoring NaN.

    Returns ``{name: {"mean", "std", "n"}}`` in the input's order; ``n`` counts the non-NaN trials
    (for GRS: the trials that reached the goal). ``mean`` is NaN when ``n = 0``, ``std`` when
    ``n < 2``. Names in :data:`PERCENT` (SR, CSR) are reported in percent.
    """
    if not isinstance(per_trial, Mapping):
        raise ValueError(f"per_trial: expected a dict name -> [N] tensor, got {type(per_trial).__name__}")
    out = {}
    for name, values in per_trial.items():
        if not isinstance(values, torch.Tensor) or values.ndim != 1:
            got = tuple(values.shape) if isinstance(values, torch.Tensor) else type(values).__name__
            raise ValueError(f"per_trial[{name!r}]: got {got}; accepted: a 1-D tensor [N]")
        v = values.detach().double()
        v = v[~torch.isnan(v)]
        scale = 100.0 if name in PERCENT else 1.0
        count = v.numel()
        mean = v.mean().item() * scale if count else float("nan")
        std = v.std(correction=1).item() * scale if count >= 2 else float("nan")
        out[name] = {"mean": mean, "std": std, "n": count}
    return out
