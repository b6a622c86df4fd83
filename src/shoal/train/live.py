"""A live opponent: a learner of the other team that trains inside the opponent pool while
the team trains (co-training against an adaptive attacker).

A pool of frozen evaders teaches a team to beat what those evaders do; a best response
trained afterwards against the frozen team then finds what none of them did. A live
opponent is a pool member that keeps learning against the current team: every env slot
drawn to it plays its learner's exploring actions, and after each batched step its learner
stores the transitions of its own slots (``EnvStep.rows``) and runs the updates due. With
fixed share of the episodes (``train.live_share``): by prioritized draws alone a starting
learner, which loses nearly every game, would almost never be drawn and so never learn (seen:
with a pool weight instead of a share, it played 1.8 % of the slots and won 1 % of its games).

Only replay learners can play it: the slots it plays change every episode, so it sees a
varying number of envs per step (a rollout buffer needs all of them). Its learner, replay and
RNG are saved in the run's checkpoints (resumes are bitwise); at the end of training its actor
is written as ``live_opponent.pt`` (an actor file: usable wherever an evader is named).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from shoal.algos.base import Learner, env_step, make_learner
from shoal.checkpoint import save_checkpoint
from shoal.config import ConfigError, ExperimentConfig, load_experiment
from shoal.env.core import PursuitEnv, Team
from shoal.policies.actors import actor_record
from shoal.policies.mixture import MixturePolicy

LIVE_NAME = "live"  # its label in the pool (win rates, logs)
LIVE_FILE = "live_opponent.pt"  # its actor at the end of training, in the run folder
SEED_OFFSET = 7919  # its learner's seed: the run's seed + this (its own streams)


class LiveOpponent:
    """The live pool member of ``env``'s ``team`` (the learning team's opponent).

    ``recipe``: the experiment (name or YAML) whose ``algo`` section trains it, with
    ``train.team`` equal to ``team``; ``share``: the fraction of episodes (env slots drawn)
    it plays, fixed whatever the prioritized draws give the other members.
    Call :meth:`before_step` before and :meth:`after_step` after every ``env.step``.
    """

    def __init__(
        self,
        env: PursuitEnv,
        team: str,
        recipe: str,
        share: float,
        seed: int,
        source: str = "train.live_opponent",
    ) -> None:
        pool = env.policies.get(team)
        if not isinstance(pool, MixturePolicy):
            raise ConfigError(
                f"{source}: a live opponent plays inside a pool of {team}s; name a pool "
                f"(a list or a {{spec: weight}} map), not one {team}"
            )
        try:
            cfg: ExperimentConfig = load_experiment(recipe)
        except (OSError, ConfigError) as exc:
            raise ConfigError(f"{source}: {recipe!r}: {exc}") from None
        if cfg.train.team != team:
            raise ConfigError(
                f"{source}: {recipe!r} trains the {cfg.train.team} team; the opponent here "
                f"is the {team} team"
            )
        self.team: Team = env.team(team)
        self.recipe = recipe
        self.learner: Learner = make_learner(
            cfg.algo.name,
            self.team,
            cfg.algo.params,
            seed + SEED_OFFSET,
            env.num_envs,
            source=f"{source} {recipe!r}",
        )
        if type(self.learner).capabilities.on_policy:
            raise ConfigError(
                f"{source}: {recipe!r} uses {cfg.algo.name}, an on-policy learner; a live "
                "opponent plays a changing set of env slots, which only replay learners "
                "(mhsa, mhsa-p2, ac, maddpg, qmix) can learn from"
            )
        self.algo = cfg.algo.name
        self.pool = pool
        self.index = pool.add_member(self, share, LIVE_NAME)
        self.env_steps = 0  # transitions it stored (one per env slot-step it played)
        self._assignment: torch.Tensor | None = None
        self._actions: torch.Tensor | None = None
        self.last_losses: dict[str, float] = {}

    # -- the pool member ----------------------------------------------------------------------

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [E', n, D] of its slots -> its exploring actions (kept for :meth:`after_step`)."""
        self._actions = self.learner.act(obs, None, explore=True)
        return self._actions

    # -- the runner's hooks -------------------------------------------------------------------

    def before_step(self) -> None:
        """Note which slots play it in the coming step (the env redraws finished ones)."""
        a = self.pool.assignment
        self._assignment = None if a is None else a.clone()
        self._actions = None

    def after_step(
        self,
        obs: dict[str, torch.Tensor],
        state: torch.Tensor,
        rewards: torch.Tensor,
        next_obs: dict[str, torch.Tensor],
        next_state: torch.Tensor,
        terminated: torch.Tensor,
        truncated: torch.Tensor,
        info: dict[str, Any],
    ) -> dict[str, float]:
        """Store its slots' transitions of the step just taken (the arguments are the step's,
        as for the learning team) and run its updates; returns their losses ({} if none)."""
        if self._assignment is None or self._actions is None:
            return {}
        idx = (self._assignment == self.index).nonzero().view(-1)
        if idx.numel() == 0:
            return {}
        act = self._actions
        full = act.new_zeros((terminated.shape[0], *act.shape[1:]))
        full.index_copy_(0, idx.to(act.device), act)
        step = env_step(
            self.team, obs, state, full, rewards, next_obs, next_state, terminated, truncated, info
        ).rows(idx)
        self.learner.process_env_step(step)
        self.env_steps += int(idx.numel())
        self._actions = None
        losses = self.learner.update()
        if not all(math.isfinite(v) for v in losses.values()):
            raise FloatingPointError(
                f"the live opponent's loss is not finite at update {self.learner.updates}: {losses}"
            )
        if losses:
            self.last_losses = losses
        return losses

    # -- records --------------------------------------------------------------------------------

    def win_rate(self) -> float:
        """Its win rate against the learning team (decayed with prioritized draws, over every
        game with uniform ones; 1/2 before any game)."""
        return float(self.pool.win_rates()[self.index])

    def summary(self) -> dict[str, Any]:
        """What eval.json records of it."""
        return {
            "recipe": self.recipe,
            "algo": self.algo,
            "env_steps": self.env_steps,
            "updates": self.learner.updates,
            "win_rate": round(self.win_rate(), 4),
            "file": LIVE_FILE,
        }

    def export(self, path: str | Path, source_run: str) -> Path:
        """Write its actor as an actor file (what ``evader=PATH`` loads)."""
        actor = self.learner.actor
        save_checkpoint(
            Path(path),
            {
                "kind": "actor",
                "actor_record": actor_record(actor),
                "actor": actor.state_dict(),
                "team": self.team.describe(),
                "source_run": source_run,
                "algo": self.algo,
            },
        )
        return Path(path)

    def state_dict(self) -> dict[str, Any]:
        """Its learner (networks, optimisers, replay, RNG) and counters."""
        return {"learner": self.learner.state_dict(), "env_steps": self.env_steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict`."""
        self.learner.load_state_dict(state["learner"])
        self.env_steps = int(state["env_steps"])
