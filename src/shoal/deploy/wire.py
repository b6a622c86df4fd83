"""Versioned wire formats of the deployment runtime; byte layouts in docs/wire.md.

Three formats, all little-endian, each starting with a type byte and a version byte and
ending with a CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor) of
every byte before it:

* pose packet (tracker -> runtime, one UDP datagram): ``type 'P'``, version, robot count,
  sequence number, timestamp (s), then per robot: id, quality, x (m), y (m), heading (rad);
* command frame (runtime -> radio, serial): ``type 'C'``, version, robot id, flags (STOP,
  ESTOP), sequence number, timestamp (s), tail-beat frequency f (Hz), bias b (rad), COBS-stuffed
  and ended by one 0x00 byte;
* e-stop packet (operator -> runtime, one UDP datagram): ``type 'E'``, version, action
  (engage / clear), sequence number, timestamp (s).

Pure functions and records: no sockets, no clocks (the transports are in ``link.py``).
``encode_*`` raise ``ValueError`` on a packet that cannot be sent (the sender's bug);
``decode_*`` raise :class:`WireError` carrying a reason name; a :class:`Decoder` adds the
per-stream state (known robots, sequence numbers), turns every failure into a counted
reason and never raises. :class:`FrameSplitter` cuts a serial byte stream into frames.
"""

from __future__ import annotations

import binascii
import enum
import math
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from cobs import cobs

# --- constants ------------------------------------------------------------------------------

TYPE_POSES = 0x50  # b"P"
TYPE_COMMAND = 0x43  # b"C"
TYPE_ESTOP = 0x45  # b"E"
POSE_VERSION = 1
COMMAND_VERSION = 1
ESTOP_VERSION = 1

CRC_SIZE = 2  # bytes
POSE_HEADER_SIZE = 16  # bytes, before the robot records
ROBOT_RECORD_SIZE = 14  # bytes per robot
MAX_ROBOTS = 255  # the count is one byte
COMMAND_PAYLOAD_SIZE = 26  # bytes before stuffing, CRC included
COMMAND_FRAME_SIZE = 28  # bytes on the wire: COBS adds 1 byte (payload < 254) + the 0x00
ESTOP_SIZE = 18  # bytes, CRC included
DELIMITER = 0x00
SEQ_MOD = 1 << 32  # sequence numbers are u32 and wrap

QUALITY_LOST = 0  # the tracker has this robot in the packet but no fix this frame
QUALITY_FULL = 255  # best fix; what a tracker without a quality figure sends

# every reason a Decoder or FrameSplitter counts (docs/wire.md says what the runtime does)
REASONS = (
    "short",  # fewer bytes than the header or the layout the header announces
    "long",  # more bytes than that layout
    "bad_type",  # first byte is not this format's type
    "bad_version",  # a version this decoder does not know
    "bad_crc",  # CRC-16 mismatch
    "bad_stuffing",  # not a valid COBS frame (a zero inside, a code past the end)
    "bad_field",  # reserved byte not zero, unknown flag bits, unknown e-stop action, f < 0
    "non_finite",  # NaN or infinity in a float field
    "duplicate_robot",  # the same robot id twice in one pose packet
    "unknown_robot",  # a robot id outside the decoder's known set
    "replay",  # the same sequence number as the last one accepted from this source
    "out_of_order",  # a sequence number behind the last one accepted from this source
    "malformed",  # anything else (not bytes at all, an unexpected error): caught, counted
    "overflow",  # FrameSplitter: more than max_frame bytes without a delimiter
    "empty",  # FrameSplitter: two delimiters in a row
)

_F32_MAX = 3.4028234663852886e38
_POSE_HEAD = struct.Struct("<BBBBId")  # type, version, count, reserved, seq, t_s
_ROBOT = struct.Struct("<BBfff")  # id, quality, x, y, heading
_COMMAND = struct.Struct("<BBBBIdff")  # type, version, robot_id, flags, seq, t_s, f, b
_ESTOP = struct.Struct("<BBBBId")  # type, version, action, reserved, seq, t_s
_CRC = struct.Struct("<H")
assert _POSE_HEAD.size == POSE_HEADER_SIZE and _ROBOT.size == ROBOT_RECORD_SIZE
assert _COMMAND.size + CRC_SIZE == COMMAND_PAYLOAD_SIZE and _ESTOP.size + CRC_SIZE == ESTOP_SIZE


