"""End to end through the CLI at a tiny scale: files written, table printed, stages resumed, and
bad input rejected with a message naming the parameter."""

import json
import os

import pytest
import torch

from bundlewarp.cli import main
from bundlewarp.experiments.runner import RunConfig


ARGS = ["run", "quadrotor", "--scale", "quick", "--trials", "3", "--horizon", "40", "--seed", "5"]


def test_run_writes_results_and_resumes(tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "runs")
    assert main(ARGS + ["--out", out]) == 0
    table = capsys.readouterr().out
    for name in ("none", "cbf", "mcbf", "SR", "CSR", "MMC", "ACM", "CS"):
        assert name in table
    (run_dir,) = [os.path.join(out, d) for d in os.listdir(out) if d != "models"]
    (model_dir,) = [os.path.join(out, "models", d) for d in os.listdir(os.path.join(out, "models"))]
    for f in ("config.json", "eval-guidance-none.pt", "eval-guidance-cbf.pt", "eval-guidance-mcbf.pt",
              "metrics.json", "metrics.csv", "trials.csv", "trajectories.npz", "trajectories.png", "margins.png"):
        assert os.path.getsize(os.path.join(run_dir, f)) > 0, f
    for f in ("data.pt", "model-bundle.pt"):
        assert os.path.getsize(os.path.join(model_dir, f)) > 0, f
    summary = json.load(open(os.path.join(run_dir, "metrics.json")))
    assert set(summary) == {"none", "cbf", "mcbf"}
    assert 0.0 <= summary["mcbf"]["CSR"]["mean"] <= 100.0
    rec = torch.load(os.path.join(run_dir, "eval-guidance-mcbf.pt"))
    assert rec["pos"].shape == (41, 3, 3) and rec["z"].shape == (41, 3, 6) and rec["u"].shape == (40, 3, 3)
    assert "x" not in rec  # the full true state is not stored
    assert (rec["status"] >= 0).all()  # the filter ran and reported a status every step
    files = [os.path.join(model_dir, "data.pt"), os.path.join(model_dir, "model-bundle.pt"),
             os.path.join(run_dir, "eval-guidance-mcbf.pt")]
    stamps = {f: os.path.getmtime(f) for f in files}
    # a second identical command reuses every stage and reports the same numbers
    assert main(ARGS + ["--out", out]) == 0
    err = capsys.readouterr().err
    assert "reusing" in err
    assert stamps == {f: os.path.getmtime(f) for f in stamps}
    assert json.load(open(os.path.join(run_dir, "metrics.json"))) == summary
    # another fault and trial count: a new run folder, the same data and model (not retrained)
    assert main(["run", "quadrotor", "--scale", "quick", "--trials", "2", "--horizon", "10", "--seed", "5",
                 "--method", "mcbf", "--fault", "bias:0.5", "--out", out]) == 0
    err = capsys.readouterr().err
    assert "[data] reusing" in err and "[train:bundle] reusing" in err
    assert len([d for d in os.listdir(out) if d != "models"]) == 2 and len(os.listdir(os.path.join(out, "models"))) == 1
    # after a code change, --models evaluates against the existing model folder instead of retraining
    from bundlewarp.experiments import runner
    monkeypatch.setattr(runner, "code_digest", lambda: "another version")
    assert main(ARGS + ["--method", "mcbf", "--models", model_dir, "--out", out]) == 0
    err = capsys.readouterr().err
    assert "[data] reusing" in err and "[train:bundle] reusing" in err
    assert len(os.listdir(os.path.join(out, "models"))) == 1 and stamps == {f: os.path.getmtime(f) for f in stamps}
    assert main(["run", "quadrotor", "--scale", "quick", "--seed", "6", "--models", model_dir, "--out", out]) == 2
    assert "models" in capsys.readouterr().err  # another seed's folder is refused
    monkeypatch.undo()
    # the same command from scratch, after other work moved the global random stream: the same
    # model and the same numbers (deterministic under the seed)
    torch.rand(1000)
    out2 = str(tmp_path / "again")
    assert main(ARGS + ["--out", out2]) == 0
    (run_dir2,) = [os.path.join(out2, d) for d in os.listdir(out2) if d != "models"]
    (model_dir2,) = [os.path.join(out2, "models", d) for d in os.listdir(os.path.join(out2, "models"))]
    first, second = (torch.load(os.path.join(d, "model-bundle.pt"))["state_dict"] for d in (model_dir, model_dir2))
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert json.load(open(os.path.join(run_dir2, "metrics.json")))["mcbf"]["CSR"] == summary["mcbf"]["CSR"]


def test_bad_input_is_named(capsys):
    assert main(["run", "submarine", "--trials", "2"]) == 2
    assert "scene" in capsys.readouterr().err
    assert main(["run", "quadrotor", "--method", "magic"]) == 2
    assert "method" in capsys.readouterr().err
    assert main(["run", "quadrotor", "--fault", "wobble:1"]) == 2
    assert "fault" in capsys.readouterr().err
    assert main(["run", "building", "--obstacles", "3"]) == 2  # a scene without spatial obstacles
    assert "scene_params" in capsys.readouterr().err
    assert main(["run", "quadrotor", "--models", "/nonexistent/models/x"]) == 2
    assert "models" in capsys.readouterr().err
    with pytest.raises(ValueError, match="trials"):
        RunConfig(scene="quadrotor", trials=0).validate()
    with pytest.raises(ValueError, match="scale"):
        RunConfig(scene="quadrotor", scale="huge").validate()


