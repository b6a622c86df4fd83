"""Observation builders (docs/environment.md), shared by training, evaluation and deployment.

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

import threading
from dataclasses import dataclass

import torch

from shoal.config import ScenarioConfig
from shoal.robot.motion import wrap_angle

SELF_DIM = 4
TARGET_DIM = 6
SLOT_DIM = 5


@dataclass(frozen=True)
class LocalLayout:
    """Where each block sits in a local observation vector."""

    n_slots: int

    @property
    def dim(self) -> int:
        """Observation length 4 + 6 + 6 K (self, target, K slots of 5 and their mask)."""
        return SELF_DIM + TARGET_DIM + self.n_slots * (SLOT_DIM + 1)

    def split(
        self, obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs [..., dim] -> (self [..., 4], target [..., 6], slots [..., K, 5], mask [..., K])."""
        s = obs[..., :SELF_DIM]
        t = obs[..., SELF_DIM : SELF_DIM + TARGET_DIM]
        k0 = SELF_DIM + TARGET_DIM
        slots = obs[..., k0 : k0 + self.n_slots * SLOT_DIM]
        slots = slots.reshape(*obs.shape[:-1], self.n_slots, SLOT_DIM)
        mask = obs[..., k0 + self.n_slots * SLOT_DIM :]
        return s, t, slots, mask


