"""Session logs close the loop: a dry-run's log replays as pictures, and the F_s fit from a
log of logged commands and pose-differenced velocities recovers the model."""

from __future__ import annotations

import hashlib
import json
import math
import os
import time

import pytest
import torch

from shoal.cli import main
from shoal.config import load_scenario
from shoal.deploy.dry_run import dry_run
from shoal.deploy.link import SerialCommandLink, UdpPoseListener
from shoal.deploy.session_log import (
    KEEPALIVE_FLAG,
    SessionLog,
    SessionLogExists,
    read_session_log,
    samples_from_log,
    trajectory_from_log,
    trials_from_logs,
)
from shoal.deploy.virtual_robot import VirtualRobots
from shoal.deploy.wire import Flags
from shoal.robot.dynamics import ForwardModel, default_forward_model
from shoal.robot.fit import DataError, fit_dynamics
from shoal.robot.motion import B_GRID_DEG, F_GRID_HZ

# the CSV path's leave-one-out RMSE on P2's table (docs/robot.md): the bar a log fit meets x2
CSV_LOO_V, CSV_LOO_OMEGA = 0.0348, 0.0557


def test_a_dry_run_log_replays(runs, tmp_path, capsys):
    # speedup 2 (not the default 10): on a loaded machine a 10x session misses pose samples at
    # the ends of the intervals the refit reads, and the interval count below is what it checks
    rep = dry_run(
        runs["discrete"][1].out_dir, max_steps=6, in_process=True, workdir=tmp_path, speedup=2.0
    )
    log = rep["runs"][0]["session_log"]
    traj = trajectory_from_log(read_session_log(log))
    T = traj.actions.shape[0]
    assert traj.poses.shape == (T + 1, 4, 3) and T >= 5
    assert main(["replay", log, "--out", str(tmp_path / "pics")]) == 0
    assert (tmp_path / "pics" / "trajectory.png").stat().st_size > 0
    assert (tmp_path / "pics" / "episode.gif").stat().st_size > 0
    # keepalives between decisions do not cut the command intervals the refit reads
    session = read_session_log(log)
    assert any(f["flags"] == KEEPALIVE_FLAG == int(Flags.KEEPALIVE) for f in session.of("frame"))
    samples = samples_from_log(session)
    assert len(samples.v) >= 3 * 3, dict(samples.dropped)  # three robots, most intervals kept
    assert samples.dropped.get("interval", 0) == 0
    # the robots' ground-truth log replays too
    truth = trajectory_from_log(read_session_log(rep["runs"][0]["robots_log"]))
    assert truth.poses.shape[1] == 4
    (tmp_path / "bad.jsonl").write_text("not json\n")
    assert main(["replay", str(tmp_path / "bad.jsonl")]) == 2
    assert "not a shoal session log" in capsys.readouterr().err


def test_a_dry_run_writes_mcap_that_the_mcap_reader_opens(runs, tmp_path, capsys):
    from mcap.reader import make_reader  # noqa: PLC0415 - the deploy extra

    rep = dry_run(
        runs["discrete"][1].out_dir,
        max_steps=6,
        in_process=True,
        workdir=tmp_path,
        fault="e-stop",
        fault_step=3,
        log_format="mcap",
    )
    log = rep["runs"][0]["session_log"]
    assert log.endswith(".mcap")
    with open(log, "rb") as fh:  # the mcap package's own reader: channels, schemas, messages
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert {"/shoal/header", "/shoal/pose", "/shoal/frame", "/shoal/decision"} <= topics
        assert "/shoal/event" in topics  # the safety channel: the e-stop's events
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        events = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/shoal/event"])]
    assert any(e["what"] == "estop" for e in events)
    # shoal reads it back as it reads JSON lines: same kinds, replayable
    session = read_session_log(log)
    assert session.footer is not None and len(session.of("decision")) >= 3
    traj = trajectory_from_log(session)
    assert traj.poses.shape[1] == 4
    assert main(["replay", log, "--out", str(tmp_path / "pics"), "--no-gif"]) == 0
    assert (tmp_path / "pics" / "trajectory.png").stat().st_size > 0


def test_an_mcap_log_cut_short_reads_up_to_its_last_whole_message(tmp_path):
    path = tmp_path / "s.mcap"
    with SessionLog(path, {"role": "deploy"}) as log:
        for k in range(50):
            log.write("pose", 0.5 * k, seq=k, t_s=0.5 * k, robots=[[1, 0.0, 0.0, 0.0, 1.0]])
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    cut = read_session_log(tmp_path / "cut.mcap")
    assert 10 < len(cut.of("pose")) < 50 and cut.footer is None
    assert [r["seq"] for r in cut.of("pose")] == list(range(len(cut.of("pose"))))
    with pytest.raises(SessionLogExists):
        SessionLog(path, {"role": "deploy"})
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"junk" * 10)
    with pytest.raises(DataError, match="not a shoal session log"):
        read_session_log(tmp_path / "junk.mcap")


