"""The deployment runtime (docs/deploy.md): ``shoal deploy --policy DIR --config deploy.yaml``.

One loop, at the decision rate 1/dt::

    latest poses (UDP, shoal.deploy.link) -> poses [1, N, 3] in agent order
      -> the env's own observation code (shoal.env.observations)
      -> the actor (ONNX by default, or the same actor in torch)
      -> (f Hz, b rad) through the motion model (model.cpg_command: the command a CPG plays
         for the action, the one mapping the simulation uses)
      -> clamp to the CPG's box (and an optional slew limit) -> framed commands (serial)

Between decisions the loop sleeps on the sockets until the next deadline (a decision, a
pose turning stale, the feed timeout, a STOP repeat, a keepalive: the current command again,
flagged KEEPALIVE, to each running robot that got no frame for ``keepalive_s``, so its own
watchdog fires only when the radio is dead) and runs the watchdogs:

* a robot whose last good pose is older than ``stale_pose_s`` (0.3 s) or whose pose is
  implausible (outside the pool, faster than the robot can swim; non-finite values never get
  past the decoder) is sent STOP (f = 0), repeated every ``stop_repeat_s`` while it lasts;
* no pose packet accepted for ``feed_loss_s`` (0.5 s): every robot is sent STOP;
* a tracked robot that is not commanded (the evader, for a pursuer team) going stale stops
  every commanded robot: nobody's observation can be built without it;
* the e-stop (a UDP :class:`~shoal.deploy.wire.EStopPacket`, or ``e``/space on the terminal;
  ``c`` clears) sends ESTOP|STOP to every robot and overrides everything until cleared;
* Ctrl-C / SIGTERM (and ``q``) end the session: STOP to every robot, then exit.

Every session writes a log (:mod:`shoal.deploy.session_log`). Times are session seconds:
``(clock - start) * speedup``, so a dry-run played faster than real time keeps every bound
in simulated seconds. Latency figures are wall-clock milliseconds.
"""

from __future__ import annotations

import math
import os
import select
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from shoal.config import to_dict
from shoal.deploy.export import (
    load_exported_actor,
    manifest_scenario,
    onnx_session,
    read_manifest,
    verify_graph,
)
from shoal.deploy.link import (
    SerialCommandLink,
    UdpEStopListener,
    UdpPoseListener,
    radio_capacity_hz,
)
from shoal.deploy.live import LiveView, parse_live
from shoal.deploy.session_log import SessionLog
from shoal.deploy.settings import DeployConfig
from shoal.deploy.wire import Flags, PosePacket
from shoal.env.core import PursuitEnv, Team
from shoal.env.observations import observe
from shoal.robot.spec import PROTOTYPE


