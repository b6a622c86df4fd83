"""Scripted pursuer teams (P1's non-learning baselines; docs/environment.md).

random, pure-pursuit, pronav (constant bearing), voronoi (move to the midpoint of the shared
edge of the evader's bounded Voronoi cell), encircle (slots around the evader assigned by
Hungarian matching). Each returns a callable: pursuer observations [E, P, D] -> actions.
Every one steers through the backstepping tracker, so it drives any motion model.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from shoal.env.core import Team
from shoal.policies.common import decode, random, steer


def team_positions(
    ctx: Team, obs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Own poses [E, P, 3], evader xy [E, P, 2] and teammates' xy [E, P, K, 2] with mask."""
    return decode(ctx, obs)


def pure_pursuit(
    ctx: Team, generator: torch.Generator | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Every pursuer heads straight for the evader."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        own, evader, _, _ = team_positions(ctx, obs)
        return steer(ctx, own, evader)

    return act


def pronav(
    ctx: Team, generator: torch.Generator | None = None, max_speed: float = 0.6
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Constant bearing: aim at the intercept point of the evader's estimated velocity.

    The evader's velocity is estimated by differencing its observed position between calls
    (capped at ``max_speed`` m/s, so a reset never produces a wild estimate).
    """
    state: dict[str, torch.Tensor] = {}
    speed = 0.3  # pursuer's nominal speed, m/s

    def act(obs: torch.Tensor) -> torch.Tensor:
        own, evader, _, _ = team_positions(ctx, obs)
        prev = state.get("prev")
        if prev is None or prev.shape != evader.shape:
            vel = torch.zeros_like(evader)
        else:
            vel = (evader - prev) / ctx.dt
            n = vel.norm(dim=-1, keepdim=True)
            vel = torch.where(n > max_speed, torch.zeros_like(vel), vel)
        state["prev"] = evader.clone()
        # solve |r + v t| = s t for the smallest t >= 0; without a real root (the evader
        # outruns s) the time of closest approach -b / 2a; else the distance over s
        r = evader - own[..., :2]
        a = (vel**2).sum(-1) - speed**2
        b = 2 * (r * vel).sum(-1)
        c = (r**2).sum(-1)
        disc = (b**2 - 4 * a * c).clamp(min=0)
        t = torch.where(a.abs() > 1e-6, (-b - torch.sqrt(disc)) / (2 * a), c / (-b).clamp(min=1e-6))
        t = torch.where(t > 0, t, r.norm(dim=-1) / speed).clamp(max=8.0)
        return steer(ctx, own, evader + vel * t[..., None])

    return act


def voronoi_targets(
    pursuers: torch.Tensor, evader: torch.Tensor, pool: tuple[float, float]
) -> torch.Tensor:
    """Voronoi-partition waypoints [E, P, 2] (batched, no loops over envs or agents).

    pursuers [E, P, 2], evader [E, 2] (m). The evader's cell is the pool rectangle cut by the
    bisector half-planes to each pursuer. A pursuer whose bisector bounds the cell moves to
    the midpoint of that shared edge; one with no shared edge moves at the evader.
    """
    E, P, _ = pursuers.shape
    hx, hy = pool[0] / 2, pool[1] / 2
    n = pursuers - evader[:, None]  # normals [E, P, 2]; cell: (x - m_j) . n_j <= 0
    m = 0.5 * (pursuers + evader[:, None])
    u = torch.stack([-n[..., 1], n[..., 0]], -1)
    u = u / u.norm(dim=-1, keepdim=True).clamp(min=1e-9)  # edge directions [E, P, 2]
    # constraints for a point m_i + s u_i: s * (u_i . n_j) <= (m_j - m_i) . n_j, all j != i,
    # plus the four walls: |x| <= hx, |y| <= hy.
    a = torch.einsum("eid,ejd->eij", u, n)  # [E, i, j]
    rhs = ((m[:, None] - m[:, :, None]) * n[:, None]).sum(-1)  # [E, i, j]
    wall_n = torch.tensor([[1.0, 0], [-1, 0], [0, 1], [0, -1]], device=pursuers.device)
    wall_b = torch.tensor([hx, hx, hy, hy], device=pursuers.device)
    a_w = torch.einsum("eid,wd->eiw", u, wall_n)
    rhs_w = wall_b - torch.einsum("eid,wd->eiw", m, wall_n)
    eye = torch.eye(P, dtype=torch.bool, device=pursuers.device)
    a = torch.where(eye, torch.zeros_like(a), a)
    rhs = torch.where(eye, torch.ones_like(rhs), rhs)
    A = torch.cat([a, a_w], -1)
    R = torch.cat([rhs, rhs_w], -1)
    big = 1e6
    ratio = R / torch.where(A.abs() < 1e-9, torch.full_like(A, 1e-9), A)
    hi = torch.where(A > 1e-9, ratio, torch.full_like(A, big)).min(-1).values
    lo = torch.where(A < -1e-9, ratio, torch.full_like(A, -big)).max(-1).values
    infeasible = ((A.abs() <= 1e-9) & (R < 0)).any(-1)
    shared = (hi > lo) & ~infeasible
    mid = m + 0.5 * (lo + hi).clamp(-big, big)[..., None] * u
    return torch.where(shared[..., None], mid, evader[:, None].expand(E, P, 2))


def voronoi(
    ctx: Team, generator: torch.Generator | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Move to the midpoint of the edge shared with the evader's bounded Voronoi cell."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        own, evader, mates, mask = team_positions(ctx, obs)
        E, P = own.shape[:2]
        # Each pursuer builds the partition from what it sees: itself and visible teammates
        # (invisible ones are pushed far away so they bound nothing).
        far = torch.full_like(mates, 1e3)
        if ctx.obs_kind == "global":
            mates, mask = mates[..., :-1, :], mask[..., :-1]  # drop the evader's entry
            far = far[..., :-1, :]
        mates = torch.where(mask[..., None] > 0, mates, far)
        gens = torch.cat([own[..., None, :2], mates], dim=-2)  # [E, P, P, 2], own first
        flat = gens.reshape(E * P, gens.shape[-2], 2)
        tgt = voronoi_targets(flat, evader.reshape(E * P, 2), ctx.pool)[:, 0]
        return steer(ctx, own, tgt.reshape(E, P, 2))

    return act


def _assign(cost: torch.Tensor) -> torch.Tensor:
    """Hungarian assignment per env: cost [E, P, P] -> slot index of each pursuer [E, P].

    Up to 6 pursuers every permutation is scored in one batched op; beyond that scipy's
    linear_sum_assignment runs per env (scripted baselines only, not a learner's hot path).
    """
    E, P, _ = cost.shape
    if P <= 6:
        perms = torch.tensor(list(itertools.permutations(range(P))), device=cost.device)
        total = cost[:, torch.arange(P, device=cost.device)[None], perms].sum(-1)  # [E, P!]
        return perms[total.argmin(-1)]
    out = np.empty((E, P), dtype=np.int64)
    c = cost.detach().cpu().numpy()
    for e in range(E):
        rows, cols = linear_sum_assignment(c[e])
        out[e, rows] = cols
    return torch.as_tensor(out, device=cost.device)


def encircle(
    ctx: Team, generator: torch.Generator | None = None, shrink: float = 0.55
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Slots evenly spaced on a circle around the evader, assigned by Hungarian matching.

    The circle's radius follows the team (``shrink`` x the mean distance to the evader), so the
    ring closes in; the slot ring is rotated so that one slot sits on the evader's escape side
    (away from the team's centroid). Assignment uses every pursuer's own position (as a
    tracking system gives them), whether or not its teammates see it.
    """

    def act(obs: torch.Tensor) -> torch.Tensor:
        own, evader, _, _ = team_positions(ctx, obs)
        E, P = own.shape[:2]
        pos = own[..., :2]
        e = evader[:, 0]  # all pursuers see the same evader (tracking system)
        centroid = pos.mean(1)
        away = e - centroid
        base = torch.atan2(away[:, 1], away[:, 0])
        ang = base[:, None] + 2 * torch.pi * torch.arange(P, device=obs.device)[None] / P
        dist = (pos - e[:, None]).norm(dim=-1)
        radius = (shrink * dist.mean(1, keepdim=True)).clamp(min=0.5 * ctx.capture_radius)
        slots = e[:, None] + radius[..., None] * torch.stack([torch.cos(ang), torch.sin(ang)], -1)
        cost = (pos[:, :, None] - slots[:, None]).norm(dim=-1)  # [E, P, P]
        pick = _assign(cost)
        tgt = slots[torch.arange(E, device=obs.device)[:, None], pick]
        # a pursuer already close goes straight in
        tgt = torch.where((dist < 2.5 * ctx.capture_radius)[..., None], evader, tgt)
        return steer(ctx, own, tgt)

    return act


PURSUERS: dict[str, Callable] = {
    "random": random,
    "pure-pursuit": pure_pursuit,
    "pronav": pronav,
    "voronoi": voronoi,
    "encircle": encircle,
}


def make_pursuers(
    name: str, ctx: Team, generator: torch.Generator | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """A scripted pursuer team by name, for the pursuer team's context."""
    if name not in PURSUERS:
        raise ValueError(f"unknown pursuer team {name!r}; choose one of {', '.join(PURSUERS)}")
    return PURSUERS[name](ctx, generator)