class Flags(enum.IntFlag):
    """Command flag bits. A robot receiving STOP or ESTOP sets f = 0, whatever f_hz says."""

    NONE = 0
    STOP = 1  # this robot stops (stale or implausible pose, end of session)
    ESTOP = 2  # emergency stop engaged: every robot stops until frames arrive without it
    KEEPALIVE = 4  # a repeat of the robot's current command: resets its watchdog, nothing else


_KNOWN_FLAGS = int(Flags.STOP | Flags.ESTOP | Flags.KEEPALIVE)
# The link's liveness contract (docs/wire.md): the runtime sends every running robot a frame
# at least every KEEPALIVE_S (its decision, or a KEEPALIVE repeat), and a robot that hears no
# valid frame for ROBOT_WATCHDOG_S stops by itself, so a dead radio stops every robot within
# ROBOT_WATCHDOG_S plus one frame period.
KEEPALIVE_S = 0.2
ROBOT_WATCHDOG_S = 0.4


class WireError(ValueError):
    """A decode failure; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF); crc16(b"123456789") == 0x29B1.

    binascii.crc_hqx is exactly this CRC (the XMODEM polynomial, MSB first) with the initial
    value passed in, in C in the standard library: no dependency (0.3 us for 72 bytes).
    """
    return binascii.crc_hqx(data, 0xFFFF)


def _seal(body: bytes) -> bytes:
    """body + its CRC-16 (little-endian u16)."""
    return body + _CRC.pack(crc16(body))


def _check_crc(data: bytes) -> None:
    if _CRC.unpack_from(data, len(data) - CRC_SIZE)[0] != crc16(memoryview(data)[:-CRC_SIZE]):
        raise WireError("bad_crc")


def _check_head(data: bytes, kind: int, version: int, size: int) -> None:
    """Type, version and exact length, in that order (the reason says what is wrong first)."""
    if len(data) < 2:
        raise WireError("short", f"{len(data)} bytes")
    if data[0] != kind:
        raise WireError("bad_type", f"type 0x{data[0]:02x}, expected 0x{kind:02x}")
    if data[1] != version:
        raise WireError("bad_version", f"version {data[1]}, this decoder knows {version}")
    if len(data) < size:
        raise WireError("short", f"{len(data)} bytes, expected {size}")
    if len(data) > size:
        raise WireError("long", f"{len(data)} bytes, expected {size}")


_F32 = struct.Struct("<f")


def as_f32(value: float) -> float:
    """``value`` rounded to the nearest float32, as a decoder will see it; a value float32
    cannot hold (beyond +-3.4e38) is returned unchanged for the encoder to refuse."""
    try:
        return _F32.unpack(_F32.pack(value))[0]
    except (OverflowError, struct.error):
        return value


def _as_bytes(data: bytes | bytearray | memoryview) -> bytes:
    """A copy as bytes; TypeError for anything not bytes-like (bytes(42) would be 42 zeros)."""
    return data if type(data) is bytes else bytes(memoryview(data))


def _need(ok: bool, what: str) -> None:
    """Encoder-side validation: the sender's bug is a ValueError naming the field."""
    if not ok:
        raise ValueError(what)


def _u(value: int, bits: int, name: str) -> None:
    _need(isinstance(value, int) and 0 <= value < (1 << bits), f"{name}={value!r} not in u{bits}")


def _f32(value: float, name: str) -> None:
    _need(math.isfinite(value) and abs(value) <= _F32_MAX, f"{name}={value!r} not a finite f32")


# --- poses: tracker -> runtime (UDP) ---------------------------------------------------------


@dataclass(frozen=True)
class RobotPose:
    """One tracked robot: id (0..255), x, y (m, pool frame), heading (rad), quality (0..255).

    x, y and heading travel as float32 (0.5 um resolution over a 5 m pool); quality 0 means
    "no fix this frame" (:data:`QUALITY_LOST`), 255 the best fix or "the tracker has no figure".
    """

    id: int
    x: float
    y: float
    heading: float
    quality: int = QUALITY_FULL


