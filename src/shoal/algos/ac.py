"""Actor-critic without attention (P2's ablation of MARL-MHSA).

Identical learner (actors, entropy-regularised updates, counterfactual baseline); only the
critic's context x_i changes: instead of attention, a plain MLP reads the concatenation of
the other agents' (observation, action) encodings, in agent order starting after i. So the
critic is tied to the number of agents it was built for.
"""

from __future__ import annotations

import torch

from shoal.algos.base import TeamSpec
from shoal.algos.mhsa import MARLMHSA, AttentionCritic
from shoal.algos.nets import mlp


class MLPCritic(AttentionCritic):
    """The attention critic with its attention replaced by an MLP over all other agents."""

    def __init__(self, spec: TeamSpec, hidden: int, heads: int) -> None:
        super().__init__(spec, hidden, heads)
        n_others = max(spec.n_agents - 1, 1)
        self.mix = mlp([n_others * hidden, hidden, hidden], out_act=True)
        del self.q_proj, self.k_proj, self.v_proj

    def others(self, s: torch.Tensor, e: torch.Tensor):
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
