"""The metrics table, the atomic JSON/CSV writers and the trajectory plot."""

import csv
import json
import math
import os
import sys

import pytest
import torch

from bundlewarp.atomic import write_atomic
from bundlewarp.experiments import report
from bundlewarp.metrics import METRICS, summarize


def summaries():
    ours = summarize({"SR": torch.tensor([1.0, 0.0, 1.0, 1.0]), "PL": torch.tensor([1.0, 2.0, 3.0, 4.0]),
                      "GRS": torch.tensor([10.0, float("nan"), 20.0, 30.0]),
                      "CS": torch.tensor([1e-5, 2e-5, 3e-5, 4e-5])})
    base = summarize({name: torch.tensor([0.5, 0.25]) for name in METRICS})
    return {"ours": ours, "baseline": base}


def test_table_has_one_aligned_row_per_method_with_mean_std():
    text = report.format_table(summaries())
    lines = text.splitlines()
    assert len(lines) == 4 and len({len(line) for line in lines}) == 1, text
    header, ours, base = lines[0], lines[2], lines[3]
    for name in METRICS:
        assert name in header
    assert ours.startswith("ours") and base.startswith("baseline")
    assert "75.0±50.0" in ours                # SR in percent, sample std
    assert "20.0±10.0 [3]" in ours            # GRS over the 3 trials that reached the goal
    assert "2.5e-05±1.3e-05" in ours          # tiny values keep their digits
    assert ours.split()[1] == "4" and ours.count(" - ") >= 5   # n column; missing metrics shown as "-"
    assert "0.375±0.177" in base and "37.5±17.7" in base


def test_table_rejects_empty_rows():
    with pytest.raises(ValueError, match="rows"):
        report.format_table({})


