"""One recorded episode: the record an evaluation keeps, a session log replays into, and the
pictures (:mod:`shoal.viz`) draw. Units are SI: m, rad, s."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["Trajectory"]


@dataclass
class Trajectory:
    """One recorded episode.

    Attributes:
        poses: [T+1, N, 3] (x m, y m, psi rad) at the decisions and after the last one,
            pursuers first, evaders from index ``n_pursuers``.
        actions: [T, N, A] float (continuous) or [T, N] integer (discrete grid indices).
        captured: whether the episode ended in a capture.
        dt: decision step, s.
        n_pursuers: how many of the N robots are pursuers.
        pool: (width m, height m) of the pool, centred at the origin.
        capture_radius: R_c, m.
        model: the motion model's name (``"datadriven"``, ``"tailbeat"``, ``"tracked"``); the
            fish drawing reads the actions through it.
        limits: the N robots' agility (:class:`~shoal.robot.spec.Limits`, [N] each) that
            P1's waypoint actions are bounded by, so the drawing plays each robot's own
            command; None: the default scenario's robots.
    """

    poses: torch.Tensor | np.ndarray
    actions: torch.Tensor | np.ndarray
    captured: bool
    dt: float
    n_pursuers: int
    pool: tuple[float, float]
    capture_radius: float
    model: str
    limits: Any = None  # a shoal.robot.spec.Limits (this module sits below robot/)
