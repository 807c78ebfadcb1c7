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


def test_run_command_parses_back_to_the_same_run():
    cfg = RunConfig(scene="reactor", methods=("none", "mcbf"), trials=7, seed=3, scale="quick",
                    faults=("delay:0.1",), horizon=12, noise_scale=2.0)
    args = _parser()[0].parse_args(rp.run_command(cfg, "some/root").split()[1:])
    assert (args.scene, args.trials, args.seed, args.scale, args.fault, args.horizon, args.noise_scale, args.out) == \
        ("reactor", 7, 3, "quick", ["delay:0.1"], 12, 2.0, "some/root")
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
    return {f: open(os.path.join(out, f)).read() for f in sorted(os.listdir(out)) if f.endswith(".csv")}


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
