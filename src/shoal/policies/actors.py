"""The networks that act: every learned policy's actor, rebuildable from a plain record.

Learners (``shoal.algos``) train these; loading a run, the deployment runtime and the ONNX
export need only this module, never a learner. Each actor class has a ``spec()`` giving the
keyword arguments that rebuild it (:func:`build_actor`), so a checkpoint carries
``{"kind": ..., "kwargs": ...}`` beside the weights.

Shapes: B = batch (transitions or envs), N = agents, D = observation length, A = number of
discrete actions or the continuous action dimension.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from shoal.env.observations import SELF_DIM, SLOT_DIM, TARGET_DIM, GlobalLayout, LocalLayout

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0
ATANH_EDGE = 1.0 - 1e-6  # continuous actions are clamped inside (-1, 1) before atanh


def mlp(sizes: list[int], act: type[nn.Module] = nn.ReLU, out_act: bool = False) -> nn.Sequential:
    """A plain MLP: sizes [in, h1, ..., out]."""
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2 or out_act:
            layers.append(act())
    return nn.Sequential(*layers)


class ObsEncoder(nn.Module):
    """Observation [..., D] -> feature [..., H].

    ``local`` observations (P2): the teammate slots are reduced by a mean embedding,
    mean over visible j of phi(o_ij) (zero when none is visible), which is permutation
    invariant and independent of the number of teammates; it is concatenated with an encoding
    of the robot's own state and of the evader. ``global`` observations go through an MLP.
    """

    def __init__(self, obs_kind: str, obs_dim: int, n_slots: int, hidden: int = 64) -> None:
        super().__init__()
        self.obs_kind = obs_kind
        self.hidden = hidden
        if obs_kind == "local":
            self.layout = LocalLayout(n_slots)
            if self.layout.dim != obs_dim:
                raise ValueError(f"local obs: expected dim {self.layout.dim}, got {obs_dim}")
            self.phi = mlp([SLOT_DIM, hidden, hidden], out_act=True)
            self.own = mlp([SELF_DIM + TARGET_DIM, hidden], out_act=True)
            self.out = mlp([2 * hidden, hidden], out_act=True)
        else:
            self.net = mlp([obs_dim, hidden, hidden], out_act=True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [..., D] -> features [..., H]."""
        if self.obs_kind != "local":
            return self.net(obs)
        s, t, slots, mask = self.layout.split(obs)
        own = self.own(torch.cat([s, t], -1))
        if slots.shape[-2] == 0:
            pooled = torch.zeros_like(own)
        else:
            # contiguous slots: a Linear on a strided 4-d view falls back to a batched matmul
            # with an expanded weight (about 3x slower forward and backward on CPU)
            emb = self.phi(slots.contiguous()) * mask[..., None]
            pooled = emb.sum(-2) / mask.sum(-1, keepdim=True).clamp(min=1.0)
        return self.out(torch.cat([own, pooled], -1))


