"""Network pieces shared by the learners: MLPs, the mean-embedding actor, batched MLPs.

Shapes: B = batch (transitions), N = agents, D = observation length, A = number of discrete
actions or the continuous action dimension.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from shoal.env.observations import SELF_DIM, SLOT_DIM, TARGET_DIM, LocalLayout

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0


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
        if self.obs_kind != "local":
            return self.net(obs)
        s, t, slots, mask = self.layout.split(obs)
        own = self.own(torch.cat([s, t], -1))
        if slots.shape[-2] == 0:
            pooled = torch.zeros_like(own)
        else:
            emb = self.phi(slots) * mask[..., None]
            pooled = emb.sum(-2) / mask.sum(-1, keepdim=True).clamp(min=1.0)
        return self.out(torch.cat([own, pooled], -1))


class Actor(nn.Module):
    """Stochastic actor pi(a | o) on the mean-embedding encoder.

    Discrete: logits [..., A]. Continuous: a tanh-squashed Gaussian on [-1, 1]^A.
    """

    def __init__(self, encoder: ObsEncoder, n_actions: int, discrete: bool) -> None:
        super().__init__()
        self.encoder = encoder
        self.discrete = discrete
        self.n_actions = n_actions
        self.head = nn.Linear(encoder.hidden, n_actions if discrete else 2 * n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Logits [..., A] (discrete) or (mean, log_std) stacked [..., 2A] (continuous)."""
        return self.head(self.encoder(obs))

    def distribution(self, obs: torch.Tensor):
        out = self(obs)
        if self.discrete:
            return torch.distributions.Categorical(logits=out)
        mean, log_std = out.chunk(2, -1)
        return torch.distributions.Normal(mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp())

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None):
        """Sampled action and its log-probability [...].

        Discrete: (index [...], log pi [...], probs [..., A], log probs [..., A]).
        Continuous: (action [..., A] in [-1, 1], log pi [...], None, None) with the tanh
        correction of the log-density.
        """
        return self.sample_from_output(self(obs), generator)

    def sample_from_output(self, out: torch.Tensor, generator: torch.Generator | None = None):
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

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The most likely action: argmax index or tanh(mean)."""
        out = self(obs)
        if self.discrete:
            return out.argmax(-1)
        return torch.tanh(out.chunk(2, -1)[0])


def one_hot_or_value(action: torch.Tensor, n_actions: int, discrete: bool) -> torch.Tensor:
    """Discrete indices [...] -> one-hot [..., A] float; continuous actions pass through."""
    if discrete:
        return F.one_hot(action.long(), n_actions).float()
    return action.float()


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source, in place."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.mul_(1 - tau).add_(s, alpha=tau)


class BatchedLinear(nn.Module):
    """M independent linear layers applied in one bmm: x [M, B, in] -> [M, B, out]."""

    def __init__(self, n_models: int, fan_in: int, fan_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(fan_in)
        self.weight = nn.Parameter(torch.empty(n_models, fan_in, fan_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_models, 1, fan_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """M independent MLPs (one per agent) evaluated together: [M, B, in] -> [M, B, out]."""

    def __init__(self, n_models: int, sizes: list[int]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            BatchedLinear(n_models, sizes[k], sizes[k + 1]) for k in range(len(sizes) - 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for k, layer in enumerate(self.layers):
            x = layer(x)
            if k < len(self.layers) - 1:
                x = F.relu(x)
        return x
