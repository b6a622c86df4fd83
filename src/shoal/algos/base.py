"""The learners' one interface, their capabilities and their registry.

Every algorithm reads top to bottom in its own file and provides (as rsl_rl's PPO does):

* ``Config``: a dataclass of its hyper-parameters (validated by :mod:`shoal.config`);
* ``capabilities``: a :class:`Capabilities` record the registry checks against the task;
* ``__init__(team, cfg, seed, num_envs)`` with the :class:`~shoal.env.core.Team` it learns;
* ``act(obs [E, n, D], state [E, S], explore) -> actions`` ([E, n] long or [E, n, A]);
* ``process_env_step(step: EnvStep)``: stores the transition its own way (replay or rollout);
  time-outs bootstrap (truncated is not terminal) and final observations are used here;
* ``update() -> dict of floats``: whatever learning is due now (none: an empty dict);
* ``state_dict()`` / ``load_state_dict()`` covering networks, optimisers, data and RNG;
* ``actor``: the decentralized policy network (deployment and ONNX export use it).

The runner (:mod:`shoal.train.runner`) only calls these in order; it holds no maths.
"""

from __future__ import annotations

import copy
import importlib
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Protocol, runtime_checkable

import torch

from shoal.config import ConfigError, from_dict
from shoal.env.core import Team


@dataclass(frozen=True)
class Capabilities:
    """What an algorithm supports, checked against the task before training starts."""

    discrete: bool
    continuous: bool
    on_policy: bool
    observations: tuple[str, ...] = ("local", "global")


