"""The scripts under examples/ run at their --tiny size and do what they say."""

import csv
import importlib.util
import os

import pytest

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_neural_ode_on_own_data_learns_the_vector_field():
    r = load("neural_ode_own_data").main(["--tiny"])
    # both losses learn the pendulum's acceleration far better than predicting nothing
    assert r["bundle"] < 0.25 * r["zero_predictor"] and r["mse"] < 0.25 * r["zero_predictor"]


def test_filter_around_own_model_keeps_every_world_safe():
    r = load("filter_own_model").main(["--tiny"])
    assert r["no filter"]["violating"] > 0.5           # the nominal drives through the obstacle
    assert r["measurement-aware CBF"]["violating"] == 0.0
    assert r["measurement-aware CBF"]["min_margin"] > r["measurement-blind CBF"]["min_margin"]


def test_worm_gait_gradient_step_goes_further():
    r = load("worm_gait").main(["--tiny"])
    (theta0, d0, g0), (theta1, d1, _) = r.history
    assert g0 is not None and float(g0.norm()) > 0
    assert d1 > d0  # one normalised ascent step along the MPM gradient moves the worm further


def test_sb3_sac_through_the_gymnasium_env_with_the_filter(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "sac"
    rows = load("sb3_sac_quadrotor").main(["--tiny", "--out", str(out), "--model-dir", str(tmp_path / "model")])
    assert len(rows) >= 5 and rows[-1]["timesteps"] >= 200
    with open(out / "learning_curve.csv") as f:
        written = list(csv.DictReader(f))
    assert len(written) == len(rows) and os.path.getsize(out / "learning_curve.png") > 0
    for row in rows:  # cost counts decisions with a true violation: 0..10 per 10-decision episode
        assert 0.0 <= row["cost"] <= 10.0 and 0.0 <= row["intervention_rate"] <= 1.0
    assert max(r["intervention_rate"] for r in rows) > 0  # the filter is in the loop and acts
