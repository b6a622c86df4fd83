"""The overhead tracker on rendered frames: accuracy against the true poses, calibration,
lost markers, the command line, and the chain frames -> tracker -> UDP -> runtime -> robots."""

from __future__ import annotations

import json

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2", reason="the vision extra (opencv-python-headless) is absent")

from shoal.cli import main  # noqa: E402
from shoal.config import load_scenario  # noqa: E402
from shoal.deploy import vision  # noqa: E402
from shoal.deploy.dry_run import prepare_policy, run_episode  # noqa: E402

SMALL = vision.OverheadCamera(size=(800, 640), margin_px=40, keystone_px=25)
LAYOUT = vision.MarkerLayout.default(4, (5.0, 4.0))
BIG = vision.MarkerLayout(robots=LAYOUT.robots, corners=LAYOUT.corners, side_m=0.2)


def test_tracked_poses_match_the_truth_of_a_simulated_episode():
    poses = vision.simulate_poses(load_scenario("p2"), 0, "voronoi", "flee", 20.0, 4.0)
    assert poses.shape == (80, 4, 3)
    rng = np.random.default_rng(1)
    first = vision.render_overhead(poses[0], range(4), BIG, SMALL, rng)
    cal = vision.calibrate(first, BIG)
    assert cal.rms_m < 0.05 * BIG.side_m  # the mapped markers' sides against the printed
    tracker = vision.Tracker(BIG, cal)
    pos, head = [], []
    for k, pose in enumerate(poses):
        out = tracker.update(vision.render_overhead(pose, range(4), BIG, SMALL, rng), k / 20)
        assert [r.id for r in out] == [0, 1, 2, 3]  # every robot, by its own id, every frame
        for r in out:
            pos.append(np.hypot(r.x - pose[r.id, 0], r.y - pose[r.id, 1]))
            head.append(abs(np.remainder(r.heading - pose[r.id, 2] + np.pi, 2 * np.pi) - np.pi))
    assert np.median(pos) < 0.02 and np.max(pos) < 0.06  # m
    assert np.degrees(np.median(head)) < 3.0


def test_marker_pose_reads_the_top_edge_as_the_heading():
    for psi in (0.0, 1.0, -2.5, np.pi - 0.01):
        sq = vision._square(0.4, -0.3, psi, 0.1)
        x, y, h = vision.marker_pose(sq)
        assert (
            np.allclose([x, y], [0.4, -0.3])
            and abs(np.remainder(h - psi + np.pi, 2 * np.pi) - np.pi) < 1e-9
        )


def test_lost_markers_are_left_out_and_calibration_needs_four_corners():
    pose = np.array([[0.0, 0.0, 0.3], [1.0, 1.0, 0.0], [-1.0, 0.5, 2.0], [1.5, -1.0, -1.0]])
    rng = np.random.default_rng(0)
    frame = vision.render_overhead(pose, range(4), BIG, SMALL, rng)
    tracker = vision.Tracker(BIG, vision.calibrate(frame, BIG))
    assert len(tracker.update(frame, 0.0)) == 4
    hidden = vision.render_overhead(pose, [0, 1, 2], BIG, SMALL, rng)  # robot 3's marker gone
    assert [r.id for r in tracker.update(hidden, 0.05)] == [0, 1, 2]
    three = vision.MarkerLayout(
        robots=BIG.robots, corners=dict(list(BIG.corners.items())[:3]) | {45: (0.0, 0.0)}
    )
    with pytest.raises(ValueError, match="missing ids \\[45\\]"):
        vision.calibrate(frame, three)
    with pytest.raises(ValueError, match="both a robot and a corner"):
        vision.MarkerLayout(robots={46: 0}, corners=BIG.corners)


