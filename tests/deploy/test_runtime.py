"""The runtime: it plays exactly what the policy says on the env's observations, and its
watchdogs stop robots on stale, implausible or lost poses, the e-stop and SIGTERM."""

from __future__ import annotations

import json
import os
import select
import signal
import threading
import time

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shoal.config import ConfigError
from shoal.deploy.export import manifest_scenario
from shoal.deploy.link import UdpSender
from shoal.deploy.runtime import Runtime
from shoal.deploy.session_log import SessionLogExists, read_session_log
from shoal.deploy.settings import load_deploy_config
from shoal.deploy.wire import Flags, FrameSplitter, RobotPose, command_decoder
from shoal.env.core import PursuitEnv
from shoal.env.observations import observe
from shoal.policies.learned import load_policy

IDS = {1: 0, 2: 1, 3: 2, 4: 3}  # three pursuers, then the evader


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Rig:
    """A runtime on a pty pair and loopback UDP, with a fake clock it advances by hand."""

    def __init__(self, export_dir, tmp_path, **cfg) -> None:
        self.master, slave = os.openpty()
        self.slave = slave
        self.clock = FakeClock()
        config = load_deploy_config(
            None,
            {
                "robots": IDS,
                "serial": os.ttyname(slave),
                "pose_port": 0,
                "estop_port": 0,
                "status": False,
                "link_rate_hz": 1000.0,
                **cfg,
            },
        )
        self.log = tmp_path / "session.jsonl"
        self.rt = Runtime(export_dir, config, clock=self.clock, log_path=self.log)
        self.tx = UdpSender(self.rt.poses.address[1])
        self.estop = UdpSender(self.rt.estop_rx.address[1])
        self.splitter = FrameSplitter()
        self.decoder = command_decoder()
        self.scenario = manifest_scenario(self.rt.manifest)

    def send(self, pose: torch.Tensor, skip=(), t_s=None) -> None:
        robots = [
            RobotPose(rid, *map(float, pose[slot])) for rid, slot in IDS.items() if rid not in skip
        ]
        self.tx.send_poses(self.rt.now() if t_s is None else t_s, robots)
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline and not select.select([self.rt.poses], [], [], 0.01)[0]:
            pass

    def advance(self, seconds: float, pose=None, skip=(), step=0.02) -> None:
        """Advance the fake clock in steps, sending poses (if given) and ticking each time."""
        end = self.clock.t + seconds
        while self.clock.t < end - 1e-9:
            self.clock.t = min(end, self.clock.t + step)
            if pose is not None:
                self.send(pose, skip)
            self.rt.tick()

    def frames(self) -> list:
        out, deadline = [], time.monotonic() + 0.2
        while time.monotonic() < deadline:
            if not select.select([self.master], [], [], 0.02)[0]:
                if out:
                    break
                continue
            for f in self.splitter.push(os.read(self.master, 4096)):
                packet = self.decoder.feed(f)
                if packet is not None:
                    out.append(packet)
        return out

    def close(self) -> None:
        self.rt.close("test")
        self.tx.close()
        self.estop.close()
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def rig(runs, tmp_path):
    r = Rig(runs["discrete"][1].out_dir, tmp_path)
    yield r
    r.close()


def spawn(scenario, seed=0) -> torch.Tensor:
    env = PursuitEnv(scenario)
    env.reset(seed=seed)
    return env.pose[0].clone()


