"""Network pieces only learners use (critic inputs, target updates).

The networks that act (actors, encoders, MLP builders) live in :mod:`shoal.policies.actors`,
since loading a run and deploying need them without a learner.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def one_hot_or_value(action: torch.Tensor, n_actions: int, discrete: bool) -> torch.Tensor:
    """Discrete indices [...] -> one-hot [..., A] float; continuous actions pass through."""
    if discrete:
        return F.one_hot(action.long(), n_actions).float()
    return action.float()


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source, in place (Polyak averaging)."""
    targets, sources = list(target.parameters()), list(source.parameters())
    if len(targets) != len(sources):
        raise ValueError(f"soft_update: {len(targets)} target and {len(sources)} source tensors")
    with torch.no_grad():  # one fused call per op over every tensor (same rounding as a loop)
        torch._foreach_mul_(targets, 1 - tau)
        torch._foreach_add_(targets, sources, alpha=tau)
