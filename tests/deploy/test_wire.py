"""Wire formats: known vectors, pinned layouts, round trips, every rejection reason, fuzz."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shoal.deploy.wire import (
    COMMAND_FRAME_SIZE,
    REASONS,
    CommandFrame,
    EStopPacket,
    Flags,
    FrameSplitter,
    PosePacket,
    RobotPose,
    WireError,
    command_decoder,
    crc16,
    decode_command,
    decode_estop,
    decode_poses,
    encode_command,
    encode_estop,
    encode_poses,
    estop_decoder,
    pose_decoder,
)

FUZZ = settings(max_examples=300, deadline=None, database=None)
ROUND = settings(
    max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)

# --- strategies over valid packets -------------------------------------------------------------

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u8 = st.integers(0, 255)
u32 = st.integers(0, 2**32 - 1)
seconds = st.floats(allow_nan=False, allow_infinity=False)
robot_poses = st.builds(RobotPose, u8, f32, f32, f32, u8)
pose_packets = st.builds(
    PosePacket,
    seq=u32,
    t_s=seconds,
    robots=st.lists(robot_poses, max_size=24, unique_by=lambda r: r.id).map(tuple),
)
commands = st.builds(
    CommandFrame,
    robot_id=u8,
    seq=u32,
    t_s=seconds,
    f_hz=st.floats(min_value=0.0, width=32, allow_infinity=False),
    b_rad=f32,
    flags=st.sampled_from([Flags(v) for v in range(8)]),
)
estops = st.builds(EStopPacket, seq=u32, engage=st.booleans(), t_s=seconds)


# --- hand-made bytes -------------------------------------------------------------------------


def seal(body: bytes) -> bytes:
    return body + struct.pack("<H", crc16(body))


def pose_bytes(
    robots=((1, 255, 0.5, 1.0, 0.25),),
    *,
    kind=0x50,
    version=1,
    count=None,
    reserved=0,
    seq=0,
    t_s=0.0,
) -> bytes:
    n = len(robots) if count is None else count
    head = struct.pack("<BBBBId", kind, version, n, reserved, seq, t_s)
    return seal(head + b"".join(struct.pack("<BBfff", *r) for r in robots))


def command_bytes(
    *,
    kind=0x43,
    version=1,
    robot_id=1,
    flags=0,
    seq=0,
    t_s=0.0,
    f_hz=0.5,
    b_rad=0.0,
    extra=b"",
    cut=0,
) -> bytes:
    body = struct.pack("<BBBBIdff", kind, version, robot_id, flags, seq, t_s, f_hz, b_rad)
    payload = seal(body + extra)
    return cobs.encode(payload[: len(payload) - cut]) + b"\x00"


def estop_bytes(*, kind=0x45, version=1, action=1, reserved=0, seq=0, t_s=0.0) -> bytes:
    return seal(struct.pack("<BBBBId", kind, version, action, reserved, seq, t_s))


# --- CRC and COBS against published vectors -------------------------------------------------


def test_crc16_ccitt_false_check_value():
    assert crc16(b"123456789") == 0x29B1  # the catalogue's check value for CRC-16/CCITT-FALSE
    assert crc16(b"") == 0xFFFF
    assert crc16(b"\x00") == 0xE1F0


# Wikipedia, "Consistent Overhead Byte Stuffing", encoding examples 1-11 (delimiter included)
COBS_VECTORS = [
    (b"\x00", b"\x01\x01\x00"),
    (b"\x00\x00", b"\x01\x01\x01\x00"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01\x00"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33\x00"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44\x00"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01\x00"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x00"),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255)) + b"\x00"),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff\x00"),
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01\x00"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01\x00"),
]


@pytest.mark.parametrize(("raw", "stuffed"), COBS_VECTORS)
def test_cobs_known_vectors(raw, stuffed):
    assert cobs.encode(raw) + b"\x00" == stuffed
    assert cobs.decode(stuffed[:-1]) == raw


# --- pinned v1 layouts (docs/wire.md shows the same bytes) --------------------------------------

POSE_EXAMPLE = PosePacket(
    seq=7, t_s=12.5, robots=(RobotPose(1, 1.5, 2.0, 0.5), RobotPose(2, 3.0, 1.0, -1.0, 0))
)
POSE_EXAMPLE_HEX = (
    "50010200" "07000000" "0000000000002940"
    "01ff" "0000c03f" "00000040" "0000003f"
    "0200" "00004040" "0000803f" "000080bf"
    "f8bd"
)  # fmt: skip
COMMAND_EXAMPLE = CommandFrame(robot_id=3, seq=9, t_s=1.0, f_hz=0.75, b_rad=-0.25, flags=Flags.STOP)
COMMAND_EXAMPLE_HEX = "064301030109010101010101010103f03f0103403f010580be142000"
ESTOP_EXAMPLE = EStopPacket(seq=4, engage=True, t_s=2.0)
ESTOP_EXAMPLE_HEX = "45010100040000000000000000000040595e"


def test_pinned_layouts():
    assert encode_poses(POSE_EXAMPLE).hex() == POSE_EXAMPLE_HEX
    assert encode_command(COMMAND_EXAMPLE).hex() == COMMAND_EXAMPLE_HEX
    assert encode_estop(ESTOP_EXAMPLE).hex() == ESTOP_EXAMPLE_HEX
    assert len(encode_command(COMMAND_EXAMPLE)) == COMMAND_FRAME_SIZE == 28
    assert len(encode_poses(POSE_EXAMPLE)) == 16 + 2 * 14 + 2
    assert decode_poses(bytes.fromhex(POSE_EXAMPLE_HEX)) == POSE_EXAMPLE
    assert decode_command(bytes.fromhex(COMMAND_EXAMPLE_HEX)) == COMMAND_EXAMPLE
    assert decode_estop(bytes.fromhex(ESTOP_EXAMPLE_HEX)) == ESTOP_EXAMPLE


def test_command_frame_has_one_delimiter_at_the_end():
    data = encode_command(COMMAND_EXAMPLE)
    assert data.index(0) == len(data) - 1
    assert decode_command(data[:-1]) == COMMAND_EXAMPLE  # the delimiter is optional


# --- round trips -----------------------------------------------------------------------------


@ROUND
@given(pose_packets)
def test_poses_round_trip(packet):
    data = encode_poses(packet)
    assert len(data) == 18 + 14 * len(packet.robots)
    assert decode_poses(data) == packet
    assert pose_decoder().feed(data) == packet


@ROUND
@given(commands)
def test_commands_round_trip(frame):
    data = encode_command(frame)
    assert len(data) == COMMAND_FRAME_SIZE and data.count(0) == 1
    assert decode_command(data) == frame
    assert command_decoder().feed(data) == frame


@ROUND
@given(estops)
def test_estop_round_trip(packet):
    assert decode_estop(encode_estop(packet)) == packet


def test_pose_list_is_stored_as_tuple():
    packet = PosePacket(seq=0, t_s=0.0, robots=[RobotPose(1, 0.0, 0.0, 0.0)])
    assert isinstance(packet.robots, tuple)
    assert decode_poses(encode_poses(packet)) == packet


@pytest.mark.parametrize(
    "bad",
    [
        PosePacket(seq=-1, t_s=0.0, robots=()),
        PosePacket(seq=2**32, t_s=0.0, robots=()),
        PosePacket(seq=0, t_s=math.nan, robots=()),
        PosePacket(seq=0, t_s=0.0, robots=(RobotPose(1, math.inf, 0.0, 0.0),)),
        PosePacket(seq=0, t_s=0.0, robots=(RobotPose(1, 1e39, 0.0, 0.0),)),
        PosePacket(seq=0, t_s=0.0, robots=(RobotPose(256, 0.0, 0.0, 0.0),)),
        PosePacket(seq=0, t_s=0.0, robots=(RobotPose(1, 0.0, 0.0, 0.0, quality=300),)),
        PosePacket(seq=0, t_s=0.0, robots=(RobotPose(1, 0, 0, 0), RobotPose(1, 1, 1, 1))),
        PosePacket(seq=0, t_s=0.0, robots=(), version=2),
    ],
)
def test_encode_poses_refuses_what_cannot_be_sent(bad):
    with pytest.raises(ValueError):
        encode_poses(bad)


@pytest.mark.parametrize(
    "changes",
    [
        {"f_hz": -0.1},
        {"f_hz": math.nan},
        {"b_rad": math.inf},
        {"t_s": math.nan},
        {"robot_id": 256},
        {"seq": 2**32},
        {"flags": Flags(8)},
        {"version": 2},
    ],
)
def test_encode_command_refuses_what_cannot_be_sent(changes):
    fields = {"robot_id": 1, "seq": 0, "t_s": 0.0, "f_hz": 0.5, "b_rad": 0.0} | changes
    with pytest.raises(ValueError):
        encode_command(CommandFrame(**fields))


# --- every rejection reason, by hand -----------------------------------------------------------

POSE_CASES = {
    "short": [b"", b"P", pose_bytes()[:-1], pose_bytes(count=2), b"P\x01"],
    "long": [pose_bytes() + b"\x00", pose_bytes(count=0)],
    "bad_type": [pose_bytes(kind=0x43), estop_bytes()],
    "bad_version": [pose_bytes(version=0), pose_bytes(version=2)],
    "bad_crc": [pose_bytes()[:-1] + b"\x00", pose_bytes()[:5] + b"\x99" + pose_bytes()[6:]],
    "bad_field": [pose_bytes(reserved=1)],
    "non_finite": [
        pose_bytes(t_s=math.nan),
        pose_bytes(t_s=-math.inf),
        pose_bytes(((1, 255, math.nan, 0.0, 0.0),)),
        pose_bytes(((1, 255, 0.0, math.inf, 0.0),)),
        pose_bytes(((1, 255, 0.0, 0.0, -math.inf),)),
    ],
    "duplicate_robot": [pose_bytes(((1, 255, 0, 0, 0), (1, 255, 1, 1, 1)))],
    "unknown_robot": [pose_bytes(((9, 255, 0, 0, 0),))],
}

COMMAND_CASES = {
    "short": [b"", b"\x00", command_bytes(cut=1), b"\x02\x43\x00", b"\x01\x00"],
    "long": [command_bytes(extra=b"\x01")],
    "bad_type": [command_bytes(kind=0x50), cobs.encode(pose_bytes()) + b"\x00"],
    "bad_version": [command_bytes(version=9)],
    "bad_crc": [cobs.encode(struct.pack("<BBBBIdff", 0x43, 1, 1, 0, 0, 0, 0, 0) + b"\x12\x34")],
    "bad_stuffing": [b"\x05\x43\x01", b"\x03\x43\x00\x01\x00", b"\xff\x01"],
    "bad_field": [command_bytes(flags=8), command_bytes(flags=0x80), command_bytes(f_hz=-1.0)],
    "non_finite": [
        command_bytes(f_hz=math.nan),
        command_bytes(b_rad=math.inf),
        command_bytes(t_s=-math.inf),
    ],
    "unknown_robot": [command_bytes(robot_id=200)],
}

ESTOP_CASES = {
    "short": [estop_bytes()[:-1], b"E"],
    "long": [estop_bytes() + b"\x00"],
    "bad_type": [pose_bytes()],
    "bad_version": [estop_bytes(version=2)],
    "bad_crc": [estop_bytes()[:-2] + b"\x00\x00"],
    "bad_field": [estop_bytes(action=2), estop_bytes(reserved=3)],
    "non_finite": [estop_bytes(t_s=math.nan)],
}


def _cases(table):
    return [(reason, data) for reason, items in table.items() for data in items]


@pytest.mark.parametrize(("reason", "data"), _cases(POSE_CASES))
def test_pose_rejections(reason, data):
    decoder = pose_decoder(known_ids={1, 2})
    assert decoder.feed(data) is None
    assert decoder.rejected == {reason: 1}
    assert decoder.last_reason == reason and decoder.accepted == 0


@pytest.mark.parametrize(("reason", "data"), _cases(COMMAND_CASES))
def test_command_rejections(reason, data):
    decoder = command_decoder(known_ids={1, 2})
    assert decoder.feed(data) is None
    assert decoder.rejected == {reason: 1}


@pytest.mark.parametrize(("reason", "data"), _cases(ESTOP_CASES))
def test_estop_rejections(reason, data):
    decoder = estop_decoder()
    assert decoder.feed(data) is None
    assert decoder.rejected == {reason: 1}


def test_stateless_decoders_raise_wire_error_with_reason():
    with pytest.raises(WireError) as e:
        decode_poses(pose_bytes(version=3))
    assert e.value.reason == "bad_version" and isinstance(e.value, ValueError)


@pytest.mark.parametrize("junk", ["a string", None, 42, [1, 2], object()])
def test_non_bytes_are_counted_malformed(junk):
    for decoder in (pose_decoder(), command_decoder(), estop_decoder()):
        assert decoder.feed(junk) is None
        assert decoder.rejected == {"malformed": 1}


def test_every_named_reason_is_exercised():
    hit = set(POSE_CASES) | set(COMMAND_CASES) | set(ESTOP_CASES)
    hit |= {"replay", "out_of_order", "malformed", "overflow", "empty"}  # tested below
    assert hit == set(REASONS)


# --- sequence numbers ---------------------------------------------------------------------------


def test_replay_and_out_of_order():
    d = pose_decoder()
    assert d.feed(pose_bytes(seq=10)) is not None
    assert d.feed(pose_bytes(seq=10)) is None and d.last_reason == "replay"
    assert d.feed(pose_bytes(seq=9)) is None and d.last_reason == "out_of_order"
    assert d.feed(pose_bytes(seq=13)) is not None
    assert d.feed(pose_bytes(seq=11)) is None and d.last_reason == "out_of_order"
    assert d.rejected == {"replay": 1, "out_of_order": 2}
    assert d.accepted == 2 and d.lost == 2  # 11 and 12 were skipped by the jump 10 -> 13


def test_sequence_wraps_modulo_2_32():
    d = pose_decoder()
    for seq in (2**32 - 2, 2**32 - 1, 0, 1):
        assert d.feed(pose_bytes(seq=seq)) is not None
    assert d.lost == 0
    assert d.feed(pose_bytes(seq=2**32 - 1)) is None and d.last_reason == "out_of_order"


def test_command_sequences_are_per_robot():
    d = command_decoder()
    assert d.feed(command_bytes(robot_id=1, seq=5)) is not None
    assert d.feed(command_bytes(robot_id=2, seq=0)) is not None  # its own stream
    assert d.feed(command_bytes(robot_id=1, seq=5)) is None and d.last_reason == "replay"
    assert d.feed(command_bytes(robot_id=2, seq=1)) is not None


def test_restarted_sender_is_resynchronised_after_a_run():
    d = pose_decoder(resync_after=4)
    assert d.feed(pose_bytes(seq=1000)) is not None
    got = [d.feed(pose_bytes(seq=s)) is not None for s in range(6)]  # the sender restarted
    assert got == [False, False, False, True, True, True]
    assert d.resyncs == 1 and d.rejected == {"out_of_order": 3}
    assert d.feed(pose_bytes(seq=2)) is None and d.last_reason == "out_of_order"


def test_scattered_old_packets_never_resync():
    d = pose_decoder(resync_after=3)
    d.feed(pose_bytes(seq=100))
    for s in (50, 52, 54, 56, 50, 50, 50, 51, 53):  # not consecutive: no run of 3
        assert d.feed(pose_bytes(seq=s)) is None
    assert d.resyncs == 0


def test_resync_disabled_and_reset():
    d = command_decoder(resync_after=0)
    d.feed(command_bytes(robot_id=1, seq=100))
    d.feed(command_bytes(robot_id=2, seq=100))
    assert all(d.feed(command_bytes(robot_id=1, seq=s)) is None for s in range(20))
    d.reset(1)
    assert d.feed(command_bytes(robot_id=1, seq=0)) is not None
    assert d.feed(command_bytes(robot_id=2, seq=0)) is None  # robot 2 kept its state
    d.reset()
    assert d.feed(command_bytes(robot_id=2, seq=0)) is not None


def test_rejected_packet_does_not_advance_the_sequence():
    d = pose_decoder(known_ids={1})
    assert d.feed(pose_bytes(((5, 255, 0, 0, 0),), seq=50)) is None  # unknown robot
    assert d.feed(pose_bytes(seq=10)) is not None


# --- frame splitter -----------------------------------------------------------------------------


@ROUND
@given(st.lists(commands, min_size=1, max_size=8), st.data())
def test_splitter_reassembles_frames_from_any_chunking(frames, data):
    stream = b"".join(encode_command(f) for f in frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=12)))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
    splitter = FrameSplitter()
    decoder = command_decoder(resync_after=0)
    out = [decoder.feed(f) for chunk in chunks for f in splitter.push(chunk)]
    assert out[0] == frames[0] and len(out) == len(frames)
    assert splitter.rejected == {} and splitter.pending == 0


def test_splitter_overflow_is_bounded_and_recovers():
    splitter = FrameSplitter(max_frame=32)
    for _ in range(1000):  # 100 kB of garbage with no delimiter
        assert splitter.push(b"\x55" * 100) == []
        assert splitter.pending <= 32
    assert splitter.rejected == {"overflow": 1}
    good = encode_command(COMMAND_EXAMPLE)
    assert splitter.push(b"\x55\x00" + good) == [good[:-1]]  # the junk's end, then a frame
    assert splitter.push(b"\x11" * 40 + b"\x00" + good) == [good[:-1]]
    assert splitter.rejected == {"overflow": 2}


def test_splitter_counts_empty_frames():
    splitter = FrameSplitter()
    assert splitter.push(b"\x00\x00\x02\x01\x00") == [b"\x02\x01"]
    assert splitter.rejected == {"empty": 2}


# --- fuzz: no byte string crashes a decoder or the splitter, every rejection counted ---


def _check_fuzz(decoder, data):
    rejected, accepted = decoder.total_rejected, decoder.accepted
    result = decoder.feed(data)
    if result is None:
        assert decoder.total_rejected == rejected + 1 and decoder.last_reason in REASONS
    else:
        assert decoder.accepted == accepted + 1
    assert decoder.rejected["malformed"] == 0  # every byte string gets a named reason
    assert set(decoder.rejected) <= set(REASONS)


@FUZZ
@given(st.binary(max_size=600))
def test_fuzz_raw_bytes(data):
    for decoder in (pose_decoder({1, 2, 3}), command_decoder({1, 2}), estop_decoder()):
        _check_fuzz(decoder, data)


@FUZZ
@given(st.sampled_from([0x50, 0x43, 0x45]), st.integers(0, 2), st.binary(max_size=400))
def test_fuzz_well_sealed_bodies(kind, version, body):
    """A valid type, version and CRC around random bytes reaches the field checks."""
    data = seal(bytes([kind, version]) + body)
    _check_fuzz(pose_decoder({1, 2, 3}), data)
    _check_fuzz(estop_decoder(), data)
    _check_fuzz(command_decoder({1, 2}), cobs.encode(data) + b"\x00")


@FUZZ
@given(st.lists(st.binary(max_size=80), max_size=10))
def test_fuzz_splitter_then_decoder(chunks):
    splitter = FrameSplitter(max_frame=40)
    decoder = command_decoder()
    for chunk in chunks:
        for frame in splitter.push(chunk):
            assert 0 < len(frame) <= 40 and 0 not in frame
            decoder.feed(frame)
        assert splitter.pending <= 40
    assert decoder.rejected["malformed"] == 0


@FUZZ
@given(pose_packets, st.integers(0, 10_000), st.integers(0, 255))
def test_fuzz_one_flipped_byte_is_caught(packet, where, xor):
    """A corrupted byte never yields a different packet: it is rejected or (xor 0) the same."""
    data = bytearray(encode_poses(packet))
    data[where % len(data)] ^= xor
    decoded = pose_decoder().feed(bytes(data))
    assert decoded is None or decoded == packet


def test_reasons_are_documented():
    doc = (Path(__file__).parents[2] / "docs" / "wire.md").read_text(encoding="utf-8")
    for reason in REASONS:
        assert f"`{reason}`" in doc, reason


any_f32 = st.floats(width=32)  # NaN and infinities included
any_f64 = st.floats()


@FUZZ
@given(
    st.integers(0, 255),
    st.integers(0, 3),
    u32,
    any_f64,
    any_f32,
    any_f32,
    st.integers(0, 2),
)
def test_fuzz_command_fields_accepted_iff_valid(robot_id, flags, seq, t_s, f_hz, b_rad, ver):
    data = command_bytes(
        robot_id=robot_id, flags=flags, seq=seq, t_s=t_s, f_hz=f_hz, b_rad=b_rad, version=ver
    )
    valid = ver == 1 and all(map(math.isfinite, (t_s, f_hz, b_rad))) and f_hz >= 0
    frame = command_decoder().feed(data)
    assert (frame is not None) == valid
    if frame is not None:
        assert (frame.robot_id, frame.seq, frame.flags, frame.t_s) == (robot_id, seq, flags, t_s)


@FUZZ
@given(
    st.lists(st.tuples(st.integers(0, 7), u8, any_f32, any_f32, any_f32), max_size=5),
    any_f64,
    st.integers(0, 1),
)
def test_fuzz_pose_fields_accepted_iff_valid(robots, t_s, reserved):
    data = pose_bytes(tuple(robots), t_s=t_s, reserved=reserved)
    ids = [r[0] for r in robots]
    floats = [t_s] + [v for r in robots for v in r[2:]]
    valid = not reserved and all(map(math.isfinite, floats)) and len(set(ids)) == len(ids)
    valid = valid and set(ids) <= {0, 1, 2, 3, 4, 5}
    packet = pose_decoder(known_ids=range(6)).feed(data)
    assert (packet is not None) == valid
    if packet is not None:
        assert packet.robot_ids() == tuple(ids) and packet.t_s == t_s


def test_an_engage_is_acted_on_whatever_its_sequence_number_a_clear_only_in_order():
    d = estop_decoder()
    assert d.feed(encode_estop(EStopPacket(seq=500, engage=False))) is not None
    # the button restarted: its first press must stop the robots, not wait for a resync
    first = d.feed(encode_estop(EStopPacket(seq=0, engage=True)))
    assert first is not None and first.engage and d.honoured == 1
    assert d.feed(encode_estop(EStopPacket(seq=0, engage=True))) is not None  # a replay too
    assert d.feed(encode_estop(EStopPacket(seq=1, engage=False))) is None  # a clear waits
    assert d.last_reason == "out_of_order" and d.honoured == 2
    assert d.feed(encode_estop(EStopPacket(seq=501, engage=False))) is not None  # in order
    plain = pose_decoder()  # every other stream keeps its order strictly
    plain.feed(pose_bytes(seq=10))
    assert plain.feed(pose_bytes(seq=3)) is None and plain.honoured == 0
