"""Actor-critic without attention (P2's ablation of MARL-MHSA).

Identical learner (actors, entropy-regularised updates, counterfactual baseline, replay); only
the critic's context x_i changes: instead of attention, a plain MLP reads the concatenation
of the other agents' (observation, action) encodings, in agent order starting after i. So the
critic is tied to the number of agents it was built for.
"""

from __future__ import annotations

import torch

from shoal.algos.mhsa import MARLMHSA, AttentionCritic
from shoal.env.core import Team
from shoal.policies.actors import mlp


class MLPCritic(AttentionCritic):
    """The attention critic with an MLP over all other agents as its context."""

    def build_context(self, spec: Team, hidden: int) -> None:
        """An MLP over the N-1 other agents' encodings, concatenated."""
        n_others = max(spec.n_agents - 1, 1)
        self.mix = mlp([n_others * hidden, hidden, hidden], out_act=True)

    def others(self, s: torch.Tensor, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Context x_i from the others: s, e [B, N, h] -> (x [B, N, h], zero regulariser)."""
        B, N, h = s.shape
        if N == 1:
            return torch.zeros_like(s), s.sum() * 0
        # row i holds agents i+1, ..., i+N-1 (mod N): a fixed order relative to i
        idx = (torch.arange(N)[:, None] + torch.arange(1, N)[None]) % N  # [N, N-1]
        ctx = e[:, idx].reshape(B, N, (N - 1) * h)
        return self.mix(ctx), s.sum() * 0


class ActorCritic(MARLMHSA):
    """MARL-MHSA's learner with :class:`MLPCritic` (no attention)."""

    name = "ac"
    critic_cls = MLPCritic
