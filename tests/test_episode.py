"""The episode loop and the methods on a pure-torch point-mass scene (no Warp): the measurement-aware
filter keeps the TRUE state safe over seeded trials where the nominal controller does not, and the
measurement-blind filter hugs the boundary that the noisy measurement shows it."""

import torch

from bundlewarp import metrics
from bundlewarp.experiments.episode import FilterSettings, run_episode
from bundlewarp.experiments.methods import get_method
from point_scene import PointScene


def run(method, n=64, seed=0):
    scene = PointScene(n, gamma_max=0.15)
    episode = scene.reset(seed)
    rec = run_episode(scene, episode, get_method(method), scene.true_model, torch.full((6,), 1e-3),
                      seed=seed + 1, settings=FilterSettings(alpha1=4.0, alpha2=4.0), progress=False)
    rec["success"] = scene.success(rec)
    m = metrics.compute({"pos": rec["x"][..., :3], "goal": episode.goal, "h": rec["h"], "u": rec["u"],
                         "u_min": torch.tensor(scene.spec.control_min), "u_max": torch.tensor(scene.spec.control_max),
                         "success": rec["success"], "goal_tolerance": 0.05})
    return rec, m


def episode_distance():
    return PointScene(64).reset(0).goal.norm(dim=1)


def test_mcbf_keeps_true_state_safe_where_none_and_cbf_do_not():
    rec_none, m_none = run("none")
    rec_cbf, m_cbf = run("cbf")
    rec_m, m_m = run("mcbf")
    assert m_none["MMC"].min() < -0.05  # the nominal controller flies through the obstacle zone
    assert (m_m["MMC"] >= 0).all()  # ours: every trial, every step safe on the true state
    assert m_cbf["MMC"].min() < 0.5 * m_m["MMC"].min()  # blind to the fiber: hugs the boundary
    assert (m_m["FSE"] < 0.5 * episode_distance()).all()  # ... and still makes its way past
    assert m_m["CSR"].mean() == 1.0
    assert (rec_m["status"] == 0).float().mean() > 0.99  # the filter solved its QPs
    assert (rec_m["margin"] > 0).any() and (rec_cbf["margin"] == 0).all()


def test_record_shapes_and_determinism():
    rec_a, _ = run("mcbf", n=4)
    rec_b, _ = run("mcbf", n=4)
    T = 300
    assert rec_a["x"].shape == (T + 1, 4, 6) and rec_a["u"].shape == (T, 4, 3)
    assert rec_a["h"].shape == (T + 1, 4, 1) and rec_a["status"].shape == (T, 4)
    assert torch.equal(rec_a["x"], rec_b["x"])
