"""The fast observation builders against a plain batch-first reference (docs/environment.md)."""

import math

import pytest
import torch

from shoal.env.observations import (
    SLOT_DIM,
    LocalLayout,
    global_observations,
    global_state,
    local_observations,
)
from shoal.robot.motion import wrap_angle


def relative(pose: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """Features of ``other`` [E, A, B, 3] seen from ``pose`` [E, A, 1, 3] -> [E, A, B, 5]."""
    d = other[..., :2] - pose[..., :2]
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    fx = c * d[..., 0] + s * d[..., 1]
    fy = -s * d[..., 0] + c * d[..., 1]
    dist = d.norm(dim=-1)
    rel = other[..., 2] - pose[..., 2]
    return torch.stack([fx, fy, dist, torch.cos(rel), torch.sin(rel)], dim=-1)


def local_reference(
    pose: torch.Tensor, n_pursuers: int, sensing_range: float, mask_evader: bool = False
) -> dict[str, torch.Tensor]:
    """The plain batch-first formulation of :func:`local_observations` (equal to ~1e-6).

    Slow on CPU, but differentiable: used when ``pose`` requires grad, and as the reference
    the fast path is checked against.
    """
    E, N, _ = pose.shape
    P = n_pursuers
    own = torch.cat([pose[..., :2], torch.cos(pose[..., 2:3]), torch.sin(pose[..., 2:3])], -1)
    # All-pairs features [E, N, N, 5]: row i = robot i's view of robot j.
    rel = relative(pose[:, :, None, :], pose[:, None, :, :])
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


def global_reference(pose: torch.Tensor, n_pursuers: int):
    """The batch-first formulation of :func:`global_observations` (differentiable)."""
    E, N, _ = pose.shape
    d = pose[:, None, :, :2] - pose[:, :, None, :2]  # [E, i, j, 2]
    dist = d.norm(dim=-1)
    bearing = wrap_angle(torch.atan2(d[..., 1], d[..., 0]) - pose[:, :, None, 2])
    off = ~torch.eye(N, dtype=torch.bool, device=pose.device)
    dist = dist[:, off].reshape(E, N, N - 1)
    bearing = bearing[:, off].reshape(E, N, N - 1)
    obs = torch.cat([pose, dist, bearing], -1)
    return {"pursuer": obs[:, :n_pursuers], "evader": obs[:, n_pursuers:]}


def random_poses(E, N, seed):
    g = torch.Generator().manual_seed(seed)
    pose = torch.rand(E, N, 3, generator=g) * 2 - 1
    pose[..., 0] *= 2.5
    pose[..., 1] *= 2.0
    pose[..., 2] *= math.pi
    return pose


@pytest.mark.parametrize("P", [1, 2, 3, 5])
@pytest.mark.parametrize("mask_evader", [False, True])
def test_local_observations_match_the_reference(P, mask_evader):
    pose = random_poses(257, P + 1, seed=P)
    fast = local_observations(pose, P, 2.5, mask_evader)
    ref = local_reference(pose, P, 2.5, mask_evader)
    for team in ("pursuer", "evader"):
        torch.testing.assert_close(fast[team], ref[team], atol=1e-5, rtol=1e-5)
    assert fast["pursuer"].shape == (257, P, LocalLayout(P - 1).dim)
    # a teammate beyond the sensing range is masked and its slot zeroed
    if P > 1:
        _, _, slots, mask = LocalLayout(P - 1).split(fast["pursuer"])
        far = slots[..., 2] > 2.5
        assert torch.all(mask[far] == 0) and torch.all(slots[far] == 0)
        assert slots.shape[-1] == SLOT_DIM


@pytest.mark.parametrize("N", [2, 3, 4, 9])
def test_global_observations_and_state_match_the_reference(N):
    pose = random_poses(64, N, seed=N)
    fast = global_observations(pose, N - 1)
    ref = global_reference(pose, N - 1)
    for team in ("pursuer", "evader"):
        torch.testing.assert_close(fast[team], ref[team], atol=1e-5, rtol=1e-5)
    psi = pose[..., 2:3]
    state = torch.cat([pose[..., :2], torch.cos(psi), torch.sin(psi)], -1).flatten(1)
    torch.testing.assert_close(global_state(pose), state)
    assert torch.all(
        wrap_angle(fast["pursuer"][..., 3 + N - 1 :]) == fast["pursuer"][..., 3 + N - 1 :]
    )