def test_scene_run_scales_override_the_defaults(monkeypatch):
    from bundlewarp.scenes.quadrotor import QuadrotorScene

    monkeypatch.setattr(QuadrotorScene, "RUN_SCALES", {"quick": {"data_steps": 7, "horizon": 11,
                                                                 "scene_params": {"substeps": 2}}})
    quick = RunConfig(scene="quadrotor", scale="quick").sizes()
    assert quick["data_steps"] == 7 and quick["horizon"] == 11 and quick["scene_params"] == {"substeps": 2}
    assert quick["data_worlds"] == 16  # not overridden: the runner's default
    own = RunConfig(scene="quadrotor", scale="quick", horizon=5, scene_params={"substeps": 4}).sizes()
    assert own["horizon"] == 5 and own["scene_params"] == {"substeps": 4}  # the config's own win
    assert RunConfig(scene="quadrotor", scale="paper").sizes()["horizon"] is None
    monkeypatch.setattr(QuadrotorScene, "RUN_SCALES", {"quick": {"epochs": 3}})
    with pytest.raises(ValueError, match="unknown keys"):
        RunConfig(scene="quadrotor", scale="quick").sizes()


def test_run_id_changes_with_the_code(monkeypatch):
    from bundlewarp.experiments import runner

    cfg = RunConfig(scene="quadrotor", scale="quick")
    assert cfg.run_id() == RunConfig(scene="quadrotor", scale="quick", methods=("mcbf",)).run_id()
    first = cfg.run_id()
    monkeypatch.setattr(runner, "code_digest", lambda: "another version")
    assert cfg.run_id() != first


def test_model_error_bound_is_the_worst_world_bias_or_a_residual_quantile():
    from bundlewarp.experiments.runner import _model_error_bound
    from bundlewarp.training.data import DynamicsDataset

    T, N = 400, 4
    g = torch.Generator().manual_seed(0)
    bias = torch.tensor([0.1, -0.3, 0.2, 0.0])  # per world, channel 0
    zdot = torch.randn(T, N, 2, generator=g) * torch.tensor([0.01, 1.0])
    zdot[..., 0] += bias
    ds = DynamicsDataset(torch.zeros(T * N, 2), torch.zeros(T * N, 1), zdot.reshape(-1, 2), torch.ones(T * N, 2))
    model = lambda z, u: torch.zeros_like(z)  # noqa: E731 - residual = -zdot
    bound = _model_error_bound(model, ds, N)
    assert abs(bound[0] - 0.3) < 0.01  # the worst world's mean
    assert bound[1] < 0.2  # zero-mean noise averages out of the bias bound
    q = _model_error_bound(model, ds, N, quantile=0.95)
    assert abs(q[1] - 1.96) < 0.15  # |N(0, 1)| 95 % quantile
    assert q[0] >= bound[0]
    with pytest.raises(ValueError, match="model_error_quantile"):
        _model_error_bound(model, ds, N, quantile=1.5)


def test_degradation_summary_counts_violations_fallback_detections_and_false_alarms():
    from types import SimpleNamespace

    from bundlewarp.experiments.runner import degradation
    from bundlewarp.sensors import SensorBlock

    scene = SimpleNamespace(sensors=SimpleNamespace(blocks=(SensorBlock("loc", 3), SensorBlock("cam", 3))),
                            spec=SimpleNamespace(dt=0.5))
    status = torch.zeros(4, 3, dtype=torch.int8)
    status[:, 1] = 1  # world 1 on slack every step
    fallback = torch.zeros(4, 3, dtype=torch.bool)
    fallback[2:, 1] = True  # ... of which two steps were replaced by the fallback
    rec = {"status": status, "fallback": fallback,
           "monitor_first_detection": torch.tensor([[2, -1], [1, 3], [-1, -1]]),
           "fault_onset": torch.tensor([[0.5, 0.5], [1.0, 1.0], [float("inf")] * 2])}
    per_trial = {"CSR": torch.tensor([1.0, 0.9, 1.0])}
    mon, s = degradation(scene, rec, per_trial)
    assert s["violating_trials"] == {"mean": 1.0, "std": 0.0, "n": 3}
    assert s["fallback_steps"]["mean"] == pytest.approx(2 / 12)
    assert s["slack_applied_steps"]["mean"] == pytest.approx(2 / 12)
    assert s["detected_trials"]["mean"] == 2 and s["false_alarm_trials"]["mean"] == 1  # world 1 flagged at 0.5 s < 1 s
    assert s["detect_latency"] == {"mean": pytest.approx(0.5), "std": 0.0, "n": 1}
    assert s["detect_blocks"] == {"loc": 2}
    # a record without a monitor: nothing detected, nothing in fallback
    _, bare = degradation(scene, {"status": status}, per_trial)
    assert bare["detected_trials"]["mean"] == 0 and bare["fallback_steps"]["mean"] == 0
