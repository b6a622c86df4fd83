"""Shared pieces of the scripted policies: decoding observations, steering, wall terms."""

from __future__ import annotations

import torch

from shoal.env.observations import SELF_DIM, SLOT_DIM, TARGET_DIM, decode_positions
from shoal.robot.tracker import TrackerGains, _waypoint_velocity, track

_HALF_CACHE: dict[tuple, torch.Tensor] = {}


def _half_pool(pool, device, shape: tuple[int, ...] = (2,)) -> torch.Tensor:
    """The pool's half extents (m) as a cached tensor of ``shape`` (2 elements)."""
    key = (tuple(pool), torch.device(device), shape)
    if key not in _HALF_CACHE:
        _HALF_CACHE[key] = (torch.tensor(key[0], device=device) / 2).reshape(shape)
    return _HALF_CACHE[key]


def _pool_box(pool, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(-half, half) [2, 1] each, cached: the pool's corners for clamping rows [2, R]."""
    half = _half_pool(pool, device, (2, 1))
    key = (tuple(pool), torch.device(device), "-")
    if key not in _HALF_CACHE:
        _HALF_CACHE[key] = -half
    return _HALF_CACHE[key], half


def decode(ctx, obs: torch.Tensor):
    """(own pose [E, n, 3], target xy [E, n, 2], slots xy [E, n, K, 2], mask [E, n, K])."""
    return decode_positions(obs, ctx.obs_kind, ctx.n_slots)


def steer(ctx, own: torch.Tensor, waypoint: torch.Tensor, cruise: float = 0.45) -> torch.Tensor:
    """Drive each robot toward its waypoint [E, n, 2] through the backstepping tracker."""
    half = _half_pool(ctx.pool, own.device)
    waypoint = torch.maximum(torch.minimum(waypoint, half), -half)
    gains = TrackerGains(cruise_speed=cruise, slow_radius=0.05)
    return track(ctx.model, own, waypoint, ctx.limits, discrete=ctx.discrete, gains=gains)


def random_actions(ctx, n_envs: int, generator: torch.Generator | None, device) -> torch.Tensor:
    if ctx.discrete:
        return torch.randint(
            0, ctx.model.n_discrete, (n_envs, ctx.n_agents), generator=generator, device=device
        )
    return torch.rand(n_envs, ctx.n_agents, 2, generator=generator, device=device) * 2 - 1


def wall_distances(xy: torch.Tensor, pool) -> torch.Tensor:
    """Distances [..., 4] from xy [..., 2] to the walls (+x, -x, +y, -y), m."""
    hx, hy = pool[0] / 2, pool[1] / 2
    return torch.stack([hx - xy[..., 0], xy[..., 0] + hx, hy - xy[..., 1], xy[..., 1] + hy], -1)


# -- the same on "rows" -------------------------------------------------------------------------
# The scripted policies run inside every env step. Their per-robot quantities are rows [R]
# over the R = E n robots (env-major), so every op is one contiguous vectorized kernel: the
# batch-first [E, n, ...] formulation spends most of its time on tiny trailing dims.


class Rows:
    """Decoded observations as rows over R = E n robots (world frame).

    xy [2, R] (own position), psi, c, s [R] (own heading and its cos/sin), slots [2, K, R]
    (slot positions), mask [K, R] (1 where the slot holds a robot).
    """

    __slots__ = ("E", "n", "xy", "psi", "c", "s", "slots", "mask")

    def __init__(self, E, n, xy, psi, c, s, slots, mask) -> None:
        self.E, self.n = E, n
        self.xy, self.psi, self.c, self.s = xy, psi, c, s
        self.slots, self.mask = slots, mask


_COLS_CACHE: dict[tuple, torch.Tensor] = {}


def _columns(kind: str, dim: int, n_slots: int, device) -> torch.Tensor:
    """Observation columns decode_rows reads: local: x, y, cos, sin, the slots' dx (K), dy
    (K) and the mask (K); global: every column."""
    key = (kind, dim, n_slots, torch.device(device))
    if key not in _COLS_CACHE:
        if kind == "local":
            k0, K = SELF_DIM + TARGET_DIM, n_slots
            fx = [k0 + SLOT_DIM * k for k in range(K)]
            cols = [0, 1, 2, 3, *fx, *(c + 1 for c in fx), *range(k0 + K * SLOT_DIM, dim)]
        else:
            cols = list(range(dim))
        _COLS_CACHE[key] = torch.tensor(cols, dtype=torch.long, device=device)
    return _COLS_CACHE[key]


def decode_rows(ctx, obs: torch.Tensor) -> Rows:
    """The own pose and slots of :func:`decode` for observations [E, n, D], as :class:`Rows`."""
    E, n, D = obs.shape
    K = ctx.n_slots
    # the needed columns as contiguous rows [C, R]: an index_select along the transposed
    # view's first dim is ~3x faster than a transposing copy
    o = torch.index_select(obs.reshape(E * n, D).t(), 0, _columns(ctx.obs_kind, D, K, obs.device))
    if ctx.obs_kind == "local":
        x, y, c_obs, s_obs = o[:4]
        psi = torch.atan2(s_obs, c_obs)
        c, s = torch.cos(psi), torch.sin(psi)
        fx, fy = o[4 : 4 + K], o[4 + K : 4 + 2 * K]
        world = torch.empty(2, K, E * n, dtype=o.dtype, device=o.device)  # own + R(psi) f
        wx, wy = world
        torch.addcmul(x, c, fx, out=wx).addcmul_(s, fy, value=-1)
        torch.addcmul(y, s, fx, out=wy).addcmul_(c, fy)
        return Rows(E, n, o[0:2], psi, c, s, world, o[4 + 2 * K :])
    psi = o[2]
    m = (D - 3) // 2
    ang = o[3 + m :] + psi  # [m, R]
    dist = o[3 : 3 + m]
    world = torch.stack([torch.cos(ang), torch.sin(ang)]).mul_(dist).add_(o[0:2, None])
    return Rows(E, n, o[0:2], psi, torch.cos(psi), torch.sin(psi), world, torch.ones_like(dist))


def steer_rows(ctx, rows: Rows, waypoint: torch.Tensor, cruise: float = 0.45) -> torch.Tensor:
    """:func:`steer` toward waypoints [2, R]: actions [E, n, 2] (continuous) or [E, n]."""
    waypoint = torch.clamp(waypoint, *_pool_box(ctx.pool, waypoint.device))
    gains = TrackerGains(cruise_speed=cruise, slow_radius=0.05)
    x, y = rows.xy
    tx, ty = waypoint
    v, omega = _waypoint_velocity(x, y, rows.psi, rows.c, rows.s, tx, ty, gains)
    shape = (rows.E, rows.n)
    return ctx.model.velocity_to_action(
        v.view(shape), omega.view(shape), ctx.limits, discrete=ctx.discrete
    )
