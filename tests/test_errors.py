"""Every bad input gets one clear error and loses nothing (issue 8): a table of cases.

CLI cases: exit status 2, exactly one stderr line ``shoal: error: ...`` naming the bad value,
no traceback, and nothing written (every file under the workspace, the run folders included,
byte-identical before and after). API cases: a ValueError (or the project's own error type)
with the same message. Then the run-folder lock against a second training, a run stopped
with two quick Ctrl-Cs, the clean-up after a kill -9, and the shipped data files left intact
by a sequence of commands.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from shoal.algos.base import make_learner
from shoal.checkpoint import PACKAGE_DIR, CheckpointError
from shoal.cli import main
from shoal.config import (
    ConfigError,
    ScenarioConfig,
    load_experiment,
    load_scenario,
    parse_overrides,
)
from shoal.env.observations import local_observations
from shoal.env.pettingzoo import parallel_env
from shoal.make import make_env
from shoal.policies.learned import load_policy
from shoal.robot.fit import DataError, Trials, fit_dynamics, load_trials
from shoal.train.runfolder import RunFolderBusy
from shoal.train.runner import Runner, resume_runner

SHOAL = [sys.executable, "-m", "shoal.cli"]
NO_CUDA = not torch.cuda.is_available()
ROOT = hasattr(os, "geteuid") and os.geteuid() == 0  # root writes anywhere: no unwritable dir

TINY_YAML = """\
name: tiny
scenario: p2
scenario_overrides: {actions: discrete, max_steps: 15}
algo: {name: mhsa, params: {hidden: 16, heads: 2, warmup_steps: 48, batch_size: 32,
                            buffer_size: 4000}}
train: {num_envs: 4, eval_every: 100000, eval_episodes: 4, total_episodes: 100000,
        time_limit_s: 120}
eval: {episodes: 4}
"""
TINY = {
    "scenario_overrides": {"actions": "discrete", "max_steps": 15},
    "train": {"num_envs": 4, "eval_every": 8, "eval_episodes": 4, "total_episodes": 1000},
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
TINY_P1 = {
    "scenario_overrides": {"max_steps": 10},
    "train": {"num_envs": 4, "eval_every": 8, "eval_episodes": 4, "total_episodes": 1000},
    "algo": {"params": {"hidden": 16, "warmup_steps": 48, "batch_size": 32, "buffer_size": 4000}},
}


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    """A workspace: bad input files, two tiny run folders and a mixed one."""
    root = tmp_path_factory.mktemp("errors")
    (root / "empty.yaml").write_text("")
    (root / "comments.yaml").write_text("# only a comment\n")
    (root / "binary.md").write_bytes(b"\x80\x81")  # not UTF-8
    (root / "dup.yaml").write_text("name: x\ntrain:\n  num_envs: 2\n  num_envs: 3\n")
    (root / "dup_scenario.yaml").write_text("name: mine\ndt: 0.5\nmax_steps: 50\ndt: 1.0\n")
    (root / "tiny.yaml").write_text(TINY_YAML)
    (root / "same.csv").write_text("f_hz,b_deg,v,omega\n" + "0.8,10,0.2,0.3\n" * 7)
    rows = [f"{0.5 + 0.1 * i},{-30 + 10 * j},0.1,0.0" for i in range(3) for j in range(3)]
    (root / "good.csv").write_text("f_hz,b_deg,v,omega\n" + "\n".join(rows) + "\n")
    (root / "afile").write_text("keep me\n")
    (root / "adir").mkdir()
    (root / "adir" / "inside.txt").write_text("keep me too\n")
    run = root / "run"
    Runner(load_experiment(None, TINY), run, progress=False).run(max_iterations=3)
    p1 = root / "p1run"
    Runner(load_experiment("p1_maddpg", TINY_P1), p1, progress=False).run(max_iterations=3)
    mixed = root / "mixed"  # a p2 run folder holding a p1 checkpoint
    shutil.copytree(run, mixed)
    shutil.copy(p1 / "checkpoints" / "last.pt", mixed / "checkpoints" / "last.pt")
    bare = root / "bare"  # a checkpoint alone, without the run's config.yaml
    (bare / "checkpoints").mkdir(parents=True)
    shutil.copy(run / "checkpoints" / "last.pt", bare / "checkpoints" / "last.pt")
    readonly = root / "readonly"
    readonly.mkdir()
    readonly.chmod(0o555)
    yield SimpleNamespace(root=root, run=run, p1=p1, mixed=mixed, bare=bare, readonly=readonly)
    readonly.chmod(0o755)


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under root: file bytes, or None for a folder."""
    return {
        str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(root.rglob("*"))
    }


PKG = str(PACKAGE_DIR)
C = pytest.param

