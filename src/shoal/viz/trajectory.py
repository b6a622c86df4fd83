"""P1-style figure of one episode (PNG): pool, operational area, paths, starts, capture."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon

from shoal.viz.common import (
    OPERATIONAL_RADIUS_M,
    Trajectory,
    check_trajectory,
    draw_arena,
    new_figure,
    outcome_text,
    save_figure,
)
from shoal.viz.fish import EVADER_COLOR, fish_shape, robot_colors, robot_labels

__all__ = ["plot_trajectory"]


def plot_trajectory(
    traj: Trajectory,
    path: str | Path,
    title: str | None = None,
    arrows_per_robot: int = 12,
    dpi: int = 120,
) -> Path:
    """Save a P1-style picture of one episode as a PNG and return its path.

    traj: an episode record (:class:`shoal.episode.Trajectory`; poses [T+1, N, 3] in m, m,
    rad; pursuers first, the evader at index n_pursuers). Drawn: the pool rectangle
    (traj.pool, centred at the origin), P2's operational-area circle |p| = 2 m (dashed),
    every robot's path with about ``arrows_per_robot`` arrows along its direction of motion,
    a start marker (circle) and an end marker (fish silhouette at the final pose), and, when
    traj.captured, the capture point: a star at the evader's final position with a circle of
    traj.capture_radius around it. Title:
    ``title`` (if given) plus the outcome and the number of steps. Raises ValueError for an
    empty trajectory.
    """
    poses, _ = check_trajectory(traj)
    T, N = poses.shape[0] - 1, poses.shape[1]
    P = traj.n_pursuers
    colors, labels = robot_colors(P, N), robot_labels(P, N)
    fig = new_figure((8.6, 5.8))
    ax = fig.add_subplot(1, 1, 1)
    draw_arena(ax, traj.pool)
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
    outcome = outcome_text(traj, T)
    head = f"{title}: " if title else ""
    ax.set_title(
        f"{head}{outcome}\n{P} pursuers vs {N - P} evader, {traj.model} model, dt = {traj.dt:g} s",
        fontsize=11,
    )
    ax.grid(True, alpha=0.25)
    out = save_figure(fig, path, dpi, bbox_inches="tight")
    return out
