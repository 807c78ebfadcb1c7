"""Metrics on hand-built rollouts whose answers are known in closed form."""

import math
import statistics

import pytest
import torch

from bundlewarp import metrics
from bundlewarp.metrics import METRICS, compute, summarize


def make_record(pos, goal, h=None, u=None, u_min=(0.0,), u_max=(1.0,), success=None, tol=0.05):
    """A valid record around ``pos [T+1, N, p]``; safe margins and mid-range controls by default."""
    steps, n = pos.shape[0] - 1, pos.shape[1]
    return {
        "pos": pos,
        "goal": goal,
        "h": torch.ones(steps + 1, n, 1) if h is None else h,
        "u": torch.full((steps, n, len(u_min)), 0.5) if u is None else u,
        "u_min": torch.tensor(u_min),
        "u_max": torch.tensor(u_max),
        "success": torch.ones(n, dtype=torch.bool) if success is None else success,
        "dt": 0.01,
        "goal_tolerance": tol,
    }


def straight_lines():
    """Two trials along x at constant speed: 0.125 m/step (reaches x = 1 at t = 8) and 0.0625 m/step
    (reaches only x = 0.625 by T = 10). Values are exact in float32."""
    t = torch.arange(11, dtype=torch.float32)
    pos = torch.zeros(11, 2, 3)
    pos[:, 0, 0] = 0.125 * t
    pos[:, 1, 0] = 0.0625 * t
    goal = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    return pos, goal


def test_names_in_table_order_and_every_metric_returned_per_trial():
    assert METRICS == ("SR", "PL", "GRS", "FSE", "MMC", "AMC", "CSR", "ACM", "CS")
    pos, goal = straight_lines()
    out = compute(make_record(pos, goal))
    assert tuple(out) == METRICS
    for v in out.values():
        assert v.shape == (2,) and v.dtype == torch.float32


def test_straight_line_path_length_goal_step_and_final_error():
    pos, goal = straight_lines()
    out = compute(make_record(pos, goal, tol=0.05))
    torch.testing.assert_close(out["PL"], torch.tensor([1.25, 0.625]))
    torch.testing.assert_close(out["FSE"], torch.tensor([0.25, 0.375]))
    assert out["GRS"][0].item() == 8.0
    assert math.isnan(out["GRS"][1].item()), "never reached -> NaN"


def test_goal_step_uses_the_tolerance_ball_and_counts_the_start():
    pos, goal = straight_lines()
    # 0.125 m/step: distance 0.25 at t = 6, 0.125 at t = 7.
    assert compute(make_record(pos, goal, tol=0.2))["GRS"][0].item() == 7.0
    assert compute(make_record(pos, goal, tol=0.25))["GRS"][0].item() == 6.0
    at_goal = make_record(pos, pos[0].clone(), tol=0.0)
    assert compute(at_goal)["GRS"].tolist() == [0.0, 0.0]


def test_path_length_of_a_diagonal_and_of_an_out_and_back_path():
    t = torch.arange(5, dtype=torch.float32)
    pos = torch.zeros(5, 2, 3)
    pos[:, 0] = t[:, None] * torch.tensor([0.3, 0.4, 1.2])     # 1.3 m per step
    pos[:, 1, 0] = torch.tensor([0.0, 1.0, 2.0, 1.0, 0.0])   # out 2 m and back
    out = compute(make_record(pos, torch.zeros(2, 3)))
    torch.testing.assert_close(out["PL"], torch.tensor([4 * 1.3, 4.0]))
    torch.testing.assert_close(out["FSE"], torch.tensor([4 * 1.3, 0.0]))


def test_margins_dipping_below_zero_for_three_steps():
    pos, goal = straight_lines()
    h = torch.full((11, 2, 2), 0.1)
    h[:, :, 1] = 5.0                                           # a slack second constraint
    h[3:6, 0, 0] = torch.tensor([-0.02, -0.05, -0.01])        # trial 0 violates at t = 3, 4, 5
    h[7, 1, 0] = 0.0                                           # trial 1 touches the boundary: safe
    out = compute(make_record(pos, goal, h=h))
    torch.testing.assert_close(out["CSR"], torch.tensor([7 / 10, 1.0]))
    torch.testing.assert_close(out["MMC"], torch.tensor([-0.05, 0.0]))
    torch.testing.assert_close(out["AMC"], torch.tensor([(7 * 0.1 - 0.08) / 10, 0.09]))
    assert out["SR"].tolist() == [0.0, 1.0], "success alone is not enough: a violation fails the trial"


