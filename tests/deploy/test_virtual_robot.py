"""Virtual robots: commands over a pty move them by the data-driven model, STOP and their own
watchdog halt them, poses go out as the tracker's, traffic faults are injected and counted."""

from __future__ import annotations

import json
import math
import os
import select
import time

import pytest
import torch

from shoal.config import load_scenario
from shoal.deploy.link import SerialCommandLink, UdpPoseListener
from shoal.deploy.session_log import read_session_log, trajectory_from_log
from shoal.deploy.virtual_robot import Faults, PtyPort, VirtualRobots
from shoal.deploy.wire import ROBOT_WATCHDOG_S, CommandFrame, Flags
from shoal.robot.motion import DataDrivenModel, unicycle

IDS = {1: 0, 2: 1, 3: 2, 4: 3}


class FakeClock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def make(tmp_path, faults=None, watchdog=10.0, **over):
    """A world, its clock, link and pose listener; ``watchdog``: the robots' own timeout (s;
    long by default: most tests send one frame and watch the motion; None: the shipped one)."""
    scenario = load_scenario("p2", {"sigma_v": 0.0, "sigma_omega": 0.0, **over})
    clock = FakeClock()
    listener = UdpPoseListener(known_ids=set(IDS))
    world = VirtualRobots(
        scenario, IDS, listener.address, "pty", clock=clock, faults=faults or Faults(),
        opponent="stationary", log_path=tmp_path / "robots.jsonl", robot_timeout_s=watchdog,
    )  # fmt: skip
    link = SerialCommandLink(world.serial_path, rate_hz=1000, burst=10, clock=clock)
    return scenario, clock, world, link, listener


def drain(listener, timeout=0.3):
    got, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([listener], [], [], 0.02)[0]:
            got += listener.poll()
        elif got:
            break
    return got


def run_for(world, clock, seconds, step=0.01):
    end = clock.t + seconds
    while clock.t < end - 1e-9:
        clock.t += step
        world.tick()


def test_a_command_moves_the_robot_by_the_model(tmp_path):
    scenario, clock, world, link, listener = make(tmp_path)
    start = world.spawn.clone()
    link.send(1, 1.0, math.radians(20.0))
    time.sleep(0.02)
    run_for(world, clock, 0.5)
    model = DataDrivenModel(dt=0.5, sigma_v=0.0, sigma_omega=0.0)
    action = model.command_to_action(torch.tensor([1.0]), torch.tensor([20.0]))
    v, w = model.noisy_velocities(action, world.limits, noise=False)  # pursuer factors 1
    # poses go out as the tracker's (t_s: session time): robot 1 where the model puts it
    packets = drain(listener)
    tau = packets[-1].t_s - float(world.t_start[0])  # since the frame arrived
    assert 0.4 < tau <= 0.5
    expected = unicycle(start[:1], v[:1], w[:1], tau)
    last = {r.id: r for r in packets[-1].robots}
    assert (last[1].x, last[1].y) == pytest.approx(expected[0, :2].tolist(), abs=1e-4)
    assert (last[2].x, last[2].y) == pytest.approx(start[1, :2].tolist(), abs=1e-5)  # no command
    assert {r.id for r in packets[-1].robots} == {1, 2, 3, 4}
    # STOP halts it where it is
    link.send(1, 0.0, 0.0, flags=Flags.STOP)
    time.sleep(0.02)
    run_for(world, clock, 0.02)
    here = world.poses_at(world.now())[0].clone()
    run_for(world, clock, 0.5)
    assert torch.allclose(world.poses_at(world.now())[0], here)
    res = world.close()
    assert res["frames_received"] == 2 and res["frames_rejected"] == {}
    link.close()
    listener.close()


def test_the_robots_own_watchdog_halts_a_robot_that_stops_hearing(tmp_path):
    scenario, clock, world, link, listener = make(tmp_path, watchdog=None)
    assert world.robot_timeout_s == ROBOT_WATCHDOG_S
    link.send(2, 1.2, 0.0)
    time.sleep(0.02)
    run_for(world, clock, 0.3)
    assert not bool(world.stopped[1])
    for _ in range(3):  # keepalives feed the watchdog and change nothing else
        link.send(2, 1.2, 0.0, flags=Flags.KEEPALIVE)
        time.sleep(0.02)
        run_for(world, clock, 0.3)
        assert not bool(world.stopped[1])
    assert world.f[1] == pytest.approx(1.2)
    run_for(world, clock, 0.2)  # 0.5 s > ROBOT_WATCHDOG_S without a frame
    assert bool(world.stopped[1])
    world.close()
    link.close()
    listener.close()


