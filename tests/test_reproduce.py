"""bundlewarp reproduce: the sweep's plan, its command lines, the Ray and local backends."""

import dataclasses
import os

import pytest
import torch

from bundlewarp.cli import _parser
from bundlewarp.dynamics import NeuralODE
from bundlewarp.experiments import reproduce as rp
from bundlewarp.experiments.runner import RunConfig
from bundlewarp.experiments.variants import FixedFiberLayer, scale_noise
from bundlewarp.loop import ClosedLoop
from bundlewarp.safety.cbf import CBFLayer
from bundlewarp.scenes import make


def test_plan_merges_runs_that_differ_only_in_methods():
    plan = rp.Plan(scenes=("grid",), seeds=2, methods=("none", "cbf", "mcbf", "mcbf-fixedfiber"))
    configs = rp.plan_runs(rp.experiments(["main", "variants", "patterns"]), plan)
    keys = [rp.run_key(c) for c in configs]
    assert len(keys) == len(set(keys)) == 2 + 2 * len(rp.PATTERNS)
    nominal = [c for c in configs if not c.faults]
    assert all(c.methods == ("none", "cbf", "mcbf", "mcbf-fixedfiber") for c in nominal)
    assert {c.seed for c in nominal} == {0, 1}


def test_default_methods_leave_out_those_that_need_a_trained_policy():
    plan = rp.Plan(scenes=("reactor",))
    names = plan.methods_for("reactor")
    assert "mcbf" in names and "safe-rl" not in names and not any(rp.METHODS[m].needs_checkpoint for m in names)
    assert not set(names) & set(rp.VARIANT_METHODS)


def test_run_command_parses_back_to_the_same_run():
    cfg = RunConfig(scene="reactor", methods=("none", "mcbf"), trials=7, seed=3, scale="quick",
                    faults=("delay:0.1",), horizon=12, noise_scale=2.0, learning="rollout")
    args = _parser()[0].parse_args(rp.run_command(cfg, "some/root").split()[1:])
    assert (args.scene, args.trials, args.seed, args.scale, args.fault, args.horizon, args.noise_scale, args.learning,
            args.out) == ("reactor", 7, 3, "quick", ["delay:0.1"], 12, 2.0, "rollout", "some/root")
    assert args.method == ["none,mcbf"]


def test_bad_plans_are_named():
    with pytest.raises(ValueError, match="scenes"):
        rp.Plan(scenes=("moon",))
    with pytest.raises(ValueError, match="seeds"):
        rp.Plan(seeds=0)
    with pytest.raises(ValueError, match="methods"):
        rp.Plan(methods=("ours",))
    with pytest.raises(ValueError, match="experiments"):
        rp.experiments(["main", "tables"])
    with pytest.raises(ValueError, match="backend"):
        rp.execute([], "x", backend="dask")


def test_fixed_fiber_reduces_to_the_adaptive_one_where_the_radius_is_the_constant():
    """The fixed-fiber filter on δ̄ = the largest radius of this step gives mcbf's action in the
    world whose radius is δ̄ and a margin at least mcbf's in every world; a wider δ̄ moves it."""
    scene = make("reactor", 6, seed=1)
    torch.manual_seed(0)
    model = NeuralODE(scene.spec.learn_dim, scene.spec.control_dim)
    loop = ClosedLoop(scene, model, torch.full((scene.spec.learn_dim,), 1e-3), seed=2)
    obs = loop.reset(scene.reset(1))
    u_nom = torch.tensor(scene.spec.control_max).expand(6, -1).clone()
    u_a, info_a = CBFLayer(scene, model, measurement_aware=True).act(obs, u_nom)
    radius, top = obs.z_radius.amax(0), obs.z_radius[:, 0].argmax()
    assert torch.equal(obs.z_radius[top], radius)
    u_f, info_f = FixedFiberLayer(CBFLayer(scene, model, measurement_aware=True), radius).act(obs, u_nom)
    u_w, info_w = FixedFiberLayer(CBFLayer(scene, model, measurement_aware=True), 50 * radius).act(obs, u_nom)
    assert torch.allclose(u_f[top], u_a[top], rtol=1e-6, atol=1e-6)
    assert (info_f.margin >= info_a.margin - 1e-6).all() and (info_f.margin > info_a.margin + 1e-4).any()
    assert (info_w.margin > 10 * info_a.margin).all() and not torch.allclose(u_w, u_a, atol=1e-3)


