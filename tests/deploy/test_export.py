"""ONNX export: onnxruntime matches the torch actor on real observations; policy.json says
what the runtime needs; bad folders are clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

import shoal.deploy.export as export_module
from shoal.cli import main
from shoal.config import load_scenario
from shoal.deploy.export import (
    PARITY_TOLERANCE,
    DeterministicActor,
    ExportError,
    load_exported_actor,
    manifest_scenario,
    onnx_session,
    read_manifest,
    sample_observations,
)
from shoal.deploy.runtime import OnnxBackend, TorchBackend
from shoal.env.core import PursuitEnv
from shoal.make import make_env, make_env_for
from shoal.policies.learned import export_actor, load_actor_file, load_policy


@pytest.mark.parametrize("kind", ["discrete", "continuous", "maddpg"])
def test_onnxruntime_matches_torch_on_real_observations(runs, kind):
    run, exported = runs[kind]
    manifest = exported.manifest
    team = load_policy(run)
    scenario = manifest_scenario(manifest)
    # a batch the export never saw: another seed, random play of both teams
    obs = sample_observations(scenario, team.team_name, batch=32, steps=6, seed=123)
    module = DeterministicActor(team.actor)
    with torch.no_grad():
        ref_action, ref_raw = module(obs)
        mode = team.actor.mode(obs)  # what evaluation plays
    sess = onnx_session(exported.out_dir / "actor.onnx")
    action, raw = sess.run(["action", "raw"], {"obs": obs.numpy()})
    assert np.abs(raw - ref_raw.numpy()).max() <= PARITY_TOLERANCE
    if manifest["team"]["discrete"]:
        assert action.dtype == np.int64 and (action == mode.numpy()).all()
    else:
        assert np.abs(action - mode.numpy()).max() <= PARITY_TOLERANCE
    assert np.abs(action - ref_action.numpy()).max() <= PARITY_TOLERANCE
    # the parity measured at export, recorded in the manifest
    par = manifest["parity"]
    assert par["max_abs_action"] <= PARITY_TOLERANCE and par["max_abs_raw"] <= PARITY_TOLERANCE
    # the runtime's two backends play the same actions
    one = obs[:1].numpy()
    on, tb = (
        OnnxBackend(exported.out_dir, manifest)(one),
        TorchBackend(exported.out_dir, manifest)(one),
    )
    assert np.abs(on.astype(np.float64) - tb.astype(np.float64)).max() <= PARITY_TOLERANCE


@pytest.mark.parametrize("kind", ["discrete", "maddpg"])
def test_manifest_describes_layout_actions_model_and_limits(runs, kind):
    run, exported = runs[kind]
    m = read_manifest(exported.out_dir)
    assert m == json.loads((exported.out_dir / "policy.json").read_text())
    scenario = manifest_scenario(m)
    cfg = load_policy(run).cfg
    assert scenario == load_scenario(cfg.scenario, cfg.scenario_overrides)
    team = PursuitEnv(scenario).team("pursuer")
    obs = m["observation"]
    assert obs["obs_dim"] == team.obs_dim == m["onnx"]["inputs"][0]["shape"][2]
    assert sum(b["size"] for b in obs["blocks"]) == obs["obs_dim"]
    assert m["normalisation"]["kind"] == "none" and m["normalisation"]["inside_graph"]
    grid = m["action"]["grid"]
    assert len(grid) == team.model.n_discrete
    per_agent = torch.arange(len(grid))[:, None].expand(-1, team.n_agents)
    f, b = team.model.cpg_command(per_agent, team.limits, discrete=True)  # [K, n]
    assert [g["f_hz"] for g in grid] == pytest.approx(f[:, 0].tolist())
    assert [g["b_rad"] for g in grid] == pytest.approx(b[:, -1].tolist())
    assert m["dt_s"] == scenario.dt and m["model"]["name"] == scenario.robots.model
    assert m["limits"]["f_range_hz"] == [0.5, 1.2]
    assert len(m["limits"]["agents"]) == team.n_agents
    actor = load_exported_actor(exported.out_dir)
    ref = load_policy(run).actor
    for (k, v), (k2, v2) in zip(actor.state_dict().items(), ref.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)


def test_export_command_and_its_errors(runs, tmp_path, capsys):
    run, _ = runs["discrete"]
    assert main(["export", str(run), "--out", str(tmp_path / "exp")]) == 0
    assert "parity" in capsys.readouterr().out
    assert {p.name for p in (tmp_path / "exp").iterdir()} == {
        "actor.onnx",
        "actor.pt",
        "policy.json",
    }
    assert main(["export", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "not a training run folder" in capsys.readouterr().err
    with pytest.raises(ExportError, match="not a `shoal export` folder"):
        read_manifest(tmp_path)
    (tmp_path / "policy.json").write_text('{"format": "other"}')
    with pytest.raises(ExportError, match="not a shoal-policy manifest"):
        read_manifest(tmp_path)


def test_make_env_for_builds_the_env_a_run_was_trained_for(runs, tmp_path):
    """A continuous-action run refuses a discrete env with a message that names the fix;
    make_env_for gives each run its own env, where it plays."""
    cont = load_policy(runs["continuous"][0])
    grid_env = make_env("p2", num_envs=2, actions="discrete")
    with pytest.raises(ValueError, match=r"set actions=continuous .*make_env_for"):
        cont.policy_for(grid_env.team("pursuer"))
    assert not make_env_for(cont).discrete
    # P1's waypoint actions on the same observations: the (f, b) policy would play nonsense
    waypoint = make_env("p2", num_envs=2, model="tailbeat").team("pursuer")
    assert (waypoint.obs_dim, waypoint.n_actions) == (grid_env.team("pursuer").obs_dim, 2)
    with pytest.raises(ValueError, match=r"datadriven motion model.*reads waypoint .*model="):
        cont.policy_for(waypoint)
    exported = export_actor(runs["continuous"][0], tmp_path / "actor.pt")
    with pytest.raises(ValueError, match=r"datadriven motion model"):
        load_actor_file(exported, waypoint)
    load_actor_file(exported, make_env("p2", num_envs=2).team("pursuer"))  # its own plays
    run = runs["discrete"][0]
    team = load_policy(run)
    env = make_env_for(run, num_envs=3)
    assert env.discrete and env.cfg.max_steps == 15  # the run's scenario_overrides
    obs, _ = env.reset(seed=0)
    act = team.policy_for(env.team("pursuer"))(obs["pursuer"])
    env.step({"pursuer": act})
    bigger = make_env_for(team, num_envs=1, n_pursuers=4)
    assert bigger.n_pursuers == 4 and bigger.discrete


def test_a_policy_json_that_breaks_its_schema_is_refused_on_load(runs, tmp_path):
    """policy.json is checked against its schema when an export folder is read (deploy,
    dry-run, the torch backend): one ExportError naming the file and the field, before any
    folder is made or socket opened."""
    _, exported = runs["discrete"]
    folder = tmp_path / "edited"
    shutil.copytree(exported.out_dir, folder)
    manifest = json.loads((folder / "policy.json").read_text())
    del manifest["scenario"]
    (folder / "policy.json").write_text(json.dumps(manifest))
    with pytest.raises(ExportError, match=r"edited/policy.json: breaks its schema .*'scenario'"):
        read_manifest(folder)
    manifest["scenario"] = {}
    manifest["dt_s"] = -0.5
    (folder / "policy.json").write_text(json.dumps(manifest))
    with pytest.raises(ExportError, match=r"at dt_s: -0.5 is less than or equal"):
        read_manifest(folder)
    assert read_manifest(exported.out_dir)["version"] == 3


def test_a_failed_parity_check_leaves_no_deployable_folder(runs, tmp_path, monkeypatch):
    """The manifest is written last, only after onnxruntime and torch agree: a failed check
    (or a graph edited after the export) leaves a folder that deploy and dry-run refuse."""
    run, exported = runs["discrete"]
    folder = tmp_path / "again"
    shutil.copytree(exported.out_dir, folder)  # a previous, good export in the same folder
    monkeypatch.setattr(export_module, "PARITY_TOLERANCE", -1.0)  # any difference now fails
    with pytest.raises(ExportError, match="disagree.*no policy.json written"):
        export_module.export_run(run, folder)
    assert not (folder / "policy.json").exists()
    with pytest.raises(ExportError, match="no policy.json"):
        read_manifest(folder)
    monkeypatch.undo()
    good = tmp_path / "good"
    shutil.copytree(exported.out_dir, good)
    manifest = json.loads((good / "policy.json").read_text())
    manifest["parity"]["max_abs_action"] = 0.5  # a manifest claiming a failed check
    (good / "policy.json").write_text(json.dumps(manifest))
    with pytest.raises(ExportError, match="parity check failed"):
        read_manifest(good)
    shutil.copy(exported.out_dir / "policy.json", good / "policy.json")
    graph = good / "actor.onnx"
    graph.write_bytes(graph.read_bytes() + b"\0")  # edited after the export
    with pytest.raises(ExportError, match="not the graph policy.json was written for"):
        OnnxBackend(good, read_manifest(good))
    assert OnnxBackend(exported.out_dir, read_manifest(exported.out_dir)) is not None
