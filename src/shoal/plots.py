"""Pictures of episodes and training runs (SPEC 5): trajectories, animations, learning curves.

* :func:`plot_trajectory` - P1-style figure of one episode: the 5 m x 4 m pool, P2's operational
  area (|p| = 2 m, dashed), every robot's path with arrows along its direction of motion, start
  markers and, on capture, the capture point. PNG.
* :func:`animate_episode` - a GIF of the episode in which every robot is drawn as a fish whose
  J-joint tail undulates with a :class:`shoal.robot.cpg.CPG` driven by the robot's command.
* :func:`plot_learning_curve` - success (or any metric) against training episodes or wall-clock
  time, with a shaded interval when the rows carry one; one or several curves.

Everything renders off-screen on matplotlib's Agg canvas (``Figure`` + ``FigureCanvasAgg``, no
pyplot, no global backend switch, never ``show``). Units are SI: m, rad, s, Hz.

Geometry of the drawn fish (:func:`fish_shape`): the pose (x, y, psi) is the midpoint of the
straight body; the nose lies ``length/2`` ahead of it along psi. A rigid head/body of
``HEAD_FRACTION * length`` is followed by J tail segments (lengths ``TAIL_WEIGHTS``,
normalised to the rest of the length). Joint angle theta_i rotates segment i relative to
segment i-1; positive theta bends the tail toward the fish's left (+y in the body frame), the
side a positive bias b steers to (positive b gives positive yaw rate in P2's table). With all
joint angles zero the fish is straight and nose-to-tip exactly ``length`` long.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch
from matplotlib.animation import PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon, Rectangle
from PIL import Image

from shoal.robot.cpg import CPG, CPGParams
from shoal.robot.spec import PROTOTYPE

if TYPE_CHECKING:  # evaluate imports the env; plots needs only the record's fields
    from shoal.evaluate import Trajectory

__all__ = [
    "EVADER_COLOR",
    "FishShape",
    "animate_episode",
    "fish_shape",
    "frame_times",
    "plot_learning_curve",
    "plot_trajectory",
    "robot_colors",
    "tail_angles",
    "tail_commands",
]

OPERATIONAL_RADIUS_M = 2.0  # P2's operational area |p| < 2 m
EVADER_COLOR = "#d62728"  # red
# Distinct blues and greens for up to 8 pursuers (then cycled).
PURSUER_COLORS = (
    "#1f5fbf",  # blue
    "#2ca02c",  # green
    "#17a2b8",  # teal
    "#08306b",  # navy
    "#74c476",  # light green
    "#6baed6",  # light blue
    "#00695c",  # dark teal
    "#3f51b5",  # indigo
)
HEAD_FRACTION = 0.55  # rigid head/body share of the body length
TAIL_WEIGHTS = (0.40, 0.33, 0.27)  # relative tail segment lengths (J = 3); other J: equal
MAX_HALF_WIDTH_M = 0.065  # half of the body's widest cross-section
TAILBEAT_FREQ_HZ = 0.8  # tail-beat frequency drawn for the tail-beat kinematics model
TAILBEAT_OFFSET_GAIN = 0.5  # rad of tail offset per unit of the dpsi action in [-1, 1]


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def robot_colors(n_pursuers: int, n_robots: int) -> list[str]:
    """Colours of the N robots: pursuers in blues/greens, evaders (index >= n_pursuers) red."""
    return [
        PURSUER_COLORS[i % len(PURSUER_COLORS)] if i < n_pursuers else EVADER_COLOR
        for i in range(n_robots)
    ]


def _labels(n_pursuers: int, n_robots: int) -> list[str]:
    n_ev = n_robots - n_pursuers
    ev = ["evader"] if n_ev == 1 else [f"evader {k}" for k in range(n_ev)]
    return [f"pursuer {i}" for i in range(n_pursuers)] + ev


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _check_trajectory(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Validated (poses [T+1, N, 3] float64, actions [T, N, ...]) as numpy; T >= 1."""
    if traj is None:
        raise ValueError("no trajectory to plot (got None; run_episodes(record=True) keeps one)")
    poses = _np(traj.poses).astype(np.float64)
    actions = _np(traj.actions)
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"trajectory poses must be [T+1, N, 3], got shape {poses.shape}")
    if poses.shape[0] < 2 or poses.shape[1] == 0 or actions.shape[0] == 0:
        raise ValueError(
            f"empty trajectory: poses {tuple(poses.shape)}, actions {tuple(actions.shape)} "
            "(need at least one step and one robot)"
        )
    T, N = poses.shape[0] - 1, poses.shape[1]
    if actions.shape[0] != T or actions.shape[1] != N:
        raise ValueError(
            f"trajectory actions must be [T={T}, N={N}, ...] to match poses {poses.shape}, "
            f"got {actions.shape}"
        )
    if not 0 <= traj.n_pursuers <= N:
        raise ValueError(f"n_pursuers={traj.n_pursuers} does not fit N={N} robots")
    if not np.isfinite(poses).all():
        raise ValueError("trajectory poses contain non-finite values")
    return poses, actions


