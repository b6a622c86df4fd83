"""Transports for the wire formats (docs/wire.md): UDP for poses and e-stop, serial for commands.

* :class:`UdpListener` (and :class:`UdpPoseListener`, :class:`UdpEStopListener`): a
  non-blocking UDP socket bound to 127.0.0.1 unless told otherwise; ``poll()`` drains what
  has arrived (at most ``max_per_poll`` datagrams) through a :class:`~shoal.deploy.wire.Decoder`
  and returns the accepted packets. Nothing here blocks or raises on bad input.
* :class:`UdpSender`: datagrams to one address (the virtual tracker, the e-stop button, tests).
* :class:`SerialCommandLink`: the runtime's side of the radio, a pyserial port opened by URL
  (``serial.serial_for_url``: a device path, ``loop://``, ``socket://``...) with a bounded
  send rate: a token bucket per robot and one for the whole link; a frame over budget is
  dropped and counted, never queued.
* :class:`SerialCommandReader`: the robot's side (and the virtual robot's): non-blocking reads,
  :class:`~shoal.deploy.wire.FrameSplitter`, command decoder.

Times are seconds from ``clock`` (``time.monotonic`` by default; injectable for tests).
"""

from __future__ import annotations

import errno
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from typing import Generic

import serial

from shoal.deploy.wire import (
    COMMAND_FRAME_SIZE,
    CommandFrame,
    Decoder,
    EStopPacket,
    Flags,
    FrameSplitter,
    P,
    PosePacket,
    RobotPose,
    as_f32,
    command_decoder,
    encode_command,
    encode_estop,
    encode_poses,
    estop_decoder,
    frames_to_packets,
    pose_decoder,
)

DEFAULT_HOST = "127.0.0.1"  # listeners bind to loopback unless told otherwise (docs/deploy.md)
MAX_DATAGRAM = 65536  # bytes: larger than any UDP payload, so nothing is cut short unseen
DEFAULT_BAUD = 115200  # bits/s
_EPS = 1e-9  # tokens: rounding in (now - then) * rate on large clock values must not cost a frame


def _udp_socket(host: str) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    sock.setblocking(False)
    return sock


def _error_name(e: OSError) -> str:
    return errno.errorcode.get(e.errno or 0, type(e).__name__)