@dataclass
class EnvStep:
    """One batched env step as one team saw it (E envs, n agents of the team).

    ``next_obs`` / ``next_state`` are what the env returned: for envs that finished
    (terminated or truncated) they already belong to the next episode (auto-reset), and the
    episode's true last observation is in ``final_obs`` / ``final_state``.
    """

    obs: torch.Tensor  # [E, n, D]
    state: torch.Tensor  # [E, S]
    actions: torch.Tensor  # [E, n] long or [E, n, A]
    rewards: torch.Tensor  # [E, n]
    next_obs: torch.Tensor  # [E, n, D], after auto-reset
    next_state: torch.Tensor  # [E, S], after auto-reset
    terminated: torch.Tensor  # [E] bool: capture (no bootstrap)
    truncated: torch.Tensor  # [E] bool: time limit (bootstrap from the final observation)
    final_obs: torch.Tensor | None = None  # [E, n, D] where done, else anything
    final_state: torch.Tensor | None = None  # [E, S]

    @property
    def done(self) -> torch.Tensor:
        """[E] bool: the episode ended (either way)."""
        return self.terminated | self.truncated

    def bootstrap_obs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The observation and state that follow each transition in its own episode:
        ``next_*`` where the episode goes on, ``final_*`` where it ended ([E, n, D], [E, S])."""
        done = self.done
        if self.final_obs is None or not bool(done.any()):
            return self.next_obs, self.next_state
        obs = torch.where(done[:, None, None], self.final_obs, self.next_obs)
        state = torch.where(done[:, None], self.final_state, self.next_state)
        return obs, state

    def rows(self, idx: torch.Tensor) -> EnvStep:
        """The same step for the envs ``idx`` only ([E'] long): every field indexed."""

        def pick(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.index_select(0, idx.to(t.device))

        return EnvStep(**{f.name: pick(getattr(self, f.name)) for f in fields(self)})


@runtime_checkable
class Learner(Protocol):
    """The learner contract in code (the module docstring gives each method's meaning);
    :func:`make_learner` returns one and checks it. A new learner is one file implementing
    these plus its ``Config`` and ``capabilities``, and one line in :data:`ALGORITHMS`."""

    name: str
    capabilities: Capabilities
    actor: torch.nn.Module
    updates: int

    def act(
        self, obs: torch.Tensor, state: torch.Tensor | None = None, explore: bool = True
    ) -> torch.Tensor:
        """obs [E, n, D] (and the centralized state [E, S]) -> actions [E, n] or [E, n, A]."""

    def process_env_step(self, step: EnvStep) -> None:
        """Store one batched transition (replay or rollout)."""

    def update(self) -> dict[str, float]:
        """The learning due now; its losses ({} when none)."""

    def state_dict(self) -> dict:
        """Everything a resume needs: networks, optimisers, data, RNG, counters."""

    def load_state_dict(self, state: dict) -> None:
        """Inverse of :meth:`state_dict`."""


def env_step(
    team: Team,
    obs: dict[str, torch.Tensor],
    state: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    next_obs: dict[str, torch.Tensor],
    next_state: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    info: dict[str, Any],
) -> EnvStep:
    """``team``'s :class:`EnvStep` from one ``PursuitEnv.step`` (both teams' observations)."""
    final = info.get("final_observation")
    return EnvStep(
        obs=obs[team.name],
        state=state,
        actions=actions,
        rewards=rewards[:, team.agents],
        next_obs=next_obs[team.name],
        next_state=next_state,
        terminated=terminated,
        truncated=truncated,
        final_obs=None if final is None else final[team.name],
        final_state=info.get("final_state"),
    )


# The learners' checkpointed network parts: networks, their targets, optimisers.
STATE_PARTS = ("actor", "critic", "target_actor", "target_critic", "actor_opt", "critic_opt")


def attach_networks(
    algo: Any, actor: Any, critic: Any, lr_actor: float, lr_critic: float, seed: int
) -> None:
    """Give a learner its networks, frozen target copies, Adam optimisers, RNG and counter
    (the parts :func:`learner_state` checkpoints)."""
    algo.actor, algo.critic = actor, critic
    algo.target_actor = copy.deepcopy(actor)
    algo.target_critic = copy.deepcopy(critic)
    for p in [*algo.target_actor.parameters(), *algo.target_critic.parameters()]:
        p.requires_grad_(False)
    # foreach: one fused call per Adam op over all tensors (same maths as the per-tensor
    # loop, about 10 % of a small MARL-MHSA update saved on CPU)
    algo.actor_opt = torch.optim.Adam(actor.parameters(), lr=lr_actor, foreach=True)
    algo.critic_opt = torch.optim.Adam(critic.parameters(), lr=lr_critic, foreach=True)
    algo.gen = torch.Generator().manual_seed(seed + 1)
    algo.updates = 0


def learner_state(algo: Any, parts: tuple[str, ...] = STATE_PARTS) -> dict[str, Any]:
    """Everything a learner needs to continue bitwise: a deep copy, since optimiser state
    holds live tensors (Adam's step counter is updated in place)."""
    state = {k: getattr(algo, k).state_dict() for k in parts}
    return copy.deepcopy({**state, "gen": algo.gen.get_state(), "updates": algo.updates})


def load_learner_state(
    algo: Any, state: dict[str, Any], parts: tuple[str, ...] = STATE_PARTS
) -> None:
    """Inverse of :func:`learner_state` (copies: optimisers keep references into what they
    load, so the caller's dict would otherwise keep changing)."""
    state = copy.deepcopy(state)
    for k in parts:
        getattr(algo, k).load_state_dict(state[k])
    algo.gen.set_state(state["gen"])
    algo.updates = int(state["updates"])


class _DataLearner:
    """The checkpoint shared by both learner families: the parts of :data:`STATE_PARTS` (or
    the subclass's ``PARTS``), its integer ``COUNTERS`` and its data (``DATA``: the replay or
    the rollout)."""

    PARTS: ClassVar[tuple[str, ...]] = STATE_PARTS
    COUNTERS: ClassVar[tuple[str, ...]] = ()
    DATA: ClassVar[str] = ""

    def state_dict(self) -> dict:
        """Networks, optimisers, RNG, counters and the data held."""
        counters = {k: getattr(self, k) for k in self.COUNTERS}
        data = getattr(self, self.DATA).state_dict()
        return {**learner_state(self, self.PARTS), **counters, self.DATA: data}

    def load_state_dict(self, state: dict) -> None:
        """Inverse of :meth:`state_dict`."""
        load_learner_state(self, state, self.PARTS)
        for k in self.COUNTERS:
            setattr(self, k, int(state[k]))
        getattr(self, self.DATA).load_state_dict(state[self.DATA])


class ReplayLearner(_DataLearner):
    """Base of the off-policy learners (MARL-MHSA, AC, MADDPG, QMIX): a
    :class:`~shoal.algos.buffers.Replay` in ``self.replay`` does the storing, the warm-up and
    the update schedule; a subclass builds its networks and the replay in ``__init__`` and
    gives :meth:`explore` (the exploring action after the warm-up) and :meth:`learn` (one
    gradient step on a batch). Its file holds only that maths."""

    DATA = "replay"
    replay: Any  # shoal.algos.buffers.Replay
    actor: torch.nn.Module

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor | None = None, explore: bool = True
    ) -> torch.Tensor:
        """obs [E, n, D] -> actions [E, n] (discrete) or [E, n, A] in [-1, 1]: the actor's
        most likely action without ``explore``; uniform random ones while the replay warms
        up; :meth:`explore`'s after."""
        if not explore:
            return self.actor.mode(obs)
        if self.replay.warming_up:
            return self.replay.random_actions(obs)
        return self.explore(obs)

    def explore(self, obs: torch.Tensor) -> torch.Tensor:
        """The exploring action for obs [E, n, D] once the replay is warm."""
        raise NotImplementedError

    def process_env_step(self, step: EnvStep) -> None:
        """Store the step in the replay buffer (time-outs bootstrap, see ``Replay``)."""
        self.replay.store(step)

    def update(self) -> dict[str, float]:
        """The gradient updates due after the last step ({} while warming up)."""
        return self.replay.update(self.learn)

    def learn(self, batch: Any) -> dict[str, float]:
        """One gradient step on a replay ``Batch``; returns the losses."""
        raise NotImplementedError


class RolloutLearner(_DataLearner):
    """Base of the on-policy learners (MAPPO, COMA): a
    :class:`~shoal.algos.buffers.RolloutBuffer` in ``self.rollout`` holds T consecutive
    steps; actions are sampled from the stochastic actor; :meth:`learn` runs on the full
    rollout, which is then cleared."""

    DATA = "rollout"
    rollout: Any  # shoal.algos.buffers.RolloutBuffer
    actor: torch.nn.Module
    gen: torch.Generator

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor | None = None, explore: bool = True
    ) -> torch.Tensor:
        """obs [E, n, D] -> actions [E, n] or [E, n, A]: sampled from pi (``explore``), else
        the most likely action."""
        if not explore:
            return self.actor.mode(obs)
        return self.actor.sample(obs, self.gen)[0]

    def process_env_step(self, step: EnvStep) -> None:
        """Append the step to the rollout (its bootstrap state where the episode ended)."""
        self.rollout.add_step(step)

    def update(self) -> dict[str, float]:
        """{} until the rollout is full; then :meth:`learn` on it, and the rollout cleared."""
        return self.rollout.update(self.learn)

    def learn(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """The updates on a full rollout ({name: [T, E, ...]}); returns the losses."""
        raise NotImplementedError


ALGORITHMS = {
    "mhsa": ("shoal.algos.mhsa", "MARLMHSA"),
    "mhsa-p2": ("shoal.algos.mhsa_p2", "MARLMHSAP2"),
    "ac": ("shoal.algos.ac", "ActorCritic"),
    "maddpg": ("shoal.algos.maddpg", "MADDPG"),
    "mappo": ("shoal.algos.mappo", "MAPPO"),
    "qmix": ("shoal.algos.qmix", "QMIX"),
    "coma": ("shoal.algos.coma", "COMA"),
}


def registry() -> dict[str, tuple[str, str]]:
    """Algorithm name -> (module, class name); modules are imported on use."""
    return dict(ALGORITHMS)


def algorithm_class(name: str) -> type:
    """The learner class registered as ``name``."""
    module, cls = ALGORITHMS[name]
    return getattr(importlib.import_module(module), cls)


def check_capabilities(name: str, caps: Capabilities, team: Team, source: str) -> None:
    """ConfigError when algorithm ``name`` cannot learn ``team``'s task, naming what it
    supports."""
    if team.discrete and not caps.discrete:
        raise ConfigError(
            f"{source}: algo.name={name} supports continuous actions only; "
            "set scenario_overrides.actions=continuous"
        )
    if not team.discrete and not caps.continuous:
        raise ConfigError(
            f"{source}: algo.name={name} supports discrete actions only; "
            "set scenario_overrides.actions=discrete"
        )
    if team.obs_kind not in caps.observations:
        raise ConfigError(
            f"{source}: algo.name={name} reads {'/'.join(caps.observations)} observations, "
            f"the scenario gives {team.obs_kind}"
        )


def make_learner(
    name: str,
    team: Team,
    params: dict[str, Any] | None,
    seed: int,
    num_envs: int,
    source: str = "<algo>",
) -> Learner:
    """Build learner ``name`` for ``team`` with its validated config (ConfigError on a bad
    name, bad params or a task the algorithm does not support)."""
    if name not in ALGORITHMS:
        raise ConfigError(
            f"{source}: algo.name: unknown algorithm {name!r}; choose one of "
            f"{', '.join(ALGORITHMS)}"
        )
    cls = algorithm_class(name)
    check_capabilities(name, cls.capabilities, team, source)
    config = from_dict(cls.Config, params or {}, source, prefix="algo.params.")
    learner = cls(team, config, seed, num_envs)
    if not isinstance(learner, Learner):
        missing = [m for m in ("act", "process_env_step", "update", "actor", "updates")
                   if not hasattr(learner, m)]  # fmt: skip
        raise TypeError(f"algorithm {name!r} does not implement the Learner contract: {missing}")
    return learner


__all__ = [
    "ALGORITHMS",
    "Capabilities",
    "EnvStep",
    "Learner",
    "ReplayLearner",
    "RolloutLearner",
    "attach_networks",
    "check_capabilities",
    "env_step",
    "learner_state",
    "load_learner_state",
    "make_learner",
    "registry",
]
