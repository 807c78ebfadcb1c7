"""Evidence for the paper's two theorems, measured on the process scenes (grid, reactor).

**(a) Safety.** Theorem 3.1 of the paper: ``P(x(t) ∈ S₀ ∀t) ≥ 1 − exp(−c/δ_v²)``, i.e. ``P(unsafe) ≤ exp(−c/δ_v²)``.
We scale every sensor's nominal noise σ by ``s`` (``RunConfig.noise_scale``; the fiber radius
δ_v = 3σ·s, so δ_v is given in units of the nominal fiber radius), retrain the model on data at
that noise and run the filter's trials (at least 100 per run, whatever the plan's). A trial is unsafe when a true margin is negative at some
step. With ``k`` unsafe of ``n`` trials at each level (seeds pooled), the bound holds at level i
for every ``c ≤ −δ_i² ln P_i``; the largest constant the data allow is
``ĉ = min_i −δ_i² ln P̂_i`` (∞ where no trial was unsafe), and its 95 % interval takes, per level,
the Clopper–Pearson bounds of ``P_i`` at level ``1 − 0.05/L`` (Bonferroni over the L levels):
``[min_i −δ_i² ln P_i^hi, min_i −δ_i² ln P_i^lo]``. The shape is tested by a least-squares fit of
``ln P̂ = a − c'/δ²`` over the levels with violations: the theorem predicts ``c' > 0`` (P falls as
δ_v shrinks).

**(b) Learning.** Theorem 4.1: ``‖f̂ − f‖ ≤ c₁ e^{−λt} + c₂ δ_v``: the trained model's error against the true
dynamics at fixed data size (the scale's data worlds × steps) for each δ_v, measured on held-out
noise-free trajectories (σ = 0: finite differences of the true learned state), as the RMS error
per channel divided by the channel's target standard deviation, averaged over channels;
mean ± 95 % CI over seeds and a least-squares line ``e = e₀ + c₂ δ_v``.
"""

from __future__ import annotations

import math
import os
from typing import Sequence

from .compare import seed_interval
from .runner import RunConfig

__all__ = ["SCENES", "NOISE_SCALES", "METHODS", "clopper_pearson", "violation_constant", "runs", "build"]

#: Scenes whose sensor noise has a scalar σ to scale and no drift (a drift is not scaled).
SCENES = ("grid", "reactor")
#: δ_v in units of the nominal fiber radius.
NOISE_SCALES = (0.5, 1.0, 2.0, 4.0)
#: The filter the theorem is about, and the blind one for contrast.
METHODS = ("mcbf", "cbf")
#: Trials per run at least (a probability needs many trials; trials batch into one launch, so cheap).
MIN_TRIALS = 100


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact two-sided ``level`` interval of a binomial proportion with ``k`` successes in ``n``."""
    from scipy.stats import beta

    if not (0 <= k <= n and n >= 1):
        raise ValueError(f"k, n: got {k}, {n}; accepted: 0 <= k <= n, n >= 1")
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def _c(delta: float, p: float) -> float:
    """The largest c with ``p ≤ exp(−c/δ²)``: ``−δ² ln p`` (∞ at p = 0)."""
    return math.inf if p <= 0.0 else -delta * delta * math.log(p)


def violation_constant(deltas: Sequence[float], unsafe: Sequence[int], trials: Sequence[int]) -> dict:
    """The constant of ``P(unsafe) ≤ exp(−c/δ²)`` (module docstring): ``{"c", "c_lo", "c_hi",
    "slope", "intercept", "levels_fitted"}``; ``slope`` (c' of ``ln P̂ = a − c'/δ²``) is NaN with
    fewer than two levels that saw a violation."""
    if not (len(deltas) == len(unsafe) == len(trials) >= 1):
        raise ValueError("deltas, unsafe, trials: need equal lengths >= 1")
    level = 1.0 - 0.05 / len(deltas)
    cs, los, his = [], [], []
    for d, k, n in zip(deltas, unsafe, trials):
        if not d > 0:
            raise ValueError(f"deltas: got {d}; accepted: > 0")
        lo, hi = clopper_pearson(int(k), int(n), level)
        cs.append(_c(d, k / n))
        los.append(_c(d, hi))
        his.append(_c(d, lo))
    pts = [(1.0 / (d * d), math.log(k / n)) for d, k, n in zip(deltas, unsafe, trials) if k > 0]
    slope = intercept = math.nan
    if len(pts) >= 2:
        mx = sum(p[0] for p in pts) / len(pts)
        my = sum(p[1] for p in pts) / len(pts)
        sxx = sum((p[0] - mx) ** 2 for p in pts)
        if sxx > 0:
            b = sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx
            slope, intercept = -b, my - b * mx
    return {"c": min(cs), "c_lo": min(los), "c_hi": min(his), "slope": slope, "intercept": intercept,
            "levels_fitted": len(pts)}


def _scenes(plan) -> tuple[str, ...]:
    return tuple(s for s in plan.scenes if s in SCENES)


def runs(plan) -> list[RunConfig]:
    """Every (scene, seed, δ_v) run of the plan's theorem scenes, with :data:`METHODS`."""
    return [plan.config(sc, s, plan.methods_for(sc, METHODS), min_trials=MIN_TRIALS, noise_scale=v)
            for sc in _scenes(plan) for s in range(plan.seeds) for v in NOISE_SCALES]


