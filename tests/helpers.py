"""Small shared test helpers (importable from any test folder: pytest's pythonpath has tests/)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TeamStub:
    """The plain fields of a :class:`shoal.env.core.Team` that learners read, for unit tests
    with made-up sizes (a real Team also carries the motion model and limits)."""

    n_agents: int
    obs_dim: int
    state_dim: int
    obs_kind: str
    n_slots: int
    discrete: bool
    n_actions: int
    name: str = "pursuer"

    @property
    def action_shape(self) -> tuple[int, ...]:
        return () if self.discrete else (self.n_actions,)

    @property
    def agents(self) -> slice:
        return slice(0, self.n_agents)