def _outcome(traj: Trajectory, T: int) -> str:
    t = T * traj.dt
    if traj.captured:
        return f"captured in {T} steps ({t:.1f} s)"
    return f"not captured, {T} steps ({t:.1f} s)"


def _draw_arena(ax: Any, pool: tuple[float, float], margin: float = 0.15) -> None:
    w, h = float(pool[0]), float(pool[1])
    ax.add_patch(
        Rectangle(
            (-w / 2, -h / 2),
            w,
            h,
            fill=True,
            facecolor="#f2f8fc",
            edgecolor="black",
            linewidth=2.0,
            zorder=0,
        )
    )
    ax.add_patch(
        Circle(
            (0.0, 0.0),
            OPERATIONAL_RADIUS_M,
            fill=False,
            linestyle="--",
            edgecolor="0.45",
            linewidth=1.2,
            zorder=1,
        )
    )
    ax.set_xlim(-w / 2 - margin, w / 2 + margin)
    ax.set_ylim(-h / 2 - margin, h / 2 + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _save(fig: Figure, path: str | Path, dpi: int, **kw: Any) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, **kw)
    return path


def _new_figure(figsize: tuple[float, float], dpi: float = 100.0) -> Figure:
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


# --------------------------------------------------------------------------------------------
# the fish
# --------------------------------------------------------------------------------------------


class FishShape(NamedTuple):
    """Outline of fish bodies, all in world metres; leading dims ``...`` follow the pose.

    spine: [..., S, 2] centre line from the nose (index 0) to the tail tip (index -1), through
        the end of the rigid head and every joint.
    body: [..., 2S, 2] closed body polygon (left side nose -> tip, then right side back).
    fin: [..., 4, 2] caudal fin at the tail tip (does not extend past the tip).
    joints: [..., J+1, 2] the J joints followed by the tail tip.
    """

    spine: np.ndarray
    body: np.ndarray
    fin: np.ndarray
    joints: np.ndarray


def _segment_lengths(n_joints: int, length: float) -> tuple[float, np.ndarray]:
    head = HEAD_FRACTION * length
    w = np.asarray(TAIL_WEIGHTS if n_joints == len(TAIL_WEIGHTS) else [1.0] * n_joints, float)
    return head, (length - head) * w / w.sum()