def test_traffic_faults_drop_and_corrupt_datagrams(tmp_path):
    faults = Faults(drop=0.3, corrupt=0.3, corrupt_commands=0.5)
    scenario, clock, world, link, listener = make(tmp_path, faults)
    for k in range(40):
        link.send(1 + k % 3, 1.0, 0.0)
        time.sleep(0.002)
        run_for(world, clock, 0.05)
    drain(listener)
    res = world.close()
    assert res["poses_dropped"] > 0 and res["poses_corrupted"] > 0
    assert sum(listener.rejected.values()) > 0
    assert set(listener.rejected) <= {
        "bad_crc",
        "bad_type",
        "bad_version",
        "short",
        "long",
        "bad_field",
        "non_finite",
        "duplicate_robot",
        "unknown_robot",
    }
    assert res["commands_corrupted"] > 0 and sum(res["frames_rejected"].values()) > 0
    assert res["frames_received"] < 40
    link.close()
    listener.close()


def test_a_pty_port_closes_its_descriptors_once(tmp_path):
    """Closing the port twice (its owner and a harness's cleanup) must not close a file
    opened since under the master's old number: under load that closed the dry run's result
    file as it was read (EBADF)."""
    master, slave = os.openpty()
    os.close(slave)
    port = PtyPort(master)
    port.close()
    fd = os.open(tmp_path / "result.json", os.O_CREAT | os.O_WRONLY)  # the lowest free number
    try:
        assert fd == master  # the number the port held: the case that went wrong
        port.close()
        os.fstat(fd)  # still open
    finally:
        os.close(fd)


def test_an_error_in_the_loop_still_closes_the_port(tmp_path, monkeypatch):
    _, _, world, link, listener = make(tmp_path)
    port = world.reader.port

    def broken() -> None:
        raise RuntimeError("a tick that fails")

    monkeypatch.setattr(world, "tick", broken)
    try:
        with pytest.raises(RuntimeError, match="a tick that fails"):
            world.run()
        assert port.fd == -1  # closed, once
    finally:
        link.close()
        listener.close()


def test_a_decision_record_holds_the_commands_of_its_own_round(tmp_path):
    """The commanded robots' frames of a round arrive just after the round starts: the
    round's decision record is written once they have, so a replay of the robots' log plays
    each command at its own step (it played them one step late)."""
    t = [0.0]
    log = tmp_path / "robots.jsonl"
    world = VirtualRobots(
        load_scenario("p2"), {1: 0, 2: 1, 3: 2, 4: 3}, ("127.0.0.1", 9), "loop://",
        clock=lambda: t[0], log_path=log,
    )  # fmt: skip
    sent = [(1.0, 0.1), (0.5, -0.3), (1.2, 0.2)]
    for step, (f, b) in enumerate(sent):
        t[0] = 0.5 * step
        for rid in (1, 2, 3):
            frame = CommandFrame(robot_id=rid, seq=step, t_s=t[0], f_hz=f, b_rad=b)
            world._on_frame(frame, world.now())
    t[0] = 1.5
    world.tick()
    world.close()
    records = [json.loads(line) for line in log.read_text().splitlines()]
    decisions = [r for r in records if r["kind"] == "decision"]
    assert [d["step"] for d in decisions[:3]] == [0, 1, 2]
    for d, (f, b) in zip(decisions, sent, strict=False):
        robot1 = next(c for c in d["commands"] if c[0] == 1)
        assert robot1[1] == pytest.approx(f) and robot1[2] == pytest.approx(b) and robot1[3] == 0
    replay = trajectory_from_log(read_session_log(log))
    first = DataDrivenModel.command_to_action(torch.tensor(1.0), torch.tensor(math.degrees(0.1)))
    assert torch.allclose(replay.actions[0, 0], first)
