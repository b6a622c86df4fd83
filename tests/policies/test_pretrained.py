"""The pretrained pursuer team shipped with the package: named like a run folder everywhere,
a policy without a learner, and it catches the evaders its figures say."""

from __future__ import annotations

import pytest
import torch

from shoal.checkpoint import load_checkpoint
from shoal.cli import main
from shoal.evaluate import env_factory, run_episodes, team_policy
from shoal.make import make_env_for, resolve_policy, team_names
from shoal.policies.learned import load_policy, shipped_teams


def test_the_flagship_team_ships_as_a_policy_without_its_learner():
    teams = shipped_teams()
    assert "p2_mhsa" in teams and "p2_mhsa" in team_names()
    blob = load_checkpoint(teams["p2_mhsa"])
    assert blob["kind"] == "team" and set(blob["algo"]) == {"actor"}  # no critic, no replay
    assert teams["p2_mhsa"].stat().st_size < 200_000
    team = load_policy("p2_mhsa")
    assert team.team_name == "pursuer" and team.cfg.name == "p2_mhsa" and team.cfg.seed == 0
    figures = blob["figures"]
    assert figures["train_episodes"] == team.cfg.train.total_episodes
    assert set(figures["capture_rate"]) >= set(team.cfg.eval.evaders)


def test_the_co_trained_team_ships_as_the_flagship():
    teams = shipped_teams()
    assert "flagship" in team_names() and teams["flagship"] == teams["p2_mhsa_cotrain"]
    team, alias = load_policy("p2_mhsa_cotrain"), load_policy("flagship")
    assert all(torch.equal(alias.weights[k], team.weights[k]) for k in team.weights)
    assert team.cfg.name == "p2_mhsa_cotrain" and team.cfg.train.live_opponent == "p2_evader"
    figures = load_checkpoint(teams["p2_mhsa_cotrain"])["figures"]
    assert figures["train_episodes"] >= team.cfg.train.total_episodes
    assert set(figures["capture_rate"]) >= set(team.cfg.eval.evaders)
    assert min(figures["capture_rate"].values()) >= 0.95  # every shipped evader, flee, sampling
    res = run_episodes(  # and it plays as its figures say (seeded)
        env_factory(team.cfg.scenario, team.cfg.scenario_overrides, evader="adversarial_14"),
        team_policy("flagship", "pursuer"),
        64,
        seed=5,
        record=False,
        progress=False,
    )
    assert res.success_rate >= 0.95


def test_the_pretrained_team_plays_where_a_team_is_named():
    env = make_env_for("p2_mhsa", num_envs=2, opponent="flee")  # its own scenario
    assert env.cfg.actions == "discrete" and tuple(env.external_teams) == ("pursuer",)
    policy, holds = resolve_policy("p2_mhsa", env.team("pursuer"))
    assert not holds
    # it catches flee and the shipped adversarial as its recorded figures say (seeded)
    figures = load_checkpoint(shipped_teams()["p2_mhsa"])["figures"]["capture_rate"]
    cfg = load_policy("p2_mhsa").cfg
    for evader in ("flee", "adversarial"):
        res = run_episodes(
            env_factory(cfg.scenario, cfg.scenario_overrides, evader=evader),
            team_policy("p2_mhsa", "pursuer"),
            64,
            seed=5,
            record=False,
            progress=False,
        )
        assert figures[evader] >= 0.99 and res.success_rate >= 0.95, evader
    with pytest.raises(ValueError, match="p2_mhsa"):  # the error lists it among the names
        resolve_policy("nope", env.team("pursuer"))


def test_export_takes_the_shipped_name(tmp_path, capsys):
    assert main(["export", "p2_mhsa", "--out", str(tmp_path / "exp")]) == 0
    assert (tmp_path / "exp" / "actor.onnx").stat().st_size > 0
    assert "p2_mhsa" in capsys.readouterr().out
