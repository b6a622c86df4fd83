"""MAPPO (P2's baseline): PPO with a shared-parameter actor and a centralized value.

After Yu et al., "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games"
(2022). Centralized training, decentralized execution: the actor pi(a | o_i) is the
mean-embedding :class:`~shoal.policies.actors.Actor` shared by the team's agents (stochastic;
it sees only its own local observation); the value V(s) reads the env's global state s
[S] and gives one value per agent, V_i(s) (agents keep their own rewards, so each has its own
return), used only in training.

On-policy data: a :class:`~shoal.algos.buffers.RolloutBuffer` of ``rollout_steps`` batched env
steps (T x E transitions). ``update()`` returns {} until it is full, then learns and clears it.

GAE(lambda) on each agent's reward (c = ``reward_scale``), backwards over the rollout:

    delta_t = c r_t + gamma (1 - term_t) V(s'_t) - V(s_t)
    A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},      A_T = 0,   R_t = A_t + V(s_t)

s'_t is the state that follows step t in its own episode: the episode's final state where the
env finished and auto-reset, so a time-out (truncated) bootstraps from V(final state), a
capture (terminated) does not, and done_t = term_t or trunc_t stops the sum at every episode
boundary (nothing leaks into the next episode). The last row bootstraps from V(s'_{T-1}).

Value normalisation (ValueNorm, as in the MAPPO paper): the value network predicts
normalised values; V = denormalise(net(s)) for GAE; the running mean / variance (debiased
exponential averages, ``value_norm_beta``) are updated with each rollout's returns, and
the value loss compares net(s) with normalise(R).

Losses, over ``epochs`` passes of ``minibatches`` shuffled minibatches (advantages normalised
over the rollout, ratio rho = pi(a | o) / pi_old(a | o), epsilon = ``clip``):

    L_pi = -mean min(rho A, clip(rho, 1 - eps, 1 + eps) A) - entropy_coef * mean H(pi(. | o))
    L_V  = mean max((v - y)^2, (v_old + clip(v - v_old, -eps_v, eps_v) - y)^2)

with v = net(s), v_old its value when the rollout was collected, y = normalise(R), eps_v =
``value_clip``. pi_old is the policy that collected the rollout (unchanged during collection,
so its log-probabilities are recomputed from the stored actions at update time).

Continuous actions (p1): the actor's tanh-squashed Gaussian; log pi(a | o) of a stored action
inverts the tanh (clamped just inside [-1, 1]); the entropy bonus uses the Gaussian before the
squash (the squashed one has no closed form).

Where this differs from the paper's defaults (lr 5e-4, clip 0.2, 15 epochs with 1 minibatch,
GAE lambda 0.95, gamma 0.99, Huber value loss with delta 10, ValueNorm beta 0.99999 updated
per minibatch, RNN or MLP actors with agent IDs, orthogonal init, Adam eps 1e-5): lr, clip,
lambda, gamma, beta, Adam eps and the near-uniform policy head (orthogonal, gain 0.01) are
the paper's; the epochs are 10 of 4 minibatches (p2's rollouts are 64 steps x 32 envs:
minibatches of 512 env steps); on p2 (seed 0, 5000 episodes) they gave 92.5 % [88.0, 95.4]
capture vs flee and 78.5 % vs sampling, the paper's 15 x 1 gave 89.0 % [83.9, 92.6] and
76.0 %: the same within the intervals. The value loss is squared (values are normalised, so
a Huber delta of 10 is a squared loss in practice); the statistics are updated once per
rollout; the actor is the project's mean-embedding MLP, shared and permutation invariant (no
agent ID).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from shoal.algos.base import Capabilities, RolloutLearner
from shoal.algos.buffers import RolloutBuffer
from shoal.algos.nets import gradient_step
from shoal.env.core import Team
from shoal.policies.actors import Actor, mlp


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout, backwards in time.

    rewards, values, next_values [T, E, n] (next_values: V of the state that follows each step
    in its own episode); terminated, truncated [T, E] (0/1). Returns (advantages A [T, E, n],
    returns R = A + V [T, E, n]). A capture stops the bootstrap; either end stops the sum.
    """
    not_term = (1.0 - terminated)[..., None]
    cont = (1.0 - torch.maximum(terminated, truncated))[..., None]
    deltas = rewards + gamma * not_term * next_values - values
    adv = torch.zeros_like(values)
    last = torch.zeros_like(values[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        last = deltas[t] + gamma * lam * cont[t] * last
        adv[t] = last
    return adv, adv + values


def clipped_policy_loss(
    logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: float
) -> torch.Tensor:
    """PPO's clipped surrogate, as a loss: -mean min(rho A, clip(rho, 1 - clip, 1 + clip) A)
    with rho = exp(logp - logp_old); all inputs of one shape."""
    ratio = torch.exp(logp - logp_old)
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    return -surrogate.mean()


def clipped_value_loss(
    v: torch.Tensor, v_old: torch.Tensor, target: torch.Tensor, clip: float
) -> torch.Tensor:
    """mean max((v - y)^2, (v_old + clip(v - v_old, -clip, clip) - y)^2); one shape."""
    v_clipped = v_old + (v - v_old).clamp(-clip, clip)
    return torch.maximum((v - target) ** 2, (v_clipped - target) ** 2).mean()


def log_prob_and_entropy(
    actor: Actor, obs: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """log pi(a | o) and the entropy bonus's H [...] of ``actor`` for obs [..., D] and actions
    [...] (indices) or [..., A] in [-1, 1] (:meth:`Actor.log_prob_from_output`)."""
    return actor.log_prob_from_output(actor(obs), actions)


class ValueNorm(nn.Module):
    """Running mean / variance of value targets (debiased exponential averages, as MAPPO's
    ValueNorm): :meth:`normalize` and :meth:`denormalize` map between returns and the value
    network's output scale. Its statistics are buffers, so they are checkpointed with it."""

    def __init__(self, beta: float, eps: float = 1e-5) -> None:
        super().__init__()
        self.beta, self.eps = beta, eps
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("mean_sq", torch.zeros(()))
        self.register_buffer("debias", torch.zeros(()))

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) of the targets seen so far: std at least 0.1 (the variance floored at
        1e-2, as the reference MAPPO), so (0, 0.1) before any target."""
        d = self.debias.clamp(min=self.eps)
        mean = self.mean / d
        var = (self.mean_sq / d - mean**2).clamp(min=1e-2)
        return mean, var.sqrt()

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold a batch of returns (any shape) into the running statistics."""
        b = self.beta
        self.mean.mul_(b).add_((1 - b) * x.mean())
        self.mean_sq.mul_(b).add_((1 - b) * (x**2).mean())
        self.debias.mul_(b).add_(1 - b)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(x - mean) / std."""
        mean, std = self.stats()
        return (x - mean) / std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """x std + mean."""
        mean, std = self.stats()
        return x * std + mean


class MAPPO(RolloutLearner):
    """MAPPO learner for one team (one actor shared by its agents, one centralized value)."""

    name = "mappo"
    capabilities = Capabilities(discrete=True, continuous=True, on_policy=True)

    @dataclass(frozen=True)
    class Config:
        """Hyper-parameters (the rollout is ``rollout_steps`` x num_envs transitions)."""

        hidden: int = 64
        rollout_steps: int = 64  # batched env steps per rollout
        epochs: int = 10
        minibatches: int = 4
        lr_actor: float = 5e-4
        lr_critic: float = 5e-4
        gamma: float = 0.99
        gae_lambda: float = 0.95
        clip: float = 0.2  # policy ratio clip epsilon
        value_clip: float = 0.2  # value clip, in normalised units
        entropy_coef: float = 0.01
        grad_clip: float = 10.0
        value_norm: bool = True
        value_norm_beta: float = 0.99999
        normalize_advantages: bool = True
        reward_scale: float = 1.0

        def __post_init__(self) -> None:
            for name in ("hidden", "rollout_steps", "epochs", "minibatches"):
                if getattr(self, name) < 1:
                    raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
            if not 0 <= self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
                raise ValueError("gamma and gae_lambda must be in [0, 1]")
            if self.clip <= 0 or self.value_clip <= 0:
                raise ValueError("clip and value_clip must be > 0")
            if not 0 < self.value_norm_beta < 1:
                raise ValueError("value_norm_beta must be in (0, 1)")

    def __init__(self, team: Team, cfg: Config, seed: int = 0, num_envs: int = 1) -> None:
        self.spec = team
        self.cfg = cfg
        torch.manual_seed(seed)  # parameter initialisation only
        self.actor = Actor(
            team.obs_kind, team.obs_dim, team.n_slots, cfg.hidden, team.n_actions, team.discrete
        )
        nn.init.orthogonal_(self.actor.head.weight, gain=0.01)  # start near uniform
        nn.init.zeros_(self.actor.head.bias)
        self.critic = mlp([team.state_dim, cfg.hidden, cfg.hidden, team.n_agents])  # V_i(s)
        self.value_norm = ValueNorm(cfg.value_norm_beta)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor, eps=1e-5)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic, eps=1e-5)
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.updates = 0
        self.rollout = RolloutBuffer.for_team(team, cfg.rollout_steps, num_envs, team.discrete)

    # -- learning -----------------------------------------------------------------------------

    def values(self, state: torch.Tensor) -> torch.Tensor:
        """V_i(s) in return units: state [..., S] -> [..., n]."""
        out = self.critic(state)
        return self.value_norm.denormalize(out) if self.cfg.value_norm else out

    @torch.no_grad()
    def advantages(self, data: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(A, R) [T, E, n] of a rollout (:class:`RolloutBuffer` fields) under the current
        value (:func:`gae`)."""
        c = self.cfg
        return gae(
            c.reward_scale * data["rewards"],
            self.values(data["state"]),
            self.values(data["next_state"]),
            data["terminated"],
            data["truncated"],
            c.gamma,
            c.gae_lambda,
        )

    def targets(self) -> torch.Tensor:
        """The value targets R [T, E, n] of the rollout held now (lambda-returns)."""
        n = len(self.rollout)
        return self.advantages({k: v[:n] for k, v in self.rollout.data.items()})[1]

    def learn(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """The PPO epochs on one full rollout; returns the last minibatch's losses."""
        c = self.cfg
        adv, returns = self.advantages(data)
        if c.value_norm:
            self.value_norm.update(returns)
            target = self.value_norm.normalize(returns)
        else:
            target = returns
        flat = lambda x: x.flatten(0, 1)  # noqa: E731  [T, E, ...] -> [T E, ...]
        obs, state, actions = flat(data["obs"]), flat(data["state"]), flat(data["actions"])
        adv, target = flat(adv), flat(target)
        if c.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        with torch.no_grad():
            logp_old, _ = log_prob_and_entropy(self.actor, obs, actions)
            v_old = self.critic(state)
        B = obs.shape[0]
        size = math.ceil(B / c.minibatches)
        losses: dict[str, float] = {}
        for _ in range(c.epochs):
            perm = torch.randperm(B, generator=self.gen)
            for k in range(0, B, size):
                idx = perm[k : k + size]
                logp, entropy = log_prob_and_entropy(self.actor, obs[idx], actions[idx])
                policy_loss = clipped_policy_loss(logp, logp_old[idx], adv[idx], c.clip)
                actor_loss = policy_loss - c.entropy_coef * entropy.mean()
                gradient_step(self.actor_opt, actor_loss, self.actor.parameters(), c.grad_clip)

                v = self.critic(state[idx])
                critic_loss = clipped_value_loss(v, v_old[idx], target[idx], c.value_clip)
                gradient_step(self.critic_opt, critic_loss, self.critic.parameters(), c.grad_clip)
                self.updates += 1
                with torch.no_grad():
                    log_ratio = logp - logp_old[idx]
                    losses = {
                        "actor_loss": policy_loss.item(),
                        "critic_loss": critic_loss.item(),
                        "entropy": entropy.mean().item(),
                        "approx_kl": ((log_ratio.exp() - 1) - log_ratio).mean().item(),
                        "clip_frac": ((log_ratio.exp() - 1).abs() > c.clip).float().mean().item(),
                    }
        return losses

    # -- checkpointing ------------------------------------------------------------------------

    PARTS = ("actor", "critic", "value_norm", "actor_opt", "critic_opt")