def fish_shape(
    pose: np.ndarray | torch.Tensor,
    theta: np.ndarray | torch.Tensor,
    length: float = PROTOTYPE.length_m,
    head_points: int = 8,
    points_per_segment: int = 3,
) -> FishShape:
    """Fish outlines for poses [..., 3] (x m, y m, psi rad) and joint angles [..., J] rad.

    The pose point is the midpoint of the straight body; the rigid head spans
    ``HEAD_FRACTION * length`` from the nose, then come J segments whose absolute direction
    (pointing backward) is ``psi + pi - cumsum(theta)``: positive angles bend the tail to the
    fish's left. With theta = 0 the spine is straight and ``length`` long, nose to tip.
    Vectorised over any leading dims (e.g. [N] robots or [F, N] frames x robots).
    """
    pose = _np(pose).astype(np.float64)
    theta = _np(theta).astype(np.float64)
    if pose.shape[-1] != 3:
        raise ValueError(f"pose must be [..., 3], got {pose.shape}")
    J = theta.shape[-1]
    lead = np.broadcast_shapes(pose.shape[:-1], theta.shape[:-1])
    pose = np.broadcast_to(pose, (*lead, 3))
    theta = np.broadcast_to(theta, (*lead, J))
    head_len, seg_len = _segment_lengths(J, length)
    c, psi = pose[..., None, :2], pose[..., 2]
    fwd = np.stack([np.cos(psi), np.sin(psi)], -1)[..., None, :]  # [..., 1, 2]
    # rigid head: nose -> first joint
    u = np.linspace(0.0, head_len, head_points)[:, None]  # [H, 1]
    head = c + (0.5 * length - u) * fwd  # [..., H, 2]
    # tail: cumulative angles, backward-pointing segment directions
    ang = psi[..., None] + math.pi - np.cumsum(theta, axis=-1)  # [..., J]
    d = np.stack([np.cos(ang), np.sin(ang)], -1)  # [..., J, 2]
    steps = d * seg_len[:, None]  # [..., J, 2]
    joint0 = head[..., -1, :]  # [..., 2]
    ends = joint0[..., None, :] + np.cumsum(steps, axis=-2)  # [..., J, 2] segment ends
    starts = np.concatenate([joint0[..., None, :], ends[..., :-1, :]], axis=-2)
    frac = np.arange(1, points_per_segment + 1) / points_per_segment  # (0, 1]
    tail = starts[..., :, None, :] + frac[:, None] * steps[..., :, None, :]  # [..., J, K, 2]
    tail = tail.reshape(*lead, J * points_per_segment, 2)
    spine = np.concatenate([head, tail], axis=-2)  # [..., S, 2]
    joints = np.concatenate([joint0[..., None, :], ends], axis=-2)  # [..., J+1, 2]
    # arc length along the spine -> half width profile (round nose, widest at 1/3, thin tail)
    s_head = u[:, 0]
    s_tail = head_len + np.concatenate(
        [np.cumsum(seg_len)[k] - seg_len[k] + frac * seg_len[k] for k in range(J)]
    )
    s = np.concatenate([s_head, s_tail]) / length  # [S] in [0, 1]
    half = MAX_HALF_WIDTH_M * np.sqrt(np.clip(s, 0.0, 1.0)) * (1.0 - s) / 0.3849
    half = np.maximum(half, 0.006 * (s > 0))
    # normals from the local tangent (central differences along the spine)
    tang = np.gradient(spine, axis=-2)
    tang /= np.linalg.norm(tang, axis=-1, keepdims=True) + 1e-12
    normal = np.stack([-tang[..., 1], tang[..., 0]], -1)  # left of the forward direction
    # the spine runs nose -> tip (backward), so its "left" is the fish's right: flip
    left = spine - normal * half[:, None]
    right = spine + normal * half[:, None]
    body = np.concatenate([left, right[..., ::-1, :]], axis=-2)
    # caudal fin: two lobes level with the tip, notch and root ahead of it
    tip, d_last = ends[..., -1, :], d[..., -1, :]
    n_last = np.stack([-d_last[..., 1], d_last[..., 0]], -1)
    lobe = 0.09 * length
    fin = np.stack(
        [
            tip - d_last * 0.15 * length,
            tip + n_last * lobe,
            tip - d_last * 0.08 * length,
            tip - n_last * lobe,
        ],
        axis=-2,
    )
    return FishShape(spine=spine, body=body, fin=fin, joints=joints)


