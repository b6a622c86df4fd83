"""Wire codec speed: encode and decode per second, a 4-robot pose packet and a command frame.

Cases
-----
* ``poses (4 robots)``  ``encode_poses`` / ``decode_poses`` of a 74-byte datagram, and
                        ``Decoder.feed`` (decode + known ids + sequence check).
* ``command``           ``encode_command`` / ``decode_command`` of a 28-byte COBS frame, and
                        ``Decoder.feed`` through a ``FrameSplitter`` fed the byte stream.
* ``e-stop``            ``encode_estop`` / ``decode_estop`` of an 18-byte datagram.

Columns: operations per second of encode alone, decode alone, feed (the stateful path the
runtime uses), and a full encode + decode round trip, with its time in microseconds. Each
rate is the best of ``--repeats`` windows that split ``--seconds`` (damps other load).

Usage::

    python benchmarks/wire_codec.py              # ~1 s per column, ~15 s
    python benchmarks/wire_codec.py --quick      # a smoke run
    python benchmarks/wire_codec.py --json wire.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable
from importlib import metadata

from tqdm import tqdm

from shoal.deploy.wire import (
    CommandFrame,
    EStopPacket,
    Flags,
    FrameSplitter,
    PosePacket,
    RobotPose,
    command_decoder,
    decode_command,
    decode_estop,
    decode_poses,
    encode_command,
    encode_estop,
    encode_poses,
    pose_decoder,
)

BATCH = 2000  # operations per timed call


def best_rate(run: Callable[[], None], seconds: float, repeats: int) -> float:
    """Best operations/s over ``repeats`` windows of ``seconds / repeats`` each; one
    ``run()`` does BATCH operations."""
    best = 0.0
    for _ in range(repeats):
        done, t0 = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - t0) < seconds / repeats or done == 0:
            run()
            done += BATCH
        best = max(best, done / elapsed)
    return best


def pose_cases() -> dict[str, Callable[[], None]]:
    robots = tuple(RobotPose(i, 0.5 * i - 1.0, 0.25 * i, 0.1 * i) for i in range(4))
    packets = [PosePacket(seq=s, t_s=0.01 * s, robots=robots) for s in range(BATCH)]
    datagrams = [encode_poses(p) for p in packets]
    decoder = pose_decoder(known_ids=range(4))

    def encode() -> None:
        for p in packets:
            encode_poses(p)

    def decode() -> None:
        for d in datagrams:
            decode_poses(d)

    def feed() -> None:
        decoder.reset()  # the same numbers come round again each batch
        for d in datagrams:
            decoder.feed(d)

    def round_trip() -> None:
        for p in packets:
            decode_poses(encode_poses(p))

    return {"encode": encode, "decode": decode, "feed": feed, "round_trip": round_trip}


def command_cases() -> dict[str, Callable[[], None]]:
    frames = [
        CommandFrame(robot_id=s % 4, seq=s // 4, t_s=0.01 * s, f_hz=0.8, b_rad=-0.2, flags=Flags(0))
        for s in range(BATCH)
    ]
    wire = [encode_command(f) for f in frames]
    stream = b"".join(wire)
    chunks = [stream[i : i + 64] for i in range(0, len(stream), 64)]  # as a serial read brings
    decoder = command_decoder(known_ids=range(4))
    splitter = FrameSplitter()

    def encode() -> None:
        for f in frames:
            encode_command(f)

    def decode() -> None:
        for w in wire:
            decode_command(w)

    def feed() -> None:
        decoder.reset()
        for chunk in chunks:
            for frame in splitter.push(chunk):
                decoder.feed(frame)

    def round_trip() -> None:
        for f in frames:
            decode_command(encode_command(f))

    return {"encode": encode, "decode": decode, "feed": feed, "round_trip": round_trip}


def estop_cases() -> dict[str, Callable[[], None]]:
    packets = [EStopPacket(seq=s, engage=s % 2 == 0, t_s=0.01 * s) for s in range(BATCH)]
    datagrams = [encode_estop(p) for p in packets]

    def encode() -> None:
        for p in packets:
            encode_estop(p)

    def decode() -> None:
        for d in datagrams:
            decode_estop(d)

    def round_trip() -> None:
        for p in packets:
            decode_estop(encode_estop(p))

    return {"encode": encode, "decode": decode, "round_trip": round_trip}


CASES = {
    "poses (4 robots)": pose_cases,
    "command": command_cases,
    "e-stop": estop_cases,
}
COLUMNS = ("encode", "decode", "feed", "round_trip")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1.0, help="timed seconds per column")
    ap.add_argument("--repeats", type=int, default=3, help="windows per column; best reported")
    ap.add_argument("--quick", action="store_true", help="0.2 s per column")
    ap.add_argument("--json", help="also write the numbers to this file")
    args = ap.parse_args(argv)
    seconds = 0.2 if args.quick else args.seconds

    results: dict[str, dict[str, float]] = {}
    jobs = [(name, col) for name in CASES for col in COLUMNS]
    built = {name: make() for name, make in CASES.items()}
    for name, col in tqdm(jobs, desc="wire codec", file=sys.stderr, leave=False):
        if col in built[name]:
            rate = best_rate(built[name][col], seconds, args.repeats)
            results.setdefault(name, {})[col] = rate

    print(f"wire codec, ops/s (best of {args.repeats} windows, {seconds:g} s per column)")
    head = f"{'case':<18}" + "".join(f"{c:>13}" for c in COLUMNS) + f"{'us/round trip':>16}"
    print(head)
    print("-" * len(head))
    for name, row in results.items():
        cells = "".join(f"{row[c]:>13,.0f}" if c in row else f"{'-':>13}" for c in COLUMNS)
        print(f"{name:<18}{cells}{1e6 / row['round_trip']:>16.2f}")
    print(
        "feed: poses through a Decoder (known ids, sequence); commands from 64-byte serial"
        " chunks through a FrameSplitter and a Decoder"
    )
    if args.json:
        meta = {
            "python": platform.python_version(),
            "machine": platform.machine(),
            "cobs": metadata.version("cobs"),
            "seconds": seconds,
            "repeats": args.repeats,
        }
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"meta": meta, "ops_per_s": results}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
