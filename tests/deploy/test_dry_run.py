"""The dry run end to end: the runtime and the virtual robots over loopback and a pty, one
fault each; every affected robot stops within the bound. One run goes through two real
processes (``shoal dry-run``); the others run the same two loops as threads (no start-up)."""

from __future__ import annotations

import json

import pytest

from shoal.cli import main
from shoal.deploy.dry_run import dry_run
from shoal.deploy.session_log import read_session_log
from shoal.deploy.wire import ROBOT_WATCHDOG_S, Flags

BOUND_S = 0.5  # every robot stops within 0.5 s of any fault, link loss included (docs/deploy.md)
SLACK_S = 0.25  # scheduling jitter of two loops on a loaded 2-core machine, x speedup


@pytest.mark.parametrize(
    "fault", ["feed-loss", "stale-pose", "corrupt-frames", "e-stop", "link-loss", "none"]
)
def test_every_affected_robot_stops_within_the_bound(runs, tmp_path, fault):
    export = runs["discrete"][1].out_dir
    # x5 (not the default x10): the bounds are in session seconds, so the loops' scheduling
    # jitter on a loaded 2-core machine counts half as much
    rep = dry_run(
        export,
        fault=fault,
        max_steps=10,
        fault_step=3,
        in_process=True,
        workdir=tmp_path,
        speedup=5.0,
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
    for r in affected:
        assert r["time_to_stop_s"] is not None, r
        assert 0 <= r["time_to_stop_s"] <= BOUND_S + SLACK_S, r
    if fault == "stale-pose":  # the others play on
        others = [r for r in rep["robots"] if r["commanded"] and not r["affected"]]
        assert all(r["stopped_by"] is None for r in others)
    if fault == "e-stop":
        assert {r["stopped_by"] for r in affected} == {"ESTOP frame"}
        assert run["resumed_after_clear_s"] is not None  # play resumes once cleared
    if fault == "corrupt-frames":
        assert sum(run["poses"]["rejected"].values()) > 0
        assert sum(run["frames"]["rejected"].values()) > 0
    if fault == "link-loss":  # the robots' own watchdog, fed by keepalives until the link died
        assert {r["stopped_by"] for r in affected} == {"robot watchdog"}
        assert all(r["time_to_stop_s"] <= ROBOT_WATCHDOG_S + SLACK_S for r in affected)


def test_keepalives_feed_the_robot_watchdogs_between_decisions(runs, tmp_path):
    rep = dry_run(runs["discrete"][1].out_dir, max_steps=8, in_process=True, workdir=tmp_path)
    session = read_session_log(rep["runs"][0]["session_log"])
    frames = session.of("frame")
    keep = [f for f in frames if f["flags"] == int(Flags.KEEPALIVE)]
    assert keep, "no keepalive between decisions"
    for rid in {f["id"] for f in frames}:  # no robot goes a watchdog period without a frame
        ts = [f["t"] for f in frames if f["id"] == rid]
        gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
        assert max(gaps) < ROBOT_WATCHDOG_S + SLACK_S, (rid, max(gaps))
    # and the robots never stopped for it on a healthy link
    assert all(r["stopped_by"] is None for r in rep["robots"])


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
