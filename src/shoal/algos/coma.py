"""COMA (P2's baseline): counterfactual multi-agent policy gradients.

After Foerster et al., "Counterfactual Multi-Agent Policy Gradients" (2018). Centralized
training, decentralized execution: the actor pi(a | o_i) is the mean-embedding
:class:`~shoal.policies.actors.Actor` shared by the team's agents (stochastic, on its own
local observation); one centralized critic, used only in training, reads the global state s,
agent i's observation and ID and the *other* agents' actions a_-i, and gives agent i's value
of every own action at once:

    Q_i(s, (., a_-i)) = f(s, o_i, onehot(i), onehot(a_-i))  in R^A     (discrete actions only)

The team learns one reward, r = mean_i r_i (the team's mean: it keeps one agent's scale).
Agent i's counterfactual advantage compares the action it took with its policy's average,
the other agents' actions held fixed:

    A_i = Q_i(s, a)[a_i] - sum_a' pi(a' | o_i) Q_i(s, (a', a_-i))

Actor (on-policy, one gradient step per rollout, the bracket held fixed):

    L_pi = -mean_{t, e, i} [ log pi(a_i | o_i) A_i ] - entropy_coef * mean H(pi(. | o_i))

Critic: TD(lambda) targets with a target critic Q', backwards over the rollout (c =
``reward_scale``, lambda = ``td_lambda``):

    G_t = c r_t + gamma (1 - term_t) [ (1 - lambda) Q'_i(s'_t, a'_t) + lambda G_{t+1} ]

with G_{t+1} replaced by Q'_i(s'_t, a'_t) at an episode end or the rollout's last row.
s'_t, o'_t are the state and observations that follow step t in its own episode (the final
ones where the env auto-reset: a time-out bootstraps from them, a capture does not), and
a'_t the next actions taken: a_{t+1} within the rollout, a sample of pi(. | o'_t) where the
rollout or the episode was cut (a time-out or the last row). The critic learns
(Q_i(s, a)[a_i] - G_t)^2 over ``critic_epochs`` x ``minibatches`` steps per rollout, before
the actor step; the target critic is copied from it every ``target_update_interval``
critic steps.

Data: a :class:`~shoal.algos.buffers.RolloutBuffer` of ``rollout_steps`` batched env steps;
``update()`` returns {} until it is full, then learns and clears it.

Where this differs from the paper: the paper's agents are GRUs on observation, last action
and agent ID, trained on batches of whole episodes (critic updated step by step, actor lr
5e-4, critic lr 5e-4, TD(lambda) 0.8, gamma 0.99, the target critic copied every 150
updates, RMSprop, no entropy term). Here the actor is the project's mean-embedding MLP (no
recurrence: P2's observations carry what an agent needs), the critic also reads o_i, and the
data are short rollouts, 4 steps x E envs (128 transitions at 32 envs; time-outs and rollout
ends bootstrap), so the actor takes one step per 128 transitions: with 16-step rollouts it had
not left the uniform policy after 300 wide-net episodes (0 % capture), with 4 it caught
100 %. Optimisers are Adam; the target critic is copied every 100 critic steps (about 6
rollouts of 4 x 4 critic steps); advantages are normalised over the rollout
(``normalize_advantages``; off gives the paper's form); an entropy bonus of 0.01 slows the
policy's collapse (with lr_actor 1e-3 its entropy fell from 3.3 to 0.3 within 500 p2 episodes
and capture swung between 5 % and 86 %). TD(lambda) 0.8, the lrs 5e-4 and gamma 0.99 are the
paper's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from shoal.algos.base import Capabilities, RolloutLearner
from shoal.algos.buffers import RolloutBuffer
from shoal.algos.nets import gradient_step
from shoal.env.core import Team
from shoal.policies.actors import Actor, mlp


def counterfactual_advantage(
    q_all: torch.Tensor, probs: torch.Tensor, actions: torch.Tensor
) -> torch.Tensor:
    """A_i = Q_i[a_i] - sum_a' pi(a' | o_i) Q_i[a'] [...]: q_all, probs [..., A] (agent i's
    Q of every own action with a_-i fixed, and its policy), actions [...] (indices)."""
    q_taken = q_all.gather(-1, actions.long()[..., None]).squeeze(-1)
    return q_taken - (probs * q_all).sum(-1)


def td_lambda_targets(
    rewards: torch.Tensor,
    q_next: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """TD(lambda) returns G [T, E, n], backwards over a rollout.

    rewards, q_next [T, E, n] (q_next: Q'(s'_t, a'_t), the value of what follows step t in its
    own episode); terminated, truncated [T, E] (0/1). A capture drops the bootstrap; at either
    end, and at the last row, G_{t+1} is replaced by q_next_t.
    """
    T = rewards.shape[0]
    not_term = (1.0 - terminated)[..., None]
    cont = (1.0 - torch.maximum(terminated, truncated))[..., None]
    G = torch.zeros_like(rewards)
    for t in range(T - 1, -1, -1):
        lam_t = lam * cont[t] if t < T - 1 else torch.zeros_like(cont[t])
        boot = (1.0 - lam_t) * q_next[t] + lam_t * (G[t + 1] if t < T - 1 else 0.0)
        G[t] = rewards[t] + gamma * not_term[t] * boot
    return G


class COMACritic(nn.Module):
    """The centralized critic, shared by the agents: Q of every own action for each agent.

    state [B, S], obs [B, n, D], actions [B, n] -> Q [B, n, A]; row i ignores a_i (agent i's
    own action is masked out of its input), so Q[:, i, a'] = Q_i(s, (a', a_-i)).
    """

    def __init__(self, spec: Team, hidden: int) -> None:
        super().__init__()
        self.n_agents, self.n_actions = spec.n_agents, spec.n_actions
        n_in = spec.state_dim + spec.obs_dim + spec.n_agents * (1 + spec.n_actions)
        self.net = mlp([n_in, hidden, hidden, spec.n_actions])

    def forward(
        self, state: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor
    ) -> torch.Tensor:
        """state [B, S], obs [B, n, D], actions [B, n] -> Q [B, n, A]."""
        B, n = actions.shape
        eye = torch.eye(n, device=obs.device)
        others = F.one_hot(actions.long(), self.n_actions).float()[:, None].expand(B, n, n, -1)
        others = others * (1.0 - eye)[None, :, :, None]  # row i: a_-i (own slot zeroed)
        x = torch.cat(
            [
                state[:, None].expand(B, n, state.shape[-1]),
                obs,
                eye.expand(B, n, n),
                others.flatten(2),
            ],
            -1,
        )
        return self.net(x)


class COMA(RolloutLearner):
    """COMA learner for one team (shared actor, one centralized counterfactual critic)."""

    name = "coma"
    capabilities = Capabilities(discrete=True, continuous=False, on_policy=True)
    shared_reward = True  # learns the team's mean reward

    @dataclass(frozen=True)
    class Config:
        """Hyper-parameters (the rollout is ``rollout_steps`` x num_envs transitions)."""

        hidden: int = 64
        rollout_steps: int = 4  # batched env steps per rollout
        lr_actor: float = 5e-4
        lr_critic: float = 5e-4
        gamma: float = 0.99
        td_lambda: float = 0.8
        critic_epochs: int = 4
        minibatches: int = 4
        target_update_interval: int = 100  # critic steps between target-critic copies
        entropy_coef: float = 0.01
        normalize_advantages: bool = True
        grad_clip: float = 10.0
        reward_scale: float = 1.0

        def __post_init__(self) -> None:
            names = ("hidden", "rollout_steps", "critic_epochs", "minibatches")
            for name in (*names, "target_update_interval"):
                if getattr(self, name) < 1:
                    raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
            if not 0 <= self.gamma <= 1 or not 0 <= self.td_lambda <= 1:
                raise ValueError("gamma and td_lambda must be in [0, 1]")

    def __init__(self, team: Team, cfg: Config, seed: int = 0, num_envs: int = 1) -> None:
        self.spec = team
        self.cfg = cfg
        torch.manual_seed(seed)  # parameter initialisation only
        self.actor = Actor(
            team.obs_kind, team.obs_dim, team.n_slots, cfg.hidden, team.n_actions, True
        )
        nn.init.orthogonal_(self.actor.head.weight, gain=0.01)  # start near uniform
        nn.init.zeros_(self.actor.head.bias)
        self.critic = COMACritic(team, cfg.hidden)
        self.target_critic = COMACritic(team, cfg.hidden)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic)
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.updates = 0  # gradient steps (critic steps and actor steps)
        self.critic_steps = 0
        self.rollout = RolloutBuffer.for_team(team, cfg.rollout_steps, num_envs, True)

    # -- learning -----------------------------------------------------------------------------

    @torch.no_grad()
    def next_actions(self, data: dict[str, torch.Tensor]) -> torch.Tensor:
        """a'_t [T, E, n]: a_{t+1} where step t's episode goes on inside the rollout, else a
        sample of pi(. | o'_t) (the last row, time-outs; captures never use it)."""
        sampled = self.actor.sample(data["next_obs"], self.gen)[0]
        cont = torch.maximum(data["terminated"], data["truncated"]) == 0  # [T, E]
        cont[-1] = False
        shifted = torch.cat([data["actions"][1:], data["actions"][-1:]])
        return torch.where(cont[..., None], shifted, sampled)

    @torch.no_grad()
    def critic_targets(self, data: dict[str, torch.Tensor]) -> torch.Tensor:
        """TD(lambda) targets G [T, E, n] of a rollout under the target critic."""
        c = self.cfg
        T, E, n = data["rewards"].shape
        a_next = self.next_actions(data)
        flat = lambda x: x.flatten(0, 1)  # noqa: E731
        q_next = self.target_critic(flat(data["next_state"]), flat(data["next_obs"]), flat(a_next))
        q_next = q_next.gather(-1, flat(a_next)[..., None]).squeeze(-1).reshape(T, E, n)
        r = c.reward_scale * data["rewards"].mean(-1, keepdim=True).expand(T, E, n)
        return td_lambda_targets(
            r, q_next, data["terminated"], data["truncated"], c.gamma, c.td_lambda
        )

    def targets(self) -> torch.Tensor:
        """The critic targets G [T, E, n] of the rollout held now."""
        n = len(self.rollout)
        return self.critic_targets({k: v[:n] for k, v in self.rollout.data.items()})

    def learn(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """Critic steps on TD(lambda) targets, then one actor step on the counterfactual
        advantage; returns the losses."""
        c = self.cfg
        flat = lambda x: x.flatten(0, 1)  # noqa: E731  [T, E, ...] -> [T E, ...]
        G = flat(self.critic_targets(data))
        obs, state, actions = flat(data["obs"]), flat(data["state"]), flat(data["actions"])
        B = obs.shape[0]
        size = math.ceil(B / c.minibatches)
        for _ in range(c.critic_epochs):
            perm = torch.randperm(B, generator=self.gen)
            for k in range(0, B, size):
                idx = perm[k : k + size]
                q_all = self.critic(state[idx], obs[idx], actions[idx])
                q = q_all.gather(-1, actions[idx][..., None]).squeeze(-1)
                critic_loss = F.mse_loss(q, G[idx])
                gradient_step(self.critic_opt, critic_loss, self.critic.parameters(), c.grad_clip)
                self.critic_steps += 1
                self.updates += 1
                if self.critic_steps % c.target_update_interval == 0:
                    self.target_critic.load_state_dict(self.critic.state_dict())

        logits = self.actor(obs)
        logp_all = F.log_softmax(logits, -1)
        probs = logp_all.exp()
        with torch.no_grad():
            adv = counterfactual_advantage(self.critic(state, obs, actions), probs, actions)
            if c.normalize_advantages:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        logp = logp_all.gather(-1, actions[..., None]).squeeze(-1)
        entropy = -(probs * logp_all).sum(-1).mean()
        actor_loss = -(logp * adv).mean() - c.entropy_coef * entropy
        gradient_step(self.actor_opt, actor_loss, self.actor.parameters(), c.grad_clip)
        self.updates += 1
        return {
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "entropy": entropy.item(),
            "q_mean": q.mean().item(),
        }

    # -- checkpointing ------------------------------------------------------------------------

    PARTS = ("actor", "critic", "target_critic", "actor_opt", "critic_opt")
    COUNTERS = ("critic_steps",)
