"""The whole job for one scene: collect data → train the Neural ODE → run each method's trials →
metrics, table, files. Every stage writes its result atomically under ``runs/<id>/`` and is
skipped when that result is already there, so an interrupted run resumes where it stopped.

Files: ``config.json``; in the shared model folder ``<root>/models/<model_id>/`` (reused by
every run that differs only in trials, faults, horizon, gains, methods or nominal policy):
``data.pt`` (measured training trajectories; ``data.partial.pt`` while collection is under way, so that
it resumes mid-way), ``model-<variant>.pt``, ``train-<variant>/`` (trainer checkpoints) and
``tensorboard/<variant>/`` (the training's TensorBoard log); in the run folder: ``eval-<nominal>-<method>.pt`` (rollout record: true positions ``pos``, learned
states ``z`` and margins ``h`` per step, estimates, controls, filter status, per nominal policy and
method; data and models are shared by every nominal policy); ``metrics.json`` (this invocation's nominal and methods;
the same bytes for the same command), ``timings.json`` (wall-clock seconds per method's evaluation, kept apart), ``metrics.csv``, ``trials.csv``,
``trajectories.npz`` (``pos_<method>``, ``margin_<method> [T+1, N, c]`` true margins per constraint,
``constraint_names``, ``constraint_units``, ``goal``, ``obstacles``), ``trajectories.png``, ``margins.png``
(one panel per method and unit).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import math
import os
import time
from dataclasses import dataclass, field

import torch

from .. import metrics as metrics_mod
from ..atomic import check_writable_folder, read_or_discard
from ..dynamics import NeuralODE
from ..scenes import make, scene_class
from ..sensors import parse_fault
from ..training.data import finite_difference_dataset
from ..training.collect import PARTIAL_NAME, collect_transitions
from ..training.dynamics import TrainConfig, train_dynamics
from ..training.fit import write_curve_csv
from ..training.learning import check_learning, fit_learned, learning_prior
from . import report
from ..policies import NOMINALS, TRAINED_NOMINALS, make_policy
from .episode import FilterSettings, run_episode
from ..safety.region import OperatingRegion
from .methods import ModelVariant, get_method
from ..progress import say
from .variants import scale_noise

#: Data and training sizes per scale. The protocol (trials, horizon, noise) is the paper's at both
#: unless a scene's ``RUN_SCALES`` overrides these keys, its ``horizon`` (steps per trial) or its
#: ``scene_params`` (constructor arguments, e.g. a coarser particle spacing) for that scale.
#: Share of samples whose residual may exceed the fault monitor's innovation allowance (the
#: pointwise bound's quantile is 1 minus this).
INNOVATION_FALSE_ALARM = 1e-3

SCALES = {
    "quick": {"data_worlds": 16, "data_steps": 300, "max_epochs": 4, "patience": 20, "window": 10,
              "data_feedback": 1.0, "correlation_time": 1.0,
              "data_excitation": 0.5, "model_error_quantile": None},
    "paper": {"data_worlds": 128, "data_steps": 1500, "max_epochs": 60, "patience": 20, "window": 10,
              "data_feedback": 1.0, "correlation_time": 1.0,
              "data_excitation": 0.5, "model_error_quantile": None},
}


def check_device(device: str) -> None:
    """Raise ``ValueError`` unless ``device`` is ``cpu``, or ``cuda`` / ``cuda:K`` with CUDA present
    (K below the device count)."""
    accepted = "cpu" + (f", cuda, cuda:0..cuda:{torch.cuda.device_count() - 1}" if torch.cuda.is_available()
                        else " (CUDA is not available here)")
    kind, _, index = str(device).partition(":")
    ok = device == "cpu" or (kind == "cuda" and torch.cuda.is_available() and
                             (device == "cuda" or (index.isdigit() and int(index) < torch.cuda.device_count())))
    if not ok:
        raise ValueError(f"device: got {device!r}; accepted: {accepted}")


@dataclass(frozen=True)
class RunConfig:
    """Everything that determines a run. ``horizon=None`` takes the scene's protocol horizon."""

    scene: str
    methods: tuple[str, ...] = ("none", "cbf", "mcbf")
    trials: int = 100
    seed: int = 0
    scale: str = "paper"
    device: str = "cpu"
    faults: tuple[str, ...] = ()
    horizon: int | None = None
    alpha1: float | None = None
    alpha2: float | None = None
    control_affine: bool = True
    scene_params: dict = field(default_factory=dict)
    nominal: str | None = None
    policy_checkpoint: str | None = None
    noise_scale: float = 1.0  # the sensors' nominal noise σ times this (data and trials; variants.scale_noise)
    learning: str = "fd"  # how the bundle-loss models are fitted (training.learning.LEARNING)
    models: str | None = None  # an existing model folder to use instead of the keyed one (check_models)

    def validate(self, checkpoint: bool = True) -> None:
        """Raise ``ValueError`` naming the first bad field. ``checkpoint=False`` skips the check
        that a trained nominal's checkpoint exists (``train-policy`` validates the run that makes it)."""
        if self.scale not in SCALES:
            raise ValueError(f"scale: got {self.scale!r}; accepted: {sorted(SCALES)}")
        own = inspect.signature(scene_class(self.scene)).parameters
        unknown = sorted(set(self.scene_params) - set(own) - {"self"})
        if unknown:
            raise ValueError(f"scene_params: {unknown} are not parameters of scene {self.scene!r}; accepted: "
                             f"{sorted(set(own) - {'num_worlds', 'device', 'seed'})}")
        if self.trials < 1:
            raise ValueError(f"trials: got {self.trials}; accepted: >= 1")
        if not self.methods:
            raise ValueError("methods: empty; accepted: one or more of none, cbf, mcbf, mcbf-mse")
        for m in self.methods:
            if not get_method(m).applies_to(self.scene):
                raise ValueError(f"methods: {m!r} does not apply to scene {self.scene!r}; it applies to "
                                 f"{list(get_method(m).scenes)}")
        if self.nominal is not None and self.nominal not in NOMINALS:
            raise ValueError(f"nominal: got {self.nominal!r}; accepted: None (the scene's default) or {list(NOMINALS)}")
        trained = [m for m in self.methods if get_method(m).needs_checkpoint]
        trained += ["--nominal"] if self.nominal_policy() in TRAINED_NOMINALS else []
        if checkpoint and trained and not (self.policy_checkpoint and os.path.isfile(self.policy_checkpoint)):
            kinds = "/".join(repr(p) for p in TRAINED_NOMINALS)
            raise ValueError(f"policy_checkpoint: the {kinds} nominal ({', '.join(trained)}) needs an existing "
                             f"checkpoint file, got {self.policy_checkpoint!r} (make one with bundlewarp "
                             "train-policy; for safe-rl: --method safe-rl)")
        for f in self.faults:
            parse_fault(f)
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon: got {self.horizon}; accepted: >= 1 steps")
        if not (math.isfinite(self.noise_scale) and self.noise_scale > 0):
            raise ValueError(f"noise_scale: got {self.noise_scale}; accepted: a finite factor > 0")
        check_learning(self.learning, self.scene)
        self.check_models()
        check_device(self.device)
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**32):
            raise ValueError(f"seed: got {self.seed!r}; accepted: an int with 0 <= seed < 2**32")

    def check_models(self) -> None:
        """``models`` (when given) must be a model folder of this scene, scale, seed and learning
        recipe holding its ``data.pt``: its name is ``model_id()`` up to the digest. The digest (scene
        parameters, model form, noise scale, source code) is not checked: reusing a folder across code
        versions is the point, and the caller vouches that the rest matches."""
        if self.models is None:
            return
        stem = self.model_id().rsplit("-", 1)[0]
        name = os.path.basename(os.path.normpath(self.models))
        if not os.path.isfile(os.path.join(self.models, "data.pt")):
            raise ValueError(f"models: {self.models!r} is not a model folder (no data.pt in it); accepted: a folder "
                             f"under <out>/models/ named {stem}-<digest>")
        if name.rsplit("-", 1)[0] != stem:
            raise ValueError(f"models: {self.models!r} belongs to another scene, scale, seed or learning recipe; "
                             f"accepted: a folder named {stem}-<digest>")

    def model_folder(self, root: str) -> str:
        """Where the run's data and models live: ``models`` when given, else ``root/models/<model_id>``."""
        return self.models if self.models is not None else os.path.join(root, "models", self.model_id())

    def nominal_policy(self) -> str:
        """The nominal policy's name: the config's own, else the scene's ``DEFAULT_NOMINAL``."""
        return self.nominal if self.nominal is not None else scene_class(self.scene).DEFAULT_NOMINAL

    def sizes(self) -> dict:
        """The scale's sizes for this scene: the runner's defaults, the scene's ``RUN_SCALES``
        overrides, ``scene_params`` merged (the config's own win), ``horizon`` (``None``: the
        scene's protocol horizon; the config's own wins)."""
        own = scene_class(self.scene).RUN_SCALES.get(self.scale, {})
        unknown = set(own) - set(SCALES[self.scale]) - {"horizon", "scene_params"}
        if unknown:
            raise ValueError(f"RUN_SCALES[{self.scale!r}] of scene {self.scene!r}: unknown keys {sorted(unknown)}")
        sizes = {**SCALES[self.scale], **own}
        sizes["scene_params"] = {**own.get("scene_params", {}), **self.scene_params}
        sizes["horizon"] = self.horizon if self.horizon is not None else own.get("horizon")
        return sizes

    def gains(self) -> tuple[float, float]:
        """HOCBF gains (1/s): the config's own, else the scene's ``CBF_GAINS``, else 4."""
        own = scene_class(self.scene).CBF_GAINS
        a1 = self.alpha1 if self.alpha1 is not None else own.get("alpha1", 4.0)
        a2 = self.alpha2 if self.alpha2 is not None else own.get("alpha2", 4.0)
        return float(a1), float(a2)

    def run_id(self) -> str:
        """Stable name of the run folder: scene, scale, seed and a digest of the rest and of the
        package's source (not the method list or the nominal policy, so adding a method or a
        policy reuses the data and models; a code change starts a fresh folder instead of reusing
        stale results)."""
        d = dataclasses.asdict(self)
        for k in ("methods", "nominal", "policy_checkpoint"):
            d.pop(k)
        d["code"] = code_digest()
        digest = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]
        return f"{self.scene}-{self.scale}-seed{self.seed}-n{self.trials}-{digest}"

    def model_id(self) -> str:
        """Name of the folder holding the run's data and learned models: only what determines
        them (scene, scale, seed, device, model form, scene parameters, the package's source), so
        runs that differ in trials, faults, horizon, gains, methods or nominal policy share them."""
        d = {k: getattr(self, k) for k in ("scene", "scale", "seed", "device", "control_affine", "scene_params")}
        if self.noise_scale != 1.0:
            d["noise_scale"] = self.noise_scale
        learning = "" if self.learning == "fd" else f"-{self.learning}"
        if learning:
            d["learning"] = self.learning
        d["code"] = code_digest()
        digest = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]
        return f"{self.scene}-{self.scale}-seed{self.seed}{learning}-{digest}"