# (argv, needle): {ws} {run} {mixed} {pkg} {readonly} are filled in
VR = "virtual-robot --robots 4 --serial pty --poses udp://127.0.0.1:9"  # p2's 4 robots
CLI_CASES = [
    # -- train: config files and values
    C("train {ws}/empty.yaml", "empty.yaml: empty file", id="train-empty-yaml"),
    C("train {ws}/comments.yaml", "comments.yaml: empty file", id="train-comment-only-yaml"),
    C("train {ws}/dup.yaml", "duplicate key 'num_envs' (line 4)", id="train-duplicate-key"),
    C("train {ws}/nope.yaml", "nope.yaml: file not found", id="train-missing-yaml"),
    C("train {ws}/adir", "is a folder, expected a YAML file", id="train-config-is-folder"),
    C("train p2_mhsa train.eval_every=0", "train.eval_every: 0 is out of range", id="eval-every-0"),
    C("train p2_mhsa train.total_episodes=-1", "train.total_episodes: -1", id="episodes-neg"),
    C("train p2_mhsa train.time_limit_s=-5", "train.time_limit_s: -5.0", id="time-limit-neg"),
    C("train p2_mhsa train.time_limit_s=.inf", "train.time_limit_s: inf", id="time-limit-inf"),
    C("train p2_mhsa train.num_envs=2.5", "train.num_envs: expected an integer, got 2.5", id="ne"),
    C("train p2_mhsa train.batch_size=0", "unknown key 'train.batch_size'", id="train-batch"),
    C("train p2_mhsa algo.params.batch_size=0", "algo.params.batch_size: 0", id="batch-size-0"),
    C("train p2_mhsa algo.params.alpha=.nan", "algo.params.alpha: nan", id="algo-alpha-nan"),
    C("train p2_mhsa algo.params.gamma=2", "algo.params.gamma: 2.0", id="algo-gamma-2"),
    C("train p2_mhsa algo.params.heads=3", "divisible by heads (3)", id="algo-heads-3"),
    C("train p1_maddpg algo.params.tau=0", "algo.params.tau: 0.0", id="maddpg-tau-0"),
    C("train p1_maddpg seed=100000000000000000000000000000", "seed: 1000", id="seed-30-digits"),
    C("train p2_mhsa algo.name=nope", "unknown algorithm 'nope'", id="algo-unknown"),
    C("train p2_mhsa seed=-1", "seed: -1 is out of range; allowed: in [0, ", id="train-seed-neg"),
    C("train p2_mhsa eval.episodes=0", "eval.episodes: 0", id="eval-episodes-0"),
    C(
        "train p2_mhsa scenario_overrides.capture_radius=.nan",
        "capture_radius: nan is not a finite number; allowed: > 0",
        id="train-capture-radius-nan",
    ),
    C("train p2_mhsa scenario_overrides.alpha=.nan", "alpha: nan", id="train-alpha-nan"),
    C(
        "train p2_mhsa scenario_overrides.curriculum.threshold=1.5",
        "curriculum.threshold: 1.5 is out of range; allowed: in [0, 1]",
        id="curriculum-threshold",
    ),
    # -- train: run folders
    C("train p2_mhsa --out {ws}/afile", "--out {ws}/afile: is a file", id="train-out-file"),
    C("train p2_mhsa --out {ws}/afile/run", "afile is a file, not a folder", id="train-out-under"),
    C("train p2_mhsa --out {readonly}/run", "is not writable", id="train-out-ro"),
    C("train p2_mhsa --out {run}", "already holds a run; use --resume", id="train-out-taken"),
    C("train --resume {mixed}", "belongs to another run", id="resume-mismatched-checkpoint"),
    C("train --resume {bare}", "has no config.yaml, so it is not a run folder", id="resume-bare"),
    C("train --resume {ws}/nowhere", "checkpoint not found", id="resume-missing"),
    C("train --resume {run} seed=1", "--resume takes no config", id="resume-with-overrides"),
    # -- simulate: scenario values (the same messages as the API cases)
    C("simulate capture_radius=.nan", "capture_radius: nan is not a finite", id="sim-cr-nan"),
    C("simulate capture_radius=.inf", "capture_radius: inf is not a finite", id="sim-cr-inf"),
    C("simulate capture_radius=0", "capture_radius: 0.0 is out of range", id="sim-cr-0"),
    C("simulate dt=.nan", "dt: nan is not a finite number; allowed: > 0", id="sim-dt-nan"),
    C("simulate dt=.inf", "dt: inf is not a finite number; allowed: > 0", id="sim-dt-inf"),
    C("simulate alpha=.nan", "alpha: nan is not a finite number; allowed: >= 0", id="sim-alpha"),
    C("simulate spawn_min_separation=.nan", "(spawn_min_separation): nan", id="sim-spawn-nan"),
    C("simulate pool=[5,.nan]", "pool[1]: nan is not a finite number", id="sim-pool-nan"),
    C("simulate sigma_v=-1", "sigma_v: -1.0 is out of range; allowed: >= 0", id="sim-sigma"),
    C("simulate boundary_weight=-0.5", "boundary_weight: -0.5", id="sim-boundary-weight"),
    C("simulate pursuer_speed_factor=0", "(pursuer_speed_factor): 0.0", id="sim-speed-factor"),
    C("simulate n_pursuers=0", "n_pursuers: 0 is out of range; allowed: in [1, 16]", id="sim-n"),
    C("simulate max_steps=1.5", "max_steps: expected an integer, got 1.5", id="sim-max-steps"),
    C("simulate a=1 a=2", "override 'a' given twice", id="sim-override-twice"),
    C("simulate x=[1", "override 'x=[1': not valid YAML", id="sim-override-bad-yaml"),
    C("simulate --scenario {ws}/dup_scenario.yaml", "duplicate key 'dt'", id="sim-dup-key"),
    C("simulate --scenario {ws}/empty.yaml", "empty.yaml: empty file", id="sim-empty-scenario"),
    C("simulate --scenario nope", "unknown scenario 'nope'", id="sim-unknown-scenario"),
    # -- simulate: options and outputs
    C(
        "simulate --device cuda",
        "device 'cuda': this torch build has no CUDA device",
        id="sim-device-cuda",
        marks=pytest.mark.skipif(not NO_CUDA, reason="this torch has CUDA"),
    ),
    C("simulate --device tpu9", "device 'tpu9': not a torch device", id="sim-device-tpu9"),
    C("simulate --out {ws}/afile", "--out {ws}/afile: is a file", id="sim-out-file"),
    C("simulate --out {readonly}/sim", "is not writable", id="sim-out-ro"),
    C("simulate --out {pkg}/sim", "inside the installed shoal package", id="sim-out-package"),
    C("simulate --evader nope", "unknown evader 'nope'", id="sim-evader-nope"),
    C("simulate --pursuers nope", "unknown pursuer team 'nope'", id="sim-pursuers-nope"),
    C("simulate --episodes 0", "--episodes must be >= 1, got 0", id="sim-episodes-0"),
    C("simulate --threads 0", "--threads must be >= 1, got 0", id="sim-threads-0"),
    C("simulate --seed -1", "argument --seed: expected an integer >= 0, got -1", id="sim-seed"),
    C("simulate --episodes many", "argument --episodes: invalid int value: 'many'", id="int"),
    # -- render, eval, export-evader of a trained run
    C("render {run} --evader nope", "unknown evader 'nope'", id="render-evader-nope"),
    C("render {run} --out {ws}/afile", "--out {ws}/afile: is a file", id="render-out-file"),
    C("render {run} --out {readonly}/pics", "is not writable", id="render-out-ro"),
    C("render {run} capture_radius=.nan", "capture_radius: nan", id="render-cr-nan"),
    C("eval {run} --json {ws}/adir", "--json {ws}/adir: is a folder", id="eval-json-folder"),
    C("eval {run} --episodes 0", "--episodes must be >= 1, got 0", id="eval-episodes-0"),
    C("eval {ws}/adir", "not a training run folder", id="eval-not-a-run"),
    C("eval {mixed} --evader nope", "unknown evader 'nope'", id="eval-evader-nope"),
    C("export-evader {run} --out {ws}/e.pt", "not an evader", id="export-pursuer-run"),
    C(
        "export-evader {run} --out {pkg}/policies/data/adversarial.pt",
        "inside the installed shoal package",
        id="export-into-package",
    ),
    C("export-evader {run}", "the following arguments are required: --out", id="export-no-out"),
    # -- calibrate, fit-dynamics
    C("calibrate --out {ws}/adir", "--out {ws}/adir: is a folder", id="calibrate-out-folder"),
    C("calibrate --out {ws}/binary.md", "binary.md: not a readable text file", id="calibrate-bin"),
    C("calibrate --out {ws}/afile/c.md", "afile is a file, not a folder", id="calibrate-under"),
    C("fit-dynamics --data {ws}/same.csv", "only 1 distinct (f_hz, b_deg)", id="fit-7-same-rows"),
    C("fit-dynamics --iters 0", "--iters must be >= 1, got 0", id="fit-iters-0"),
    C("fit-dynamics --hidden 0", "--hidden must be >= 1, got 0", id="fit-hidden-0"),
    C("fit-dynamics --data {ws}/nope.csv", "nope.csv: file not found", id="fit-data-missing"),
    C("fit-dynamics --out {ws}/adir", "--out {ws}/adir: is a folder", id="fit-out-folder"),
    C("fit-dynamics --report {ws}/adir", "--report {ws}/adir: is a folder", id="fit-report"),
    C(
        "fit-dynamics --out {pkg}/robot/data/fs_weights.pt",
        "inside the installed shoal package",
        id="fit-out-shipped-weights",
    ),
    # -- virtual-robot, dry-run and deploy: every numeric option has a range
    *[
        C(f"{VR} {opt}", needle, id=f"vr{opt.split()[0]}-{k}")
        for k, (opt, needle) in enumerate(
            [
                ("--ids 1,2,3,300", "robot ids are one byte"),
                ("--ids 1,2,x,4", "--ids '1,2,x,4': expected comma-separated integers"),
                ("--batch 0", "--batch 0: expected a finite number in [1, inf]"),
                ("--episode 3", "--episode 3: expected a finite number in [0, 0]"),
                ("--tracker-hz 0", "--tracker-hz 0.0: expected a finite number in (0, 1000]"),
                ("--speedup 0", "--speedup 0.0"),
                ("--speedup -5", "--speedup -5.0"),
                ("--duration nan", "--duration nan: expected a finite number"),
                ("--duration -1", "--duration -1.0"),
                ("--drop 2", "--drop 2.0: expected a finite number in [0, 1]"),
                ("--corrupt -0.5", "--corrupt -0.5"),
                ("--corrupt-commands 1.5", "--corrupt-commands 1.5"),
                ("--delay inf", "--delay inf"),
                ("--max-steps -3", "--max-steps -3"),
                ("--fault-step -1", "--fault-step -1"),
                ("--scale 1=0.9", "--scale '1=0.9': '1=0.9': expected ID=SPEED:TURN"),
                ("--scale 9=1:1", "--scale: robot 9 is not one of the robots [1, 2, 3, 4]"),
                ("--scale 1=0:1", "--scale: robot 1: 0.0:1.0, expected numbers in (0, 5]"),
                ("--scale 1=nan:1", "--scale: robot 1: nan:1.0"),
            ]
        )
    ],
    C("dry-run --policy {run} --max-steps 0", "--max-steps 0", id="dry-max-steps-0"),
    C("dry-run --policy {run} --speedup nan", "--speedup nan", id="dry-speedup-nan"),
    C("dry-run --policy {run} --fault-step -2", "--fault-step -2", id="dry-fault-step"),
    C("dry-run --policy {run} --scale 2=1:1,2=1:1", "robot 2 given twice", id="dry-scale-twice"),
    C("dry-run --policy {run} --scale 5=1:1", "--scale: robot 5 is not one", id="dry-scale-id"),
    # -- checked before any work: names, evaluation opponents, configs of the wrong team
    C("train p2_mhsa name=../../x", "name: '../../x' is not a plain name", id="name-dotdot"),
    C("train p2_mhsa name=" + "n" * 300, "is not a plain name", id="name-300-chars"),
    C("train p2_mhsa eval.evaders=[nope]", "eval.evaders: 'nope': unknown evader", id="eval-nope"),
    C(
        "selfplay p2_mhsa --evader-config p2_mhsa --out {ws}/sp",
        "--evader-config p2_mhsa: trains the pursuer team",
        id="selfplay-evader-config-of-pursuers",
    ),
    C("dry-run --policy {run} --live 70000", "--live: live='70000'", id="dry-live-port"),
    C("exploit voronoi,nope --out {ws}/ex", "'nope': not a run folder", id="exploit-ensemble"),
    # -- the command line itself
    C("train p2_mhsa --bogus", "unrecognized arguments: --bogus", id="unknown-option"),
    C("nope", "invalid choice: 'nope'", id="unknown-command"),
]


