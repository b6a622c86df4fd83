"""The batched pursuit environment (SPEC 2): one core, batch-first tensors [envs, agents, ...].

PursuitEnv
==========

A team of P robotic-shark pursuers tries to bring one of them within the capture radius of a
more agile evader in a walled 5 m x 4 m pool centred at the origin. All E environments step
together as torch tensors; a single environment is a batch of one. Agents are ordered
pursuers first (indices 0..P-1), then the evader (index P).

Action space (per robot, each team the same)
--------------------------------------------
| encoding   | shape           | meaning                                                    |
|------------|-----------------|------------------------------------------------------------|
| continuous | [E, P, 2] float | [-1, 1]^2, mapped linearly onto the model's command box;    |
|            |                 | out-of-range values are clamped                             |
| discrete   | [E, P] long     | index into the model's grid (28 for datadriven: k = 7i + j  |
|            |                 | over f x b; 15 for tailbeat: k = 3i + j over dpsi x dd)     |

``datadriven`` (P2): a = (f, b) with f in [0.5, 1.2] Hz, b in [-30, 30] deg;
``tailbeat`` (P1): a = (dpsi, dd) with |dpsi| <= min(pi/4, omega_max dt), dd in [dd_min, v_max dt].

Observation space
-----------------
``step`` and ``reset`` return a dict {"pursuer": [E, P, Dp], "evader": [E, 1, De]} built by
:mod:`shoal.env.observations` (the same code the deployment runtime uses):

| kind   | per-agent vector                                                          | Dp (P=3) |
|--------|---------------------------------------------------------------------------|----------|
| local  | self (x, y, cos psi, sin psi) + evader in robot frame (dx, dy, d, cos,    | 22       |
|        | sin, visible) + P-1 teammate slots (dx, dy, d, cos, sin) + slot mask      |          |
| global | x, y, psi, distances and bearings to the N-1 other robots                 | 9        |

``state()`` -> [E, 4N] (x, y, cos psi, sin psi of every robot) for centralized critics.

Rewards [E, N] (SPEC 2)
-----------------------
* ``p1``: +100 to every pursuer on capture, -0.1 d_ie, -10 if the move would leave the pool.
* ``p2``: +10 if d_ie <= R_c, -0.15 d_ie, minus the boundary term r_sub(|p_i|) (0 below
  1.5 m, 2(|p|-1.5) to 2 m, min(e^(2|p|-4), 10) beyond; subtracted, see SPEC 2).
* evader: the inverse (capture penalty, distance bonus to the nearest pursuer, its boundary).

Episode end
-----------
* terminated: some pursuer is within R_c of the evader (capture).
* truncated: ``max_steps`` decisions without capture.
Finished envs, and only those, reset automatically inside ``step``; their last observation
and state are in ``info["final_observation"]`` / ``info["final_state"]``.

Arguments
---------
``make_env(scenario="p2", num_envs=1, device="cpu", evader="flee", **overrides)``: scenario is
a name in configs/ (``p1``, ``p2``), a YAML path or a :class:`ScenarioConfig`; overrides are
scenario fields (unknown keys fail, naming the allowed ones). ``evader`` is a scripted evader's
name, a callable from evader observations [E, 1, De] to actions, or ``"agent"`` (the caller
passes the evader's actions: ``step({"pursuer": a_p, "evader": a_e})``).

Version history
---------------
* v1: first release (p1, p2; calibrated defaults in docs/calibration.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from shoal.config import ScenarioConfig, load_scenario
from shoal.env.observations import (
    SELF_DIM,
    LocalLayout,
    global_observations,
    global_state,
    local_observations,
)
from shoal.env.rewards import compute_rewards
from shoal.robot.models import DataDrivenModel, ForwardModel, TailBeatModel
from shoal.robot.spec import Agility, Limits

Policy = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class TeamContext:
    """What a policy of one team needs to turn observations into that model's actions."""

    team: str  # "pursuer" or "evader"
    n_agents: int
    n_pursuers: int
    obs_kind: str  # "local" or "global"
    obs_dim: int
    n_slots: int  # local observations: number of slots
    model: TailBeatModel | DataDrivenModel
    limits: Limits  # [n_agents]
    discrete: bool
    pool: tuple[float, float]
    dt: float
    capture_radius: float

    @property
    def action_shape(self) -> tuple[int, ...]:
        return () if self.discrete else (self.model.action_dim,)

    @property
    def n_actions(self) -> int:
        """Discrete: grid size; continuous: action dimension."""
        return self.model.n_discrete if self.discrete else self.model.action_dim