def test_commands_are_the_policy_on_the_env_observations(runs, rig):
    pose = spawn(rig.scenario)
    rig.send(pose)
    rig.rt.tick()  # all poses in: the first decision is due at once
    frames = rig.frames()
    assert [f.robot_id for f in frames] == [1, 2, 3] and not any(f.stopped for f in frames)
    env = PursuitEnv(rig.scenario)
    team = env.team("pursuer")
    policy = load_policy(runs["discrete"][0]).policy_for(team)
    action = policy(observe(rig.scenario, pose[None])["pursuer"])[0]
    f, b = team.model.cpg_command(action, team.limits, discrete=True)
    assert [fr.f_hz for fr in frames] == pytest.approx(f.tolist(), abs=1e-6)
    assert [fr.b_rad for fr in frames] == pytest.approx(b.tolist(), abs=1e-6)
    # the next decision comes dt later, not before; in between, only keepalives: the same
    # command to each robot, flagged KEEPALIVE (how often: the dry run, on real clocks)
    rig.advance(0.48, pose)
    between = rig.frames()
    assert between and all(fr.flags == Flags.KEEPALIVE for fr in between)
    assert {fr.robot_id: (fr.f_hz, fr.b_rad) for fr in between} == {
        fr.robot_id: (fr.f_hz, fr.b_rad) for fr in frames
    }
    rig.advance(0.04, pose)
    decision = [fr for fr in rig.frames() if fr.flags != Flags.KEEPALIVE]
    assert len(decision) == 3


def test_stale_pose_stops_that_robot_only(rig):
    pose = spawn(rig.scenario)
    rig.send(pose)
    rig.rt.tick()
    rig.frames()
    t_last = rig.rt.now()
    rig.advance(0.34, pose, skip=(2,))  # robot 2 drops out of the tracker's packets
    frames = rig.frames()
    stops = [f for f in frames if f.stopped]
    assert {f.robot_id for f in stops} == {2}
    assert rig.rt.tracks[2].first_stop_t["stale"] - t_last == pytest.approx(0.3, abs=0.021)
    rig.advance(0.2, pose, skip=(2,))  # the next decision: 1 and 3 play, 2 is held
    frames = rig.frames()
    assert {f.robot_id for f in frames if not f.stopped} == {1, 3}
    assert all(f.stopped for f in frames if f.robot_id == 2)
    assert rig.rt.tracks[2].state == "stale" and rig.rt.tracks[1].state == "ok"


def test_feed_loss_stops_every_robot_within_the_bound(rig):
    pose = spawn(rig.scenario)
    rig.send(pose)
    rig.rt.tick()
    rig.frames()
    t_last = rig.rt.now()
    rig.advance(0.6)  # nothing arrives
    stops = [f for f in rig.frames() if f.stopped]
    assert {f.robot_id for f in stops} == {1, 2, 3}
    for rid in (1, 2, 3):
        first = min(rig.rt.tracks[rid].first_stop_t.values())
        assert first - t_last <= 0.5
    assert {t.state for t in rig.rt.commanded} == {"feed_lost"}


def test_a_lost_evader_stops_every_pursuer(rig):
    pose = spawn(rig.scenario)
    rig.send(pose)
    rig.rt.tick()
    rig.frames()
    rig.advance(0.4, pose, skip=(4,))
    assert {f.robot_id for f in rig.frames() if f.stopped} == {1, 2, 3}
    assert {t.state for t in rig.rt.commanded} == {"target_lost"}


def test_implausible_poses_stop_the_robot(rig):
    pose = spawn(rig.scenario)
    rig.send(pose)
    rig.rt.tick()
    rig.frames()
    far = pose.clone()
    far[0, 0] = 9.0  # outside the 5 m pool
    rig.clock.t += 0.05
    rig.send(far)
    rig.rt.tick()
    assert [f.robot_id for f in rig.frames() if f.stopped] == [1]
    assert rig.rt.tracks[1].state == "implausible"
    assert "outside the pool" in rig.rt.tracks[1].implausible
    jump = pose.clone()
    jump[1, :2] += 0.5  # 0.5 m in 50 ms: 10 m/s
    rig.clock.t += 0.05
    rig.send(jump)
    rig.rt.tick()
    assert rig.rt.tracks[2].state == "implausible" and "speed" in rig.rt.tracks[2].implausible
    rig.clock.t += 0.05
    rig.send(pose)  # back where they were: plausible again
    rig.rt.tick()
    assert rig.rt.tracks[1].state == rig.rt.tracks[2].state == "ok"


