"""Small shared test helpers (importable from any test folder: pytest's pythonpath has tests/)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from shoal.config import deep_merge, load_experiment
from shoal.evaluate import env_factory, run_episodes
from shoal.policies import make_pursuers
from shoal.train.runner import Runner


@dataclass(frozen=True)
class TeamStub:
    """The plain fields of a :class:`shoal.env.core.Team` that learners read, for unit tests
    with made-up sizes (a real Team also carries the motion model and limits)."""

    n_agents: int
    obs_dim: int
    state_dim: int
    obs_kind: str
    n_slots: int
    discrete: bool
    n_actions: int
    name: str = "pursuer"

    @property
    def action_shape(self) -> tuple[int, ...]:
        return () if self.discrete else (self.n_actions,)

    @property
    def agents(self) -> slice:
        return slice(0, self.n_agents)


# The curriculum's first task (wide capture radius, slow evader), where a few hundred episodes
# are enough to learn to chase (tests/train/test_train.py's beats-a-random-team test).
WIDE_NET = {
    "actions": "discrete",
    "boundary_weight": 0.1,
    "capture_radius": 0.6,
    "evader_speed_factor": 0.6,
    "evader_yaw_factor": 1.0,
}


def wide_net_success(
    config: str, episodes: int, run_dir: Path, params: dict | None = None
) -> tuple[float, float]:
    """Train experiment ``config`` for ``episodes`` on the wide-net task (no curriculum);
    returns (its success vs flee, the random team's), 100 full-task episodes each, seed 1."""
    cfg = load_experiment(
        config,
        {
            "scenario_overrides": WIDE_NET,
            "algo": {"params": params or {}},
            "train": {
                "total_episodes": episodes,
                "eval_every": episodes,
                "eval_episodes": 50,
                "curriculum": False,
                "time_limit_s": None,
            },
        },
    )
    runner = Runner(cfg, run_dir, progress=False)
    runner.run()
    learned = runner.evaluate("flee", 100, seed=1)
    rand = run_episodes(
        env_factory(runner.scenario, evader="flee"),
        lambda env: make_pursuers("random", env.team("pursuer"), torch.Generator().manual_seed(0)),
        100,
        seed=1,
        record=False,
        progress=False,
    )
    return learned.success_rate, rand.success_rate


# A tiny training run (seconds): the flagship's config with small nets, envs and episodes.
TINY = {
    "scenario_overrides": {
        "actions": "discrete",
        "max_steps": 15,
        "curriculum": {"window": 4, "threshold": 0.1},
    },
    "train": {
        "num_envs": 4,
        "eval_every": 8,
        "eval_episodes": 4,
        "total_episodes": 100000,
    },
    "algo": {
        "params": {
            "hidden": 16,
            "heads": 2,
            "warmup_steps": 48,
            "batch_size": 32,
            "buffer_size": 4000,
        }
    },
}


def tiny(**extra):
    return load_experiment(None, deep_merge(TINY, extra) if extra else TINY)


def params(trainer):
    sd = trainer.learner.state_dict()
    return {
        f"{net}.{k}": v
        for net in ("actor", "critic", "target_actor", "target_critic")
        for k, v in sd[net].items()
    }
