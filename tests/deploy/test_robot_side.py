"""examples/robot_side.py: a robot computer's policy with numpy and onnxruntime only (no
shoal, no torch) plays every action `load_policy` plays, from the same poses."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from shoal.deploy.export import ExportError, bilinear, check_manifest, manifest_scenario
from shoal.env.observations import observe
from shoal.make import make_env
from shoal.policies.learned import load_policy

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "robot_side.py"
# the example runs where shoal and torch cannot be imported (as on a robot computer)
NO_SHOAL = (
    "import runpy, sys\n"
    "for name in ('shoal', 'torch'):\n"
    "    sys.modules[name] = None  # importing it now raises ImportError\n"
    "sys.argv = ['robot_side.py', *sys.argv[1:]]\n"
    f"runpy.run_path({str(EXAMPLE)!r}, run_name='__main__')\n"
)


def poses_of_play(scenario, decisions: int, seed: int = 0) -> torch.Tensor:
    """[decisions, N, 3] poses met in random play of both teams (50 envs in parallel)."""
    E = 50
    env = make_env(scenario, num_envs=E, evader="random", pursuers="random")
    env.reset(seed=seed)
    out = []
    while len(out) * E < decisions:
        _, _, _, _, info = env.step({})
        out.append(info["pose"].clone())
    return torch.cat(out)[:decisions]


@pytest.mark.parametrize("kind", ["discrete", "continuous", "maddpg"])
def test_robot_side_matches_load_policy_without_shoal(runs, kind, tmp_path):
    run, exported = runs[kind]
    manifest = exported.manifest
    scenario = manifest_scenario(manifest)
    poses = poses_of_play(scenario, 500)
    np.save(tmp_path / "poses.npy", poses.numpy())
    out = tmp_path / "decisions.npz"
    cmd = [sys.executable, "-c", NO_SHOAL, str(exported.out_dir)]
    cmd += ["--poses", str(tmp_path / "poses.npy"), "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    got = np.load(out)
    # what shoal plays from the same poses: its observation builder and the trained actor
    team = load_policy(run)
    name = team.team_name
    obs = observe(scenario, poses)[name]  # [500, n, D]
    with torch.no_grad():
        want = team.actor.mode(obs).numpy()
    np.testing.assert_allclose(got["observations"], obs.numpy(), atol=2e-5)
    assert got["actions"].shape == want.shape and len(want) == 500
    if manifest["team"]["discrete"]:
        assert (got["actions"] == want).all()  # every action of the 500 decisions
    else:
        np.testing.assert_allclose(got["actions"], want, atol=1e-5)
    # the commands: the motion model's own map of those actions
    spec = make_env(scenario).team(name)
    f, b = spec.model.cpg_command(
        torch.as_tensor(want), spec.limits, discrete=manifest["team"]["discrete"]
    )
    rule = manifest["action"].get("command_rule", {})
    exact = np.stack([f.numpy(), b.numpy()], -1)
    if "axis" not in rule:  # an affine rule (or the grid): exactly the motion model's map
        np.testing.assert_allclose(got["commands"], exact, atol=1e-6)
        return
    # a tabulated rule (tail-beat waypoints through F_s's inverse): exactly the table's
    # interpolation, and close to the exact map except near the inverse's switches
    table = torch.tensor(np.stack([rule["f_hz"], rule["b_rad"]], -1), dtype=torch.float64)
    flat = torch.as_tensor(want, dtype=torch.float64).reshape(-1, 2).clamp(-1, 1)
    interp = bilinear(torch.tensor(rule["axis"], dtype=torch.float64), table, flat)
    np.testing.assert_allclose(got["commands"].reshape(-1, 2), interp.numpy(), atol=1e-6)
    err = np.abs(got["commands"] - exact).reshape(-1, 2)
    assert np.median(err[:, 0]) < 0.01 and np.median(err[:, 1]) < 0.01  # Hz, rad


def test_robot_side_refuses_another_version(runs, tmp_path):
    _, exported = runs["discrete"]
    folder = tmp_path / "old"
    folder.mkdir()
    for f in exported.out_dir.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    text = (folder / "policy.json").read_text().replace('"version": 3', '"version": 1', 1)
    (folder / "policy.json").write_text(text)
    done = subprocess.run(
        [sys.executable, "-c", NO_SHOAL, str(folder)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode != 0 and "this file reads shoal-policy version 3" in done.stderr


def test_manifest_schema_states_the_conventions(runs):
    manifest = runs["continuous"][1].manifest
    check_manifest(manifest)  # what export wrote passes the shipped schema
    conv = manifest["conventions"]
    assert "cos psi dx + sin psi dy" in conv["robot_frame"]
    assert "psi_other - psi_self" in conv["relative_heading"]
    rule = manifest["action"]["command_rule"]
    assert rule["f_hz"]["offset"] == pytest.approx(0.85) and rule["f_hz"]["gain"][
        0
    ] == pytest.approx(0.35)
    for broken, where in [
        ({k: v for k, v in manifest.items() if k != "conventions"}, "(top level)"),
        ({**manifest, "version": 4}, "version"),
        (
            {**manifest, "action": {**manifest["action"], "command_rule": None}},
            "action/command_rule",
        ),
    ]:
        with pytest.raises(ExportError, match=re.escape(f"schema at {where}")):
            check_manifest(broken)
