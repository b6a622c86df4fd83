"""Session logs (docs/deploy.md): every deploy, virtual-robot and dry-run session writes one.

A log is JSON lines, one record per line, each with ``kind`` and ``t`` (session seconds:
scaled time when the session ran with a speedup):

* ``header``: format, version, role (deploy / virtual-robot), scenario, robots {id: slot},
  commanded ids, n_pursuers, pool, capture_radius, dt, speedup, factors per slot;
* ``pose``: seq, t_s (tracker clock), robots [[id, x, y, psi, quality], ...]: every pose
  packet accepted (deploy) or published (virtual robot, before any injected fault);
* ``frame``: id, seq, f (Hz), b (rad), flags: every command frame written (deploy) or
  accepted (virtual robot); ``dropped``: a frame the link refused, with the reason;
* ``decision``: step, poses [[x, y, psi] per slot], commands [[id, f, b, flags], ...],
  latency_ms, pose_age_ms;
* ``event``: what (state, implausible, estop, clear, captured, stop_all, halt, ...), robot,
  detail;
* ``footer``: the session's counters (frames sent / dropped, packets rejected by reason,
  latencies).

The file is written line by line (line-buffered), so a crash loses at most the line being
written, and a log cut short still reads (a broken last line is skipped).

A path ending in ``.mcap`` writes the same records as an MCAP file (the ``mcap`` package,
the ``deploy`` extra), the robotics log container that Foxglove and the ROS tools open: one
channel per kind (``/shoal/header``, ``/shoal/pose``, ``/shoal/frame``, ``/shoal/dropped``,
``/shoal/decision``, ``/shoal/event``, ``/shoal/footer``), each record one JSON message with
a JSON Schema (:data:`MCAP_SCHEMAS`), log time = the session's start (wall clock) + ``t``.
Messages go to the file unchunked and flushed one by one, so a crash loses at most the one
being written; :func:`read_session_log` reads either file, and an MCAP file cut short up to
its last whole message.

:func:`trajectory_from_log` turns a log into a :class:`~shoal.episode.Trajectory` that the project's
pictures draw (``shoal replay``); :func:`trials_from_logs` turns logged commands and the
velocities differenced from the logged poses into :class:`shoal.robot.fit.Trials`, the
input of the F_s fit (``shoal fit-dynamics --from-log``).
"""

from __future__ import annotations

import json
import math
import statistics
import struct
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from shoal.episode import Trajectory
from shoal.robot.dynamics import B_RANGE_DEG, F_RANGE_HZ
from shoal.robot.fit import MIN_ROWS, SANE, DataError, Trials
from shoal.robot.motion import DataDrivenModel

FORMAT = "shoal-session"
VERSION = 1
KEEPALIVE_FLAG = 4  # shoal.deploy.wire.Flags.KEEPALIVE (the wire layer sits above this one)
LOG_FORMATS = ("jsonl", "mcap")  # the file suffixes a session log can be written as
MCAP_TOPIC = "/shoal/{kind}"
_NUMBER = {"type": "number"}


def _rows(width: int) -> dict[str, Any]:
    """JSON Schema of a list of rows of ``width`` numbers."""
    row = {"type": "array", "items": _NUMBER, "minItems": width, "maxItems": width}
    return {"type": "array", "items": row}


