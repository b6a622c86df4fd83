"""Reward presets, batched: per-robot rewards [E, N] from distances and positions.

The presets, their constants and units: docs/environment.md, "Rewards".
"""

from __future__ import annotations

import torch

from shoal.config import RewardConfig


def _radius(pos: torch.Tensor) -> torch.Tensor:
    """|p| [...] of positions [..., 2], as ``norm(dim=-1)`` but without a reduction over the
    tiny trailing dim (slow on CPU)."""
    x, y = pos.unbind(-1)
    return torch.mul(x, x).addcmul_(y, y).sqrt_()


def boundary_term(pos: torch.Tensor, soft: float = 1.5, hard: float = 2.0) -> torch.Tensor:
    """P2's r_sub from |p| (m), [...]: 0 below soft, 2(|p|-soft) up to hard, min(e^(2|p|-4), 10).

    The formula grows as a robot leaves the operational area, so the rewards subtract it
    (r = r_main + r_att - r_sub; docs/environment.md, "Rewards").
    """
    r = _radius(pos)
    r2 = r * 2.0  # 2 (r - a) == 2 r - 2 a exactly (scaling by 2 commutes with rounding)
    outer = (r2 - 2.0 * hard).exp_().clamp_(max=10.0)
    ramp = r2.sub_(2.0 * soft)
    if soft <= hard:  # the ramp is negative exactly below soft
        return torch.where(r < hard, ramp.clamp_(min=0.0), outer)
    return torch.where(r < soft, 0.0, torch.where(r < hard, ramp, outer))


def compute_rewards(
    cfg: RewardConfig,
    capture_radius: float,
    pos: torch.Tensor,
    d_pe: torch.Tensor,
    captured: torch.Tensor,
    left_pool: torch.Tensor,
    n_pursuers: int,
) -> torch.Tensor:
    """Rewards [E, N] (pursuers, then the evader) under the terms of ``cfg`` (the scenario's
    ``reward`` record; ``capture_radius`` R_c m, the current task's).

    pos [E, N, 2] m; d_pe [E, P] pursuer-evader distances (m); captured [E] bool;
    left_pool [E, N] bool, robots whose move would have left the pool (before clamping).
    p1: +capture_bonus on capture, -alpha d_ie, -beta if the move would leave the pool.
    p2: +capture_bonus if d_ie <= R_c, -alpha d_ie, -r_sub(|p_i|).
    The evader gets the inverse: -capture_bonus on capture, +alpha * (distance to the nearest
    pursuer), minus its own boundary penalty.
    """
    capture_bonus, alpha, beta = cfg.capture_bonus, cfg.alpha, cfg.beta
    boundary_weight, time_penalty, distance_term = (
        cfg.boundary_weight,
        cfg.time_penalty,
        cfg.distance_term,
    )
    P = n_pursuers
    E, N = pos.shape[:2]
    dtype = pos.dtype
    if cfg.kind == "p1":
        bonus = (capture_bonus * captured.to(dtype))[:, None]
        boundary = left_pool.to(dtype).mul_(beta * boundary_weight)
    else:
        bonus = capture_bonus * (
            captured.to(dtype)[:, None] if cfg.capture_bonus_shared else d_pe <= capture_radius
        )
        boundary = boundary_term(pos, cfg.area_soft_radius, cfg.area_radius).mul_(boundary_weight)
    out = torch.empty(E, N, dtype=dtype, device=pos.device)
    nearest = d_pe.amin(1)  # [E]
    if distance_term == "own":
        torch.sub(bonus, torch.mul(d_pe, alpha), out=out[:, :P])
    elif distance_term == "nearest":
        torch.sub(bonus, torch.mul(nearest, alpha)[:, None], out=out[:, :P])
    else:
        raise ValueError(f"distance_term: 'own' or 'nearest', got {distance_term!r}")
    evader = torch.mul(nearest, alpha, out=out[:, P])  # -capture_bonus on capture
    evader.sub_(torch.where(captured, capture_bonus, 0.0))
    if time_penalty:
        out[:, :P] -= time_penalty
        out[:, P] += time_penalty
    return out.sub_(boundary)