def test_estop_overrides_everything_until_cleared(rig):
    pose = spawn(rig.scenario)
    rig.send(pose)
    rig.rt.tick()
    rig.frames()
    rig.estop.send_estop(True)
    select.select([rig.rt.estop_rx], [], [], 1.0)
    rig.advance(1.1, pose)  # two decisions while engaged: no normal frame goes out
    frames = rig.frames()
    assert frames and all(f.flags & Flags.ESTOP and f.flags & Flags.STOP for f in frames)
    assert {f.robot_id for f in frames} == {1, 2, 3}
    rig.estop.send_estop(False)
    select.select([rig.rt.estop_rx], [], [], 1.0)
    rig.advance(0.6, pose)
    frames = rig.frames()
    assert any(not f.stopped for f in frames)
    events = [e["what"] for e in read_session_log_partial(rig.log)]
    assert "estop" in events and "clear" in events


def read_session_log_partial(path):
    return [json.loads(line) for line in path.read_text().splitlines() if '"event"' in line]


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.lists(st.binary(max_size=120), min_size=1, max_size=6))
def test_no_datagram_breaks_the_loop(rig, data):
    for d in data:
        rig.tx.send(d)
        rig.estop.send(d)
    rig.clock.t += 0.01
    rig.rt.tick()  # never raises; everything is counted
    assert rig.rt.poses.rejected.get("malformed", 0) == 0


def test_sigterm_sends_stop_to_every_robot_then_exits(runs, tmp_path):
    master, slave = os.openpty()
    cfg = load_deploy_config(
        None,
        {
            "robots": IDS,
            "serial": os.ttyname(slave),
            "pose_port": 0,
            "estop_port": 0,
            "status": False,
        },
    )
    rt = Runtime(runs["discrete"][1].out_dir, cfg, log_path=tmp_path / "s.jsonl")
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    summary = rt.run(duration_s=10.0)
    timer.join()
    assert summary["ended_by"] == "SIGTERM"
    splitter, dec = FrameSplitter(), command_decoder()
    got = []
    while select.select([master], [], [], 0.05)[0]:
        got += [p for p in map(dec.feed, splitter.push(os.read(master, 4096))) if p]
    last = {f.robot_id: f for f in got}
    assert set(last) == {1, 2, 3} and all(f.stopped and f.f_hz == 0 for f in last.values())
    session = read_session_log(tmp_path / "s.jsonl")
    assert session.footer["ended_by"] == "SIGTERM"
    os.close(master)
    os.close(slave)


@pytest.mark.parametrize(
    ("over", "needle"),
    [
        ({"robots": {1: 0, 2: 2}}, "slots"),
        ({"robots": {300: 0}}, "0..255"),
        ({"robots": {1: 0}, "serial": ""}, "serial"),
        ({"robots": {1: 0}, "serial": "loop://", "stale_pose_s": -1}, "stale_pose_s"),
        ({"robots": {1: 0}, "serial": "loop://", "typo": 1}, "unknown key 'typo'"),
        ({"robots": {1: 0}, "serial": "loop://", "backend": "tf"}, "backend"),
        ({"robots": {1: 0}, "serial": "loop://", "f_range_hz": [0, 50]}, "CPG's range"),
        ({"robots": {1: 0}, "serial": "loop://", "b_max_rad": 10}, "offset range"),
        ({"robots": {1: 0}, "serial": "loop://", "pose_port": 9, "estop_port": 9}, "its own"),
        ({"robots": {1: 0}, "serial": "loop://", "speed_window_s": 0}, "speed_window_s"),
        ({"robots": {1: 0}, "serial": "loop://", "speedup": 0.5}, "speedup"),
    ],
)
def test_deploy_config_errors_name_the_key(over, needle):
    with pytest.raises(ConfigError, match=needle):
        load_deploy_config(None, over)


def test_an_error_in_the_loop_stops_every_robot_writes_the_footer_and_raises(rig):
    pose = spawn(rig.scenario)
    rig.send(pose)
    rig.rt.tick()  # the first decision: the robots run
    assert any(not f.stopped for f in rig.frames())

    def boom(obs):
        raise RuntimeError("onnxruntime: boom")

    rig.rt.backend = boom
    rig.clock.t += 0.6
    rig.send(pose)
    with pytest.raises(RuntimeError, match="boom"):
        rig.rt.run()
    last = {f.robot_id: f for f in rig.frames()}
    assert set(last) == {1, 2, 3} and all(f.stopped for f in last.values())
    session = read_session_log(rig.log)
    assert session.footer["ended_by"] == "error (RuntimeError)"
    assert any(e["what"] == "error" and "boom" in e["detail"] for e in session.of("event"))


