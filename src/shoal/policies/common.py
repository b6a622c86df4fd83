"""Shared pieces of the scripted policies: decoding observations, steering, wall terms."""

from __future__ import annotations

from collections.abc import Callable

import torch

from shoal.env.core import Team
from shoal.env.observations import Rows, decode_positions
from shoal.robot.tracker import TrackerGains, _waypoint_velocity, track

_HALF_CACHE: dict[tuple, torch.Tensor] = {}


def _half_pool(
    pool: tuple[float, float], device: torch.device | str, shape: tuple[int, ...] = (2,)
) -> torch.Tensor:
    """The pool's half extents (m) as a cached tensor of ``shape`` (2 elements)."""
    key = (tuple(pool), torch.device(device), shape)
    if key not in _HALF_CACHE:
        _HALF_CACHE[key] = (torch.tensor(key[0], device=device) / 2).reshape(shape)
    return _HALF_CACHE[key]


def _pool_box(
    pool: tuple[float, float], device: torch.device | str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(-half, half) [2, 1] each, cached: the pool's corners for clamping rows [2, R]."""
    half = _half_pool(pool, device, (2, 1))
    key = (tuple(pool), torch.device(device), "-")
    if key not in _HALF_CACHE:
        _HALF_CACHE[key] = -half
    return _HALF_CACHE[key], half


def decode(
    ctx: Team, obs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(own pose [E, n, 3], target xy [E, n, 2], slots xy [E, n, K, 2], mask [E, n, K])."""
    return decode_positions(obs, ctx.obs_kind, ctx.n_slots)


def steer(
    ctx: Team, own: torch.Tensor, waypoint: torch.Tensor, cruise: float = 0.45
) -> torch.Tensor:
    """Drive each robot toward its waypoint [E, n, 2] through the backstepping tracker."""
    half = _half_pool(ctx.pool, own.device)
    waypoint = torch.maximum(torch.minimum(waypoint, half), -half)
    gains = TrackerGains(cruise_speed=cruise, slow_radius=0.05)
    return track(ctx.model, own, waypoint, ctx.limits, discrete=ctx.discrete, gains=gains)


def random(
    ctx: Team, generator: torch.Generator | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The ``random`` policy of either team: uniformly random valid actions
    (:meth:`~shoal.env.core.Team.random_actions`) for observations [E, n, D]."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        return ctx.random_actions(obs.shape[0], generator, obs.device)

    return act


def wall_distances(xy: torch.Tensor, pool: tuple[float, float]) -> torch.Tensor:
    """Distances [..., 4] from xy [..., 2] to the walls (+x, -x, +y, -y), m."""
    hx, hy = pool[0] / 2, pool[1] / 2
    return torch.stack([hx - xy[..., 0], xy[..., 0] + hx, hy - xy[..., 1], xy[..., 1] + hy], -1)


def steer_rows(ctx: Team, rows: Rows, waypoint: torch.Tensor, cruise: float = 0.45) -> torch.Tensor:
    """:func:`steer` toward waypoints [2, R]: actions [E, n, 2] (continuous) or [E, n]."""
    waypoint = torch.clamp(waypoint, *_pool_box(ctx.pool, waypoint.device))
    gains = TrackerGains(cruise_speed=cruise, slow_radius=0.05)
    x, y = rows.xy.unbind(0)
    tx, ty = waypoint.unbind(0)
    v, omega = _waypoint_velocity(x, y, rows.psi, rows.c, rows.s, tx, ty, gains)
    shape = (rows.E, rows.n)
    return ctx.model.velocity_to_action(
        v.view(shape), omega.view(shape), ctx.limits, discrete=ctx.discrete
    )
