"""MADDPG (P1): deterministic per-agent actors, one centralized critic per agent.

Centralized training, decentralized execution, after Lowe et al. (2017). Agent i has its own
deterministic actor mu_i(o_i), which sees only its own observation, and its own critic
Q_i(s, a_1..a_N) on the global state s and every agent's action (training only). Both are
stacks of N independent MLPs evaluated in one batched matmul (:class:`BatchedMLP`), so nothing
loops over agents or envs.

Critic (per agent i, on a replay batch; s' / o' the next state / observations):

    y_i = c r_i + gamma (1 - done) Q'_i(s', mu'_1(o'_1), .., mu'_N(o'_N))     (c = reward_scale)
    L_c = mean_b sum_i (Q_i(s, a_1..a_N) - y_i)^2 / N

Actor (deterministic policy gradient; agent i's own action from its current actor, the
others' from the batch -- all N terms at once with an identity mask over the joint action):

    a^(i)_j = mu_j(o_j) if j == i else a_j
    L_a = mean_b sum_i [ -Q_i(s, a^(i)) + lambda |u_i|^2 ]       (u_i: actor pre-activation)

Agent i's parameters only reach its own term, so the sum is N independent losses. Gradients
are clipped per agent (the norm over agent i's slice of every parameter). Target networks
follow by soft updates theta' <- (1 - tau) theta' + tau theta.

Continuous actions: mu_i(o) = tanh(u) in [-1, 1]^A; exploration adds Gaussian noise
sigma_t N(0, I), clamped to [-1, 1], with sigma_t decaying linearly from ``noise_std`` to
``noise_final`` over ``noise_decay_updates`` updates (0: constant).

Discrete actions: the actor gives logits u; acting samples argmax(u + g), g ~ Gumbel(0, 1)
(exploration; a sample of softmax(u)) or takes argmax(u) (mode). The actor loss uses the
straight-through Gumbel-softmax: forward one_hot(argmax(u + g)), backward through
softmax((u + g) / T). Critics read one-hot actions; the target action is one_hot(argmax u').

Global (P1) observations [x, y, psi, d_1..d_M, theta_1..theta_M] carry raw angles; with
``angle_features`` the actor reads (cos, sin) of psi and of every bearing instead
(:meth:`shoal.env.observations.GlobalLayout.angle_features`), so that its input is continuous
across +-pi. The actor network itself is :class:`shoal.policies.actors.MADDPGActor`. All
random draws come from the learner's own generator.
"""

from __future__ import annotations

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
from shoal.policies.actors import BatchedMLP, MADDPGActor


