"""QMIX (P2's baseline): per-agent utilities mixed monotonically into the team's value.

After Rashid et al., "QMIX: Monotonic Value Function Factorisation for Deep Multi-Agent
Reinforcement Learning" (2018). Centralized training, decentralized execution: each agent's
utility Q_i(o_i, .) (:class:`~shoal.policies.actors.QUtility`, an MLP on the mean-embedding
encoder, shared by the agents) sees only its own local observation, and an agent acts by
argmax_a Q_i(o_i, a). In training a mixing network, whose weights a hypernetwork makes from
the global state s, combines the chosen utilities into the team's value (discrete actions):

    h     = elu(q^T |W1(s)| + b1(s))          q = (Q_1(o_1, a_1), .., Q_n(o_n, a_n)),  W1 [n, K]
    Q_tot = h^T |W2(s)| + V(s)                W2 [K, 1],  V(s) a two-layer net

The absolute values make every mixing weight >= 0 and elu is increasing, so dQ_tot / dQ_i >= 0:
each agent's greedy action is the team's greedy action (the IGM property), and the greedy
joint action costs n argmaxes, not one over A^n.

The team learns one reward, r = mean_i r_i (c = ``reward_scale``). Double-Q target with
target networks (utilities' and mixer's, hard copies every ``target_update_interval``
updates); the online utilities pick the next actions, the target networks score them:

    a'_i = argmax_a Q_i(o'_i, a)
    y    = c r + gamma (1 - done) Q'_tot(s', (Q'_1(o'_1, a'_1), .., Q'_n(o'_n, a'_n)))
    L    = mean_b (Q_tot(s, q(a)) - y)^2

done is 1 only on capture; a time-out bootstraps from the episode's final observation and
state. Exploration: epsilon-greedy per agent, epsilon falling linearly from ``eps_start`` to
``eps_final`` over ``eps_anneal_steps`` env steps (transitions of one env); uniform random
actions while the replay warms up.

Replay of transitions, not episodes (:class:`~shoal.algos.buffers.Replay`, the buffer every
off-policy learner shares): the paper's agents are GRUs, which need whole episodes to unroll
their hidden state; these utilities are MLPs on the current observation, so an episode is
only a bag of transitions to them, and the two replays learn the same loss (they differ
only in how samples are weighted: uniform over transitions instead of over episodes).

Where this differs from the paper's defaults (GRU agents on observation, last action and
agent ID; epsilon 1 -> 0.05 over 50k steps; target networks copied every 200 episodes; a
replay of 5000 episodes sampled 32 episodes at a time; RMSprop lr 5e-4, alpha 0.99; gamma
0.99; mixer embedding 32, hypernetwork hidden 64): the utilities are MLPs (above); the
target networks are copied every 20 *updates* (one update per batched env step of 32 envs:
every 5-15 p2 episodes, where the paper's 200 episodes are about 300 updates), since each
copy is one more Bellman backup and p2's budget is only about 7k updates: on the wide-net
task 300 episodes reached 23 % capture with copies every 200 updates, 100 % every 50 and
87 % every 20 (seed 0); on p2 (5000 episodes, seed 0) copies every 20 reached 100 % at 1500
episodes, every 200 at 4500, both 99.5-100 % at the end. The replay holds 100k transitions
(about 2000 p2 episodes) sampled 256 at a time; the optimiser is Adam at lr 5e-4
(pymarl2's choice too). The epsilon schedule, gamma, lr, mixer and hypernetwork sizes are
the paper's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from shoal.algos.base import Capabilities, EnvStep, ReplayLearner
from shoal.algos.buffers import Batch, Replay, ReplaySettings
from shoal.algos.nets import gradient_step
from shoal.env.core import Team
from shoal.policies.actors import QUtility


class QMixer(nn.Module):
    """The monotonic mixing network: chosen utilities q [B, n] and state s [B, S] -> Q_tot [B].

    Its weights come from hypernetworks on s and pass through abs, so Q_tot is non-decreasing
    in every q_i for any state.
    """

    def __init__(self, n_agents: int, state_dim: int, embed: int, hyper_hidden: int) -> None:
        super().__init__()
        self.n_agents, self.embed = n_agents, embed
        self.hyper_w1 = nn.Sequential(
            nn.Linear(state_dim, hyper_hidden), nn.ReLU(), nn.Linear(hyper_hidden, n_agents * embed)
        )
        self.hyper_b1 = nn.Linear(state_dim, embed)
        self.hyper_w2 = nn.Sequential(
            nn.Linear(state_dim, hyper_hidden), nn.ReLU(), nn.Linear(hyper_hidden, embed)
        )
        self.value = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, 1))

    def forward(self, q: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """q [B, n], state [B, S] -> Q_tot [B]."""
        B = q.shape[0]
        w1 = self.hyper_w1(state).abs().view(B, self.n_agents, self.embed)
        b1 = self.hyper_b1(state).view(B, 1, self.embed)
        h = F.elu(torch.bmm(q.view(B, 1, self.n_agents), w1) + b1)  # [B, 1, K]
        w2 = self.hyper_w2(state).abs().view(B, self.embed, 1)
        return (torch.bmm(h, w2).view(B) + self.value(state).view(B)).view(B)


class QMIX(ReplayLearner):
    """QMIX learner for one team (shared utilities, a state-conditioned monotonic mixer)."""

    name = "qmix"
    capabilities = Capabilities(discrete=True, continuous=False, on_policy=False)
    shared_reward = True  # learns the team's mean reward

    @dataclass(frozen=True)
    class Config(ReplaySettings):
        """Hyper-parameters (and the replay settings of :class:`ReplaySettings`)."""

        batch_size: int = 256
        buffer_size: int = 100_000  # transitions (about 2000 p2 episodes)
        hidden: int = 64
        mixer_embed: int = 32
        hyper_hidden: int = 64
        lr: float = 5e-4
        gamma: float = 0.99
        target_update_interval: int = 20  # updates between hard target copies
        eps_start: float = 1.0
        eps_final: float = 0.05
        eps_anneal_steps: int = 50_000  # env steps (transitions of one env)
        grad_clip: float = 10.0
        reward_scale: float = 1.0

        def __post_init__(self) -> None:
            super().__post_init__()
            for name in ("hidden", "mixer_embed", "hyper_hidden", "target_update_interval"):
                if getattr(self, name) < 1:
                    raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
            if not (0 <= self.eps_final <= 1 and 0 <= self.eps_start <= 1):
                raise ValueError("eps_start and eps_final must be in [0, 1]")
            if self.eps_anneal_steps < 0:
                raise ValueError("eps_anneal_steps must be >= 0")

    def __init__(self, team: Team, cfg: Config, seed: int = 0, num_envs: int = 1) -> None:
        self.spec = team
        self.cfg = cfg
        torch.manual_seed(seed)  # parameter initialisation only
        self.actor = QUtility(team.obs_kind, team.obs_dim, team.n_slots, cfg.hidden, team.n_actions)
        self.mixer = QMixer(team.n_agents, team.state_dim, cfg.mixer_embed, cfg.hyper_hidden)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_mixer = copy.deepcopy(self.mixer).requires_grad_(False)
        params = [*self.actor.parameters(), *self.mixer.parameters()]
        self.opt = torch.optim.Adam(params, lr=cfg.lr)
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.updates = 0
        self.env_steps = 0  # transitions of one env seen (the epsilon schedule's clock)
        self.replay = Replay(cfg, team, seed)

    # -- acting -------------------------------------------------------------------------------

    def epsilon(self) -> float:
        """The exploration rate now (linear in env steps, then ``eps_final``)."""
        c = self.cfg
        if c.eps_anneal_steps == 0:
            return c.eps_final
        frac = min(1.0, self.env_steps / c.eps_anneal_steps)
        return c.eps_start + frac * (c.eps_final - c.eps_start)

    def explore(self, obs: torch.Tensor) -> torch.Tensor:
        """Epsilon-greedy per agent: a uniform action with probability :meth:`epsilon`,
        else the greedy one ([E, n])."""
        greedy = self.actor.mode(obs)
        random = torch.randint(0, self.spec.n_actions, greedy.shape, generator=self.gen)
        pick = torch.rand(greedy.shape, generator=self.gen) < self.epsilon()
        return torch.where(pick.to(greedy.device), random.to(greedy.device), greedy)

    def process_env_step(self, step: EnvStep) -> None:
        """Store the step in the replay buffer (time-outs bootstrap) and advance epsilon."""
        super().process_env_step(step)
        self.env_steps += step.obs.shape[0]

    # -- learning -----------------------------------------------------------------------------

    @staticmethod
    def chosen(q_all: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q_i(o_i, a_i) [B, n] from utilities [B, n, A] and indices [B, n]."""
        return q_all.gather(-1, actions.long()[..., None]).squeeze(-1)

    def critic_target(self, batch: Batch) -> torch.Tensor:
        """y [B] = c r + gamma (1 - done) Q'_tot(s', Q'(o', argmax_a Q(o', a))) (double Q)."""
        c = self.cfg
        with torch.no_grad():
            a_next = self.actor(batch.next_obs).argmax(-1)
            q_next = self.chosen(self.target_actor(batch.next_obs), a_next)
            q_tot_next = self.target_mixer(q_next, batch.next_state)
            r = c.reward_scale * batch.rewards.mean(-1)
            return r + c.gamma * (1 - batch.done) * q_tot_next

    def learn(self, batch: Batch) -> dict[str, float]:
        """One TD step of utilities and mixer on ``batch``; hard target copies on schedule."""
        c = self.cfg
        y = self.critic_target(batch)
        q_tot = self.mixer(self.chosen(self.actor(batch.obs), batch.actions), batch.state)
        loss = F.mse_loss(q_tot, y)
        gradient_step(
            self.opt, loss, [*self.actor.parameters(), *self.mixer.parameters()], c.grad_clip
        )
        self.updates += 1
        if self.updates % c.target_update_interval == 0:
            self.target_actor.load_state_dict(self.actor.state_dict())
            self.target_mixer.load_state_dict(self.mixer.state_dict())
        return {
            "critic_loss": loss.item(),
            "q_mean": q_tot.mean().item(),
            "epsilon": self.epsilon(),
        }

    # -- checkpointing ------------------------------------------------------------------------

    PARTS = ("actor", "mixer", "target_actor", "target_mixer", "opt")
    COUNTERS = ("env_steps",)
