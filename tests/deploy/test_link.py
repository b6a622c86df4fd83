"""Transports: UDP on 127.0.0.1, serial over loop:// and a pseudo-terminal, rate limits."""

from __future__ import annotations

import os
import select
import time

import pytest
import serial

from shoal.deploy.link import (
    DEFAULT_HOST,
    SerialCommandLink,
    SerialCommandReader,
    TokenBucket,
    UdpEStopListener,
    UdpPoseListener,
    UdpSender,
)
from shoal.deploy.wire import (
    COMMAND_FRAME_SIZE,
    CommandFrame,
    Flags,
    FrameSplitter,
    PosePacket,
    RobotPose,
    command_decoder,
    encode_command,
    encode_poses,
    frames_to_packets,
)

ROBOTS = (RobotPose(1, 0.5, 1.0, 0.25), RobotPose(2, 4.0, 3.0, -3.0, 17))


class FakeClock:
    """Seconds that move only when told."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def poll_until(listener, count: int, timeout_s: float = 2.0) -> list:
    """Poll a non-blocking listener until ``count`` packets arrived (loopback: at once)."""
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < count and time.monotonic() < deadline:
        select.select([listener], [], [], 0.05)
        got += listener.poll()
    return got


# --- UDP ---------------------------------------------------------------------------------------


def test_udp_pose_round_trip_on_loopback():
    with UdpPoseListener(known_ids={1, 2}) as listener, UdpSender(listener.address[1]) as tx:
        host, port = listener.address
        assert host == DEFAULT_HOST == "127.0.0.1" and port > 0
        sent = [tx.send_poses(0.1 * k, ROBOTS) for k in range(5)]
        assert all(p is not None for p in sent)
        tx.send(b"garbage")
        tx.send(b"P\x01")  # short
        got = poll_until(listener, 5)
        time.sleep(0.05)
        got += listener.poll()
    assert got == sent
    assert [p.seq for p in got] == [0, 1, 2, 3, 4]
    assert got[0].robots[1] == RobotPose(2, 4.0, 3.0, -3.0, 17)
    assert listener.datagrams == 7
    assert listener.rejected == {"bad_type": 1, "short": 1}
    assert listener.last_accept_s is not None


def test_udp_listener_drops_replays_and_unknown_robots():
    with UdpPoseListener(known_ids={1}) as listener, UdpSender(listener.address[1]) as tx:
        first = PosePacket(seq=0, t_s=1.0, robots=ROBOTS[:1])
        tx.send(encode_poses(first))
        tx.send(encode_poses(first))  # the same datagram again
        tx.send(encode_poses(PosePacket(seq=1, t_s=2.0, robots=ROBOTS)))  # robot 2 unknown
        got = poll_until(listener, 1)
        time.sleep(0.05)
        got += listener.poll()
    assert got == [first]
    assert listener.rejected == {"replay": 1, "unknown_robot": 1}


def test_udp_poll_is_bounded_per_call():
    with UdpEStopListener() as listener, UdpSender(listener.address[1]) as tx:
        listener.max_per_poll = 3
        for k in range(7):
            tx.send_estop(engage=k % 2 == 0, t_s=float(k))
        time.sleep(0.1)
        first = listener.poll()
        rest = poll_until(listener, 4)
    assert len(first) == 3 and len(first) + len(rest) == 7
    assert [p.engage for p in first] == [True, False, True]


def test_udp_poll_with_nothing_waiting_returns_empty():
    with UdpPoseListener() as listener:
        assert listener.poll() == [] and listener.datagrams == 0


def test_udp_sender_counts_errors_instead_of_raising():
    tx = UdpSender(9, host="127.0.0.1")
    tx.close()  # a closed socket: every send fails
    assert tx.send(b"x") is False and sum(tx.errors.values()) == 1


# --- serial: loop:// -------------------------------------------------------------------------


def test_serial_round_trip_over_loop_url():
    clock = FakeClock()
    with SerialCommandLink("loop://", rate_hz=1000, burst=10, clock=clock) as link:
        reader = SerialCommandReader(link.port, known_ids={1, 2})
        sent = [
            link.send(1, 0.8, 0.1),
            link.send(2, 1.2, -0.3, t_s=5.0),
            link.send(1, 0.0, 0.0, flags=Flags.STOP),
            link.send(2, 0.0, 0.0, flags=Flags.ESTOP | Flags.STOP),
        ]
        got = reader.poll()
    assert all(f is not None for f in sent)
    assert got == sent
    assert [(f.robot_id, f.seq) for f in got] == [(1, 0), (2, 0), (1, 1), (2, 1)]
    assert got[0].t_s == 100.0 and got[1].t_s == 5.0  # default t_s: the link's clock
    assert got[2].stopped and got[3].flags == Flags.ESTOP | Flags.STOP
    assert link.bytes_sent == 4 * COMMAND_FRAME_SIZE
    assert reader.rejected == {}


def test_serial_reader_survives_noise_between_frames():
    port = serial.serial_for_url("loop://", timeout=0)
    reader = SerialCommandReader(port, known_ids={3})
    good = CommandFrame(robot_id=3, seq=0, t_s=0.0, f_hz=1.0, b_rad=0.25)
    later = CommandFrame(robot_id=3, seq=1, t_s=0.1, f_hz=1.0, b_rad=0.25)
    port.write(b"\x13\x37" + b"\x00" + encode_command(good) + b"\xaa" * 300 + b"\x00")
    port.write(encode_command(good) + encode_command(later)[:10])  # a replay, half a frame
    assert reader.poll() == [good]
    port.write(encode_command(later)[10:])
    assert reader.poll() == [later]
    assert reader.rejected == {"bad_stuffing": 1, "overflow": 1, "replay": 1}
    reader.close()


# --- serial: a pseudo-terminal pair ------------------------------------------------------------


@pytest.fixture
def pty_pair():
    """(master fd, slave device path); the slave is opened by name with pyserial."""
    master, slave = os.openpty()
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def read_fd(fd: int, n: int, timeout_s: float = 2.0) -> bytes:
    data = b""
    deadline = time.monotonic() + timeout_s
    while len(data) < n and time.monotonic() < deadline:
        if select.select([fd], [], [], 0.05)[0]:
            data += os.read(fd, 4096)
    return data


def test_serial_link_over_pty_to_raw_decoder(pty_pair):
    master, name = pty_pair
    with SerialCommandLink(name, baudrate=115200, rate_hz=100, burst=5) as link:
        sent = [link.send(r, 0.5 + r, -0.1 * r) for r in (1, 2, 3)]
        data = read_fd(master, 3 * COMMAND_FRAME_SIZE)
    assert len(data) == 3 * COMMAND_FRAME_SIZE
    splitter = FrameSplitter()
    frames = []
    for k in range(0, len(data), 5):  # arbitrary chunks
        frames += splitter.push(data[k : k + 5])
    assert frames_to_packets(frames, command_decoder({1, 2, 3})) == sent


def test_serial_reader_over_pty(pty_pair):
    master, name = pty_pair
    frames = [
        CommandFrame(robot_id=1, seq=k, t_s=0.1 * k, f_hz=0.875, b_rad=0.125 * k) for k in range(4)
    ]
    stream = b"".join(encode_command(f) for f in frames)
    with SerialCommandReader(name, known_ids={1}) as reader:
        got: list[CommandFrame] = []
        for k in range(0, len(stream), 9):
            os.write(master, stream[k : k + 9])
            time.sleep(0.002)
            got += reader.poll()
        deadline = time.monotonic() + 2.0
        while len(got) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
            got += reader.poll()
    assert got == frames and reader.rejected == {}


# --- rate limiting ------------------------------------------------------------------------------


def test_token_bucket():
    b = TokenBucket(rate_hz=10.0, burst=2.0, now=0.0)
    assert [b.take(0.0) for _ in range(3)] == [True, True, False]
    assert not b.take(0.05) and b.take(0.1)
    assert b.available(100.0) == 2.0  # holds at most burst
    with pytest.raises(ValueError):
        TokenBucket(0.0, 1.0, 0.0)


def test_per_robot_rate_limit_drops_and_counts():
    clock = FakeClock()
    link = SerialCommandLink("loop://", rate_hz=10.0, burst=2.0, clock=clock)
    reader = SerialCommandReader(link.port)
    results = [link.send(1, 1.0, 0.0) is not None for _ in range(5)]
    assert results == [True, True, False, False, False]
    assert link.send(2, 1.0, 0.0) is not None  # robot 2 has its own budget
    clock.t += 0.1  # one more token for robot 1
    assert link.send(1, 1.0, 0.0) is not None and link.send(1, 1.0, 0.0) is None
    assert link.dropped == {"rate_limited": 4}
    got = reader.poll()
    assert [(f.robot_id, f.seq) for f in got] == [(1, 0), (1, 1), (2, 0), (1, 2)]  # no gaps
    # 100 s at 10 Hz: never more than rate * time + burst frames
    sent = 0
    for _ in range(10_000):
        clock.t += 0.01
        sent += link.send(1, 1.0, 0.0) is not None
        assert len(reader.poll()) <= 1
    assert 999 <= sent <= 1001
    assert reader.decoder.lost == 0 and reader.rejected == {}
    link.close()


def test_safety_frames_skip_the_robot_budget_but_not_the_link():
    clock = FakeClock()
    link = SerialCommandLink(
        "loop://", rate_hz=1.0, burst=1.0, link_rate_hz=1.0, link_burst=3.0, clock=clock
    )
    assert link.send(1, 1.0, 0.0) is not None
    assert link.send(1, 1.0, 0.0) is None  # robot budget spent
    assert link.send(1, 0.0, 0.0, flags=Flags.STOP) is not None  # a stop still goes
    assert link.send(2, 1.0, 0.0) is None  # the last link token is kept for safety frames
    assert link.send(2, 0.0, 0.0, flags=Flags.ESTOP) is not None
    assert link.send(3, 0.0, 0.0, flags=Flags.ESTOP) is None  # the link itself is full
    assert link.dropped == {"rate_limited": 1, "link_busy": 2}
    assert link.last_drop == "link_busy"  # this frame's reason, not the most frequent one
    link.close()


def test_default_link_budget_follows_the_baud_rate():
    clock = FakeClock()
    link = SerialCommandLink("loop://", baudrate=9600, rate_hz=1e6, burst=1e6, clock=clock)
    sent = 0
    for _ in range(1000):
        clock.t += 0.001
        sent += link.send(1, 1.0, 0.0) is not None
    # 9600 baud carries 34 frames/s of 28 bytes; the link allows 80 %: ~27 in 1 s (+ burst)
    assert 26 <= sent <= 32
    link.close()


def test_invalid_command_raises_before_spending():
    link = SerialCommandLink("loop://", rate_hz=10.0, burst=1.0)
    with pytest.raises(ValueError):
        link.send(1, float("nan"), 0.0)
    with pytest.raises(ValueError):
        link.send(1, -1.0, 0.0)
    assert link.send(1, 1.0, 0.0) is not None and link.sent == 1
    link.close()


class FlakyPort:
    """A port whose writes time out on demand; what got through is kept."""

    def __init__(self) -> None:
        self.timeout = None
        self.fail = 0
        self.wire = b""

    def write(self, data: bytes) -> int:
        if self.fail:
            self.fail -= 1
            self.wire += data[:7]  # a cut frame reached the radio
            raise serial.SerialTimeoutException("Write timeout")
        self.wire += data
        return len(data)

    def close(self) -> None:
        pass


def test_write_failure_is_counted_and_the_next_frame_survives():
    port = FlakyPort()
    link = SerialCommandLink(port, rate_hz=100, burst=10)  # type: ignore[arg-type]
    port.fail = 1
    assert link.send(1, 1.0, 0.0) is None
    after = link.send(1, 2.0, 0.0)
    assert link.dropped == {"write_timeout": 1} and after is not None
    assert link.last_drop == "write_timeout"
    splitter, decoder = FrameSplitter(), command_decoder()
    got = frames_to_packets(splitter.push(port.wire), decoder)
    assert got == [after] and after.seq == 1  # the cut frame spent seq 0
    assert decoder.total_rejected == 1  # the cut frame, and nothing else
