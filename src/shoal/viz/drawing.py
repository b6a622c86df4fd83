"""How the robots and their pool are drawn: the pieces every picture shares, one frame as RGB.

:mod:`shoal.viz` sits below the env in the import layers (it reads records and draws; it
never imports the env), so the env's adapters render with this module (PettingZoo
``render_mode="rgb_array"``); :mod:`shoal.viz` re-exports its pieces (``shoal.viz.fish_shape``,
``shoal.viz.render_frame``, ...), so each exists once. Nothing here knows the env: a frame
is drawn from poses.

* :func:`draw_arena`: the pool (width x height m, centred at the origin) and P2's operational
  area |p| = 2 m (dashed) on a matplotlib axes.
* :func:`fish_shape`: the outline of a fish at a pose, its tail bent by J joint angles.
* :func:`robot_colors`, :func:`robot_labels`: pursuers in blues and greens, the evader red.
* :class:`FrameRenderer` / :func:`render_frame`: one frame of poses [N, 3] as an RGB array
  [H, W, 3] uint8, on an off-screen Agg canvas (the static pool drawn once, then only the
  fish, trails and text per frame).
* :class:`Window`: shows frames in a GUI window (``render_mode="human"``), where
  :func:`display_available` says there is a display.

Geometry of the drawn fish (:func:`fish_shape`): the pose (x, y, psi) is the midpoint of the
straight body; the nose lies ``length/2`` ahead of it along psi. A rigid head/body of
``HEAD_FRACTION * length`` is followed by J tail segments (lengths ``TAIL_WEIGHTS``,
normalised to the rest of the length). Joint angle theta_i rotates segment i relative to
segment i-1; positive theta bends the tail toward the fish's left (+y in the body frame), the
side a positive bias b steers to (positive b gives positive yaw rate in P2's table). With all
joint angles zero the fish is straight and nose-to-tip exactly ``length`` long.

Everything renders off-screen on matplotlib's Agg canvas (``Figure`` + ``FigureCanvasAgg``, no
pyplot, no global backend switch) except :class:`Window`. Units are SI: m, rad.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon, Rectangle

from shoal.display import display_available  # re-exported: one home, shoal.display
from shoal.robot.spec import PROTOTYPE

__all__ = [
    "EVADER_COLOR",
    "OPERATIONAL_RADIUS_M",
    "FishShape",
    "FrameRenderer",
    "Window",
    "display_available",
    "draw_arena",
    "fish_shape",
    "new_figure",
    "render_frame",
    "robot_colors",
    "robot_labels",
    "to_numpy",
]

OPERATIONAL_RADIUS_M = 2.0  # P2's operational area |p| < 2 m


def to_numpy(x: Any) -> np.ndarray:
    """A tensor (detached, on the CPU) or array-like as a numpy array of the same shape."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def draw_arena(ax: Any, pool: tuple[float, float], margin: float = 0.15) -> None:
    """Draw the pool (width, height) m centred at the origin and the dashed |p| = 2 m circle.

    Also sets equal aspect, the limits (pool plus ``margin`` m each side) and the axis labels.
    """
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


def new_figure(figsize: tuple[float, float], dpi: float = 100.0) -> Figure:
    """An off-screen figure of ``figsize`` inches on its own Agg canvas (no pyplot state)."""
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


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


