"""Self-play rounds, their resumption, the cross-play record, and exploitability (tiny runs)."""

from __future__ import annotations

import json

import pytest
import torch
import yaml

from shoal.cli import main
from shoal.config import load_experiment, to_dict
from shoal.train.runner import Runner
from shoal.train.selfplay import (
    SelfPlayPlan,
    capture_at,
    curve_summary,
    exploit,
    exploit_curve,
    exploit_seeds,
    selfplay,
    team_scenario,
    team_task,
)

TINY = {
    "train.total_episodes": 16,
    "train.num_envs": 4,
    "train.eval_every": 8,
    "train.eval_episodes": 4,
    "eval.episodes": 6,
    "algo.params.warmup_steps": 32,
    "algo.params.batch_size": 16,
    "algo.params.buffer_size": 2000,
    "algo.params.hidden": 16,
    "algo.params.heads": 2,
    "train.time_limit_s": None,
}
SCEN = {"scenario_overrides.max_steps": 12}


def test_selfplay_round_writes_its_record_and_resumes(tmp_path):
    plan = SelfPlayPlan(
        pursuer_config="p2_mhsa",
        evader_config="p2_evader",
        rounds=1,
        pool=["flee", "sampling"],
        seed=0,
        pursuer_overrides={**TINY, **SCEN},
        evader_overrides=dict(TINY),
        crossplay_episodes=8,
    )
    out = tmp_path / "sp"
    # a pursuer phase already started (as after a Ctrl-C): self-play resumes it
    cfg = load_experiment("p2_mhsa", {**TINY, **SCEN, "evader": ["flee", "sampling"]})
    Runner(cfg, out / "round0" / "pursuers", progress=False).run(max_iterations=5)
    logs: list[str] = []
    res = selfplay(plan, out, progress=False, log=logs.append)
    assert any("resuming" in line for line in logs)
    assert res["pursuers"] == ["round0 pursuers"]
    assert res["evaders"] == ["flee", "sampling", "round0 evader"]
    assert all(0.0 <= v <= 1.0 for v in res["capture_rate"][0]) and res["episodes"] == 8
    for name in ("crossplay.json", "crossplay.png", "evader_latest.pt", "selfplay.json"):
        assert (out / name).stat().st_size > 0, name
    evader_cfg = json.loads((out / "round0" / "evader" / "eval.json").read_text())
    assert evader_cfg["team"] == "evader"
    # the evader run's survival time over its training (the pursuers' run has none)
    assert (out / "round0" / "evader" / "survival_vs_episodes.png").stat().st_size > 0
    assert not (out / "round0" / "pursuers" / "survival_vs_episodes.png").exists()
    # the pursuers of round 0 trained against the pool; a rerun does nothing and agrees
    again = selfplay(plan, out, progress=False, log=logs.append)
    assert again == res
    # another plan into the same folder is refused
    other = SelfPlayPlan(**{**plan.__dict__, "rounds": 3})
    try:
        selfplay(other, out, progress=False)
    except ValueError as exc:
        assert "other settings" in str(exc)
    else:
        raise AssertionError("a changed plan was accepted")


def test_exploit_against_a_scripted_team(tmp_path):
    res = exploit(
        "pure-pursuit",
        tmp_path / "ex",
        budget_episodes=16,
        seed=1,
        episodes=10,
        overrides={"max_steps": 12},
    )
    assert res["team"] == "pure-pursuit" and res["budget_episodes"] == 16 and res["seed"] == 1
    # the curve ends in the final evaluation; its picture is written beside exploit.json
    assert res["curve"][-1]["final"] and res["curve"][-1]["success_rate"] == res["success_rate"]
    assert (tmp_path / "ex" / "exploit_curve.png").stat().st_size > 0
    lo, hi = res["success_rate_ci"]
    assert lo <= res["success_rate"] <= hi and res["episodes"] == 10
    saved = json.loads((tmp_path / "ex" / "exploit.json").read_text())
    assert saved["success_rate"] == res["success_rate"]
    with pytest.raises(ValueError, match="other settings"):  # another budget, same folder
        exploit("pure-pursuit", tmp_path / "ex", budget_episodes=24, seed=1, episodes=10)
    # the default unit: env steps (10 batched steps of p2_evader's 32 envs)
    steps = exploit(
        "pure-pursuit",
        tmp_path / "ex2",
        budget_steps=320,
        seed=1,
        episodes=10,
        overrides={"max_steps": 12},
    )
    blob = torch.load(tmp_path / "ex2" / "evader" / "checkpoints" / "last.pt", weights_only=True)
    assert blob["counters"]["env_steps"] == 320 and steps["budget_steps"] == 320


