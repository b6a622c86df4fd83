"""Per-component bounds of the observation vectors and of the global state.

Read off the layouts of :mod:`shoal.env.observations`; both adapters (PettingZoo spaces,
TorchRL specs) use them, so a vector that leaves its bounds is a bug in one place.

Every robot stays inside the pool (positions are clamped to the walls), so with the pool's
half-extents (hx, hy) m and its diagonal ``diag = 2 |(hx, hy)|`` m:

| component                                  | bounds          |
|--------------------------------------------|-----------------|
| own x, own y (m)                           | [-hx, hx], [-hy, hy] |
| robot-frame dx, dy of another robot (m)    | [-diag, diag]   |
| distance to another robot (m)              | [0, diag]       |
| cos / sin (heading, relative heading)      | [-1, 1]         |
| visible flag, slot mask                    | [0, 1]          |
| heading psi, bearing (rad, ``global``)     | [-pi, pi]       |

Derived lengths (dx, dy, distances) get a float32 rounding margin of a few ulps; positions,
cos/sin, flags and wrapped angles are exact in float32.
"""

from __future__ import annotations

import math

import numpy as np

from shoal.env.observations import SELF_DIM, SLOT_DIM, TARGET_DIM, GlobalLayout, LocalLayout

__all__ = ["observation_bounds", "state_bounds"]

_PI = np.float32(math.pi)  # float32(pi) > pi, so it holds every wrapped float32 angle


def _lengths(pool: tuple[float, float]) -> tuple[np.float32, np.float32, np.float32]:
    """(hx, hy, diag) in float32; diag with a rounding margin (it is computed in float32)."""
    hx, hy = (np.float32(np.float32(p) / np.float32(2)) for p in pool)
    diag = np.float32(math.hypot(float(pool[0]), float(pool[1])) * (1 + 1e-6))
    return hx, hy, diag


def observation_bounds(
    kind: str, n_slots: int, pool: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), float32 [D] each, of one agent's observation vector.

    ``kind``: ``"local"`` (``n_slots`` = K slots, :class:`LocalLayout`) or ``"global"``
    (``n_slots`` = M other robots, :class:`GlobalLayout`); ``pool``: (width m, height m).
    """
    hx, hy, diag = _lengths(pool)
    if kind == "local":
        # a robot-frame entry of another robot: dx, dy, distance, cos, sin
        rel_lo = [-diag, -diag, 0.0, -1.0, -1.0]
        rel_hi = [diag, diag, diag, 1.0, 1.0]
        lo = [-hx, -hy, -1.0, -1.0] + rel_lo + [0.0] + rel_lo * n_slots + [0.0] * n_slots
        hi = [hx, hy, 1.0, 1.0] + rel_hi + [1.0] + rel_hi * n_slots + [1.0] * n_slots
        assert len(lo) == LocalLayout(n_slots).dim == SELF_DIM + TARGET_DIM + 6 * n_slots
        assert len(rel_lo) == SLOT_DIM
    elif kind == "global":
        m = n_slots
        lo = [-hx, -hy, -_PI] + [0.0] * m + [-_PI] * m
        hi = [hx, hy, _PI] + [diag] * m + [_PI] * m
        assert len(lo) == GlobalLayout(m).dim
    else:
        raise ValueError(f"observation kind must be 'local' or 'global', got {kind!r}")
    return np.asarray(lo, np.float32), np.asarray(hi, np.float32)


def state_bounds(n_robots: int, pool: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), float32 [4 N] each, of the global state (x m, y m, cos psi, sin psi)."""
    hx, hy, _ = _lengths(pool)
    lo = np.tile(np.asarray([-hx, -hy, -1.0, -1.0], np.float32), n_robots)
    return lo, -lo