@dataclass(frozen=True, kw_only=True)
class PosePacket:
    """One tracker frame: seq (u32, +1 per packet), t_s (s, float64, the tracker's capture time
    on its own clock), robots (a tuple of :class:`RobotPose`, unique ids; a list is accepted
    and stored as a tuple)."""

    seq: int
    t_s: float
    robots: tuple[RobotPose, ...]
    version: int = POSE_VERSION

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots", tuple(self.robots))

    def source(self) -> int | None:
        """Sequence stream key: one stream per tracker (None)."""
        return None

    def robot_ids(self) -> tuple[int, ...]:
        """The ids in packet order."""
        return tuple(r.id for r in self.robots)


def encode_poses(packet: PosePacket) -> bytes:
    """Bytes of one pose datagram: 16-byte header + 14 bytes per robot + 2-byte CRC."""
    _need(packet.version == POSE_VERSION, f"version={packet.version}, can encode {POSE_VERSION}")
    _u(packet.seq, 32, "seq")
    _need(math.isfinite(packet.t_s), f"t_s={packet.t_s!r} not finite")
    robots = packet.robots
    _need(len(robots) <= MAX_ROBOTS, f"{len(robots)} robots, at most {MAX_ROBOTS}")
    _need(len({r.id for r in robots}) == len(robots), "duplicate robot id")
    parts = [_POSE_HEAD.pack(TYPE_POSES, POSE_VERSION, len(robots), 0, packet.seq, packet.t_s)]
    try:  # struct refuses ids and qualities outside u8 and floats beyond float32
        for r in robots:
            # a NaN or an infinity makes the float64 sum non-finite (and so does overflow,
            # which only values that float32 cannot hold anyway can cause)
            _need(math.isfinite(r.x + r.y + r.heading), f"robot {r.id}: non-finite pose")
            parts.append(_ROBOT.pack(r.id, r.quality, r.x, r.y, r.heading))
    except (struct.error, OverflowError) as e:
        raise ValueError(f"robot {r.id}: {e}") from None
    return _seal(b"".join(parts))


def decode_poses(data: bytes | bytearray | memoryview) -> PosePacket:
    """Parse one pose datagram; raises :class:`WireError` (never anything else for bytes)."""
    data = _as_bytes(data)
    count = data[2] if len(data) >= 3 else 0  # sets the length, trusted after type and version
    _check_head(data, TYPE_POSES, POSE_VERSION, POSE_HEADER_SIZE + ROBOT_RECORD_SIZE * count + 2)
    _check_crc(data)
    _, version, _, reserved, seq, t_s = _POSE_HEAD.unpack_from(data)
    if reserved:
        raise WireError("bad_field", f"reserved byte {reserved}")
    if not math.isfinite(t_s):
        raise WireError("non_finite", "t_s")
    robots = []
    seen: set[int] = set()
    for rid, quality, x, y, heading in _ROBOT.iter_unpack(memoryview(data)[16:-CRC_SIZE]):
        # float32 values summed in float64 cannot overflow: the sum is finite iff all are
        if not math.isfinite(x + y + heading):
            raise WireError("non_finite", f"robot {rid}")
        if rid in seen:
            raise WireError("duplicate_robot", f"robot {rid}")
        seen.add(rid)
        robots.append(RobotPose(rid, x, y, heading, quality))
    return PosePacket(seq=seq, t_s=t_s, robots=tuple(robots), version=version)


# --- commands: runtime -> radio (serial, COBS frames) -----------------------------------------