def tail_commands(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Per-step CPG commands of every robot: (f [T, N] Hz, offset [T, N] rad).

    datadriven: (f, b) from the action (continuous [T, N, 2] via
    ``DataDrivenModel.action_to_command``, discrete [T, N] via ``discrete_to_command``), the
    bias b converted to radians as the offset. tailbeat: f = 0.8 Hz and offset
    ``0.5 rad * a_dpsi`` (a_dpsi the dpsi action in [-1, 1]; discrete indices are mapped first).
    """
    from shoal.robot.models import DataDrivenModel, TailBeatModel

    _check_trajectory(traj)
    a = torch.as_tensor(traj.actions).detach().cpu()
    if traj.model == "datadriven":
        if a.is_floating_point():
            f, b = DataDrivenModel.action_to_command(a)
        else:
            f, b = DataDrivenModel(dt=traj.dt).discrete_to_command(a)
        return f.double().numpy(), np.deg2rad(b.double().numpy())
    if traj.model == "tailbeat":
        if not a.is_floating_point():
            a = TailBeatModel(dt=traj.dt).discrete_to_continuous(a)
        a0 = a[..., 0].clamp(-1.0, 1.0).double().numpy()
        return np.full_like(a0, TAILBEAT_FREQ_HZ), TAILBEAT_OFFSET_GAIN * a0
    raise ValueError(f"unknown motion model {traj.model!r} (expected 'datadriven' or 'tailbeat')")


def frame_times(
    n_steps: int, dt: float, frames_per_step: int = 4, max_frames: int = 200
) -> np.ndarray:
    """Times (s) of the animation frames, [F] with F = min(n_steps*frames_per_step + 1, max_frames).

    Uniform over [0, n_steps*dt], first and last recorded poses included.
    """
    if n_steps < 1:
        raise ValueError(f"need at least one step, got {n_steps}")
    if max_frames < 2 or frames_per_step < 1:
        raise ValueError(
            f"need max_frames >= 2 and frames_per_step >= 1, got {max_frames}, {frames_per_step}"
        )
    n = min(n_steps * frames_per_step + 1, max_frames)
    return np.linspace(0.0, n_steps * dt, n)


def _interp_poses(poses: np.ndarray, dt: float, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of poses [T+1, N, 3] at times [F] -> [F, N, 3] (psi unwrapped)."""
    T = poses.shape[0] - 1
    p = poses.copy()
    p[..., 2] = np.unwrap(p[..., 2], axis=0)
    x = np.clip(times / dt, 0.0, T)
    i = np.minimum(np.floor(x).astype(int), T - 1)
    a = (x - i)[:, None, None]
    return (1 - a) * p[i] + a * p[i + 1]


def tail_angles(
    f_hz: np.ndarray,
    offset: np.ndarray,
    dt: float,
    times: np.ndarray,
    params: CPGParams | None = None,
    warmup_s: float = 1.0,
) -> np.ndarray:
    """Joint angles [F, N, J] rad at ``times`` from one CPG batched over the N robots.

    Step k's command (f [T, N] Hz, offset [T, N] rad) holds over [k dt, (k+1) dt); the CPG
    first runs ``warmup_s`` on the first command so the tails already beat at t = 0.
    """
    T, N = f_hz.shape
    cpg = CPG(batch=N, params=params)
    h = cpg.p.dt_int
    f_t = torch.as_tensor(f_hz, dtype=cpg.dtype)
    o_t = torch.as_tensor(offset, dtype=cpg.dtype)
    cpg.command(f_t[0], o_t[0])
    if warmup_s > 0:
        for _ in range(round(warmup_s / h)):
            cpg.step()
    grab = np.round(times / h).astype(int)  # integration index of each frame
    out = np.empty((len(times), N, cpg.p.n_joints))
    theta = cpg.theta()
    current = 0
    k = 0
    for n in range(int(grab[-1]) + 1):
        step = min(int(n * h / dt + 1e-9), T - 1)
        if step != current:
            cpg.command(f_t[step], o_t[step])
            current = step
        while k < len(grab) and grab[k] == n:
            out[k] = theta.numpy()
            k += 1
        if k == len(grab):
            break
        theta = cpg.step()
    return out


# --------------------------------------------------------------------------------------------
# 1. trajectory figure
# --------------------------------------------------------------------------------------------


def plot_trajectory(
    traj: Trajectory,
    path: str | Path,
    title: str | None = None,
    arrows_per_robot: int = 12,
    dpi: int = 120,
) -> Path:
    """Save a P1-style picture of one episode as a PNG and return its path.

    traj: a :class:`shoal.evaluate.Trajectory` (poses [T+1, N, 3] in m, m, rad; pursuers
    first, the evader at index n_pursuers). Drawn: the pool rectangle (traj.pool, centred at
    the origin), P2's operational-area circle |p| = 2 m (dashed), every robot's path with about
    ``arrows_per_robot`` arrows along its direction of motion, a start marker (circle) and an
    end marker (fish silhouette at the final pose), and, when traj.captured, the capture point:
    a star at the evader's final position with a circle of traj.capture_radius around it. Title:
    ``title`` (if given) plus the outcome and the number of steps. Raises ValueError for an
    empty trajectory.
    """
    poses, _ = _check_trajectory(traj)
    T, N = poses.shape[0] - 1, poses.shape[1]
    P = traj.n_pursuers
    colors, labels = robot_colors(P, N), _labels(P, N)
    fig = _new_figure((8.6, 5.8))
    ax = fig.add_subplot(1, 1, 1)
    _draw_arena(ax, traj.pool)
    every = max(1, math.ceil(T / max(1, arrows_per_robot)))
    arrow_len = 0.16
    final = fish_shape(poses[-1], np.zeros((N, 3)))
    for i in range(N):
        xy = poses[:, i, :2]
        ev = i >= P
        ax.plot(
            xy[:, 0],
            xy[:, 1],
            "-",
            color=colors[i],
            lw=2.2 if ev else 1.8,
            label=labels[i],
            zorder=3 + ev,
            solid_capstyle="round",
        )
        # arrows at segment midpoints, along the displacement (heading where it is ~0)
        k = np.arange(0, T, every)
        mid = 0.5 * (xy[k] + xy[k + 1])
        disp = xy[k + 1] - xy[k]
        norm = np.linalg.norm(disp, axis=1, keepdims=True)
        head = np.stack([np.cos(poses[k + 1, i, 2]), np.sin(poses[k + 1, i, 2])], -1)
        u = np.where(norm > 1e-6, disp / np.maximum(norm, 1e-12), head) * arrow_len
        ax.quiver(
            mid[:, 0],
            mid[:, 1],
            u[:, 0],
            u[:, 1],
            color=colors[i],
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.0045,
            headwidth=4.5,
            headlength=5,
            headaxislength=4.5,
            pivot="middle",
            zorder=5 + ev,
        )
        ax.plot(*xy[0], "o", ms=8, mfc="white", mec=colors[i], mew=2.0, zorder=7)
        ax.add_patch(
            Polygon(
                final.body[i], closed=True, fc=colors[i], ec="black", lw=0.6, alpha=0.55, zorder=6
            )
        )
        ax.add_patch(
            Polygon(
                final.fin[i], closed=True, fc=colors[i], ec="black", lw=0.6, alpha=0.55, zorder=6
            )
        )
    handles, _ = ax.get_legend_handles_labels()
    handles.append(
        Line2D([], [], ls="none", marker="o", ms=8, mfc="white", mec="0.3", mew=2.0, label="start")
    )
    handles.append(
        Line2D(
            [],
            [],
            ls="none",
            marker=(3, 0, -90),
            ms=10,
            mfc="0.6",
            mec="black",
            alpha=0.6,
            label="final pose (to scale)",
        )
    )
    handles.append(Line2D([], [], ls="--", color="0.45", label=f"|p| = {OPERATIONAL_RADIUS_M:g} m"))
    if traj.captured and P < N:
        e = poses[-1, P, :2]
        ax.add_patch(
            Circle(
                tuple(e), traj.capture_radius, fill=False, ec=EVADER_COLOR, lw=1.5, ls="-", zorder=8
            )
        )
        ax.plot(*e, marker="*", ms=18, mfc="gold", mec="black", mew=1.0, ls="none", zorder=9)
        handles.append(
            Line2D(
                [],
                [],
                ls="none",
                marker="*",
                ms=14,
                mfc="gold",
                mec="black",
                label=f"capture (R_c = {traj.capture_radius:g} m)",
            )
        )
    ax.legend(
        handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=True, fontsize=9
    )
    outcome = _outcome(traj, T)
    head = f"{title}: " if title else ""
    ax.set_title(
        f"{head}{outcome}\n{P} pursuers vs {N - P} evader, {traj.model} model, dt = {traj.dt:g} s",
        fontsize=11,
    )
    ax.grid(True, alpha=0.25)
    out = _save(fig, path, dpi, bbox_inches="tight")
    return out


# --------------------------------------------------------------------------------------------
# 2. animation
# --------------------------------------------------------------------------------------------


def animate_episode(
    traj: Trajectory,
    path: str | Path,
    fps: float | None = None,
    max_frames: int = 200,
    frames_per_step: int = 4,
    dpi: int = 80,
    figsize: tuple[float, float] = (6.25, 5.0),
    trail_s: float | None = None,
    cpg_params: CPGParams | None = None,
    title: str | None = None,
) -> Path:
    """Save a GIF of one episode (matplotlib.animation.PillowWriter) and return its path.

    Every robot is a fish (:func:`fish_shape`, body length ``PROTOTYPE.length_m`` to scale)
    whose J-joint tail follows one :class:`~shoal.robot.cpg.CPG` batched over the N robots,
    driven by each robot's command at that step (:func:`tail_commands`). Frames are uniform in
    time, ``frames_per_step`` per decision step dt but at most ``max_frames`` in all
    (F = min(T*frames_per_step + 1, max_frames), see :func:`frame_times`); poses are linearly
    interpolated between the recorded ones (heading unwrapped). Shown: pool, operational area,
    trails (the last ``trail_s`` seconds; None = the whole path), step counter and time, and on
    the final frame the capture star and circle if traj.captured.

    fps: playback rate; None picks twice real time, clamped to [6, 20] frames/s. The GIF's
    size is figsize * dpi pixels (default 500 x 400). Raises ValueError for an empty trajectory.
    """
    poses, _ = _check_trajectory(traj)
    T, N = poses.shape[0] - 1, poses.shape[1]
    P = traj.n_pursuers
    times = frame_times(T, traj.dt, frames_per_step, max_frames)
    F = len(times)
    if fps is None:
        fps = float(np.clip(2.0 * (F - 1) / (T * traj.dt), 6.0, 20.0))
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    f_hz, offset = tail_commands(traj)
    theta = tail_angles(f_hz, offset, traj.dt, times, cpg_params)  # [F, N, J]
    frames = _interp_poses(poses, traj.dt, times)  # [F, N, 3]
    shapes = fish_shape(frames, theta)  # body [F, N, 2S, 2]

    colors = robot_colors(P, N)
    fig = _new_figure(figsize, dpi=dpi)
    ax = fig.add_axes((0.1, 0.08, 0.88, 0.78))
    _draw_arena(ax, traj.pool, margin=0.1)
    ax.tick_params(labelsize=8)
    ax.xaxis.label.set_size(9)
    ax.yaxis.label.set_size(9)
    trails, bodies, fins = [], [], []
    for i in range(N):
        ev = i >= P
        ax.plot(*poses[0, i, :2], "o", ms=5, mfc="white", mec=colors[i], mew=1.5, zorder=2)
        (line,) = ax.plot([], [], "-", color=colors[i], lw=1.4, alpha=0.6, zorder=3)
        trails.append(line)
        body = Polygon(
            shapes.body[0, i], closed=True, fc=colors[i], ec="black", lw=0.6, zorder=5 + ev
        )
        fin = Polygon(
            shapes.fin[0, i], closed=True, fc=colors[i], ec="black", lw=0.6, zorder=5 + ev
        )
        ax.add_patch(body)
        ax.add_patch(fin)
        bodies.append(body)
        fins.append(fin)
    names = _labels(P, N)
    handles = [Line2D([], [], color=colors[i], lw=4, label=names[i]) for i in range(N)]
    fig.legend(
        handles=handles,
        loc="upper right",
        bbox_to_anchor=(0.985, 0.93),
        fontsize=7,
        ncol=min(N, 4),
        frameon=False,
        handlelength=1.2,
        columnspacing=1.0,
    )
    clock = fig.text(0.1, 0.885, "", va="center", ha="left", fontsize=9, family="monospace")
    head = f"{title}: " if title else ""
    fig.suptitle(
        f"{head}{traj.model}, {P} pursuers vs {N - P} evader - {_outcome(traj, T)}",
        fontsize=10,
        y=0.985,
    )
    capture_artists: list[Any] = []
    if traj.captured and P < N:
        e = poses[-1, P, :2]
        circ = Circle(
            tuple(e),
            traj.capture_radius,
            fill=False,
            ec=EVADER_COLOR,
            lw=1.6,
            zorder=8,
            visible=False,
        )
        ax.add_patch(circ)
        (star,) = ax.plot(
            *e, marker="*", ms=16, mfc="gold", mec="black", ls="none", zorder=9, visible=False
        )
        capture_artists = [circ, star]
    animated = sorted([*trails, *bodies, *fins, *capture_artists], key=lambda a: a.get_zorder())
    animated.append(clock)

    # trails: the interpolated positions of the frames so far (or of the last trail_s)
    trail_len = None if trail_s is None else max(1, int(round(trail_s / max(times[1], 1e-9))))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = _BlitPillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi):
        writer.set_animated(animated)
        for k in range(F):
            lo = 0 if trail_len is None else max(0, k - trail_len)
            for i in range(N):
                trails[i].set_data(frames[lo : k + 1, i, 0], frames[lo : k + 1, i, 1])
                bodies[i].set_xy(shapes.body[k, i])
                fins[i].set_xy(shapes.fin[k, i])
            step = min(int(times[k] / traj.dt + 1e-9), T)
            clock.set_text(f"step {step:3d}/{T}   t = {times[k]:5.1f} s")
            if k == F - 1:
                for a in capture_artists:
                    a.set_visible(True)
            writer.grab_frame()
    return path


