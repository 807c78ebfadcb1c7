"""Tables across seeds: each method's metric as the mean over runs (one run per seed) with a 95 %
confidence interval, ``mean ± t₀.₉₇₅,ₖ₋₁ · s/√k`` over the k per-run means (Student t; s the sample
standard deviation of the run means). Reads the ``metrics.json`` that ``bundlewarp run`` writes."""

from __future__ import annotations

import json
import math
import os
from typing import Sequence

__all__ = ["T975", "seed_interval", "load_runs", "seed_table"]

#: Two-sided 95 % Student t quantiles t₀.₉₇₅ by degrees of freedom (1..30); 1.96 beyond.
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)

DEFAULT_METRICS = ("SR", "CSR", "MMC", "ACM", "CS")


def seed_interval(values: Sequence[float]) -> tuple[float, float, int]:
    """``(mean, half-width, k)`` of the 95 % interval over the finite ``values``; the half-width is
    NaN with fewer than two values, the mean NaN with none."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    k = len(v)
    if k == 0:
        return math.nan, math.nan, 0
    mean = sum(v) / k
    if k < 2:
        return mean, math.nan, 1
    sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (k - 1))
    t = T975[k - 2] if k - 1 <= len(T975) else 1.96
    return mean, t * sd / math.sqrt(k), k


def load_runs(run_dirs: Sequence[str]) -> tuple[str, list[dict]]:
    """``(scene, [metrics.json of each run])``; every run must be of the same scene."""
    if not run_dirs:
        raise ValueError("run_dirs: empty; accepted: one or more `bundlewarp run` folders")
    scenes, runs = set(), []
    for d in run_dirs:
        path = os.path.join(d, "metrics.json")
        if not os.path.isfile(path):
            raise ValueError(f"run_dirs: {d!r} has no metrics.json (not a finished `bundlewarp run` folder)")
        with open(os.path.join(d, "config.json")) as f:
            scenes.add(json.load(f)["scene"])
        with open(path) as f:
            runs.append(json.load(f))
    if len(scenes) != 1:
        raise ValueError(f"run_dirs: runs of several scenes {sorted(scenes)}; accepted: one scene per table")
    return scenes.pop(), runs


def seed_table(run_dirs: Sequence[str], metrics: Sequence[str] = DEFAULT_METRICS) -> str:
    """A markdown table: one row per method found in any run (in first-seen order), one column per
    metric, ``mean ± half-width`` over the runs that have it (``k`` runs: the last column)."""
    from ..metrics import METRICS

    unknown = [m for m in metrics if m not in METRICS]
    if unknown or not metrics:
        raise ValueError(f"metrics: got {list(metrics)}; accepted: one or more of {list(METRICS)}")
    scene, runs = load_runs(run_dirs)
    methods = list(dict.fromkeys(m for r in runs for m in r))
    head = "| method | " + " | ".join(metrics) + " | runs |"
    lines = [f"{scene}: mean ± 95 % CI over runs (seeds)", "", head, "|" + "---|" * (len(metrics) + 2)]
    for m in methods:
        cells, ks = [], set()
        for name in metrics:
            mean, hw, k = seed_interval([r[m][name]["mean"] for r in runs if m in r and name in r[m]])
            ks.add(k)
            digits = 1 if name in ("SR", "CSR") else 3
            cells.append(f"{mean:.{digits}f} ± {hw:.{digits}f}" if math.isfinite(hw) else f"{mean:.{digits}f}")
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {max(ks)} |")
    return "\n".join(lines)