@dataclass(frozen=True, kw_only=True)
class CommandFrame:
    """One command to one robot: robot_id (0..255), seq (u32, +1 per frame to that robot),
    t_s (s, float64, the runtime's clock at send), f_hz (tail-beat frequency, Hz, >= 0),
    b_rad (tail bias, rad; SI on the wire: the data-driven model's b in degrees is converted
    with math.radians by the runtime), flags (:class:`Flags`)."""

    robot_id: int
    seq: int
    t_s: float
    f_hz: float
    b_rad: float
    flags: Flags = Flags.NONE
    version: int = COMMAND_VERSION

    def source(self) -> int | None:
        """Sequence stream key: one stream per robot."""
        return self.robot_id

    def robot_ids(self) -> tuple[int, ...]:
        """The one addressed robot."""
        return (self.robot_id,)

    @property
    def stopped(self) -> bool:
        """True when the robot must hold f = 0 (STOP or ESTOP set)."""
        return bool(self.flags & (Flags.STOP | Flags.ESTOP))


def encode_command(frame: CommandFrame) -> bytes:
    """The 28 bytes on the wire: COBS(24-byte payload + CRC-16) + 0x00."""
    _need(frame.version == COMMAND_VERSION, f"version={frame.version}, can {COMMAND_VERSION}")
    _u(frame.robot_id, 8, "robot_id")
    _u(frame.seq, 32, "seq")
    _u(int(frame.flags), 8, "flags")
    _need(not int(frame.flags) & ~_KNOWN_FLAGS, f"flags={int(frame.flags):#x} has unknown bits")
    _need(math.isfinite(frame.t_s), f"t_s={frame.t_s!r} not finite")
    _f32(frame.f_hz, "f_hz")
    _need(frame.f_hz >= 0, f"f_hz={frame.f_hz!r} < 0")
    _f32(frame.b_rad, "b_rad")
    body = _COMMAND.pack(
        TYPE_COMMAND,
        COMMAND_VERSION,
        frame.robot_id,
        int(frame.flags),
        frame.seq,
        frame.t_s,
        frame.f_hz,
        frame.b_rad,
    )
    return cobs.encode(_seal(body)) + b"\x00"


def decode_command(frame: bytes | bytearray | memoryview) -> CommandFrame:
    """Parse one stuffed frame (the trailing 0x00 is optional); raises :class:`WireError`."""
    frame = _as_bytes(frame)
    if frame.endswith(b"\x00"):
        frame = frame[:-1]
    if not frame:
        raise WireError("short", "empty frame")
    try:
        data = cobs.decode(frame)  # a zero inside or a code past the end: DecodeError
    except cobs.DecodeError as e:
        raise WireError("bad_stuffing", str(e)) from None
    _check_head(data, TYPE_COMMAND, COMMAND_VERSION, COMMAND_PAYLOAD_SIZE)
    _check_crc(data)
    _, version, robot_id, flags, seq, t_s, f_hz, b_rad = _COMMAND.unpack_from(data)
    if flags & ~_KNOWN_FLAGS:
        raise WireError("bad_field", f"flags {flags:#x}")
    if not math.isfinite(t_s + f_hz + b_rad):
        raise WireError("non_finite", f"robot {robot_id}")
    if f_hz < 0:
        raise WireError("bad_field", f"f_hz {f_hz} < 0")
    return CommandFrame(
        robot_id=robot_id,
        seq=seq,
        t_s=t_s,
        f_hz=f_hz,
        b_rad=b_rad,
        flags=Flags(flags),
        version=version,
    )


# --- e-stop: operator -> runtime (UDP) ---------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class EStopPacket:
    """Engage (True) or clear (False) the emergency stop: seq (u32), t_s (s, sender's clock)."""

    seq: int
    engage: bool
    t_s: float = 0.0
    version: int = ESTOP_VERSION

    def source(self) -> int | None:
        """Sequence stream key: one stream per sender (None)."""
        return None

    def robot_ids(self) -> tuple[int, ...]:
        """No robot ids: an e-stop addresses every robot."""
        return ()


def encode_estop(packet: EStopPacket) -> bytes:
    """The 18 bytes of one e-stop datagram."""
    _need(packet.version == ESTOP_VERSION, f"version={packet.version}, can {ESTOP_VERSION}")
    _u(packet.seq, 32, "seq")
    _need(math.isfinite(packet.t_s), f"t_s={packet.t_s!r} not finite")
    action = 1 if packet.engage else 0
    return _seal(_ESTOP.pack(TYPE_ESTOP, ESTOP_VERSION, action, 0, packet.seq, packet.t_s))