class _BlitPillowWriter(PillowWriter):
    """PillowWriter that renders the static figure once and redraws only animated artists.

    After :meth:`set_animated`, each :meth:`grab_frame` restores the cached background and
    draws the given artists on top (matplotlib's blitting), which is several times faster
    than the full redraw of :meth:`PillowWriter.grab_frame`. Without animated artists, or on a
    canvas that cannot blit, it falls back to the full redraw.
    """

    _animated: list[Any] | None = None
    _background: Any = None

    def set_animated(self, artists: list[Any]) -> None:
        canvas = self.fig.canvas
        if not getattr(canvas, "supports_blit", False) or not hasattr(self, "_frames"):
            return
        self._animated = list(artists)
        for a in self._animated:
            a.set_animated(True)
        canvas.draw()
        self._background = canvas.copy_from_bbox(self.fig.bbox)

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        if self._animated is None:
            super().grab_frame(**savefig_kwargs)
            return
        canvas = self.fig.canvas
        canvas.restore_region(self._background)
        for a in self._animated:
            if a.get_visible():
                self.fig.draw_artist(a)
        rgba = np.asarray(canvas.buffer_rgba())
        self._frames.append(Image.fromarray(rgba[..., :3].copy(), "RGB"))

    def finish(self) -> None:
        """Quantise every frame to one shared palette (fast), then write the GIF."""
        frames = getattr(self, "_frames", None)
        if not frames or any(f.mode != "RGB" for f in frames):
            super().finish()
            return
        # the palette: median cut over a mosaic of a few frames spread over the episode
        pick = [frames[i] for i in np.linspace(0, len(frames) - 1, min(4, len(frames))).astype(int)]
        w, h = pick[0].size
        mosaic = Image.new("RGB", (w * len(pick), h))
        for j, f in enumerate(pick):
            mosaic.paste(f, (j * w, 0))
        palette = mosaic.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        quantised = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        quantised[0].save(
            self.outfile,
            save_all=True,
            append_images=quantised[1:],
            duration=int(1000 / self.fps),
            loop=0,
        )


