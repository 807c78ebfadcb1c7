"""``bundlewarp render``: what the animation and the USD stage show is what the run recorded —
the certified obstacle ball holds the true centre at every step, the stage's time samples are the
recorded positions at the scene's time scale, the frames are the ones asked for — and bad input
is named. Most tests run on the pure-torch point-mass test double; one goes through the CLI on a
tiny quadrotor run."""

import os
import shutil

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from bundlewarp.cli import main
from bundlewarp.experiments.episode import FilterSettings, run_episode
from bundlewarp.experiments.methods import get_method
from bundlewarp.experiments.render import frame_steps, planes, render_animation
from bundlewarp.experiments.trial_view import INTERVENTION, track_from_record, trial_view
from bundlewarp.experiments.usd_stage import COLOURS, write_usd
from point_scene import PointScene

STEPS = 120


class SpatialPoint(PointScene):
    """The point mass with its obstacle declared spatial (drawn as a sphere)."""

    def obstacle_spheres(self, episode):
        return episode.obstacles[:, None, :3], episode.obstacles[:, None, 3]


def point_view(scene_cls=SpatialPoint, methods=("cbf", "mcbf"), trial=1):
    scene = scene_cls(3, gamma_max=0.15)
    episode = scene.reset(0)
    tracks, recs = [], {}
    for m in methods:
        rec = run_episode(scene, episode, get_method(m), scene.true_model, torch.full((6,), 1e-3), seed=1,
                          settings=FilterSettings(), steps=STEPS, progress=False)
        recs[m] = rec
        tracks.append(track_from_record(scene, m, rec, trial))
    return trial_view(scene, tracks, trial, episode.goal[trial], episode.obstacles[trial]), recs, episode


@pytest.fixture(scope="module")
def spatial():
    return point_view()


def test_certified_ball_holds_the_true_obstacle_and_the_track_is_the_trial(spatial):
    view, recs, episode = spatial
    cbf, mcbf = view.tracks
    centre = episode.obstacles[1, :3].numpy()
    dist = np.linalg.norm(mcbf.env[:, 0] - centre, axis=1)
    assert np.isfinite(mcbf.env_radius).all() and (dist <= mcbf.env_radius[:, 0] + 1e-6).all()
    assert (np.diff(mcbf.env_radius[:, 0]) <= 0).all()  # the fused radius never grows
    # the blind layer's reading is off by more than nothing somewhere (it is a noisy reading)
    assert np.linalg.norm(cbf.env_now[:, 0] - centre, axis=1).max() > 1e-3
    np.testing.assert_allclose(mcbf.pos, recs["mcbf"]["x"][:, 1, :3].numpy())
    assert np.abs(mcbf.pos_hat - mcbf.pos).max() < 0.05  # the estimate tracks the true state
    du = (recs["mcbf"]["u"][:, 1] - recs["mcbf"]["u_nom"][:, 1]).abs().amax(1).numpy()
    assert mcbf.intervene.any() and (du[mcbf.intervene] > INTERVENTION * 6.0).all()
    assert cbf.blind and not mcbf.blind and view.spatial and view.obstacle_shape == "sphere"


def test_gif_has_the_requested_frames(spatial, tmp_path):
    view, _, _ = spatial
    path = render_animation(view, str(tmp_path / "a.gif"), frames=7, dpi=40)
    frames = imageio.mimread(path)
    assert len(frames) == len(frame_steps(STEPS, 7)) == 7
    assert not np.array_equal(frames[0], frames[-1])  # it moves
    assert planes(view) == [(0, 1), (0, 2)]
    assert not [f for f in os.listdir(tmp_path) if "tmp" in f]