def decode_estop(data: bytes | bytearray | memoryview) -> EStopPacket:
    """Parse one e-stop datagram; raises :class:`WireError`."""
    data = _as_bytes(data)
    _check_head(data, TYPE_ESTOP, ESTOP_VERSION, ESTOP_SIZE)
    _check_crc(data)
    _, version, action, reserved, seq, t_s = _ESTOP.unpack_from(data)
    if action > 1 or reserved:
        raise WireError("bad_field", f"action {action}, reserved {reserved}")
    if not math.isfinite(t_s):
        raise WireError("non_finite", "t_s")
    return EStopPacket(seq=seq, engage=bool(action), t_s=t_s, version=version)


# --- stateful receiving ------------------------------------------------------------------------


class Packet(Protocol):
    """What a :class:`Decoder` needs of a decoded packet."""

    @property
    def seq(self) -> int:
        """The packet's u32 sequence number (wraps at 2**32)."""

    def source(self) -> int | None:
        """Sequence stream key (a robot id, or None for one stream)."""

    def robot_ids(self) -> tuple[int, ...]:
        """The robot ids the packet carries, in packet order."""


P = TypeVar("P", bound=Packet)


class Decoder(Generic[P]):
    """One receiving stream: stateless decode + known robots + sequence numbers, never raises.

    ``feed(data)`` returns the packet or None; every None is counted in ``rejected`` (a
    ``Counter`` over :data:`REASONS`). Sequence numbers are kept per source (one stream for
    poses and e-stop, one per robot for commands) and compared modulo 2**32 (RFC 1982): a
    packet is accepted when it is 1 .. 2**31-1 ahead of the last accepted one; equal is
    ``replay``, behind is ``out_of_order``; the gap is added to ``lost``.

    A restarted sender counts from 0 again: after ``resync_after`` consecutive rejected
    packets whose numbers each follow the previous one by exactly 1, the last of them is
    accepted and the stream re-based (``resyncs`` += 1); 0 disables this, and ``reset()``
    forgets a stream on demand. Isolated late or repeated packets never form such a run.

    ``honour(packet)`` True accepts a packet whatever its sequence number (counted in
    ``honoured``, the stream left as it was): the e-stop's engage, which must never wait for
    a restarted button's stream to resynchronise.
    """

    def __init__(
        self,
        decode: Callable[[bytes], P],
        *,
        known_ids: Iterable[int] | None = None,
        resync_after: int = 8,
        honour: Callable[[P], bool] | None = None,
    ) -> None:
        self._decode = decode
        self._honour = honour  # packets accepted whatever their sequence number
        self.known_ids = None if known_ids is None else frozenset(known_ids)
        self.resync_after = resync_after
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.lost = 0  # packets skipped by sequence gaps (lost or still in flight)
        self.resyncs = 0
        self.honoured = 0
        self.last_reason: str | None = None
        self._last: dict[int | None, int] = {}
        self._run: dict[int | None, tuple[int, int]] = {}  # source -> (last rejected, run)

    def feed(self, data: bytes | bytearray | memoryview) -> P | None:
        """Decode one datagram or frame; the packet, or None with the reason counted."""
        try:
            packet = self._decode(data)
            if self.known_ids is not None:
                for rid in packet.robot_ids():
                    if rid not in self.known_ids:
                        raise WireError("unknown_robot", f"robot {rid}")
            try:
                self._sequence(packet.source(), packet.seq)
            except WireError:
                if self._honour is None or not self._honour(packet):
                    raise
                self.honoured += 1  # out of order, replayed or restarted: acted on anyway
        except WireError as e:
            return self._reject(e.reason)
        except Exception:  # the receive loop must survive anything: count it, go on
            return self._reject("malformed")
        self.accepted += 1
        return packet

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1
        self.last_reason = reason

    def _sequence(self, key: int | None, seq: int) -> None:
        last = self._last.get(key)
        ahead = (seq - last) % SEQ_MOD if last is not None else 1
        if 0 < ahead < SEQ_MOD // 2:
            self.lost += ahead - 1
            self._last[key] = seq
            self._run.pop(key, None)
            return
        prev, run = self._run.get(key, (seq, 0))
        run = run + 1 if (seq - prev) % SEQ_MOD == 1 else 1
        if self.resync_after > 0 and run >= self.resync_after:
            self.resyncs += 1
            self._last[key] = seq
            self._run.pop(key, None)
            return
        self._run[key] = (seq, run)
        raise WireError("replay" if ahead == 0 else "out_of_order", f"seq {seq} after {last}")

    def reset(self, *sources: int | None) -> None:
        """Forget the sequence state of the given sources (robot ids, or None for a
        one-stream format), or of every source when called with none."""
        for key in sources or tuple(self._last) + tuple(self._run):
            self._last.pop(key, None)
            self._run.pop(key, None)

    @property
    def total_rejected(self) -> int:
        """Rejections of every reason together."""
        return sum(self.rejected.values())