def percentiles(values: list[float]) -> dict[str, float | int | None]:
    """{"n", "p50", "p99", "max"} of ``values`` (None when empty)."""
    if not values:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(values)
    return {
        "n": len(values),
        "p50": round(float(np.percentile(a, 50)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "max": round(float(a.max()), 4),
    }


# -- the actor backends ------------------------------------------------------------------------


class OnnxBackend:
    """The exported graph on onnxruntime: obs [1, n, D] float32 -> actions (numpy)."""

    name = "onnx"

    def __init__(self, export_dir: str | Path, manifest: dict[str, Any]) -> None:
        self.session = onnx_session(verify_graph(export_dir, manifest))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """obs [B, n, D] -> actions [B, n] int64 or [B, n, A] float32."""
        return self.session.run(["action"], {"obs": obs})[0]


class TorchBackend:
    """The same actor in torch (actor.pt of the export): its ``mode``."""

    name = "torch"

    def __init__(self, export_dir: str | Path, manifest: dict[str, Any]) -> None:
        self.actor = load_exported_actor(export_dir)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """obs [B, n, D] -> actions [B, n] int64 or [B, n, A] float32."""
        return self.actor.mode(torch.from_numpy(obs)).numpy()


Backend = Callable[[np.ndarray], np.ndarray]
BACKENDS = {"onnx": OnnxBackend, "torch": TorchBackend}


# -- per-robot state ---------------------------------------------------------------------------


@dataclass
class Track:
    """What the runtime knows of one robot: its last good pose (m, m, rad) with its arrival
    time (session s) and tracker time, its state, and the last command sent."""

    id: int
    slot: int
    commanded: bool
    max_speed: float
    pose: tuple[float, float, float] | None = None
    pose_t: float | None = None
    pose_ts: float | None = None
    implausible: str | None = None
    state: str = "waiting"
    last_cmd: tuple[float, float, int] | None = None
    last_cmd_t: float | None = None
    stop_t: float = -math.inf
    first_stop_t: dict[str, float] = field(default_factory=dict)


class StatusBoard:
    """One live line per robot (pose age, last command, state), redrawn in place on a
    terminal at ``rate_hz``; does nothing when ``stream`` is not a TTY."""

    def __init__(self, stream: IO[str], n_lines: int, rate_hz: float = 4.0) -> None:
        self.stream = stream
        self.enabled = stream.isatty()
        self.n = n_lines
        self.period = 1.0 / rate_hz
        self._last = -math.inf
        self._drawn = False

    def draw(self, lines: list[str], wall: float, force: bool = False) -> None:
        """Redraw ``lines`` (at most once per period unless ``force``)."""
        if not self.enabled or (not force and wall - self._last < self.period):
            return
        self._last = wall
        up = f"\x1b[{self.n}A" if self._drawn else ""
        self.stream.write(up + "".join(f"\x1b[2K{line}\n" for line in lines))
        self.stream.flush()
        self._drawn = True


class KeyReader:
    """Single keys from a terminal's stdin (cbreak mode, restored on close); inert when
    stdin is not a TTY. ``e``/space: engage the e-stop, ``c``: clear, ``q``: quit."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdin
        self.fd: int | None = None
        self._saved: Any = None
        try:
            if self.stream.isatty():
                import termios  # noqa: PLC0415  POSIX terminals only
                import tty  # noqa: PLC0415  POSIX terminals only

                self.fd = self.stream.fileno()
                self._saved = termios.tcgetattr(self.fd)
                tty.setcbreak(self.fd)
        except (OSError, ValueError, ImportError):
            self.fd = None

    def keys(self) -> str:
        """The keys typed since the last call (never blocks)."""
        if self.fd is None:
            return ""
        out = ""
        while select.select([self.fd], [], [], 0)[0]:
            chunk = os.read(self.fd, 64)
            if not chunk:
                break
            out += chunk.decode(errors="ignore")
        return out

    def close(self) -> None:
        """Restore the terminal."""
        if self.fd is not None and self._saved is not None:
            import termios  # noqa: PLC0415  POSIX terminals only

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self.fd = None


# -- the runtime ---------------------------------------------------------------------------------


class Runtime:
    """The loop of the module docstring for one policy folder and one :class:`DeployConfig`.

    ``tick()`` runs one iteration (poll, watchdogs, a decision when due) without waiting;
    ``run()`` loops until the session ends (signal, ``q``, capture, ``max_steps``,
    ``duration_s``) and returns the summary, after sending STOP to every robot. Transports,
    backend and clock may be injected (tests); by default they are built from the config.
    """

    def __init__(
        self,
        export_dir: str | Path,
        cfg: DeployConfig,
        *,
        backend: Backend | None = None,
        link: SerialCommandLink | None = None,
        poses: UdpPoseListener | None = None,
        estop: UdpEStopListener | None = None,
        clock: Callable[[], float] = time.monotonic,
        log_path: str | Path | None = None,
        status_stream: IO[str] | None = None,
        keys: KeyReader | None = None,
    ) -> None:
        self.export_dir = Path(export_dir)
        self.manifest = read_manifest(export_dir)
        self.cfg = cfg
        self.scenario = manifest_scenario(self.manifest)
        env = PursuitEnv(self.scenario, num_envs=1)
        self.team: Team = env.team(self.manifest["team"]["name"])
        self.team.prepare_commands()  # not on the first decision: its pose would wait
        self.n_agents = env.n_agents
        if len(cfg.robots) != self.n_agents:
            raise ValueError(
                f"robots: {len(cfg.robots)} ids for a scenario of {self.n_agents} robots "
                f"({self.scenario.n_pursuers} pursuers and the evader): give each its id"
            )
        self.dt = cfg.decision_dt_s or float(self.manifest["dt_s"])
        cfg.check_link_rate(self.dt)
        self.pool = cfg.pool or tuple(self.scenario.pool)
        self._clock = clock
        self.t0 = clock()
        factors = env.limits.speed_factor.tolist()
        team_slots = range(self.team.first, self.team.first + self.team.n_agents)
        top = cfg.max_speed_m_s
        self.tracks: dict[int, Track] = {}
        for rid, slot in sorted(cfg.robots.items(), key=lambda kv: kv[1]):
            speed = (
                top if top is not None else PROTOTYPE.max_speed * factors[slot] * cfg.speed_margin
            )
            self.tracks[rid] = Track(rid, slot, slot in team_slots, speed)
        self.by_slot = sorted(self.tracks.values(), key=lambda t: t.slot)
        self.commanded = [t for t in self.by_slot if t.commanded]
        ids = set(self.tracks)
        self.keys = keys
        self.link: Any = None  # set by _open; None where opening stopped before it
        self.poses: Any = None
        self.estop_rx: UdpEStopListener | None = None
        self.live: LiveView | None = None
        self._released = False
        try:
            self._open(export_dir, cfg, backend, link, poses, estop, log_path, status_stream, ids)
        except BaseException:  # a port in use, a device missing, a log that exists
            self._release()  # what was opened, the terminal's mode included
            raise

    def _open(
        self,
        export_dir: str | Path,
        cfg: DeployConfig,
        backend: Backend | None,
        link: SerialCommandLink | None,
        poses: UdpPoseListener | None,
        estop: UdpEStopListener | None,
        log_path: str | Path | None,
        status_stream: IO[str] | None,
        ids: set[int],
    ) -> None:
        """The backend, the transports, the live view and the session log (``__init__``)."""
        self.backend = backend or BACKENDS[cfg.backend](export_dir, self.manifest)
        self.link = link or SerialCommandLink(
            cfg.serial,
            baudrate=cfg.baudrate,
            rate_hz=cfg.link_rate_hz * cfg.speedup,
            burst=cfg.link_burst,
            # the radio's capacity (80 % of what the baud rate carries) in session time, as
            # every other rate: a sped-up dry run keeps the real link's headroom
            link_rate_hz=radio_capacity_hz(cfg.baudrate) * cfg.speedup,
            # one decision's frames to every commanded robot at once, and the spare a safety
            # frame may take (the link's default of 4 would drop a fourth robot's command)
            link_burst=max(4.0, len(self.commanded) + 2.0),
            clock=self._clock,  # the link's rate budget runs on the runtime's own clock
        )
        self.poses = poses or UdpPoseListener(cfg.pose_port, cfg.pose_host, known_ids=ids)
        self.estop_rx = estop
        if estop is None and cfg.estop:
            self.estop_rx = UdpEStopListener(cfg.estop_port, cfg.estop_host)
        self.status = StatusBoard(status_stream or sys.stdout, len(self.tracks))
        self.status.enabled = self.status.enabled and cfg.status
        self.estop = False
        self.last_packet_t: float | None = None
        self.next_decision: float | None = None
        self.steps = 0
        self.captured = False
        self.ended_by: str | None = None
        self.stop_requested: str | None = None
        self.latency_ms: list[float] = []
        self.pose_age_ms: list[float] = []
        self.events: Counter[str] = Counter()
        self.pose_packets = 0
        self.old_captures = 0  # robot poses older than the one held, skipped
        path = log_path or cfg.log or Path("sessions") / time.strftime("deploy-%Y%m%d-%H%M%S.jsonl")
        if cfg.live is not None:
            pool = tuple(cfg.pool) if cfg.pool is not None else tuple(self.scenario.pool)
            self.live = LiveView(*parse_live(cfg.live), pool=pool)
        mirror = self.live.publish if self.live is not None else None
        self.log = SessionLog(path, self._header(), mirror=mirror)

    def _release(self) -> None:
        """Close the live view, the transports and the key reader, once (any not opened is
        skipped), restoring the terminal."""
        if self._released:
            return
        self._released = True
        for what in (self.live, self.link, self.poses, self.estop_rx, self.keys):
            if what is not None:
                what.close()

    # -- time and logging ----------------------------------------------------------------------

    def now(self) -> float:
        """Session seconds since the start (scaled by the speedup)."""
        return (self._clock() - self.t0) * self.cfg.speedup

    def _header(self) -> dict[str, Any]:
        lim = PursuitEnv(self.scenario, num_envs=1).limits
        return {
            "role": "deploy",
            "policy": str(self.export_dir),
            "team": self.team.name,
            "backend": self.cfg.backend,
            "scenario": to_dict(self.scenario),
            "robots": {str(k): v for k, v in self.cfg.robots.items()},
            "commanded": [t.id for t in self.commanded],
            "n_pursuers": self.scenario.n_pursuers,
            "pool": list(self.pool),
            "capture_radius": self.scenario.capture_radius,
            "dt": self.dt,
            "speedup": self.cfg.speedup,
            "factors": {
                str(k): [float(lim.speed_factor[k]), float(lim.yaw_factor[k])]
                for k in range(self.n_agents)
            },
            "config": to_dict(self.cfg),
        }

    def _event(self, what: str, robot: int | None = None, **detail: Any) -> None:
        self.events[what] += 1
        self.log.write("event", self.now(), what=what, robot=robot, **detail)

    # -- inputs --------------------------------------------------------------------------------

    def poll(self) -> None:
        """Drain the pose and e-stop sockets and the terminal's keys."""
        for packet in self.poses.poll():
            self._on_poses(packet)
        if self.estop_rx is not None:
            for p in self.estop_rx.poll():
                self.set_estop(p.engage, "udp")
        if self.keys is not None:
            for key in self.keys.keys():
                if key in "e ":
                    self.set_estop(True, "key")
                elif key == "c":
                    self.set_estop(False, "key")
                elif key == "q":
                    self.stop_requested = "quit key"

    def set_estop(self, engage: bool, source: str) -> None:
        """Engage or clear the emergency stop (logged on a change)."""
        if engage != self.estop:
            self.estop = engage
            self._event("estop" if engage else "clear", source=source)
            self.watchdog()

    def _on_poses(self, packet: PosePacket) -> None:
        now = self.now()
        self.last_packet_t = now
        self.pose_packets += 1
        rows = []
        hw, hh = (0.5 * p + self.cfg.pool_margin_m for p in self.pool)
        for r in packet.robots:
            rows.append([r.id, r.x, r.y, r.heading, r.quality])
            track = self.tracks[r.id]  # the decoder refused unknown ids
            if r.quality == 0:
                continue  # no fix this frame: the pose ages
            why = None
            if not (math.isfinite(r.x) and math.isfinite(r.y) and math.isfinite(r.heading)):
                why = "non-finite"
            elif abs(r.x) > hw or abs(r.y) > hh:
                why = f"outside the pool ({r.x:.2f}, {r.y:.2f}) m"
            elif (
                track.pose_ts is not None
                and -10 * self.cfg.feed_loss_s < packet.t_s - track.pose_ts < 0
            ):
                # captured before the pose held: a datagram delayed past newer ones, or one
                # from before a tracker restart that the sequence numbers let through. It
                # tells nothing new: skipped and counted (a jump further back is a restarted
                # tracker's new time base, and is followed)
                self.old_captures += 1
                continue
            elif track.pose is not None and track.pose_t is not None:
                span = now - track.pose_t
                if (
                    track.pose_ts is not None
                    and 0 < packet.t_s - track.pose_ts < 10 * self.cfg.feed_loss_s
                ):
                    span = packet.t_s - track.pose_ts  # the tracker's capture times
                dist = math.hypot(r.x - track.pose[0], r.y - track.pose[1])
                speed = dist / max(span, self.cfg.speed_window_s)
                if speed > track.max_speed:
                    why = f"speed {speed:.2f} m/s > {track.max_speed:.2f} m/s"
            if why is not None:
                if track.implausible is None:
                    self._event("implausible", r.id, detail=why)
                track.implausible = why
                continue
            track.pose = (r.x, r.y, r.heading)
            track.pose_t, track.pose_ts, track.implausible = now, packet.t_s, None
        self.log.write("pose", now, seq=packet.seq, t_s=packet.t_s, robots=rows)

    # -- watchdogs and frames --------------------------------------------------------------------

    def _state(self, track: Track, now: float) -> str:
        if self.estop:
            return "estop"
        if self.last_packet_t is not None and now - self.last_packet_t > self.cfg.feed_loss_s:
            return "feed_lost"
        if track.pose_t is None:
            return "waiting"
        if track.implausible is not None:
            return "implausible"
        if now - track.pose_t > self.cfg.stale_pose_s:
            return "stale"
        return "ok"

    def watchdog(self) -> None:
        """Update every robot's state; STOP (ESTOP while engaged) to each commanded robot
        that is not ok, at once on a change and then every ``stop_repeat_s``."""
        now = self.now()
        raw = {t.id: self._state(t, now) for t in self.by_slot}
        target_lost = any(not t.commanded and raw[t.id] != "ok" for t in self.by_slot)
        # a decision due now sends every robot a frame: a keepalive first would spend the
        # link's budget of this instant and drop the decision's frames
        deciding = self.next_decision is not None and now >= self.next_decision
        for t in self.by_slot:
            new = raw[t.id]
            if t.commanded and new == "ok" and target_lost:
                new = "target_lost"
            if new != t.state:
                self._event("state", t.id, old=t.state, new=new)
                t.state = new
                if new != "ok":
                    t.stop_t = -math.inf  # stop at once
            if t.commanded and new != "ok" and now - t.stop_t >= self.cfg.stop_repeat_s:
                self._stop(t, now)
            elif (
                t.commanded
                and new == "ok"
                and not deciding
                and t.last_cmd is not None
                and t.last_cmd[2] & (Flags.STOP | Flags.ESTOP) == 0
                and now - t.last_cmd_t >= self.cfg.keepalive_s
            ):
                # the link's liveness: the current command again, so the robot's watchdog
                # (ROBOT_WATCHDOG_S) only ever fires when the radio is dead
                self._send(t, t.last_cmd[0], t.last_cmd[1], Flags.KEEPALIVE, now)

    def _stop(self, t: Track, now: float) -> None:
        """One STOP frame (ESTOP too while engaged); a dropped one is retried at the next
        repeat."""
        flags = Flags.STOP | (Flags.ESTOP if self.estop else Flags.NONE)
        self._send(t, 0.0, 0.0, flags, now)
        t.stop_t = now
        t.first_stop_t.setdefault(t.state, now)

    def _send(self, t: Track, f: float, b: float, flags: Flags, now: float) -> Any:
        frame = self.link.send(t.id, f, b, flags=flags)
        if frame is None:
            reason = getattr(self.link, "last_drop", None) or "?"  # this frame's reason
            self.log.write("dropped", now, id=t.id, f=f, b=b, flags=int(flags), reason=reason)
            return None
        t.last_cmd, t.last_cmd_t = (frame.f_hz, frame.b_rad, int(flags)), now
        self.log.write(
            "frame", now, id=t.id, seq=frame.seq, f=frame.f_hz, b=frame.b_rad, flags=int(flags)
        )
        return frame

    # -- decisions --------------------------------------------------------------------------------

    def pose_tensor(self) -> torch.Tensor:
        """The last good poses [1, N, 3] in agent order (every robot must have one)."""
        return torch.tensor([[t.pose for t in self.by_slot]], dtype=torch.float32)

    def commands(self, pose: torch.Tensor) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
        """(actions, f Hz [n], b rad [n]) of the team for poses [1, N, 3]: observation code,
        actor, ``model.cpg_command``, clamped to the CPG's box."""
        obs = observe(self.scenario, pose)[self.team.name]
        actions = self.backend(obs.numpy())
        a = torch.as_tensor(actions[0])
        f, b = self.team.commands(a)
        lo, hi = self.cfg.f_range_hz
        return actions, f.clamp(lo, hi), b.clamp(-self.cfg.b_max_rad, self.cfg.b_max_rad)

    def _captured(self, pose: torch.Tensor) -> bool:
        P = self.scenario.n_pursuers
        d = (pose[0, :P, :2] - pose[0, P:, :2]).norm(dim=-1)
        return bool((d <= self.scenario.capture_radius).any())

    def decide(self) -> None:
        """One decision: the team's commands from the latest poses, sent to each ok robot."""
        start = self._clock()
        self.poll()  # the freshest poses
        self.watchdog()
        now = self.now()
        if any(t.pose is None for t in self.by_slot) or self.estop:
            return
        pose = self.pose_tensor()
        if self.cfg.stop_on_capture and self._captured(pose):
            self.captured = True
            self._event("captured", step=self.steps)
            self.stop_requested = "captured"
            return
        actions, f, b = self.commands(pose)
        sent = []
        for k, t in enumerate(self.commanded):
            if t.state != "ok":
                continue
            fk, bk = float(f[k]), float(b[k])
            if t.last_cmd is not None and t.last_cmd[2] & (Flags.STOP | Flags.ESTOP) == 0:
                # from the running command (a decision's or its keepalive); after a STOP free
                if self.cfg.max_df_hz is not None:
                    fk = min(
                        max(fk, t.last_cmd[0] - self.cfg.max_df_hz),
                        t.last_cmd[0] + self.cfg.max_df_hz,
                    )
                if self.cfg.max_db_rad is not None:
                    bk = min(
                        max(bk, t.last_cmd[1] - self.cfg.max_db_rad),
                        t.last_cmd[1] + self.cfg.max_db_rad,
                    )
            frame = self._send(t, fk, bk, Flags.NONE, now)
            if frame is not None:
                sent.append([t.id, frame.f_hz, frame.b_rad, 0])
        latency = (self._clock() - start) * 1e3
        newest = max(t.pose_t for t in self.by_slot if t.pose_t is not None)
        age = (now - newest) * 1e3
        self.latency_ms.append(latency)
        self.pose_age_ms.append(age)
        self.log.write(
            "decision",
            now,
            step=self.steps,
            poses=pose[0].tolist(),
            actions=actions[0].tolist(),
            commands=sent,
            latency_ms=round(latency, 4),
            pose_age_ms=round(age, 3),
        )
        self.steps += 1
        if self.cfg.max_steps is not None and self.steps >= self.cfg.max_steps:
            self.stop_requested = "max_steps"

    def tick(self) -> None:
        """One iteration: poll, watchdogs, a decision when due (the schedule starts with the
        first complete set of poses)."""
        self.poll()
        self.watchdog()
        now = self.now()
        if self.next_decision is None and all(t.pose is not None for t in self.by_slot):
            self.next_decision = now
        if self.next_decision is not None and now >= self.next_decision:
            self.decide()
            missed = math.floor((self.now() - self.next_decision) / self.dt)
            self.next_decision += self.dt * (1 + max(0, missed))
        self._draw()

    def next_deadline(self) -> float:
        """Session time of the next thing due: a decision, a pose turning stale, the feed
        timeout, a STOP repeat, a keepalive."""
        now = self.now()
        due = [now + 0.25]
        if self.next_decision is not None:
            due.append(self.next_decision)
        if self.last_packet_t is not None:
            due.append(self.last_packet_t + self.cfg.feed_loss_s + 1e-4)
        for t in self.by_slot:
            if t.pose_t is not None and t.state == "ok":
                due.append(t.pose_t + self.cfg.stale_pose_s + 1e-4)
            if t.commanded and t.state != "ok":
                due.append(t.stop_t + self.cfg.stop_repeat_s)
            elif t.commanded and t.last_cmd_t is not None:
                due.append(t.last_cmd_t + self.cfg.keepalive_s)
        return min(due)

    def wait(self) -> None:
        """Sleep until the next deadline or a datagram / key arrives."""
        wall = max(0.0, (self.next_deadline() - self.now()) / self.cfg.speedup)
        fds = [self.poses.fileno()]
        if self.estop_rx is not None:
            fds.append(self.estop_rx.fileno())
        if self.keys is not None and self.keys.fd is not None:
            fds.append(self.keys.fd)
        select.select(fds, [], [], min(wall, 0.25))

    def stop_all(self, why: str) -> None:
        """STOP to every commanded robot, twice (a frame lost on the radio costs nothing)."""
        for attempt in range(2):
            now = self.now()
            for t in self.commanded:
                self._stop(t, now)
            if attempt == 0:
                time.sleep(0.01)
        self._event("stop_all", why=why)

    def _request_stop(self, signum: int, frame: Any) -> None:
        self.stop_requested = signal.Signals(signum).name

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Loop until the session ends; STOP to every robot; the summary (also the log's
        footer). ``duration_s`` bounds the session in session seconds."""
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            handlers = {
                s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)
            }
        try:  # the handlers stay until the robots are stopped and the footer written
            try:
                while self.stop_requested is None:
                    self.tick()
                    if duration_s is not None and self.now() >= duration_s:
                        self.stop_requested = "duration"
                        break
                    if self.stop_requested is None:
                        self.wait()
            except BaseException as exc:  # the policy, the ONNX session, a socket: stop first
                try:
                    self._event("error", detail=f"{type(exc).__name__}: {exc}")
                finally:
                    self.close(f"error ({type(exc).__name__})")
                raise
            return self.close(self.stop_requested or "stopped")
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)

    def summary(self) -> dict[str, Any]:
        """The session's counters."""
        return {
            "ended_by": self.ended_by,
            "steps": self.steps,
            "captured": self.captured,
            "frames_sent": self.link.sent,
            "frames_dropped": dict(self.link.dropped),
            "pose_packets": self.pose_packets,
            "pose_datagrams": self.poses.datagrams,
            "pose_rejected": dict(self.poses.rejected),
            "pose_old_captures": self.old_captures,
            "estop_rejected": dict(self.estop_rx.rejected) if self.estop_rx else {},
            "events": dict(self.events),
            "latency_ms": percentiles(self.latency_ms),
            "pose_age_ms": percentiles(self.pose_age_ms),
            "robots": [
                {"id": t.id, "slot": t.slot, "commanded": t.commanded, "state": t.state}
                for t in self.by_slot
            ],
        }

    def close(self, why: str = "closed") -> dict[str, Any]:
        """Stop every robot, write the footer, close the transports; the summary."""
        if self.ended_by is None:
            self.ended_by = why
            try:
                self.stop_all(why)
            finally:
                summary = self.summary()
                try:
                    self.log.write("footer", self.now(), **summary)
                    self.log.close()
                finally:
                    self._release()
                    self._draw(force=True)
            return summary
        return self.summary()

    def _draw(self, force: bool = False) -> None:
        if not self.status.enabled:
            return
        now = self.now()
        lines = []
        for t in self.by_slot:
            age = "   -  " if t.pose_t is None else f"{now - t.pose_t:5.2f}s"
            cmd = (
                "-"
                if t.last_cmd is None
                else f"f {t.last_cmd[0]:.2f} Hz b {t.last_cmd[1]:+.2f} rad"
            )
            role = "cmd" if t.commanded else "trk"
            lines.append(f"robot {t.id:3d} [{role}] {t.state:<11} pose age {age}  last {cmd}")
        self.status.draw(lines, self._clock(), force)


def deploy(
    export_dir: str | Path, cfg: DeployConfig, *, duration_s: float | None = None
) -> dict[str, Any]:
    """Run a deploy session (the ``shoal deploy`` command): the summary when it ends."""
    keys = KeyReader()
    try:
        runtime = Runtime(export_dir, cfg, keys=keys)
    except BaseException:
        keys.close()  # the terminal back to its mode (the runtime's own failures close it too)
        raise
    return runtime.run(duration_s)


__all__ = [
    "BACKENDS",
    "KeyReader",
    "OnnxBackend",
    "Runtime",
    "StatusBoard",
    "TorchBackend",
    "Track",
    "deploy",
    "percentiles",
]
