"""GIF of one episode: every robot a fish whose tail beats with the CPG driven by its command.

Frames are uniform in time (:func:`frame_times`), poses linearly interpolated between the
recorded ones; the static figure is rendered once and only the moving artists are redrawn
per frame (:class:`_BlitPillowWriter`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon
from PIL import Image

from shoal.robot.cpg import CPGParams
from shoal.viz.common import (
    Trajectory,
    check_trajectory,
    draw_arena,
    new_figure,
    outcome_text,
)
from shoal.viz.fish import (
    EVADER_COLOR,
    fish_shape,
    robot_colors,
    robot_labels,
    tail_angles,
    tail_commands,
)

__all__ = ["animate_episode", "frame_times"]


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
    poses, _ = check_trajectory(traj)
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
    fig = new_figure(figsize, dpi=dpi)
    ax = fig.add_axes((0.1, 0.08, 0.88, 0.78))
    draw_arena(ax, traj.pool, margin=0.1)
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
    names = robot_labels(P, N)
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
        f"{head}{traj.model}, {P} pursuers vs {N - P} evader - {outcome_text(traj, T)}",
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
        """Mark ``artists`` as the ones redrawn per frame and cache the static background."""
        canvas = self.fig.canvas
        if not getattr(canvas, "supports_blit", False) or not hasattr(self, "_frames"):
            return
        self._animated = list(artists)
        for a in self._animated:
            a.set_animated(True)
        canvas.draw()
        self._background = canvas.copy_from_bbox(self.fig.bbox)

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        """Append one RGB frame: the cached background with the animated artists on top."""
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