def pose_decoder(
    known_ids: Iterable[int] | None = None, *, resync_after: int = 8
) -> Decoder[PosePacket]:
    """A :class:`Decoder` of pose datagrams; a packet naming a robot outside known_ids is
    rejected whole (the runtime configures pursuers *and* evaders)."""
    return Decoder[PosePacket](decode_poses, known_ids=known_ids, resync_after=resync_after)


def command_decoder(
    known_ids: Iterable[int] | None = None, *, resync_after: int = 8
) -> Decoder[CommandFrame]:
    """A :class:`Decoder` of stuffed command frames, sequence numbers per robot."""
    return Decoder[CommandFrame](decode_command, known_ids=known_ids, resync_after=resync_after)


def estop_decoder(*, resync_after: int = 8) -> Decoder[EStopPacket]:
    """A :class:`Decoder` of e-stop datagrams: an engage is acted on whatever its sequence
    number (a restarted button stops the robots at its first press; a late engage after a
    clear errs on the safe side), a clear only in order."""
    return Decoder[EStopPacket](decode_estop, resync_after=resync_after, honour=lambda p: p.engage)


class FrameSplitter:
    """Cuts a byte stream arriving in arbitrary chunks into 0x00-delimited frames.

    ``push(chunk)`` returns the complete frames (without their delimiter). At most
    ``max_frame`` bytes are held: a longer run without a delimiter (garbage, a wrong baud
    rate) is dropped and skipped up to the next 0x00, counted once as ``overflow``; an empty
    frame (two delimiters in a row) is counted as ``empty``. Memory is O(max_frame + chunk).
    """

    def __init__(self, max_frame: int = 64) -> None:
        _need(max_frame >= 1, f"max_frame={max_frame} < 1")
        self.max_frame = max_frame
        self.rejected: Counter[str] = Counter()
        self.frames = 0
        self._buf = bytearray()
        self._skipping = False  # inside an oversized frame: drop bytes until the next 0x00

    def push(self, chunk: bytes | bytearray | memoryview) -> list[bytes]:
        """Add received bytes; the frames they complete, oldest first."""
        *complete, tail = _as_bytes(chunk).split(b"\x00")
        frames = []
        for part in complete:
            if self._skipping:
                self._skipping = False
            elif len(self._buf) + len(part) > self.max_frame:
                self.rejected["overflow"] += 1
            elif not self._buf and not part:
                self.rejected["empty"] += 1
            else:
                self._buf += part
                frames.append(bytes(self._buf))
            self._buf.clear()
        if not self._skipping:
            if len(self._buf) + len(tail) > self.max_frame:
                self.rejected["overflow"] += 1
                self._buf.clear()
                self._skipping = True
            else:
                self._buf += tail
        self.frames += len(frames)
        return frames

    @property
    def pending(self) -> int:
        """Bytes held for an incomplete frame (always <= max_frame)."""
        return len(self._buf)


def frames_to_packets(frames: Sequence[bytes], decoder: Decoder[P]) -> list[P]:
    """Feed each frame to ``decoder``; the accepted packets, in order."""
    out = []
    for frame in frames:
        packet = decoder.feed(frame)
        if packet is not None:
            out.append(packet)
    return out