def test_exploit_curve_reads_the_attack_as_it_trains(tmp_path):
    run = tmp_path / "evader"
    run.mkdir()
    rows = [(100_000, 1.0), (400_000, 0.95), (700_000, 0.6), (1_000_000, 0.45), (1_500_000, 0.3)]
    lines = ["episodes,env_steps,success_rate,success_rate_lo,success_rate_hi"]
    lines += [f"{k},{s},{c},{c - 0.05},{min(1, c + 0.05)}" for k, (s, c) in enumerate(rows)]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    final = {"success_rate": 0.25, "success_rate_ci": [0.2, 0.3]}
    curve = exploit_curve(run, final, 1_600_000)
    assert [p["env_steps"] for p in curve] == [s for s, _ in rows] + [1_600_000]
    assert curve[-1]["final"] and curve[-1]["success_rate"] == 0.25
    assert curve[2]["success_rate_lo"] == pytest.approx(0.55)
    summary = curve_summary(curve, 1_600_000)
    at = summary["capture_at_steps"]
    assert at["400000"] == 0.95 and at["800000"] == 0.6 and at["1600000"] == 0.25
    assert at["3200000"] is None  # the attack did not run that long
    assert summary["first_steps_below"] == {"90": 700_000, "50": 1_000_000}
    assert capture_at(curve, 50_000) is None  # no evaluation that early
    never = curve_summary(
        exploit_curve(run, {"success_rate": 0.97, "success_rate_ci": [0.9, 1]}, None), None
    )
    assert never["first_steps_below"]["50"] == 1_000_000


def test_exploit_over_seeds_reports_the_worst(tmp_path):
    kw = {"budget_episodes": 16, "episodes": 10, "overrides": {"max_steps": 12}}
    res = exploit_seeds("pure-pursuit", tmp_path / "ex", [1, 2], **kw)
    rates = [r["success_rate"] for r in res["per_seed"]]
    assert [r["seed"] for r in res["per_seed"]] == [1, 2] and res["seeds"] == [1, 2]
    assert res["success_rate"] == min(rates) and res["mean_success_rate"] == sum(rates) / 2
    assert res["seed"] == res["per_seed"][rates.index(min(rates))]["seed"]
    for s in (1, 2):  # each seed's own best response, the same as a one-seed exploit
        one = exploit("pure-pursuit", tmp_path / f"one{s}", seed=s, **kw)
        assert (tmp_path / "ex" / f"seed{s}" / "exploit.json").is_file()
        assert one["success_rate"] == res["per_seed"][s - 1]["success_rate"]
    saved = json.loads((tmp_path / "ex" / "exploit.json").read_text())
    assert saved["success_rate"] == res["success_rate"] and len(saved["per_seed"]) == 2
    with pytest.raises(ValueError, match="distinct"):
        exploit_seeds("pure-pursuit", tmp_path / "ex3", [1, 1], **kw)


def test_exploit_against_a_team_ensemble(tmp_path):
    # two scripted teams, one drawn per episode per env: the attacker trains against both
    res = exploit(
        ["pure-pursuit", "voronoi"],
        tmp_path / "ens",
        budget_episodes=16,
        seed=1,
        episodes=10,
        overrides={"max_steps": 12},
    )
    assert res["team"] == "pure-pursuit,voronoi" and res["members"] == ["pure-pursuit", "voronoi"]
    cfg = load_experiment(tmp_path / "ens" / "evader" / "config.yaml")
    assert cfg.train.opponent_run == ["pure-pursuit", "voronoi"]
    assert 0.0 <= res["success_rate"] <= 1.0 and res["episodes"] == 10
    # a one-member list is the plain team
    one = exploit(["pure-pursuit"], tmp_path / "one", budget_episodes=16, seed=1, episodes=10)
    assert one["team"] == "pure-pursuit" and one["members"] == ["pure-pursuit"]