def _model_error(cfg: RunConfig, folder: str, reference) -> float:
    """Mean over channels of RMS(f̂ − ż_true) / std(ż_true) of the run's bundle model on the
    noise-free ``reference`` dataset."""
    import json

    import torch

    from ..scenes import make
    from .runner import learned_model

    with open(os.path.join(folder, "config.json")) as f:
        model_folder = json.load(f)["model_folder"]
    scene = make(cfg.scene, 1, cfg.device, seed=cfg.seed)
    model = learned_model(cfg, model_folder, scene)[0]
    with torch.no_grad():
        err = model(reference.z, reference.u) - reference.zdot
    return float((err.pow(2).mean(0).sqrt() / reference.zdot.std(0).clamp_min(1e-12)).mean())


def _reference(cfg: RunConfig):
    """Held-out noise-free trajectories of ``cfg``'s scene (σ = 0) as a finite-difference dataset."""
    from ..scenes import make
    from ..training.collect import collect_transitions
    from ..training.data import finite_difference_dataset

    s = cfg.sizes()
    scene = make(cfg.scene, s["data_worlds"], cfg.device, seed=cfg.seed + 5000, **s["scene_params"])
    scene.sensors.sigma = scene.sensors.sigma * 0.0
    data = collect_transitions(scene, s["data_steps"], seed=cfg.seed + 5000, feedback=s["data_feedback"],
                               excitation=s["data_excitation"], correlation_time=s["correlation_time"], progress=False)
    return finite_difference_dataset(data["z_meas"], data["z_radius"], data["u"], float(scene.spec.dt),
                                     window=s["window"])


