"""The paper's experiments as data: which runs each needs and how its tables and figures are built
from their folders; ``REPORT.md`` with every table (also CSV) and figure (PNG), and what each
run cost.

Every run is an ordinary :func:`bundlewarp.experiments.runner.run` in ``root``, executed by
:func:`bundlewarp.experiments.sweep.execute` (``local``: in this process or ``jobs`` worker
processes; ``ray``: as Ray tasks): a finished run folder is reused, an interrupted one resumes, and
runs sharing data and models train them once.

An :class:`Experiment` names its runs for a :class:`Plan` (scale, scenes, seeds, trials) and
builds a :class:`Section` (markdown, tables, figures) from ``{run: metrics}``. Intervals are 95 %
Student-t over seeds (:func:`bundlewarp.experiments.compare.seed_interval`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

from . import report
from .compare import seed_interval
from .methods import METHODS
from .runner import RunConfig
from .sweep import Metrics, Results, execute, finished, run_cost, run_key

__all__ = ["Plan", "Section", "Experiment", "EXPERIMENTS", "TRIALS", "plan_runs", "execute", "run_command", "policy_curves",
           "cost_section",
           "write_report", "reproduce", "reproduce_report"]

#: Trials per run (one run per seed) by scale: ``paper`` is the paper's protocol (500 worm, 400 Franka,
#: 300 quadrotor, 1000 per process scene); ``quick`` fewer, sized for a 2-core machine.
TRIALS = {
    "quick": {"grid": 50, "reactor": 50, "building": 50, "quadrotor": 8, "franka": 8, "worm": 4},
    "paper": {"grid": 1000, "reactor": 1000, "building": 1000, "quadrotor": 300, "franka": 400, "worm": 500},
}
#: Seeds by scale when ``--seeds`` is not given (the paper: 10).
SEEDS = {"quick": 2, "paper": 10}
#: Horizon (steps) by scale where the protocol's is not used (``None``: the protocol's).
HORIZON = {"quick": {"quadrotor": 1500}, "paper": {}}
#: Methods that are structure variants (their own experiments), not part of the main comparison.
VARIANT_METHODS = ("mcbf-fixedfiber", "mcbf-simpleconn")
#: The ablation table's columns: the paper's names for our registry's recipes.
ABLATIONS = {"Full model": "mcbf", "w/o bundle": "mcbf-mse", "w/o mCBF": "mcbf-nofilter",
             "w/o Lie group": "mcbf-nolie", "w/o monitor": "mcbf-nomon"}
NOISE_LEVELS = (0.1, 0.2, 0.3)
#: The paper's uncertainty patterns (its appendix table) as fault specs (``bundlewarp.sensors``).
PATTERNS = {"Gaussian (σ=0.1)": "gaussian:0.1", "Gaussian (σ=0.3)": "gaussian:0.3", "Fixed bias (0.2)": "bias:0.2",
            "Time-varying bias (0.2)": "drift:0.2", "50 ms delay": "delay:0.05", "100 ms delay": "delay:0.1",
            "Sensor failure": "failure:random"}
METRIC_COLUMNS = ("SR", "CSR", "MMC", "ACM", "CS")
UNITS = {"SR": "%", "CSR": "%", "MMC": "constraint unit", "ACM": "normalised", "CS": "normalised"}


@dataclass(frozen=True)
class Plan:
    """What to reproduce: ``scale`` (``quick``/``paper``), ``scenes``, ``seeds`` (runs per cell,
    seeds 0..seeds-1), ``trials`` (per run; ``None``: :data:`TRIALS`), ``horizon`` (steps;
    ``None``: :data:`HORIZON`, else the protocol's), ``methods`` (``None``: every registry
    method that applies), ``policy_curves`` (``bundlewarp train-policy`` learning-curve CSVs
    for the convergence section's policy return)."""

    scale: str = "quick"
    scenes: tuple[str, ...] = ("grid", "reactor", "building")
    seeds: int = 2
    trials: int | None = None
    horizon: int | None = None
    methods: tuple[str, ...] | None = None
    policy_curves: tuple[str, ...] = ()

    def __post_init__(self):
        if self.scale not in TRIALS:
            raise ValueError(f"scale: got {self.scale!r}; accepted: {sorted(TRIALS)}")
        unknown = [s for s in self.scenes if s not in TRIALS[self.scale]]
        if unknown or not self.scenes:
            raise ValueError(f"scenes: got {list(self.scenes)}; accepted: one or more of {sorted(TRIALS[self.scale])}")
        if self.seeds < 1:
            raise ValueError(f"seeds: got {self.seeds}; accepted: >= 1")
        if self.trials is not None and self.trials < 1:
            raise ValueError(f"trials: got {self.trials}; accepted: >= 1 or None")
        if self.methods is not None:
            bad = [m for m in self.methods if m not in METHODS]
            if bad or not self.methods:
                raise ValueError(f"methods: got {list(self.methods)}; accepted: one or more of {sorted(METHODS)}")
        missing = [p for p in self.policy_curves if not os.path.isfile(p)]
        if missing:
            raise ValueError(f"policy_curves: {missing} not found; accepted: existing learning_curve.csv files")

    def config(self, scene: str, seed: int, methods: Sequence[str], min_trials: int = 1, **kw) -> RunConfig:
        """The run of ``methods`` on ``scene`` at ``seed`` with at least ``min_trials`` trials
        (``kw``: more :class:`RunConfig` fields)."""
        horizon = self.horizon if self.horizon is not None else HORIZON[self.scale].get(scene)
        trials = max(self.trials if self.trials is not None else TRIALS[self.scale][scene], min_trials)
        return RunConfig(scene=scene, methods=tuple(methods), trials=trials, seed=seed, scale=self.scale,
                         horizon=horizon, **kw)

    def methods_for(self, scene: str, names: Sequence[str] | None = None) -> tuple[str, ...]:
        """``names`` (default every registry method but the variants and those whose policy is a
        trained checkpoint, :attr:`~bundlewarp.experiments.methods.Method.needs_checkpoint`: a sweep
        trains no policy), restricted to
        the plan's ``methods`` and to those that apply to ``scene``."""
        names = [m for m in METHODS if m not in VARIANT_METHODS and not METHODS[m].needs_checkpoint] \
            if names is None else list(names)
        keep = [m for m in names if (self.methods is None or m in self.methods) and METHODS[m].applies_to(scene)]
        return tuple(keep)


@dataclass
class Section:
    """One experiment's part of the report: ``text`` (markdown), ``tables`` (name -> (header,
    rows)), ``figures`` ((file name, caption)), written under the report folder."""

    title: str
    text: str = ""
    tables: dict[str, tuple[list[str], list[list]]] = field(default_factory=dict)
    figures: list[tuple[str, str]] = field(default_factory=list)


@dataclass(frozen=True)
class Experiment:
    """A name, the runs it needs for a plan, and how its section is built from the finished runs
    (:data:`Results`) into the report folder ``out``."""

    name: str
    title: str
    runs: Callable[[Plan], list[RunConfig]]
    build: Callable[[Plan, "Results", str], Section]


def plan_runs(experiments: Sequence[Experiment], plan: Plan) -> list[RunConfig]:
    """Every run the experiments need, one per folder: runs differing only in methods merged
    (methods in first-seen order)."""
    merged: dict[str, RunConfig] = {}
    for exp in experiments:
        for cfg in exp.runs(plan):
            key = run_key(cfg)
            if key in merged:
                old = merged[key]
                cfg = dataclasses.replace(old, methods=tuple(dict.fromkeys(old.methods + cfg.methods)))
            merged[key] = cfg
    return list(merged.values())


def run_command(cfg: RunConfig, root: str) -> str:
    """The ``bundlewarp run`` command line that makes the run ``cfg`` in ``root``."""
    parts = ["bundlewarp run", cfg.scene, f"--scale {cfg.scale}", f"--trials {cfg.trials}", f"--seed {cfg.seed}",
             f"--method {','.join(cfg.methods)}"]
    parts += [f"--fault {f}" for f in cfg.faults]
    if cfg.horizon is not None:
        parts.append(f"--horizon {cfg.horizon}")
    if cfg.noise_scale != 1.0:
        parts.append(f"--noise-scale {cfg.noise_scale:g}")
    if cfg.learning != "fd":
        parts.append(f"--learning {cfg.learning}")
    unsupported = {k: v for k, v in (("alpha1", cfg.alpha1), ("alpha2", cfg.alpha2), ("nominal", cfg.nominal),
                                     ("policy_checkpoint", cfg.policy_checkpoint)) if v is not None}
    if unsupported or cfg.scene_params or not cfg.control_affine or cfg.device != "cpu":
        raise ValueError(f"cfg: fields with no place in this command line: {unsupported or cfg.scene_params}")
    return " ".join(parts + [f"--out {root}"])


def finished_runs(configs: Sequence[RunConfig], root: str) -> Results:
    """The finished run folders in ``root`` for ``configs`` whatever code made them: a folder whose
    ``config.json`` is the config (methods and code aside) and whose ``metrics.json`` holds every
    method asked; the newest such folder per config. For a report from what a cut-short sweep (or
    an earlier code version) left; its own runs are found by :func:`execute`."""
    wanted = {run_key(c): c for c in configs}
    found: dict[str, tuple[float, str, Metrics]] = {}
    for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        path = os.path.join(root, name, "config.json")
        if not os.path.isfile(path):
            continue
        with open(path) as f:
            saved = json.load(f)
        fields = {k: saved[k] for k in saved if k in {f.name for f in dataclasses.fields(RunConfig)}}
        try:
            key = run_key(RunConfig(**{**fields, "methods": tuple(fields.get("methods", ())),
                                       "faults": tuple(fields.get("faults", ()))}))
        except TypeError:  # a folder of another code version with other fields
            continue
        done = finished(os.path.join(root, name), wanted[key].methods) if key in wanted else None
        stamp = os.path.getmtime(os.path.join(root, name, "metrics.json")) if done is not None else 0.0
        if done is not None and stamp >= found.get(key, (-1.0,))[0]:
            found[key] = (stamp, os.path.join(root, name), done)
    return {k: (folder, m) for k, (_, folder, m) in found.items()}


# -- table helpers -----------------------------------------------------------------------------

def _cell(values: Sequence[float], digits: int) -> tuple[str, float, float, int]:
    mean, hw, k = seed_interval(values)
    text = "–" if k == 0 else (f"{mean:.{digits}f} ± {hw:.{digits}f}" if math.isfinite(hw) else f"{mean:.{digits}f}")
    return text, mean, hw, k


def _digits(metric: str) -> int:
    return 1 if metric in ("SR", "CSR") else 3


def _values(runs: Sequence[Metrics], method: str, metric: str) -> list[float]:
    return [r[method][metric]["mean"] for r in runs if method in r and metric in r[method]]


def metric_table(rows: Sequence[tuple[str, Sequence[Metrics], str]], metrics: Sequence[str] = METRIC_COLUMNS,
                 label: str = "method") -> tuple[list[str], list[list]]:
    """``(header, rows)``: one row per ``(label, runs of its seeds, method)``, each metric as
    ``mean ± 95 % half-width`` over the runs; ``k``: seeds."""
    header = [label, *metrics, "seeds"]
    out = []
    for name, runs, method in rows:
        cells = [_cell(_values(runs, method, m), _digits(m)) for m in metrics]
        out.append([name, *(c[0] for c in cells), max(c[3] for c in cells)])
    return header, out


def seed_results(results: Results, plan: Plan, scene: str, methods: Sequence[str] = (), **kw) -> list[tuple[str, Metrics]]:
    """The finished ``(folder, metrics)`` of ``scene``'s run at each seed of the plan (``kw``: the
    runs' other :class:`RunConfig` fields, e.g. ``faults``)."""
    keys = [run_key(plan.config(scene, s, methods, **kw)) for s in range(plan.seeds)]
    return [results[k] for k in keys if k in results]


def _seed_runs(results: Results, plan: Plan, scene: str, methods: Sequence[str] = (), **kw) -> list[Metrics]:
    return [m for _, m in seed_results(results, plan, scene, methods, **kw)]


def _markdown(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def panels(rows: int, cols: int, size: tuple[float, float]):
    """``(figure, axes [rows][cols])``: a matplotlib figure (Agg) of ``size`` inches."""
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError("reproduce's figures need matplotlib: pip install 'bundlewarp[plot]'") from err
    fig = Figure(figsize=size)
    return fig, fig.subplots(rows, cols, squeeze=False)


def save_figure(fig, path: str) -> None:
    """Write a matplotlib figure to ``path`` (PNG) atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.tight_layout()
    report.write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110), binary=True)


# -- experiments -------------------------------------------------------------------------------

def _main_runs(plan: Plan) -> list[RunConfig]:
    return [plan.config(sc, s, plan.methods_for(sc)) for sc in plan.scenes for s in range(plan.seeds)]


def _bar_panel(ax, groups: Sequence[str], series: dict[str, list[tuple[float, float]]], ylabel: str) -> None:
    """Grouped bars: ``series`` name -> one (mean, half-width) per group."""
    import numpy as np

    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for i, (name, vals) in enumerate(series.items()):
        means = [v[0] for v in vals]
        errs = [v[1] if math.isfinite(v[1]) else 0.0 for v in vals]
        ax.bar(x + (i - (len(series) - 1) / 2) * width, means, width, yerr=errs, capsize=2, label=name)
    ax.set_xticks(x)
    ax.set_xticklabels(groups)
    ax.set_xlabel("scene")
    ax.set_ylabel(ylabel)


def _build_main(plan: Plan, results: Results, out: str) -> Section:
    sec = Section("Main comparison and ablations",
                  "Every registry method on every scene, the same starts, goals, parameters and noise "
                  "draws per seed. SR, CSR in %; MMC in the constraint's unit (m, rad, °C, %RH, Hz); "
                  "ACM and CS on controls normalised to [0, 1]. Mean ± 95 % Student-t interval over seeds. "
                  "Methods whose nominal is a trained SAC policy (`safe-rl`) are not run: the sweep trains no "
                  "policy.\n")
    fig, grid = panels(2, 1, (4 + 2.5 * len(plan.scenes), 6.5))
    axes = grid[:, 0]
    all_methods = list(dict.fromkeys(m for sc in plan.scenes for m in plan.methods_for(sc)))
    for metric, ax in zip(("SR", "CSR"), axes):
        series = {m: [] for m in all_methods}
        for sc in plan.scenes:
            runs = _seed_runs(results, plan, sc, plan.methods_for(sc))
            for m in all_methods:
                mean, hw, _ = seed_interval(_values(runs, m, metric))
                series[m].append((mean, hw))
        _bar_panel(ax, list(plan.scenes), series, f"{metric} (%)")
        ax.set_ylim(0, 105)
    axes[0].legend(fontsize=7, ncol=4, loc="lower left")
    axes[0].set_title(f"success (SR) and constraint satisfaction (CSR), 95 % CI over {plan.seeds} seeds")
    save_figure(fig, os.path.join(out, "main.png"))
    sec.figures.append(("main.png", "SR and CSR per method and scene (bars: mean, whiskers: 95 % CI over seeds)"))
    for sc in plan.scenes:
        methods = plan.methods_for(sc)
        runs = _seed_runs(results, plan, sc, methods)
        sec.tables[f"main-{sc}"] = metric_table([(m, runs, m) for m in methods])
        abl = [(label, runs, m) for label, m in ABLATIONS.items() if m in methods]
        if abl:
            sec.tables[f"ablation-{sc}"] = metric_table(abl, label="variant")
    return sec


def _noise_runs(plan: Plan) -> list[RunConfig]:
    return [plan.config(sc, s, plan.methods_for(sc), faults=(f"gaussian:{a:g}",))
            for sc in plan.scenes for s in range(plan.seeds) for a in NOISE_LEVELS]


def _build_noise(plan: Plan, results: Results, out: str) -> Section:
    sec = Section("Noise robustness",
                  "SR and CSR against extra Gaussian measurement noise of σ = 0.1, 0.2, 0.3 of each channel's "
                  "fiber scale (`--fault gaussian:σ`: σ times the channel's nominal radius bound, e.g. 3σ₀ on "
                  "a process sensor), every method; the noise is outside the certified fiber (the filter "
                  "is not told of it). Mean ± 95 % CI over seeds.\n")
    fig, axes = panels(2, len(plan.scenes), (3.6 * len(plan.scenes), 6.2))
    for j, sc in enumerate(plan.scenes):
        methods = plan.methods_for(sc)
        rows = []
        for m in methods:
            for r, metric in enumerate(("SR", "CSR")):
                pts = [seed_interval(_values(_seed_runs(results, plan, sc, methods, faults=(f"gaussian:{a:g}",)),
                                             m, metric)) for a in NOISE_LEVELS]
                axes[r][j].errorbar(NOISE_LEVELS, [p[0] for p in pts],
                                    yerr=[p[1] if math.isfinite(p[1]) else 0.0 for p in pts], marker="o",
                                    capsize=2, label=m)
                axes[r][j].set_xlabel("extra noise σ (fiber scales)")
                axes[r][j].set_ylabel(f"{metric} (%)")
            for a in NOISE_LEVELS:
                rows.append((f"{m} σ={a:g}", _seed_runs(results, plan, sc, methods, faults=(f"gaussian:{a:g}",)), m))
        axes[0][j].set_title(sc)
        sec.tables[f"noise-{sc}"] = metric_table(rows, ("SR", "CSR"), label="method, σ")
    axes[0][0].legend(fontsize=6)
    save_figure(fig, os.path.join(out, "noise.png"))
    sec.figures.append(("noise.png", "SR and CSR against the extra noise level (95 % CI over seeds)"))
    return sec


def _pattern_methods(plan: Plan, scene: str) -> tuple[str, ...]:
    return plan.methods_for(scene, ("mcbf", "cbf"))


def _pattern_runs(plan: Plan) -> list[RunConfig]:
    return [plan.config(sc, s, _pattern_methods(plan, sc), faults=(f,))
            for sc in plan.scenes for s in range(plan.seeds) for f in PATTERNS.values()]


def _build_patterns(plan: Plan, results: Results, out: str) -> Section:
    sec = Section("Uncertainty patterns",
                  "`mcbf` (ours) and `cbf` (blind) under each fault of the paper's uncertainty table, "
                  "sizes in fiber scales (`bundlewarp.sensors`: bias 0.2 = a constant 0.2 s_k offset, "
                  "time-varying = drifting from 0 to 0.2 s_k over the horizon; delays in seconds, rounded up "
                  "to whole sampling periods; failure: every channel stuck from a random time). "
                  "Mean ± 95 % CI over seeds.\n")
    for sc in plan.scenes:
        methods = _pattern_methods(plan, sc)
        rows = [(f"{label} {m}", _seed_runs(results, plan, sc, methods, faults=(spec,)), m)
                for label, spec in PATTERNS.items() for m in methods]
        sec.tables[f"patterns-{sc}"] = metric_table(rows, ("SR", "CSR", "ACM", "CS"), label="pattern, method")
    return sec


def _variant_methods(plan: Plan, scene: str) -> tuple[str, ...]:
    return plan.methods_for(scene, ("mcbf", "mcbf-fixedfiber", "mcbf-simpleconn", "mcbf-nolie"))


def _variant_runs(plan: Plan) -> list[RunConfig]:
    return [plan.config(sc, s, _variant_methods(plan, sc)) for sc in plan.scenes for s in range(plan.seeds)]


def _build_variants(plan: Plan, results: Results, out: str) -> Section:
    sec = Section("Bundle structure and geometric representations",
                  "Definitions in `bundlewarp/experiments/variants.py`. Fiber size: *adaptive* = the state's "
                  "certified radius δ(x) each step (`mcbf`); *fixed* = one constant radius per channel, the "
                  "operating region's largest (`mcbf-fixedfiber`). Connection: *complex* = the estimator's "
                  "state-dependent Kalman gain K(δ(x̂)) (`mcbf`); *simple* = one constant gain per channel, the "
                  "Kalman gain at δ̄ (`mcbf-simpleconn`). Geometric representation: *product "
                  "manifold* M × B(δ̄) = the fixed fiber (same recipe); *vector bundle* = δ(x) on a model "
                  "with no group action (`mcbf-nolie`); *principal bundle* = δ(x) with the fibers transported "
                  "by the scene's symmetry group (the invariant model, `mcbf`). Where a scene has no "
                  "symmetry (process scenes) the principal bundle is the vector bundle (same model, same "
                  "rows); where δ(x) = δ̄ fixed equals adaptive (and simple equals complex), elsewhere the fixed fiber is "
                  "the adaptive one's worst case (tests: `tests/test_reproduce.py`).\n")
    for sc in plan.scenes:
        methods = _variant_methods(plan, sc)
        runs = _seed_runs(results, plan, sc, methods)
        vector = "mcbf-nolie" if "mcbf-nolie" in methods else "mcbf"
        rows = [("adaptive fiber", runs, "mcbf"), ("fixed fiber", runs, "mcbf-fixedfiber"),
                ("complex connection (mcbf)", runs, "mcbf"), ("simple connection", runs, "mcbf-simpleconn"),
                ("product manifold (= fixed fiber)", runs, "mcbf-fixedfiber"),
                (f"vector bundle ({vector})", runs, vector), ("principal bundle (mcbf)", runs, "mcbf")]
        sec.tables[f"variants-{sc}"] = metric_table([r for r in rows if r[2] in methods], label="structure")
    return sec


def _training_curves(folder: str) -> dict[str, list[dict]]:
    """``{model key: history}`` of every trained model in a run's shared model folder."""
    import torch

    with open(os.path.join(folder, "config.json")) as f:
        model_folder = json.load(f)["model_folder"]
    out = {}
    for name in sorted(os.listdir(model_folder)):
        ckpt = os.path.join(model_folder, name, "dynamics.pt")
        if name.startswith("train-") and os.path.isfile(ckpt):
            out[name[len("train-"):]] = torch.load(ckpt, weights_only=False)["history"]
    return out


def _band(ax, x: Sequence[float], curves: Sequence[Sequence[float]], label: str) -> list[tuple[float, float, int]]:
    """Plot the mean of ``curves`` (one per seed, cut to the shortest) against ``x`` with its 95 %
    CI band over seeds; returns ``(mean, half-width, seeds)`` per point."""
    import numpy as np

    n = min(len(x), *(len(c) for c in curves))
    pts = [seed_interval([c[i] for c in curves]) for i in range(n)]
    mean = np.array([p[0] for p in pts])
    hw = np.nan_to_num(np.array([p[1] for p in pts]))
    ax.plot(x[:n], mean, label=label)
    ax.fill_between(x[:n], mean - hw, mean + hw, alpha=0.25)
    return pts


def _mean_pm(mean: float, hw: float) -> str:
    """``mean ± half-width`` (4 and 2 significant digits), the mean alone where no interval exists
    (one seed)."""
    return f"{mean:.4g} ± {hw:.2g}" if math.isfinite(hw) else f"{mean:.4g}"


def policy_curves(paths: Sequence[str]) -> dict[str, list[dict[str, list[float]]]]:
    """``{label: [curve per seed]}`` from ``bundlewarp train-policy`` learning curves
    (``learning_curve.csv``: one row per episode with ``transitions``, ``return``, ``CSR``,
    ``intervention_rate``); the label is the policy folder's name (``policy-SCENE-SCALE``) or the
    file's stem, without its ``-seedK``."""
    import csv
    import re

    out: dict[str, list[dict[str, list[float]]]] = {}
    for path in paths:
        with open(path) as f:
            rows = list(csv.DictReader(f))
        need = ("transitions", "return", "CSR", "intervention_rate")
        if not rows or any(k not in rows[0] for k in need):
            raise ValueError(f"policy_curves: {path!r} is not a train-policy learning curve; accepted: a CSV with "
                             f"columns {list(need)}")
        parent = os.path.basename(os.path.dirname(os.path.abspath(path)))
        name = parent if parent.startswith("policy-") else os.path.splitext(os.path.basename(path))[0]
        label = re.sub(r"-seed\d+", "", name)
        out.setdefault(label, []).append({k: [float(r[k]) for r in rows] for k in need})
    return out


def _build_convergence(plan: Plan, results: Results, out: str) -> Section:
    policies = policy_curves(plan.policy_curves)
    sec = Section("Training convergence",
                  "The Neural ODE's validation loss per epoch (the trainer's checkpointed history) for each "
                  "model the main comparison trained, mean and 95 % CI band over seeds. The sweep's runs "
                  "train no policy (each scene's default nominal); "
                  + ("the policy-return curves below are the SAC agents' learning curves named by "
                     "`--policy-curves` (`bundlewarp train-policy`: the episode return of the filtered closed "
                     "loop, mean over its worlds, against environment transitions), band over their seeds:\n\n"
                     + "\n".join(f"- `{p}`" for p in plan.policy_curves) + "\n"
                     if policies else "no `--policy-curves` were given, so there is no return curve.\n"))
    fig, grid = panels(1, len(plan.scenes) + bool(policies), (3.8 * (len(plan.scenes) + bool(policies)), 3.4))
    axes = grid[0]
    rows = []
    for ax, sc in zip(axes, plan.scenes):
        curves: dict[str, list[list[float]]] = {}
        for folder, _ in seed_results(results, plan, sc):
            for model, hist in _training_curves(folder).items():
                curves.setdefault(model, []).append([h["val"] for h in hist])
        for model, cs in curves.items():
            pts = _band(ax, list(range(1, max(map(len, cs)) + 1)), cs, model)
            rows.append([sc, model, len(pts), f"{pts[0][0]:.4g}", _mean_pm(*pts[-1][:2]), len(cs)])
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel("validation loss (bundle-weighted / MSE)")
        ax.set_title(sc)
        ax.legend(fontsize=7)
    sec.tables["convergence"] = (["scene", "model", "epochs", "first val loss", "last val loss", "seeds"], rows)
    if policies:
        ax, prow = axes[-1], []
        for label, cs in policies.items():
            pts = _band(ax, cs[0]["transitions"], [c["return"] for c in cs], label)
            last = [seed_interval([c[k][len(pts) - 1] for c in cs]) for k in ("CSR", "intervention_rate")]
            prow.append([label, len(pts), f"{int(cs[0]['transitions'][len(pts) - 1])}", f"{pts[0][0]:.4g}",
                         _mean_pm(*pts[-1][:2]),
                         f"{100 * last[0][0]:.1f}", f"{100 * last[1][0]:.1f}", len(cs)])
        ax.set_xlabel("environment transitions (all worlds)")
        ax.set_ylabel("episode return (reward units)")
        ax.set_title("policy (SAC) return")
        ax.legend(fontsize=7)
        sec.tables["convergence-policy"] = (["policy", "episodes", "transitions", "first return", "last return",
                                             "last CSR (%)", "last intervention (%)", "seeds"], prow)
    save_figure(fig, os.path.join(out, "convergence.png"))
    sec.figures.append(("convergence.png", "dynamics validation loss per epoch" + (" and policy return per "
                        "transition" if policies else "") + " (band: 95 % CI over seeds)"))
    return sec


def _theorem_experiment() -> Experiment:
    from . import theorems

    return Experiment("theorems", "Theorem evidence", theorems.runs, theorems.build)


EXPERIMENTS: list[Experiment] = [
    Experiment("main", "Main comparison and ablations", _main_runs, _build_main),
    Experiment("noise", "Noise robustness", _noise_runs, _build_noise),
    Experiment("patterns", "Uncertainty patterns", _pattern_runs, _build_patterns),
    Experiment("variants", "Bundle structure and geometric representations", _variant_runs, _build_variants),
    Experiment("convergence", "Training convergence", _main_runs, _build_convergence),
]


def experiments(names: Sequence[str] | None = None) -> list[Experiment]:
    """The experiments called ``names`` (default all, the theorem evidence included)."""
    every = EXPERIMENTS + [_theorem_experiment()]
    if names is None:
        return every
    known = {e.name: e for e in every}
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise ValueError(f"experiments: got {list(names)}; accepted: one or more of {list(known)}")
    return [known[n] for n in names]


# -- the report --------------------------------------------------------------------------------

def write_report(out: str, plan: Plan, sections: Sequence[tuple[Experiment | None, Section]],
                 commands: dict[str, list[str]], wall_seconds: float | None, invocation: str) -> str:
    """``out/REPORT.md`` and one CSV per table (a section of no experiment lists no commands);
    ``wall_seconds=None``: a report made from finished runs only (no run made). Returns the
    report's path."""
    made = (f"Produced by `{invocation}` in {wall_seconds / 60:.1f} min" if wall_seconds is not None else
            f"Built by `{invocation}` from the finished runs it found (no run made; the missing ones are marked in "
            "each section's commands, what the found ones cost is in 'Cost of the runs')")
    lines = ["# Reproducing the paper: our numbers", "",
             f"{made} (scale {plan.scale}, seeds 0..{plan.seeds - 1}, "
             f"trials per run: {', '.join(f'{sc} {plan.trials or TRIALS[plan.scale][sc]}' for sc in plan.scenes)}). "
             "Every interval is a 95 % Student-t interval over seeds unless a section says otherwise.", ""]
    for exp, sec in sections:
        lines += [f"## {sec.title}", "", sec.text]
        for name, (header, rows) in sec.tables.items():
            report.write_atomic(os.path.join(out, f"{name}.csv"),
                                lambda f, h=header, r=rows: f.write("\n".join(",".join(f'"{c}"' for c in row)
                                                                              for row in [h, *r]) + "\n"))
            lines += [f"**{name}** ([csv]({name}.csv))", "", _markdown(header, rows), ""]
        for file, caption in sec.figures:
            lines += [f"![{caption}]({file})", "", f"*{caption}*", ""]
        if exp is not None:
            lines += ["<details><summary>commands</summary>", "", "```", *commands[exp.name], "```", "", "</details>", ""]
    path = os.path.join(out, "REPORT.md")
    report.write_atomic(path, lambda f: f.write("\n".join(lines)))
    return path


def reproduce(plan: Plan, out: str, root: str | None = None, backend: str = "local", address: str | None = None,
              names: Sequence[str] | None = None, num_cpus: int | None = None, progress: bool = True,
              invocation: str = "bundlewarp reproduce", report_only: bool = False, jobs: int = 1) -> str:
    """Run (or reuse) every run of the experiments ``names`` in ``root`` (default ``out/runs``;
    ``jobs`` at a time with the local backend) and
    write ``out/REPORT.md`` (and ``out/results.json``: every run's folder and metrics by
    :func:`run_key`); returns the report's path. ``report_only``: run nothing, report the
    finished runs found in ``root`` (:func:`finished_runs`) and list the missing ones."""
    t0 = time.time()
    root = os.path.join(out, "runs") if root is None else root
    chosen = experiments(names)
    configs = plan_runs(chosen, plan)
    if report_only:
        done = finished_runs(configs, root)
        missing = [run_command(c, root) for c in configs if run_key(c) not in done]
        if missing:
            print(f"[reproduce] report from {len(done)} of {len(configs)} runs; missing:\n  " + "\n  ".join(missing),
                  file=sys.stderr, flush=True)
    else:
        done = execute(configs, root, backend=backend, address=address, num_cpus=num_cpus, progress=progress,
                       jobs=jobs)
    report.write_json_atomic(os.path.join(out, "results.json"), {k: {"folder": f, "metrics": m} for k, (f, m) in done.items()})
    return reproduce_report(plan, chosen, done, out, None if report_only else time.time() - t0, invocation, root)


def reproduce_report(plan: Plan, chosen: Sequence[Experiment], results: Results, out: str,
                     wall_seconds: float | None, invocation: str, root: str = "runs") -> str:
    """Build every section of ``chosen`` from ``results`` and write ``out/REPORT.md`` (each
    section's commands name the runs in ``root``, a run missing from ``results`` marked so;
    ``wall_seconds=None``: a report-only build); returns its path."""
    configs = plan_runs(chosen, plan)
    merged = {run_key(c): c for c in configs}
    sections, commands = [], {}
    for exp in chosen:
        keys = list(dict.fromkeys(run_key(c) for c in exp.runs(plan)))
        commands[exp.name] = [run_command(merged[k], root) + ("" if k in results else "   # not run (missing)")
                              for k in keys]
        try:
            sec = exp.build(plan, results, out)
        except Exception as err:  # one section's failure must not lose the others (the runs are done)
            print(f"[reproduce] section {exp.name!r} failed: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
            sec = Section(exp.title, f"**Building this section failed**: `{type(err).__name__}: {err}` "
                                     f"(the runs are in `{root}`; `results.json` indexes them).\n")
        sections.append((exp, sec))
    sections.append((None, cost_section(configs, results)))
    return write_report(out, plan, sections, commands, wall_seconds, invocation)


def cost_section(configs: Sequence[RunConfig], results: Results) -> Section:
    """What the runs cost (:func:`bundlewarp.experiments.sweep.run_cost`), per scene and kind of
    run: wall and CPU seconds of the task that made each folder (a reused folder keeps its
    maker's), with the load average seen. CPU seconds are the part of the cost the machine's
    load does not inflate much (a busy machine stretches the wall time, not the work)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for cfg in configs:
        got = results.get(run_key(cfg))
        cost = run_cost(got[0]) if got is not None else None
        if cost is not None:
            kind = "nominal" if not cfg.faults and cfg.noise_scale == 1.0 else \
                ("noise scale" if cfg.noise_scale != 1.0 else cfg.faults[0].split(":")[0])
            groups.setdefault((cfg.scene, kind), []).append(cost)
    rows = [[sc, kind, len(cs), f"{sum(c['wall_s'] for c in cs) / len(cs) / 60:.1f}",
             f"{sum(c['cpu_s'] for c in cs) / len(cs) / 60:.1f}", f"{sum(c['cpu_s'] for c in cs) / 60:.1f}",
             f"{min(c['load_start'] for c in cs):.1f}–{max(max(c['load_start'], c['load_end']) for c in cs):.1f}"]
            for (sc, kind), cs in sorted(groups.items())]
    every = [c for cs in groups.values() for c in cs]
    text = ("Per scene and kind of run (nominal sensors; a fault family; the theorem's noise scales): the runs "
            "made by this sweep's code with their mean wall and CPU minutes (the task's process, data, training "
            "and every method's trials), total CPU minutes and the 1-minute load average at their starts and ends "
            "(a 2-core machine is saturated at 2). ")
    if every:
        text += (f"In all {len(every)} runs took {sum(c['cpu_s'] for c in every) / 60:.1f} CPU minutes: on an "
                 "otherwise idle machine the sweep takes about that divided by the runs made at once (`--jobs`, "
                 "one core each); wall time beyond it was spent waiting for a core.")
    text += "\n" if every else "No run here recorded its cost (made outside a sweep, e.g. by `bundlewarp run`).\n"
    sec = Section("Cost of the runs", text)
    sec.tables["cost"] = (["scene", "runs of", "runs", "mean wall (min)", "mean CPU (min)", "total CPU (min)",
                           "load average"], rows)
    return sec
