"""MARL-MHSA (P2): soft actor-critic with a multi-head self-attention centralized critic.

Centralized training, decentralized execution. Every pursuer's actor sees only its own
local observation (mean embedding over visible teammates). The critic, used only in training,
scores agent i's action by letting i's observation encoding attend over the other agents'
(observation, action) encodings:

    s_i = enc(o_i)                       # observation-only encoding (the query side)
    e_j = g(enc(o_j), a_j)               # observation-action encoding of agent j
    per head h: alpha_ij = softmax_{j != i}(q_h(s_i) . k_h(e_j) / sqrt(d))
                x_i^h    = sum_{j != i} alpha_ij v_h(e_j)
    Q_i(o, a) = f(s_i, [x_i^1 .. x_i^H])[a_i]    (discrete: one value per own action)

Encoders and heads are shared by all agents, so one critic serves any number of pursuers.
The critic loss adds ``attn_reg`` x mean(logit^2) (attention-logit regularisation).

Actor update (entropy-regularised, with the counterfactual baseline), a_-i ~ pi:
    discrete:   b_i = sum_a pi(a | o_i) Q_i(o, (a, a_-i)), exact from the all-action head;
                loss = sum_a pi(a | o_i) (alpha log pi(a | o_i) - (Q_i(o, (a, a_-i)) - b_i))
                (the expectation over the own action taken exactly: lowest variance)
    continuous: b_i = mean_k Q_i(o, (a_k, a_-i)), a_k ~ pi(. | o_i), a sampled estimate;
                loss = E[ log pi(a_i | o_i) (alpha log pi(a_i | o_i) - (Q_i(o, a) - b_i)) ]
                with the bracket held fixed (score-function gradient)

Critic target: y_i = c r_i + gamma (1 - done) (Q'_i(o', a') - alpha log pi'(a'_i | o'_i)),
a' ~ pi' (target actor), c = ``reward_scale``; done is 1 only on capture (a time-out
bootstraps from the episode's final observation). Critic loss:
    L_c = mean_{b, i} (Q_i(o, a) - y_i)^2 + attn_reg * mean(attention logits^2)
Target networks follow by soft updates (tau). Data: off-policy replay (:class:`Replay`),
random actions for the first ``warmup_steps`` transitions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn
from torch.nn import functional as F

from shoal.algos.base import Capabilities, ReplayLearner, attach_networks
from shoal.algos.buffers import Batch, Replay, ReplaySettings
from shoal.algos.nets import gradient_step, one_hot_or_value, soft_update
from shoal.config import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, UNIT, Range
from shoal.env.core import Team
from shoal.policies.actors import Actor, ObsEncoder, mlp


def attention(
    query: torch.Tensor, keys: torch.Tensor, values: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Multi-head attention over the *other* agents.

    query [B, N, H, d], keys/values [B, N, H, d] -> (out [B, N, H, d], weights [B, H, N, N],
    logits [B, H, N, N]). weights[b, h, i, j] is agent i's attention on agent j; the diagonal
    is excluded (weight 0, logit 0) and each row sums to 1 when N > 1 (all zeros when N = 1).
    """
    out, w, logits, compact = attend(query, keys, values)
    return (out, _full_matrix(w), _full_matrix(logits)) if compact else (out, w, logits)


def attend(
    query: torch.Tensor, keys: torch.Tensor, values: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool]:
    """:func:`attention` in the cheaper layout for the team's size: (out, weights, logits,
    compact). ``compact`` (1 < N <= ``SMALL_TEAM``): weights and logits in
    :func:`attend_others`' [B, N, H, N - 1] layout; otherwise the square [B, H, N, N] with a
    zero diagonal (logits too, for N > 1). Either way the sum of the logits' squares is the
    same."""
    B, N, H, d = query.shape
    if 1 < N <= SMALL_TEAM:
        return (*attend_others(query, keys, values), True)
    q = query.permute(0, 2, 1, 3)  # [B, H, N, d]
    k = keys.permute(0, 2, 1, 3)
    v = values.permute(0, 2, 1, 3)
    logits = q @ k.transpose(-1, -2) / math.sqrt(d)  # [B, H, N, N]
    if N == 1:
        w = torch.zeros_like(logits)
        return torch.zeros_like(query), w, logits, False
    eye = torch.eye(N, dtype=torch.bool, device=query.device)
    w = torch.softmax(logits.masked_fill(eye, float("-inf")), dim=-1)
    out = (w @ v).permute(0, 2, 1, 3)  # [B, N, H, d]
    return out, w, logits.masked_fill(eye, 0.0), False