def build(plan, results, out: str):
    """The theorem section (tables, ``theorem-violation.png``, ``theorem-model-error.png``)."""
    from .reproduce import Section, panels, save_figure, seed_results

    sec = Section("Theorem evidence", __doc__.split("\n\n", 1)[1].strip() + "\n")
    scenes = _scenes(plan)
    if not scenes:
        sec.text += "\nNo theorem scene (grid, reactor) in this plan: nothing measured.\n"
        return sec
    fig, grid = panels(1, len(scenes), (4.2 * len(scenes), 3.6))
    axes = grid[0]
    fig2, grid2 = panels(1, 1, (4.2, 3.4))
    ax2 = grid2[0, 0]
    rows, fits, err_rows, verdicts = [], [], [], []
    for ax, sc in zip(axes, scenes):
        methods = plan.methods_for(sc, METHODS)
        for m in methods:
            levels, ks, ns = [], [], []
            for v in NOISE_SCALES:
                got = [met[m] for _, met in seed_results(results, plan, sc, methods, min_trials=MIN_TRIALS,
                                                                 noise_scale=v) if m in met]
                if got:  # a level with no finished run is left out
                    levels.append(v)
                    ks.append(int(round(sum(g["violating_trials"]["mean"] for g in got))))
                    ns.append(int(sum(g["violating_trials"]["n"] for g in got)))
            if not levels:
                continue
            for v, k, n in zip(levels, ks, ns):
                lo, hi = clopper_pearson(k, n)
                rows.append([sc, m, f"{v:g}", k, n, f"{k / n:.4f}", f"[{lo:.4f}, {hi:.4f}]"])
            fit = violation_constant(levels, ks, ns)
            fits.append([sc, m, f"{fit['c'] + 0.0:.4g}", f"[{fit['c_lo'] + 0.0:.4g}, {fit['c_hi'] + 0.0:.4g}]",
                         f"{fit['slope']:.4g}", fit["levels_fitted"]])
            p = [k / n for k, n in zip(ks, ns)]
            ci = [clopper_pearson(k, n) for k, n in zip(ks, ns)]
            ax.errorbar(levels, p, yerr=[[pi - c[0] for pi, c in zip(p, ci)], [c[1] - pi for pi, c in zip(p, ci)]],
                        marker="o", capsize=2, label=f"{m} (measured)")
            if math.isfinite(fit["c"]) and m == "mcbf":
                xs = [levels[0] * (levels[-1] / levels[0]) ** (i / 40) for i in range(41)]
                ax.plot(xs, [math.exp(-fit["c"] / x ** 2) for x in xs], "--", label="exp(−ĉ/δ²), mcbf")
            verdicts.append(_verdict(sc, m, p, fit))
        ax.set_xlabel("δ_v (nominal fiber radii)")
        ax.set_ylabel("P(unsafe trial)")
        ax.set_title(sc)
        ax.legend(fontsize=7)
        errs, ref = [], _reference(plan.config(sc, 0, methods))
        for v in NOISE_SCALES:
            got = seed_results(results, plan, sc, methods, min_trials=MIN_TRIALS, noise_scale=v)
            if not got:
                continue
            e = [_model_error(plan.config(sc, s, methods, noise_scale=v), folder, ref)
                 for s, (folder, _) in enumerate(got)]
            mean, hw, k = seed_interval(e)
            errs.append((v, mean, hw))
            err_rows.append([sc, f"{v:g}", f"{mean:.4f}" + (f" ± {hw:.4f}" if math.isfinite(hw) else ""), k])
        if errs:
            ax2.errorbar([e[0] for e in errs], [e[1] for e in errs],
                         yerr=[e[2] if math.isfinite(e[2]) else 0.0 for e in errs], marker="o", capsize=2, label=sc)
            verdicts.append(_error_verdict(sc, errs))
    ax2.set_xlabel("δ_v (nominal fiber radii)")
    ax2.set_ylabel("model error (RMS / target std)")
    ax2.legend(fontsize=7)
    save_figure(fig, os.path.join(out, "theorem-violation.png"))
    save_figure(fig2, os.path.join(out, "theorem-model-error.png"))
    sec.tables["theorem-violations"] = (["scene", "method", "δ_v", "unsafe", "trials", "P̂", "95 % CP"], rows)
    sec.tables["theorem-constant"] = (["scene", "method", "ĉ", "95 % CI (Bonferroni CP)", "c' of the log fit",
                                       "levels with violations"], fits)
    sec.tables["theorem-model-error"] = (["scene", "δ_v", "model error (mean ± 95 % CI)", "seeds"], err_rows)
    sec.figures += [("theorem-violation.png", "P(unsafe trial) against δ_v (95 % Clopper–Pearson) and the fitted bound"),
                    ("theorem-model-error.png", "learned model's error against δ_v at fixed data size (95 % CI over seeds)")]
    sec.text += "\n**Where the data do and do not follow the theorems:**\n\n" + "\n".join(f"- {v}" for v in verdicts) + "\n"
    return sec


def _verdict(scene: str, method: str, p: Sequence[float], fit: dict) -> str:
    if max(p) == 0.0:
        return (f"{scene}/{method}: no unsafe trial at any δ_v; consistent with the bound, which the data then "
                f"only bound from below (c ≥ {fit['c_lo']:.3g}).")
    rising = all(b >= a for a, b in zip(p, p[1:]))
    shape = ("P(unsafe) rises with δ_v" if rising else "P(unsafe) is NOT monotone in δ_v (the theorem predicts a rise)")
    if fit["levels_fitted"] >= 2:
        shape += (f"; the log fit gives c' = {fit['slope']:.3g}" +
                  (" > 0, the theorem's shape" if fit["slope"] > 0 else " ≤ 0: NOT the theorem's exp(−c/δ²) shape"))
    if p[0] > 0.0:
        shape += f"; unsafe trials already at the smallest δ_v (P̂ = {p[0]:.3g})"
    if fit["c"] <= 0.0:
        shape += "; every trial unsafe at some δ_v: only c = 0 fits, NOT the theorem's c > 0"
    else:
        shape += f"; the largest constant the data allow is ĉ = {fit['c']:.3g}"
    return f"{scene}/{method}: {shape}."


def _error_verdict(scene: str, errs: Sequence[tuple[float, float, float]]) -> str:
    xs, ys = [e[0] for e in errs], [e[1] for e in errs]
    if len(xs) < 2:
        return f"{scene}: model error measured at one δ_v only."
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    c2 = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    e0 = my - c2 * mx
    ok = c2 >= 0
    return (f"{scene}: model error ≈ {e0:.3g} + {c2:.3g}·δ_v (least squares); " +
            ("it grows with δ_v, as the bound c₂δ_v allows" if ok else
             "it does NOT grow with δ_v (the bound still holds, but δ_v is not what limits the model)") +
            f"; at δ_v = {xs[0]:g} it is {ys[0]:.3g}, the floor the bound's c₁e^(−λt) + c₂δ_v must clear.")