# kind -> the JSON Schema of its records (version VERSION): checked on every record when a log
# is read (read_session_log), and the schema of each MCAP channel and live-view topic
MCAP_SCHEMAS: dict[str, dict[str, Any]] = {
    "header": {
        # what a reader needs beyond these (scenario, robots, ...) it checks itself, naming it
        "required": ["format", "version", "role"],
        "properties": {
            "scenario": {"type": "object"},
            "robots": {"type": "object", "additionalProperties": {"type": "integer"}},
            "n_pursuers": {"type": "integer", "minimum": 1},
            "pool": {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2},
            "capture_radius": _NUMBER,
            "dt": {"type": "number", "exclusiveMinimum": 0},
        },
    },
    "pose": {
        "required": ["seq", "t_s", "robots"],
        "properties": {"t_s": _NUMBER, "robots": _rows(5)},  # [id, x, y, heading, quality]
    },
    "frame": {
        "required": ["id", "seq", "f", "b", "flags"],
        "properties": {"id": {"type": "integer"}, "f": _NUMBER, "b": _NUMBER},
    },
    "dropped": {"required": []},
    "decision": {
        "required": ["step", "poses", "commands"],
        # poses [x, y, psi] in agent order; commands [id, f, b, flags]
        "properties": {"step": {"type": "integer"}, "poses": _rows(3), "commands": _rows(4)},
    },
    "event": {"required": ["what"], "properties": {"what": {"type": "string"}}},
    "footer": {"required": []},
}


class SessionLogExists(FileExistsError):
    """A session log is never overwritten: the path names an existing file."""


class SessionLog:
    """A JSON-lines session log being written; ``write(kind, t, **fields)`` adds a record.

    The file is created exclusively (``O_EXCL``): a session log is a pool trial's record, so
    an existing file is never replaced (:class:`SessionLogExists`)."""

    def __init__(
        self, path: str | Path, header: dict[str, Any], mirror: Callable | None = None
    ) -> None:
        self.path = Path(path)
        # mirror(kind, t, record, stamp_ns) sees every record as written (the live view)
        self.mirror = mirror
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.mcap = self.path.suffix == ".mcap"
        try:
            if self.mcap:
                self._fh: IO[Any] | None = self.path.open("xb")
            else:
                self._fh = self.path.open("x", buffering=1)  # one line, one flush
        except FileExistsError:
            raise SessionLogExists(
                f"session log {self.path} exists; session logs are never overwritten: "
                "give a new path"
            ) from None
        self.records = 0
        self.created = time.time()
        self._writer: Any = None
        self._channels: dict[str, int] = {}
        if self.mcap:
            from mcap.writer import Writer  # noqa: PLC0415 - the deploy extra

            self._writer = Writer(self._fh, use_chunking=False, compression=_no_compression())
            self._writer.start(profile="", library=f"shoal {FORMAT} {VERSION}")
        self.write("header", 0.0, format=FORMAT, version=VERSION, created=self.created, **header)

    def write(self, kind: str, t: float, **fields: Any) -> None:
        """Append one record (``kind``, ``t`` session seconds, the fields); no-op once closed."""
        if self._fh is None:
            return
        record = {"kind": kind, "t": round(t, 6), **fields}
        stamp = int((self.created + t) * 1e9)
        if self._writer is None:
            self._fh.write(json.dumps(record) + "\n")
        else:
            data = json.dumps(record).encode()
            self._writer.add_message(self._channel(kind), stamp, data, stamp, self.records)
            self._fh.flush()
        self.records += 1
        if self.mirror is not None:
            try:
                self.mirror(kind, t, record, stamp)
            except Exception:  # noqa: BLE001 - a live view never stops the session or its log
                self.mirror = None

    def _channel(self, kind: str) -> int:
        if kind not in self._channels:
            schema = record_schema(kind)
            sid = self._writer.register_schema(
                f"shoal.{kind}", "jsonschema", json.dumps(schema).encode()
            )
            topic = MCAP_TOPIC.format(kind=kind)
            self._channels[kind] = self._writer.register_channel(topic, "json", sid)
        return self._channels[kind]

    def close(self) -> None:
        """Close the file (further writes are ignored); an MCAP file gets its summary."""
        if self._fh is not None:
            if self._writer is not None:
                self._writer.finish()
            self._fh.close()
            self._fh = None

    def __enter__(self) -> SessionLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class Session:
    """A session log read back: its header, footer (None if the session was cut short) and
    records by kind (in file order)."""

    path: Path
    header: dict[str, Any]
    footer: dict[str, Any] | None
    records: dict[str, list[dict[str, Any]]]

    def of(self, kind: str) -> list[dict[str, Any]]:
        """The records of ``kind`` (empty list if none)."""
        return self.records.get(kind, [])


