"""Reward presets, batched: per-robot rewards [E, N] from distances and positions.

The presets, their constants and units: docs/environment.md, "Rewards".
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from shoal.config import ScenarioConfig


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


# RewardConfig fields whose scenario (YAML) key has another name
SCENARIO_NAMES = {
    "preset": "reward",
    "distance_weight": "alpha",
    "leave_penalty": "beta",
    "soft_radius": "area_soft_radius",
    "hard_radius": "area_radius",
}


_P2 = ScenarioConfig()  # the default scenario: the one source of the default reward figures


def _default(name: str) -> object:
    return getattr(_P2, SCENARIO_NAMES.get(name, name))


@dataclass(frozen=True)
class RewardConfig:
    """The reward's terms and weights, one record (the scenario's YAML keys in brackets).

    ``preset`` "p1" or "p2" [reward]; ``capture_radius`` R_c (m); ``capture_bonus`` paid on
    capture (p2: to each pursuer within R_c, or to all with ``capture_bonus_shared``);
    ``distance_weight`` the weight of the d_ie distance term [alpha]; ``leave_penalty`` p1's
    penalty for a move that would leave the pool [beta]; ``soft_radius`` / ``hard_radius`` p2's
    boundary term's ramp and wall (m) [area_soft_radius, area_radius]; ``boundary_weight``
    scales the boundary term (p2's r_sub, p1's beta), 1.0 the paper's; ``time_penalty`` taken
    from every pursuer and given to the evader every step; ``distance_term`` whose distance a
    pursuer's term uses: ``own`` (the papers') or ``nearest`` (the team's nearest pursuer's,
    as MPE's simple_tag shapes its adversaries). A new term is a scenario field of the same
    name (config.py, with its range), one field here and its line in :func:`compute_rewards`.
    """

    # defaults: the default scenario's (p2) values, read from ScenarioConfig, not repeated here
    preset: str = _default("preset")
    capture_radius: float = _default("capture_radius")
    capture_bonus: float = _default("capture_bonus")
    capture_bonus_shared: bool = _default("capture_bonus_shared")
    distance_weight: float = _default("distance_weight")
    leave_penalty: float = _default("leave_penalty")
    soft_radius: float = _default("soft_radius")
    hard_radius: float = _default("hard_radius")
    boundary_weight: float = _default("boundary_weight")
    time_penalty: float = _default("time_penalty")
    distance_term: str = _default("distance_term")

    @classmethod
    def of(cls, scenario: ScenarioConfig) -> RewardConfig:
        """The reward of a scenario (its current task: the curriculum changes R_c): each
        field read from the scenario field of the same name, or of its YAML name in
        :data:`SCENARIO_NAMES`."""
        return cls(
            **{f.name: getattr(scenario, SCENARIO_NAMES.get(f.name, f.name)) for f in fields(cls)}
        )


def compute_rewards(
    cfg: RewardConfig,
    pos: torch.Tensor,
    d_pe: torch.Tensor,
    captured: torch.Tensor,
    left_pool: torch.Tensor,
    n_pursuers: int,
) -> torch.Tensor:
    """Rewards [E, N] (pursuers, then the evader) under the terms of ``cfg``.

    pos [E, N, 2] m; d_pe [E, P] pursuer-evader distances (m); captured [E] bool;
    left_pool [E, N] bool, robots whose move would have left the pool (before clamping).
    p1: +capture_bonus on capture, -alpha d_ie, -beta if the move would leave the pool.
    p2: +capture_bonus if d_ie <= R_c, -alpha d_ie, -r_sub(|p_i|).
    The evader gets the inverse: -capture_bonus on capture, +alpha * (distance to the nearest
    pursuer), minus its own boundary penalty (alpha = ``distance_weight``, beta =
    ``leave_penalty``).
    """
    capture_bonus, alpha, beta = cfg.capture_bonus, cfg.distance_weight, cfg.leave_penalty
    boundary_weight, time_penalty, distance_term = (
        cfg.boundary_weight,
        cfg.time_penalty,
        cfg.distance_term,
    )
    P = n_pursuers
    E, N = pos.shape[:2]
    dtype = pos.dtype
    if cfg.preset == "p1":
        bonus = (capture_bonus * captured.to(dtype))[:, None]
        boundary = left_pool.to(dtype).mul_(beta * boundary_weight)
    else:
        bonus = capture_bonus * (
            captured.to(dtype)[:, None] if cfg.capture_bonus_shared else d_pe <= cfg.capture_radius
        )
        boundary = boundary_term(pos, cfg.soft_radius, cfg.hard_radius).mul_(boundary_weight)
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