@pytest.fixture(scope="module")
def sweep_log(tmp_path_factory):
    """Three virtual robots with the model's noise, each sweeping the 28-command grid four
    times (one command per decision step), in a pool large enough that no wall interferes;
    a fake clock, so it takes no real time."""
    tmp = tmp_path_factory.mktemp("sweep")
    scenario = load_scenario("p2", {"pool": (40.0, 40.0), "max_steps": 1000})
    clock = type("Clock", (), {"t": 10.0, "__call__": lambda self: self.t})()
    listener = UdpPoseListener(known_ids={1, 2, 3, 4})
    ids = {1: 0, 2: 1, 3: 2, 4: 3}
    world = VirtualRobots(
        scenario, ids, listener.address, "pty", clock=clock, opponent="stationary",
        log_path=tmp / "sweep.jsonl", seed=3, robot_timeout_s=10.0,  # one frame per step
    )  # fmt: skip
    # start near the centre (the spawn rule spreads robots over the whole 40 m pool)
    world.start = torch.tensor([[-3.0, 0.0, 0.0], [0.0, 3.0, 1.0], [3.0, 0.0, 2.0], [0, -3, 0]])
    link = SerialCommandLink(world.serial_path, rate_hz=1e4, burst=10, clock=clock)
    grid = [(f, b) for f in F_GRID_HZ for b in B_GRID_DEG]
    for step in range(4 * len(grid)):
        for k, rid in enumerate((1, 2, 3)):
            f, b = grid[(step * 5 + 11 * k) % len(grid)]
            link.send(rid, f, math.radians(b))
        time.sleep(0.001)
        for _ in range(50):  # 0.5 s in 10 ms ticks
            clock.t += 0.01
            world.tick()
            listener.poll()
    world.close()
    link.close()
    listener.close()
    return tmp / "sweep.jsonl"


def test_fit_from_a_log_recovers_the_model(sweep_log, tmp_path, capsys):
    trials, report = trials_from_logs([sweep_log])
    assert len(trials) == 28 and report["samples_used"] > 250
    fit = fit_dynamics(trials, iters=1000, leave_one_out=False)
    truth = default_forward_model()(trials.f_hz, trials.b_deg)
    with torch.no_grad():
        pred = ForwardModel(fit.net)(trials.f_hz, trials.b_deg)
    err = ((pred - truth) ** 2).mean(0).sqrt()
    assert float(err[0]) <= 2 * CSV_LOO_V and float(err[1]) <= 2 * CSV_LOO_OMEGA
    # the command line reports the figures of the CSV path
    out = tmp_path / "w.pt"
    args = ["fit-dynamics", "--from-log", str(sweep_log), "--out", str(out), "--iters", "300"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "leave-one-out RMSE" in text and "clean intervals" in text and out.is_file()


def test_a_log_without_repeated_commands_is_a_clear_error(runs, tmp_path):
    rep = dry_run(runs["continuous"][1].out_dir, max_steps=4, in_process=True, workdir=tmp_path)
    with pytest.raises(DataError, match="at least 6 are needed"):
        trials_from_logs([rep["runs"][0]["session_log"]])


def test_a_session_log_is_never_overwritten(runs, tmp_path, capsys):
    """SessionLog creates its file exclusively; deploy, virtual-robot and dry-run refuse an
    existing log (or a workdir holding one) before doing anything, with one error line."""
    old = tmp_path / "trial.jsonl"
    old.write_text('{"kind": "header"}\n{"kind": "decision"}\n')
    digest = hashlib.sha256(old.read_bytes()).hexdigest()
    with pytest.raises(SessionLogExists, match="never overwritten"):
        SessionLog(old, {"robots": {}})
    export = str(runs["discrete"][1].out_dir)
    master, slave = os.openpty()
    deploy = ["deploy", "--policy", export, "--config", str(tmp_path / "deploy.yaml")]
    (tmp_path / "deploy.yaml").write_text(
        f"robots: {{1: 0, 2: 1, 3: 2, 4: 3}}\nserial: {os.ttyname(slave)}\nlog: {old}\n"
    )
    vr = ["virtual-robot", "--robots", "4", "--serial", "pty", "--poses", "udp://127.0.0.1:9"]
    vr += ["--policy", export, "--log", str(old)]
    (tmp_path / "w").mkdir()
    earlier = tmp_path / "w" / "ep0_session.jsonl"
    earlier.write_text(old.read_text())
    dry = ["dry-run", "--policy", export, "--workdir", str(tmp_path / "w"), "--max-steps", "4"]
    for argv, needle in [(deploy, "log="), (vr, "--log"), (dry, "--workdir")]:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("shoal: error:") and needle in err[0], err
    assert hashlib.sha256(old.read_bytes()).hexdigest() == digest
    assert hashlib.sha256(earlier.read_bytes()).hexdigest() == digest
    os.close(master)
    os.close(slave)


@pytest.mark.parametrize(
    ("kind", "fields", "message"),
    [
        ("decision", {"step": 0, "poses": [[0.0, 0.0, 0.0], [1.0, 2.0]], "commands": []},
         r"decision record 0 at poses/1: .* is too short"),
        ("pose", {"seq": 0, "t_s": 0.0}, r"pose record 1: 'robots' is a required property"),
        ("frame", {"id": 1, "seq": 0, "f": "fast", "b": 0.0, "flags": 0},
         r"frame record 0 at f: 'fast' is not of type 'number'"),
    ],
)  # fmt: skip
def test_a_record_that_breaks_its_schema_is_named_on_load(tmp_path, kind, fields, message):
    """Each record is checked against its kind's schema when a log is read: one DataError
    naming the file, the record and the field (not a traceback later, in replay or the fit)."""
    path = tmp_path / "bad.jsonl"
    with SessionLog(path, {"role": "deploy", "robots": {"1": 0}}) as log:
        log.write("pose", 0.0, seq=0, t_s=0.0, robots=[[1, 0.0, 0.0, 0.0, 1.0]])
        log.write(kind, 0.5, **fields)
    with pytest.raises(DataError, match=f"{path.name}: {message}"):
        read_session_log(path)
    good = tmp_path / "good.jsonl"
    with SessionLog(good, {"role": "deploy", "robots": {"1": 0}}) as log:
        log.write("pose", 0.0, seq=0, t_s=0.0, robots=[[1, 0.0, 0.0, 0.0, 1.0]])
    assert len(read_session_log(good).of("pose")) == 1