def test_success_rate_needs_the_protocol_success_too():
    pos, goal = straight_lines()
    out = compute(make_record(pos, goal, success=torch.tensor([True, False])))
    assert out["SR"].tolist() == [1.0, 0.0]


def test_start_margin_is_not_scored_and_nan_margin_is_a_violation():
    pos, goal = straight_lines()
    h = torch.full((11, 2, 1), 0.2)
    h[0, 0, 0] = -1.0                 # the sampled start, t = 0: outside the scored window 1..T
    h[4, 1, 0] = float("nan")         # a diverged step
    out = compute(make_record(pos, goal, h=h))
    assert out["CSR"][0].item() == 1.0 and out["MMC"][0].item() == pytest.approx(0.2)
    assert out["CSR"][1].item() == pytest.approx(0.9)
    assert out["SR"].tolist() == [1.0, 0.0]


def test_controls_normalised_by_bounds_known_norms_and_jumps():
    # Bounds [0, 1] and [-2, 2]: u = (0, -2) -> ũ = (0, 0); u = (0.6, 1.2) -> ũ = (0.6, 0.8), ‖ũ‖ = 1.
    pos = torch.zeros(5, 2, 3)
    low, high = torch.tensor([0.0, -2.0]), torch.tensor([0.6, 1.2])
    u = torch.stack([low, high, low, high])[:, None, :].repeat(1, 2, 1)   # [4, 2, 2]
    u[:, 1] = high                                                       # trial 1 holds ũ = (0.6, 0.8)
    out = compute(make_record(pos, torch.zeros(2, 3), u=u, u_min=(0.0, -2.0), u_max=(1.0, 2.0)))
    torch.testing.assert_close(out["ACM"], torch.tensor([0.5, 1.0]))
    torch.testing.assert_close(out["CS"], torch.tensor([1.0, 0.0]))


