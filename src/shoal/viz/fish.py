"""The drawn fish: body outline, tail angles from the CPG, robot colours and labels.

Geometry of the drawn fish (:func:`fish_shape`): the pose (x, y, psi) is the midpoint of the
straight body; the nose lies ``length/2`` ahead of it along psi. A rigid head/body of
``HEAD_FRACTION * length`` is followed by J tail segments (lengths ``TAIL_WEIGHTS``,
normalised to the rest of the length). Joint angle theta_i rotates segment i relative to
segment i-1; positive theta bends the tail toward the fish's left (+y in the body frame), the
side a positive bias b steers to (positive b gives positive yaw rate in P2's table). With all
joint angles zero the fish is straight and nose-to-tip exactly ``length`` long.

The tail's joint angles come from one :class:`shoal.robot.cpg.CPG` batched over the robots
(:func:`tail_angles`), driven by each robot's per-step command (:func:`tail_commands`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from shoal.robot.cpg import CPG, CPGParams
from shoal.robot.motion import ModelChoice, build_model
from shoal.robot.spec import PROTOTYPE
from shoal.viz.common import TrajectoryLike, check_trajectory, to_numpy

__all__ = [
    "EVADER_COLOR",
    "FishShape",
    "fish_shape",
    "robot_colors",
    "robot_labels",
    "tail_angles",
    "tail_commands",
]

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


def robot_colors(n_pursuers: int, n_robots: int) -> list[str]:
    """Colours of the N robots: pursuers in blues/greens, evaders (index >= n_pursuers) red."""
    return [
        PURSUER_COLORS[i % len(PURSUER_COLORS)] if i < n_pursuers else EVADER_COLOR
        for i in range(n_robots)
    ]


def robot_labels(n_pursuers: int, n_robots: int) -> list[str]:
    """Legend labels of the N robots: ``pursuer i``, then ``evader`` (or ``evader k``)."""
    n_ev = n_robots - n_pursuers
    ev = ["evader"] if n_ev == 1 else [f"evader {k}" for k in range(n_ev)]
    return [f"pursuer {i}" for i in range(n_pursuers)] + ev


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
    """(head length m, tail segment lengths [J] m) of a fish ``length`` m long."""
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
    pose = to_numpy(pose).astype(np.float64)
    theta = to_numpy(theta).astype(np.float64)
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


def tail_commands(traj: TrajectoryLike) -> tuple[np.ndarray, np.ndarray]:
    """Per-step CPG commands of every robot: (f [T, N] Hz, offset [T, N] rad).

    The trajectory's motion model says what a CPG plays for each action (discrete [T, N] or
    continuous [T, N, 2]): :meth:`shoal.robot.motion.MotionModel.cpg_command`. An unknown
    model name raises ValueError.
    """
    check_trajectory(traj)
    a = torch.as_tensor(traj.actions).detach().cpu()
    model = build_model(ModelChoice(traj.model, traj.dt))
    f, offset = model.cpg_command(a, discrete=not a.is_floating_point())
    return f.numpy(), offset.numpy()


def tail_angles(
    f_hz: np.ndarray,
    offset: np.ndarray,
    dt: float,
    times: np.ndarray,
    params: CPGParams | None = None,
    warmup_s: float = 1.0,
) -> np.ndarray:
    """Joint angles [F, N, J] rad at ``times`` [F] s from one CPG batched over the N robots.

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