@pytest.mark.parametrize("argv, needle", CLI_CASES)
def test_cli_bad_input_is_one_line_exit_2_and_writes_nothing(ws, argv, needle, capsys, monkeypatch):
    if "{readonly}" in argv and ROOT:
        pytest.skip("root can write into a read-only folder")
    fill = {
        "ws": ws.root, "run": ws.run, "mixed": ws.mixed, "bare": ws.bare, "pkg": PKG,
        "readonly": ws.readonly,
    }  # fmt: skip
    args = [w.format(**fill) for w in argv.split()]
    monkeypatch.chdir(ws.root)  # default outputs (runs/..., ./fs_weights.pt) land in ws
    package = _shipped()
    before = snapshot(ws.root)
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("shoal: error: ")
    assert needle.format(**fill) in lines[0]
    assert "Traceback" not in out + err
    assert snapshot(ws.root) == before  # nothing written, nothing removed
    assert _shipped() == package


def _shipped() -> dict[str, bytes | None]:
    return {d: snapshot(PACKAGE_DIR / d) for d in ("robot/data", "policies/data")}


def _env(**kw):
    env = make_env("p2", num_envs=2, **kw)
    env.reset(seed=0)
    return env


def _nan_at(shape, index):
    a = torch.zeros(shape)
    a[index] = float("nan")
    return a


