"""`shoal train | eval | render | export-evader` end to end on a tiny run."""

import json
import shutil

import pytest
import torch

from shoal.cli import main
from shoal.config import load_experiment

TINY = [
    "train.total_episodes=24",
    "train.num_envs=4",
    "algo.params.warmup_steps=48",
    "algo.params.batch_size=32",
    "algo.params.buffer_size=4000",
    "train.eval_every=8",
    "train.eval_episodes=4",
    "eval.episodes=6",
    "algo.params.hidden=16",
    "algo.params.heads=2",
    "scenario_overrides.max_steps=15",
    "scenario_overrides.actions=discrete",
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    assert main(["train", "p2_mhsa", *TINY, "--out", str(out)]) == 0
    return out


def test_train_writes_the_run_folder(run_dir):
    for name in (
        "config.yaml",
        "metrics.csv",
        "eval.json",
        "learning_curve.png",
        "success_vs_wallclock.png",
        "checkpoints/last.pt",
    ):
        assert (run_dir / name).exists(), name
    assert any((run_dir / "tensorboard").iterdir())
    blob = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    assert blob["counters"]["episodes"] >= 24
    results = json.loads((run_dir / "eval.json").read_text())
    assert set(results["evaders"]) == set(load_experiment("p2_mhsa").eval.evaders)
    s = results["evaders"]["flee"]
    assert s["episodes"] == 6 and 0 <= s["success_rate"] <= 1
    lo, hi = s["success_rate_ci"]
    assert lo <= s["success_rate"] <= hi
    assert results["episodes_to_convergence"] is not None
    rows = (run_dir / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("episodes,") and len(rows) >= 3


def test_eval_is_deterministic_for_a_seed(run_dir, tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    for path in (a, b):
        assert (
            main(
                [
                    "eval",
                    str(run_dir),
                    "--evader",
                    "sampling",
                    "--episodes",
                    "10",
                    "--seed",
                    "3",
                    "--json",
                    str(path),
                ]
            )
            == 0
        )
    ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
    assert ja == jb
    assert set(ja) >= {
        "success_rate",
        "success_rate_ci",
        "mean_success_steps",
        "mean_capture_time_s",
        "episodes",
    }


def test_render_and_errors(run_dir, tmp_path, capsys):
    assert main(["render", str(run_dir), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000
    assert (tmp_path / "episode.gif").stat().st_size > 10_000
    capsys.readouterr()
    # an existing run is not overwritten; bad keys and corrupt checkpoints are one line, exit 2
    assert main(["train", "p2_mhsa", "--out", str(run_dir)]) == 2
    assert main(["train", "p2_mhsa", "train.no_such_key=1", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "no_such_key" in err and "total_episodes" in err
    bad = tmp_path / "bad" / "checkpoints"
    bad.mkdir(parents=True)
    (bad / "last.pt").write_bytes(b"garbage")
    assert main(["train", "--resume", str(tmp_path / "bad")]) == 2
    assert main(["eval", str(tmp_path / "bad")]) == 2
    assert (bad / "last.pt").read_bytes() == b"garbage"


def test_resume_of_a_finished_run_finishes_at_once(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    before = torch.load(copy / "checkpoints" / "last.pt", weights_only=True)
    # the run's own config is used, so a finished run resumes to an immediate finish:
    # no more episodes, the same parameters, and a fresh final evaluation
    (copy / "eval.json").unlink()
    assert main(["train", "--resume", str(copy)]) == 0
    after = torch.load(copy / "checkpoints" / "last.pt", weights_only=True)
    assert after["counters"]["episodes"] == before["counters"]["episodes"]
    for k, v in before["algo"]["actor"].items():
        assert torch.equal(v, after["algo"]["actor"][k])
    assert (copy / "eval.json").exists()


def test_evader_run_trains_evaluates_renders_and_exports(run_dir, tmp_path, capsys):
    """The self-play recipe's evader side: every command works on an evader run."""
    ev = tmp_path / "evader"
    words = [w for w in TINY if not w.startswith("algo.params.heads")]
    assert (
        main(["train", "p2_evader", *words, f"train.opponent_run={run_dir}", "--out", str(ev)]) == 0
    )
    report = json.loads((ev / "eval.json").read_text())
    assert report["team"] == "evader" and str(run_dir) in report["pursuers"]
    capsys.readouterr()
    out = tmp_path / "ev.json"
    args = ["eval", str(ev), "--episodes", "12", "--seed", "3", "--json", str(out)]
    assert main([*args, "scenario_overrides.max_steps=15"]) == 2  # eval takes scenario fields
    assert main([*args, "max_steps=15"]) == 0
    one = json.loads(out.read_text())
    assert one["team"] == "evader" and one["episodes"] == 12 and one["pursuers"] == str(run_dir)
    assert main([*args, "max_steps=15"]) == 0  # deterministic for a seed
    assert json.loads(out.read_text())["success_rate"] == one["success_rate"]
    assert main(["eval", str(ev), "--episodes", "6", "--pursuers", "voronoi"]) == 0
    assert "vs voronoi" in capsys.readouterr().out
    assert main(["eval", str(ev), "--evader", "flee"]) == 2
    assert "pass --pursuers" in capsys.readouterr().err
    assert main(["render", str(ev), "--out", str(tmp_path / "pics")]) == 0
    assert (tmp_path / "pics" / "trajectory.png").stat().st_size > 0
    assert (tmp_path / "pics" / "episode.gif").stat().st_size > 0
    actor = tmp_path / "ev.pt"
    assert main(["export-evader", str(ev), "--out", str(actor)]) == 0
    assert main(["export-evader", str(run_dir), "--out", str(tmp_path / "p.pt")]) == 2
    sim = tmp_path / "sim"
    argv = ["simulate", "--evader", str(actor), "--episodes", "4", "--no-gif", "--no-progress"]
    assert main([*argv, "--out", str(sim), "max_steps=15", "actions=discrete"]) == 0
    assert json.loads((sim / "summary.json").read_text())["episodes"] == 4


def test_a_team_plays_other_team_sizes(run_dir, tmp_path):
    """The mean-embedding actors of a 3-pursuer run play 2, 4 and 5 pursuers."""
    for n in (2, 4, 5):
        out = tmp_path / f"n{n}.json"
        argv = ["eval", str(run_dir), f"n_pursuers={n}", "--episodes", "8", "--json", str(out)]
        assert main(argv) == 0
        summary = json.loads(out.read_text())
        assert summary["overrides"] == {"n_pursuers": n} and summary["episodes"] == 8


def test_train_with_overrides_only_takes_the_default_config(tmp_path):
    out = tmp_path / "dflt"
    assert main(["train", "seed=3", *TINY, "--out", str(out)]) == 0  # no config named
    cfg = load_experiment(out / "config.yaml")
    assert cfg.name == "p2_mhsa" and cfg.seed == 3


def test_a_missing_checkpoint_of_a_run_is_named_as_such(run_dir, tmp_path, capsys):
    assert (
        main(["export", str(run_dir), "--out", str(tmp_path / "e"), "--checkpoint", "no.pt"]) == 2
    )
    err = capsys.readouterr().err
    assert "no checkpoints/no.pt: the run has no no.pt" in err
