"""Opponents as a mixture: a weighted pool of policies, one drawn per episode per env slot.

Every env slot plays one member for a whole episode; when the env resets a slot (the
``reset_envs`` hook of :meth:`shoal.env.core.PursuitEnv.set_policy`), the slot draws a new
member with probability proportional to its weight. Acting runs each member once on the
slots assigned to it (a loop over the few members, never over envs). The assignment and its
generator are saved with the env (``state_dict``), so resumed training is bitwise.

Prioritized draws (``prioritize()``, prioritized fictitious self-play as in AlphaStar): the
env reports every finished episode (``episode_end`` hook), the pool keeps a decaying count
of each member's wins against the learner, and draws member k with probability proportional
to ``weight_k * (win_rate_k + floor)``: the members the learner loses to are played more
often, the ones it beats are still played (``floor``) so it does not forget them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

Policy = Callable[[torch.Tensor], torch.Tensor]


class MixturePolicy:
    """A pool of policies for one team, drawn per episode per env slot.

    members: the policies (observations [E', n, D] -> actions for any subset E' of the envs);
    weights: their probabilities (normalised here); names: labels for logs;
    generator: the draws' RNG (give the env's ``policy_gens[team]`` so ``reset(seed)``
    reseeds it).
    """

    def __init__(
        self,
        members: Sequence[Policy],
        weights: Sequence[float],
        names: Sequence[str],
        generator: torch.Generator | None = None,
        team: str = "evader",
    ) -> None:
        if not members or len(members) != len(weights) or len(names) != len(members):
            raise ValueError("a mixture needs as many weights and names as members (>= 1)")
        w = torch.tensor([float(x) for x in weights], dtype=torch.float64)
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
            raise ValueError(f"mixture weights must be finite, >= 0 and not all 0, got {weights}")
        self.members = list(members)
        self.names = list(names)
        self.base = (w / w.sum()).float()
        self.probs = self.base.clone()
        self.generator = generator
        self.team = team  # whose policies these are: a member wins on capture iff "pursuer"
        self.prioritized = False
        self.decay, self.floor = 1.0, 0.0
        self.wins = torch.zeros(len(self.members), dtype=torch.float64)  # decayed counts
        self.games = torch.zeros(len(self.members), dtype=torch.float64)
        self.assignment: torch.Tensor | None = None  # [E] long: each slot's member
        self.__name__ = (
            "mixture("
            + ", ".join(
                f"{n}: {p:.2f}" for n, p in zip(self.names, self.probs.tolist(), strict=True)
            )
            + ")"
        )

    def prioritize(self, decay: float = 0.999, floor: float = 0.1) -> None:
        """Draw members in proportion to weight * (their win rate against the learner + floor).

        decay: per reported batch of finished episodes, the factor on the old counts (0.999:
        about the last 1000 batched steps count); floor: the priority of a member that never
        wins (> 0 keeps every member in play). Win rates start at 1/2 (a prior of one game).
        """
        if not 0.0 < decay <= 1.0 or not floor > 0.0:
            raise ValueError(
                f"prioritized pool: need 0 < decay <= 1 and floor > 0, got {decay}, {floor}"
            )
        self.prioritized, self.decay, self.floor = True, float(decay), float(floor)

    def win_rates(self) -> torch.Tensor:
        """[K] each member's decayed win rate against the learner (1/2 before any game)."""
        return (self.wins + 0.5) / (self.games + 1.0)

    def episode_end(self, done: torch.Tensor, captured: torch.Tensor) -> None:
        """Count the finished episodes (done, captured: [E] bool) of each slot's member and,
        when prioritized, update the draw probabilities. Called by the env before it resets
        the finished slots (so before :meth:`reset_envs` draws their next members)."""
        if not self.prioritized or self.assignment is None:
            return
        done = done.cpu()
        if not bool(done.any()):
            return
        won = captured.cpu() if self.team == "pursuer" else ~captured.cpu()
        k = self.assignment[done]
        K = len(self.members)
        self.games.mul_(self.decay).add_(torch.bincount(k, minlength=K).double())
        self.wins.mul_(self.decay).add_(torch.bincount(k, weights=won[done].double(), minlength=K))
        p = self.base.double() * (self.win_rates() + self.floor)
        self.probs = (p / p.sum()).float()

    def _draw(self, n: int) -> torch.Tensor:
        return torch.multinomial(self.probs, n, replacement=True, generator=self.generator)

    def reset_envs(self, mask: torch.Tensor) -> None:
        """Draw a member for every env slot that starts a new episode (mask [E] bool)."""
        mask = mask.cpu()
        if self.assignment is None or self.assignment.shape[0] != mask.shape[0]:
            self.assignment = self._draw(mask.shape[0])
            return
        n = int(mask.sum())
        if n:
            self.assignment[mask] = self._draw(n)

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [E, n, D] -> actions, each slot's from its member."""
        E = obs.shape[0]
        if self.assignment is None or self.assignment.shape[0] != E:
            self.reset_envs(torch.ones(E, dtype=torch.bool))
        assert self.assignment is not None
        out: torch.Tensor | None = None
        for k, member in enumerate(self.members):
            idx = (self.assignment == k).nonzero().view(-1).to(obs.device)
            if idx.numel() == 0:
                continue
            act = member(obs.index_select(0, idx))
            if out is None:
                out = act.new_zeros((E, *act.shape[1:]))
            out.index_copy_(0, idx, act)
        assert out is not None
        return out

    def counts(self) -> dict[str, int]:
        """How many env slots play each member now."""
        if self.assignment is None:
            return dict.fromkeys(self.names, 0)
        c = torch.bincount(self.assignment, minlength=len(self.members)).tolist()
        return dict(zip(self.names, c, strict=True))

    def state_dict(self) -> dict[str, Any]:
        """The current assignment and the win counts (the generator belongs to the env)."""
        return {
            "assignment": None if self.assignment is None else self.assignment.clone(),
            "wins": self.wins.clone(),
            "games": self.games.clone(),
            "probs": self.probs.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict`."""
        a = state["assignment"]
        self.assignment = None if a is None else a.clone()
        if "wins" in state:  # checkpoints before prioritized pools have none
            self.wins, self.games = state["wins"].clone(), state["games"].clone()
            self.probs = state["probs"].clone()
