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

Learned members with the same network (:class:`~shoal.policies.learned.LearnedPolicy` of one
actor architecture) act together: their weights are stacked (``torch.func.stack_module_state``)
and one vmapped forward gives every such member's actions on every env slot, of which each
slot keeps its own member's (:class:`StackedActors`). Fourteen learned pool members then cost
one call per step instead of fourteen, on scenarios of the members' own action encoding (the
flagship's discrete one); grid members playing a continuous scenario act one by one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn
from torch.func import functional_call, stack_module_state

Policy = Callable[[torch.Tensor], torch.Tensor]


class StackedActors:
    """K actors of one architecture evaluated in one vmapped call.

    ``actors``: K modules with the same ``actor_record`` (class and kwargs) and a ``mode``
    method. ``__call__(obs [E, n, D]) -> [K, E, n]`` (or ``[K, E, n, A]``): every actor's most
    likely action on every env. The weights are a stacked copy taken here (the members are
    frozen opponents; rebuild the stack if one of them changes).
    """

    def __init__(self, actors: Sequence[nn.Module]) -> None:
        if not actors:
            raise ValueError("StackedActors needs at least one actor")
        self.params, self.buffers = stack_module_state(list(actors))
        for t in [*self.params.values(), *self.buffers.values()]:
            t.requires_grad_(False)
        self.base = actors[0]
        self.k = len(actors)

    def _mode(self, params: dict, buffers: dict, obs: torch.Tensor) -> torch.Tensor:
        return functional_call(self.base, (params, buffers), (obs,), strict=True, tie_weights=False)

    @torch.no_grad()
    def act_grouped(
        self, obs: torch.Tensor, assignment: torch.Tensor, members: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each env its own actor's action, in one call: obs [E, n, D], assignment [E] (a
        member index per env), ``members`` the member index of each stacked actor ->
        (env indices [E'] whose member is stacked here, their actions [E', ...]).

        The envs are grouped by actor into a padded [K, M, n, D] batch (M: the largest
        group), so the work is K x M rows, not K x E."""
        dev = obs.device
        lookup = torch.full((int(max(members)) + 1,), -1, dtype=torch.long, device=dev)
        lookup[torch.as_tensor(list(members), device=dev)] = torch.arange(self.k, device=dev)
        slot = lookup[assignment.clamp(max=lookup.numel() - 1)]
        slot = torch.where(assignment < lookup.numel(), slot, -1)  # [E]: stack position or -1
        idx = (slot >= 0).nonzero().view(-1)
        if idx.numel() == 0:
            return idx, obs.new_zeros(0)
        k = slot.index_select(0, idx)
        counts = torch.bincount(k, minlength=self.k)
        order = torch.argsort(k, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(order)
        rank[order] = torch.arange(order.numel(), device=dev) - starts[k[order]]
        pad = torch.zeros(self.k, int(counts.max()), dtype=torch.long, device=dev)
        pad[k, rank] = idx
        every = self(obs[pad], stacked=True)  # [K, M, ...]
        return idx, every[k, rank]

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor, stacked: bool = False) -> torch.Tensor:
        """obs [E, n, D] -> actions of every actor [K, E, ...]; with ``stacked``, obs
        [K, E, n, D] gives actor k the rows obs[k]."""
        in_dims = (0, 0, 0 if stacked else None)
        out = torch.vmap(self._mode, in_dims=in_dims)(self.params, self.buffers, obs)
        return self.base.mode_from_output(out)


def _stack_key(member: Any) -> str | None:
    """A grouping key for members that can share a stacked forward (None: acts alone)."""
    actor = getattr(member, "actor", None)
    if actor is None or getattr(member, "grid", None) is not None:
        return None
    spec = getattr(actor, "spec", None)
    if not callable(spec) or type(actor).__name__ != "Actor":
        return None
    return repr(sorted(spec().items()))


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
        self.raw = w
        self.fixed: dict[int, float] = {}  # members drawn with a fixed probability (add_member)
        self.base = (w / w.sum()).float()
        self.probs = self.base.clone()
        self.generator = generator
        self.team = team  # whose policies these are: a member wins on capture iff "pursuer"
        self.prioritized = False
        self.decay, self.floor = 1.0, 0.0
        self.wins = torch.zeros(len(self.members), dtype=torch.float64)  # decayed counts
        self.games = torch.zeros(len(self.members), dtype=torch.float64)
        self.assignment: torch.Tensor | None = None  # [E] long: each slot's member
        self.groups = self._group(self.members)
        self._name()

    def _name(self) -> None:
        self.__name__ = (
            "mixture("
            + ", ".join(
                f"{n}: {p:.2f}" for n, p in zip(self.names, self.probs.tolist(), strict=True)
            )
            + ")"
        )

    def add_member(self, policy: Policy, share: float, name: str) -> int:
        """Add a member that acts alone (never stacked: it may change while it plays, as a
        live learner does) and is drawn with the fixed probability ``share`` (0 < share < 1),
        whatever the prioritized draws give the others (they share the rest in their
        proportions); returns its index. Add members before the env first resets, so that
        every slot's first draw knows them."""
        if not (math.isfinite(share) and 0.0 < share < 1.0):
            raise ValueError(f"mixture member {name!r}: share must lie in (0, 1), got {share}")
        if sum(self.fixed.values()) + share >= 1.0:
            raise ValueError(f"mixture member {name!r}: the fixed shares would reach 1")
        self.members.append(policy)
        self.names.append(str(name))
        k = len(self.members) - 1
        self.fixed[k] = float(share)
        self.raw = torch.cat([self.raw, torch.zeros(1, dtype=torch.float64)])
        self.wins = torch.cat([self.wins, self.wins.new_zeros(1)])
        self.games = torch.cat([self.games, self.games.new_zeros(1)])
        self.base = self._with_fixed(self.raw)
        p = self.raw * ((self.win_rates() + self.floor) if self.prioritized else 1.0)
        self.probs = self._with_fixed(p)
        self.groups.append(([k], None))
        self._name()
        return k

    def _with_fixed(self, priorities: torch.Tensor) -> torch.Tensor:
        """Draw probabilities [K] float32: the fixed members' shares, the rest in proportion
        to ``priorities`` (float64; the fixed members' entries are ignored)."""
        p = priorities.double().clone()
        idx = torch.tensor(list(self.fixed), dtype=torch.long)
        share = torch.tensor(list(self.fixed.values()), dtype=torch.float64)
        p[idx] = 0.0
        p = p / p.sum() * (1.0 - float(share.sum()))
        p[idx] = share
        return p.float()

    @staticmethod
    def _group(members: Sequence[Policy]) -> list[tuple[list[int], StackedActors | None]]:
        """Members that act together: (indices, stacked actors) per learned architecture with
        two or more members, ([k], None) for every other member."""
        by_key: dict[str, list[int]] = {}
        groups: list[tuple[list[int], StackedActors | None]] = []
        for k, m in enumerate(members):
            key = _stack_key(m)
            if key is None:
                groups.append(([k], None))
            else:
                by_key.setdefault(key, []).append(k)
        for idx in by_key.values():
            if len(idx) == 1:
                groups.append((idx, None))
            else:
                groups.append((idx, StackedActors([members[k].actor for k in idx])))
        return groups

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
        """Count the finished episodes (done, captured: [E] bool) of each slot's member (every
        pool: :meth:`win_rates` reports them; undecayed unless prioritized) and, when
        prioritized, update the draw probabilities. Called by the env before it resets the
        finished slots (so before :meth:`reset_envs` draws their next members)."""
        if self.assignment is None:
            return
        done = done.cpu()
        if not bool(done.any()):
            return
        won = captured.cpu() if self.team == "pursuer" else ~captured.cpu()
        k = self.assignment[done]
        K = len(self.members)
        self.games.mul_(self.decay).add_(torch.bincount(k, minlength=K).double())
        self.wins.mul_(self.decay).add_(torch.bincount(k, weights=won[done].double(), minlength=K))
        if not self.prioritized:
            return  # uniform draws: the counts are a report only
        p = self.base.double() * (self.win_rates() + self.floor)
        self.probs = self._with_fixed(p) if self.fixed else (p / p.sum()).float()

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
        """obs [E, n, D] -> actions, each slot's from its member (a stacked group of learned
        members acts in one call on its slots, see :class:`StackedActors`)."""
        E = obs.shape[0]
        if self.assignment is None or self.assignment.shape[0] != E:
            self.reset_envs(torch.ones(E, dtype=torch.bool))
        assert self.assignment is not None
        assignment = self.assignment.to(obs.device)
        out: torch.Tensor | None = None
        for members, stack in self.groups:
            if stack is None:
                idx = (assignment == members[0]).nonzero().view(-1)
                if idx.numel() == 0:
                    continue
                act = self.members[members[0]](obs.index_select(0, idx))
            else:
                idx, act = stack.act_grouped(obs, assignment, members)
                if idx.numel() == 0:
                    continue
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
