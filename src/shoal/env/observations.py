"""Observation builders (SPEC 2), shared by training, evaluation and deployment.

Both kinds are computed from poses [E, N, 3] (pursuers first, then the evader) in one batched
pass; nothing loops over envs or agents.

``local`` (P2), per agent, a flat vector of :class:`LocalLayout` blocks::

    self    [4]    x m, y m, cos psi, sin psi
    target  [6]    the target in the robot frame: dx m, dy m, distance m,
                   cos/sin of its heading relative to ours, visible flag (0/1)
    slots   [K, 5] the other robots of interest in the robot frame, same first five fields
    mask    [K]    1 where the slot holds a robot within the sensing range, else 0 (zeros)

For a pursuer the target is the evader and the K = P-1 slots are its teammates (masked beyond
R_s). For the evader the target is the nearest pursuer and the K = P slots are all pursuers
(the overhead tracker sees them all).

``global`` (P1): s_i = [x_i, y_i, psi_i, d_i1..d_iM, theta_i1..theta_iM] over the M = N-1
other robots in agent order, with d_ij the distance (m) and theta_ij the bearing of j in i's
frame (rad, wrapped to [-pi, pi)).

``state()`` for centralized critics: [E, 4N] = (x, y, cos psi, sin psi) of every robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from shoal.robot.models import wrap_angle

SELF_DIM = 4
TARGET_DIM = 6
SLOT_DIM = 5


@dataclass(frozen=True)
class LocalLayout:
    """Where each block sits in a local observation vector."""

    n_slots: int

    @property
    def dim(self) -> int:
        return SELF_DIM + TARGET_DIM + self.n_slots * (SLOT_DIM + 1)

    def split(self, obs: torch.Tensor):
        """obs [..., dim] -> (self [..., 4], target [..., 6], slots [..., K, 5], mask [..., K])."""
        s = obs[..., :SELF_DIM]
        t = obs[..., SELF_DIM : SELF_DIM + TARGET_DIM]
        k0 = SELF_DIM + TARGET_DIM
        slots = obs[..., k0 : k0 + self.n_slots * SLOT_DIM]
        slots = slots.reshape(*obs.shape[:-1], self.n_slots, SLOT_DIM)
        mask = obs[..., k0 + self.n_slots * SLOT_DIM :]
        return s, t, slots, mask


def _relative(pose: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """Features of ``other`` [E, A, B, 3] seen from ``pose`` [E, A, 1, 3] -> [E, A, B, 5]."""
    d = other[..., :2] - pose[..., :2]
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    fx = c * d[..., 0] + s * d[..., 1]
    fy = -s * d[..., 0] + c * d[..., 1]
    dist = d.norm(dim=-1)
    rel = other[..., 2] - pose[..., 2]
    return torch.stack([fx, fy, dist, torch.cos(rel), torch.sin(rel)], dim=-1)


def local_observations(
    pose: torch.Tensor, n_pursuers: int, sensing_range: float, mask_evader: bool = False
) -> dict[str, torch.Tensor]:
    """Local observations for both teams: {"pursuer": [E, P, Dp], "evader": [E, 1, De]}."""
    E, N, _ = pose.shape
    P = n_pursuers
    own = torch.cat([pose[..., :2], torch.cos(pose[..., 2:3]), torch.sin(pose[..., 2:3])], -1)
    # All-pairs features [E, N, N, 5]: row i = robot i's view of robot j.
    rel = _relative(pose[:, :, None, :], pose[:, None, :, :])
    dist = rel[..., 2]
    # pursuers: target = evader
    p_rel_e = rel[:, :P, P]  # [E, P, 5]
    vis = torch.ones(E, P, 1, dtype=pose.dtype, device=pose.device)
    if mask_evader:
        vis = (p_rel_e[..., 2:3] <= sensing_range).to(pose.dtype)
    p_target = torch.cat([p_rel_e * vis, vis], -1)
    # teammates: drop the diagonal of the [P, P] block
    if P > 1:
        off = ~torch.eye(P, dtype=torch.bool, device=pose.device)
        mates = rel[:, :P, :P][:, off].reshape(E, P, P - 1, SLOT_DIM)
        mdist = dist[:, :P, :P][:, off].reshape(E, P, P - 1)
        mmask = (mdist <= sensing_range).to(pose.dtype)
        mates = mates * mmask[..., None]
        p_obs = torch.cat([own[:, :P], p_target, mates.flatten(2), mmask], -1)
    else:
        p_obs = torch.cat([own[:, :P], p_target], -1)
    # evader: target = nearest pursuer; slots = every pursuer
    e_rel = rel[:, P, :P]  # [E, P, 5]
    nearest = e_rel[..., 2].argmin(-1)
    e_target = e_rel[torch.arange(E, device=pose.device), nearest]  # [E, 5]
    ones = torch.ones(E, 1, dtype=pose.dtype, device=pose.device)
    e_obs = torch.cat([own[:, P], e_target, ones, e_rel.flatten(1), ones.expand(E, P)], -1)
    return {"pursuer": p_obs, "evader": e_obs[:, None]}


def global_observations(pose: torch.Tensor, n_pursuers: int) -> dict[str, torch.Tensor]:
    """P1's global observations: {"pursuer": [E, P, 3+2M], "evader": [E, 1, 3+2M]}, M = N-1."""
    E, N, _ = pose.shape
    d = pose[:, None, :, :2] - pose[:, :, None, :2]  # [E, i, j, 2]
    dist = d.norm(dim=-1)
    bearing = wrap_angle(torch.atan2(d[..., 1], d[..., 0]) - pose[:, :, None, 2])
    off = ~torch.eye(N, dtype=torch.bool, device=pose.device)
    dist = dist[:, off].reshape(E, N, N - 1)
    bearing = bearing[:, off].reshape(E, N, N - 1)
    obs = torch.cat([pose, dist, bearing], -1)
    return {"pursuer": obs[:, :n_pursuers], "evader": obs[:, n_pursuers:]}


