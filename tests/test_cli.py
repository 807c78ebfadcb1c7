"""The command line as a user meets it: help that names every option with its unit and default,
one-line errors before any folder is made, Ctrl-C, Warp's lines kept off stdout, --quiet, damaged
stage files recomputed, and metrics.json byte-identical between identical runs."""

import argparse
import os
import re
import subprocess
import sys

import pytest

from bundlewarp import cli
from bundlewarp.cli import main
from bundlewarp.sensors import parse_fault

TINY = ["run", "quadrotor", "--scale", "quick", "--trials", "2", "--horizon", "12", "--seed", "3",
        "--method", "none,mcbf"]


def _subcommand_parsers():
    parser, _ = cli._parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return parser, sub.choices


def test_every_option_of_every_command_has_help_and_shows_its_default(capsys):
    parser, commands = _subcommand_parsers()
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    top = capsys.readouterr().out
    assert all(name in top for name in commands) and "--version" in top
    for name, sp in commands.items():
        text = sp.format_help()
        for action in sp._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            flag = action.option_strings[0] if action.option_strings else action.dest
            assert action.help, f"{name} {flag}: no help"
            shown = sp._get_formatter()._get_help_string(action)
            meaningful = action.default not in (None, False) and action.option_strings
            assert not meaningful or "default" in shown, f"{name} {flag}: default {action.default!r} not shown"
        assert "%(" not in text


def test_run_help_states_units_seed_range_and_every_fault_kind(capsys):
    _, commands = _subcommand_parsers()
    text = " ".join(commands["run"].format_help().split())
    assert "0 <= seed < 2**32" in text and "(default: 0)" in text
    assert "repeat the option" in text and "seconds" in text and "scale" in text
    with pytest.raises(ValueError) as err:
        parse_fault("wobble:1")
    kinds = re.findall(r"'(\w+)'", str(err.value).split("accepted:")[1])
    assert len(kinds) >= 6
    for kind in kinds:
        assert f"{kind}:" in text, kind


