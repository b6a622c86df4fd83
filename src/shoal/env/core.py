"""The batched pursuit environment: one core, batch-first tensors [envs, agents, ...].

PursuitEnv
==========

A team of P robotic-shark pursuers tries to bring one of them within the capture radius of a
more agile evader in a walled 5 m x 4 m pool centred at the origin. All E environments step
together as torch tensors; a single environment is a batch of one. Agents are ordered
pursuers first (indices 0..P-1), then the evader (index P). docs/environment.md is the
user's version of this card.

Action space (per robot, each team the same)
--------------------------------------------
| encoding   | shape           | meaning                                                    |
|------------|-----------------|------------------------------------------------------------|
| continuous | [E, P, 2] float | [-1, 1]^2, mapped linearly onto the model's command box;    |
|            |                 | out-of-range values are clamped                             |
| discrete   | [E, P] long     | index into the model's grid (28 for datadriven: k = 7i + j  |
|            |                 | over f x b; 15 for tailbeat/tracked: k = 3i + j, dpsi x dd) |

``datadriven`` (P2): a = (f, b) with f in [0.5, 1.2] Hz, b in [-30, 30] deg;
``tailbeat`` (P1): a = (dpsi, dd) with |dpsi| <= min(pi/4, omega_max dt), dd in [dd_min, v_max dt];
``tracked``: the tail-beat action as a waypoint driven onto the data-driven robot.

Engine and task
---------------
This module is the engine: it moves the robots, keeps them in the pool, holds every piece
of state and the random streams, and resets finished envs. The game played with them (spawns,
observations, capture, rewards, the episode's end) is the task, :class:`shoal.env.task.PursuitTask`
(``env.task``), one object per scenario record.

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

Rewards [E, N]
--------------
* ``p1``: +100 to every pursuer on capture, -0.1 d_ie, -10 if the move would leave the pool.
* ``p2``: +10 if d_ie <= R_c, -0.15 d_ie, minus the boundary term r_sub(|p_i|) (0 below
  1.5 m, 2(|p|-1.5) to 2 m, min(e^(2|p|-4), 10) beyond; subtracted, see docs/environment.md).
* evader: the inverse (capture penalty, distance bonus to the nearest pursuer, its boundary).

Episode end
-----------
* terminated: some pursuer is within R_c of the evader (capture).
* truncated: ``max_steps`` decisions without capture.
Finished envs, and only those, reset automatically inside ``step``; their last observation
and state are in ``info["final_observation"]`` / ``info["final_state"]``.

Arguments
---------
``make_core_env(scenario="p2", num_envs=1, device="cpu", **overrides)``: scenario is a name in
configs/ (``p1``, ``p2``), a YAML path or a :class:`ScenarioConfig`; overrides are scenario
fields (unknown keys fail, naming the allowed ones). Either team can be played by a policy held
by the env (:meth:`PursuitEnv.set_policy`: any callable from that team's observations to its
actions); the caller passes the actions of the teams without one: a tensor when exactly one
team is external, else a dict ``{"pursuer": a_p, "evader": a_e}``. This module knows no policy
names: ``shoal.make.make_env(..., evader="flee")`` resolves them above the env.

Bad actions (wrong shape, non-finite values, discrete indices off the grid or not integral)
raise ``ValueError`` naming the team, the env slot and the agent.

Version history
---------------
* v1: first release (p1, p2; calibrated defaults in docs/calibration.md).
* v1.1: policies for either team, capture computed from poses, ``state_dict`` of every piece
  of env state, actions validated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from shoal.config import ScenarioConfig, from_dict, load_scenario, to_dict
from shoal.env.observations import LocalLayout, global_state
from shoal.env.task import PursuitTask
from shoal.robot.motion import (
    MotionModel,
    build_model,
    lagged_unicycle,
    unicycle,
)
from shoal.robot.spec import Limits

Policy = Callable[[torch.Tensor], torch.Tensor]
TEAMS = ("pursuer", "evader")


@dataclass(frozen=True)
class Team:
    """One team of an env, everything a policy or a learner needs to know about it.

    Agents ``first .. first + n_agents - 1`` of the env's agent axis (pursuers first, then the
    evader). ``success`` says what this team counts as winning an episode: the pursuers win by
    capture (terminated), the evader by escape (truncated without capture). ``model`` and
    ``limits`` (per agent of the team) turn its actions into motion; ``state_dim`` is the
    length of the env's global state for centralized critics.
    """

    name: Literal["pursuer", "evader"]
    opponent: Literal["pursuer", "evader"]
    first: int
    n_agents: int
    n_pursuers: int
    obs_kind: str  # "local" or "global"
    obs_dim: int
    n_slots: int  # local observations: number of slots; global: other robots
    state_dim: int
    discrete: bool
    model: MotionModel
    limits: Limits  # [n_agents]
    pool: tuple[float, float]
    dt: float
    capture_radius: float

    @property
    def device(self) -> torch.device:
        """The env's device (where its observations and its limits live)."""
        return self.limits.omega_max.device

    @property
    def agents(self) -> slice:
        """This team's slice of the env's agent axis."""
        return slice(self.first, self.first + self.n_agents)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """Per-agent action shape: () for grid indices, (A,) for continuous actions."""
        return () if self.discrete else (self.model.action_dim,)

    @property
    def n_actions(self) -> int:
        """Discrete: grid size; continuous: action dimension."""
        return self.model.n_discrete if self.discrete else self.model.action_dim

    def random_actions(
        self,
        n_envs: int,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
    ) -> torch.Tensor:
        """Uniform valid actions of this team: grid indices [n_envs, n] or [n_envs, n, A] in
        [-1, 1] (the env's ``sample_actions``, the ``random`` policies, a learner's warm-up)."""
        return uniform_actions(
            self.model, self.discrete, (n_envs, self.n_agents), generator, device
        )

    def commands(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(f Hz, b rad) [..., n] float64 that the robots' CPGs play for this team's actions
        [..., n] (grid indices) or [..., n, A]: ``model.cpg_command`` with the team's limits."""
        return self.model.cpg_command(actions, self.limits, discrete=self.discrete)

    def prepare_commands(self) -> None:
        """Build what :meth:`commands` caches (the tail-beat and tracked models' table of the
        inverse of F_s: about a second) now, before the first decision of a session."""
        probe = torch.zeros((self.n_agents, *self.action_shape))
        self.commands(probe.long() if self.discrete else probe)

    def success(self, terminated: torch.Tensor, truncated: torch.Tensor) -> torch.Tensor:
        """This team's win [E] bool for finished episodes: capture (pursuers), escape (evader)."""
        return terminated if self.name == "pursuer" else truncated & ~terminated

    def describe(self) -> dict[str, Any]:
        """The plain fields (no model or tensors): what a checkpoint records to check a match."""
        keep = ("name", "n_agents", "n_pursuers", "obs_kind", "obs_dim", "n_slots")
        out: dict[str, Any] = {k: getattr(self, k) for k in keep}
        out.update(
            state_dim=self.state_dim,
            discrete=self.discrete,
            n_actions=self.n_actions,
            model=self.model.name,
        )
        return out


class PursuitEnv:
    """Batched pursuit environment; see the module docstring for the full card."""

    metadata = {"name": "shoal_pursuit_v1", "version": 1}

    def __init__(
        self,
        cfg: ScenarioConfig,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.base_cfg = cfg
        self.cfg = cfg
        self.num_envs = num_envs
        self.device = check_device(device)
        self.n_pursuers = cfg.n_pursuers
        self.n_agents = cfg.n_pursuers + 1
        self.model = build_model(cfg.robots, cfg.dt)
        self.discrete = cfg.actions == "discrete"
        self.half = torch.tensor(cfg.pool, device=self.device) / 2
        self._task = PursuitTask(cfg, self.half)  # spawns, observations, capture, rewards
        self.gen = torch.Generator(device=self.device)
        self.sample_gen = torch.Generator(device=self.device)
        # one generator per team for the policies the env holds (scripted policies draw
        # from it); reseeded in place by reset(seed), saved by state_dict()
        self.policy_gens = {t: torch.Generator(device=self.device) for t in TEAMS}
        self.policies: dict[str, Policy] = {}
        self.holds_position = {t: False for t in TEAMS}
        self._seed_all(0)
        self._set_limits()
        self.pose = torch.zeros(num_envs, self.n_agents, 3, device=self.device)
        self.steps = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        # actuation dynamics (scenario command_lag_s / randomize_*; docs/environment.md):
        # each robot's velocities now (v m/s, omega rad/s) [E, N, 2] and its episode's
        # (speed multiplier, turn multiplier, lag s) [E, N, 3]
        self.velocity = torch.zeros(num_envs, self.n_agents, 2, device=self.device)
        self.actuation = self._draw_actuation(num_envs, draw=False)
        self._obs: dict[str, torch.Tensor] | None = None

    # -- configuration --------------------------------------------------------------------

    def _seed_all(self, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        ss = np.random.SeedSequence(seed)
        a, b, c = (
            int(s.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for s in ss.spawn(3)
        )
        self.gen.manual_seed(a)
        self.sample_gen.manual_seed(b)
        self.policy_gens["evader"].manual_seed(c)
        self.policy_gens["pursuer"].manual_seed(c + 1)

    def _set_limits(self) -> None:
        self.limits = Limits.of_scenario(self.cfg, self.n_pursuers, self.device)

    def set_task(self, **changes: Any) -> None:
        """Change task parameters (scenario fields) of the running env, e.g. the curriculum's
        capture radius or evader agility. Agility applies at once, spawn rules at the next
        reset of each env. Unknown fields or bad values raise ``ValueError``."""
        self.cfg = self.cfg.replace(**changes)
        self._set_limits()

    def set_policy(self, team: str, policy: Policy | None, holds_position: bool = False) -> None:
        """Let the env play ``team`` with ``policy`` (observations [E, n, D] -> actions).

        ``None`` hands the team back to the caller, who then passes its actions to
        :meth:`step`. ``holds_position``: the team's robots keep their poses whatever they
        play (the ``stationary`` evader). A policy may define ``reset_envs(mask [E] bool)``
        (called when envs reset), ``episode_end(done [E] bool, captured [E] bool)`` (called by
        :meth:`step` before it resets the finished envs), and ``state_dict()`` /
        ``load_state_dict()`` (saved with the env); its random draws should come from
        ``env.policy_gens[team]``.
        """
        _check_team(team)
        if policy is None:
            self.policies.pop(team, None)
        else:
            if not callable(policy):
                raise ValueError(f"{team} policy must be callable, got {type(policy).__name__}")
            self.policies[team] = policy
        self.holds_position[team] = bool(holds_position)

    def team(self, name: str) -> Team:
        """The :class:`Team` record of ``name`` ("pursuer" or "evader")."""
        _check_team(name)
        P = self.n_pursuers
        n = P if name == "pursuer" else 1
        first = 0 if name == "pursuer" else P
        sl = slice(first, first + n)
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
            (P - 1 if name == "pursuer" else P)
            if self.cfg.observation == "local"
            else (self.n_agents - 1)
        )
        return Team(
            name=name,
            opponent="evader" if name == "pursuer" else "pursuer",
            first=first,
            n_agents=n,
            n_pursuers=P,
            obs_kind=self.cfg.observation,
            obs_dim=self.obs_dim(name),
            n_slots=n_slots,
            state_dim=self.state_dim,
            discrete=self.discrete,
            model=self.model,
            limits=lim,
            pool=tuple(self.cfg.pool),
            dt=self.cfg.dt,
            capture_radius=self.cfg.capture_radius,
        )

    def obs_dim(self, team: str) -> int:
        """Length of one agent's observation vector for ``team``."""
        P = self.n_pursuers
        if self.cfg.observation == "global":
            return 3 + 2 * (self.n_agents - 1)
        return LocalLayout(P - 1 if team == "pursuer" else P).dim

    @property
    def state_dim(self) -> int:
        """Length of :meth:`state` per env: 4 N."""
        return 4 * self.n_agents

    @property
    def external_teams(self) -> tuple[str, ...]:
        """The teams whose actions the caller passes to :meth:`step`."""
        return tuple(t for t in TEAMS if t not in self.policies)

    @property
    def controls_evader(self) -> bool:
        """True when the caller supplies the evader's actions."""
        return "evader" not in self.policies

    # -- state ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Every piece of env state (poses, step counters, the last observations, the task,
        every RNG stream, the held policies' own state): :meth:`load_state_dict` continues
        bitwise."""
        out: dict[str, Any] = {
            "pose": self.pose.clone(),
            "steps": self.steps.clone(),
            "velocity": self.velocity.clone(),
            "actuation": self.actuation.clone(),
            "obs": None if self._obs is None else {k: v.clone() for k, v in self._obs.items()},
            "task": to_dict(self.cfg),
            "gen": self.gen.get_state(),
            "sample_gen": self.sample_gen.get_state(),
            "policy_gens": {t: g.get_state() for t, g in self.policy_gens.items()},
            "policies": {},
        }
        for t, pol in self.policies.items():
            sd = getattr(pol, "state_dict", None)
            if callable(sd):
                out["policies"][t] = sd()
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved (same scenario, batch size and policies)."""
        pose = state["pose"]
        if tuple(pose.shape) != tuple(self.pose.shape):
            raise ValueError(
                f"env state holds poses {tuple(pose.shape)}, this env has {tuple(self.pose.shape)}"
            )
        self.cfg = from_dict(ScenarioConfig, state["task"], "env state (task)")
        self._set_limits()
        self.pose = pose.clone().to(self.device)
        self.steps = state["steps"].clone().to(self.device)
        if "velocity" in state:  # (states saved before the actuation dynamics have neither)
            self.velocity = state["velocity"].clone().to(self.device)
            self.actuation = state["actuation"].clone().to(self.device)
        obs = state["obs"]
        self._obs = None if obs is None else {k: v.clone() for k, v in obs.items()}
        self.gen.set_state(state["gen"])
        self.sample_gen.set_state(state["sample_gen"])
        for t, g in self.policy_gens.items():
            g.set_state(state["policy_gens"][t])
        for t, sd in state.get("policies", {}).items():
            pol = self.policies.get(t)
            if pol is not None and callable(getattr(pol, "load_state_dict", None)):
                pol.load_state_dict(sd)

    # -- core API ---------------------------------------------------------------------------

    def reset(
        self, seed: int | None = None, mask: torch.Tensor | None = None
    ) -> tuple[dict[str, torch.Tensor], dict]:
        """Reset every env, or only the envs where ``mask`` [E] bool is True (the others go on
        with their episodes; the returned observations are every env's). Returns
        (observations, info {"pose": [E, N, 3]}).

        ``seed`` reseeds the whole batch's random streams, so it cannot go with a ``mask``; a
        partial reset needs a full one before it. Raises ValueError for a mask of another
        shape or dtype.
        """
        if mask is None:
            if seed is not None:
                self._seed_all(seed)
            all_envs = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
            self._reset_envs(all_envs)
            self._notify_reset(all_envs)
            self._obs = self._observe()
            return self._obs, {"pose": self.pose.clone()}
        mask = torch.as_tensor(mask, device=self.device)
        if mask.dtype != torch.bool or tuple(mask.shape) != (self.num_envs,):
            raise ValueError(
                f"reset mask: expected a bool tensor of shape ({self.num_envs},), got "
                f"{mask.dtype} {tuple(mask.shape)}"
            )
        if seed is not None:
            raise ValueError(
                "a seed reseeds every env's random streams: reset with a seed, or with a mask"
            )
        if self._obs is None:
            raise RuntimeError("call reset() before resetting some envs")
        self._reset_envs(mask)
        self._notify_reset(mask)
        idx = mask.nonzero().view(-1)
        obs = {k: v.clone() for k, v in self._obs.items()}  # the caller may hold the last ones
        if idx.numel():
            fresh = self._observe(self.pose.index_select(0, idx))
            for k in obs:
                obs[k].index_copy_(0, idx, fresh[k])
        self._obs = obs
        return obs, {"pose": self.pose.clone()}

    def _notify_reset(self, mask: torch.Tensor) -> None:
        for pol in self.policies.values():
            hook = getattr(pol, "reset_envs", None)
            if callable(hook):
                hook(mask)

    @property
    def task(self) -> PursuitTask:
        """The scenario's task (:mod:`shoal.env.task`: spawns, observations, capture,
        rewards, the episode's end), rebuilt when the task changes (a curriculum stage,
        :meth:`set_task`, a loaded state)."""
        if self._task.cfg is not self.cfg:
            self._task = PursuitTask(self.cfg, self.half)
        return self._task

    def _reset_envs(self, mask: torch.Tensor) -> None:
        idx = mask.nonzero().view(-1)
        n = idx.shape[0]
        if n == 0:
            return
        self.pose.index_copy_(0, idx, self.task.spawn(n, self.gen))
        self.steps.masked_fill_(mask, 0)
        self._restart_actuation(idx)

    def _restart_actuation(self, idx: torch.Tensor) -> None:
        """The robots of the envs ``idx`` [n] (long) start a new episode: at rest, with fresh
        per-episode draws (nothing to do without a lag or randomised robots). Called after
        the envs' spawns are drawn, by a reset and by the auto-reset inside :meth:`step`."""
        if self.cfg.robots.has_actuation_dynamics:
            self.velocity.index_fill_(0, idx, 0.0)
            self.actuation.index_copy_(0, idx, self._draw_actuation(idx.shape[0]))

    def _draw_actuation(self, n: int, draw: bool = True) -> torch.Tensor:
        """(speed multiplier, turn multiplier, lag s) [n, N, 3] of n new episodes: uniform in
        the scenario's randomize_* ranges (one draw from the env's generator when any range
        is set and ``draw``), else (1, 1, command_lag_s); robots outside ``actuation_team``
        get (1, 1, 0)."""
        c = self.cfg
        r = c.robots
        lag = r.randomize_lag_s or (r.command_lag_s, r.command_lag_s)
        lo = torch.tensor([r.randomize_speed[0], r.randomize_turn[0], lag[0]], device=self.device)
        hi = torch.tensor([r.randomize_speed[1], r.randomize_turn[1], lag[1]], device=self.device)
        out = lo.expand(n, self.n_agents, 3).clone()
        if r.randomized and draw:
            u = torch.rand(n, self.n_agents, 3, generator=self.gen, device=self.device)
            out = lo + u * (hi - lo)
        if r.actuation_team != "all":
            P = self.n_pursuers
            others = slice(P, None) if r.actuation_team == "pursuer" else slice(0, P)
            out[:, others] = torch.tensor([1.0, 1.0, 0.0], device=self.device)
        return out

    def _observe(self, pose: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The task's observations of ``pose`` [E, N, 3] (default: the current poses)."""
        return self.task.observe(self.pose if pose is None else pose)

    def observations(self) -> dict[str, torch.Tensor]:
        """Current observations {"pursuer": [E, P, Dp], "evader": [E, 1, De]}."""
        if self._obs is None:
            raise RuntimeError("call reset() before observations()")
        return self._obs

    def state(self) -> torch.Tensor:
        """Global state [E, 4N] for centralized critics."""
        return global_state(self.pose)

    def _team_actions(self, team: str, a: Any) -> torch.Tensor:
        """Validate one team's actions: [E, n] grid indices or [E, n, A] finite floats.

        Actions are data: a tensor that requires grad is detached (no gradient flows through
        the env's physics)."""
        n = self.n_pursuers if team == "pursuer" else 1
        try:
            a = torch.as_tensor(a, device=self.device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{team} actions: not a tensor of numbers ({exc})") from None
        a = a.detach()
        want = (self.num_envs, n) + (() if self.discrete else (self.model.action_dim,))
        if team == "evader" and tuple(a.shape) != want and a.numel() == int(np.prod(want)):
            a = a.reshape(want)  # [E], [E, A] or [E, 1, ...] for the single evader
        if tuple(a.shape) != want:
            kind = "grid indices" if self.discrete else "actions in [-1, 1]"
            raise ValueError(
                f"{team} actions: expected shape {want} ({kind}), got {tuple(a.shape)}"
            )
        if a.dtype == torch.bool or a.is_complex():
            raise ValueError(f"{team} actions: expected numbers, got dtype {a.dtype}")
        if self.discrete:
            if a.is_floating_point():
                bad = ~torch.isfinite(a) | (a != a.round())
                if bool(bad.any()):
                    raise ValueError(_where(team, bad, a, "is not an integer grid index"))
            a = a.long()
            bad = (a < 0) | (a >= self.model.n_discrete)
            if bool(bad.any()):
                raise ValueError(
                    _where(team, bad, a, f"is outside the grid [0, {self.model.n_discrete})")
                )
            return a
        a = a.float()
        bad = ~torch.isfinite(a)
        if bool(bad.any()):
            raise ValueError(_where(team, bad.flatten(2).any(-1), a, "is not finite"))
        return a

    def _joint_actions(self, actions: Any) -> torch.Tensor:
        """Every agent's actions [E, N] or [E, N, A], from the caller and the held policies."""
        ext = self.external_teams
        if isinstance(actions, dict):
            unknown = [k for k in actions if k not in TEAMS]
            if unknown:
                raise ValueError(f"actions for unknown team {unknown[0]!r}; teams are {TEAMS}")
            given = {k: v for k, v in actions.items() if v is not None}
        elif len(ext) == 1:
            given = {ext[0]: actions}
        else:
            raise ValueError(
                "no policy plays either team: pass {'pursuer': ..., 'evader': ...} actions"
                if ext
                else "the env plays both teams: call step(None) or step({})"
            )
        for t in given:
            if t in self.policies:
                raise ValueError(f"the env plays the {t} team itself: pass only {list(ext)}")
        missing = [t for t in ext if t not in given]
        if missing:
            raise ValueError(f"missing actions for the {missing[0]} team (no policy plays it)")
        parts = []
        for t in TEAMS:
            a = given[t] if t in given else self.policies[t](self._obs[t])
            parts.append(self._team_actions(t, a))
        return torch.cat(parts, dim=1)

    def _actuated_step(self, act: torch.Tensor) -> torch.Tensor:
        """Poses [E, N, 3] after one step with the actuation dynamics: the model's noisy
        velocities scaled by each robot's episode multipliers, reached through its lag from
        the velocities it has now (:func:`shoal.robot.motion.lagged_unicycle`)."""
        v, w = self.model.noisy_velocities(act, self.limits, self.gen)
        a = self.actuation
        v, w = v * a[..., 0], w * a[..., 1]
        v0, w0 = self.velocity.unbind(-1)
        new, v1, w1 = lagged_unicycle(self.pose, v0, w0, v, w, a[..., 2], self.model.dt)
        # robots without a lag move by the model's own integration, exactly
        instant = a[..., 2] <= 0
        new = torch.where(instant[..., None], unicycle(self.pose, v, w, self.model.dt), new)
        self.velocity = torch.stack([torch.where(instant, v, v1), torch.where(instant, w, w1)], -1)
        return new

    def step(
        self, actions: Any = None
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Advance every env one decision step (dt seconds).

        actions: the external team's actions ([E, n, 2] continuous / [E, n] discrete), or a
        dict {"pursuer": ..., "evader": ...} of the external teams' actions.
        Returns (observations dict, rewards [E, N], terminated [E], truncated [E], info).
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        act = self._joint_actions({} if actions is None else actions)
        if self.cfg.robots.has_actuation_dynamics:
            new = self._actuated_step(act)
        else:  # the papers' instant command response
            new = self.model.step(self.pose, act, self.limits, self.gen)  # a fresh tensor
        P = self.n_pursuers
        if self.holds_position["evader"]:
            new[:, P:] = self.pose[:, P:]
        if self.holds_position["pursuer"]:
            new[:, :P] = self.pose[:, :P]
        xy = new[..., :2]
        x, y = new[..., 0], new[..., 1]
        hx, hy = self.half.tolist()  # per coordinate: broadcasts over the trailing 2 are slow
        left = torch.gt(x.abs(), hx).logical_or_(y.abs() > hy)  # [E, N]
        x.clamp_(-hx, hx)
        y.clamp_(-hy, hy)
        self.pose = new
        task = self.task
        obs = task.observe(new)
        captured, d_pe = task.capture(new)
        rewards = task.rewards(xy, d_pe, captured, left)
        self.steps += 1
        terminated, truncated, done = task.episode_end(captured, self.steps)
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
            spawn = task.spawn(n, self.gen)
            self.steps.masked_fill_(done, 0)
            self._restart_actuation(idx)
            fresh = task.observe(spawn)  # only the envs that reset
            if n == self.num_envs:
                self.pose.copy_(spawn)
                info["final_observation"] = obs
                obs = fresh
            else:
                self.pose.index_copy_(0, idx, spawn)
                info["final_observation"] = {k: v.clone() for k, v in obs.items()}
                for k in obs:
                    obs[k].index_copy_(0, idx, fresh[k])
            for pol in self.policies.values():
                hook = getattr(pol, "episode_end", None)
                if callable(hook):
                    hook(done, captured)
            self._notify_reset(done)
        self._obs = obs
        return obs, rewards, terminated, truncated, info

    def sample_actions(self, team: str = "pursuer") -> torch.Tensor:
        """Valid random actions for ``team``: [E, n, 2] in [-1, 1] or [E, n] grid indices."""
        _check_team(team)
        n = self.n_pursuers if team == "pursuer" else 1
        shape = (self.num_envs, n)
        return uniform_actions(self.model, self.discrete, shape, self.sample_gen, self.device)


def uniform_actions(
    model: MotionModel,
    discrete: bool,
    shape: tuple[int, int],
    generator: torch.Generator | None,
    device: torch.device | str,
) -> torch.Tensor:
    """Uniform valid actions of ``model`` for ``shape`` = (envs, agents): grid indices [E, n]
    or [E, n, A] in [-1, 1]; the one draw behind ``Team.random_actions`` and
    ``PursuitEnv.sample_actions``."""
    if discrete:
        return torch.randint(0, model.n_discrete, shape, generator=generator, device=device)
    return torch.rand(*shape, model.action_dim, generator=generator, device=device) * 2 - 1


def _check_team(team: str) -> None:
    if team not in TEAMS:
        raise ValueError(f"team must be 'pursuer' or 'evader', got {team!r}")


def _where(team: str, bad: torch.Tensor, a: torch.Tensor, what: str) -> str:
    """Error text naming the first bad (env slot, agent) of a [E, n] mask."""
    e, i = (int(v) for v in bad.nonzero()[0][:2])
    value = a[e, i].tolist()
    agent = f"{team}_{i}"
    return f"{team} actions: env slot {e}, agent {agent}: action {value} {what}"


def check_device(device: str | torch.device) -> torch.device:
    """A usable torch device, or ValueError naming what this torch build offers."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device {device!r}: not a torch device ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: this torch build has no CUDA device; use cpu")
    if dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device {device!r}: use cpu or cuda")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {device!r}: MPS is not available here; use cpu")
    return dev


def make_core_env(
    scenario: str | ScenarioConfig = "p2",
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    **overrides: Any,
) -> PursuitEnv:
    """Build a :class:`PursuitEnv`; ``overrides`` are scenario fields (validated).

    No team has a policy: pass both teams' actions to ``step`` or give one with
    :meth:`PursuitEnv.set_policy` (``shoal.make.make_env`` does so by name).
    """
    cfg = load_scenario(scenario, overrides)
    return PursuitEnv(cfg, num_envs=num_envs, device=device)


__all__ = ["TEAMS", "Policy", "PursuitEnv", "Team", "build_model", "check_device", "make_core_env"]