# Up to this many agents the attention runs agent offset by agent offset (N - 1 element-wise
# products of [B, N, H, d]) instead of as batched matmuls: B * H products of [N, d] x [d, N]
# are tiny matmuls, each paying a kernel call (3 agents: 2048 bmm calls of 3 x 16 x 3).
SMALL_TEAM = 8


def attend_others(
    query: torch.Tensor, keys: torch.Tensor, values: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`attention` for small N (1 < N <= ``SMALL_TEAM``), in the compact "others" layout.

    query, keys, values [B, N, H, d] -> (out [B, N, H, d], weights [B, N, H, N - 1], logits
    [B, N, H, N - 1]); column r - 1 is agent i's attention on agent (i + r) mod N, r = 1 ..
    N - 1, so the self-pairs of the square layout are never computed. The same maths as the
    masked square form, summed in another order (for N = 3 every sum has two terms, so the
    results are bitwise those of the square form).
    """
    N, d = query.shape[1], query.shape[-1]
    keys_at = [torch.roll(keys, -r, 1) for r in range(1, N)]  # [B, N, H, d]: agent (i + r) % N
    values_at = [torch.roll(values, -r, 1) for r in range(1, N)]
    logits = torch.stack([(query * k).sum(-1) for k in keys_at], -1) / math.sqrt(d)
    w = torch.softmax(logits, dim=-1)  # [B, N, H, N - 1]
    out = w[..., 0:1] * values_at[0]
    for r in range(1, N - 1):
        out = out + w[..., r : r + 1] * values_at[r]
    return out, w, logits


def _full_matrix(others: torch.Tensor) -> torch.Tensor:
    """[B, N, H, N - 1] in :func:`attend_others`' layout -> [B, H, N, N], zero diagonal."""
    B, N, H, _ = others.shape
    i = torch.arange(N, device=others.device)
    cols = (i[:, None] + torch.arange(1, N, device=others.device)) % N  # [N, N - 1]
    full = others.new_zeros(B, N, H, N)
    full.scatter_(-1, cols[None, :, None, :].expand(B, N, H, N - 1), others)
    return full.permute(0, 2, 1, 3)


def encoders(critic: nn.Module, spec: Team, hidden: int, heads: int) -> None:
    """Give an attention critic (ours or P2's) what both start from: its action size, the
    observation encoder ``enc`` and the observation-action encoder ``sa`` (v_i, [.., hidden])."""
    if hidden % heads:
        raise ValueError(f"hidden ({hidden}) must be divisible by heads ({heads})")
    critic.n_actions = spec.n_actions
    critic.discrete = spec.discrete
    critic.heads = heads
    critic.enc = ObsEncoder(spec.obs_kind, spec.obs_dim, spec.n_slots, hidden)
    critic.sa = mlp([hidden + spec.n_actions, hidden], out_act=True)


class AttentionCritic(nn.Module):
    """Shared attention critic: Q for every agent at once, [B, N] (or [B, N, A])."""

    def __init__(self, spec: Team, hidden: int, heads: int) -> None:
        super().__init__()
        encoders(self, spec, hidden, heads)
        self.build_context(spec, hidden)
        out = spec.n_actions if spec.discrete else 1
        extra = 0 if spec.discrete else spec.n_actions
        self.head = mlp([2 * hidden + extra, hidden, out])
        self._weights: tuple[torch.Tensor, bool] | None = None  # (weights, compact layout)

    @property
    def last_weights(self) -> torch.Tensor | None:
        """The attention weights of the last forward pass, [B, H, N, N] (row i: agent i's
        weights on the others, zero diagonal), or None before the first."""
        if self._weights is None:
            return None
        w, compact = self._weights
        return _full_matrix(w) if compact else w

    def build_context(self, spec: Team, hidden: int) -> None:
        """The layers that give agent i its context from the others: H-head attention."""
        self.q_proj = nn.Linear(hidden, hidden, bias=False)
        self.k_proj = nn.Linear(hidden, hidden, bias=False)
        self.v_proj = nn.Sequential(nn.Linear(hidden, hidden), nn.LeakyReLU())

    def others(self, s: torch.Tensor, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Context x_i from the other agents: s, e [B, N, h] -> (x [B, N, h], reg scalar)."""
        B, N, h = s.shape
        H, d = self.heads, h // self.heads
        q = self.q_proj(s).reshape(B, N, H, d)
        k = self.k_proj(e).reshape(B, N, H, d)
        v = self.v_proj(e).reshape(B, N, H, d)
        out, w, logits, compact = attend(q, k, v)
        self._weights = (w.detach(), compact)  # squared up on demand (last_weights)
        # the mean over the square [B, H, N, N] of logits^2, self-pairs counted as 0
        reg = (logits**2).sum() / (B * H * N * N) if N > 1 else logits.sum() * 0
        return out.reshape(B, N, h), reg

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """obs [B, N, D], actions [B, N] or [B, N, A] ->
        (Q of the taken actions [B, N], all-action Q [B, N, A] or None, regulariser)."""
        s = self.enc(obs)
        a_in = one_hot_or_value(actions, self.n_actions, self.discrete)
        e = self.sa(torch.cat([s, a_in], -1))
        x, reg = self.others(s, e)
        if self.discrete:
            q_all = self.head(torch.cat([s, x], -1))
            return q_all.gather(-1, actions.long()[..., None]).squeeze(-1), q_all, reg
        q = self.head(torch.cat([s, x, a_in], -1)).squeeze(-1)
        return q, None, reg

    def q_with_own_actions(
        self, obs: torch.Tensor, actions: torch.Tensor, own: torch.Tensor
    ) -> torch.Tensor:
        """Continuous: Q_i(o, (own_i, a_-i)) for own [K, B, N, A] -> [K, B, N]."""
        s = self.enc(obs)
        a_in = one_hot_or_value(actions, self.n_actions, self.discrete)
        x, _ = self.others(s, self.sa(torch.cat([s, a_in], -1)))
        K = own.shape[0]
        feats = torch.cat([s.expand(K, *s.shape), x.expand(K, *x.shape), own], -1)
        return self.head(feats).squeeze(-1)


@dataclass(frozen=True)
class AttentionSettings(ReplaySettings):
    """The hyper-parameters both attention learners (``mhsa`` and ``mhsa-p2``) take, with the
    replay settings of :class:`ReplaySettings`."""

    RANGES: ClassVar[dict[str, Range]] = {
        "hidden": AT_LEAST_ONE,
        "heads": AT_LEAST_ONE,
        "attn_reg": NON_NEGATIVE,
        "gamma": UNIT,
        "tau": Range(0.0, 1.0, lo_open=True),
        "lr_actor": POSITIVE,
        "lr_critic": POSITIVE,
        "grad_clip": POSITIVE,
        "reward_scale": POSITIVE,
    }

    hidden: int = 64
    heads: int = 4
    attn_reg: float = 1e-3  # lambda: the attention regulariser's weight
    gamma: float = 0.95
    tau: float = 0.01
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    grad_clip: float = 10.0
    reward_scale: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")


class MARLMHSA(ReplayLearner):
    """MARL-MHSA learner for one team (parameters shared across its agents)."""

    name = "mhsa"
    capabilities = Capabilities(discrete=True, continuous=True, on_policy=False)
    critic_cls = AttentionCritic

    @dataclass(frozen=True)
    class Config(AttentionSettings):
        """Hyper-parameters (those of :class:`AttentionSettings` and the entropy term's)."""

        RANGES: ClassVar[dict[str, Range]] = {
            "alpha": NON_NEGATIVE,
            "baseline_samples": AT_LEAST_ONE,
        }

        alpha: float = 0.02  # entropy temperature
        baseline_samples: int = 8  # continuous actions: samples of the sampled baseline

    def __init__(self, team: Team, cfg: Config, seed: int = 0, num_envs: int = 1) -> None:
        self.spec = team
        self.cfg = cfg
        torch.manual_seed(seed)  # parameter initialisation only
        actor = Actor(
            team.obs_kind, team.obs_dim, team.n_slots, cfg.hidden, team.n_actions, team.discrete
        )
        attach_networks(self, actor, self._make_critic(), cfg.lr_actor, cfg.lr_critic, seed)
        self.replay = Replay(cfg, team, seed)

    def _make_critic(self) -> nn.Module:
        return self.critic_cls(self.spec, self.cfg.hidden, self.cfg.heads)

    # -- acting -------------------------------------------------------------------------------

    def explore(self, obs: torch.Tensor) -> torch.Tensor:
        """A sample of the stochastic actor for obs [E, n, D]."""
        return self.actor.sample(obs, self.gen)[0]

    # -- learning -----------------------------------------------------------------------------

    def critic_target(self, batch: Batch) -> torch.Tensor:
        """y [B, N] = r + gamma (1 - done) (Q'(o', a') - alpha log pi'(a' | o'))."""
        c = self.cfg
        with torch.no_grad():
            a_next, logp_next, _, _ = self.target_actor.sample(batch.next_obs, self.gen)
            q_next, _, _ = self.target_critic(batch.next_obs, a_next)
            soft = q_next - c.alpha * logp_next
            return c.reward_scale * batch.rewards + c.gamma * (1 - batch.done[:, None]) * soft

    def baseline_advantage(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Counterfactual advantage A_i = Q_i(o, a) - b_i [B, N] (no gradient)."""
        with torch.no_grad():
            q, q_all, _ = self.critic(obs, actions)
            if self.spec.discrete:
                probs = F.softmax(self.actor(obs), -1)
                baseline = (probs * q_all).sum(-1)
            else:
                K = self.cfg.baseline_samples
                own, _, _, _ = self.actor.sample(obs.expand(K, *obs.shape), self.gen)
                baseline = self.critic.q_with_own_actions(obs, actions, own).mean(0)
        return q - baseline

    def learn(self, batch: Batch) -> dict[str, float]:
        """One critic and one actor step on ``batch``; soft target updates. Returns losses."""
        c = self.cfg
        y = self.critic_target(batch)
        q, _, reg = self.critic(batch.obs, batch.actions)
        critic_loss = F.mse_loss(q, y) + c.attn_reg * reg
        gradient_step(
            self.critic_opt, critic_loss, self.critic.parameters(), c.grad_clip, foreach=True
        )

        # actor: every agent's action resampled from the current policies
        out = self.actor(batch.obs)
        a, logp, probs, logp_all = self.actor.sample_from_output(out, self.gen)
        if self.spec.discrete:
            # all-actions form: the expectation over a_i ~ pi(. | o_i) is taken exactly, with
            # the counterfactual advantage Q_i(o, (a, a_-i)) - b_i for every own action a
            with torch.no_grad():
                _, q_all, _ = self.critic(batch.obs, a)
            logits = out
            baseline = (probs * q_all).sum(-1, keepdim=True).detach()
            adv_all = q_all - baseline
            actor_loss = (probs * (c.alpha * logp_all - adv_all)).sum(-1).mean()
            actor_loss = actor_loss + 1e-3 * (logits**2).mean()
            logp = (probs * logp_all).sum(-1)  # -entropy, for logging
        else:
            actor_loss, logp = self.continuous_actor_loss(batch.obs, out, a.detach())
        return self.finish_update(critic_loss, actor_loss, q, logp, attn_reg=reg.item())

    def continuous_actor_loss(
        self, obs: torch.Tensor, out: torch.Tensor, a: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(the score-function actor loss, log pi [B, n]) for continuous actions ``a``
        [B, n, A] sampled from the actors' output ``out`` [B, n, 2A] on ``obs``:
        mean(log pi(a_i | o_i) * (alpha log pi - (Q_i - b_i))), the bracket held fixed and
        log pi differentiated at the sampled action (the score, not the reparameterised
        sample's path)."""
        logp, _ = self.actor.log_prob_from_output(out, a)
        adv = self.baseline_advantage(obs, a)
        return (logp * (self.cfg.alpha * logp - adv).detach()).mean(), logp

    def finish_update(
        self,
        critic_loss: torch.Tensor,
        actor_loss: torch.Tensor,
        q: torch.Tensor,
        logp: torch.Tensor,
        **extra: float,
    ) -> dict[str, float]:
        """The actor's step on ``actor_loss``, the soft target updates and the update's
        losses (``q`` [B, N] the critic's values, ``logp`` the actions' log-probabilities)."""
        c = self.cfg
        gradient_step(
            self.actor_opt, actor_loss, self.actor.parameters(), c.grad_clip, foreach=True
        )
        soft_update(self.target_critic, self.critic, c.tau)
        soft_update(self.target_actor, self.actor, c.tau)
        self.updates += 1
        return {
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "q_mean": q.mean().item(),
            "entropy": -logp.mean().item(),
            **extra,
        }