class UdpListener(Generic[P]):
    """A non-blocking UDP endpoint feeding one decoder.

    port 0 picks a free port (read it back from ``address``). ``poll()`` returns the
    accepted packets, oldest first; ``datagrams`` counts everything received, ``rejected``
    the decoder's reasons, ``errors`` socket errors by errno name, ``last_accept_s`` the
    clock (s) at the last accepted packet (None before the first).
    """

    def __init__(
        self,
        decoder: Decoder[P],
        port: int = 0,
        host: str = DEFAULT_HOST,
        *,
        max_per_poll: int = 256,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.decoder = decoder
        self.max_per_poll = max_per_poll
        self.datagrams = 0
        self.errors: Counter[str] = Counter()
        self.last_accept_s: float | None = None
        self._clock = clock
        self.sock = _udp_socket(host)
        try:
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) actually bound."""
        host, port = self.sock.getsockname()[:2]
        return host, port

    @property
    def rejected(self) -> Counter[str]:
        """The decoder's rejection counts by reason (docs/wire.md)."""
        return self.decoder.rejected

    def poll(self) -> list[P]:
        """Drain up to ``max_per_poll`` waiting datagrams; the accepted packets, in order.

        The rest stay in the kernel's buffer for the next poll (the kernel drops beyond
        SO_RCVBUF, which memory never grows past).
        """
        out: list[P] = []
        for _ in range(self.max_per_poll):
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:  # e.g. ECONNREFUSED echoed by ICMP: count, keep listening
                self.errors[_error_name(e)] += 1
                break
            self.datagrams += 1
            packet = self.decoder.feed(data)
            if packet is not None:
                out.append(packet)
        if out:
            self.last_accept_s = self._clock()
        return out

    def fileno(self) -> int:
        """The socket's descriptor, for select/selectors."""
        return self.sock.fileno()

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def __enter__(self) -> UdpListener[P]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class UdpPoseListener(UdpListener[PosePacket]):
    """Tracker poses on ``host:port``; packets naming robots outside known_ids are rejected."""

    def __init__(
        self,
        port: int = 0,
        host: str = DEFAULT_HOST,
        *,
        known_ids: Iterable[int] | None = None,
        resync_after: int = 8,
        max_per_poll: int = 256,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        decoder = pose_decoder(known_ids, resync_after=resync_after)
        super().__init__(decoder, port, host, max_per_poll=max_per_poll, clock=clock)


class UdpEStopListener(UdpListener[EStopPacket]):
    """E-stop datagrams on ``host:port``."""

    def __init__(
        self,
        port: int = 0,
        host: str = DEFAULT_HOST,
        *,
        resync_after: int = 8,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(estop_decoder(resync_after=resync_after), port, host, clock=clock)


class UdpSender:
    """Datagrams to ``host:port`` from an ephemeral port; never blocks, never raises on a
    send failure (counted in ``errors`` by errno name; ``send`` returns False).

    ``send_poses`` / ``send_estop`` number their packets, one sequence per format.
    """

    def __init__(self, port: int, host: str = DEFAULT_HOST) -> None:
        self.target = (host, port)
        self.sock = _udp_socket(host)
        self.sent = 0
        self.errors: Counter[str] = Counter()
        self._seq: Counter[str] = Counter()

    def send(self, data: bytes) -> bool:
        """Send one datagram; True when the kernel took it."""
        try:
            self.sock.sendto(data, self.target)
        except OSError as e:
            self.errors[_error_name(e)] += 1
            return False
        self.sent += 1
        return True

    def send_poses(self, t_s: float, robots: Sequence[RobotPose]) -> PosePacket | None:
        """Encode and send the next pose packet (t_s in s); the packet as the receiver will
        decode it (x, y, heading rounded to float32), or None if not sent."""
        robots = tuple(
            RobotPose(r.id, *map(as_f32, (r.x, r.y, r.heading)), r.quality) for r in robots
        )
        packet = PosePacket(seq=self._seq["poses"] % (1 << 32), t_s=t_s, robots=robots)
        self._seq["poses"] += 1
        return packet if self.send(encode_poses(packet)) else None

    def send_estop(self, engage: bool, t_s: float = 0.0) -> EStopPacket | None:
        """Encode and send the next e-stop packet; the packet, or None if not sent."""
        packet = EStopPacket(seq=self._seq["estop"] % (1 << 32), engage=engage, t_s=t_s)
        self._seq["estop"] += 1
        return packet if self.send(encode_estop(packet)) else None

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def __enter__(self) -> UdpSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TokenBucket:
    """``rate_hz`` tokens per second, holding at most ``burst``; starts full."""

    def __init__(self, rate_hz: float, burst: float, now: float) -> None:
        if not rate_hz > 0 or not burst >= 1:  # also refuses NaN
            raise ValueError(f"rate_hz={rate_hz} must be > 0 and burst={burst} >= 1")
        self.rate_hz = rate_hz
        self.burst = burst
        self.tokens = float(burst)
        self._t = now

    def available(self, now: float) -> float:
        """Tokens at time ``now`` (s)."""
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self._t) * self.rate_hz)
        self._t = max(self._t, now)
        return self.tokens

    def take(self, now: float, reserve: float = 0.0) -> bool:
        """Spend one token if at least 1 + ``reserve`` are there; True when spent."""
        if self.available(now) < 1.0 + reserve - _EPS:
            return False
        self.tokens -= 1.0
        return True


def open_port(
    port: str | serial.SerialBase, baudrate: int, write_timeout_s: float | None
) -> serial.SerialBase:
    """A pyserial port from a URL or device path (``serial.serial_for_url``), reads
    non-blocking (timeout 0); an already-open port object is used as it is, its read
    timeout set to 0."""
    if isinstance(port, str):
        return serial.serial_for_url(
            port, baudrate=baudrate, timeout=0, write_timeout=write_timeout_s
        )
    port.timeout = 0
    return port


def radio_capacity_hz(baudrate: int) -> float:
    """Command frames per second the link is budgeted: 80 % of what ``baudrate`` carries in
    COMMAND_FRAME_SIZE-byte frames (8N1: 10 bits per byte)."""
    return 0.8 * baudrate / 10 / COMMAND_FRAME_SIZE