def global_state(pose: torch.Tensor) -> torch.Tensor:
    """Centralized state [E, 4N] from poses [E, N, 3]."""
    feats = torch.cat([pose[..., :2], torch.cos(pose[..., 2:3]), torch.sin(pose[..., 2:3])], -1)
    return feats.flatten(1)


def decode_positions(obs: torch.Tensor, kind: str, n_slots: int):
    """World-frame positions from observations, for scripted policies.

    Returns (own pose [..., 3], target xy [..., 2], slot xy [..., K, 2], slot mask [..., K]).
    For ``global`` observations the target is the last other robot (the evader for a
    pursuer) and the slots are all other robots.
    """
    if kind == "local":
        layout = LocalLayout(n_slots)
        s, t, slots, mask = layout.split(obs)
        psi = torch.atan2(s[..., 3], s[..., 2])
        c, sn = torch.cos(psi), torch.sin(psi)

        def to_world(fx, fy):
            return torch.stack([s[..., 0] + c * fx - sn * fy, s[..., 1] + sn * fx + c * fy], -1)

        own = torch.stack([s[..., 0], s[..., 1], psi], -1)
        target = to_world(t[..., 0], t[..., 1])
        sw = torch.stack(
            [
                s[..., 0:1] + c[..., None] * slots[..., 0] - sn[..., None] * slots[..., 1],
                s[..., 1:2] + sn[..., None] * slots[..., 0] + c[..., None] * slots[..., 1],
            ],
            -1,
        )
        return own, target, sw, mask
    own = obs[..., :3]
    m = (obs.shape[-1] - 3) // 2
    dist, bearing = obs[..., 3 : 3 + m], obs[..., 3 + m :]
    ang = own[..., 2:3] + bearing
    xy = own[..., None, :2] + dist[..., None] * torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    return own, xy[..., -1, :], xy, torch.ones_like(dist)