def test_signals_are_held_until_the_robots_are_stopped(rig):
    seen = []
    stop_all = rig.rt.stop_all

    def watching(why):
        seen.append(signal.getsignal(signal.SIGTERM))
        stop_all(why)

    rig.rt.stop_all = watching
    rig.rt.run(duration_s=rig.rt.now())  # ends at once, by its duration
    assert seen == [rig.rt._request_stop]  # a second SIGTERM here only asks again


def test_the_slew_limit_holds_between_decisions_with_keepalives(runs, tmp_path):
    r = Rig(runs["discrete"][1].out_dir, tmp_path, max_df_hz=0.05)
    try:
        calls = []

        def alternate(obs):  # the grid's slowest and fastest commands in turn
            calls.append(1)
            return np.full((1, 3), 0 if len(calls) % 2 else 27, dtype=np.int64)

        r.rt.backend = alternate
        pose = spawn(r.scenario)
        r.send(pose)
        r.rt.tick()
        r.advance(3.0, pose, step=0.05)  # 0.5 s decisions, keepalives every 0.2 s between
        frames = [f for f in r.frames() if f.robot_id == 1]
        decisions = [f.f_hz for f in frames if f.flags == Flags.NONE]
        assert any(f.flags & Flags.KEEPALIVE for f in frames) and len(decisions) >= 5
        steps = [abs(b - a) for a, b in zip(decisions, decisions[1:], strict=False)]
        assert max(steps) <= 0.05 + 1e-6, decisions
        # a keepalive never takes the budget of a decision due at the same instant
        assert r.rt.link.dropped == {} and len(decisions) >= len(calls) - 1
        # and the radio's burst carries one decision's frame to every commanded robot
        assert r.rt.link._link.burst >= len(r.rt.commanded) + 1
    finally:
        r.close()


def test_an_old_capture_is_skipped_and_a_new_time_base_followed(rig):
    pose = spawn(rig.scenario)
    rig.send(pose, t_s=100.0)
    rig.rt.tick()
    moved = pose.clone()
    moved[:, 0] += 0.05
    rig.clock.t += 0.05
    rig.send(moved, t_s=99.0)  # captured before the pose held: a delayed datagram
    rig.rt.tick()
    assert rig.rt.tracks[1].pose[0] == pytest.approx(float(pose[0, 0]))
    assert rig.rt.old_captures == 4 and rig.rt.summary()["pose_old_captures"] == 4
    rig.clock.t += 0.05
    rig.send(moved, t_s=3.0)  # far behind: the tracker restarted its clock
    rig.rt.tick()
    assert rig.rt.tracks[1].pose[0] == pytest.approx(float(moved[0, 0]))
    assert rig.rt.tracks[1].state == "ok"


class Closing:
    """A stand-in transport that records its close."""

    def __init__(self) -> None:
        self.closed = 0
        self.fd = None

    def close(self) -> None:
        self.closed += 1


def test_a_failed_start_closes_what_it_opened_and_restores_the_terminal(runs, tmp_path):
    log = tmp_path / "taken.jsonl"
    log.write_text("{}\n")  # an existing session log: the runtime refuses to overwrite it
    cfg = load_deploy_config(
        None, {"robots": IDS, "serial": "loop://", "pose_port": 0, "estop_port": 0}
    )
    link, keys = Closing(), Closing()
    with pytest.raises(SessionLogExists):
        Runtime(runs["discrete"][1].out_dir, cfg, link=link, keys=keys, log_path=log)
    assert link.closed == 1 and keys.closed == 1
    slow = load_deploy_config(
        None, {"robots": IDS, "serial": "loop://", "pose_port": 0, "link_rate_hz": 2}
    )
    with pytest.raises(ValueError, match="link_rate_hz: 2.0 frames/s .* at least 7.0"):
        Runtime(runs["discrete"][1].out_dir, slow, log_path=tmp_path / "s.jsonl")