def gumbel(like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Standard Gumbel noise -log(-log U), shaped and placed like ``like``."""
    u = torch.rand(like.shape, generator=generator).clamp(1e-10, 1.0 - 1e-7)
    return -torch.log(-torch.log(u)).to(like.device)


def clip_grad_per_agent(params: list[nn.Parameter], max_norm: float) -> torch.Tensor:
    """Clip each agent's gradient (slice [k] of every [N, ...] parameter) to ``max_norm``.

    Returns the per-agent norms [N] before clipping.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    norms = torch.stack([g.flatten(1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))
    return norms


class CentralCritics(nn.Module):
    """N critics Q_i(s, a_1..a_N): state [B, S], joint actions -> Q [B, N].

    ``actions`` is one joint action for every critic, [B, N, A], or one per critic,
    [B, N (critic i), N (agent j), A] (the actor update's masked joint actions).
    """

    def __init__(self, spec: Team, hidden: int) -> None:
        super().__init__()
        self.n_agents = spec.n_agents
        n_in = spec.state_dim + spec.n_agents * spec.n_actions
        self.net = BatchedMLP(spec.n_agents, [n_in, hidden, hidden, 1])

    def forward(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """state [B, S], actions [B, N, A] or [B, N, N, A] -> Q [B, N]."""
        B, N = state.shape[0], self.n_agents
        if actions.dim() == 3:
            actions = actions[:, None].expand(B, N, *actions.shape[1:])
        x = torch.cat([state[:, None].expand(B, N, state.shape[-1]), actions.flatten(2)], -1)
        return self.net(x.transpose(0, 1)).squeeze(-1).transpose(0, 1)


class MADDPG(ReplayLearner):
    """MADDPG learner for one team (separate parameters per agent)."""

    name = "maddpg"
    capabilities = Capabilities(discrete=True, continuous=True, on_policy=False)

    @dataclass(frozen=True)
    class Config(ReplaySettings):
        """Hyper-parameters (and the replay settings of :class:`ReplaySettings`)."""

        RANGES: ClassVar[dict[str, Range]] = {
            "hidden": AT_LEAST_ONE,
            "lr_actor": POSITIVE,
            "lr_critic": POSITIVE,
            "gamma": UNIT,
            "tau": Range(0.0, 1.0, lo_open=True),
            "noise_std": NON_NEGATIVE,
            "noise_final": NON_NEGATIVE,
            "noise_decay_updates": NON_NEGATIVE,
            "gumbel_temperature": POSITIVE,
            "grad_clip": POSITIVE,
            "reward_scale": POSITIVE,
            "action_reg": NON_NEGATIVE,
        }

        hidden: int = 64
        lr_actor: float = 1e-3
        lr_critic: float = 1e-3
        gamma: float = 0.95
        tau: float = 0.01
        noise_std: float = 0.3  # exploration noise at the start (continuous actions)
        noise_final: float = 0.05
        noise_decay_updates: int = 20_000  # linear decay length; 0 keeps noise_std
        gumbel_temperature: float = 1.0
        grad_clip: float = 10.0
        reward_scale: float = 0.1  # p1's +100 capture bonus is large
        action_reg: float = 1e-3  # lambda on the actor pre-activation u^2
        angle_features: bool = True  # global obs: actors read cos/sin of the angles

    def __init__(self, team: Team, cfg: Config, seed: int = 0, num_envs: int = 1) -> None:
        self.spec = team
        self.cfg = cfg
        torch.manual_seed(seed)  # parameter initialisation only
        actor = MADDPGActor(
            team.n_agents,
            team.obs_kind,
            team.obs_dim,
            cfg.hidden,
            team.n_actions,
            team.discrete,
            cfg.angle_features,
        )
        attach_networks(
            self, actor, CentralCritics(team, cfg.hidden), cfg.lr_actor, cfg.lr_critic, seed
        )
        self.replay = Replay(cfg, team, seed)

    # -- acting -------------------------------------------------------------------------------

    def noise_std(self) -> float:
        """Current exploration std sigma_t (linear decay over updates)."""
        c = self.cfg
        if c.noise_decay_updates == 0:
            return c.noise_std
        frac = min(1.0, self.updates / c.noise_decay_updates)
        return c.noise_std + frac * (c.noise_final - c.noise_std)

    def explore(self, obs: torch.Tensor) -> torch.Tensor:
        """The actor's action with exploration: Gumbel noise on the logits (discrete) or
        Gaussian noise of std :meth:`noise_std` on tanh(u), clipped to [-1, 1]."""
        u = self.actor(obs)
        if self.spec.discrete:
            return (u + gumbel(u, self.gen)).argmax(-1)
        noise = torch.randn(u.shape, generator=self.gen).to(u.device) * self.noise_std()
        return (torch.tanh(u) + noise).clamp(-1.0, 1.0)

    def policy_action(
        self, actor: MADDPGActor, obs: torch.Tensor, differentiable: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Critic-ready actions [B, N, A] of ``actor`` and its pre-activation u.

        Continuous: tanh(u). Discrete: straight-through Gumbel-softmax (``differentiable``)
        or one_hot(argmax u) (targets).
        """
        u = actor(obs)
        if not self.spec.discrete:
            return torch.tanh(u), u
        if not differentiable:
            return F.one_hot(u.argmax(-1), self.spec.n_actions).float(), u
        soft = F.softmax((u + gumbel(u, self.gen)) / self.cfg.gumbel_temperature, -1)
        hard = F.one_hot(soft.argmax(-1), self.spec.n_actions).float()
        return hard - soft.detach() + soft, u

    # -- learning -----------------------------------------------------------------------------

    def critic_target(self, batch: Batch) -> torch.Tensor:
        """y [B, N] = c r + gamma (1 - done) Q'(s', mu'(o'))."""
        c = self.cfg
        with torch.no_grad():
            a_next, _ = self.policy_action(self.target_actor, batch.next_obs, False)
            q_next = self.target_critic(batch.next_state, a_next)
            return c.reward_scale * batch.rewards + c.gamma * (1 - batch.done[:, None]) * q_next

    def masked_joint_actions(self, batch_actions: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        """[B, N, A] batch actions, [B, N, A] own actions -> [B, N (critic i), N (agent j), A]
        with agent i's own action on the diagonal and the batch's elsewhere."""
        N = own.shape[1]
        eye = torch.eye(N, dtype=torch.bool, device=own.device)[None, :, :, None]
        return torch.where(eye, own[:, None], batch_actions[:, None])

    def learn(self, batch: Batch) -> dict[str, float]:
        """One critic and one actor step for every agent on ``batch``; soft target updates."""
        c = self.cfg
        a_batch = one_hot_or_value(batch.actions, self.spec.n_actions, self.spec.discrete)

        y = self.critic_target(batch)
        q = self.critic(batch.state, a_batch)
        critic_loss = F.mse_loss(q, y)
        gradient_step(
            self.critic_opt,
            critic_loss,
            self.critic.parameters(),
            c.grad_clip,
            clip=clip_grad_per_agent,
        )

        own, u = self.policy_action(self.actor, batch.obs, True)
        q_pi = self.critic(batch.state, self.masked_joint_actions(a_batch, own))  # [B, N]
        reg = (u**2).mean(-1)
        actor_loss = (-q_pi + c.action_reg * reg).mean(0).sum()
        gradient_step(
            self.actor_opt,
            actor_loss,
            self.actor.parameters(),
            c.grad_clip,
            clip=clip_grad_per_agent,
        )
        self.critic_opt.zero_grad(set_to_none=True)  # drop the actor loss's critic grads

        soft_update(self.target_critic, self.critic, c.tau)
        soft_update(self.target_actor, self.actor, c.tau)
        self.updates += 1
        return {
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item() / q.shape[1],
            "q_mean": q.mean().item(),
            "noise_std": self.noise_std(),
        }
