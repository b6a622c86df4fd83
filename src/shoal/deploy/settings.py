"""The deployment runtime's settings: a typed record read from ``deploy.yaml`` (docs/deploy.md).

Like every config of the project (:mod:`shoal.config`): plain YAML read with the safe loader,
unknown keys fail naming the allowed ones, numbers are checked once against their ranges, and
every error names the key and the file. Times are seconds, in the session's scaled time when a
``speedup`` is set (see :class:`DeployConfig`).

Example (docs/deploy.md has the full table)::

    robots: {1: 0, 2: 1, 3: 2, 4: 3}   # tracker/radio id -> env agent slot (pursuers, evader)
    serial: /dev/ttyUSB0
    pose_port: 9870
    estop_port: 9871
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from shoal.config import (
    NON_NEGATIVE,
    POSITIVE,
    ConfigError,
    Range,
    Record,
    deep_merge,
    from_dict,
    load_yaml,
    nest,
)
from shoal.deploy.wire import KEEPALIVE_S, ROBOT_WATCHDOG_S
from shoal.robot.dynamics import B_RANGE_DEG, F_RANGE_HZ

PORT = Range(0, 65535)


@dataclass(frozen=True)
class DeployConfig(Record):
    """Everything the runtime needs besides the policy folder.

    robots: tracker/radio robot id (0..255) -> env agent slot (0..P-1 the pursuers, P the
        evader, the env's agent order). Every agent of the scenario needs an id: the
        observation of one robot is built from every robot's pose. Only the policy's team is
        commanded; the others are tracked.
    pose_host / pose_port: where the tracker's pose datagrams arrive (bound to 127.0.0.1
        unless told otherwise). estop_host / estop_port: the e-stop button's datagrams
        (port 0 picks a free port; ``estop: false`` turns the UDP e-stop off).
    serial: the radio's serial port (a device path or a pyserial URL: ``loop://``,
        ``socket://host:port``); baudrate.
    decision_dt_s: decision period (None: the policy's dt, the rate it was trained at).
    stale_pose_s: a robot whose last good pose is older stops (f = 0, STOP).
    feed_loss_s: no pose packet accepted for this long stops every robot.
    pool_margin_m: a pose farther than this outside the pool is implausible.
    pool: (width, height) m of the pool, centred at the origin (None: the policy's scenario).
    max_speed_m_s: fastest plausible robot speed (None: the robot spec's top speed x the
        fastest agent's speed factor x ``speed_margin``); speeds are measured over at least
        ``speed_window_s`` so tracker jitter over a few ms is not read as speed.
    stop_repeat_s: while a robot is stopped its STOP frame is repeated at this period (a lost
        frame costs one period, not a decision step).
    keepalive_s: a running robot that got no frame for this long gets its current command
        again, flagged KEEPALIVE (resets its watchdog, changes nothing else); below the
        robots' own watchdog (``ROBOT_WATCHDOG_S``, 0.4 s), so a dead radio stops them
        within it (docs/wire.md).
    link_rate_hz / link_burst: per-robot frame budget of the serial link (normal frames).
    f_range_hz / b_max_rad: the CPG's command box: every command is clamped into it.
    max_df_hz / max_db_rad: optional slew limits per decision step (None: off, so the
        runtime plays exactly what the policy asks, as in simulation).
    backend: ``onnx`` (onnxruntime, default) or ``torch`` (the same actor in torch).
    stop_on_capture: end the session (STOP to every robot) when the tracked poses show a
        capture; max_steps: end after this many decisions (None: run until stopped).
    speedup: run the session this many times faster than real time (the dry-run's virtual
        robots only): every duration above is in scaled seconds, i.e. divided by speedup on
        the wall clock, and so are the link's rates multiplied.
    status: draw the live status lines (only ever on a terminal).
    log: the session log (JSON lines, or MCAP for a ``.mcap`` path; None:
        ``sessions/deploy-<time>.jsonl``).
    live: a live view of the session for Foxglove (``PORT`` or ``HOST:PORT``, the host
        127.0.0.1 unless given; None: off), :mod:`shoal.deploy.live`.
    """

    robots: dict[int, int] = field(default_factory=dict)
    pose_host: str = "127.0.0.1"
    pose_port: int = 9870
    estop: bool = True
    estop_host: str = "127.0.0.1"
    estop_port: int = 9871
    serial: str = ""
    baudrate: int = 115200
    decision_dt_s: float | None = None
    stale_pose_s: float = 0.3
    feed_loss_s: float = 0.5
    pool: tuple[float, float] | None = None
    pool_margin_m: float = 0.1
    max_speed_m_s: float | None = None
    speed_margin: float = 2.0
    speed_window_s: float = 0.05
    stop_repeat_s: float = 0.1
    keepalive_s: float = KEEPALIVE_S
    link_rate_hz: float = 20.0
    link_burst: float = 2.0
    f_range_hz: tuple[float, float] = F_RANGE_HZ
    b_max_rad: float = math.radians(B_RANGE_DEG[1])
    max_df_hz: float | None = None
    max_db_rad: float | None = None
    backend: Literal["onnx", "torch"] = "onnx"
    stop_on_capture: bool = True
    max_steps: int | None = None
    speedup: float = 1.0
    status: bool = True
    log: str | None = None
    live: str | None = None

    RANGES: ClassVar[dict[str, Range]] = {
        "pose_port": PORT,
        "estop_port": PORT,
        "baudrate": Range(300, 10_000_000),
        "decision_dt_s": POSITIVE,
        "stale_pose_s": POSITIVE,
        "feed_loss_s": POSITIVE,
        "pool": POSITIVE,
        "pool_margin_m": NON_NEGATIVE,
        "max_speed_m_s": POSITIVE,
        "speed_margin": Range(1.0),
        "speed_window_s": POSITIVE,
        "stop_repeat_s": POSITIVE,
        "keepalive_s": POSITIVE,
        "link_rate_hz": POSITIVE,
        "link_burst": Range(1.0),
        "f_range_hz": NON_NEGATIVE,
        "b_max_rad": NON_NEGATIVE,
        "max_df_hz": POSITIVE,
        "max_db_rad": POSITIVE,
        "max_steps": Range(1),
        # never slower than real time: the robots' own watchdog runs on the wall clock, and a
        # slowed session would stretch every stop bound past it
        "speedup": Range(1.0, 1000.0),
    }

    def __post_init__(self) -> None:
        super().__post_init__()
        ids = [int(k) for k in self.robots]
        slots = [int(v) for v in self.robots.values()]
        if not ids:
            raise ValueError("robots: give every robot id and its agent slot, e.g. {1: 0, 2: 1}")
        bad = [i for i in ids if not 0 <= i <= 255]
        if bad:
            raise ValueError(f"robots: id {bad[0]} is outside 0..255 (one byte on the wire)")
        if sorted(slots) != list(range(len(slots))):
            raise ValueError(
                f"robots: the slots {sorted(slots)} must be 0..{len(slots) - 1}, each once "
                "(pursuers first, then the evader)"
            )
        if not self.serial:
            raise ValueError("serial: the radio's serial port is required (a path or URL)")
        if self.keepalive_s >= ROBOT_WATCHDOG_S:
            raise ValueError(
                f"keepalive_s: {self.keepalive_s} must be below the robots' watchdog "
                f"({ROBOT_WATCHDOG_S} s), or a healthy link would stop them"
            )
        if self.live is not None:
            from shoal.deploy.live import parse_live  # noqa: PLC0415 - imports no extra

            parse_live(self.live)
        lo, hi = self.f_range_hz
        if not lo < hi:
            raise ValueError(f"f_range_hz: expected (low, high) with low < high, got {lo, hi}")
        if lo < F_RANGE_HZ[0] or hi > F_RANGE_HZ[1]:
            raise ValueError(
                f"f_range_hz: {lo, hi} reaches outside the CPG's range {F_RANGE_HZ} Hz; the "
                "clamp may narrow it, not widen it"
            )
        b_top = math.radians(B_RANGE_DEG[1])
        if self.b_max_rad > b_top + 1e-9:
            raise ValueError(
                f"b_max_rad: {self.b_max_rad} is beyond the CPG's offset range "
                f"({b_top:.4f} rad, {B_RANGE_DEG[1]} deg); the clamp may narrow it, not widen it"
            )
        if self.estop and self.estop_port != 0 and self.estop_port == self.pose_port:
            raise ValueError(
                f"estop_port: {self.estop_port} is the pose port too; give the e-stop its own"
            )

    def check_link_rate(self, dt: float) -> None:
        """ValueError when ``link_rate_hz`` cannot carry a robot's frames: a decision every
        ``dt`` s and, between decisions, a keepalive every ``keepalive_s`` (rate-limited
        keepalives would let the robots' own watchdog stop them on a healthy link)."""
        need = 1.0 / self.keepalive_s + 1.0 / dt
        if self.link_rate_hz < need:
            raise ValueError(
                f"link_rate_hz: {self.link_rate_hz} frames/s per robot cannot carry a decision "
                f"every {dt} s and a keepalive every {self.keepalive_s} s; give at least "
                f"{need:.1f}"
            )

    def scaled(self, seconds: float) -> float:
        """A duration in session seconds on the wall clock (divided by ``speedup``)."""
        return seconds / self.speedup

    def slot_ids(self) -> list[int]:
        """Robot ids in agent-slot order."""
        return [rid for rid, _ in sorted(self.robots.items(), key=lambda kv: kv[1])]


def load_deploy_config(
    path: str | Path | None, overrides: dict[str, Any] | None = None
) -> DeployConfig:
    """The DeployConfig of a YAML file (or of the overrides alone when path is None)."""
    data: dict[str, Any] = load_yaml(path) if path is not None else {}
    source = str(path) if path is not None else "<deploy overrides>"
    if overrides:
        data = deep_merge(data, nest(overrides))
        source = f"{source} (with overrides)"
    robots = data.get("robots")
    if isinstance(robots, dict):
        try:
            data["robots"] = {int(k): int(v) for k, v in robots.items()}
        except (TypeError, ValueError):
            raise ConfigError(
                f"{source}: robots: expected a mapping of integer ids to integer slots, got "
                f"{robots!r}"
            ) from None
    return from_dict(DeployConfig, data, source)


__all__ = ["DeployConfig", "load_deploy_config"]
