"""Scripted evaders (docs/environment.md): stationary, random, flee, sampling.

Each factory returns a callable: evader observations [E, 1, D] -> actions ([E, 1, 2] or [E, 1]).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from shoal.env.core import Team
from shoal.env.observations import decode_rows
from shoal.policies.common import (
    _half_pool,
    decode,
    random,
    steer_rows,
    wall_distances,
)


def stationary(
    ctx: Team, generator: torch.Generator | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Holds its place: declared in :data:`HOLDS_POSITION`, so the env keeps its pose.

    Its actions (``model.hold_index()``, the slowest, tightest command: f = 0.5 Hz, b = +30 deg
    for the data-driven model, the tightest turn at dd_min for the tail-beat model) are what a
    real fish that cannot stop swimming would play; the env does not move it, so "stationary"
    means stationary for every motion model."""
    index = ctx.model.hold_index()

    def act(obs: torch.Tensor) -> torch.Tensor:
        idx = torch.full(obs.shape[:2], index, dtype=torch.long, device=obs.device)
        return ctx.model.grid_action(idx, ctx.discrete)

    return act


def _flee_rows(
    ctx: Team,
    xy: torch.Tensor,
    slots: torch.Tensor,
    mask: torch.Tensor,
    wall_gain: float = 0.5,
) -> torch.Tensor:
    """Unit escape direction [2, R] on rows (inverse-square repulsion from the pursuers and
    the walls): xy [2, R], slots [2, K, R], mask [K, R]."""
    d = xy[:, None] - slots  # away from each pursuer
    dx, dy = d.unbind(0)
    r = torch.mul(dx, dx).addcmul_(dy, dy).sqrt_().clamp_(min=1e-3)
    push = d.mul_(mask).div_(r.pow_(3)).sum(1)  # sum of mask d / r^3
    # walls (+x, +y) at half - xy, (-x, -y) at xy + half, each clamped to 0.05 m
    half = _half_pool(ctx.pool, xy.device, (2, 1))
    near = torch.add(xy, half).clamp_(min=0.05).square_().reciprocal_()
    far = torch.sub(half, xy).clamp_(min=0.05).square_().reciprocal_()
    total = push.add_(near.sub_(far).mul_(wall_gain))
    tx, ty = total.unbind(0)
    return total.div_(torch.mul(tx, tx).addcmul_(ty, ty).sqrt_().clamp_(min=1e-6))


def flee(
    ctx: Team, generator: torch.Generator | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Repulsion from every pursuer (inverse-square) plus wall repulsion, at full speed."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        rows = decode_rows(obs, ctx.obs_kind, ctx.n_slots)  # decode, flee and steer on rows
        direction = _flee_rows(ctx, rows.xy, rows.slots, rows.mask)
        return steer_rows(ctx, rows, direction.add_(rows.xy), cruise=0.5)

    return act


def sampling(
    ctx: Team,
    generator: torch.Generator | None = None,
    first_steps: int = 1,
    later_steps: int = 5,
    wall_margin: float = 0.4,
    wall_weight: float = 2.0,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Pick the command that maximises the minimum predicted distance to the pursuers.

    Candidates are two-part plans: any grid command for ``first_steps`` steps, then one of the
    model's fastest commands (one per steering setting) for ``later_steps`` steps, rolled out
    noise-free. Pursuers are predicted to chase the evader's predicted position straight at
    the model's top speed. Each step within ``wall_margin`` of a wall costs
    ``wall_weight`` per metre of intrusion, so the evader does not corner itself. The first
    command of the best plan is played (receding horizon).
    """
    model = ctx.model
    C = model.n_discrete
    fast = torch.tensor(model.fast_indices)
    first = torch.arange(C).repeat_interleave(len(fast))
    later = fast.repeat(C)
    S = first.shape[0]
    top_speed = float(model.max_step_length_nominal() / ctx.dt)

    def act(obs: torch.Tensor) -> torch.Tensor:
        E = obs.shape[0]
        own, _, slots, mask = decode(ctx, obs)  # own [E, 1, 3], slots [E, 1, K, 2]
        pose = own[:, 0, None, :].expand(E, S, 3)
        chasers = slots[:, 0][:, None].expand(E, S, -1, 2)  # [E, S, K, 2]
        visible = mask[:, 0, None, :] > 0
        score = torch.full((E, S), float("inf"), device=obs.device)
        penalty = torch.zeros(E, S, device=obs.device)
        a1, a2 = first.to(obs.device)[None].expand(E, S), later.to(obs.device)[None].expand(E, S)
        for h in range(first_steps + later_steps):
            pose = model.step(pose, a1 if h < first_steps else a2, ctx.limits, noise=False)
            gap = pose[:, :, None, :2] - chasers
            dist = gap.norm(dim=-1).clamp(min=1e-6)
            move = torch.clamp(dist, max=top_speed * ctx.dt)
            chasers = chasers + gap / dist[..., None] * move[..., None]
            dist = (pose[:, :, None, :2] - chasers).norm(dim=-1)
            dist = torch.where(visible, dist, torch.full_like(dist, 1e3))
            score = torch.minimum(score, dist.min(-1).values)
            wall = wall_distances(pose[..., :2], ctx.pool).min(-1).values
            penalty = penalty + (wall_margin - wall).clamp(min=0.0) * wall_weight
        best = (score - penalty).argmax(-1)  # [E]
        return model.grid_action(first.to(obs.device)[best][:, None], ctx.discrete)

    return act


EVADERS: dict[str, Callable] = {
    "stationary": stationary,
    "random": random,
    "flee": flee,
    "sampling": sampling,
}


# Evaders whose robots the env keeps in place whatever they play (a declared property,
# passed to ``PursuitEnv.set_policy(..., holds_position=True)`` by ``shoal.make``).
HOLDS_POSITION = frozenset({"stationary"})


def make_evader(
    name: str, ctx: Team, generator: torch.Generator | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """A scripted evader by name, for the evader team ``ctx`` (a :class:`Team`)."""
    if name not in EVADERS:
        raise ValueError(f"unknown evader {name!r}; choose one of {', '.join(EVADERS)}")
    return EVADERS[name](ctx, generator)
