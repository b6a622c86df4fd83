"""The learners' data paths.

Off-policy: a replay buffer, and :class:`Replay` (warm-up, storing env steps with their
time-outs, the update schedule) shared by the replay learners. A transition holds one team's
view: obs [n, D], actions [n] (discrete) or [n, A], rewards [n], next_obs [n, D], the global
state and next state [S], and ``done`` = terminated. A time-out (truncated) is *not* done: its
target bootstraps from the episode's final observation.

On-policy: :class:`RolloutBuffer`, T consecutive batched env steps in time order (MAPPO,
COMA), with terminated and truncated kept apart and each step's bootstrap observation and
state (the episode's final ones where the env auto-reset).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from shoal.algos.base import EnvStep
from shoal.config import AT_LEAST_ONE, NON_NEGATIVE, Range, Record
from shoal.env.core import Team


@dataclass
class Batch:
    """A sampled minibatch of transitions (B of them)."""

    obs: torch.Tensor  # [B, n, D]
    state: torch.Tensor  # [B, S]
    actions: torch.Tensor  # [B, n] long or [B, n, A] float
    rewards: torch.Tensor  # [B, n]
    next_obs: torch.Tensor  # [B, n, D]
    next_state: torch.Tensor  # [B, S]
    done: torch.Tensor  # [B] float, 1 where the episode terminated (not on time-outs)


def transition_fields(
    lead: tuple[int, ...],
    n_agents: int,
    obs_dim: int,
    state_dim: int,
    action_shape: tuple[int, ...],
    discrete: bool,
) -> dict[str, torch.Tensor]:
    """Zeroed storage of one team's transitions with leading dims ``lead`` (L...): obs and
    next_obs [L..., n, D], state and next_state [L..., S], actions [L..., n] long (discrete)
    or [L..., n, A] float, rewards [L..., n]."""
    P = n_agents
    act_dtype = torch.long if discrete else torch.float32
    return {
        "obs": torch.zeros(*lead, P, obs_dim),
        "state": torch.zeros(*lead, state_dim),
        "actions": torch.zeros(*lead, P, *action_shape, dtype=act_dtype),
        "rewards": torch.zeros(*lead, P),
        "next_obs": torch.zeros(*lead, P, obs_dim),
        "next_state": torch.zeros(*lead, state_dim),
    }


class ReplayBuffer:
    """A ring buffer of fixed capacity, filled E transitions at a time."""

    FIELDS = ("obs", "state", "actions", "rewards", "next_obs", "next_state", "done")

    def __init__(
        self,
        capacity: int,
        n_agents: int,
        obs_dim: int,
        state_dim: int,
        action_shape: tuple[int, ...],
        discrete: bool,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        lead = (capacity,)
        self.data = transition_fields(lead, n_agents, obs_dim, state_dim, action_shape, discrete)
        self.data["done"] = torch.zeros(lead)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        """Number of transitions held (at most the capacity)."""
        return self.size

    def add(self, **items: torch.Tensor) -> None:
        """Add E transitions; every field of :attr:`FIELDS` has leading dim E."""
        n = items["obs"].shape[0]
        if n > self.capacity:
            raise ValueError(f"adding {n} transitions to a buffer of capacity {self.capacity}")
        idx = (self.pos + torch.arange(n)) % self.capacity
        for k in self.FIELDS:
            self.data[k][idx] = items[k].detach().to(self.data[k].dtype).cpu()
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def add_step(self, step: EnvStep) -> None:
        """Store one env step: next observations from the transition's own episode (the final
        observation where it ended) and ``done`` = terminated, so time-outs bootstrap."""
        next_obs, next_state = step.bootstrap_obs()
        self.add(
            obs=step.obs,
            state=step.state,
            actions=step.actions,
            rewards=step.rewards,
            next_obs=next_obs,
            next_state=next_state,
            done=step.terminated.float(),
        )

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """``batch_size`` transitions drawn uniformly (with replacement) from those written."""
        if self.size == 0:
            raise ValueError("cannot sample an empty replay buffer")
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return Batch(**{k: self.data[k][idx] for k in self.FIELDS})

    def state_dict(self) -> dict:
        """The written rows and the ring position."""
        n = self.size
        return {
            "pos": self.pos,
            "size": n,
            "capacity": self.capacity,
            **{k: self.data[k][:n].clone() for k in self.FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        """Inverse of :meth:`state_dict` (same capacity)."""
        if int(state["capacity"]) != self.capacity:
            raise ValueError("replay buffer capacity differs from the checkpoint's")
        n = int(state["size"])
        for k in self.FIELDS:
            self.data[k][:n] = state[k]
        self.pos, self.size = int(state["pos"]), n


@dataclass(frozen=True)
class ReplaySettings(Record):
    """The off-policy learners' data settings (part of their ``algo.params``); numbers are
    checked against ``RANGES`` by :func:`shoal.config.check_fields`."""

    RANGES: ClassVar[dict[str, Range]] = {
        "batch_size": AT_LEAST_ONE,
        "buffer_size": AT_LEAST_ONE,
        "warmup_steps": NON_NEGATIVE,
        "updates_per_step": AT_LEAST_ONE,
        "update_every": AT_LEAST_ONE,
    }

    batch_size: int = 512
    buffer_size: int = 200_000
    warmup_steps: int = 2000  # transitions collected (with random actions) before learning
    # The update-to-data ratio: ``updates_per_step`` gradient updates every ``update_every``
    # batched env steps, i.e. updates_per_step / (update_every * num_envs) updates per stored
    # transition, each replaying ``batch_size`` of them (docs/learning.md, "Update schedule").
    updates_per_step: int = 1
    update_every: int = 1


class Replay:
    """A replay learner's data path: buffer, random warm-up, the update schedule.

    ``store(step)`` writes an env step (:meth:`ReplayBuffer.add_step`); ``batches()`` yields
    the minibatches due after it (none while warming up; else ``updates_per_step`` after
    every ``update_every``-th stored env step);
    ``random_actions(obs)`` gives uniform actions for the warm-up.
    """

    def __init__(self, settings: ReplaySettings, team: Team, seed: int) -> None:
        self.settings = settings
        self.team = team
        self.buffer = ReplayBuffer(
            settings.buffer_size,
            team.n_agents,
            team.obs_dim,
            team.state_dim,
            team.action_shape,
            team.discrete,
        )
        self.gen = torch.Generator().manual_seed(seed + 17)
        self.steps = 0  # batched env steps stored (the update schedule counts them)

    @property
    def warming_up(self) -> bool:
        """True until ``warmup_steps`` transitions are stored."""
        return len(self.buffer) < self.settings.warmup_steps

    def random_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """Uniform valid actions for observations [E, n, D]: [E, n] or [E, n, A] in [-1, 1]."""
        return self.team.random_actions(obs.shape[0], self.gen, self.gen.device).to(obs.device)

    def store(self, step: EnvStep) -> None:
        """Write one env step into the buffer."""
        self.buffer.add_step(step)
        self.steps += 1

    def batches(self) -> Iterator[Batch]:
        """The minibatches to learn from now."""
        if self.warming_up or self.steps % self.settings.update_every:
            return
        for _ in range(self.settings.updates_per_step):
            yield self.buffer.sample(self.settings.batch_size, self.gen)

    def update(self, learn: Callable[[Batch], dict[str, float]]) -> dict[str, float]:
        """Run ``learn`` on every minibatch due now; the last one's losses ({} if none)."""
        losses: dict[str, float] = {}
        for batch in self.batches():
            losses = learn(batch)
        return losses

    def state_dict(self) -> dict[str, Any]:
        """Buffer contents and the sampling RNG."""
        return {
            "buffer": self.buffer.state_dict(),
            "gen": self.gen.get_state(),
            "steps": self.steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict`."""
        self.buffer.load_state_dict(state["buffer"])
        self.gen.set_state(state["gen"])
        self.steps = int(state.get("steps", 0))  # older checkpoints: every step updated


class RolloutBuffer:
    """T consecutive batched env steps of one team, in time order: the on-policy data path.

    Fields are [T, E, ...]: obs [T, E, n, D], state [T, E, S], actions [T, E, n] (long) or
    [T, E, n, A], rewards [T, E, n], next_obs [T, E, n, D] and next_state [T, E, S] (what
    follows each step *in its own episode*: the final observation where the env finished and
    auto-reset, see :meth:`EnvStep.bootstrap_obs`), terminated and truncated [T, E] (float 0/1,
    kept apart: a capture ends the return, a time-out bootstraps from V(final state)).
    Step t + 1 continues step t's episode exactly where step t is not done, so returns may
    run backwards over the rows; they must stop at every done row.
    """

    FIELDS = (
        "obs",
        "state",
        "actions",
        "rewards",
        "next_obs",
        "next_state",
        "terminated",
        "truncated",
    )

    def __init__(
        self,
        steps: int,
        num_envs: int,
        n_agents: int,
        obs_dim: int,
        state_dim: int,
        action_shape: tuple[int, ...],
        discrete: bool,
    ) -> None:
        if steps < 1 or num_envs < 1:
            raise ValueError(f"rollout needs steps >= 1 and num_envs >= 1, got {steps}, {num_envs}")
        self.steps, self.num_envs = steps, num_envs
        lead = (steps, num_envs)
        self.data = transition_fields(lead, n_agents, obs_dim, state_dim, action_shape, discrete)
        self.data["terminated"] = torch.zeros(lead)
        self.data["truncated"] = torch.zeros(lead)
        self.pos = 0

    @classmethod
    def for_team(cls, team: Team, steps: int, num_envs: int, discrete: bool) -> RolloutBuffer:
        """A rollout of ``steps`` x ``num_envs`` for ``team``'s sizes (``discrete``: actions
        stored as indices)."""
        return cls(
            steps,
            num_envs,
            team.n_agents,
            team.obs_dim,
            team.state_dim,
            team.action_shape,
            discrete,
        )

    def __len__(self) -> int:
        """Batched env steps held (0 .. T)."""
        return self.pos

    @property
    def full(self) -> bool:
        """True once T steps are held: time to learn, then :meth:`clear`."""
        return self.pos == self.steps

    def add_step(self, step: EnvStep) -> None:
        """Append one batched env step ([E, ...] fields); ValueError when full or when E
        differs from the buffer's."""
        if self.full:
            raise ValueError(f"rollout is full ({self.steps} steps): learn and clear it first")
        if step.obs.shape[0] != self.num_envs:
            raise ValueError(
                f"rollout holds {self.num_envs} envs, the step has {step.obs.shape[0]}"
            )
        next_obs, next_state = step.bootstrap_obs()
        items = {
            "obs": step.obs,
            "state": step.state,
            "actions": step.actions,
            "rewards": step.rewards,
            "next_obs": next_obs,
            "next_state": next_state,
            "terminated": step.terminated,
            "truncated": step.truncated & ~step.terminated,  # a capture on the last step ends it
        }
        for k in self.FIELDS:
            self.data[k][self.pos] = items[k].detach().to(self.data[k].dtype).cpu()
        self.pos += 1

    def update(self, learn: Callable[[Any], dict[str, float]]) -> dict[str, float]:
        """{} until the rollout is full; then ``learn(self.data)`` once, and the rollout is
        cleared. Returns the losses."""
        if not self.full:
            return {}
        losses = learn(self.data)
        self.clear()
        return losses

    def clear(self) -> None:
        """Forget the held steps (the tensors are reused)."""
        self.pos = 0

    def state_dict(self) -> dict[str, Any]:
        """The held rows and the position."""
        n = self.pos
        return {
            "pos": n,
            "steps": self.steps,
            "num_envs": self.num_envs,
            **{k: self.data[k][:n].clone() for k in self.FIELDS},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict` (same T and E)."""
        if (int(state["steps"]), int(state["num_envs"])) != (self.steps, self.num_envs):
            raise ValueError(
                f"rollout of {state['steps']} steps x {state['num_envs']} envs in the "
                f"checkpoint, this learner's is {self.steps} x {self.num_envs}"
            )
        n = int(state["pos"])
        for k in self.FIELDS:
            self.data[k][:n] = state[k]
        self.pos = n
