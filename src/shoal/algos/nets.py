"""Network pieces only learners use (critic inputs, gradient steps, target updates).

The networks that act (actors, encoders, MLP builders) live in :mod:`shoal.policies.actors`,
since loading a run and deploying need them without a learner.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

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


def gradient_step(
    opt: torch.optim.Optimizer,
    loss: torch.Tensor,
    params: Iterable[nn.Parameter],
    max_norm: float,
    foreach: bool | None = None,
    clip: Callable[[list[nn.Parameter], float], object] | None = None,
) -> None:
    """One optimiser step on ``loss``: gradients zeroed, back-propagated, their norm over
    ``params`` clipped to ``max_norm`` (the global norm, or ``clip(params, max_norm)``), then
    ``opt.step()``. ``foreach`` as in ``clip_grad_norm_`` (True: fused calls, the same maths)."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    params = list(params)
    if clip is None:
        nn.utils.clip_grad_norm_(params, max_norm, foreach=foreach)
    else:
        clip(params, max_norm)
    opt.step()