def _trials(rows):
    t = torch.tensor(rows, dtype=torch.float32)
    return Trials(t[:, 0], t[:, 1], t[:, 2], t[:, 3])


def _learner(params):
    return make_learner("mhsa", _env().team("pursuer"), params, 0, 1, source="exp")


def _two_runners(ws):
    cfg = load_experiment(None, TINY)
    a, b = Runner(cfg, ws.root / "locked", progress=False), Runner(cfg, ws.root / "locked")
    a.lock()
    try:
        b.lock()
    finally:
        a.unlock()


EVADER_FREE = {"evader": None}
# (call, error type, needle); ``c`` is the workspace
API_CASES = [
    # the core env's actions
    C(
        lambda c: _env().step(_nan_at((2, 3, 2), (1, 0, 0))),
        ValueError,
        "env slot 1, agent pursuer_0: action [nan, 0.0] is not finite",
        id="env-nan-pursuer-action",
    ),
    C(
        lambda c: _env().step(_nan_at((2, 3, 2), (0, 2, 1)).fill_(float("inf"))),
        ValueError,
        "is not finite",
        id="env-inf-pursuer-action",
    ),
    C(
        lambda c: _env(**EVADER_FREE).step(
            {"pursuer": torch.zeros(2, 3, 2), "evader": _nan_at((2, 1, 2), (1, 0, 1))}
        ),
        ValueError,
        "evader actions: env slot 1, agent evader_0",
        id="env-nan-evader-action",
    ),
    C(
        lambda c: _env(actions="discrete").step(torch.full((2, 3), 35)),
        ValueError,
        "action 35 is outside the grid [0, 28)",
        id="env-discrete-35",
    ),
    C(
        lambda c: _env(actions="discrete").step(torch.full((2, 3), -1)),
        ValueError,
        "action -1 is outside the grid [0, 28)",
        id="env-discrete-minus-1",
    ),
    C(
        lambda c: _env(actions="discrete").step(torch.full((2, 3), 3.7)),
        ValueError,
        "is not an integer grid index",
        id="env-discrete-3.7",
    ),
    C(
        lambda c: _env().step(torch.zeros(6)),
        ValueError,
        "pursuer actions: expected shape (2, 3, 2)",
        id="env-1d-action",
    ),
    C(lambda c: _env().step("abc"), ValueError, "not a tensor of numbers", id="env-string-action"),
    C(
        lambda c: _env(**EVADER_FREE).step(
            {"pursuer": torch.zeros(2, 3, 2), "evader": torch.zeros(2, 2, 2)}
        ),
        ValueError,
        "evader actions: expected shape (2, 1, 2)",
        id="env-evader-wrong-shape",
    ),
    C(
        lambda c: make_env("p2", num_envs=2.5),
        ValueError,
        "num_envs must be an integer >= 1, got 2.5",
        id="env-num-envs-2.5",
    ),
    C(lambda c: make_env("p2", num_envs=0), ValueError, "got 0", id="env-num-envs-0"),
    C(
        lambda c: make_env("p2", device="tpu9"),
        ValueError,
        "device 'tpu9': not a torch device",
        id="env-device-tpu9",
    ),
    C(
        lambda c: make_env("p2", device="cuda"),
        ValueError,
        "device 'cuda': this torch build has no CUDA device",
        id="env-device-cuda",
        marks=pytest.mark.skipif(not NO_CUDA, reason="this torch has CUDA"),
    ),
    C(lambda c: _env().reset(seed=-1), ValueError, "seed must be an integer >= 0", id="seed"),
    C(
        lambda c: parallel_env(num_envs=4),
        ValueError,
        "the PettingZoo adapter is one env",
        id="pettingzoo-num-envs-4",
    ),
    C(
        lambda c: load_policy(c.run).act({"pursuer_x": np.zeros(22, dtype=np.float32)}),
        ValueError,
        "observation key 'pursuer_x': expected pursuer_<index>",
        id="trained-act-pursuer_x",
    ),
    # scenario values: one check for every float field
    C(
        lambda c: make_env("p2", capture_radius=float("nan")),
        ConfigError,
        "capture_radius: nan is not a finite number; allowed: > 0",
        id="api-capture-radius-nan",
    ),
    C(
        lambda c: make_env("p2", capture_radius=float("inf")),
        ConfigError,
        "capture_radius: inf is not a finite number; allowed: > 0",
        id="api-capture-radius-inf",
    ),
    C(
        lambda c: make_env("p2", dt=float("nan")),
        ConfigError,
        "dt: nan is not a finite number; allowed: > 0",
        id="api-dt-nan",
    ),
    C(
        lambda c: make_env("p2", dt=float("inf")),
        ConfigError,
        "dt: inf is not a finite number; allowed: > 0",
        id="api-dt-inf",
    ),
    C(
        lambda c: make_env("p1", alpha=float("nan")),
        ConfigError,
        "alpha: nan is not a finite number; allowed: >= 0",
        id="api-alpha-nan",
    ),
    C(
        lambda c: make_env("p2", spawn_min_separation=float("nan")),
        ConfigError,
        "spawn.min_separation (spawn_min_separation): nan is not a finite number; allowed: >= 0",
        id="api-spawn-separation-nan",
    ),
    C(
        lambda c: ScenarioConfig().replace(sigma_omega=float("inf")),
        ValueError,
        "sigma_omega: inf is not a finite number",
        id="api-replace-sigma-inf",
    ),
    C(
        lambda c: _env().set_task(capture_radius=float("nan")),
        ConfigError,
        "capture_radius: nan is not a finite number",
        id="api-set-task-nan",
    ),
    C(
        lambda c: load_scenario(str(c.root / "dup_scenario.yaml")),
        ConfigError,
        "dup_scenario.yaml: duplicate key 'dt' (line 4)",
        id="api-scenario-duplicate-key",
    ),
    # experiments
    C(
        lambda c: load_experiment(None, {"train.eval_every": 0}),
        ConfigError,
        "train.eval_every: 0 is out of range; allowed: >= 1",
        id="api-eval-every-0",
    ),
    C(
        lambda c: load_experiment(None, {"train.total_episodes": -1}),
        ConfigError,
        "train.total_episodes: -1 is out of range",
        id="api-total-episodes-neg",
    ),
    C(
        lambda c: load_experiment(None, {"train.time_limit_s": -5}),
        ConfigError,
        "train.time_limit_s: -5.0 is out of range; allowed: > 0",
        id="api-time-limit-neg",
    ),
    C(
        lambda c: load_experiment(c.root / "empty.yaml"),
        ConfigError,
        "empty.yaml: empty file",
        id="api-empty-yaml",
    ),
    C(
        lambda c: load_experiment(c.root / "dup.yaml"),
        ConfigError,
        "dup.yaml: duplicate key 'num_envs'",
        id="api-duplicate-key",
    ),
    C(
        lambda c: _learner({"batch_size": 0}),
        ConfigError,
        "algo.params.batch_size: 0 is out of range; allowed: >= 1",
        id="api-batch-size-0",
    ),
    C(
        lambda c: _learner({"alpha": float("nan")}),
        ConfigError,
        "algo.params.alpha: nan is not a finite number",
        id="api-algo-alpha-nan",
    ),
    C(
        lambda c: parse_overrides(["seed=1", "seed=2"]),
        ConfigError,
        "override 'seed' given twice",
        id="api-override-twice",
    ),
    # the dynamics fit
    C(
        lambda c: load_trials(c.root / "same.csv"),
        DataError,
        "7 data rows but only 1 distinct (f_hz, b_deg) command(s); at least 6",
        id="api-fit-7-same-rows-csv",
    ),
    C(
        lambda c: fit_dynamics(_trials([[0.8, 10, 0.2, 0.3]] * 7), iters=5),
        DataError,
        "only 1 distinct (f_hz, b_deg)",
        id="api-fit-7-same-rows",
    ),
    C(
        lambda c: fit_dynamics(load_trials(c.root / "good.csv"), iters=0),
        ValueError,
        "iters must be an integer >= 1, got 0",
        id="api-fit-iters-0",
    ),
    C(
        lambda c: fit_dynamics(load_trials(c.root / "good.csv"), hidden=0),
        ValueError,
        "hidden must be an integer >= 1, got 0",
        id="api-fit-hidden-0",
    ),
    # run folders
    C(
        lambda c: resume_runner(c.mixed),
        CheckpointError,
        "belongs to another run: its config has name='p1_maddpg'",
        id="api-resume-mismatched-checkpoint",
    ),
    C(lambda c: resume_runner(c.bare), CheckpointError, "has no config.yaml", id="api-resume-bare"),
    C(_two_runners, RunFolderBusy, "another training is using this run folder", id="api-lock"),
    C(
        lambda c: make_env("p2", evader={"flee": True}),
        ValueError,
        "the weight of 'flee' is a bool",
        id="api-pool-bool-weight",
    ),
    C(
        lambda c: load_policy(c.run).act({"evader_0": np.zeros(22, np.float32)}),
        ValueError,
        "this policy plays the pursuer team; the observations hold only evader_0",
        id="api-act-other-team",
    ),
    C(
        lambda c: load_policy(c.run).act(
            {f"pursuer_{k}": np.full(_obs_dim(c), np.nan, np.float32) for k in range(3)}
        ),
        ValueError,
        "observation of pursuer_0: not finite",
        id="api-act-nan",
    ),
    C(
        lambda c: load_policy(c.p1).act({f"pursuer_{k}": np.zeros(7, np.float32) for k in (1, 2)}),
        ValueError,
        "one network per agent: give exactly pursuer_0 .. pursuer_1, got pursuer_1, pursuer_2",
        id="api-act-maddpg-agents",
    ),
    C(
        lambda c: load_policy(c.run).act(
            {k: np.zeros(_obs_dim(c), np.float32) for k in ("pursuer_1", "pursuer_01")}
        ),
        ValueError,
        "agent index given twice",
        id="api-act-index-twice",
    ),
    C(
        lambda c: local_observations(torch.zeros(2, 4, 3, requires_grad=True), 3, 2.5),
        ValueError,
        "poses that require grad",
        id="api-observations-requires-grad",
    ),
]