def test_scale_noise_scales_the_fiber_and_refuses_scenes_without_a_sigma():
    scene = make("reactor", 3, seed=0)
    x = scene.reset(0).x0
    before = scene.sensors.radius(x)
    after = scale_noise(scene, 2.5).sensors.radius(x)
    assert torch.allclose(after, 2.5 * before)

    class NoSigma:  # a scene whose sensors have no scalar σ
        sensors = object()
        spec = dataclasses.make_dataclass("Spec", [("name", str)])("elsewhere")

    with pytest.raises(ValueError, match="noise_scale"):
        scale_noise(NoSigma(), 2.0)
    assert scale_noise(NoSigma, 1.0) is NoSigma
    with pytest.raises(ValueError, match="noise_scale"):
        RunConfig(scene="reactor", noise_scale=0.0).validate()
    assert RunConfig(scene="reactor", noise_scale=2.0).model_id() != RunConfig(scene="reactor").model_id()


def _tables(out):
    """Every result table's CSV (the runs' cost aside: timings differ)."""
    return {f: open(os.path.join(out, f)).read() for f in sorted(os.listdir(out))
            if f.endswith(".csv") and f != "cost.csv"}


def test_ray_sweep_matches_the_local_one_and_resumes(tmp_path):
    """A two-run sweep (two seeds of a tiny reactor run) as Ray tasks on a local 2-CPU cluster, and
    the same sweep in process: the same REPORT tables; a second local sweep reuses every folder."""
    ray = pytest.importorskip("ray")
    plan = rp.Plan(scale="quick", scenes=("reactor",), seeds=2, trials=2, horizon=6, methods=("none", "mcbf"))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        report = rp.reproduce(plan, str(tmp_path / "ray"), backend="ray", names=["main"], progress=False)
    finally:
        ray.shutdown()
    local = rp.reproduce(plan, str(tmp_path / "local"), names=["main"], progress=False)
    assert os.path.isfile(report) and os.path.isfile(os.path.join(tmp_path, "ray", "main.png"))
    tables = _tables(tmp_path / "ray")
    assert tables and tables == _tables(tmp_path / "local")
    assert "mcbf" in tables["main-reactor.csv"] and "bundlewarp run reactor" in open(local).read()
    runs = tmp_path / "local" / "runs"
    stamps = {d: os.path.getmtime(runs / d / "metrics.json") for d in os.listdir(runs) if d != "models"}
    assert len(stamps) == 2
    rp.reproduce(plan, str(tmp_path / "local"), names=["main"], progress=False)
    assert stamps == {d: os.path.getmtime(runs / d / "metrics.json") for d in stamps}


def test_simple_connection_is_the_kalman_gain_frozen_at_one_radius():
    """Where δ = the constant radius the simple and the complex connection make the same estimate;
    a wider reading gets the constant (larger) gain instead of a smaller one; a lost channel none."""
    from bundlewarp.bundle import ConnectionEstimator
    from bundlewarp.experiments.variants import constant_connection

    torch.manual_seed(0)
    model = NeuralODE(3, 2)
    x, u, y = torch.randn(4, 3), torch.rand(4, 2), torch.randn(4, 3)
    pv, dt, r0 = torch.full((3,), 0.05), 0.1, torch.tensor([0.2, 0.1, 0.3])
    radius = r0.expand(4, -1).clone()
    radius[1] *= 4.0
    radius[2, 0] = float("inf")
    kalman = ConnectionEstimator(model, dt, process_var=pv).update(x, u, y, radius)
    simple = constant_connection(model, dt, pv, r0).update(x, u, y, radius)
    prior = ConnectionEstimator(model, dt, process_var=pv).step(model, x, u, dt)
    assert torch.allclose(simple[[0, 3]], kalman[[0, 3]]) and torch.allclose(simple[2, 0], kalman[2, 0])
    assert torch.allclose(simple[2, 0], prior[2, 0])  # the lost channel: no correction
    assert ((simple[1] - prior[1]).abs() > (kalman[1] - prior[1]).abs()).all()


