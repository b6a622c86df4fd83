"""The learners' one interface and their registry.

Every algorithm reads top to bottom in its own file and provides:

* ``Config``: a dataclass of its hyper-parameters (validated by :mod:`shoal.config`);
* ``__init__(spec, cfg, seed)`` with a :class:`TeamSpec`;
* ``act(obs [E, P, D], explore) -> actions`` ([E, P] long or [E, P, A] in [-1, 1]);
* ``update(batch) -> dict of floats`` (losses, for logging);
* ``state_dict()`` / ``load_state_dict()`` covering networks, optimisers and RNG streams;
* ``actor``: the decentralized policy network (deployment and ONNX export use it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import torch


@dataclass(frozen=True)
class TeamSpec:
    """What a learner needs to know about the team it controls."""

    n_agents: int
    obs_dim: int
    state_dim: int
    obs_kind: str  # "local" | "global"
    n_slots: int
    discrete: bool
    n_actions: int  # grid size (discrete) or action dimension (continuous)

    @property
    def action_shape(self) -> tuple[int, ...]:
        return () if self.discrete else (self.n_actions,)

    @staticmethod
    def from_env(env, team: str = "pursuer") -> TeamSpec:
        ctx = env.context(team)
        return TeamSpec(
            ctx.n_agents,
            ctx.obs_dim,
            env.state_dim,
            ctx.obs_kind,
            ctx.n_slots,
            ctx.discrete,
            ctx.n_actions,
        )


# The learners' checkpointed parts: networks, their targets, optimisers, RNG, update count.
STATE_PARTS = ("actor", "critic", "target_actor", "target_critic", "actor_opt", "critic_opt")


def attach_networks(
    algo: Any, actor: Any, critic: Any, lr_actor: float, lr_critic: float, seed: int
) -> None:
    """Give a learner its networks, frozen target copies, Adam optimisers, RNG and counter
    (the parts :func:`learner_state` checkpoints)."""
    import copy

    algo.actor, algo.critic = actor, critic
    algo.target_actor = copy.deepcopy(actor)
    algo.target_critic = copy.deepcopy(critic)
    for p in [*algo.target_actor.parameters(), *algo.target_critic.parameters()]:
        p.requires_grad_(False)
    algo.actor_opt = torch.optim.Adam(actor.parameters(), lr=lr_actor)
    algo.critic_opt = torch.optim.Adam(critic.parameters(), lr=lr_critic)
    algo.gen = torch.Generator().manual_seed(seed + 1)
    algo.updates = 0


def learner_state(algo: Any) -> dict[str, Any]:
    """Everything a learner needs to continue bitwise: a deep copy, since optimiser state
    holds live tensors (Adam's step counter is updated in place)."""
    import copy

    state = {k: getattr(algo, k).state_dict() for k in STATE_PARTS}
    return copy.deepcopy({**state, "gen": algo.gen.get_state(), "updates": algo.updates})


def load_learner_state(algo: Any, state: dict[str, Any]) -> None:
    """Inverse of :func:`learner_state` (copies: optimisers keep references into what they
    load, so the caller's dict would otherwise keep changing)."""
    import copy

    state = copy.deepcopy(state)
    for k in STATE_PARTS:
        getattr(algo, k).load_state_dict(state[k])
    algo.gen.set_state(state["gen"])
    algo.updates = int(state["updates"])


class Algorithm(Protocol):
    name: str
    actor: torch.nn.Module

    def act(self, obs: torch.Tensor, explore: bool = True) -> torch.Tensor: ...

    def update(self, batch: Any) -> dict[str, float]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


ALGORITHMS = {
    "mhsa": ("shoal.algos.mhsa", "MARLMHSA"),
    "ac": ("shoal.algos.ac", "ActorCritic"),
    "maddpg": ("shoal.algos.maddpg", "MADDPG"),
}


def registry() -> dict[str, tuple[str, str]]:
    """Algorithm name -> (module, class name); modules are imported on use."""
    return dict(ALGORITHMS)


def algorithm_class(name: str) -> type:
    import importlib

    module, cls = ALGORITHMS[name]
    return getattr(importlib.import_module(module), cls)


def make_algorithm(
    name: str, spec: TeamSpec, cfg: dict[str, Any] | None, seed: int, source: str = "<algo>"
):
    """Build algorithm ``name`` with its validated config."""
    from shoal.config import ConfigError, from_dict

    algos = registry()
    if name not in algos:
        raise ConfigError(
            f"{source}: algo.name: unknown algorithm {name!r}; choose one of {', '.join(algos)}"
        )
    cls = algorithm_class(name)
    config = from_dict(cls.Config, cfg or {}, source, prefix="algo.params.")
    return cls(spec, config, seed)