def _obs_dim(ws) -> int:
    return load_policy(ws.run).team["obs_dim"]


def test_an_env_after_refused_and_detached_calls_steps_as_a_fresh_one():
    def play(env):
        env.reset(seed=3)
        return env.step({"pursuer": torch.zeros(2, 3, 2)})[0]["pursuer"]

    want = play(make_env("p2", num_envs=2))
    env = make_env("p2", num_envs=2)
    env.reset(seed=0)
    # actions that require grad are data: detached, the step runs
    env.step({"pursuer": torch.zeros(2, 3, 2, requires_grad=True)})
    with pytest.raises(ValueError, match="poses that require grad"):
        local_observations(torch.zeros(2, 4, 3, requires_grad=True), 3, 2.5)
    with pytest.raises(ValueError, match="is not finite"):
        env.step({"pursuer": torch.full((2, 3, 2), float("nan"))})
    # nothing shared (observation caches, generators) was left broken
    torch.testing.assert_close(play(make_env("p2", num_envs=2)), want)
    torch.testing.assert_close(play(env), want)


def test_a_resume_checks_its_metrics_file_before_training(ws, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(ws.run, run)
    (run / "metrics.csv").write_bytes(b"garbage\x00\xff,,\n1,2\n")
    before = snapshot(run)
    assert main(["train", "--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "metrics.csv: not a metrics file" in err[0]
    (run / "metrics.csv").write_text("episodes,env_steps\n8,64\nx,y\n16,128\n")
    assert main(["train", "--resume", str(run)]) == 2
    assert "line 3 is not a row of numbers" in capsys.readouterr().err
    (run / "metrics.csv").write_bytes(before["metrics.csv"])
    assert snapshot(run) == before  # nothing written by the refused resumes


@pytest.mark.parametrize("call, error, needle", API_CASES)
def test_api_bad_input_raises_a_clear_error(ws, call, error, needle):
    before = snapshot(ws.mixed)
    with pytest.raises(error) as info:
        call(ws)
    assert isinstance(info.value, ValueError | CheckpointError | RunFolderBusy)
    assert needle in str(info.value)
    assert "\n" not in str(info.value).strip()
    assert snapshot(ws.mixed) == before


def test_the_table_is_big_enough():
    assert len(CLI_CASES) + len(API_CASES) >= 60


def test_readme_order_of_overrides_is_accepted(tmp_path, capsys):
    # `shoal train p1_maddpg --out D seed=1` (key=value after an option) is parsed, and a bad
    # value given that way is still refused by name
    out = tmp_path / "D"
    assert main(["train", "p1_maddpg", "--out", str(out), "seed=1", "train.eval_every=0"]) == 2
    assert "train.eval_every: 0" in capsys.readouterr().err
    assert not out.exists()
    cfg_words = [f"{k}={v}" for k, v in (("train.total_episodes", 4), ("train.num_envs", 4))]
    words = cfg_words + ["algo.params.warmup_steps=8", "algo.params.batch_size=8"]
    words += ["train.eval_episodes=2", "eval.episodes=2", "eval.evaders=[flee]"]
    words += ["scenario_overrides.max_steps=5", "algo.params.hidden=8"]
    assert main(["train", "p1_maddpg", "--out", str(out), "seed=1", *words]) == 0
    assert load_policy(out).cfg.seed == 1


def _wait_for(predicate, proc, timeout=60.0):
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"the training ended early: {proc.communicate()[0]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out")
        time.sleep(0.05)


def _start_training(ws, out: Path) -> subprocess.Popen:
    cmd = [*SHOAL, "train", str(ws.root / "tiny.yaml"), "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    # stderr (the progress bar) into a file, so a full pipe can never stall the training
    with (out.parent / f"{out.name}.stderr").open("w") as err:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env)


def test_a_second_training_into_a_busy_folder_is_refused(ws, tmp_path, capsys):
    out = tmp_path / "busy"
    first = _start_training(ws, out)
    try:
        lock = out / ".lock"
        _wait_for(lambda: lock.is_file() and lock.read_text().strip().isdigit(), first)
        assert main(["train", str(ws.root / "tiny.yaml"), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and err.startswith("shoal: error: ")
        assert f"{out}: another training is using this run folder (pid {first.pid})" in err
        assert not (out / "checkpoints").exists()  # the second saved nothing
        assert lock.read_text() == f"{first.pid}\n"  # the owner's pid, untouched
    finally:
        first.kill()  # kill -9: the OS drops its lock
        first.communicate()
    runner = Runner(load_experiment(ws.root / "tiny.yaml"), out, progress=False)
    assert runner.lock()  # no stale lock after kill -9
    runner.unlock()


def test_two_quick_ctrl_c_stop_with_a_checkpoint_and_no_traceback(ws, tmp_path):
    out = tmp_path / "ctrlc"
    proc = _start_training(ws, out)
    _wait_for(lambda: (out / "metrics.csv").is_file(), proc)  # the training loop has begun
    time.sleep(0.5)
    # Ctrl-C, then again and again (every 2 ms, as an impatient user's held key does) until
    # the process has exited: through the stop, the save, the report and the clean-up. One
    # of these used to land after the runner had restored the default handler (in a
    # progress bar's __del__: "Exception ignored ... Traceback", or in the report: exit 130)
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGINT)
        time.sleep(0.002)
    proc.wait(timeout=10)
    lines = proc.stdout.readlines()
    stderr = (tmp_path / "ctrlc.stderr").read_text()
    # after the stop every Ctrl-C is ignored: the run stopped at a loop boundary, saved its
    # checkpoint, reported and exited with the interrupted status (130), with no traceback
    assert proc.returncode == 130, stderr
    assert "interrupted" not in stderr  # not a KeyboardInterrupt caught by main()
    assert "Traceback" not in "".join(lines) + stderr
    assert any(line.startswith("checkpoint saved") for line in lines), lines
    assert (out / "checkpoints" / "last.pt").is_file()


def test_resume_after_kill_9_removes_debris_and_duplicated_metrics_rows(ws, tmp_path):
    run = tmp_path / "run"
    Runner(load_experiment(None, TINY), run, progress=False).run(max_iterations=40)
    episodes = resume_runner(run).episodes
    ckpt = run / "checkpoints"
    metrics = run / "metrics.csv"
    rows = metrics.read_text().splitlines()
    assert len(rows) >= 2  # a periodic evaluation was logged
    # kill -9 during a save: temp files; between the CSV row and the save: a row too many
    for name in (".last.pt.abc123.tmp", ".best.pt.x9.tmp"):
        (ckpt / name).write_bytes(b"partial")
    late = rows[-1].split(",")
    late[0] = str(episodes + 40)
    metrics.write_text("\n".join([*rows, ",".join(late), "1"]) + "\n")  # + a cut-off row
    resumed = resume_runner(run, progress=False)
    resumed.run(max_iterations=1)
    assert sorted(p.name for p in ckpt.iterdir()) == ["last.pt"]
    kept = metrics.read_text().splitlines()
    assert kept[: len(rows)] == rows
    assert all(float(r.split(",")[0]) <= resumed.episodes for r in kept[1:])
    counts = [r.split(",")[0] for r in kept[1:]]
    assert len(counts) == len(set(counts))  # no duplicated rows


def _digests(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_the_shipped_data_files_are_byte_identical_after_any_commands(ws, tmp_path, monkeypatch):
    shipped = {d: _digests(PACKAGE_DIR / d) for d in ("robot/data", "policies/data")}
    monkeypatch.chdir(tmp_path)
    data = str(PACKAGE_DIR / "robot" / "data")
    commands = [
        ["fit-dynamics", "--iters", "5"],  # default --out: ./fs_weights.pt
        ["fit-dynamics", "--iters", "5", "--out", f"{data}/fs_weights.pt"],
        ["fit-dynamics", "--data", f"{data}/p2_table.csv", "--iters", "5", "--out", "w.pt"],
        ["export-evader", str(ws.run), "--out", f"{PACKAGE_DIR}/policies/data/adversarial.pt"],
        ["simulate", "--episodes", "2", "--no-gif", "--no-progress", "max_steps=20"],
        ["simulate", "--evader", "adversarial", "--episodes", "2", "--no-gif", "--no-progress"],
        ["simulate", "--episodes", "2", "--no-gif", "dynamics_weights=fs_weights.pt"],
        ["simulate", "--episodes", "1", "--out", f"{data}", "--no-gif"],
        ["eval", str(ws.run), "--episodes", "2", "--evader", "adversarial"],
        ["calibrate", "--episodes", "1", "--out", f"{data}/calibration.md", "max_steps=5"],
        ["calibrate", "--episodes", "1", "--out", "cal.md", "max_steps=5"],
    ]
    for argv in commands:
        try:
            main(argv)
        except SystemExit:
            pass
        assert {d: _digests(PACKAGE_DIR / d) for d in shipped} == shipped, argv
    assert (tmp_path / "fs_weights.pt").is_file() and (tmp_path / "cal.md").is_file()
