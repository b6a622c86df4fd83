"""Replay buffer shared by the off-policy learners; batched over envs and agents.

Transitions hold one team's view: obs [P, D], actions [P] (discrete) or [P, A], rewards [P],
next_obs [P, D], global state and next state [S], and ``done`` = terminated (truncation
bootstraps, so it is not stored as done).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Batch:
    obs: torch.Tensor  # [B, P, D]
    state: torch.Tensor  # [B, S]
    actions: torch.Tensor  # [B, P] long or [B, P, A] float
    rewards: torch.Tensor  # [B, P]
    next_obs: torch.Tensor  # [B, P, D]
    next_state: torch.Tensor  # [B, S]
    done: torch.Tensor  # [B] float, 1 where the episode terminated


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
        self.capacity = capacity
        P = n_agents
        self.data = {
            "obs": torch.zeros(capacity, P, obs_dim),
            "state": torch.zeros(capacity, state_dim),
            "actions": torch.zeros(
                capacity, P, *action_shape, dtype=torch.long if discrete else torch.float32
            ),
            "rewards": torch.zeros(capacity, P),
            "next_obs": torch.zeros(capacity, P, obs_dim),
            "next_state": torch.zeros(capacity, state_dim),
            "done": torch.zeros(capacity),
        }
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **items: torch.Tensor) -> None:
        """Add E transitions; every item has leading dim E."""
        n = items["obs"].shape[0]
        idx = (self.pos + torch.arange(n)) % self.capacity
        for k in self.FIELDS:
            self.data[k][idx] = items[k].detach().to(self.data[k].dtype).cpu()
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return Batch(**{k: self.data[k][idx] for k in self.FIELDS})

    def state_dict(self) -> dict:
        n = self.size
        return {
            "pos": self.pos,
            "size": n,
            "capacity": self.capacity,
            **{k: self.data[k][:n].clone() for k in self.FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError("replay buffer capacity differs from the checkpoint's")
        n = int(state["size"])
        for k in self.FIELDS:
            self.data[k][:n] = state[k]
        self.pos, self.size = int(state["pos"]), n