def test_track_commands_on_synthetic_frames(tmp_path, capsys):
    frames = tmp_path / "frames"
    assert main(["track", "synth", "--out", str(frames), "--seconds", "1.5", "--rate", "10"]) == 0
    assert len(list(frames.glob("frame_*.png"))) == 15
    cal = tmp_path / "cal.json"
    assert main(["track", "calibrate", "--source", str(frames), "--out", str(cal)]) == 0
    rep, log = tmp_path / "r.json", tmp_path / "track.jsonl"
    argv = ["track", "run", "--source", str(frames), "--calibration", str(cal), "--rate", "10"]
    argv += ["--truth", str(frames / "truth.csv"), "--json", str(rep), "--log", str(log)]
    assert main(argv) == 0
    report = json.loads(rep.read_text())
    assert report["frames"] == 15 and report["identity_swaps"] == 0
    assert report["position_error_m"]["median"] < 0.02
    assert len(log.read_text().splitlines()) == 15
    capsys.readouterr()
    assert main(argv) == 2  # the log exists: never overwritten
    assert "never overwritten" in capsys.readouterr().err
    assert main(["track", "run", "--source", str(frames)]) == 2
    assert (
        main(["track", "run", "--source", str(tmp_path / "nope"), "--calibration", str(cal)]) == 2
    )


def test_chain_frames_tracker_udp_runtime_virtual_robots(runs, tmp_path):
    export = prepare_policy(runs["discrete"][1].out_dir, tmp_path)
    camera = vision.CameraTracker(SMALL, seed=0)
    camera.layout = None  # robots' wire ids come from the virtual robots
    rep = run_episode(
        export, tmp_path, episode=0, batch=1, seed=0, fault="none", fault_step=99,
        speedup=1.0, opponent="flee", max_steps=6, timeout_s=120.0, in_process=True,
        camera=camera,
    )  # fmt: skip
    assert rep["stderr"] == {}
    assert camera.frames >= 10  # every pose packet came from a rendered, tracked frame
    assert rep["poses"]["accepted"] >= 10 and not rep["poses"]["rejected"]
    assert rep["steps"] >= 1 and rep["frames"]["received"] >= 1  # commands reached the robots
    assert rep["ended_by"] in ("capture", "max_steps")


def test_the_filter_follows_steady_motion_without_lag():
    # one robot crossing the pool at 1 m/s: the alpha-beta filter's estimate has no steady
    # lag (a filter without its velocity term would trail by (1 - alpha) / alpha * v * dt)
    rng = np.random.default_rng(2)
    rest = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1.5, 1.0, 0.0]])
    tracker, errors = None, []
    for k in range(30):
        x = -1.5 + k * 0.05  # 1 m/s at 20 Hz
        pose = np.vstack([[x, 0.0, 0.0], rest])
        frame = vision.render_overhead(pose, range(4), BIG, SMALL, rng)
        if tracker is None:
            tracker = vision.Tracker(BIG, vision.calibrate(frame, BIG))
        r0 = tracker.update(frame, k / 20)[0]
        errors.append(r0.x - x)
    assert abs(np.mean(errors[-10:])) < 0.004


def test_a_layout_that_does_not_match_the_image_is_refused_and_alpha_is_checked():
    """Four centres fit any homography exactly, so the residual is the mapped markers' sides
    against the printed side: small for the right layout, refused for two ids swapped (which
    put robots metres off). alpha 0 would freeze every track: refused; a frame no newer than
    a robot's last is skipped for it."""
    pose = np.array([[0.0, 0.0, 0.3], [1.0, 1.0, 0.0], [-1.0, 0.5, 2.0], [1.5, -1.0, -1.0]])
    frame = vision.render_overhead(pose, range(4), BIG, SMALL, np.random.default_rng(0))
    cal = vision.calibrate(frame, BIG)
    assert cal.rms_m < 0.05 * BIG.side_m
    ids = list(BIG.corners)
    swapped = dict(BIG.corners) | {ids[0]: BIG.corners[ids[1]], ids[1]: BIG.corners[ids[0]]}
    wrong = vision.MarkerLayout(robots=BIG.robots, corners=swapped, side_m=BIG.side_m)
    with pytest.raises(ValueError, match="do not match the image"):
        vision.calibrate(frame, wrong)
    with pytest.raises(ValueError, match="alpha must lie in \\(0, 1\\]"):
        vision.Tracker(BIG, cal, alpha=0.0)
    tracker = vision.Tracker(BIG, cal)
    assert len(tracker.update(frame, 1.0)) == 4
    assert tracker.update(frame, 1.0) == []  # the same time again: nothing to divide by
    assert len(tracker.update(frame, 1.05)) == 4
    assert all(np.all(np.abs(t.v) < 1.0) for t in tracker.tracks.values())