@dataclass(frozen=True)
class GlobalLayout:
    """Where each block sits in a global (P1) observation: x, y, psi, then M distances, then
    M bearings (rad) to the other robots in agent order."""

    n_others: int

    @staticmethod
    def for_dim(obs_dim: int) -> GlobalLayout:
        """The layout of a global observation of length ``obs_dim`` = 3 + 2 M."""
        if obs_dim < 3 or (obs_dim - 3) % 2:
            raise ValueError(f"a global observation has length 3 + 2 M, got {obs_dim}")
        return GlobalLayout((obs_dim - 3) // 2)

    @property
    def dim(self) -> int:
        """Observation length 3 + 2 M."""
        return 3 + 2 * self.n_others

    @property
    def angle_dim(self) -> int:
        """Length of :meth:`angle_features`: 4 + 3 M."""
        return 4 + 3 * self.n_others

    def split(
        self, obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs [..., dim] -> (xy [..., 2] m, psi [..., 1] rad, distances [..., M] m,
        bearings [..., M] rad)."""
        m = self.n_others
        return obs[..., :2], obs[..., 2:3], obs[..., 3 : 3 + m], obs[..., 3 + m :]

    def angle_features(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [..., 3 + 2M] -> [..., 4 + 3M]: psi and the bearings as (cos, sin), so that the
        features are continuous across +-pi."""
        xy, psi, dist, bearing = self.split(obs)
        return torch.cat(
            [xy, torch.cos(psi), torch.sin(psi), dist, torch.cos(bearing), torch.sin(bearing)],
            -1,
        )


# -- fast builders ----------------------------------------------------------------------------
# The builders work on "E-last" tensors [feature, agent, E] (env index innermost, contiguous),
# where torch's elementwise kernels run vectorized whatever the number of agents; the
# batch-first results come from one transposing copy at the end. Broadcasts over the tiny
# trailing dims of [E, N, N, 2] (the obvious formulation, kept in
# tests/env/test_observations.py's reference) run many times slower per element on CPU.
#
# local_observations also keeps its scratch tensors, with every view it needs, in a small
# per-thread, per-shape cache (``_LocalPlan``): a call is then ~35 kernel launches writing
# through out=, which matters at one env where each torch op costs a few microseconds. The
# returned tensors are always fresh copies, never the scratch.

_INDEX_CACHE: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
_PLANS = threading.local()  # per thread: {key: _LocalPlan}, least recently used first
_PLAN_CACHE_SIZE = 64  # one plan per batch size seen (auto-resets observe varying subsets)
_PLAN_CACHE_BYTES = 256 * 2**20  # and at most this much scratch memory per thread


def _local_pairs(n_pursuers: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(observer, observed) agent indices [M] of every pair a local observation needs.

    Order: P pursuer->evader pairs (pursuer i at i); then the teammate slots, slot-major
    (pair P + k P + i: pursuer i's k-th teammate, teammates in agent order); then the
    evader's P pairs (evader->pursuer j at P + P (P-1) + j).
    """
    key = ("local", n_pursuers, device)
    if key not in _INDEX_CACHE:
        P = n_pursuers
        src, dst = list(range(P)), [P] * P
        for k in range(P - 1):
            for i in range(P):
                src.append(i)
                dst.append(k if k < i else k + 1)
        src += [P] * P
        dst += list(range(P))
        _INDEX_CACHE[key] = (
            torch.tensor(src, dtype=torch.long, device=device),
            torch.tensor(dst, dtype=torch.long, device=device),
        )
    return _INDEX_CACHE[key]


def _global_pairs(n_agents: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(observer, observed) indices [N (N-1)]: pair i (N-1) + k is robot i's k-th other."""
    key = ("global", n_agents, device)
    if key not in _INDEX_CACHE:
        N = n_agents
        src = [i for i in range(N) for j in range(N) if j != i]
        dst = [j for i in range(N) for j in range(N) if j != i]
        _INDEX_CACHE[key] = (
            torch.tensor(src, dtype=torch.long, device=device),
            torch.tensor(dst, dtype=torch.long, device=device),
        )
    return _INDEX_CACHE[key]


def _no_grad(pose: torch.Tensor) -> None:
    if pose.requires_grad:
        raise ValueError(
            "poses that require grad: the observation builders are not differentiable; pass "
            "pose.detach()"
        )


def _distance(dx: torch.Tensor, dy: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """sqrt(dx^2 + dy^2) into ``out``, as ``norm`` of [dx, dy] (hypot is ~10x slower)."""
    torch.mul(dx, dx, out=out)
    out.addcmul_(dy, dy)
    return out.sqrt_()


class _LocalPlan:
    """Scratch tensors and views of local_observations for one (E, N, dtype, device, mask)."""

    def __init__(
        self, E: int, N: int, dtype: torch.dtype, device: torch.device, mask_evader: bool
    ) -> None:
        P, K = N - 1, N - 2
        self.src, self.dst = _local_pairs(P, device)
        M = self.src.shape[0]
        new = dict(dtype=dtype, device=device)
        # q [5, N, E]: psi, x, y, cos psi, sin psi of every robot
        q = self.q = torch.empty(5, N, E, **new)
        self.q_psi, self.q_xy, self.q_c, self.q_s, self.q3 = q[0], q[1:3], q[3], q[4], q[:3]
        # pair features [5, M, E]: robot-frame dx, dy, distance, cos/sin relative heading
        a = self.a = torch.empty(5, M, E, **new)  # observers' q
        b = self.b = torch.empty(3, M, E, **new)  # observed robots' psi, x, y
        d = self.d = torch.empty(2, M, E, **new)  # world-frame offsets
        rot = self.rot = torch.empty(2, 2, M, E, **new)  # (c dx, c dy), (s dx, s dy)
        f = self.f = torch.empty(5, M, E, **new)
        self.rel = torch.empty(M, E, **new)
        self.a_xy, self.a_cs, self.a_psi, self.b_xy, self.b_psi = (
            a[1:3],
            a[3:, None],
            a[0],
            b[1:],
            b[0],
        )
        self.d0, self.d1, self.d_b = d[0], d[1], d[None]
        self.r00, self.r01, self.r10, self.r11 = rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1]
        self.f0, self.f1, self.f2, self.f3, self.f4 = f[0], f[1], f[2], f[3], f[4]
        # pursuers [P, Dp, E]: self, evader (+ visible flag), teammate slots, slot mask
        k0 = SELF_DIM + TARGET_DIM
        po = self.po = torch.empty(P, LocalLayout(K).dim, E, **new)
        self.po_own, self.q_own_p = po[:, :SELF_DIM], q[1:, :P].transpose(0, 1)
        self.po_target, self.f_target = po[:, SELF_DIM : SELF_DIM + 5], f[:, :P].transpose(0, 1)
        self.po_vis, self.po_vis_b, self.f_target_dist = po[:, 9], po[:, 9, None], f[2, :P]
        if not mask_evader:
            self.po_vis.fill_(1.0)
        mates = f[:, P : P + K * P]
        self.po_mask = po[:, k0 + K * SLOT_DIM :]  # [P, K, E]
        self.po_mask_b = self.po_mask[:, :, None]
        self.f_mates_dist = mates[2].view(K, P, E).transpose(0, 1)
        self.f_mates = mates.view(SLOT_DIM, K, P, E).permute(2, 1, 0, 3)
        self.po_slots = po[:, k0 : k0 + K * SLOT_DIM].view(P, K, SLOT_DIM, E)
        self.po_flat = po.view(-1, E).t()
        # evader [De, E]: self, nearest pursuer (visible), every pursuer, all-ones mask
        eo = self.eo = torch.ones(LocalLayout(P).dim, E, **new)
        seen = f[:, P + K * P :]  # [5, P, E]
        self.eo_own, self.q_own_e = eo[:SELF_DIM], q[1:, P]
        self.eo_slots = eo[k0 : k0 + SLOT_DIM * P].view(P, SLOT_DIM, E)
        self.seen_t = seen.transpose(0, 1)
        self.eo_target_b = eo[SELF_DIM : SELF_DIM + 5, None]  # [5, 1, E]
        self.seen, self.seen_dist = seen, seen[2]
        self.best = torch.empty(E, **new)
        self.nearest = torch.empty(E, dtype=torch.long, device=device)
        self.nearest_b = self.nearest.view(1, 1, E).expand(SLOT_DIM, 1, E)
        self.eo_flat = eo.t()
        self.shape_p = (E, P, po.shape[1])
        self.shape_e = (E, 1, eo.shape[0])
        self.nbytes = sum(
            t.numel() * t.element_size()
            for t in (q, a, b, d, rot, f, self.rel, po, eo, self.best, self.nearest)
        )


def _local_plan(
    E: int, N: int, dtype: torch.dtype, device: torch.device, mask_evader: bool
) -> _LocalPlan:
    cache = getattr(_PLANS, "cache", None)
    if cache is None:
        cache = _PLANS.cache = {}
    key = (E, N, dtype, device, mask_evader)
    plan = cache.pop(key, None)
    if plan is None:
        plan = _LocalPlan(E, N, dtype, device, mask_evader)
        if plan.nbytes > _PLAN_CACHE_BYTES // 4:  # huge batches: launches are cheap anyway
            return plan
        total = plan.nbytes + sum(p.nbytes for p in cache.values())
        while cache and (len(cache) >= _PLAN_CACHE_SIZE or total > _PLAN_CACHE_BYTES):
            total -= cache.pop(next(iter(cache))).nbytes  # the least recently used
    cache[key] = plan
    return plan


def local_observations(
    pose: torch.Tensor, n_pursuers: int, sensing_range: float, mask_evader: bool = False
) -> dict[str, torch.Tensor]:
    """Local observations for both teams: {"pursuer": [E, P, Dp], "evader": [E, 1, De]}.

    The builder writes into cached scratch tensors, so ``pose`` must not require grad
    (ValueError: detach it first; the cache is left untouched)."""
    _no_grad(pose)
    E, N, _ = pose.shape
    if N != n_pursuers + 1:
        raise ValueError(f"poses of {N} robots for {n_pursuers} pursuers and one evader")
    pl = _local_plan(E, N, pose.dtype, pose.device, mask_evader)
    P = n_pursuers
    pt = pose.permute(2, 1, 0)  # [3, N, E] view
    pl.q_psi.copy_(pt[2])
    pl.q_xy.copy_(pt[:2])
    torch.cos(pl.q_psi, out=pl.q_c)
    torch.sin(pl.q_psi, out=pl.q_s)
    torch.index_select(pl.q, 1, pl.src, out=pl.a)
    torch.index_select(pl.q3, 1, pl.dst, out=pl.b)
    torch.sub(pl.b_xy, pl.a_xy, out=pl.d)
    torch.mul(pl.a_cs, pl.d_b, out=pl.rot)
    torch.add(pl.r00, pl.r11, out=pl.f0)  # c dx + s dy
    torch.sub(pl.r01, pl.r10, out=pl.f1)  # c dy - s dx
    _distance(pl.d0, pl.d1, out=pl.f2)
    torch.sub(pl.b_psi, pl.a_psi, out=pl.rel)
    torch.cos(pl.rel, out=pl.f3)
    torch.sin(pl.rel, out=pl.f4)
    # pursuers
    pl.po_own.copy_(pl.q_own_p)
    if mask_evader:
        torch.le(pl.f_target_dist, sensing_range, out=pl.po_vis)
        torch.mul(pl.f_target, pl.po_vis_b, out=pl.po_target)
    else:
        pl.po_target.copy_(pl.f_target)
    if P > 1:
        torch.le(pl.f_mates_dist, sensing_range, out=pl.po_mask)
        torch.mul(pl.f_mates, pl.po_mask_b, out=pl.po_slots)
    # evader; its target is the nearest pursuer (the first on ties, as argmin; min over the
    # leading dim is ~20x faster than argmin there)
    pl.eo_own.copy_(pl.q_own_e)
    pl.eo_slots.copy_(pl.seen_t)
    torch.min(pl.seen_dist, 0, out=(pl.best, pl.nearest))
    torch.gather(pl.seen, 1, pl.nearest_b, out=pl.eo_target_b)
    return {
        "pursuer": pl.po_flat.clone(memory_format=torch.contiguous_format).view(pl.shape_p),
        "evader": pl.eo_flat.clone(memory_format=torch.contiguous_format).view(pl.shape_e),
    }


def global_observations(pose: torch.Tensor, n_pursuers: int) -> dict[str, torch.Tensor]:
    """P1's global observations: {"pursuer": [E, P, 3+2M], "evader": [E, 1, 3+2M]}, M = N-1."""
    _no_grad(pose)
    E, N, _ = pose.shape
    M = N - 1
    src, dst = _global_pairs(N, pose.device)
    pt = pose.permute(2, 1, 0)  # [3, N, E]
    a = pt.index_select(1, src).view(3, N, M, E)
    d = pt[:2].index_select(1, dst).view(2, N, M, E) - a[:2]
    o = torch.empty(N, 3 + 2 * M, E, dtype=pose.dtype, device=pose.device)
    o[:, :3].copy_(pt.transpose(0, 1))
    _distance(d[0], d[1], out=o[:, 3 : 3 + M])
    bearing = o[:, 3 + M :]
    torch.atan2(d[1], d[0], out=bearing)
    bearing -= a[2]
    bearing.copy_(wrap_angle(bearing))
    obs = o.view(-1, E).t().clone(memory_format=torch.contiguous_format).view(E, N, -1)
    return {"pursuer": obs[:, :n_pursuers], "evader": obs[:, n_pursuers:]}


def observe(scenario: ScenarioConfig, pose: torch.Tensor) -> dict[str, torch.Tensor]:
    """Observations {"pursuer": [E, P, Dp], "evader": [E, 1, De]} of poses [E, N, 3] with the
    scenario's kind (``global`` or ``local``, its sensing range and evader mask): what the env
    (its task) and the deployment runtime both call."""
    if scenario.observation == "global":
        return global_observations(pose, scenario.n_pursuers)
    return local_observations(
        pose, scenario.n_pursuers, scenario.sensing_range, scenario.mask_evader
    )


def global_state(pose: torch.Tensor) -> torch.Tensor:
    """Centralized state [E, 4N] from poses [E, N, 3]."""
    E, N, _ = pose.shape
    feats = torch.empty(E, N, 4, dtype=pose.dtype, device=pose.device)
    feats[..., :3] = pose
    psi = feats[..., 2]
    torch.sin(psi, out=feats[..., 3])
    psi.cos_()
    return feats.view(E, 4 * N)


def decode_positions(
    obs: torch.Tensor, kind: str, n_slots: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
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

        def to_world(fx: torch.Tensor, fy: torch.Tensor) -> torch.Tensor:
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
    _, psi, dist, bearing = GlobalLayout.for_dim(obs.shape[-1]).split(obs)
    ang = psi + bearing
    xy = own[..., None, :2] + dist[..., None] * torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    return own, xy[..., -1, :], xy, torch.ones_like(dist)


# -- decoding on "rows" ---------------------------------------------------------------------
# The scripted policies run inside every env step. Their per-robot quantities are rows [R]
# over the R = E n robots (env-major), so every op is one contiguous vectorized kernel: the
# batch-first [E, n, ...] formulation spends most of its time on tiny trailing dims.


class Rows:
    """Decoded observations as rows over R = E n robots (world frame).

    xy [2, R] (own position), psi, c, s [R] (own heading and its cos/sin), slots [2, K, R]
    (slot positions), mask [K, R] (1 where the slot holds a robot).
    """

    __slots__ = ("E", "n", "xy", "psi", "c", "s", "slots", "mask")

    def __init__(
        self,
        E: int,
        n: int,
        xy: torch.Tensor,
        psi: torch.Tensor,
        c: torch.Tensor,
        s: torch.Tensor,
        slots: torch.Tensor,
        mask: torch.Tensor,
    ) -> None:
        self.E, self.n = E, n
        self.xy, self.psi, self.c, self.s = xy, psi, c, s
        self.slots, self.mask = slots, mask


_COLS_CACHE: dict[tuple, torch.Tensor] = {}


def _columns(kind: str, dim: int, n_slots: int, device: torch.device | str) -> torch.Tensor:
    """Observation columns decode_rows reads: local: x, y, cos, sin, the slots' dx (K), dy
    (K) and the mask (K); global: every column."""
    key = (kind, dim, n_slots, torch.device(device))
    if key not in _COLS_CACHE:
        if kind == "local":
            k0, K = SELF_DIM + TARGET_DIM, n_slots
            fx = [k0 + SLOT_DIM * k for k in range(K)]
            cols = [0, 1, 2, 3, *fx, *(c + 1 for c in fx), *range(k0 + K * SLOT_DIM, dim)]
        else:
            cols = list(range(dim))
        _COLS_CACHE[key] = torch.tensor(cols, dtype=torch.long, device=device)
    return _COLS_CACHE[key]


def decode_rows(obs: torch.Tensor, kind: str, n_slots: int) -> Rows:
    """The own pose and slots of :func:`decode_positions` for observations [E, n, D], as
    :class:`Rows` (world frame)."""
    E, n, D = obs.shape
    K = n_slots
    # the needed columns as contiguous rows [C, R]: an index_select along the transposed
    # view's first dim is ~3x faster than a transposing copy
    o = torch.index_select(obs.reshape(E * n, D).t(), 0, _columns(kind, D, K, obs.device))
    if kind == "local":
        x, y, c_obs, s_obs = o[:4]
        psi = torch.atan2(s_obs, c_obs)
        c, s = torch.cos(psi), torch.sin(psi)
        fx, fy = o[4 : 4 + K], o[4 + K : 4 + 2 * K]
        world = torch.empty(2, K, E * n, dtype=o.dtype, device=o.device)  # own + R(psi) f
        wx, wy = world
        torch.addcmul(x, c, fx, out=wx).addcmul_(s, fy, value=-1)
        torch.addcmul(y, s, fx, out=wy).addcmul_(c, fy)
        return Rows(E, n, o[0:2], psi, c, s, world, o[4 + 2 * K :])
    psi = o[2]
    m = GlobalLayout.for_dim(D).n_others
    ang = o[3 + m :] + psi  # [m, R]
    dist = o[3 : 3 + m]
    world = torch.stack([torch.cos(ang), torch.sin(ang)]).mul_(dist).add_(o[0:2, None])
    return Rows(E, n, o[0:2], psi, torch.cos(psi), torch.sin(psi), world, torch.ones_like(dist))
