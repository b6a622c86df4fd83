"""Reward presets (SPEC 2), batched: per-robot rewards [E, N] from distances and positions."""

from __future__ import annotations

import torch


def boundary_term(pos: torch.Tensor, soft: float = 1.5, hard: float = 2.0) -> torch.Tensor:
    """P2's r_sub from |p| (m), [...]: 0 below soft, 2(|p|-soft) up to hard, min(e^(2|p|-4), 10).

    The formula grows as a robot leaves the operational area, so the rewards subtract it
    (SPEC 2 takes r = r_main + r_att - r_sub).
    """
    r = pos.norm(dim=-1)
    ramp = 2.0 * (r - soft)
    outer = torch.clamp(torch.exp(2.0 * r - 2.0 * hard), max=10.0)
    return torch.where(r < soft, torch.zeros_like(r), torch.where(r < hard, ramp, outer))


def compute_rewards(
    preset: str,
    pos: torch.Tensor,
    d_pe: torch.Tensor,
    captured: torch.Tensor,
    left_pool: torch.Tensor,
    n_pursuers: int,
    capture_radius: float,
    capture_bonus: float,
    capture_bonus_shared: bool,
    alpha: float,
    beta: float,
    soft: float = 1.5,
    hard: float = 2.0,
) -> torch.Tensor:
    """Rewards [E, N] (pursuers, then the evader).

    pos [E, N, 2] m; d_pe [E, P] pursuer-evader distances (m); captured [E] bool;
    left_pool [E, N] bool, robots whose move would have left the pool (before clamping).
    p1: +capture_bonus on capture, -alpha d_ie, -beta if the move would leave the pool.
    p2: +capture_bonus if d_ie <= R_c, -alpha d_ie, -r_sub(|p_i|).
    The evader gets the inverse: -capture_bonus on capture, +alpha * (distance to the nearest
    pursuer), minus its own boundary penalty.
    """
    P = n_pursuers
    cap = captured.to(pos.dtype)[:, None]
    if preset == "p1":
        bonus = capture_bonus * cap.expand(-1, P)
        boundary = beta * left_pool.to(pos.dtype)
    else:
        close = (d_pe <= capture_radius).to(pos.dtype)
        bonus = capture_bonus * (cap.expand(-1, P) if capture_bonus_shared else close)
        boundary = boundary_term(pos, soft, hard)
    r_p = bonus - alpha * d_pe - boundary[:, :P]
    r_e = -capture_bonus * cap[:, 0] + alpha * d_pe.min(dim=1).values - boundary[:, P]
    return torch.cat([r_p, r_e[:, None]], dim=1)
