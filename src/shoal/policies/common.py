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


def decode_rows(ctx, obs: torch.Tensor) -> Rows:
    """The own pose and slots of :func:`decode` for observations [E, n, D], as :class:`Rows`."""
    E, n, D = obs.shape
    o = obs.reshape(E * n, D).t().contiguous()  # [D, R]
    K = ctx.n_slots
    if ctx.obs_kind == "local":
        xy = o[0:2]
        psi = torch.atan2(o[3], o[2])
        c, s = torch.cos(psi), torch.sin(psi)
        k0 = SELF_DIM + TARGET_DIM
        local = o[k0 : k0 + K * SLOT_DIM].view(K, SLOT_DIM, -1)
        fx, fy = local[:, 0], local[:, 1]
        world = torch.empty(2, K, E * n, dtype=o.dtype, device=o.device)  # own + R(psi) f
        torch.addcmul(xy[0], c, fx, out=world[0]).addcmul_(s, fy, value=-1)
        torch.addcmul(xy[1], s, fx, out=world[1]).addcmul_(c, fy)
        return Rows(E, n, xy, psi, c, s, world, o[k0 + K * SLOT_DIM :])
    psi = o[2]
    m = (D - 3) // 2
    ang = o[3 + m :] + psi  # [m, R]
    dist = o[3 : 3 + m]
    world = torch.stack([torch.cos(ang), torch.sin(ang)]).mul_(dist).add_(o[0:2, None])
    return Rows(E, n, o[0:2], psi, torch.cos(psi), torch.sin(psi), world, torch.ones_like(dist))


def steer_rows(ctx, rows: Rows, waypoint: torch.Tensor, cruise: float = 0.45) -> torch.Tensor:
    """:func:`steer` toward waypoints [2, R]: actions [E, n, 2] (continuous) or [E, n]."""
    half = _half_pool(ctx.pool, waypoint.device, (2, 1))
    waypoint = torch.clamp(waypoint, -half, half)
    gains = TrackerGains(cruise_speed=cruise, slow_radius=0.05)
    xy = rows.xy
    v, omega = _waypoint_velocity(
        xy[0], xy[1], rows.psi, rows.c, rows.s, waypoint[0], waypoint[1], gains
    )
    shape = (rows.E, rows.n)
    return ctx.model.velocity_to_action(
        v.view(shape), omega.view(shape), ctx.limits, discrete=ctx.discrete
    )
