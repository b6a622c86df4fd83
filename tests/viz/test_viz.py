"""shoal.viz: trajectory PNGs, episode GIFs with CPG-driven fish, learning curves."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

import shoal.viz
from shoal.config import ScenarioConfig
from shoal.evaluate import Trajectory, run_episodes
from shoal.make import make_env
from shoal.policies import make_pursuers
from shoal.robot.motion import TailBeatModel
from shoal.robot.spec import PROTOTYPE, Limits
from shoal.viz import (
    EVADER_COLOR,
    animate_episode,
    fish_shape,
    frame_times,
    plot_learning_curve,
    plot_panels,
    plot_trajectory,
    tail_angles,
    tail_commands,
)

L = PROTOTYPE.length_m


def synthetic_trajectory(
    steps: int = 30, model: str = "datadriven", discrete: bool = False
) -> Trajectory:
    """3 pursuers converging on straight lines onto an evader that flees along a line."""
    t = torch.linspace(0.0, 1.0, steps + 1)[:, None]  # [T+1, 1]
    e0, e1 = torch.tensor([0.2, 0.1]), torch.tensor([1.4, 0.9])
    starts = torch.tensor([[-2.0, -1.5], [-1.8, 1.6], [1.5, -1.7], [0.2, 0.1]])
    ends = torch.stack([e1 + torch.tensor(d) for d in ([-0.2, -0.1], [-0.3, 0.3], [0.2, -0.3])])
    ends = torch.cat([ends, e1[None]])
    starts[3] = e0
    xy = starts[None] + t[..., None] * (ends - starts)[None]  # [T+1, 4, 2]
    d = ends - starts
    psi = torch.atan2(d[:, 1], d[:, 0]).expand(steps + 1, 4)
    poses = torch.cat([xy, psi[..., None]], dim=-1)
    if discrete:
        actions = torch.arange(steps * 4).reshape(steps, 4) % 15
    else:
        actions = torch.stack(
            [torch.sin(torch.arange(steps * 4.0) * 0.3), torch.cos(torch.arange(steps * 4.0))], -1
        ).reshape(steps, 4, 2)
    return Trajectory(
        poses=poses,
        actions=actions,
        captured=True,
        dt=0.5 if model == "datadriven" else 1.0,
        n_pursuers=3,
        pool=(5.0, 4.0),
        capture_radius=0.3,
        model=model,
    )


def empty_trajectory() -> Trajectory:
    return Trajectory(
        poses=torch.zeros(1, 4, 3),
        actions=torch.zeros(0, 4, 2),
        captured=False,
        dt=0.5,
        n_pursuers=3,
        pool=(5.0, 4.0),
        capture_radius=0.3,
        model="datadriven",
    )


@pytest.fixture(scope="module")
def real_trajectory() -> Trajectory:
    res = run_episodes(
        lambda n: make_env("p2", num_envs=n, evader="flee"),
        lambda env: make_pursuers("voronoi", env.team("pursuer")),
        episodes=4,
        seed=0,
        progress=False,
    )
    assert res.trajectory is not None
    return res.trajectory


def _hex_rgb(color: str) -> np.ndarray:
    return np.array([int(color[k : k + 2], 16) for k in (1, 3, 5)])


def _check_png(path, n_robots: int) -> None:
    assert path.exists()
    assert path.stat().st_size > 20_000
    im = np.asarray(Image.open(path).convert("RGB"))
    colours = np.unique(im.reshape(-1, 3), axis=0)
    assert len(colours) > n_robots
    # the evader's red line is drawn
    red = np.abs(im.astype(int) - _hex_rgb(EVADER_COLOR)).sum(-1) <= 12
    assert red.sum() > 50


def _gif_frames(path) -> list[Image.Image]:
    with Image.open(path) as im:
        return [f.convert("RGB") for f in ImageSequence.Iterator(im)]


# --------------------------------------------------------------------------------------------
# the fish
# --------------------------------------------------------------------------------------------


def test_fish_straight_with_zero_angles_is_body_length():
    g = torch.Generator().manual_seed(0)
    scale, shift = torch.tensor([4.0, 3.0, 2 * math.pi]), torch.tensor([2.0, 1.5, math.pi])
    pose = (torch.rand(16, 3, generator=g) * scale - shift).double().numpy()
    shape = fish_shape(pose, np.zeros((16, 3)))
    spine = shape.spine
    nose, tip = spine[:, 0], spine[:, -1]
    assert np.allclose(np.linalg.norm(nose - tip, axis=-1), L, atol=1e-6)
    seg = np.linalg.norm(np.diff(spine, axis=1), axis=-1).sum(-1)
    assert np.allclose(seg, L, atol=1e-6)  # straight: arc length == chord
    heading = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    centre = pose[:, :2]
    assert np.allclose(nose, centre + 0.5 * L * heading, atol=1e-6)
    assert np.allclose(tip, centre - 0.5 * L * heading, atol=1e-6)
    # every spine point lies on the heading line
    rel = spine - centre[:, None]
    cross = rel[..., 0] * heading[:, None, 1] - rel[..., 1] * heading[:, None, 0]
    assert np.abs(cross).max() < 1e-9
    assert shape.joints.shape == (16, 4, 2)
    assert shape.body.shape == (16, 2 * spine.shape[1], 2)
    assert shape.fin.shape == (16, 4, 2)
    # the fin does not reach past the tip
    assert ((shape.fin - centre[:, None]) @ heading[..., None]).min() >= -0.5 * L - 1e-9


def test_fish_tail_behind_head_and_bends_left_for_positive_angles():
    g = torch.Generator().manual_seed(1)
    pose = (torch.rand(64, 3, generator=g) * 4 - 2).double().numpy()
    theta = (torch.rand(64, 3, generator=g) * 2 - 1) * 0.6  # |theta| <= 0.6 rad per joint
    shape = fish_shape(pose, theta)
    heading = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    left = np.stack([-heading[:, 1], heading[:, 0]], -1)
    centre = pose[:, :2]
    tip = shape.spine[:, -1] - centre
    nose = shape.spine[:, 0] - centre
    assert (np.einsum("bi,bi->b", tip, heading) < 0).all()
    assert (np.einsum("bi,bi->b", nose, heading) > 0).all()
    # positive joint angles put the tail tip on the fish's left
    bent = fish_shape(pose, torch.full((64, 3), 0.3))
    assert (np.einsum("bi,bi->b", bent.spine[:, -1] - centre, left) > 0).all()
    # segment lengths are preserved whatever the angles
    straight = fish_shape(pose, torch.zeros(64, 3))
    seg = lambda s: np.linalg.norm(np.diff(s.joints, axis=1), axis=-1)  # noqa: E731
    assert np.allclose(seg(shape), seg(straight), atol=1e-9)


def test_fish_vectorised_over_frames_and_robots():
    pose = np.zeros((5, 4, 3))
    theta = np.zeros((5, 4, 3))
    shape = fish_shape(pose, theta)
    assert shape.spine.shape[:2] == (5, 4)
    assert shape.body.shape[:2] == (5, 4)


# --------------------------------------------------------------------------------------------
# commands and the CPG
# --------------------------------------------------------------------------------------------


def test_tail_commands_per_model():
    traj = synthetic_trajectory(4)
    traj.actions = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [0.0, 0.0], [0.0, 0.5]]).expand(4, 4, 2)
    f, off = tail_commands(traj)
    assert f.shape == off.shape == (4, 4)
    assert np.allclose(f[:, 0], 1.2) and np.allclose(off[:, 0], math.radians(30))
    assert np.allclose(f[:, 1], 0.5) and np.allclose(off[:, 1], math.radians(-30))
    assert np.allclose(off[:, 3], math.radians(15))
    traj.actions = torch.full((4, 4), 7 * 1 + 3, dtype=torch.long)  # f = 0.8 Hz, b = 0 deg
    f, off = tail_commands(traj)
    assert np.allclose(f, 0.8) and np.allclose(off, 0.0)
    # a tail-beat action's command: its waypoint through the tracker and F_s's inverse
    tb = synthetic_trajectory(4, model="tailbeat")
    tb.actions = torch.tensor([0.5, -0.5]).expand(4, 4, 2)
    f, off = tail_commands(tb)
    limits = Limits.of_scenario(ScenarioConfig(), tb.n_pursuers)
    want_f, want_b = TailBeatModel(dt=tb.dt).cpg_command(tb.actions, limits)
    assert np.allclose(f, want_f.numpy()) and np.allclose(off, want_b.numpy())
    assert (off[:, 0] > 0).all() and (0.5 <= f).all() and (f <= 1.2).all()  # a left turn
    tb.actions = torch.zeros(4, 4, dtype=torch.long)  # dpsi = -1 x bound: a right turn
    assert (tail_commands(tb)[1] < 0).all()
    tb.model = "nope"
    with pytest.raises(ValueError, match="unknown motion model"):
        tail_commands(tb)


def test_a_recorded_p1_episode_draws_each_robot_with_its_own_agility():
    """The evader's tail plays its own bounds (P1's evader is no faster than a pursuer, P2's
    1.2x), not the default scenario's: the recorded trajectory carries the env's limits."""
    traj = run_episodes(
        lambda n: make_env("p1", num_envs=n, evader="flee"),
        lambda env: make_pursuers("pure-pursuit", env.team("pursuer")),
        episodes=1,
        progress=False,
    ).trajectory
    env = make_env("p1", num_envs=1)
    assert torch.equal(traj.limits.speed_factor, env.limits.speed_factor)
    f, off = tail_commands(traj)
    want_f, want_b = TailBeatModel(dt=traj.dt).cpg_command(
        torch.as_tensor(traj.actions), env.limits
    )
    assert np.allclose(f, want_f.numpy()) and np.allclose(off, want_b.numpy())
    default = Limits.of_scenario(ScenarioConfig(), traj.n_pursuers)
    assert not torch.equal(default.speed_factor, env.limits.speed_factor)  # the old drawing's
    old_f, _ = TailBeatModel(dt=traj.dt).cpg_command(torch.as_tensor(traj.actions), default)
    assert not np.allclose(f[:, -1], old_f.numpy()[:, -1])


def test_tail_angles_undulate_around_offset():
    T, dt = 8, 0.5
    f = np.full((T, 2), 1.0)
    off = np.array([0.2, -0.1])[None].repeat(T, 0)
    times = np.arange(0.0, T * dt, 0.05)[: int(3.0 / 0.05) * 1 + 1]  # 3 s = 3 cycles at 1 Hz
    theta = tail_angles(f, off, dt, times)
    assert theta.shape == (len(times), 2, 3)
    mean = theta[:-1].mean(0)
    assert np.allclose(mean[0], 0.2, atol=0.03) and np.allclose(mean[1], -0.1, atol=0.03)
    assert (theta.max(0) - theta.min(0)).min() > 0.2  # they beat


def test_frame_times():
    t = frame_times(30, 0.5)
    assert len(t) == 121 and t[0] == 0.0 and t[-1] == pytest.approx(15.0)
    assert len(frame_times(120, 0.5)) == 200
    with pytest.raises(ValueError):
        frame_times(0, 0.5)


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------


def test_plot_trajectory_synthetic(tmp_path):
    traj = synthetic_trajectory()
    out = plot_trajectory(traj, tmp_path / "sub" / "traj.png", title="synthetic")
    _check_png(out, 4)


def test_plot_trajectory_real_env(tmp_path, real_trajectory):
    out = plot_trajectory(real_trajectory, tmp_path / "real.png")
    _check_png(out, real_trajectory.poses.shape[1])


def test_animate_episode_frames_and_size(tmp_path, real_trajectory):
    T = real_trajectory.actions.shape[0]
    out = animate_episode(real_trajectory, tmp_path / "real.gif")
    frames = _gif_frames(out)
    assert len(frames) == min(4 * T + 1, 200) == len(frame_times(T, real_trajectory.dt))
    assert frames[0].size == (500, 400)
    # tails undulate and robots move: consecutive frames differ
    a, b = (np.asarray(frames[k], dtype=int) for k in (1, 2))
    assert np.abs(a - b).sum() > 0


@pytest.mark.parametrize(("model", "discrete"), [("datadriven", True), ("tailbeat", False)])
def test_animate_episode_max_frames(tmp_path, model, discrete):
    traj = synthetic_trajectory(30, model=model, discrete=discrete)
    out = animate_episode(traj, tmp_path / "syn.gif", fps=10, max_frames=25, dpi=60)
    frames = _gif_frames(out)
    assert len(frames) == 25
    assert frames[0].size == (375, 300)  # figsize (6.25, 5) in * 60 dpi
    with Image.open(out) as im:
        assert im.info.get("duration") == 100


def test_empty_trajectory_raises(tmp_path):
    traj = empty_trajectory()
    with pytest.raises(ValueError, match="empty trajectory"):
        plot_trajectory(traj, tmp_path / "x.png")
    with pytest.raises(ValueError, match="empty trajectory"):
        animate_episode(traj, tmp_path / "x.gif")
    with pytest.raises(ValueError):
        plot_trajectory(None, tmp_path / "x.png")  # type: ignore[arg-type]
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "x.gif").exists()


def test_learning_curves(tmp_path):
    rows = [
        {
            "episodes": e,
            "wall_s": 3.0 * e,
            "success_rate": s,
            "success_rate_lo": max(0.0, s - 0.1),
            "success_rate_hi": min(1.0, s + 0.1),
        }
        for e, s in [(400, 0.3), (0, 0.05), (200, 0.1), (600, 0.6), (800, 0.8)]
    ]
    one = plot_learning_curve(rows, tmp_path / "one.png", title="success vs episodes")
    assert one.exists() and one.stat().st_size > 10_000
    other = [{**r, "success_rate": r["success_rate"] / 2} for r in rows[:3]]
    many = plot_learning_curve(
        {"marl-mhsa": rows, "mappo": other}, tmp_path / "many.png", x="wall_s"
    )
    assert many.exists() and many.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no learning-curve points"):
        plot_learning_curve([], tmp_path / "none.png")
    with pytest.raises(ValueError, match="no learning-curve points"):
        plot_learning_curve({"a": [{"episodes": 1}]}, tmp_path / "none.png")


def test_panels_against_one_variable(tmp_path):
    def row(n, v, half=None):
        lo, hi = (None, None) if half is None else (v - half, v + half)
        return {"n_pursuers": n, "value": v, "value_lo": lo, "value_hi": hi}

    panels = [
        ("success rate vs adversarial", {"A": [row(5, 0.8, 0.1), row(3, 0.9, 0.05)],
                                         "B": [row(3, 0.7)]}),  # one seed: no interval
        ("episodes to convergence", {"A": [row(3, 3000.0, 500.0), row(5, None)]}),
    ]  # fmt: skip
    out = plot_panels(panels, tmp_path / "p.png", x="n_pursuers", xlabel="pursuers")
    assert out.exists() and out.stat().st_size > 10_000
    with Image.open(out) as im:
        assert im.size[0] > 1.8 * im.size[1]  # two panels side by side
    with pytest.raises(ValueError, match="no points"):
        plot_panels([("x", {"A": [row(3, None)]})], tmp_path / "none.png", x="n_pursuers")


# --------------------------------------------------------------------------------------------
# layering
# --------------------------------------------------------------------------------------------


def test_viz_reads_records_only():
    """viz imports no evaluation, env, training or CLI code, not even under TYPE_CHECKING."""
    forbidden = ("shoal.evaluate", "shoal.env", "shoal.train", "shoal.cli")
    files = sorted(Path(shoal.viz.__file__).parent.glob("*.py"))
    assert {f.name for f in files} >= {"animation.py", "curves.py", "fish.py", "trajectory.py"}
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            bad = [n for n in names if any(n == m or n.startswith(m + ".") for m in forbidden)]
            assert not bad, f"{f.name} imports {bad}"
