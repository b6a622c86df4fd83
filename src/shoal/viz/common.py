"""What every picture shares: the trajectory record's checks, the arena, the canvas.

viz draws an episode record (:class:`shoal.episode.Trajectory`, a foundation module), so it
never imports the evaluation code or the environment that produce one; the arena and the
canvas come from :mod:`shoal.viz.drawing` (re-exported here), which the env's adapters draw
with too. Everything renders off-screen on matplotlib's Agg canvas (``Figure`` +
``FigureCanvasAgg``, no pyplot, no global backend switch, never ``show``). Units are SI: m,
rad, s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from shoal.episode import Trajectory
from shoal.viz.drawing import OPERATIONAL_RADIUS_M, draw_arena, new_figure, to_numpy

__all__ = [
    "OPERATIONAL_RADIUS_M",
    "Trajectory",
    "check_trajectory",
    "draw_arena",
    "new_figure",
    "outcome_text",
    "save_figure",
    "to_numpy",
]


def check_trajectory(traj: Trajectory | None) -> tuple[np.ndarray, np.ndarray]:
    """Validated (poses [T+1, N, 3] float64, actions [T, N, ...]) as numpy; T >= 1.

    Raises ValueError for None, an empty episode, mismatched shapes, an n_pursuers that does
    not fit N, or non-finite poses.
    """
    if traj is None:
        raise ValueError("no trajectory to plot (got None; run_episodes(record=True) keeps one)")
    poses = to_numpy(traj.poses).astype(np.float64)
    actions = to_numpy(traj.actions)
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


def outcome_text(traj: Trajectory, T: int) -> str:
    """The episode's outcome in words, e.g. ``"captured in 21 steps (10.5 s)"``; T steps."""
    t = T * traj.dt
    if traj.captured:
        return f"captured in {T} steps ({t:.1f} s)"
    return f"not captured, {T} steps ({t:.1f} s)"


def save_figure(fig: Figure, path: str | Path, dpi: int, **kw: Any) -> Path:
    """Save ``fig`` to ``path`` (parent folders created) at ``dpi``; return the path.

    kw: passed on to ``Figure.savefig`` (e.g. ``bbox_inches="tight"``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, **kw)
    return path