def test_usd_stage_reopens_with_the_recorded_samples(spatial, tmp_path):
    from pxr import Usd, UsdGeom

    view, _, _ = spatial
    path = write_usd(view, str(tmp_path / "a.usda"), stride=10)
    stage = Usd.Stage.Open(path)
    assert stage.GetTimeCodesPerSecond() == pytest.approx(1.0 / view.dt)
    assert stage.GetEndTimeCode() == STEPS and stage.GetDefaultPrim().GetPath() == "/World"
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    robot = UsdGeom.Xformable(stage.GetPrimAtPath("/World/mcbf/robot"))
    op = robot.GetOrderedXformOps()[0]
    assert op.GetTimeSamples() == list(range(0, STEPS + 1, 10))
    mcbf = view.tracks[1]
    np.testing.assert_allclose(np.array(op.Get(50)), mcbf.pos[50], atol=1e-6)
    ball = UsdGeom.Sphere(stage.GetPrimAtPath("/World/mcbf/certified_0"))
    assert ball.GetRadiusAttr().Get(70) == pytest.approx(float(mcbf.env_radius[70, 0]), rel=1e-6)
    assert UsdGeom.Sphere(stage.GetPrimAtPath("/World/mcbf/obstacle_0")).GetRadiusAttr().Get() == pytest.approx(0.1)
    assert stage.GetPrimAtPath("/World/cbf/filtered_0") and not stage.GetPrimAtPath("/World/cbf/certified_0")
    colours = UsdGeom.Sphere(stage.GetPrimAtPath("/World/mcbf/robot")).GetDisplayColorAttr()
    red = [t for t in range(0, STEPS, 10) if np.allclose(colours.Get(t)[0], COLOURS["filter"])]
    assert red == [t for t in range(0, STEPS, 10) if mcbf.intervene[t] and not mcbf.fallback[t]] and red


def test_process_scene_animates_margins_and_has_no_usd(tmp_path):
    view, _, _ = point_view(PointScene, methods=("mcbf",))
    assert not view.spatial and view.tracks[0].pos is None
    frames = imageio.mimread(render_animation(view, str(tmp_path / "m.gif"), frames=4, dpi=40))
    assert len(frames) == 4
    with pytest.raises(ValueError, match="format: usd needs a spatial scene"):
        write_usd(view, str(tmp_path / "m.usda"))


def test_old_record_is_named_with_what_to_rerun():
    scene = SpatialPoint(2)
    rec = {"z_hat": torch.zeros(3, 2, 6), "u": torch.zeros(2, 2, 3), "u_nom": torch.zeros(2, 2, 3),
           "h": torch.zeros(3, 2, 1)}
    with pytest.raises(ValueError, match="rerun the same `bundlewarp run` command"):
        track_from_record(scene, "mcbf", rec, 0)


@pytest.fixture(scope="module")
def quad_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("runs"))
    assert main(["run", "quadrotor", "--scale", "quick", "--trials", "2", "--horizon", "30", "--seed", "3",
                 "--method", "cbf,mcbf", "--out", out]) == 0
    (run_dir,) = [os.path.join(out, d) for d in os.listdir(out) if d != "models"]
    return run_dir


def test_cli_renders_a_quadrotor_run(quad_run, capsys):
    assert main(["render", quad_run, "--trial", "1", "--frames", "4", "--dpi", "40"]) == 0
    gif = os.path.join(quad_run, "render-trial1.gif")
    assert len(imageio.mimread(gif)) == 4
    assert main(["render", quad_run, "--format", "usd", "--method", "mcbf", "--stride", "3"]) == 0
    from pxr import Usd

    stage = Usd.Stage.Open(os.path.join(quad_run, "render-trial0.usda"))
    assert stage.GetTimeCodesPerSecond() == pytest.approx(500.0)  # the quadrotor's dt = 2 ms
    assert stage.GetPrimAtPath("/World/mcbf/robot") and not stage.GetPrimAtPath("/World/cbf")
    rec = torch.load(os.path.join(quad_run, "eval-guidance-mcbf.pt"))
    op = stage.GetPrimAtPath("/World/mcbf/robot").GetAttribute("xformOp:translate")
    np.testing.assert_allclose(np.array(op.Get(30)), rec["pos"][30, 0].numpy(), atol=1e-6)


def exit_status(argv) -> int:
    try:
        return main(argv)
    except SystemExit as err:
        return err.code


def test_cli_names_bad_input(quad_run, tmp_path, capsys):
    for args, words in (([quad_run, "--trial", "2"], "trial: got 2; accepted: an int in [0, 1]"),
                        ([quad_run, "--method", "none"], "method: ['none'] were not run"),
                        ([str(tmp_path)], "has no config.json"),
                        ([quad_run, "--frames", "1"], "frames: got 1; accepted: >= 2")):
        assert exit_status(["render", *args]) == 2
        assert words in capsys.readouterr().err
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        if shutil.which("ffmpeg") is None:
            assert exit_status(["render", quad_run, "--format", "mp4"]) == 2
            assert "pip install imageio-ffmpeg" in capsys.readouterr().err
