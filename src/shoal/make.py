"""Names -> things, resolved above the env core: evaders, pursuer teams, run folders, envs.

A policy spec is one of:

* a scripted name (evaders: ``stationary``, ``random``, ``flee``, ``sampling``; pursuer
  teams: ``random``, ``pure-pursuit``, ``pronav``, ``voronoi``, ``encircle``);
* a shipped learned evader: ``adversarial`` and the others in ``policies/data``
  (:func:`~shoal.policies.learned.shipped_evaders`); a shipped pretrained pursuer team:
  ``p2_mhsa`` (:func:`~shoal.policies.learned.shipped_teams`);
* a training run folder (the run's policy checkpoint, ``best.pt`` or ``last.pt`` as its config's
  ``train.policy_checkpoint`` says) or an exported actor file (``.pt``);
* any callable from the team's observations [E, n, D] to its actions;
* a pool of them, ``{spec: weight, ...}`` or ``[spec, ...]`` (equal weights): one member is
  drawn per episode per env slot (:class:`~shoal.policies.mixture.MixturePolicy`);
* ``"agent"`` or ``None``: the caller plays the team.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from shoal.config import ScenarioConfig, merge_scenario_overrides
from shoal.env.core import Policy, PursuitEnv, Team, make_core_env
from shoal.policies.evaders import EVADERS, HOLDS_POSITION, make_evader
from shoal.policies.learned import (
    TrainedTeam,
    load_actor_file,
    load_adversarial,
    load_policy,
    shipped_evaders,
    shipped_teams,
)
from shoal.policies.mixture import MixturePolicy
from shoal.policies.pursuers import PURSUERS, make_pursuers

PolicySpec = (
    str | Path | Callable[[torch.Tensor], torch.Tensor] | list[str] | dict[str, float] | None
)


def evader_names() -> list[str]:
    """Every evader name :func:`resolve_policy` knows (besides paths and callables)."""
    return [*EVADERS, *shipped_evaders()]


def pursuer_names() -> list[str]:
    """Every scripted pursuer team name."""
    return list(PURSUERS)


def team_names() -> list[str]:
    """Every pursuer team name :func:`resolve_policy` knows: the scripted teams and the
    pretrained ones shipped with the package (besides paths and callables)."""
    return [*PURSUERS, *shipped_teams()]


def resolve_policy(
    spec: PolicySpec, team: Team, generator: torch.Generator | None = None
) -> tuple[Policy, bool]:
    """The policy ``spec`` names for ``team``, and whether it holds its robots in place.

    Raises ValueError naming the allowed names for an unknown one.
    """
    if callable(spec):
        return spec, False
    if isinstance(spec, list | tuple | dict):
        return resolve_mixture(spec, team, generator), False
    if not isinstance(spec, str | Path):
        raise ValueError(f"{team.name} policy: expected a name, a path or a callable, got {spec!r}")
    text = str(spec)
    scripted = EVADERS if team.name == "evader" else PURSUERS
    if text in scripted:
        if team.name == "evader":
            return make_evader(text, team, generator), text in HOLDS_POSITION
        return make_pursuers(text, team, generator), False
    if team.name == "evader" and text in shipped_evaders():
        return load_adversarial(team, text), False
    path = Path(text)
    if team.name == "pursuer" and text in shipped_teams() and not path.exists():
        return load_policy(text).policy_for(team), False
    if path.is_dir():
        return load_policy(path).policy_for(team), False
    if path.is_file():
        return load_actor_file(path, team), False
    names = evader_names() if team.name == "evader" else team_names()
    raise ValueError(
        f"unknown {team.name} {'' if team.name == 'evader' else 'team '}{text!r}; choose one "
        f"of {', '.join(names)}, a run folder or an exported actor file"
    )


def resolve_mixture(
    spec: list[str] | tuple[str, ...] | dict[str, float],
    team: Team,
    generator: torch.Generator | None = None,
) -> MixturePolicy:
    """A pool of policies (``{spec: weight}`` or ``[spec, ...]``), one drawn per episode per
    env slot. Members that hold their robots in place (``stationary``) are refused: the env
    holds a whole team or none."""
    items = list(spec.items()) if isinstance(spec, dict) else [(s, 1.0) for s in spec]
    if not items:
        raise ValueError(f"{team.name} pool: empty; name at least one policy")
    members, names = [], []
    for name, _ in items:
        if isinstance(name, list | tuple | dict):
            raise ValueError(f"{team.name} pool: members must be names or paths, got {name!r}")
        policy, holds = resolve_policy(name, team, generator)
        if holds:
            raise ValueError(f"{team.name} pool: {name!r} holds its place; it cannot be pooled")
        members.append(policy)
        names.append(str(name))
    bools = [name for name, w in items if isinstance(w, bool)]
    if bools:
        raise ValueError(
            f"{team.name} pool: the weight of {bools[0]!r} is a bool; weights are numbers "
            "(e.g. {flee: 1.0})"
        )
    try:
        weights = [float(w) for _, w in items]
    except (TypeError, ValueError):
        raise ValueError(f"{team.name} pool: weights must be numbers, got {spec!r}") from None
    return MixturePolicy(members, weights, names, generator, team=team.name)


def attach(env: PursuitEnv, team: str, spec: PolicySpec) -> None:
    """Let ``env`` play ``team`` with the policy ``spec`` names (``"agent"``/None: the caller)."""
    if spec is None or spec == "agent":
        env.set_policy(team, None)
        return
    policy, holds = resolve_policy(spec, env.team(team), env.policy_gens[team])
    env.set_policy(team, policy, holds_position=holds)


def make_env(
    scenario: str | ScenarioConfig = "p2",
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    evader: PolicySpec = "flee",
    pursuers: PolicySpec = None,
    **overrides: Any,
) -> PursuitEnv:
    """A :class:`PursuitEnv` with its policies resolved by name (see the module docstring).

    ``evader`` (default ``flee``) and ``pursuers`` (default: the caller plays them) are
    policy specs; ``overrides`` are scenario fields (validated).
    """
    env = make_core_env(scenario, num_envs=num_envs, device=device, **overrides)
    attach(env, "evader", evader)
    attach(env, "pursuer", pursuers)
    return env


def make_env_for(
    run: str | Path | TrainedTeam,
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    opponent: PolicySpec = None,
    **overrides: Any,
) -> PursuitEnv:
    """The env a trained team was trained for: its scenario and ``scenario_overrides``
    (``actions``, team size, ...), the team played by the caller, the other team by
    ``opponent`` (default: the run's own opponent, its ``evader`` pool for a pursuer run).
    ``overrides`` change scenario fields on top (validated)."""
    team = run if isinstance(run, TrainedTeam) else load_policy(run)
    cfg = team.cfg
    scen = merge_scenario_overrides(cfg.scenario_overrides, overrides)
    if team.team_name == "pursuer":
        other = cfg.evader if opponent is None else opponent
        return make_env(cfg.scenario, num_envs, device, evader=other, pursuers=None, **scen)
    other = cfg.train.opponent_run if opponent is None else opponent
    return make_env(cfg.scenario, num_envs, device, evader=None, pursuers=other, **scen)


__all__ = [
    "PolicySpec",
    "attach",
    "make_env_for",
    "resolve_mixture",
    "evader_names",
    "make_env",
    "pursuer_names",
    "resolve_policy",
    "team_names",
]