@pytest.mark.parametrize("args, param", [
    (["--device", "tpu"], "device"),
    (["--device", "cuda:7"], "device"),
    (["--seed", "-1"], "seed"),
    (["--seed", str(2**32)], "seed"),
    (["--trials", "0"], "trials"),
    (["--method", "magic"], "method"),
    (["--fault", "wobble:1"], "fault"),
    (["--fault", "dropout:1.5"], "fault"),
    (["--obstacles", "0"], "obstacles"),  # a scene's own parameter, checked when the scene is made
])
def test_bad_run_input_is_one_line_before_any_folder_is_made(tmp_path, capsys, args, param):
    out = tmp_path / "out"
    assert main(TINY + ["--out", str(out)] + args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("bundlewarp: error: ") and param in err, err
    assert "accepted" in err
    assert not out.exists()


def test_out_that_is_a_file_or_unwritable_is_refused(tmp_path, capsys):
    afile = tmp_path / "results.txt"
    afile.write_text("not a folder")
    for argv in (TINY + ["--out", str(afile)], TINY + ["--out", str(afile / "below")],
                 ["train-policy", "quadrotor", "--out", str(afile)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "out:" in err and "is a file" in err and len(err.strip().splitlines()) == 1
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert main(TINY + ["--out", str(locked / "runs")]) == 2
        assert "not writable" in capsys.readouterr().err


def test_train_policy_rejects_a_bad_seed_and_device(tmp_path, capsys):
    for args, param in ((["--seed", str(2**32)], "seed"), (["--device", "tpu"], "device")):
        assert main(["train-policy", "quadrotor", "--out", str(tmp_path / "p")] + args) == 2
        assert param in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_train_policy_names_an_unreadable_model_run(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{ truncated")
    assert main(["train-policy", "quadrotor", "--model-run", str(tmp_path), "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip()
    assert "model-run" in err and "config.json is unreadable" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("method", [[], ["--method", "safe-rl"]])
def test_train_policy_reads_the_models_data_once_for_the_model_and_the_safety_layer(tmp_path, monkeypatch, capsys,
                                                                                   method):
    import torch

    from bundlewarp.experiments import episode, runner
    from bundlewarp.training import policy as policy_training

    torch.save({"u": torch.zeros(2, 1, 1)}, tmp_path / "data.pt")
    reads, given = [], {}
    real_load = torch.load

    def counting_load(f, *args, **kwargs):
        reads.append(str(f))
        return real_load(f, *args, **kwargs)

    def layer(scene, method, model, settings, model_error, data=None):
        given["layer"] = data

    monkeypatch.setattr(torch, "load", counting_load)
    monkeypatch.setattr(runner, "_stage_model", lambda cfg, out, data, loss, scene, tensorboard=True:
                        (given.setdefault("model", data), None, None, None))
    monkeypatch.setattr(episode, "safety_layer", layer)
    monkeypatch.setattr(policy_training, "train_policy", lambda *args, **kwargs: {"updates": 0})
    assert main(["train-policy", "grid", "--model-run", str(tmp_path), "--out", str(tmp_path / "p")] + method) == 0
    assert [r for r in reads if r.endswith("data.pt")] == [str(tmp_path / "data.pt")]
    assert given["layer"] is given["model"] and torch.equal(given["layer"]["u"], torch.zeros(2, 1, 1))


def test_ctrl_c_says_how_to_resume_and_exits_130(monkeypatch, capsys):
    from bundlewarp.commands import list as list_command

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(list_command, "main", interrupted)
    assert main(["list"]) == 130
    assert "interrupted; rerun the same command to resume" in capsys.readouterr().err


def test_a_failing_file_operation_is_one_line_and_exit_1(monkeypatch, capsys):
    from bundlewarp.commands import list as list_command

    def disk_full(args):
        raise OSError(28, "No space left on device", "/runs/x/data.pt")

    monkeypatch.setattr(list_command, "main", disk_full)
    assert main(["list"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "No space left on device" in err and "/runs/x/data.pt" in err


def test_table_names_a_damaged_or_unfinished_run_folder(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text('{"mcbf": {"SR": ')  # truncated
    (run / "config.json").write_text('{"scene": "quadrotor"}')
    assert main(["table", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("bundlewarp: error: runs:") and "unreadable" in err
    (run / "config.json").unlink()
    assert main(["table", str(run)]) == 2
    assert "config.json is missing" in capsys.readouterr().err


def _cli(args, env_extra=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "bundlewarp.cli", *args], capture_output=True, text=True, env=env,
                          timeout=600)


def _run_folder(root):
    (name,) = [d for d in os.listdir(root) if d != "models"]
    return os.path.join(root, name)


def test_identical_runs_give_identical_metrics_and_damaged_stages_are_recomputed(tmp_path):
    first = _cli(TINY + ["--out", str(tmp_path / "a")])
    assert first.returncode == 0, first.stderr
    # Warp's banner and module-load lines went to stderr; stdout is the results alone
    assert "Warp" in first.stderr and "Warp" not in first.stdout and "Module" not in first.stdout
    assert first.stdout.startswith("nominal policy:")
    run_a = _run_folder(tmp_path / "a")
    metrics_a = open(os.path.join(run_a, "metrics.json"), "rb").read()
    assert b"seconds" not in metrics_a
    timings = open(os.path.join(run_a, "timings.json")).read()
    assert '"none"' in timings and '"mcbf"' in timings
    (model_a,) = [os.path.join(tmp_path / "a", "models", d) for d in os.listdir(tmp_path / "a" / "models")]
    assert not os.path.exists(os.path.join(model_a, "data.partial.pt"))  # removed once data.pt was kept
    assert os.listdir(os.path.join(model_a, "tensorboard", "bundle"))  # the training's log

    second = main(TINY + ["--out", str(tmp_path / "b"), "--no-tensorboard"])  # in process, no log
    assert second == 0
    run_b = _run_folder(tmp_path / "b")
    assert open(os.path.join(run_b, "metrics.json"), "rb").read() == metrics_a
    assert open(os.path.join(run_b, "metrics.csv"), "rb").read() == open(os.path.join(run_a, "metrics.csv"), "rb").read()
    (model_b,) = [os.path.join(tmp_path / "b", "models", d) for d in os.listdir(tmp_path / "b" / "models")]
    assert not os.path.exists(os.path.join(model_b, "tensorboard"))

    # damaged stage files: named, moved aside, recomputed, the same numbers; --quiet: no stage lines
    rec = os.path.join(run_a, "eval-guidance-mcbf.pt")
    model_file = os.path.join(model_a, "model-bundle.pt")
    for path in (rec, model_file):
        data = open(path, "rb").read()
        open(path, "wb").write(data[: len(data) // 3])
    third = _cli(TINY + ["--out", str(tmp_path / "a"), "--quiet"])
    assert third.returncode == 0, third.stderr
    for path in (rec, model_file):
        assert f"{path} is unreadable" in third.stderr and os.path.exists(path + ".corrupt")
    assert "[data]" not in third.stderr and "[eval" not in third.stderr and "Warp 1." not in third.stderr
    assert open(os.path.join(run_a, "metrics.json"), "rb").read() == metrics_a
