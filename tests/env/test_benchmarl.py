"""shoal.env.benchmarl: shoal's scenarios as BenchMARL tasks (the benchmarl extra)."""

from __future__ import annotations

import csv
import importlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

HAS_BENCHMARL = importlib.util.find_spec("benchmarl") is not None
needs_benchmarl = pytest.mark.skipif(
    not HAS_BENCHMARL,
    reason="the benchmarl extra is not installed (pip install 'shoal[benchmarl]')",
)
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "benchmarl_mappo.py"


@pytest.fixture
def bm():
    """shoal.env.benchmarl, imported only where BenchMARL is installed."""
    return importlib.import_module("shoal.env.benchmarl")


@needs_benchmarl
def test_the_task_reads_the_env_s_specs(bm):
    ShoalTask = bm.ShoalTask
    task = ShoalTask.P2.get_from_yaml()
    assert task.config == {"evader": "flee"} and Path(bm.task_config_path("p2")).is_file()
    env = task.get_env_fun(num_envs=4, continuous_actions=True, seed=0, device="cpu")()
    assert task.group_map(env) == {"pursuer": ["pursuer_0", "pursuer_1", "pursuer_2"]}
    assert task.max_steps(env) == env.core.cfg.max_steps == 120
    obs = task.observation_spec(env)
    assert set(obs.keys()) == {"pursuer"} and obs["pursuer", "observation"].shape[0] == 3
    assert task.state_spec(env)["state"].shape == (16,)  # 4 robots x (x, y, cos, sin)
    assert task.action_spec(env)["pursuer", "action"].shape == (3, 2)
    grid = ShoalTask.P1.get_task({"evader": "agent"})
    env = grid.get_env_fun(num_envs=2, continuous_actions=False, seed=1, device="cpu")()
    assert set(grid.group_map(env)) == {"pursuer", "evader"}
    assert grid.action_spec(env)["pursuer", "action"].shape == (2,)  # grid indices


@needs_benchmarl
def test_an_experiment_runs_two_iterations_and_writes_benchmarl_s_output(tmp_path):
    """examples/benchmarl_mappo.py: BenchMARL's MAPPO on p2 for two iterations."""
    done = subprocess.run(
        [sys.executable, str(EXAMPLE), "--iterations", "2", "--envs", "8", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    (folder,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    scalars = folder / folder.name / "scalars"
    with open(scalars / "counters_total_frames.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert len(rows) == 2 and float(rows[-1][-1]) == 2 * 8 * 60  # 2 iterations of 480 frames
    record = json.loads((folder / f"{folder.name}.json").read_text())
    assert "shoal" in record  # marl-eval's JSON: environment -> task -> algorithm -> seed
