"""Opponents as a mixture: a weighted pool of policies, one drawn per episode per env slot.

Every env slot plays one member for a whole episode; when the env resets a slot (the
``reset_envs`` hook of :meth:`shoal.env.core.PursuitEnv.set_policy`), the slot draws a new
member with probability proportional to its weight. Acting runs each member once on the
slots assigned to it (a loop over the few members, never over envs). The assignment and its
generator are saved with the env (``state_dict``), so resumed training is bitwise.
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
    ) -> None:
        if not members or len(members) != len(weights) or len(names) != len(members):
            raise ValueError("a mixture needs as many weights and names as members (>= 1)")
        w = torch.tensor([float(x) for x in weights], dtype=torch.float64)
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
            raise ValueError(f"mixture weights must be finite, >= 0 and not all 0, got {weights}")
        self.members = list(members)
        self.names = list(names)
        self.probs = (w / w.sum()).float()
        self.generator = generator
        self.assignment: torch.Tensor | None = None  # [E] long: each slot's member
        self.__name__ = (
            "mixture("
            + ", ".join(
                f"{n}: {p:.2f}" for n, p in zip(self.names, self.probs.tolist(), strict=True)
            )
            + ")"
        )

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
        """The current assignment (the generator belongs to the env)."""
        return {"assignment": None if self.assignment is None else self.assignment.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict`."""
        a = state["assignment"]
        self.assignment = None if a is None else a.clone()