def read_session_log(path: str | Path) -> Session:
    """Read a session log; DataError naming the file if it is missing or not a session log.

    Lines that do not parse (a log cut short mid-line) are skipped."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    records: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for rec in _mcap_records(path) if path.suffix == ".mcap" else _jsonl_records(path):
        if isinstance(rec, dict) and isinstance(rec.get("kind"), str):
            records[rec["kind"]].append(rec)
    headers = records.get("header", [])
    if not headers or headers[0].get("format") != FORMAT:
        raise DataError(f"{path}: not a shoal session log (no {FORMAT} header)")
    if headers[0].get("version") != VERSION:
        raise DataError(f"{path}: session log version {headers[0].get('version')}, reads {VERSION}")
    check_records(path, records)
    footers = records.get("footer", [])
    return Session(path, headers[0], footers[-1] if footers else None, dict(records))


def check_records(path: Path, records: dict[str, list[dict[str, Any]]]) -> None:
    """Every record against its kind's schema (:data:`MCAP_SCHEMAS`); the first one that
    breaks it raises DataError naming the file, the record (kind and its number among that
    kind's records) and the field.

    The schemas use a small part of JSON Schema (required, type, items, minItems, maxItems,
    minimum, exclusiveMinimum, additionalProperties), checked here directly: a log holds tens
    of thousands of pose records, and a general validator made reading one about 9x slower.
    """
    for kind, recs in records.items():
        schema = record_schema(kind)
        for n, rec in enumerate(recs):
            problem = _violation(schema, rec, "")
            if problem is not None:
                where, message = problem
                field = f" at {where}" if where else ""
                raise DataError(f"{path}: {kind} record {n}{field}: {message}")


_TYPES: dict[str, Callable[[Any], bool]] = {
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "string": lambda v: isinstance(v, str),
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
}


def _violation(schema: dict[str, Any], value: Any, where: str) -> tuple[str, str] | None:
    """(path, message) of the first rule of ``schema`` that ``value`` breaks, or None."""
    kind = schema.get("type")
    if kind is not None and not _TYPES[kind](value):
        return where, f"{value!r} is not of type {kind!r}"
    if "const" in schema and value != schema["const"]:
        return where, f"{schema['const']!r} was expected"
    if "minimum" in schema and value < schema["minimum"]:
        return where, f"{value!r} is less than the minimum of {schema['minimum']!r}"
    if "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]:
        return where, f"{value!r} is less than or equal to {schema['exclusiveMinimum']!r}"
    if isinstance(value, dict):
        for key in schema.get("required", ()):
            if key not in value:
                return where, f"{key!r} is a required property"
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties")
        for key, sub in value.items():
            rule = props.get(key, extra if isinstance(extra, dict) else None)
            if rule is not None:
                problem = _violation(rule, sub, f"{where}/{key}".lstrip("/"))
                if problem is not None:
                    return problem
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0):
            return where, f"{value!r} is too short"
        if len(value) > schema.get("maxItems", len(value)):
            return where, f"{value!r} is too long"
        items = schema.get("items")
        if items is not None:
            for k, sub in enumerate(value):
                problem = _violation(items, sub, f"{where}/{k}".lstrip("/"))
                if problem is not None:
                    return problem
    return None


def record_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema of one record kind (MCAP channels, the live view)."""
    body = MCAP_SCHEMAS.get(kind, {"required": []})
    return {
        "title": f"{FORMAT} {kind}",
        "type": "object",
        **body,
        "required": ["kind", "t", *body["required"]],
        "properties": {"kind": {"const": kind}, "t": _NUMBER, **body.get("properties", {})},
    }


def _no_compression() -> Any:
    from mcap.writer import CompressionType  # noqa: PLC0415 - the deploy extra

    return CompressionType.NONE


def _jsonl_records(path: Path) -> list[Any]:
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _mcap_records(path: Path) -> list[Any]:
    """The JSON messages of an MCAP session log, in file order, up to the last whole one."""
    from mcap.exceptions import McapError  # noqa: PLC0415 - the deploy extra
    from mcap.records import Channel, Message  # noqa: PLC0415
    from mcap.stream_reader import StreamReader  # noqa: PLC0415

    out: list[Any] = []
    channels: dict[int, str] = {}
    try:
        with path.open("rb") as fh:
            for record in StreamReader(fh, skip_magic=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and channels.get(record.channel_id, "").startswith(
                    "/shoal/"
                ):
                    try:
                        out.append(json.loads(record.data))
                    except (json.JSONDecodeError, UnicodeDecodeError):
                        continue
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None
    except (McapError, EOFError, ValueError, struct.error):
        pass  # a file cut short: everything up to its last whole message
    if not out:
        raise DataError(f"{path}: not a shoal session log (no {FORMAT} header)")
    return out


# -- replay ----------------------------------------------------------------------------------


def _slot_poses(rec: dict[str, Any], slots: dict[int, int], last: np.ndarray) -> np.ndarray:
    out = last.copy()
    for rid, x, y, psi, *_ in rec["robots"]:
        if int(rid) in slots:
            out[slots[int(rid)]] = (x, y, psi)
    return out


def trajectory_from_log(session: Session) -> Trajectory:
    """The decisions of a session as a :class:`~shoal.episode.Trajectory`; DataError if it
    has none. Its poses are at the decisions (agent-slot order) and the last logged pose; its
    actions the commands as data-driven actions (f, b through ``command_to_action``; a
    stopped or untracked robot's is f = 0.5 Hz, b = 0: the slowest CPG), so the fish drawing
    plays the logged (f, b); its ``model`` is therefore ``datadriven`` whatever the
    scenario."""
    h = session.header
    slots = {int(k): int(v) for k, v in h["robots"].items()}
    N = len(slots)
    decisions = session.of("decision")
    if not decisions:
        raise DataError(f"{session.path}: no decisions logged: nothing to replay")
    poses = [np.asarray(d["poses"], dtype=np.float64) for d in decisions]
    last = poses[-1]
    for rec in session.of("pose"):
        if rec["t"] >= decisions[-1]["t"]:
            last = _slot_poses(rec, slots, last)
    poses.append(last)
    actions = torch.zeros(len(decisions), N, 2)
    actions[..., 0] = -1.0  # f = 0.5 Hz: the slowest the CPG plays (stopped robots)
    for k, d in enumerate(decisions):
        for rid, f, b, flags in d["commands"]:
            if flags == 0 and int(rid) in slots:
                a = DataDrivenModel.command_to_action(
                    torch.tensor(float(f)), torch.tensor(math.degrees(b))
                )
                actions[k, slots[int(rid)]] = a
    captured = any(e["what"] == "captured" for e in session.of("event"))
    return Trajectory(
        torch.as_tensor(np.stack(poses), dtype=torch.float32),
        actions,
        captured,
        float(h["dt"]),
        int(h["n_pursuers"]),
        tuple(h["pool"]),
        float(h["capture_radius"]),
        "datadriven",
    )


# -- the dynamics fit from logs ------------------------------------------------------------------


def _interp(ts: np.ndarray, ps: np.ndarray, t: float, max_gap: float) -> np.ndarray | None:
    """Pose at time t from samples ts [S], ps [S, 3] (heading unwrapped), or None if the
    nearest samples on either side are farther than max_gap."""
    k = int(np.searchsorted(ts, t))
    if k == 0 or k == len(ts):
        return None
    t0, t1 = ts[k - 1], ts[k]
    if t - t0 > max_gap or t1 - t > max_gap:
        return None
    w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    return ps[k - 1] + w * (ps[k] - ps[k - 1])


@dataclass
class LogSamples:
    """Per-interval measurements from logs: f [S] Hz, b [S] deg, v [S] m/s, omega [S] rad/s,
    and how many intervals each rejection rule dropped."""

    f_hz: list[float]
    b_deg: list[float]
    v: list[float]
    omega: list[float]
    dropped: dict[str, int]


@dataclass
class CommandLog:
    """What the F_s refit and the identification read from a session log: per robot id its
    command frames in order (KEEPALIVE repeats left out: they continue the command they
    repeat) and its pose samples (t, x, y, psi) with a fix (quality > 0); the decision period
    ``dt`` (s), the pool's half-extents (m) and each robot's (speed, yaw) factors."""

    frames: dict[int, list[dict]]
    tracks: dict[int, list[tuple[float, float, float, float]]]
    dt: float
    half: tuple[float, float]
    slots: dict[int, int]
    factors: dict[str, Any]

    def factor(self, rid: int) -> tuple[float, float]:
        """Robot ``rid``'s (speed factor, yaw factor) (1, 1 when the header has none)."""
        sv, sw = self.factors.get(str(self.slots.get(rid, 0)), (1.0, 1.0))
        return float(sv), float(sw)


def commands_and_tracks(session: Session) -> CommandLog:
    """The :class:`CommandLog` of ``session``."""
    h = session.header
    frames: dict[int, list[dict]] = defaultdict(list)
    for rec in session.of("frame"):
        if not int(rec["flags"]) & KEEPALIVE_FLAG:  # a repeat of the command: same interval
            frames[int(rec["id"])].append(rec)
    tracks: dict[int, list[tuple[float, float, float, float]]] = defaultdict(list)
    for rec in session.of("pose"):
        for rid, x, y, psi, q in rec["robots"]:
            if q > 0:
                tracks[int(rid)].append((rec["t"], x, y, psi))
    hw, hh = (0.5 * float(p) for p in h["pool"])
    return CommandLog(
        frames=frames,
        tracks=tracks,
        dt=float(h["dt"]),
        half=(hw, hh),
        slots={int(k): int(v) for k, v in h["robots"].items()},
        factors=h.get("factors", {}),
    )


def samples_from_log(
    session: Session, *, dt_tolerance: float = 0.2, wall_margin_m: float = 0.05
) -> LogSamples:
    """One (f, b, v, omega) per command interval of every commanded robot.

    An interval runs from a frame to the robot's next frame (KEEPALIVE repeats of the same
    command do not end it); it is kept when both frames are
    normal commands (no STOP/ESTOP), it lasts dt within ``dt_tolerance`` (fraction), the
    logged poses cover both ends (a sample within 3 pose periods), and neither end is within
    ``wall_margin_m`` of the pool wall (where the pool clamps the motion). v is the
    displacement along the mid-interval heading over the interval, omega the heading change
    over it; both are divided by the robot's speed / yaw factor so the fit is of the nominal
    fish (factor 1, what F_s models).
    """
    log = commands_and_tracks(session)
    frames, tracks, dt, (hw, hh) = log.frames, log.tracks, log.dt, log.half
    out = LogSamples([], [], [], [], defaultdict(int))
    for rid, fr in frames.items():
        if len(tracks[rid]) < 2:
            continue
        arr = np.asarray(sorted(tracks[rid]), dtype=np.float64)
        ts, ps = arr[:, 0], arr[:, 1:].copy()
        ps[:, 2] = np.unwrap(ps[:, 2])
        gap = 3 * float(np.median(np.diff(ts))) if len(ts) > 2 else dt
        sv, sw = log.factor(rid)
        for a, b in zip(fr, fr[1:], strict=False):
            span = b["t"] - a["t"]
            if a["flags"] or b["flags"] or a["f"] <= 0:
                out.dropped["stopped"] += 1
                continue
            if abs(span - dt) > dt_tolerance * dt:
                out.dropped["interval"] += 1
                continue
            p0, p1 = _interp(ts, ps, a["t"], gap), _interp(ts, ps, b["t"], gap)
            if p0 is None or p1 is None:
                out.dropped["no_pose"] += 1
                continue
            if any(
                abs(p[0]) > hw - wall_margin_m or abs(p[1]) > hh - wall_margin_m for p in (p0, p1)
            ):
                out.dropped["wall"] += 1
                continue
            mid = 0.5 * (p0[2] + p1[2])
            dx, dy = p1[0] - p0[0], p1[1] - p0[1]
            out.f_hz.append(float(a["f"]))
            out.b_deg.append(math.degrees(a["b"]))
            out.v.append((dx * math.cos(mid) + dy * math.sin(mid)) / span / sv)
            out.omega.append((p1[2] - p0[2]) / span / sw)
    out.dropped = dict(out.dropped)
    return out


def _robust_mean(values: list[float], keep: list[bool], z: float) -> None:
    """Mark in ``keep`` the values within z robust sigmas (1.4826 MAD) of the median."""
    med = statistics.median(values)
    mad = statistics.median(abs(v - med) for v in values)
    sigma = max(1.4826 * mad, 1e-6)
    for k, v in enumerate(values):
        keep[k] = keep[k] and abs(v - med) <= z * sigma


def trials_from_logs(
    paths: list[str | Path], *, min_samples: int = 3, z: float = 3.5
) -> tuple[Trials, dict[str, Any]]:
    """Trials for the F_s fit from session logs, and a report of what was kept.

    The command intervals of :func:`samples_from_log` are grouped by command (f to 1 mHz, b to
    0.01 deg: a grid policy repeats its commands exactly); in each group of at least
    ``min_samples`` the outliers (v or omega more than ``z`` robust sigmas from the group's
    median: a collision, a tracker glitch) are dropped and the rest averaged into one trial.
    Raises DataError when fewer than :data:`shoal.robot.fit.MIN_ROWS` commands remain (a
    continuous policy rarely repeats a command: log a grid policy, or a sweep).
    """
    groups: dict[tuple[float, float], list[tuple[float, float]]] = defaultdict(list)
    dropped: dict[str, int] = defaultdict(int)
    intervals = 0
    for path in paths:
        s = samples_from_log(read_session_log(path))
        intervals += len(s.v) + sum(s.dropped.values())
        for k, n in s.dropped.items():
            dropped[k] += n
        for f, b, v, w in zip(s.f_hz, s.b_deg, s.v, s.omega, strict=True):
            groups[(round(f, 3), round(b, 2))].append((v, w))
    rows = []
    for (f, b), vw in sorted(groups.items()):
        if len(vw) < min_samples:
            dropped["few_samples"] += len(vw)
            continue
        keep = [True] * len(vw)
        _robust_mean([v for v, _ in vw], keep, z)
        _robust_mean([w for _, w in vw], keep, z)
        dropped["outlier"] += keep.count(False)
        kept = [p for p, k in zip(vw, keep, strict=True) if k]
        v = statistics.fmean(p[0] for p in kept)
        w = statistics.fmean(p[1] for p in kept)
        in_box = F_RANGE_HZ[0] <= f <= F_RANGE_HZ[1] and B_RANGE_DEG[0] <= b <= B_RANGE_DEG[1]
        sane = SANE["v"][0] <= v <= SANE["v"][1] and SANE["omega"][0] <= w <= SANE["omega"][1]
        if not (in_box and sane):
            dropped["out_of_range"] += len(kept)
            continue
        rows.append((f, b, v, w, len(kept)))
    report = {
        "logs": [str(p) for p in paths],
        "intervals": intervals,
        "dropped": dict(dropped),
        "commands": len(rows),
        "samples_used": sum(r[4] for r in rows),
    }
    if len(rows) < MIN_ROWS:
        raise DataError(
            f"{', '.join(map(str, paths))}: {len(rows)} commands with at least {min_samples} "
            f"clean intervals, at least {MIN_ROWS} are needed ({report['dropped']})"
        )
    cols = list(zip(*rows, strict=True))
    t = [torch.tensor(c, dtype=torch.float32) for c in cols[:4]]
    return Trials(*t), report


__all__ = [
    "FORMAT",
    "LogSamples",
    "Session",
    "SessionLog",
    "read_session_log",
    "samples_from_log",
    "trajectory_from_log",
    "trials_from_logs",
]
