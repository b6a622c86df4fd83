"""MARL-MHSA as P2 writes it (``mhsa-p2``): the attention critic and actor update read literally.

Beside :mod:`shoal.algos.mhsa` (the flagship's variant) so that both can be run and compared
on the same protocol; docs/learning.md ("MARL-MHSA: ours and P2's") lists every difference
and how each ambiguous symbol is read here.

Critic (shared by the team's agents; B transitions, N agents, H heads of width d = h / H):

    v_i = g(enc(o_i), a_i)                       # the joint observation-action encoding
    logit_ik^j = (K_j v_k) . (Q_j v_i)           # no 1/sqrt(d) scaling (P2 writes none)
    Reg(v_k)  = ||v_k||^2 / h                    # the squared norm of agent k's encoding
    alpha_ik^j = exp(logit_ik^j) / sum_{k' != i} exp(logit_ik'^j + lambda Reg(v_k'))
    x_i^j = sum_{k != i} alpha_ik^j V_j v_k
    Q_i(O, A) = w . [x_i^1, ..., x_i^H] + b      # one linear read-out of the concatenation

The query and the keys both come from joint encodings, the regulariser sits in the softmax's
denominator only (so with lambda > 0 the weights sum to less than 1), and the concatenated
head outputs are read out linearly (a scalar value needs one read-out; no hidden layer and
no skip of agent i's own encoding, so Q_i depends on a_i only through i's query).

Critic target (P2's algorithm): y_i = r_i + gamma (1 - done) Q'_i(O', A'), A' ~ pi' (the
target actors); done is 1 only on capture (time-outs bootstrap). Loss: mean (Q_i - y_i)^2.

Actor (P2's policy gradient, no entropy term, no baseline): every agent's action is sampled
from the current policies, A ~ pi, and

    loss = - mean_{b, i} log pi(a_i | o_i) * Q_i(O, A)      (Q_i held fixed)

Discrete and continuous actions alike (the continuous policy is the same tanh-squashed
Gaussian as the flagship's). Data: the off-policy replay of :class:`Replay`, random actions
for the first ``warmup_steps`` transitions. Target networks follow by soft updates (tau).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from shoal.algos.base import Capabilities
from shoal.algos.buffers import Batch
from shoal.algos.mhsa import MARLMHSA, AttentionSettings, encoders
from shoal.algos.nets import gradient_step, one_hot_or_value
from shoal.env.core import Team


def p2_attention(
    query: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, reg: torch.Tensor, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """P2's attention over the other agents.

    query, keys, values [B, N, H, d]; reg [B, N] (Reg(v_k) of every agent k); lam: lambda.
    Returns (out [B, N, H, d], weights [B, H, N, N]); weights[b, h, i, k] is alpha_ik^h, zero
    on the diagonal; a row sums to sum_k exp(l_k) / sum_k exp(l_k + lam reg_k) (1 when lam
    is 0). With N = 1 there are no others: all zeros.
    """
    B, N, H, d = query.shape
    if N == 1:
        return torch.zeros_like(query), query.new_zeros(B, H, 1, 1)
    logits = (query.unsqueeze(2) * keys.unsqueeze(1)).sum(-1).permute(0, 3, 1, 2)  # [B,H,N,N]
    eye = torch.eye(N, dtype=torch.bool, device=query.device)
    shifted = logits + lam * reg[:, None, None, :]  # the denominator's terms
    shifted = shifted.masked_fill(eye, float("-inf"))
    m = shifted.amax(-1, keepdim=True).detach()  # for stability only: cancels in the ratio
    num = torch.exp(logits.masked_fill(eye, float("-inf")) - m)
    w = num / torch.exp(shifted - m).sum(-1, keepdim=True)
    out = (w.permute(0, 2, 3, 1).unsqueeze(-1) * values.unsqueeze(1)).sum(2)  # [B, N, H, d]
    return out, w


class P2AttentionCritic(nn.Module):
    """P2's attention critic: Q_i(O, A) for every agent at once, [B, N]."""

    def __init__(self, spec: Team, hidden: int, heads: int, attn_reg: float) -> None:
        super().__init__()
        encoders(self, spec, hidden, heads)  # enc, and sa: v_i
        self.lam = attn_reg
        self.q_proj = nn.Linear(hidden, hidden, bias=False)  # Q_j for every head, stacked
        self.k_proj = nn.Linear(hidden, hidden, bias=False)  # K_j
        self.v_proj = nn.Linear(hidden, hidden, bias=False)  # V_j
        self.readout = nn.Linear(hidden, 1)  # the concatenated heads -> a scalar
        self.last_weights: torch.Tensor | None = None

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """obs [B, N, D], actions [B, N] (indices) or [B, N, A] -> Q [B, N]."""
        B, N, _ = obs.shape
        a_in = one_hot_or_value(actions, self.n_actions, self.discrete)
        v = self.sa(torch.cat([self.enc(obs), a_in], -1))  # [B, N, h]
        h = v.shape[-1]
        H, d = self.heads, h // self.heads
        reg = (v**2).sum(-1) / h  # Reg(v_k) [B, N]
        out, w = p2_attention(
            self.q_proj(v).reshape(B, N, H, d),
            self.k_proj(v).reshape(B, N, H, d),
            self.v_proj(v).reshape(B, N, H, d),
            reg,
            self.lam,
        )
        self.last_weights = w.detach()
        return self.readout(out.reshape(B, N, h)).squeeze(-1)


class MARLMHSAP2(MARLMHSA):
    """MARL-MHSA as written in P2, for one team (parameters shared across its agents).

    Acting, storing, the update schedule and checkpoints are the flagship learner's
    (:class:`~shoal.algos.mhsa.MARLMHSA`); the critic, its target and the actor update are
    P2's."""

    name = "mhsa-p2"
    capabilities = Capabilities(discrete=True, continuous=True, on_policy=False)

    @dataclass(frozen=True)
    class Config(AttentionSettings):
        """Hyper-parameters (:class:`~shoal.algos.mhsa.AttentionSettings`; no entropy term,
        and ``attn_reg`` is lambda inside the softmax's denominator)."""

    def _make_critic(self) -> nn.Module:
        return P2AttentionCritic(self.spec, self.cfg.hidden, self.cfg.heads, self.cfg.attn_reg)

    def critic_target(self, batch: Batch) -> torch.Tensor:
        """y [B, N] = c r + gamma (1 - done) Q'(o', a'), a' ~ pi' (no entropy term)."""
        c = self.cfg
        with torch.no_grad():
            a_next = self.target_actor.sample(batch.next_obs, self.gen)[0]
            q_next = self.target_critic(batch.next_obs, a_next)
            return c.reward_scale * batch.rewards + c.gamma * (1 - batch.done[:, None]) * q_next

    def learn(self, batch: Batch) -> dict[str, float]:
        """One critic and one actor step on ``batch``; soft target updates. Returns losses."""
        c = self.cfg
        y = self.critic_target(batch)
        q = self.critic(batch.obs, batch.actions)
        critic_loss = F.mse_loss(q, y)
        gradient_step(
            self.critic_opt, critic_loss, self.critic.parameters(), c.grad_clip, foreach=True
        )

        out = self.actor(batch.obs)
        a, logp, _, _ = self.actor.sample_from_output(out, self.gen)
        if not self.actor.discrete:  # the score at the sampled action, not the sample's path
            logp, _ = self.actor.log_prob_from_output(out, a.detach())
        with torch.no_grad():
            q_pi = self.critic(batch.obs, a.detach())
        actor_loss = -(logp * q_pi).mean()
        return self.finish_update(critic_loss, actor_loss, q, logp)