class Actor(nn.Module):
    """Stochastic actor pi(a | o) on the mean-embedding encoder, shared by a team's agents.

    Discrete: logits [..., A]. Continuous: a tanh-squashed Gaussian on [-1, 1]^A. With local
    observations its weights do not depend on the number of slots, so a team trained with P
    pursuers can be rebuilt for another team size (``build_actor(spec, n_slots=...)``).
    """

    def __init__(
        self,
        obs_kind: str,
        obs_dim: int,
        n_slots: int,
        hidden: int,
        n_actions: int,
        discrete: bool,
    ) -> None:
        super().__init__()
        self._spec = dict(
            obs_kind=obs_kind,
            obs_dim=obs_dim,
            n_slots=n_slots,
            hidden=hidden,
            n_actions=n_actions,
            discrete=discrete,
        )
        self.encoder = ObsEncoder(obs_kind, obs_dim, n_slots, hidden)
        self.discrete = discrete
        self.n_actions = n_actions
        self.head = nn.Linear(hidden, n_actions if discrete else 2 * n_actions)

    def spec(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this actor (for :func:`build_actor`)."""
        return dict(self._spec)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Logits [..., A] (discrete) or (mean, log_std) stacked [..., 2A] (continuous)."""
        return self.head(self.encoder(obs))

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Sampled action and its log-probability [...].

        Discrete: (index [...], log pi [...], probs [..., A], log probs [..., A]).
        Continuous: (action [..., A] in [-1, 1], log pi [...], None, None) with the tanh
        correction of the log-density.
        """
        return self.sample_from_output(self(obs), generator)

    def sample_from_output(
        self, out: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """:meth:`sample` on an already computed forward output (saves a forward pass)."""
        if self.discrete:
            logp_all = F.log_softmax(out, -1)
            probs = logp_all.exp()
            u = torch.rand(probs.shape[:-1], generator=generator, device=probs.device)
            idx = torch.searchsorted(probs.cumsum(-1), u[..., None]).squeeze(-1)
            idx = idx.clamp(max=self.n_actions - 1)
            return idx, logp_all.gather(-1, idx[..., None]).squeeze(-1), probs, logp_all
        mean, log_std = out.chunk(2, -1)
        std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()
        eps = torch.randn(mean.shape, generator=generator, device=mean.device)
        pre = mean + std * eps
        act = torch.tanh(pre)
        logp = (
            -0.5 * eps**2 - log_std.clamp(LOG_STD_MIN, LOG_STD_MAX) - 0.5 * math.log(2 * math.pi)
        ).sum(-1)
        logp = logp - (2 * (math.log(2) - pre - F.softplus(-2 * pre))).sum(-1)
        return act, logp, None, None

    def log_prob_from_output(
        self, out: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(log pi(a | o) [...], the entropy bonus's H [...]) of given actions, from a forward
        output ``out``: indices [...] (discrete) or [..., A] in [-1, 1] (the tanh-squashed
        Gaussian, clamped to ``ATANH_EDGE`` before atanh; H before the squash).

        Differentiating it with ``actions`` held fixed gives the score function
        grad log pi(a | o), which the policy-gradient learners need; the log pi that
        :meth:`sample_from_output` returns goes through the reparameterised sample instead.
        """
        if self.discrete:
            logp_all = F.log_softmax(out, -1)
            logp = logp_all.gather(-1, actions.long()[..., None]).squeeze(-1)
            return logp, -(logp_all.exp() * logp_all).sum(-1)
        mean, log_std = out.chunk(2, -1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        pre = torch.atanh(actions.clamp(-ATANH_EDGE, ATANH_EDGE))
        z = (pre - mean) / log_std.exp()
        logp = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - pre - F.softplus(-2 * pre))).sum(-1)
        entropy = (log_std + 0.5 * (1.0 + math.log(2 * math.pi))).sum(-1)
        return logp, entropy

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The most likely action: argmax index [...] or tanh(mean) [..., A]."""
        return self.mode_from_output(self(obs))

    def mode_from_output(self, out: torch.Tensor) -> torch.Tensor:
        """:meth:`mode` on an already computed forward output [..., A] or [..., 2A]."""
        if self.discrete:
            return out.argmax(-1)
        return torch.tanh(out.chunk(2, -1)[0])


class BatchedLinear(nn.Module):
    """M independent linear layers applied in one bmm: x [M, B, in] -> [M, B, out]."""

    def __init__(self, n_models: int, fan_in: int, fan_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(fan_in)
        self.weight = nn.Parameter(torch.empty(n_models, fan_in, fan_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_models, 1, fan_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [M, B, in] -> [M, B, out]."""
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """M independent MLPs (one per agent) evaluated together: [M, B, in] -> [M, B, out]."""

    def __init__(self, n_models: int, sizes: list[int]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            BatchedLinear(n_models, sizes[k], sizes[k + 1]) for k in range(len(sizes) - 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [M, B, in] -> [M, B, out] (ReLU between layers)."""
        for k, layer in enumerate(self.layers):
            x = layer(x)
            if k < len(self.layers) - 1:
                x = F.relu(x)
        return x


class MADDPGActor(nn.Module):
    """N deterministic actors, one per agent: obs [..., N, D] -> raw output [..., N, A].

    The agent dimension must be the second-to-last one ([E, N, D] or [N, D]): agent k's
    observation goes through agent k's network. With ``use_angle_features`` and global
    observations the networks read (cos, sin) of every angle (:meth:`GlobalLayout.angle_features`).
    """

    def __init__(
        self,
        n_agents: int,
        obs_kind: str,
        obs_dim: int,
        hidden: int,
        n_actions: int,
        discrete: bool,
        use_angle_features: bool,
    ) -> None:
        super().__init__()
        self._spec = dict(
            n_agents=n_agents,
            obs_kind=obs_kind,
            obs_dim=obs_dim,
            hidden=hidden,
            n_actions=n_actions,
            discrete=discrete,
            use_angle_features=use_angle_features,
        )
        self.n_agents = n_agents
        self.obs_dim = obs_dim
        self.discrete = discrete
        self.n_actions = n_actions
        self.use_angle_features = use_angle_features and obs_kind == "global"
        self.layout = GlobalLayout.for_dim(obs_dim) if self.use_angle_features else None
        n_in = self.layout.angle_dim if self.layout is not None else obs_dim
        self.net = BatchedMLP(n_agents, [n_in, hidden, hidden, n_actions])
        last = self.net.layers[-1]
        with torch.no_grad():  # start near the centre of the action box / uniform logits
            last.weight.uniform_(-3e-3, 3e-3)
            last.bias.uniform_(-3e-3, 3e-3)

    def spec(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this actor (for :func:`build_actor`)."""
        return dict(self._spec)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Pre-activation u [..., N, A]: tanh(u) is the continuous action, u the logits."""
        *lead, n, d = obs.shape
        if n != self.n_agents or d != self.obs_dim:
            raise ValueError(
                f"MADDPG actor: expected observations [..., {self.n_agents}, "
                f"{self.obs_dim}], got {list(obs.shape)}"
            )
        x = obs.reshape(-1, n, d).transpose(0, 1)  # [N, B, D]
        if self.layout is not None:
            x = self.layout.angle_features(x)
        out = self.net(x)  # [N, B, A]
        return out.transpose(0, 1).reshape(*lead, n, self.n_actions)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action: argmax index [..., N] or tanh(u) [..., N, A]."""
        u = self(obs)
        return u.argmax(-1) if self.discrete else torch.tanh(u)


class QUtility(nn.Module):
    """Per-agent utilities Q_i(o_i, .) [..., A] on the mean-embedding encoder, shared by a
    team's agents (QMIX's agent network): an MLP, no recurrence. Acting takes argmax Q.

    Discrete actions only. Like :class:`Actor` its weights do not depend on the number of
    slots, so it is rebuilt for another team size the same way.
    """

    def __init__(
        self,
        obs_kind: str,
        obs_dim: int,
        n_slots: int,
        hidden: int,
        n_actions: int,
        discrete: bool = True,
    ) -> None:
        super().__init__()
        if not discrete:
            raise ValueError("QUtility scores a discrete action set (discrete=True)")
        self._spec = dict(
            obs_kind=obs_kind,
            obs_dim=obs_dim,
            n_slots=n_slots,
            hidden=hidden,
            n_actions=n_actions,
            discrete=True,
        )
        self.discrete = True
        self.n_actions = n_actions
        self.encoder = ObsEncoder(obs_kind, obs_dim, n_slots, hidden)
        self.head = mlp([hidden, hidden, n_actions])

    def spec(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this network (for :func:`build_actor`)."""
        return dict(self._spec)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [..., D] -> utilities Q [..., A]."""
        return self.head(self.encoder(obs))

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The greedy action argmax_a Q(o, a): indices [...]."""
        return self(obs).argmax(-1)


ACTORS: dict[str, type[nn.Module]] = {
    "Actor": Actor,
    "MADDPGActor": MADDPGActor,
    "QUtility": QUtility,
}
# Actors on the mean embedding of local observations: rebuilt for any team size.
RESIZABLE = ("Actor", "QUtility")


def actor_record(actor: nn.Module) -> dict[str, Any]:
    """``{"kind", "kwargs"}`` of an actor: what :func:`build_actor` rebuilds it from."""
    kind = type(actor).__name__
    if kind not in ACTORS:
        raise ValueError(f"{kind} is not a registered actor ({', '.join(ACTORS)})")
    return {"kind": kind, "kwargs": actor.spec()}


def build_actor(record: dict[str, Any], **changes: Any) -> nn.Module:
    """Rebuild an actor from :func:`actor_record` output; ``changes`` override kwargs (e.g.
    ``n_slots`` and ``obs_dim`` for another team size)."""
    kind = record.get("kind")
    if kind not in ACTORS:
        raise ValueError(f"unknown actor kind {kind!r}; known: {', '.join(ACTORS)}")
    return ACTORS[kind](**{**record["kwargs"], **changes})