class FrameRenderer:
    """Draws frames of one scene (pool, N robots) to RGB arrays, reusing one figure.

    ``n_pursuers`` of the ``n_robots`` are pursuers (drawn first, blues/greens), the rest
    evaders (red); ``pool`` (width m, height m) centred at the origin; ``capture_radius`` m is
    drawn around the evader on a capture frame. ``size``: (width px, height px) of the frames.
    """

    def __init__(
        self,
        n_pursuers: int,
        n_robots: int,
        pool: tuple[float, float],
        capture_radius: float,
        size: tuple[int, int] = (500, 400),
        dpi: int = 80,
    ) -> None:
        if not 0 <= n_pursuers <= n_robots or n_robots < 1:
            raise ValueError(f"n_pursuers={n_pursuers} does not fit n_robots={n_robots}")
        self.n_pursuers, self.n_robots = n_pursuers, n_robots
        self.capture_radius = float(capture_radius)
        self.fig = new_figure((size[0] / dpi, size[1] / dpi), dpi=dpi)
        ax = self.ax = self.fig.add_axes((0.1, 0.1, 0.87, 0.8))
        draw_arena(ax, pool, margin=0.1)
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_size(8)
        ax.yaxis.label.set_size(8)
        colors = robot_colors(n_pursuers, n_robots)
        straight = fish_shape(np.zeros((n_robots, 3)), np.zeros((n_robots, 3)))
        self.trails, self.bodies, self.fins = [], [], []
        for i in range(n_robots):
            ev = i >= n_pursuers
            (line,) = ax.plot([], [], "-", color=colors[i], lw=1.2, alpha=0.6, zorder=3)
            body = Polygon(straight.body[i], closed=True, fc=colors[i], ec="black", lw=0.6)
            fin = Polygon(straight.fin[i], closed=True, fc=colors[i], ec="black", lw=0.6)
            for patch in (body, fin):
                patch.set_zorder(5 + ev)
                ax.add_patch(patch)
            self.trails.append(line)
            self.bodies.append(body)
            self.fins.append(fin)
        self.ring = Circle((0.0, 0.0), self.capture_radius, fill=False, ec=EVADER_COLOR, lw=1.6)
        self.ring.set_zorder(8)
        ax.add_patch(self.ring)
        self.text = self.fig.text(0.1, 0.94, "", va="center", ha="left", fontsize=8)
        self._animated = [*self.trails, *self.bodies, *self.fins, self.ring, self.text]
        for a in self._animated:
            a.set_animated(True)
        canvas = self.fig.canvas
        canvas.draw()
        self._background = canvas.copy_from_bbox(self.fig.bbox)

    def __call__(
        self,
        pose: np.ndarray | torch.Tensor,
        trail: np.ndarray | torch.Tensor | None = None,
        text: str = "",
        captured: bool = False,
        theta: np.ndarray | torch.Tensor | None = None,
    ) -> np.ndarray:
        """One frame: RGB [H, W, 3] uint8 (a fresh array) of the robots at ``pose`` [N, 3].

        ``trail``: past positions [T, N, 2] m drawn as lines (None: none); ``text``: a caption
        above the pool; ``captured``: draw the capture circle around the first evader;
        ``theta``: tail joint angles [N, J] rad (None: straight fish).
        """
        pose = to_numpy(pose).astype(np.float64)
        N = self.n_robots
        if pose.shape != (N, 3) or not np.isfinite(pose).all():
            raise ValueError(f"pose must be finite [{N}, 3], got shape {pose.shape}")
        theta = np.zeros((N, 3)) if theta is None else to_numpy(theta)
        shape = fish_shape(pose, theta)
        for i in range(N):
            self.bodies[i].set_xy(shape.body[i])
            self.fins[i].set_xy(shape.fin[i])
            if trail is None:
                self.trails[i].set_data([], [])
            else:
                xy = to_numpy(trail)[:, i]
                self.trails[i].set_data(xy[:, 0], xy[:, 1])
        P = self.n_pursuers
        show_ring = bool(captured) and P < N
        self.ring.set_visible(show_ring)
        if show_ring:
            self.ring.set_center(tuple(pose[P, :2]))
        self.text.set_text(text)
        canvas = self.fig.canvas
        canvas.restore_region(self._background)
        for a in self._animated:
            if a.get_visible():
                self.fig.draw_artist(a)
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def render_frame(
    pose: np.ndarray | torch.Tensor,
    n_pursuers: int,
    pool: tuple[float, float] = (5.0, 4.0),
    capture_radius: float = 0.3,
    captured: bool = False,
    size: tuple[int, int] = (500, 400),
) -> np.ndarray:
    """One frame of the robots at ``pose`` [N, 3] (x m, y m, psi rad; pursuers first) in the
    pool, as RGB [H, W, 3] uint8 (H, W = ``size`` reversed). For many frames of one scene,
    keep a :class:`FrameRenderer` (several times faster per frame)."""
    pose = to_numpy(pose)
    renderer = FrameRenderer(n_pursuers, pose.shape[0], pool, capture_radius, size=size)
    return renderer(pose, captured=captured)


class Window:
    """A GUI window that shows RGB frames [H, W, 3] (``render_mode="human"``).

    Opened on the first :meth:`show` through matplotlib's pyplot (so it uses the GUI backend
    matplotlib picks); :meth:`close` closes it.
    """

    def __init__(self, title: str = "shoal") -> None:
        self.title = title
        self._plt: Any = None
        self._fig: Any = None
        self._image: Any = None

    def show(self, rgb: np.ndarray, pause_s: float = 0.001) -> None:
        """Show ``rgb`` [H, W, 3] uint8 and let the GUI process its events for ``pause_s``."""
        if self._plt is None:
            # pyplot only when a window is asked for: it sets up a GUI backend, which the
            # off-screen pictures (and every headless user) must never pay for
            import matplotlib.pyplot as plt  # noqa: PLC0415

            self._plt = plt
        plt = self._plt
        if self._fig is None or not plt.fignum_exists(self._fig.number):
            h, w = rgb.shape[:2]
            self._fig = plt.figure(self.title, figsize=(w / 80, h / 80), dpi=80)
            ax = self._fig.add_axes((0, 0, 1, 1))
            ax.set_axis_off()
            self._image = ax.imshow(rgb)
            plt.show(block=False)
        else:
            self._image.set_data(rgb)
            self._fig.canvas.draw_idle()
        plt.pause(pause_s)

    def close(self) -> None:
        """Close the window (if one is open)."""
        if self._plt is not None and self._fig is not None:
            self._plt.close(self._fig)
        self._fig = self._image = None