class SerialCommandLink:
    """The runtime's radio link: numbered command frames, bounded in rate.

    Rate: each robot has a token bucket of ``rate_hz`` frames/s holding ``burst``; the link
    has one of ``link_rate_hz`` (default 80 % of what the baud rate carries in 28-byte
    frames: 329 frames/s at 115200 baud) holding ``link_burst``. A normal frame needs a token
    in both and leaves one link token spare; a STOP or ESTOP frame skips its robot's bucket
    and may use the spare, so a safety frame is refused only when the link itself is full.
    A refused frame is dropped and counted (``dropped["rate_limited"]``,
    ``dropped["link_busy"]``); nothing is queued. Write failures are counted
    (``write_timeout``, ``write_error``); the next frame is then sent after an extra 0x00 so
    the receiver discards the cut frame and loses nothing else.

    Sequence numbers are per robot, counted by the link, advanced by every frame handed to
    the port (a failed write leaves a gap, which the receiver counts as lost). ``last_drop``
    is the reason of the latest dropped frame.
    """

    def __init__(
        self,
        port: str | serial.SerialBase,
        *,
        baudrate: int = DEFAULT_BAUD,
        rate_hz: float = 20.0,
        burst: float = 2.0,
        link_rate_hz: float | None = None,
        link_burst: float = 4.0,
        write_timeout_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.port = open_port(port, baudrate, write_timeout_s)
        self.rate_hz = rate_hz
        self.burst = burst
        if link_rate_hz is None:
            link_rate_hz = radio_capacity_hz(baudrate)
        self._clock = clock
        self._link = TokenBucket(link_rate_hz, link_burst, clock())
        self._robots: dict[int, TokenBucket] = {}
        self._seq: dict[int, int] = {}
        self._flush = False  # a write failed: start the next frame with a delimiter
        self.sent = 0
        self.bytes_sent = 0
        self.dropped: Counter[str] = Counter()
        self.last_drop: str | None = None

    def send(
        self,
        robot_id: int,
        f_hz: float,
        b_rad: float,
        *,
        flags: Flags = Flags.NONE,
        t_s: float | None = None,
    ) -> CommandFrame | None:
        """Frame and write one command (f Hz, b rad; t_s s, default the clock now).

        Returns the frame written (f and b rounded to float32, as the robot decodes them), or
        None when dropped (counted in ``dropped``). An invalid command (non-finite or negative
        f, an id outside 0..255) is the caller's bug and raises ValueError before anything is
        spent.
        """
        now = self._clock()
        frame = CommandFrame(
            robot_id=robot_id,
            seq=self._seq.get(robot_id, 0),
            t_s=now if t_s is None else t_s,
            f_hz=as_f32(f_hz),  # what the robot will decode: the frame logs what was sent
            b_rad=as_f32(b_rad),
            flags=flags,
        )
        data = encode_command(frame)
        bucket = self._robots.get(robot_id)
        if bucket is None:
            bucket = self._robots[robot_id] = TokenBucket(self.rate_hz, self.burst, now)
        if not frame.stopped and bucket.available(now) < 1.0 - _EPS:
            return self._drop("rate_limited")
        if not self._link.take(now, reserve=0.0 if frame.stopped else 1.0):
            return self._drop("link_busy")
        bucket.take(now)  # a safety frame spends one if there is one
        self._seq[robot_id] = (frame.seq + 1) % (1 << 32)
        if self._flush:
            data = b"\x00" + data
        try:
            written = self.port.write(data)
        except serial.SerialTimeoutException:
            return self._failed("write_timeout")
        except Exception:  # pyserial's errors, OSError, loop://'s queue.Full: the link goes on
            return self._failed("write_error")
        if written is not None and written < len(data):
            return self._failed("write_timeout")
        self._flush = False
        self.sent += 1
        self.bytes_sent += len(data)
        return frame

    def _drop(self, reason: str) -> None:
        self.dropped[reason] += 1
        self.last_drop = reason

    def _failed(self, reason: str) -> None:
        self._drop(reason)
        self._flush = True

    def close(self) -> None:
        """Close the serial port."""
        self.port.close()

    def __enter__(self) -> SerialCommandLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialCommandReader:
    """The robot's side: reads what has arrived, splits frames, decodes commands.

    ``poll()`` never blocks or raises; ``rejected`` merges the splitter's and the decoder's
    reasons, ``errors`` counts failed reads. ``max_read`` bounds the bytes taken per poll.
    """

    def __init__(
        self,
        port: str | serial.SerialBase,
        *,
        known_ids: Iterable[int] | None = None,
        baudrate: int = DEFAULT_BAUD,
        max_frame: int = 64,
        resync_after: int = 8,
        max_read: int = 4096,
    ) -> None:
        self.port = open_port(port, baudrate, None)
        self.splitter = FrameSplitter(max_frame)
        self.decoder = command_decoder(known_ids, resync_after=resync_after)
        self.max_read = max_read
        self.errors: Counter[str] = Counter()

    def poll(self) -> list[CommandFrame]:
        """The commands completed by the bytes waiting now, oldest first."""
        try:
            chunk = self.port.read(self.max_read)
        except Exception as e:  # a closed or vanished port: count it, let the caller decide
            self.errors[type(e).__name__] += 1
            return []
        return frames_to_packets(self.splitter.push(chunk), self.decoder)

    @property
    def rejected(self) -> Counter[str]:
        """Splitter and decoder rejection counts by reason, merged (a new Counter)."""
        return self.splitter.rejected + self.decoder.rejected

    def close(self) -> None:
        """Close the serial port."""
        self.port.close()

    def __enter__(self) -> SerialCommandReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
