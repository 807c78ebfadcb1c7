"""``bundlewarp bench``: the benchmarks found by their ``run`` function, one JSON with the
side-by-side fields, references measured in the same run (or marked), bad input named. No
timing is asserted: only that the figures are there and agree with each other."""

import json
import math

from bundlewarp.cli import main
from bundlewarp.commands.bench import available, load

FIELDS = {"name", "case", "ours", "ours_s", "unit", "reference", "reference_s", "ratio", "reference_measured"}


def exit_status(argv) -> int:
    try:
        return main(argv)
    except SystemExit as err:
        return err.code


def test_every_benchmark_has_the_one_interface():
    names = available()
    assert {"filter", "filter_grad", "franka", "mpm", "rows"} <= set(names) and "monitor" not in names
    for name in names:
        assert callable(load(name).run)


def test_quick_filter_bench_writes_the_side_by_side_rows(tmp_path, capsys):
    out = tmp_path / "x.json"
    assert main(["bench", "--only", "filter", "--quick", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    rows = payload["rows"]
    assert payload["benchmarks"] == ["filter"] and payload["quick"] is True and "load_avg" in payload["machine"]
    refs = {r["reference"] for r in rows}
    assert {"DAQP loop (daqp.solve)", "ProxSuite BatchQP (exact settings)", "Clarabel loop"} <= refs
    for r in rows:
        assert FIELDS <= set(r) and r["name"] == "filter" and r["reference_measured"] is True
        assert r["ours_s"] > 0 and r["reference_s"] > 0
        assert math.isclose(r["ratio"], r["ours_s"] / r["reference_s"], rel_tol=1e-12)
        assert r["ours_max_err"] < 1e-9  # ours solves the same problems as DAQP, to rounding
    table = capsys.readouterr().out
    assert all(ref in table for ref in refs) and "N=256 n=7 c=4+box" in table


def test_a_recorded_reference_is_marked_in_the_table():
    lib = load("lib")
    rows = [lib.row("mpm", "case", "ours", 1e-3, "per step", "Genesis", 4e-3, False, reference_source="notes"),
            lib.row("rows", "case", "ours", 2e-6, "per world", "general", None, True)]
    assert rows[0]["ratio"] == 0.25 and rows[1]["ratio"] is None
    table = lib.format_table(rows)
    assert "Genesis *" in table and "not measured in this run" in table and "general *" not in table


def test_bad_input_is_named(tmp_path, capsys):
    assert exit_status(["bench", "--only", "nope", "--out", str(tmp_path / "x.json")]) == 2
    assert "only: unknown benchmark(s) ['nope']" in capsys.readouterr().err
    assert exit_status(["bench", "--only", "filter", "--out", str(tmp_path)]) == 2
    assert "out:" in capsys.readouterr().err


def test_sweep_cost_plans_its_run_with_the_sweeps_planner():
    from bundlewarp.experiments import reproduce as rp
    bench = load("sweep_cost")
    cfg, configs = bench.plan("quadrotor", trials=3, methods=["none", "mcbf"])
    sweep = rp.plan_runs(rp.experiments(), rp.Plan(scale="quick", scenes=("quadrotor",)))
    assert configs == sweep and cfg.methods == ("none", "mcbf") and cfg.trials == 3 and cfg.seed == 0
    # the quick sweep's quadrotor horizon (not the protocol's), as every sweep run of the scene has
    assert cfg.sizes()["horizon"] == rp.HORIZON["quick"]["quadrotor"] == configs[0].sizes()["horizon"]
    default, _ = bench.plan("quadrotor")
    assert default.trials == rp.TRIALS["quick"]["quadrotor"] and set(default.methods) == {
        m for c in configs for m in c.methods}
    # Σ runs × methods of horizon × CPU per step: a run's own horizon, else the protocol's; uncosted 0
    runs = [rp.RunConfig(scene="quadrotor", methods=("none", "mcbf"), horizon=10),
            rp.RunConfig(scene="quadrotor", methods=("none", "gp-mpc"))]
    assert runs[1].sizes()["horizon"] is None  # the protocol's
    total = bench.sweep_cpu_seconds(runs, {"none": 1e-3, "mcbf": 2e-3}, 99)
    assert math.isclose(total, 10 * 3e-3 + 99 * 1e-3)
    # a method's one-time cost (its layer's construction) counts once per run it is in
    total = bench.sweep_cpu_seconds(runs, {"none": 1e-3, "mcbf": 2e-3}, 99, once={"mcbf": 5.0, "gp-mpc": 7.0})
    assert math.isclose(total, 10 * 3e-3 + 99 * 1e-3 + 5.0 + 7.0)


def test_the_shared_timer_warms_up_then_takes_the_median_of_each_repeats_mean():
    timed = load("lib").timed
    calls = []
    wall, cpu, out = timed(lambda: calls.append(len(calls)) or len(calls), repeats=3, calls=4)
    assert len(calls) == 1 + 3 * 4 and out == len(calls)   # one warm-up, then repeats × calls
    assert wall >= 0 and cpu >= 0 and math.isfinite(wall) and math.isfinite(cpu)
