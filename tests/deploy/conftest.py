"""Tiny real training runs and their exports, shared by the deployment tests (session scope:
each is trained once, in a few seconds)."""

from __future__ import annotations

import pytest

from shoal.config import load_experiment
from shoal.deploy.export import export_run
from shoal.train.runner import Runner

TINY_PARAMS = {"hidden": 16, "warmup_steps": 8, "batch_size": 8, "buffer_size": 400}
TINY_TRAIN = {"num_envs": 4, "eval_every": 10_000, "eval_episodes": 4, "total_episodes": 10_000}


def tiny_run(root, name: str, config: str | None, actions: str, **params) -> tuple:
    """A run trained for 12 iterations (a few updates) and its export folder."""
    over = {
        "scenario_overrides": {"actions": actions, "max_steps": 15},
        "train": {**TINY_TRAIN, "curriculum": False},
        "algo": {"params": {**TINY_PARAMS, **params}},
    }
    cfg = load_experiment(config, over)
    run = root / name
    Runner(cfg, run, progress=False).run(max_iterations=12)
    return run, export_run(run, root / f"{name}_export")


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """{"discrete": (run, export), "continuous": ..., "maddpg": ...}: MHSA on P2 with grid
    actions (the flagship's actor), MHSA on P2 with continuous actions (tanh-Gaussian), and
    MADDPG on P1 (deterministic, global observations, tail-beat model)."""
    root = tmp_path_factory.mktemp("deploy_runs")
    return {
        "discrete": tiny_run(root, "discrete", None, "discrete", heads=2),
        "continuous": tiny_run(root, "continuous", None, "continuous", heads=2),
        "maddpg": tiny_run(root, "maddpg", "p1_maddpg", "continuous"),
    }