def test_report_tables_hold_each_methods_seed_interval(tmp_path):
    """Report sections built from given per-seed metrics: every method of every run appears with
    the mean ± 95 % Student-t half-width of its seeds' values; CSVs and figures are written."""
    from bundlewarp.experiments.compare import seed_interval

    plan = rp.Plan(scenes=("grid", "reactor"), seeds=3, methods=("none", "mcbf", "cbf", "mcbf-fixedfiber",
                                                                 "mcbf-simpleconn"))
    chosen = rp.experiments(["main", "noise", "patterns", "variants"])
    results, value = {}, {}
    for i, cfg in enumerate(rp.plan_runs(chosen, plan)):
        metrics = {}
        for j, m in enumerate(cfg.methods):
            v = {name: {"mean": float((i * 7 + j * 3 + k) % 11), "std": 0.0, "n": 5}
                 for k, name in enumerate(rp.METRIC_COLUMNS)}
            metrics[m] = v
            value[(rp.run_key(cfg), m)] = v
        results[rp.run_key(cfg)] = (str(tmp_path), metrics)
    path = rp.reproduce_report(plan, chosen, results, str(tmp_path), wall_seconds=1.0, invocation="test")
    text = open(path).read()
    for sc in plan.scenes:
        keys = [rp.run_key(plan.config(sc, s, ())) for s in range(3)]
        mean, hw, _ = seed_interval([value[(k, "mcbf")]["SR"]["mean"] for k in keys])
        assert f"| mcbf | {mean:.1f} ± {hw:.1f} |" in text
        assert os.path.isfile(tmp_path / f"main-{sc}.csv") and os.path.isfile(tmp_path / f"noise-{sc}.csv")
    assert os.path.isfile(tmp_path / "main.png") and os.path.isfile(tmp_path / "noise.png")
    assert "bundlewarp run grid --scale quick" in text and "simple connection" in text
    assert "Produced by `test` in" in text and "| scene | runs of |" in text  # the cost table (no cost files here)
    text = open(rp.reproduce_report(plan, chosen, results, str(tmp_path), wall_seconds=None, invocation="test")).read()
    assert "Built by `test` from the finished runs it found (no run made" in text


def test_finished_runs_are_found_whatever_code_made_them(tmp_path):
    """A report-only sweep finds a run folder by its config (code digest aside), skips one that
    lacks an asked method, and takes the newest of two."""
    import json

    plan = rp.Plan(scenes=("reactor",), seeds=2, methods=("none", "mcbf"))
    configs = rp.plan_runs(rp.experiments(["main"]), plan)

    def folder(name, cfg, methods, stamp):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({**dataclasses.asdict(cfg), "code": name, "model_folder": "m"}))
        (d / "metrics.json").write_text(json.dumps({m: {"SR": {"mean": stamp, "std": 0, "n": 1}} for m in methods}))
        os.utime(d / "metrics.json", (stamp, stamp))

    folder("old", configs[0], ("none", "mcbf"), 1000.0)
    folder("new", configs[0], ("none", "mcbf"), 2000.0)
    folder("partial", configs[1], ("none",), 3000.0)
    found = rp.finished_runs(configs, str(tmp_path))
    assert list(found) == [rp.run_key(configs[0])]
    assert found[rp.run_key(configs[0])][0] == str(tmp_path / "new")