@functools.lru_cache(maxsize=None)
def code_digest() -> str:
    """SHA-1 of every ``.py`` file of the installed ``bundlewarp`` package (paths and contents), read
    once per process: the source this process runs, so a sweep keeps its run and model folders
    while the files are edited under it (a new process sees the edits)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    h = hashlib.sha1()
    for folder, dirs, files in sorted(os.walk(root)):
        dirs.sort()
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(folder, name)
            h.update(os.path.relpath(path, root).encode())
            with open(path, "rb") as f:
                h.update(f.read())
    return h.hexdigest()


def _stage_data(cfg: RunConfig, out: str) -> dict:
    path = os.path.join(out, "data.pt")
    data = read_or_discard(path, torch.load)
    if data is not None:
        say(f"[data] reusing {path}")
        return data
    s = cfg.sizes()
    say(f"[data] collecting {s['data_worlds']} worlds x {s['data_steps']} steps")
    scene = scale_noise(make(cfg.scene, s["data_worlds"], cfg.device, seed=cfg.seed + 1000, **s["scene_params"]),
                        cfg.noise_scale)
    data = {k: v.cpu() for k, v in collect_transitions(scene, s["data_steps"], seed=cfg.seed + 1000,
                                                         feedback=s["data_feedback"], excitation=s["data_excitation"],
                                                         correlation_time=s["correlation_time"],
                                                         checkpoint=os.path.join(out, PARTIAL_NAME)).items()}
    report.write_torch_atomic(path, data)
    if os.path.exists(os.path.join(out, PARTIAL_NAME)):
        os.remove(os.path.join(out, PARTIAL_NAME))
    return data


def _model_error_bound(model: NeuralODE, ds, num_worlds: int, quantile: float | None = None) -> torch.Tensor:
    """``[d]`` bound on the model's error per channel: the largest per-world mean residual over the
    data worlds. Each world has its own physical constants (mass, k_f, g, drag) that the learner
    cannot see; averaging over a world's samples removes the measurement noise and leaves that
    world's bias. With ``quantile`` (a scene's ``model_error_quantile``), at least that quantile of
    the per-sample |residual| (which includes the derivative targets' noise: conservative), for
    models whose error is not a per-world bias."""
    if len(ds) % num_worlds != 0:
        raise ValueError(f"dataset: {len(ds)} samples do not split into {num_worlds} worlds (non-finite samples dropped)")
    with torch.no_grad():
        resid = torch.cat([model(ds.z[i:i + 8192], ds.u[i:i + 8192]) - ds.zdot[i:i + 8192]
                           for i in range(0, len(ds), 8192)])
    bound = resid.reshape(-1, num_worlds, resid.shape[1]).mean(0).abs().max(0).values
    if quantile is not None:
        if not 0.0 < quantile < 1.0:
            raise ValueError(f"model_error_quantile: got {quantile}; accepted: None or in (0, 1)")
        pointwise = torch.quantile(resid.abs()[torch.randperm(len(resid), generator=torch.Generator().manual_seed(0))[:100_000]],
                                   quantile, dim=0)
        bound = torch.maximum(bound, pointwise)
    return bound


def _stage_model(cfg: RunConfig, out: str, data: dict, loss: str | ModelVariant, scene, tensorboard: bool = True
                 ) -> tuple[NeuralODE, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Train (or load) the Neural ODE of the model variant ``loss`` (a ``ModelVariant``, or a loss
    name: that loss with the scene's symmetry); returns it, the estimator's process_var, the
    model error bound and the pointwise bound for the fault monitor's innovation test (at least
    the ``1 − INNOVATION_FALSE_ALARM`` quantile of the per-sample residual). ``tensorboard``: log
    the training under ``out/tensorboard/<variant>/``."""
    variant = loss if isinstance(loss, ModelVariant) else ModelVariant(loss=loss)
    loss, key = variant.loss, variant.key
    learning = cfg.learning if loss == "bundle" else "fd"  # the mse ablation keeps its own recipe
    path = os.path.join(out, f"model-{key}.pt")
    spec = scene.spec
    # the general form has no input matrix to mask: it runs without the scene's wiring
    mask = scene.input_structure() if cfg.control_affine else None
    with torch.random.fork_rng(devices=[]):  # initial weights from the run's seed, not the global stream
        torch.manual_seed(cfg.seed)
        invariance = scene.symmetry() if variant.symmetry else None
        model = NeuralODE(spec.learn_dim, spec.control_dim, invariance=invariance, prior=learning_prior(learning, scene),
                          control_affine=cfg.control_affine, input_mask=mask)
    saved = read_or_discard(path, torch.load)
    if saved is not None:
        say(f"[train:{key}] reusing {path}")
        model.load_state_dict(saved["state_dict"])
        return (model.to(cfg.device).eval(), saved["process_var"].to(cfg.device), saved["model_error"].to(cfg.device),
                saved["innovation_error"].to(cfg.device))
    s = cfg.sizes()
    ds = finite_difference_dataset(data["z_meas"], data["z_radius"], data["u"], float(data["dt"]), window=s["window"])
    model.fit_normalisation(ds.z, ds.u, ds.zdot)
    tc = TrainConfig(max_epochs=s["max_epochs"], patience=s["patience"], loss=loss)
    say(f"[train:{key}] {len(ds)} samples, up to {tc.max_epochs} epochs")
    t0 = time.time()
    result = fit_learned(learning, model, ds, data, s, cfg.seed, data_seed=cfg.seed + 1000,
                         data_scene=lambda: scale_noise(make(cfg.scene, s["data_worlds"], cfg.device, seed=cfg.seed + 1000,
                                                             **s["scene_params"]), cfg.noise_scale),
                         train_fd=lambda: train_dynamics(model, ds, tc, checkpoint_dir=os.path.join(out, f"train-{key}"),
                                                         seed=cfg.seed, tensorboard=os.path.join(out, "tensorboard", key)
                                                         if tensorboard else None))
    write_curve_csv(os.path.join(out, f"curve-{key}.csv"), result.history)
    model.eval()
    with torch.no_grad():
        _, val = ds.split(tc.val_fraction, cfg.seed)
        resid = model(val.z, val.u) - val.zdot
    # The estimator's process noise: the whole validation residual variance. Subtracting the
    # targets' noise variance would need the true one; the loss's Σ is a conservative upper bound
    # (δ²/3 per component, a 7-ball's is δ²/9), and subtracting it removed the model's error
    # altogether on the Franka (gains ~0.01 per step: an open-loop estimator).
    process_var = resid.var(0) * spec.dt
    model_error = _model_error_bound(model, ds, data["u"].shape[1], s["model_error_quantile"])
    say(f"[train:{key}] model error bound per channel: {[round(v, 4) for v in model_error.tolist()]}")
    innovation_error = _model_error_bound(model, ds, data["u"].shape[1], 1.0 - INNOVATION_FALSE_ALARM)
    report.write_torch_atomic(path, {"state_dict": model.state_dict(), "process_var": process_var,
                                     "model_error": model_error, "innovation_error": innovation_error,
                                     "best_val": result.best_val, "epochs": result.epochs,
                                     "train_seconds": time.time() - t0})
    return model.to(cfg.device), process_var.to(cfg.device), model_error.to(cfg.device), innovation_error.to(cfg.device)


def learned_model(cfg: RunConfig, out: str, scene, loss: str = "bundle", tensorboard: bool = True,
                  data: dict | None = None) -> tuple[NeuralODE, torch.Tensor, torch.Tensor]:
    """The run's learned model for ``scene`` with ``loss``: ``(model, process_var [d], model_error [d])``,
    collecting the data and training in ``out`` unless they are already there (the run's stages).
    ``data``: the run's transitions when the caller already holds them (``out/data.pt`` is then
    not read)."""
    data = _stage_data(cfg, out) if data is None else data
    return _stage_model(cfg, out, data, loss, scene, tensorboard)[:3]


def _stage_eval(cfg: RunConfig, out: str, method_name: str, model, process_var, model_error, scene, episode, faults,
                region: OperatingRegion | None = None, innovation_error: torch.Tensor | None = None,
                data: dict | None = None):
    nominal = get_method(method_name).policy or cfg.nominal_policy()
    rec_path = os.path.join(out, f"eval-{nominal}-{method_name}.pt")
    rec = read_or_discard(rec_path, torch.load)
    if rec is not None:
        say(f"[eval:{method_name}] reusing {rec_path}")
        return rec
    method = get_method(method_name)
    say(f"[eval:{method_name}] {cfg.trials} trials, nominal {nominal}")
    t0 = time.time()
    policy = make_policy(nominal, scene, episode, checkpoint=cfg.policy_checkpoint, model_error=model_error)
    rec = run_episode(scene, episode, method, model, process_var, seed=cfg.seed + 2000,
                      faults=[parse_fault(f) for f in faults],
                      settings=FilterSettings(*cfg.gains()), steps=cfg.sizes()["horizon"],
                      model_error=model_error, policy=policy, region=region, innovation_error=innovation_error,
                      data=data)
    rec["success"] = scene.success(rec)
    # keep what the metrics and plots read, not the full true state (a soft body's particles)
    x = rec.pop("x")
    rec["pos"] = torch.stack([scene.position(xt) for xt in x])
    rec["z"] = torch.stack([scene.learn_state(xt) for xt in x])
    rec = {k: v.detach().cpu() for k, v in rec.items()}
    rec["seconds"] = torch.tensor(time.time() - t0)
    report.write_torch_atomic(rec_path, rec)
    return rec


def metric_record(scene, episode, rec: dict) -> dict:
    """The metrics' view of a rollout record."""
    spec = scene.spec
    pos = rec["pos"]
    return {"pos": pos, "goal": episode.goal[:, :pos.shape[-1]].cpu(), "h": rec["h"], "u": rec["u"],
            "u_min": torch.tensor(spec.control_min), "u_max": torch.tensor(spec.control_max),
            "success": rec["success"], "goal_tolerance": spec.goal_tolerance, "dt": spec.dt}


def _plots(cfg: RunConfig, out: str, scene, episode, pos: dict, margins: dict, events: dict | None = None) -> None:
    """``margins.png`` for every scene; ``trajectories.png`` where the scene has spatial obstacles."""
    title = f"{cfg.scene}: {cfg.trials} trials, seed {cfg.seed}"
    try:
        report.plot_margins(os.path.join(out, "margins.png"), margins, scene.spec.dt, title=title, events=events,
                            units=scene.constraint_units(), names=scene.spec.constraint_names)
        spheres, boxes = scene.obstacle_spheres(episode), scene.obstacle_boxes(episode)
        first = pos[cfg.methods[0]]
        if spheres is not None and first.shape[-1] == 3:
            report.plot_trajectories(os.path.join(out, "trajectories.png"), pos, episode.goal[:, :3].cpu(),
                                     spheres[0].cpu(), spheres[1].cpu(), first[0],
                                     margin=float(getattr(scene, "d_safe", 0.0)), title=title,
                                     obstacle_half_extents=None if boxes is None else boxes[1].cpu())
    except ImportError as err:
        say(f"[plot] skipped: {err}")


def degradation(scene, rec: dict, per_trial: dict) -> tuple[dict, dict]:
    """The fault monitor's and the fallback's view of a rollout record: ``(per-trial, summary)``.

    Per trial (:func:`bundlewarp.metrics.monitor_metrics`; no monitor: nothing flagged): detection
    time, first block, latency, false alarm, share of steps in fallback. Summary entries
    (``{mean, std, n}``): ``violating_trials`` (count of trials with a true margin < 0 at some
    step), ``fallback_steps`` (share), ``slack_applied_steps`` (share of steps whose applied action
    is the filter's slack solution: on slack and not in fallback), ``detected_trials``, ``false_alarm_trials`` (counts),
    ``false_alarm_rate`` (share of trials), ``detect_latency`` (median s over detected faulted
    trials, n: how many), and ``detect_blocks`` (block name -> trials it was flagged first in)."""
    status = rec["status"]
    steps, n = status.shape
    fallback = rec.get("fallback", torch.zeros(steps, n, dtype=torch.bool))
    blocks = [b.name for b in scene.sensors.blocks]
    first = rec.get("monitor_first_detection", torch.full((n, len(blocks)), -1, dtype=torch.long))
    onset = rec.get("fault_onset", torch.full((n, len(blocks)), float("inf")))
    mon = metrics_mod.monitor_metrics(first, onset, fallback, scene.spec.dt)
    violating = per_trial["CSR"] < 1.0
    lat = mon["detect_latency"][~torch.isnan(mon["detect_latency"])]
    detected = ~torch.isnan(mon["detect_time"])

    def entry(value, count=n):
        return {"mean": float(value), "std": 0.0, "n": int(count)}

    summary = {
        "violating_trials": entry(violating.sum()),
        "fallback_steps": entry(fallback.float().mean(), fallback.numel()),
        "slack_applied_steps": entry(((status == 1) & ~fallback).float().mean(), status.numel()),
        "detected_trials": entry(detected.sum()),
        "false_alarm_trials": entry(mon["false_alarm"].sum()),
        "false_alarm_rate": entry(mon["false_alarm"].mean()),
        "detect_latency": entry(lat.median() if lat.numel() else float("nan"), lat.numel()),
        "detect_blocks": {blocks[int(b)]: int((mon["detect_block"] == b).sum())
                          for b in mon["detect_block"][detected].unique().tolist()},
    }
    return mon, summary


def run(cfg: RunConfig, root: str = "runs", tensorboard: bool = True) -> dict:
    """Run (or resume) the whole job; returns ``{method: summary}`` and writes every file.
    ``tensorboard``: log the dynamics training under ``<model folder>/tensorboard/`` (no result
    depends on it). Everything is checked before a folder is made."""
    cfg.validate()
    check_writable_folder(root, "out")
    # the trials' scene first: it checks the scene's own parameters before any folder is made
    scene = scale_noise(make(cfg.scene, cfg.trials, cfg.device, seed=cfg.seed, **cfg.sizes()["scene_params"]),
                        cfg.noise_scale)
    episode = scene.reset(cfg.seed)
    out = os.path.join(root, cfg.run_id())
    model_out = cfg.model_folder(root)
    os.makedirs(out, exist_ok=True)
    os.makedirs(model_out, exist_ok=True)
    report.write_json_atomic(os.path.join(out, "config.json"), {**dataclasses.asdict(cfg), "code": code_digest(),
                                                               "model_folder": model_out})
    say(f"run folder: {out}  (data and models: {model_out})")
    data = _stage_data(cfg, model_out)
    region = OperatingRegion.from_data(data, seed=cfg.seed)  # the fixed-bound layers' operating region
    models = {}
    summaries, per_trial, pos, margins, events, timings = {}, {}, {}, {}, {}, {}
    for name in cfg.methods:
        method = get_method(name)
        if method.model not in models:
            models[method.model] = _stage_model(cfg, model_out, data, method.model, scene, tensorboard)
        model, process_var, model_error, innovation_error = models[method.model]
        rec = _stage_eval(cfg, out, name, model, process_var, model_error, scene, episode, cfg.faults,
                          region=region, innovation_error=innovation_error, data=data)
        mrec = metric_record(scene, episode, rec)
        per_trial[name] = metrics_mod.compute(mrec)
        summaries[name] = metrics_mod.summarize(per_trial[name])
        summaries[name]["filter_slack_steps"] = {"mean": float((rec["status"] == 1).float().mean()), "std": 0.0,
                                                 "n": int(rec["status"].numel())}
        summaries[name]["filter_failed_steps"] = {"mean": float((rec["status"] == 2).float().mean()), "std": 0.0,
                                                  "n": int(rec["status"].numel())}
        timings[name] = float(rec["seconds"])
        summaries[name]["MMC"]["min"] = float(per_trial[name]["MMC"].min())
        mon, degraded = degradation(scene, rec, per_trial[name])
        per_trial[name].update(mon)
        summaries[name].update(degraded)
        events[name] = {"detect": mon["detect_time"], "fallback": rec.get("fallback")}
        pos[name] = mrec["pos"]
        margins[name] = rec["h"]
    report.write_json_atomic(os.path.join(out, "metrics.json"), summaries)
    report.write_json_atomic(os.path.join(out, "timings.json"), {"eval_seconds": timings})
    report.write_csv_atomic(os.path.join(out, "metrics.csv"), summaries)
    report.write_trials_csv_atomic(os.path.join(out, "trials.csv"), per_trial)
    report.write_npz_atomic(os.path.join(out, "trajectories.npz"),
                            {**{f"pos_{k}": v.numpy() for k, v in pos.items()},
                             **{f"margin_{k}": v.numpy() for k, v in margins.items()},
                             "constraint_names": list(scene.spec.constraint_names),
                             "constraint_units": list(scene.constraint_units()),
                             "goal": episode.goal.cpu().numpy(), "obstacles": episode.obstacles.cpu().numpy()})
    _plots(cfg, out, scene, episode, pos, margins, events)
    table = report.format_table({k: {m: v[m] for m in metrics_mod.METRICS} for k, v in summaries.items()})
    print(f"nominal policy: {cfg.nominal_policy()}")
    print(table)
    print(report.format_safety_table(summaries, filtered={m for m in cfg.methods if get_method(m).safety != "pass"}))
    return summaries

