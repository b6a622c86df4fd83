"""The runner's loop with a recording learner: what it hands the learner, step by step, for
either team, and how it counts episodes and successes."""

from __future__ import annotations

import pytest
import torch

from shoal.algos.base import Capabilities, EnvStep
from shoal.config import load_experiment
from shoal.policies.actors import Actor
from shoal.train import runner as runner_mod
from shoal.train.runner import Runner


class Recorder:
    """A learner that plays random actions and records every call."""

    name = "recorder"
    capabilities = Capabilities(True, True, False, False)

    def __init__(self, team, seed: int) -> None:
        self.team = team
        self.gen = torch.Generator().manual_seed(seed)
        self.acted: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.steps: list[EnvStep] = []
        self.updates = 0
        self.actor = Actor(team.obs_kind, team.obs_dim, team.n_slots, 8, team.n_actions, True)

    def act(self, obs, state, explore=True):
        self.acted.append((obs.clone(), state.clone()))
        E, n = obs.shape[:2]
        return torch.randint(0, self.team.n_actions, (E, n), generator=self.gen)

    def process_env_step(self, step: EnvStep) -> None:
        self.steps.append(step)

    def update(self) -> dict[str, float]:
        self.updates += 1
        return {"critic_loss": 0.0}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


def recording_runner(tmp_path, monkeypatch, team: str = "pursuer", **train):
    holder = {}

    def fake(name, t, params, seed, num_envs, source="algo"):
        holder["learner"] = Recorder(t, seed)
        return holder["learner"]

    monkeypatch.setattr(runner_mod, "make_learner", fake)
    over = {
        "scenario_overrides": {"actions": "discrete", "max_steps": 5},
        "train": {"num_envs": 6, "eval_every": 10_000, "total_episodes": 10_000, **train},
    }
    if team == "evader":
        over["train"].update(team="evader", opponent_run="voronoi", curriculum=False)
    cfg = load_experiment(None, over)
    return Runner(cfg, tmp_path / "run", progress=False), holder


@pytest.mark.parametrize("team", ["pursuer", "evader"])
def test_runner_hands_the_learner_a_consistent_stream(tmp_path, monkeypatch, team):
    runner, holder = recording_runner(tmp_path, monkeypatch, team)
    runner.run(max_iterations=12)
    rec: Recorder = holder["learner"]
    assert len(rec.acted) == len(rec.steps) == 12 and rec.updates == 12
    n = 3 if team == "pursuer" else 1
    for t, step in enumerate(rec.steps):
        obs, state = rec.acted[t]
        assert torch.equal(step.obs, obs) and torch.equal(step.state, state)
        assert step.obs.shape == (6, n, runner.team.obs_dim) and step.rewards.shape == (6, n)
        if t + 1 < len(rec.steps):  # what the learner acts on next is what the env returned
            assert torch.equal(rec.acted[t + 1][0], step.next_obs)
            assert torch.equal(rec.acted[t + 1][1], step.next_state)
        done = step.done
        if bool(done.any()):  # finished envs: the final observation differs from the reset one
            boot, _ = step.bootstrap_obs()
            assert torch.equal(boot[done], step.final_obs[done])
            assert not torch.equal(boot[done], step.next_obs[done])
    dones = sum(int(s.done.sum()) for s in rec.steps)
    assert runner.episodes == dones > 0
    wins = sum(int(runner.team.success(s.terminated, s.truncated)[s.done].sum()) for s in rec.steps)
    window = runner.success_window
    assert len(window) == dones and sum(window) == wins


def test_evader_success_is_escape(tmp_path, monkeypatch):
    runner, _ = recording_runner(tmp_path, monkeypatch, "evader")
    t = runner.team
    term = torch.tensor([True, False, False])
    trunc = torch.tensor([False, True, False])
    assert t.success(term, trunc).tolist() == [False, True, False]
    assert runner.env.team("pursuer").success(term, trunc).tolist() == [True, False, False]