def test_sweep_progress_is_silenced_by_quiet(capsys):
    """Off a terminal the sweep says one line per finished run (done/total, time left); after
    set_quiet nothing; the command line takes --quiet and --jobs."""
    from bundlewarp.experiments import sweep
    from bundlewarp.progress import progress, set_quiet

    cfg = RunConfig(scene="grid")
    with progress(2, "reproduce") as bar:  # stderr is not a terminal here: no bar drawn
        tally = sweep._Tally(bar, 2, lines=True)
        tally.running([cfg])
        tally.done(cfg)
    assert "[reproduce] 1/2 runs done" in capsys.readouterr().err
    set_quiet(True)
    try:
        with progress(2, "reproduce") as bar:
            tally = sweep._Tally(bar, 2, lines=True)
            tally.running([cfg])
            tally.done(cfg)
    finally:
        set_quiet(False)
    assert capsys.readouterr().err == ""
    args = _parser()[0].parse_args(["reproduce", "--out", "x", "--quiet", "--jobs", "2"])
    assert args.quiet and args.jobs == 2
    with pytest.raises(ValueError, match="jobs"):
        sweep.execute([], "x", backend="ray", jobs=2)


def test_two_jobs_make_the_same_report_and_record_native_output_and_cost(tmp_path):
    """A two-run sweep in two worker processes gives the tables of the in-process sweep; each run
    folder's log holds Warp's start-up lines (written below Python, to the file descriptors) and
    its cost file the task's wall and CPU seconds; the report's cost table counts both runs."""
    plan = rp.Plan(scale="quick", scenes=("reactor",), seeds=2, trials=2, horizon=4, methods=("none",))
    rp.reproduce(plan, str(tmp_path / "one"), names=["main"], progress=False)
    report = rp.reproduce(plan, str(tmp_path / "two"), names=["main"], progress=False, jobs=2)
    assert _tables(tmp_path / "two") == _tables(tmp_path / "one")
    runs = tmp_path / "two" / "runs"
    folders = [runs / d for d in os.listdir(runs) if d != "models"]
    assert len(folders) == 2
    for f in folders:
        cost = rp.run_cost(str(f))
        assert 0 < cost["cpu_s"] and 0 < cost["wall_s"]
        assert "Warp" in (f / "reproduce.log").read_text()
    assert "| reactor | nominal | 2 |" in open(report).read()


def test_policy_return_curves_are_banded_over_seeds(tmp_path):
    """Two seeds of a train-policy learning curve: one label, the last return as their mean ± the
    95 % Student-t half-width; a file without the curve's columns is refused by name."""
    from bundlewarp.experiments.compare import seed_interval

    paths = []
    for seed, returns in ((0, (-90.0, -40.0, 5.0)), (1, (-80.0, -30.0, 15.0, 20.0))):
        d = tmp_path / f"policy-quadrotor-quick-seed{seed}"
        d.mkdir()
        lines = ["episode,transitions,return,CSR,intervention_rate"]
        lines += [f"{i},{6400 * (i + 1)},{r},1.0,0.5" for i, r in enumerate(returns)]
        (d / "learning_curve.csv").write_text("\n".join(lines) + "\n")
        paths.append(str(d / "learning_curve.csv"))
    plan = rp.Plan(scenes=("reactor",), seeds=1, policy_curves=tuple(paths))
    sec = rp._build_convergence(plan, {}, str(tmp_path))
    header, rows = sec.tables["convergence-policy"]
    mean, hw, _ = seed_interval([5.0, 15.0])
    assert rows == [["policy-quadrotor-quick", 3, "19200", f"{-85.0:.4g}", f"{mean:.4g} ± {hw:.2g}", "100.0", "50.0", 2]]
    assert os.path.isfile(tmp_path / "convergence.png")
    (tmp_path / "bad.csv").write_text("episode,return\n0,1\n")
    with pytest.raises(ValueError, match="policy_curves"):
        rp.policy_curves([str(tmp_path / "bad.csv")])
    with pytest.raises(ValueError, match="policy_curves"):
        rp.Plan(policy_curves=(str(tmp_path / "missing.csv"),))