def test_team_scenario_of_run_folders(tmp_path):
    def run_folder(name, overrides):
        run = tmp_path / name
        run.mkdir()
        cfg = load_experiment("p2_mhsa", {"scenario_overrides": overrides})
        (run / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg)))
        return str(run)

    a = run_folder("a", {"actions": "discrete", "n_pursuers": 3})
    b = run_folder("b", {"actions": "discrete", "n_pursuers": 3})
    c = run_folder("c", {"actions": "discrete", "n_pursuers": 4})
    assert team_scenario(a) == {**load_experiment("p2_mhsa").scenario_overrides, "n_pursuers": 3}
    assert team_scenario([a, "voronoi", b]) == team_scenario(a)
    assert team_scenario(["voronoi", "pronav"]) == {}
    # the shipped pretrained team: the scenario it was trained on
    assert team_scenario("p2_mhsa")["actions"] == "discrete"
    with pytest.raises(ValueError, match="must share one scenario"):
        team_scenario([a, c])


def test_exploit_command_line_errors(tmp_path, capsys):
    assert main(["exploit", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "not a run folder nor a scripted or pretrained team" in capsys.readouterr().err
    assert main(["exploit", "voronoi", "--budget-episodes", "0", "--out", str(tmp_path)]) == 2
    assert main(["exploit", "voronoi", "--seed", "3", "3", "--out", str(tmp_path)]) == 2
    assert "distinct seeds" in capsys.readouterr().err
    assert main(["exploit", "voronoi,nope", "--out", str(tmp_path / "x")]) == 2
    assert "'nope': not a run folder" in capsys.readouterr().err
    assert main(["exploit", "voronoi,voronoi", "--out", str(tmp_path / "x")]) == 2
    assert "name each ensemble member once" in capsys.readouterr().err
    assert not (tmp_path / "evader").exists() and not (tmp_path / "x").exists()


def test_selfplay_command_checks_the_pool_before_training(tmp_path, capsys):
    out = tmp_path / "sp"
    # without --pool the pursuer config's own evader pool is the initial pool
    assert main(["selfplay", "p2_mhsa", "evader=[flee,nope]", "--out", str(out)]) == 2
    assert "unknown evader 'nope'" in capsys.readouterr().err
    assert main(["selfplay", "p2_mhsa", "--pool", "sampling,nope2", "--out", str(out)]) == 2
    assert "unknown evader 'nope2'" in capsys.readouterr().err
    assert not out.exists()


def test_crossplay_command_writes_the_matrix(tmp_path):
    out = tmp_path / "cp"
    argv = ["crossplay", "--pursuers", "voronoi,random", "--evaders", "stationary,random"]
    assert main([*argv, "--episodes", "6", "--out", str(out)]) == 0
    res = json.loads((out / "crossplay.json").read_text())
    assert res["pursuers"] == ["voronoi", "random"] and res["evaders"] == ["stationary", "random"]
    rates = res["capture_rate"]
    assert rates[0][0] == 1.0  # every scripted team catches a stationary evader
    assert rates[0][0] >= rates[1][0]
    assert (out / "crossplay.png").stat().st_size > 0


def test_a_best_response_plays_the_team_s_own_scenario_p1_too(tmp_path):
    """A p1 team (global observations, P1's rewards) is attacked on p1: the attacker takes
    the team's scenario name, not only its overrides."""
    p1 = {**{k: v for k, v in TINY.items() if k != "algo.params.heads"}, **SCEN}
    run = tmp_path / "p1run"
    Runner(load_experiment("p1_maddpg", p1), run, progress=False).run()
    assert team_task(str(run))[0] == "p1" and team_task("voronoi") == (None, {})
    res = exploit(str(run), tmp_path / "ex", budget_steps=64, seed=0, episodes=4)
    cfg = load_experiment(tmp_path / "ex" / "evader" / "config.yaml")
    assert cfg.scenario == "p1" and 0.0 <= res["success_rate"] <= 1.0