# --------------------------------------------------------------------------------------------
# 3. learning curves
# --------------------------------------------------------------------------------------------


def _interval(rows: Sequence[Mapping[str, Any]], y: str) -> tuple[np.ndarray, np.ndarray] | None:
    if all(f"{y}_lo" in r and f"{y}_hi" in r for r in rows):
        return (
            np.array([float(r[f"{y}_lo"]) for r in rows]),
            np.array([float(r[f"{y}_hi"]) for r in rows]),
        )
    if all(f"{y}_ci" in r for r in rows):
        ci = np.array([[float(v) for v in r[f"{y}_ci"]] for r in rows])
        return ci[:, 0], ci[:, 1]
    return None


def plot_learning_curve(
    rows: Sequence[Mapping[str, Any]] | Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | Path,
    x: str = "episodes",
    y: str = "success_rate",
    title: str | None = None,
    xlabel: str | None = None,
    ylabel: str | None = None,
    ylim: tuple[float, float] | None = None,
    dpi: int = 120,
) -> Path:
    """Save a learning curve as a PNG and return its path.

    rows: a list of dicts (e.g. evaluation rows with keys ``episodes``, ``wall_s``,
    ``success_rate``, ``success_rate_lo``, ``success_rate_hi``), or a dict name -> such a list
    for several curves (one legend entry each). The curve is ``y`` against ``x`` (sorted by x;
    rows lacking either key are skipped); a shaded band is drawn when every row of a curve
    has ``{y}_lo`` and ``{y}_hi`` (or a pair ``{y}_ci``). ``x="wall_s"`` gives success against
    wall-clock seconds. Rates (y ending in ``_rate``) get y limits [0, 1] unless ``ylim`` is
    given. Raises ValueError when no curve has a point.
    """
    if isinstance(rows, Mapping):
        curves = {str(k): list(v) for k, v in rows.items()}
    else:
        curves = {"": list(rows)}
    cleaned: dict[str, list[Mapping[str, Any]]] = {}
    for name, rs in curves.items():
        for r in rs:
            if not isinstance(r, Mapping):
                raise ValueError(f"learning-curve rows must be dicts, got {type(r).__name__}")
        keep = [r for r in rs if r.get(x) is not None and r.get(y) is not None]
        if keep:
            cleaned[name] = sorted(keep, key=lambda r: float(r[x]))
    if not cleaned:
        raise ValueError(f"no learning-curve points: no row has both {x!r} and {y!r}")
    fig = _new_figure((6.4, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    for n, (name, rs) in enumerate(cleaned.items()):
        color = f"C{n % 10}"
        xs = np.array([float(r[x]) for r in rs])
        ys = np.array([float(r[y]) for r in rs])
        ax.plot(xs, ys, "-o", color=color, ms=3.5, lw=1.8, label=name or None)
        band = _interval(rs, y)
        if band is not None:
            ax.fill_between(xs, band[0], band[1], color=color, alpha=0.2, lw=0)
    pretty = {
        "episodes": "training episodes",
        "wall_s": "wall-clock time (s)",
        "success_rate": "capture success rate",
    }
    ax.set_xlabel(xlabel or pretty.get(x, x))
    ax.set_ylabel(ylabel or pretty.get(y, y))
    if ylim is not None:
        ax.set_ylim(*ylim)
    elif y.endswith("_rate"):
        ax.set_ylim(-0.02, 1.02)
    ax.grid(True, alpha=0.3)
    if any(cleaned):
        ax.legend(fontsize=9, loc="best")
    if title:
        ax.set_title(title)
    out = _save(fig, path, dpi, bbox_inches="tight")
    return out