def build_model(cfg: ScenarioConfig) -> TailBeatModel | DataDrivenModel:
    """The scenario's motion model."""
    if cfg.model == "tailbeat":
        return TailBeatModel(dt=cfg.dt)
    fwd = ForwardModel.load(cfg.dynamics_weights) if cfg.dynamics_weights else None
    return DataDrivenModel(dt=cfg.dt, sigma_v=cfg.sigma_v, sigma_omega=cfg.sigma_omega, forward=fwd)


class PursuitEnv:
    """Batched pursuit environment; see the module docstring for the full card."""

    metadata = {"name": "shoal_pursuit_v1", "version": 1}

    def __init__(
        self,
        cfg: ScenarioConfig,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        evader: str | Policy | None = "flee",
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.base_cfg = cfg
        self.cfg = cfg
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.n_pursuers = cfg.n_pursuers
        self.n_agents = cfg.n_pursuers + 1
        self.model = build_model(cfg)
        self.discrete = cfg.actions == "discrete"
        self.half = torch.tensor(cfg.pool, device=self.device) / 2
        self.stage = -1
        self.gen = torch.Generator(device=self.device)
        self.sample_gen = torch.Generator(device=self.device)
        self._seed_all(0)
        self._set_limits()
        self.pose = torch.zeros(num_envs, self.n_agents, 3, device=self.device)
        self.steps = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._obs: dict[str, torch.Tensor] | None = None
        self.evader_name = (
            evader if isinstance(evader, str) else getattr(evader, "__name__", "custom")
        )
        self._evader_spec = evader
        self.evader_policy: Policy | None = None
        self._make_evader_policy()

    # -- configuration --------------------------------------------------------------------

    def _seed_all(self, seed: int) -> None:
        ss = np.random.SeedSequence(seed)
        a, b, c = (
            int(s.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for s in ss.spawn(3)
        )
        self.gen.manual_seed(a)
        self.sample_gen.manual_seed(b)
        self.policy_seed = c

    def _set_limits(self) -> None:
        c = self.cfg
        pursuer = Agility(
            c.pursuer_omega_max,
            c.pursuer_dd_min,
            c.pursuer_turn_radius,
            c.pursuer_speed_factor,
            c.pursuer_yaw_factor,
        )
        evader = Agility(
            c.evader_omega_max,
            c.evader_dd_min,
            c.evader_turn_radius,
            c.evader_speed_factor,
            c.evader_yaw_factor,
        )
        self.limits = Limits.from_agilities([pursuer] * self.n_pursuers + [evader], self.device)

    def _make_evader_policy(self) -> None:
        spec = self._evader_spec
        if spec is None or spec == "agent":
            self.evader_policy = None
        elif callable(spec):
            self.evader_policy = spec
        else:
            from shoal.policies import make_evader

            g = torch.Generator(device=self.device).manual_seed(self.policy_seed)
            self.evader_policy = make_evader(spec, self.context("evader"), generator=g)

    def set_task(self, **changes: Any) -> None:
        """Change task parameters of the running env (used by the curriculum)."""
        self.cfg = self.cfg.replace(**changes)
        self._set_limits()

    def context(self, team: str) -> TeamContext:
        """The :class:`TeamContext` of ``team`` ("pursuer" or "evader")."""
        if team not in ("pursuer", "evader"):
            raise ValueError(f"team must be 'pursuer' or 'evader', got {team!r}")
        P = self.n_pursuers
        n = P if team == "pursuer" else 1
        sl = slice(0, P) if team == "pursuer" else slice(P, P + 1)
        lim = Limits(
            *(
                t[sl]
                for t in (
                    self.limits.omega_max,
                    self.limits.dd_min,
                    self.limits.speed_factor,
                    self.limits.yaw_factor,
                )
            )
        )
        n_slots = (
            (P - 1 if team == "pursuer" else P)
            if self.cfg.observation == "local"
            else (self.n_agents - 1)
        )
        return TeamContext(
            team,
            n,
            P,
            self.cfg.observation,
            self.obs_dim(team),
            n_slots,
            self.model,
            lim,
            self.discrete,
            tuple(self.cfg.pool),
            self.cfg.dt,
            self.cfg.capture_radius,
        )

    def obs_dim(self, team: str) -> int:
        """Length of one agent's observation vector for ``team``."""
        P = self.n_pursuers
        if self.cfg.observation == "global":
            return 3 + 2 * (self.n_agents - 1)
        return LocalLayout(P - 1 if team == "pursuer" else P).dim

    @property
    def state_dim(self) -> int:
        return 4 * self.n_agents

    @property
    def controls_evader(self) -> bool:
        """True when the caller supplies the evader's actions (evader="agent")."""
        return self.evader_policy is None

    # -- core API ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> tuple[dict[str, torch.Tensor], dict]:
        """Reset every env. Returns (observations, info)."""
        if seed is not None:
            self._seed_all(seed)
            self._make_evader_policy()
        all_envs = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self._reset_envs(all_envs)
        self._obs = self._observe()
        return self._obs, {"pose": self.pose.clone()}

    def _spawn(self, n: int) -> torch.Tensor:
        """Spawn poses [n, N, 3]: inside the pool away from walls, evader far from pursuers."""
        c = self.cfg
        P = self.n_pursuers
        g = self.gen
        span = self.half - c.spawn_wall_margin
        scale = torch.cat([span, span.new_full((1,), torch.pi)])  # x, y, psi
        pose = torch.rand(n, self.n_agents, 3, generator=g, device=self.device)
        pose.mul_(2).sub_(1).mul_(scale)
        # evader: 32 candidates, keep the first far enough from every pursuer (masking the
        # good ones with +inf makes argmax pick the first of them). Envs with no good
        # candidate redraw their whole configuration, so the separation rule always holds
        # where it can be met (16 rounds; then the farthest candidate is kept).
        k = 32
        cand = torch.rand(n, k, 2, generator=g, device=self.device).mul_(2).sub_(1).mul_(span)
        for _ in range(16):
            dist = torch.cdist(cand, pose[:, :P, :2], compute_mode="donot_use_mm_for_euclid_dist")
            dmin = dist.amin(-1)  # [n, k]
            bad = ~(dmin >= c.spawn_min_separation).any(1)
            nb = int(bad.sum())
            if nb == 0:
                break
            redraw = torch.rand(nb, self.n_agents, 3, generator=g, device=self.device)
            pose[bad] = redraw.mul_(2).sub_(1).mul_(scale)
            again = torch.rand(nb, k, 2, generator=g, device=self.device)
            cand[bad] = again.mul_(2).sub_(1).mul_(span)
        first = dmin.masked_fill_(dmin >= c.spawn_min_separation, float("inf")).argmax(1)
        pose[:, P, :2] = cand[torch.arange(n, device=self.device), first]
        return pose

    def _reset_envs(self, mask: torch.Tensor) -> None:
        idx = mask.nonzero().view(-1)
        n = idx.shape[0]
        if n == 0:
            return
        self.pose.index_copy_(0, idx, self._spawn(n))
        self.steps.masked_fill_(mask, 0)

    def _observe(self, pose: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        pose = self.pose if pose is None else pose
        if self.cfg.observation == "global":
            return global_observations(pose, self.n_pursuers)
        return local_observations(
            pose, self.n_pursuers, self.cfg.sensing_range, self.cfg.mask_evader
        )

    def observations(self) -> dict[str, torch.Tensor]:
        """Current observations {"pursuer": [E, P, Dp], "evader": [E, 1, De]}."""
        if self._obs is None:
            raise RuntimeError("call reset() before observations()")
        return self._obs

    def state(self) -> torch.Tensor:
        """Global state [E, 4N] for centralized critics."""
        return global_state(self.pose)

    def _split_actions(self, actions) -> torch.Tensor:
        P = self.n_pursuers
        if isinstance(actions, dict):
            a_p = torch.as_tensor(actions["pursuer"], device=self.device)
            a_e = actions.get("evader")
        else:
            a = torch.as_tensor(actions, device=self.device)
            if a.shape[1] == self.n_agents and not self.controls_evader:
                raise ValueError("this env plays a scripted evader: pass pursuers' actions only")
            a_p, a_e = (a[:, :P], a[:, P:]) if a.shape[1] == self.n_agents else (a, None)
        if a_e is None:
            if self.controls_evader:
                raise ValueError('evader="agent": pass {"pursuer": ..., "evader": ...} actions')
            a_e = self.evader_policy(self._obs["evader"])
        a_e = torch.as_tensor(a_e, device=self.device)
        want = (self.num_envs, P) + (() if self.discrete else (self.model.action_dim,))
        if tuple(a_p.shape) != want:
            raise ValueError(f"pursuer actions: expected shape {want}, got {tuple(a_p.shape)}")
        if self.discrete:
            a_p, a_e = a_p.long(), a_e.long()
        else:
            a_p, a_e = a_p.float(), a_e.float()
        return torch.cat([a_p, a_e.reshape(self.num_envs, 1, *a_p.shape[2:])], dim=1)

    def step(self, actions):
        """Advance every env one decision step (dt seconds).

        actions: pursuers' actions [E, P, 2] (continuous) / [E, P] (discrete), or a dict
        {"pursuer": ..., "evader": ...} when evader="agent".
        Returns (observations dict, rewards [E, N], terminated [E], truncated [E], info).
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        act = self._split_actions(actions)
        new = self.model.step(self.pose, act, self.limits, self.gen)  # a fresh tensor
        if getattr(self.evader_policy, "holds_position", False):  # the stationary evader
            new[:, self.n_pursuers :] = self.pose[:, self.n_pursuers :]
        xy = new[..., :2]
        x, y = new[..., 0], new[..., 1]
        hx, hy = self.half.tolist()  # per coordinate: broadcasts over the trailing 2 are slow
        left = torch.gt(x.abs(), hx).logical_or_(y.abs() > hy)  # [E, N]
        x.clamp_(-hx, hx)
        y.clamp_(-hy, hy)
        self.pose = new
        P = self.n_pursuers
        c = self.cfg
        obs = self._observe()
        if c.observation == "local" and not c.mask_evader:
            d_pe = obs["pursuer"][..., SELF_DIM + 2]  # [E, P]: the evader's distance field
        else:
            dx = new[:, :P, 0] - new[:, P:, 0]
            dy = new[:, :P, 1] - new[:, P:, 1]
            d_pe = torch.mul(dx, dx).addcmul_(dy, dy).sqrt_()
        captured = (d_pe <= c.capture_radius).any(1)
        rewards = compute_rewards(
            c.reward,
            xy,
            d_pe,
            captured,
            left,
            P,
            c.capture_radius,
            c.capture_bonus,
            c.capture_bonus_shared,
            c.alpha,
            c.beta,
            c.area_soft_radius,
            c.area_radius,
            c.boundary_weight,
        )
        self.steps += 1
        terminated = captured
        done = captured | (self.steps >= c.max_steps)
        truncated = done ^ captured  # max_steps reached without capture
        info: dict[str, Any] = {
            "captured": captured,
            "steps": self.steps.clone(),
            "pose": new.clone(),
            "left_pool": left,
            "actions": act,
        }
        idx = done.nonzero().view(-1)  # finished envs: reset them (as _reset_envs(done))
        n = idx.shape[0]
        if n:
            info["final_state"] = self.state()
            spawn = self._spawn(n)
            self.steps.masked_fill_(done, 0)
            fresh = self._observe(spawn)  # only the envs that reset
            if n == self.num_envs:
                self.pose.copy_(spawn)
                info["final_observation"] = obs
                obs = fresh
            else:
                self.pose.index_copy_(0, idx, spawn)
                info["final_observation"] = {k: v.clone() for k, v in obs.items()}
                for k in obs:
                    obs[k].index_copy_(0, idx, fresh[k])
        self._obs = obs
        return obs, rewards, terminated, truncated, info

    def sample_actions(self, team: str = "pursuer") -> torch.Tensor:
        """Valid random actions for ``team``: [E, n, 2] in [-1, 1] or [E, n] grid indices."""
        n = self.n_pursuers if team == "pursuer" else 1
        if self.discrete:
            return torch.randint(
                0,
                self.model.n_discrete,
                (self.num_envs, n),
                generator=self.sample_gen,
                device=self.device,
            )
        u = torch.rand(
            self.num_envs, n, self.model.action_dim, generator=self.sample_gen, device=self.device
        )
        return u * 2 - 1


def make_env(
    scenario: str | ScenarioConfig = "p2",
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    evader: str | Policy | None = "flee",
    stage: int = -1,
    **overrides: Any,
) -> PursuitEnv:
    """Build a :class:`PursuitEnv`; ``overrides`` are scenario fields (validated).

    ``stage`` selects a curriculum stage (default -1: the full task).
    """
    cfg = load_scenario(scenario, overrides)
    env = PursuitEnv(cfg, num_envs=num_envs, device=device, evader=evader)
    if stage != -1:
        from shoal.env.curriculum import apply_stage

        apply_stage(env, stage)
    return env