def test_json_is_strict_atomic_and_overwrites(tmp_path):
    path = tmp_path / "out" / "summary.json"
    report.write_json_atomic(path, {"old": 1})
    report.write_json_atomic(path, {"ours": summaries()["ours"], "x": torch.tensor([1.5, float("nan")]),
                                    "k": (1, 2)})

    def no_constants(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    data = json.loads(path.read_text(), parse_constant=no_constants)
    assert data["x"] == [1.5, None] and data["k"] == [1, 2] and "old" not in data
    assert data["ours"]["SR"] == {"mean": 75.0, "std": 50.0, "n": 4}
    assert os.listdir(path.parent) == ["summary.json"]


def test_unserialisable_json_leaves_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "summary.json"
    report.write_json_atomic(path, {"ok": True})
    with pytest.raises(TypeError):
        report.write_json_atomic(path, {"bad": object()})
    assert json.loads(path.read_text()) == {"ok": True} and os.listdir(tmp_path) == ["summary.json"]


def test_interrupted_write_removes_its_temp_file(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("previous\n")

    def fail(f):
        f.write("half")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        write_atomic(path, fail)
    assert path.read_text() == "previous\n" and os.listdir(tmp_path) == ["metrics.csv"]


def test_metrics_csv_one_row_per_method_and_metric(tmp_path):
    rows = summaries()
    path = tmp_path / "metrics.csv"
    report.write_csv_atomic(path, rows)
    with open(path, newline="") as f:
        read = list(csv.DictReader(f))
    assert len(read) == sum(len(s) for s in rows.values())
    assert list(read[0]) == ["method", "metric", "mean", "std", "n"]
    for r in read:
        s = rows[r["method"]][r["metric"]]
        for key in ("mean", "std"):
            assert float(r[key]) == s[key] or (math.isnan(float(r[key])) and math.isnan(s[key]))
        assert int(r["n"]) == s["n"]
    assert os.listdir(tmp_path) == ["metrics.csv"]


def test_trials_csv_round_trips_per_trial_values(tmp_path):
    per_trial = {"ours": {"SR": torch.tensor([1.0, 0.0]), "GRS": torch.tensor([3.0, float("nan")])},
                 "base": {"SR": torch.tensor([0.0, 1.0, 1.0]), "PL": torch.tensor([0.1, 0.2, 0.3])}}
    path = tmp_path / "trials.csv"
    report.write_trials_csv_atomic(path, per_trial)
    with open(path, newline="") as f:
        read = list(csv.DictReader(f))
    assert list(read[0]) == ["method", "trial", "SR", "GRS", "PL"]
    assert [(r["method"], r["trial"]) for r in read] == [("ours", "0"), ("ours", "1"), ("base", "0"),
                                                          ("base", "1"), ("base", "2")]
    assert float(read[0]["GRS"]) == 3.0 and math.isnan(float(read[1]["GRS"])) and read[0]["PL"] == ""
    assert float(read[4]["PL"]) == pytest.approx(0.3) and float(read[3]["SR"]) == 1.0


def test_trials_csv_rejects_ragged_metrics(tmp_path):
    with pytest.raises(ValueError, match="common"):
        report.write_trials_csv_atomic(tmp_path / "t.csv", {"m": {"SR": torch.zeros(2), "PL": torch.zeros(3)}})
    assert os.listdir(tmp_path) == []


def scene_batch(n=4, steps=60):
    """Straight-ish paths from start to goal bending around a sphere in the middle."""
    g = torch.Generator().manual_seed(1)
    start = torch.rand(n, 3, generator=g) * 0.4 + torch.tensor([-0.9, -0.2, 0.05])
    goal = torch.rand(n, 3, generator=g) * 0.4 + torch.tensor([0.5, -0.2, 0.5])
    s = torch.linspace(0, 1, steps + 1)[:, None, None]
    line = start + s * (goal - start)
    centre = 0.5 * (start + goal) + torch.tensor([0.0, 0.05, -0.05])
    bend = torch.sin(math.pi * s) * torch.tensor([0.0, 0.3, 0.1])
    return {"ours": line + bend, "baseline": line}, goal, centre, torch.full((n,), 0.07), start


def test_plot_writes_a_png_with_drawn_content(tmp_path):
    from PIL import Image

    pos, goal, centre, radius, start = scene_batch()
    path = tmp_path / "traj.png"
    report.plot_trajectories(path, pos, goal, centre, radius, start, margin=0.15, max_trials=3)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000
    image = Image.open(path).convert("L")
    assert image.size[0] > 800 and image.size[1] > 800        # two methods -> two rows of panels
    lo, hi = image.getextrema()
    assert hi - lo > 200
    assert os.listdir(tmp_path) == ["traj.png"]


def test_plot_draws_every_obstacle_and_the_floor(tmp_path):
    """K spheres per trial and the floor line each add ink (same axes: the extra sphere lies
    inside the trajectories' extent)."""
    import numpy as np
    from PIL import Image

    pos, goal, centre, radius, start = scene_batch()

    def ink(name, centres, radii, floor):
        path = tmp_path / name
        report.plot_trajectories(path, pos, goal, centres, radii, start, max_trials=3, floor=floor)
        return (np.asarray(Image.open(path).convert("L")) < 200).sum()

    second = centre + torch.tensor([0.0, 0.25, 0.2])
    one = ink("one.png", centre[:, None], radius[:, None], None)
    two = ink("two.png", torch.stack([centre, second], 1), torch.stack([radius, radius], 1), None)
    assert two > one * 1.05
    assert ink("floor.png", centre[:, None], radius[:, None], 0.0) > one
    with pytest.raises(ValueError, match="obstacle_radii"):
        report.plot_trajectories(tmp_path / "x.png", pos, goal, torch.stack([centre, second], 1), radius, start)
    with pytest.raises(ValueError, match="floor"):
        report.plot_trajectories(tmp_path / "x.png", pos, goal, centre, radius, start, floor=float("nan"))


@pytest.mark.parametrize("change, match", [
    (lambda a: a.update(goal=torch.zeros(4, 2)), "goal"),
    (lambda a: a.update(start=torch.zeros(3, 3)), "start"),
    (lambda a: a.update(obstacle_radii=torch.zeros(4, 1)), "obstacle_radii"),
    (lambda a: a["pos"].update(bad=torch.zeros(5, 2, 3)), "pos"),
    (lambda a: a.update(max_trials=0), "max_trials"),
    (lambda a: a.update(margin=-1.0), "margin"),
])
def test_plot_rejects_bad_shapes(tmp_path, change, match):
    pos, goal, centre, radius, start = scene_batch()
    args = dict(pos=pos, goal=goal, obstacle_centres=centre, obstacle_radii=radius, start=start)
    change(args)
    with pytest.raises(ValueError, match=match):
        report.plot_trajectories(tmp_path / "x.png", **args)
    assert os.listdir(tmp_path) == []


def test_plot_without_matplotlib_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    pos, goal, centre, radius, start = scene_batch()
    with pytest.raises(ImportError, match=r"bundlewarp\[plot\]"):
        report.plot_trajectories(tmp_path / "x.png", pos, goal, centre, radius, start)


def test_margin_plot_draws_every_method_and_rejects_bad_input(tmp_path):
    from PIL import Image

    t = torch.linspace(0, 1, 50)[:, None]
    margins = {"none": 0.2 - t * torch.ones(1, 5), "mcbf": 0.2 - 0.1 * t * torch.ones(1, 5)}
    path = tmp_path / "margins.png"
    report.plot_margins(path, margins, dt=0.02, title="two methods")
    image = Image.open(path).convert("L")
    assert image.size[1] > 500  # two panels stacked
    lo, hi = image.getextrema()
    assert hi - lo > 200
    with pytest.raises(ValueError, match="dt"):
        report.plot_margins(tmp_path / "x.png", margins, dt=0.0)
    with pytest.raises(ValueError, match="margins"):
        report.plot_margins(tmp_path / "x.png", {"none": torch.zeros(3)}, dt=0.1)


def _safety_summary(violating, trials=10, slack=0.0, fallback=0.0, mmc=0.1):
    e = lambda v, n=trials: {"mean": float(v), "std": 0.0, "n": n}  # noqa: E731
    return {"violating_trials": e(violating), "MMC": {"mean": mmc, "std": 0.0, "n": trials, "min": mmc},
            "filter_slack_steps": e(slack, 1000), "fallback_steps": e(fallback, 1000),
            "detected_trials": e(3), "false_alarm_trials": e(0), "detect_latency": e(0.25, 3)}


def test_safety_table_counts_shares_and_warns_only_for_filtered_violators():
    rows = {"none": _safety_summary(4, mmc=-0.2), "mcbf": _safety_summary(0, slack=0.0123, fallback=0.5),
            "cbf": _safety_summary(2, mmc=-0.05)}
    text = report.format_safety_table(rows, filtered={"mcbf", "cbf"})
    lines = text.splitlines()
    assert lines[0].split()[0] == "method" and len(lines) == 2 + 3 + 1
    mcbf = next(l for l in lines if l.startswith("mcbf"))
    assert "0/10" in mcbf and "1.23 %" in mcbf and "50.00 %" in mcbf and "0.250" in mcbf
    warnings = [l for l in lines if l.startswith("WARNING")]
    assert len(warnings) == 1 and "cbf" in warnings[0] and "2 of 10" in warnings[0] and "-0.0500" in warnings[0]
    assert "none" not in warnings[0]  # the unfiltered baseline is expected to violate
    with pytest.raises(ValueError, match="rows"):
        report.format_safety_table({})


def test_metrics_csv_skips_entries_that_are_not_summaries(tmp_path):
    rows = {"mcbf": {**summarize({"SR": torch.tensor([1.0, 0.0])}), "detect_blocks": {"loc_p": 2}}}
    report.write_csv_atomic(tmp_path / "m.csv", rows)
    with open(tmp_path / "m.csv") as f:
        records = list(csv.reader(f))
    assert [r[1] for r in records[1:]] == ["SR"]


def test_margin_plot_marks_detections_and_fallback(tmp_path):
    from PIL import Image

    t = torch.linspace(0, 1, 51)[:, None]
    margins = {"mcbf": 0.2 - 0.1 * t * torch.ones(1, 4)}
    fallback = torch.zeros(50, 4, dtype=torch.bool)
    fallback[25:, :2] = True
    events = {"mcbf": {"detect": torch.tensor([0.5, 0.6, float("nan"), float("nan")]), "fallback": fallback}}
    plain, marked = tmp_path / "plain.png", tmp_path / "marked.png"
    report.plot_margins(plain, margins, dt=0.02)
    report.plot_margins(marked, margins, dt=0.02, events=events)
    a = Image.open(plain).convert("RGB")
    b = Image.open(marked).convert("RGB")
    # the marked plot carries red detection markers and the orange fallback shade
    def reddish(img):
        import numpy as np
        px = np.asarray(img).astype(int)
        return int(((px[..., 0] > 180) & (px[..., 1] < 120) & (px[..., 2] < 120)).sum())
    assert reddish(b) > reddish(a)


def test_trajectory_plot_says_how_many_trials_it_draws_and_draws_boxes_as_boxes(tmp_path):
    from matplotlib.patches import Circle, FancyBboxPatch, Rectangle

    pos, goal, centre, radius, start = scene_batch()  # 4 trials
    fig = report.plot_trajectories(tmp_path / "s.png", pos, goal, centre, radius, start, max_trials=3, title="run",
                                   floor=None)
    assert "run" in fig._suptitle.get_text() and "first 3 of 4 trials" in fig._suptitle.get_text()
    assert all(isinstance(p, Circle) for ax in fig.axes for p in ax.patches)
    half = torch.tensor([0.05, 0.08, 0.03]).expand(4, 3)
    fig = report.plot_trajectories(tmp_path / "b.png", pos, goal, centre, radius, start, max_trials=4, margin=0.05,
                                   obstacle_half_extents=half, floor=None)
    assert "all 4 trials" in fig._suptitle.get_text()
    top, side = fig.axes[0], fig.axes[1]  # the first method's top (x-y) and side (x-z) views
    boxes = [p for p in top.patches if type(p) is Rectangle]
    assert len(boxes) == 4 and not any(isinstance(p, Circle) for ax in fig.axes for p in ax.patches)
    assert boxes[0].get_width() == pytest.approx(0.10) and boxes[0].get_height() == pytest.approx(0.16)
    assert [p for p in side.patches if type(p) is Rectangle][0].get_height() == pytest.approx(0.06)
    assert boxes[0].get_x() == pytest.approx(float(centre[0, 0]) - 0.05)
    assert len([p for p in top.patches if isinstance(p, FancyBboxPatch)]) == 4  # the margin outlines
    with pytest.raises(ValueError, match="obstacle_half_extents"):
        report.plot_trajectories(tmp_path / "x.png", pos, goal, centre, radius, start, obstacle_half_extents=half[:2])


def test_margin_plot_has_one_panel_per_unit_and_never_mixes_units():
    t = torch.linspace(0, 1, 21)[:, None, None]
    # three constraints: two joint limits (rad, the second the tighter) and a clearance (m)
    h = torch.cat([0.5 - 0.2 * t, 0.3 - 0.1 * t, 0.1 + 0 * t], 2).expand(21, 3, 3).clone()
    fig = report.plot_margins(os.devnull, {"cbf": h, "mcbf": h + 0.01}, dt=0.1, units=("rad", "rad", "m"),
                              names=("joint1_limit", "joint2_limit", "table"))
    assert len(fig.axes) == 4  # two methods x two units
    assert [ax.get_ylabel() for ax in fig.axes] == ["h (rad)", "h (m)"] * 2
    rad_panel = fig.axes[0]
    thick = next(line for line in rad_panel.lines if line.get_label() == "min over trials")
    assert thick.get_ydata() == pytest.approx((0.3 - 0.1 * t[:, 0, 0]).numpy())  # the rad rows' minimum only
    assert "joint1_limit, joint2_limit" in rad_panel.get_title() and "table" in fig.axes[1].get_title()
    with pytest.raises(ValueError, match="units"):
        report.plot_margins(os.devnull, {"cbf": h}, dt=0.1, units=("rad", "m"))


def test_atomic_path_replaces_on_success_and_leaves_nothing_on_failure(tmp_path):
    from bundlewarp.atomic import atomic_path

    target = tmp_path / "clip.gif"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.endswith(".gif") and tmp != str(target)
            open(tmp, "w").write("half")
            raise RuntimeError("writer failed")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif"]
    with atomic_path(target) as tmp:
        open(tmp, "w").write("new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif"]
