"""Training: resume exactness, checkpoints, divergence handling, a short run that learns."""

import math
import signal
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
import yaml

from helpers import params, tiny
from shoal.checkpoint import CheckpointError, load_checkpoint
from shoal.config import ConfigError, load_experiment, to_dict
from shoal.env.pettingzoo import parallel_env
from shoal.evaluate import env_factory, run_episodes
from shoal.policies import make_pursuers
from shoal.policies.learned import load_policy, policy_checkpoint
from shoal.policies.mixture import MixturePolicy
from shoal.train.finish import episodes_to_convergence, finish_run
from shoal.train.runner import Runner, TrainingDiverged, resume_runner


@pytest.mark.parametrize("evader", ["flee", "random"])
def test_resumed_run_matches_uninterrupted_run_bitwise(tmp_path, evader):
    full = Runner(tiny(evader=evader), tmp_path / "full", progress=False)
    full.run(max_iterations=60)
    part = Runner(tiny(evader=evader), tmp_path / "part", progress=False)
    part.run(max_iterations=25)
    resumed = resume_runner(tmp_path / "part", progress=False)
    resumed.run(max_iterations=35)
    assert resumed.episodes == full.episodes and resumed.env_steps == full.env_steps
    assert resumed.curriculum.stage == full.curriculum.stage
    assert full.learner.updates > 0
    assert torch.equal(resumed.env.pose, full.env.pose)  # the evader's RNG was restored too
    a, b = params(full), params(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # the checkpoint is weights-only loadable and carries the curriculum stage
    blob = torch.load(tmp_path / "part" / "checkpoints" / "last.pt", weights_only=True)
    assert blob["curriculum"]["stage"] == resumed.curriculum.stage


def test_prioritized_pool_run_resumes_bitwise_and_needs_a_pool(tmp_path):
    cfg = tiny(evader=["flee", "random"], train={"opponent_sampling": "pfsp"})
    full = Runner(cfg, tmp_path / "full", progress=False)
    full.run(max_iterations=60)
    pool = full.env.policies["evader"]
    assert pool.prioritized and pool.games.sum() > 0  # the training pool counts its games
    assert not pool.probs.equal(pool.base)
    for env in full._eval_envs.values():  # evaluations play the pool's own weights
        assert not env.policies["evader"].prioritized
    part = Runner(cfg, tmp_path / "part", progress=False)
    part.run(max_iterations=25)
    resumed = resume_runner(tmp_path / "part", progress=False)
    resumed.run(max_iterations=35)
    assert torch.equal(resumed.env.policies["evader"].wins, pool.wins)
    assert torch.equal(resumed.env.pose, full.env.pose)
    a, b = params(full), params(resumed)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    one = Runner(tiny(evader="flee", train={"opponent_sampling": "pfsp"}), tmp_path / "1")
    assert not isinstance(one.env.policies["evader"], MixturePolicy)  # one opponent: as it is


def test_corrupt_or_truncated_checkpoint_is_a_clear_error_and_overwrites_nothing(tmp_path):
    tr = Runner(tiny(), tmp_path / "run", progress=False)
    tr.run(max_iterations=5)
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        resume_runner(tmp_path / "run")
    assert last.read_bytes() == data[: len(data) // 2]
    last.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(last)
    with pytest.raises(CheckpointError, match="not found"):
        resume_runner(tmp_path / "nowhere")


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    tr = Runner(tiny(), tmp_path / "run", progress=False)
    tr.run(max_iterations=20)
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    good = last.read_bytes()
    monkeypatch.setattr(tr.learner, "learn", lambda batch: {"critic_loss": math.nan})
    with pytest.raises(TrainingDiverged, match="non-finite"):
        tr.run(max_iterations=20)
    assert last.read_bytes() == good


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    tr = Runner(tiny(), tmp_path / "run", progress=False)
    tr.run(max_iterations=30)
    policy = load_policy(tmp_path / "run")
    obs = tr.env.observations()["pursuer"]
    assert torch.equal(policy.policy_for(tr.team)(obs), tr.learner.actor.mode(obs))
    # and through the PettingZoo adapter's observation dict
    pz = parallel_env("p2", actions="discrete", max_steps=15)
    observations, _ = pz.reset(seed=3)
    actions = policy.act(observations)
    assert set(actions) == {"pursuer_0", "pursuer_1", "pursuer_2"}
    stacked = torch.as_tensor(np.stack([observations[f"pursuer_{i}"] for i in range(3)]))
    assert [actions[f"pursuer_{i}"] for i in range(3)] == tr.learner.actor.mode(stacked).tolist()
    pz.step(actions)


def test_episodes_to_convergence():
    rows = [
        {"episodes": e, "success_rate": s}
        for e, s in [(100, 0.1), (200, 0.9), (300, 0.5), (400, 0.86), (500, 0.9), (600, 0.88)]
    ]
    # S_final = (0.86 + 0.9 + 0.88) / 3 = 0.88; every eval from 400 on is >= 0.83
    assert episodes_to_convergence(rows) == 400
    assert episodes_to_convergence([]) is None
    # a rate exactly on the threshold qualifies, whatever the float rounding of S_final - tol
    edge = [
        {"episodes": e, "success_rate": s}
        for e, s in [(100, 0.3), (200, 0.71), (300, 0.8), (400, 0.76), (500, 0.76), (600, 0.76)]
    ]
    assert episodes_to_convergence(edge) == 200
    # an evader run converges on its escapes: capture falling to 0.1 from 0.95
    caught = [0.95, 0.9, 0.7, 0.45, 0.3, 0.12, 0.1, 0.1]
    ev = [{"episodes": 500 * (k + 1), "success_rate": c} for k, c in enumerate(caught)]
    assert episodes_to_convergence(ev, team="evader") == 3000
    assert episodes_to_convergence(ev) == 500  # (read as a pursuer team's: at once)


@pytest.mark.slow
def test_short_training_run_beats_a_random_team(tmp_path):
    # the flagship learner for 300 episodes on the curriculum's first task (wide capture
    # radius, slow evader), where 300 episodes are enough to learn to chase: measured 31 %
    # against the random team's 2 % (the full task needs thousands of episodes)
    wide_net = {
        "actions": "discrete",
        "boundary_weight": 0.1,
        "capture_radius": 0.6,
        "evader_speed_factor": 0.6,
        "evader_yaw_factor": 1.0,
    }
    cfg = load_experiment(
        None,
        {
            "scenario_overrides": wide_net,
            "train": {
                "total_episodes": 300,
                "eval_every": 300,
                "eval_episodes": 50,
                "curriculum": False,
            },
        },
    )
    tr = Runner(cfg, tmp_path / "run", progress=False)
    tr.run()
    learned = tr.evaluate("flee", 100, seed=1)
    rand = run_episodes(
        env_factory(tr.scenario, evader="flee"),
        lambda env: make_pursuers("random", env.team("pursuer"), torch.Generator().manual_seed(0)),
        100,
        seed=1,
        record=False,
        progress=False,
    )
    assert learned.success_rate >= rand.success_rate + 0.15


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_run_checkpoints_and_resume_is_bitwise(tmp_path, monkeypatch, sig):
    """Ctrl-C (SIGINT) or SIGTERM at step 20 through the runner's real handler: the run stops
    with a checkpoint, and the resumed run ends bitwise equal to an uninterrupted one."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    cfg = tiny(evader="random")
    full = Runner(cfg, tmp_path / "full", progress=False)
    full.run(max_iterations=50)
    part = Runner(cfg, tmp_path / "part", progress=False)
    real_step = part.step
    calls = {"n": 0}

    def step():
        calls["n"] += 1
        if calls["n"] == 20:
            signal.raise_signal(sig)  # delivered to the handler Runner.run installed
        return real_step()

    monkeypatch.setattr(part, "step", step)
    out = part.run(max_iterations=50)
    assert out["status"] == "interrupted" and calls["n"] == 20
    resumed = resume_runner(tmp_path / "part", progress=False)
    resumed.run(max_iterations=30)
    assert resumed.env_steps == full.env_steps
    a, b = params(full), params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(resumed.env.pose, full.env.pose)
    assert {s: signal.getsignal(s) for s in handlers} == handlers  # handlers restored


def test_core_env_imports_nothing_above_it():
    code = (
        "import sys, shoal.env.core; "
        "bad = [m for m in sys.modules if m.startswith(('shoal.algos', 'shoal.policies', "
        "'shoal.train', 'shoal.evaluate', 'shoal.viz', 'shoal.cli', 'shoal.make'))]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _best_run(tmp_path, choice):
    """A short run without curriculum (so every periodic evaluation saves best.pt) that
    trains on after its best checkpoint."""
    run = tmp_path / choice
    runner = Runner(
        tiny(train={"curriculum": False, "policy_checkpoint": choice}), run, progress=False
    )
    runner.run(max_iterations=67)  # evaluations at 8 and 16 episodes (iteration 60)
    best = load_checkpoint(run / "checkpoints" / "best.pt")["algo"]["actor"]
    last = load_checkpoint(run / "checkpoints" / "last.pt")["algo"]["actor"]
    assert any(not torch.equal(best[k], last[k]) for k in best)
    return runner, run, best, last


def test_the_runs_policy_is_its_best_checkpoint_where_configured(tmp_path, monkeypatch):
    runner, run, best, _ = _best_run(tmp_path, "best")
    assert policy_checkpoint(run) == "best.pt"
    loaded = load_policy(run).actor.state_dict()
    assert all(torch.equal(loaded[k], best[k]) for k in best)
    played = []
    evaluate = Runner.evaluate

    def spy(self, opponent, episodes, seed, record=False, actor=None):
        played.append(actor)
        return evaluate(self, opponent, episodes, seed, record, actor)

    monkeypatch.setattr(Runner, "evaluate", spy)
    res = finish_run(runner, episodes=4)
    assert res["checkpoint"] == "best.pt"
    assert played and all(a is not None for a in played)
    assert all(torch.equal(played[0].state_dict()[k], best[k]) for k in best)
    # without best.pt the run's policy is last.pt
    (run / "checkpoints" / "best.pt").unlink()
    assert policy_checkpoint(run) == "last.pt"


def test_the_runs_policy_is_last_by_default(tmp_path):
    runner, run, _, last = _best_run(tmp_path, "last")
    assert policy_checkpoint(run) == "last.pt"
    loaded = load_policy(run).actor.state_dict()
    assert all(torch.equal(loaded[k], last[k]) for k in last)
    assert finish_run(runner, episodes=4)["checkpoint"] == "last.pt"


def test_a_config_may_extend_another_by_base(tmp_path):
    """``base:`` takes the other experiment's keys; the variant's keys win, nested sections
    merge key by key, and an ``algo`` section replaces the base's whole."""
    variant = load_experiment("p2_mhsa_p2")
    flagship = load_experiment("p2_mhsa")
    assert variant.name == "p2_mhsa_p2" and variant.algo.name == "mhsa-p2"
    assert "alpha" not in variant.algo.params  # not merged from the flagship's mhsa params
    assert variant.evader == flagship.evader and variant.train == flagship.train
    path = tmp_path / "mine.yaml"
    path.write_text("base: p2_mhsa_p2\nname: mine\ntrain: {total_episodes: 40}\n")
    mine = load_experiment(path)
    assert mine.train.total_episodes == 40 and mine.train.num_envs == flagship.train.num_envs
    assert mine.algo == variant.algo
    loop = tmp_path / "loop.yaml"
    loop.write_text(f"base: {loop}\nname: loop\n")
    with pytest.raises(ConfigError, match="extends itself"):
        load_experiment(loop)


def test_a_pool_or_opponent_run_of_a_later_layer_replaces_the_earlier_whole(tmp_path):
    """A weighted pool {spec: weight} is one value: an override or a variant's pool replaces
    the base's, never adds to it; a relative base path is read next to the file naming it."""
    sub = tmp_path / "cfgs"
    sub.mkdir()
    (sub / "pool.yaml").write_text(
        "base: p2_mhsa\nname: pool\nevader: {flee: 1.0, sampling: 3.0}\n"
    )
    assert load_experiment(sub / "pool.yaml").evader == {"flee": 1.0, "sampling": 3.0}
    over = load_experiment(sub / "pool.yaml", {"evader": {"adversarial": 1.0}})
    assert over.evader == {"adversarial": 1.0}
    (sub / "child.yaml").write_text("base: pool.yaml\nname: child\nevader: {flee: 2.0}\n")
    assert load_experiment(sub / "child.yaml").evader == {"flee": 2.0}  # from any folder
    runs = {"train.opponent_run": {"voronoi": 1.0, "pronav": 1.0}}
    ev = load_experiment("p2_evader", runs)
    again = load_experiment("p2_evader", {**runs, "train.opponent_run": {"encircle": 1.0}})
    assert ev.train.opponent_run == {"voronoi": 1.0, "pronav": 1.0}
    assert again.train.opponent_run == {"encircle": 1.0}
    (sub / "bad.yaml").write_text("base: p2_mhsa\nname: bad\nscenario_overrides: {n_pursuer: 2}\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: scenario_overrides \(on p2\): .*n_pursuer"):
        load_experiment(sub / "bad.yaml")


def test_a_run_stopped_by_its_time_limit_trains_on_when_resumed(tmp_path):
    cfg = tiny(train={"time_limit_s": 1e-6})  # stops at the first loop boundary
    first = Runner(cfg, tmp_path / "run", progress=False)
    first.run()
    assert first.stop_status == "time limit"
    before = first.env_steps
    again = resume_runner(tmp_path / "run")
    again.run()
    assert again.stop_status == "time limit" and again.env_steps > before  # it trained on


def test_a_new_best_is_in_last_pt_so_a_crash_and_resume_keep_it(tmp_path, monkeypatch):
    """last.pt written at an evaluation that set a new best records that best: a run killed
    there (kill -9, before any later save) and resumed must not let a worse evaluation
    replace best.pt."""
    cfg = tiny(train={"curriculum": False, "policy_checkpoint": "best"})
    scores = iter([0.8, 0.5])

    def fake_eval(self, opp, n, seed=0, record=False, actor=None):
        return types.SimpleNamespace(
            success_rate=next(scores), success_rate_ci=(0.0, 1.0), mean_success_steps=1.0,
            mean_episode_steps=1.0,
        )  # fmt: skip

    class Log:
        def log(self, row, episodes):
            pass

    run = tmp_path / "run"
    first = Runner(cfg, run, progress=False)
    monkeypatch.setattr(Runner, "evaluate", fake_eval)
    first.lock()
    first._periodic_eval(Log())  # 0.8: a new best
    first.unlock()
    assert load_checkpoint(run / "checkpoints" / "last.pt")["counters"]["best"] == 0.8
    (run / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    again = resume_runner(run, progress=False)  # killed right after that evaluation
    assert again.best == 0.8
    again.lock()
    again._periodic_eval(Log())  # 0.5: worse, best.pt keeps the 0.8 policy
    again.unlock()
    assert load_checkpoint(run / "checkpoints" / "best.pt")["counters"]["best"] == 0.8
