"""Scripted evaders (SPEC 3): stationary, random, flee, sampling.

Each factory returns a callable: evader observations [E, 1, D] -> actions ([E, 1, 2] or [E, 1]).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from shoal.policies.common import decode, random_actions, steer, wall_distances


def stationary(ctx, generator=None):
    """Holds its place. The fish cannot stop swimming (the slowest command still moves), so it
    circles on the slowest, tightest command: f = 0.5 Hz, b = +30 deg (a ~7 cm circle) for the
    data-driven model; the tightest turn at dd_min for the tail-beat model."""
    index = 6 if ctx.model.name == "datadriven" else 12  # grid (f=0.5, b=+30) / (+dpsi, dd_min)

    def act(obs: torch.Tensor) -> torch.Tensor:
        idx = torch.full(obs.shape[:2], index, dtype=torch.long, device=obs.device)
        return ctx.model.grid_action(idx, ctx.discrete)

    return act


def random(ctx, generator=None):
    """Uniformly random valid actions."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        return random_actions(ctx, obs.shape[0], generator, obs.device)

    return act


def flee_direction(ctx, own_xy, pursuers_xy, mask, wall_gain: float = 0.5):
    """Unit escape direction [E, n, 2]: inverse-square repulsion from pursuers and walls."""
    d = own_xy[..., None, :] - pursuers_xy  # [E, n, K, 2]
    r = d.norm(dim=-1, keepdim=True).clamp(min=1e-3)
    push = (mask[..., None] * d / r**3).sum(-2)
    walls = wall_distances(own_xy, ctx.pool).clamp(min=0.05)  # [E, n, 4]
    wx = wall_gain * (1 / walls[..., 1] ** 2 - 1 / walls[..., 0] ** 2)
    wy = wall_gain * (1 / walls[..., 3] ** 2 - 1 / walls[..., 2] ** 2)
    total = push + torch.stack([wx, wy], -1)
    return total / total.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def flee(ctx, generator=None):
    """Repulsion from every pursuer (inverse-square) plus wall repulsion, at full speed."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        own, _, slots, mask = decode(ctx, obs)
        direction = flee_direction(ctx, own[..., :2], slots, mask)
        return steer(ctx, own, own[..., :2] + direction, cruise=0.5)

    return act


def sampling(ctx, generator=None, horizon: int = 3, wall_margin: float = 0.35):
    """Pick the grid command that maximises the minimum predicted distance to the pursuers.

    Each of the model's grid commands is held for ``horizon`` steps (noise-free); pursuers are
    predicted to close in straight at their top speed. Candidates that come within
    ``wall_margin`` of a wall are penalised, so the evader does not corner itself.
    """
    model = ctx.model
    C = model.n_discrete
    cand = torch.arange(C)
    pursuer_speed = float(ctx.limits.speed_factor[0]) * 0.33  # top F_s speed ~0.336 m/s

    def act(obs: torch.Tensor) -> torch.Tensor:
        E = obs.shape[0]
        own, _, slots, mask = decode(ctx, obs)  # own [E,1,3], slots [E,1,K,2]
        pose = own[:, 0, None, :].expand(E, C, 3)
        idx = cand.to(obs.device)[None].expand(E, C)
        lim = ctx.limits
        wall_pen = torch.zeros(E, C, device=obs.device)
        score = torch.full((E, C), float("inf"), device=obs.device)
        p = slots[:, 0]  # [E, K, 2]
        for h in range(1, horizon + 1):
            pose = model.step(pose, idx, lim, noise=False)
            step_len = pursuer_speed * ctx.dt * h
            to_e = pose[:, :, None, :2] - p[:, None]  # [E, C, K, 2]
            dist = to_e.norm(dim=-1)
            closed = (dist - step_len).clamp(min=0.0)
            closed = torch.where(mask[:, 0, None, :] > 0, closed, torch.full_like(closed, 1e3))
            score = torch.minimum(score, closed.min(-1).values)
            wd = wall_distances(pose[..., :2], ctx.pool).min(-1).values
            wall_pen = wall_pen + (wall_margin - wd).clamp(min=0.0) * 4.0
        # tie-break toward open water (the pool centre) to avoid corners
        centre = pose[..., :2].norm(dim=-1) * 0.02
        best = (score - wall_pen - centre).argmax(-1)  # [E]
        return model.grid_action(best[:, None], ctx.discrete)

    return act


EVADERS: dict[str, Callable] = {
    "stationary": stationary,
    "random": random,
    "flee": flee,
    "sampling": sampling,
}


def make_evader(name: str, ctx, generator: torch.Generator | None = None):
    """A scripted (or shipped learned) evader by name, for the evader team's context."""
    if name in EVADERS:
        return EVADERS[name](ctx, generator)
    if name == "adversarial":
        from shoal.policies.learned import load_adversarial

        return load_adversarial(ctx)
    allowed = [*EVADERS, "adversarial"]
    raise ValueError(f"unknown evader {name!r}; choose one of {', '.join(allowed)}")
