"""Shared pieces of the scripted policies: decoding observations, steering, wall terms."""

from __future__ import annotations

import torch

from shoal.env.observations import decode_positions
from shoal.robot.tracker import TrackerGains, track


def decode(ctx, obs: torch.Tensor):
    """(own pose [E, n, 3], target xy [E, n, 2], slots xy [E, n, K, 2], mask [E, n, K])."""
    return decode_positions(obs, ctx.obs_kind, ctx.n_slots)


def steer(ctx, own: torch.Tensor, waypoint: torch.Tensor, cruise: float = 0.45) -> torch.Tensor:
    """Drive each robot toward its waypoint [E, n, 2] through the backstepping tracker."""
    half = torch.tensor(ctx.pool, device=own.device) / 2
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