def test_control_metrics_are_invariant_to_units_and_follow_per_world_bounds():
    torch.manual_seed(0)
    pos = torch.zeros(7, 3, 3)
    u = torch.rand(6, 3, 4) * 2 - 1
    base = compute(make_record(pos, torch.zeros(3, 3), u=u, u_min=(-1.0,) * 4, u_max=(1.0,) * 4))
    scaled = make_record(pos, torch.zeros(3, 3), u=1000 * u + 7, u_min=(-993.0,) * 4, u_max=(1007.0,) * 4)
    out = compute(scaled)
    torch.testing.assert_close(out["ACM"], base["ACM"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["CS"], base["CS"], rtol=1e-4, atol=1e-5)
    # Per-world bounds: world 1 has bounds twice as wide around the same centre, so ũ − 1/2 halves.
    record = make_record(pos, torch.zeros(3, 3), u=u)
    record["u_min"] = torch.tensor([[-1.0] * 4, [-3.0] * 4, [-1.0] * 4])
    record["u_max"] = torch.tensor([[1.0] * 4, [3.0] * 4, [1.0] * 4])
    out = compute(record)
    expected = torch.linalg.vector_norm(0.5 + u[:, 1] / 6, dim=1).mean()
    torch.testing.assert_close(out["ACM"][1], expected)
    torch.testing.assert_close(out["CS"][1], base["CS"][1] / 3)
    torch.testing.assert_close(out["ACM"][[0, 2]], base["ACM"][[0, 2]])


def test_single_step_rollout_has_undefined_smoothness():
    pos = torch.tensor([[[0.0, 0.0]], [[3.0, 4.0]]])
    out = compute(make_record(pos, torch.tensor([[3.0, 4.0]])))
    assert out["PL"].item() == pytest.approx(5.0) and out["GRS"].item() == 1.0
    assert math.isnan(out["CS"].item())


@pytest.mark.parametrize("key, value, match", [
    ("pos", torch.zeros(11, 2), "pos"),
    ("pos", torch.zeros(1, 2, 3), "T >= 1"),
    ("goal", torch.zeros(3, 3), "goal"),
    ("h", torch.zeros(10, 2, 1), "h"),
    ("h", torch.zeros(11, 2, 0), "c >= 1"),
    ("u", torch.zeros(11, 2, 1), "u"),
    ("u_min", torch.zeros(2), "u_min"),
    ("u_max", torch.zeros(1), "exceed"),
    ("u_min", torch.tensor([float("-inf")]), "finite"),
    ("success", torch.ones(2), "bool"),
    ("success", torch.ones(3, dtype=torch.bool), "success"),
    ("goal_tolerance", -0.1, "goal_tolerance"),
    ("goal_tolerance", torch.zeros(2), "goal_tolerance"),
    ("goal_tolerance", None, "goal_tolerance"),
    ("pos", [[0.0]], "torch.Tensor"),
])
def test_bad_records_raise_naming_the_key(key, value, match):
    pos, goal = straight_lines()
    record = make_record(pos, goal)
    record[key] = value
    with pytest.raises(ValueError, match=match):
        compute(record)


def test_missing_key_raises():
    pos, goal = straight_lines()
    record = make_record(pos, goal)
    del record["h"]
    with pytest.raises(ValueError, match="missing key 'h'"):
        compute(record)


def test_summary_mean_sample_std_count_and_percent():
    values = [1.0, 0.0, 1.0, 1.0]
    grs = [2.0, float("nan"), 4.0, 9.0]
    s = summarize({"SR": torch.tensor(values), "GRS": torch.tensor(grs), "PL": torch.tensor([2.5])})
    assert s["SR"] == {"mean": pytest.approx(75.0), "std": pytest.approx(100 * statistics.stdev(values)), "n": 4}
    assert s["GRS"]["mean"] == pytest.approx(5.0) and s["GRS"]["n"] == 3
    assert s["GRS"]["std"] == pytest.approx(statistics.stdev([2.0, 4.0, 9.0]))
    assert s["PL"]["mean"] == pytest.approx(2.5) and math.isnan(s["PL"]["std"]) and s["PL"]["n"] == 1
    assert list(s) == ["SR", "GRS", "PL"]


def test_summary_of_compute_reports_shares_in_percent_and_all_nan_as_nan():
    pos, goal = straight_lines()
    h = torch.full((11, 2, 1), 0.1)
    h[2:4, 0] = -1.0
    s = summarize(compute(make_record(pos, goal, h=h)))
    assert s["CSR"]["mean"] == pytest.approx(90.0) and s["SR"]["mean"] == pytest.approx(50.0)
    assert s["GRS"]["n"] == 1
    empty = summarize({"GRS": torch.tensor([float("nan"), float("nan")])})["GRS"]
    assert math.isnan(empty["mean"]) and math.isnan(empty["std"]) and empty["n"] == 0


@pytest.mark.parametrize("bad", [torch.zeros(2, 2), [1.0, 2.0]])
def test_summary_rejects_non_vectors(bad):
    with pytest.raises(ValueError, match="per_trial"):
        summarize({"PL": bad})


def test_units_cover_every_metric():
    assert set(metrics.UNITS) == set(METRICS) and set(metrics.PERCENT) <= set(METRICS)


def test_monitor_metrics_detection_latency_false_alarms_and_fallback_share():
    from bundlewarp.metrics import MONITOR_METRICS, monitor_metrics
    inf, nan = float("inf"), float("nan")
    dt = 0.1
    # 4 worlds x 2 blocks: a timely detection, a false alarm (before the fault), a flag on a
    # block no fault strikes, and a world where nothing was flagged
    first = torch.tensor([[12, -1], [3, -1], [-1, 7], [-1, -1]])
    onset = torch.tensor([[1.0, inf], [1.0, inf], [0.5, inf], [2.0, inf]])
    fallback = torch.zeros(10, 4, dtype=torch.bool)
    fallback[5:, 0] = True
    out = monitor_metrics(first, onset, fallback, dt)
    assert tuple(out) == MONITOR_METRICS
    torch.testing.assert_close(out["detect_time"], torch.tensor([1.2, 0.3, 0.7, nan]), equal_nan=True)
    torch.testing.assert_close(out["detect_block"], torch.tensor([0.0, 0.0, 1.0, -1.0]))
    torch.testing.assert_close(out["detect_latency"], torch.tensor([0.2, nan, nan, nan]), equal_nan=True)
    torch.testing.assert_close(out["false_alarm"], torch.tensor([0.0, 1.0, 1.0, 0.0]))
    torch.testing.assert_close(out["fallback_share"], torch.tensor([0.5, 0.0, 0.0, 0.0]))
    # a detection exactly at the onset sample is on time
    at = monitor_metrics(torch.tensor([[10]]), torch.tensor([[1.0]]), torch.zeros(3, 1, dtype=torch.bool), dt)
    assert at["false_alarm"].item() == 0.0 and abs(at["detect_latency"].item()) < 1e-6
    with pytest.raises(ValueError, match="dt"):
        monitor_metrics(first, onset, fallback, 0.0)
    with pytest.raises(ValueError, match="onset"):
        monitor_metrics(first, onset[:, :1], fallback, dt)
    with pytest.raises(ValueError, match="fallback"):
        monitor_metrics(first, onset, fallback.float(), dt)
