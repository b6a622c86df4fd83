"""The dry run end to end: the runtime and the virtual robots over loopback and a pty, one
fault each; every affected robot stops within the bound. One run goes through two real
processes (``shoal dry-run``); the others run the same two loops as threads (no start-up)."""

from __future__ import annotations

import json

import pytest

from shoal.cli import main
from shoal.deploy.dry_run import dry_run

BOUND_S = 0.5  # every robot has a stop within 0.5 s of a fault the runtime can see (docs/deploy.md)
ROBOT_WATCHDOG_S = 0.75  # the virtual robots' own watchdog: 1.5 dt (link-loss)
SLACK_S = 0.25  # scheduling jitter of two loops on a loaded 2-core machine, x speedup


@pytest.mark.parametrize(
    "fault", ["feed-loss", "stale-pose", "corrupt-frames", "e-stop", "link-loss", "none"]
)
def test_every_affected_robot_stops_within_the_bound(runs, tmp_path, fault):
    export = runs["discrete"][1].out_dir
    rep = dry_run(
        export, fault=fault, max_steps=10, fault_step=3, in_process=True, workdir=tmp_path
    )
    run = rep["runs"][0]
    assert run["stderr"] == {}
    assert run["steps"] >= 1 and rep["latency_ms"]["n"] >= 1
    affected = [r for r in rep["robots"] if r["affected"]]
    if fault == "none":
        assert affected == [] and run["ended_by"] in ("capture", "max_steps")
        assert all(r["stopped_by"] is None for r in rep["robots"])
        assert run["frames"]["rejected"] == {} and run["poses"]["rejected"] == {}
        return
    assert run["ended_by"] in ("fault_window", "capture")
    if run["ended_by"] == "capture" and run["fault_at_s"] is None:
        pytest.skip("captured before the fault")
    expected = {"stale-pose": 1}.get(fault, 3)
    assert len(affected) == expected
    bound = ROBOT_WATCHDOG_S if fault == "link-loss" else BOUND_S
    for r in affected:
        assert r["time_to_stop_s"] is not None, r
        assert 0 <= r["time_to_stop_s"] <= bound + SLACK_S, r
    if fault == "stale-pose":  # the others play on
        others = [r for r in rep["robots"] if r["commanded"] and not r["affected"]]
        assert all(r["stopped_by"] is None for r in others)
    if fault == "e-stop":
        assert {r["stopped_by"] for r in affected} == {"ESTOP frame"}
        assert run["resumed_after_clear_s"] is not None  # play resumes once cleared
    if fault == "corrupt-frames":
        assert sum(run["poses"]["rejected"].values()) > 0
        assert sum(run["frames"]["rejected"].values()) > 0
    if fault == "link-loss":
        assert {r["stopped_by"] for r in affected} == {"robot watchdog"}


def test_dry_run_command_with_two_processes(runs, tmp_path, capsys):
    run_dir = runs["discrete"][0]
    out = tmp_path / "report.json"
    args = ["dry-run", "--policy", str(run_dir), "--fault", "feed-loss", "--max-steps", "8"]
    args += ["--fault-step", "2", "--json", str(out), "--workdir", str(tmp_path / "w")]
    assert main(args) == 0
    rep = json.loads(out.read_text())
    run = rep["runs"][0]
    assert run["runtime_exit"] == 0 and run["runtime_ended_by"] == "SIGTERM"
    affected = [r for r in rep["robots"] if r["affected"]]
    assert len(affected) == 3
    assert all(
        r["time_to_stop_s"] is not None and r["time_to_stop_s"] <= BOUND_S + SLACK_S
        for r in affected
    )
    assert rep["frames"]["sent"] > 0 and rep["latency_ms"]["p99"] is not None
    assert "robot 1: stop" in capsys.readouterr().out
