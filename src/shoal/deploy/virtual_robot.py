"""Virtual robots (docs/deploy.md): the data-driven model behind the runtime's own wire formats.

``shoal virtual-robot --robots N --serial PORT --poses udp://127.0.0.1:PORT`` simulates the
pool: N robotic sharks moved by :class:`shoal.robot.motion.DataDrivenModel` (F_s, the robots'
speed and yaw factors, and its Gaussian noise), reading command frames from a serial port as
the robots' radio would, and publishing their poses over UDP as the overhead tracker would.
It also plays the team the runtime does not command (the evader: a scripted one such as
``flee``, through :func:`shoal.make.resolve_policy`), so that an episode can be played.

Motion. Each robot follows its latest command: on every accepted frame its motion restarts
from where it is, at the command's F_s velocities with a fresh noise draw (one draw per
decision step, as in the env), integrated with the model's midpoint rule
(:func:`shoal.robot.motion.unicycle`) over the time since (with ``lag_s`` > 0 the new velocities
are reached through a first-order lag of that time constant, as a real fish settles into a
new beat, from the velocities it had); a command held for 1.2 steps
without a new one renews (new noise), as the env's next step would. STOP/ESTOP frames, or
no valid frame for ``robot_timeout_s`` (the robot's own watchdog), halt the robot where it
is; a KEEPALIVE frame (the runtime's repeat of the current command) only feeds that
watchdog (``ROBOT_WATCHDOG_S``, 0.4 s). Poses are clamped to the pool.

Episode. The first normal command starts the episode. A step ("round") starts when the
runtime's next decision arrives (or 1.2 dt after the last one if none comes): the capture is
judged then, on the poses of that instant (the env's rule: once per decision step), the
world's team decides, and the step counter advances; ``max_steps`` ends it. The capture is
also judged on every pose the virtual tracker publishes (the pool's rule: contact ends it):
the runtime judges capture at its decisions on the latest published poses and then stops its
robots without another decision, so the round that would have judged it never starts (such
episodes used to run on to ``max_steps``). A contact in mid-step counts that step. So a dry
run can count a pass-by between two decisions that the env, judging once per step, misses.
Spawns are
those of ``PursuitEnv.reset(seed)`` for env slot ``episode`` of a batch of ``batch`` (so
episode i of a dry-run starts where episode i of ``shoal eval --seed S --episodes batch``
starts).

Traffic faults (:class:`Faults`): drop, delay and corrupt pose datagrams, corrupt command
bytes; and one scheduled :class:`FaultPlan` (the dry-run's ``--fault``).

Times are session seconds, scaled by ``speedup`` (see :mod:`shoal.deploy.runtime`).
"""

from __future__ import annotations

import errno
import math
import os
import random
import select
import signal
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from shoal.config import ScenarioConfig, to_dict
from shoal.deploy.commands import FAULTS
from shoal.deploy.link import SerialCommandReader, UdpSender
from shoal.deploy.session_log import SessionLog
from shoal.deploy.wire import (
    ROBOT_WATCHDOG_S,
    CommandFrame,
    Flags,
    PosePacket,
    RobotPose,
    encode_poses,
)
from shoal.env.observations import observe
from shoal.make import make_env
from shoal.robot.motion import DataDrivenModel, TrackedTailBeatModel, lagged_unicycle, unicycle

# A command (or a step) held this many decision periods without the next one renews: late
# decisions (jitter) extend the step they follow instead of splitting it.
RENEW_AFTER = 1.2
FaultKind = Literal["none", "feed-loss", "stale-pose", "corrupt-frames", "e-stop", "link-loss"]


@dataclass(frozen=True)
class Faults:
    """Traffic faults, all the time: ``drop`` (probability a pose datagram is not sent),
    ``delay_s`` (pose datagrams sent this late, session s), ``corrupt`` (probability a pose
    datagram has one bit flipped), ``corrupt_commands`` (probability a command frame arriving
    on the serial port is hit by a flipped bit)."""

    drop: float = 0.0
    delay_s: float = 0.0
    corrupt: float = 0.0
    corrupt_commands: float = 0.0


@dataclass(frozen=True)
class FaultPlan:
    """One fault injected a quarter step into step ``at_step`` (session time ``fault_t``):

    * ``feed-loss``: the tracker goes silent (the runtime must stop every robot);
    * ``stale-pose``: one commanded robot (``robot``, default the first) drops out of the
      tracker's packets (the runtime must stop it; the others play on);
    * ``corrupt-frames``: every pose datagram has a flipped bit (the runtime rejects them:
      a feed loss) and a fifth of the command frames reaching the robots are corrupted;
    * ``e-stop``: the operator's e-stop datagram (engage), cleared ``estop_hold_s`` later;
    * ``link-loss``: the radio link dies: no frame reaches the robots, whose own watchdog
      (``robot_timeout_s``) must stop them: the one fault the runtime cannot see.

    The episode ends ``window_s`` after the fault.
    """

    kind: FaultKind = "none"
    at_step: int = 4
    robot: int | None = None
    estop_hold_s: float = 1.0
    window_s: float = 2.0


class PtyPort:
    """The master side of a pseudo-terminal as a non-blocking byte port (``read``/``close``):
    what the robots' radio hears of what the runtime writes to the slave."""

    def __init__(self, master_fd: int, slave_fd: int | None = None) -> None:
        self.fd = master_fd
        self.slave_fd = slave_fd  # kept open: a master whose slave closes reads EIO
        self.timeout = 0.0
        self._closing = threading.Lock()
        os.set_blocking(master_fd, False)

    @staticmethod
    def open() -> tuple[PtyPort, str]:
        """A new pty pair in raw mode: (the master as a port, the slave's device path)."""
        master, slave = os.openpty()
        tty.setraw(slave)
        return PtyPort(master, slave), os.ttyname(slave)

    def read(self, n: int) -> bytes:
        """Up to n bytes waiting now (b"" when none)."""
        try:
            return os.read(self.fd, n)
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:  # no slave open right now
                return b""
            raise

    def fileno(self) -> int:
        """The master's descriptor, for select."""
        return self.fd

    def close(self) -> None:
        """Close both ends, once: a descriptor closed twice could close whatever file another
        thread has opened under the same number since."""
        with self._closing:
            fds, self.fd, self.slave_fd = (self.fd, self.slave_fd), -1, None
        for fd in fds:
            if fd is not None and fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass


def open_serial(spec: str) -> tuple[Any, str | None]:
    """The robots' side of the radio: ``pty`` (a new pair: the port and the slave path to give
    the runtime), ``fd:N`` (an inherited pty master), or a pyserial URL / device path."""
    if spec == "pty":
        return PtyPort.open()
    if spec.startswith("fd:"):
        return PtyPort(int(spec[3:])), None
    return spec, None


class VirtualRobots:
    """The simulated pool of the module docstring; ``tick()`` advances it to now, ``run()``
    loops until the episode ends and returns :meth:`result`."""

    def __init__(
        self,
        scenario: ScenarioConfig,
        robots: dict[int, int],
        poses_to: tuple[str, int],
        serial_port: Any,
        *,
        commanded: str = "pursuer",
        opponent: str = "flee",
        seed: int = 0,
        episode: int = 0,
        batch: int = 1,
        tracker_hz: float = 20.0,
        speedup: float = 1.0,
        robot_timeout_s: float | None = None,
        faults: Faults = Faults(),
        plan: FaultPlan = FaultPlan(),
        estop_to: tuple[str, int] | None = None,
        max_steps: int | None = None,
        linger_s: float = 0.5,
        log_path: str | Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        camera: Callable[[float, torch.Tensor, list[int]], list[RobotPose]] | None = None,
        lag_s: float = 0.0,
        scale: Mapping[int, tuple[float, float]] | None = None,
    ) -> None:
        if not 0 <= episode < batch:
            raise ValueError(f"episode {episode} is not a slot of a batch of {batch}")
        self.scenario = scenario
        self.dt = scenario.dt
        self.N = scenario.n_pursuers + 1
        if sorted(robots.values()) != list(range(self.N)):
            raise ValueError(f"robots: slots {sorted(robots.values())}, expected 0..{self.N - 1}")
        self.ids = [rid for rid, _ in sorted(robots.items(), key=lambda kv: kv[1])]
        self.slot = {rid: s for rid, s in robots.items()}
        opp = "evader" if commanded == "pursuer" else "pursuer"
        kw = {"evader": opponent, "pursuers": None} if opp == "evader" else {"evader": None}
        if opp == "pursuer":
            kw["pursuers"] = opponent
        env = make_env(scenario, num_envs=batch, **kw)
        env.reset(seed=seed)
        self.env = env
        self.limits = env.limits
        self.team = env.team(commanded)
        self.opp_team = env.team(opp)
        self.opp_team.prepare_commands()  # before the episode: the first round would wait
        self.opp_policy = env.policies[opp]
        self.opp_holds = env.holds_position[opp]
        self.commanded = [
            self.ids[k] for k in range(self.team.first, self.team.first + self.team.n_agents)
        ]
        model = env.model
        if isinstance(model, TrackedTailBeatModel):
            model = model.robot  # the data-driven fish the tracked model drives
        self.model = (
            model
            if isinstance(model, DataDrivenModel)
            else DataDrivenModel(  # a tail-beat scenario's fish: its own F_s, if it names one
                dt=self.dt,
                sigma_v=scenario.robots.sigma_v,
                sigma_omega=scenario.robots.sigma_omega,
                forward=getattr(model, "forward", None),
            )
        )
        self.gen = torch.Generator().manual_seed(seed * 1_000_003 + episode)
        self.rng = random.Random(seed * 7_919 + episode)
        self.half = (0.5 * scenario.pool[0], 0.5 * scenario.pool[1])
        self.spawn = env.pose[episode].clone()
        self.start = self.spawn.clone()  # [N, 3] where each robot's motion started
        self.t_start = torch.zeros(self.N, dtype=torch.float64)
        self.v = torch.zeros(self.N)
        self.w = torch.zeros(self.N)
        # command-response lag: a new command's (v, omega) is approached from the robot's
        # current ones with this first-order time constant (s; 0: at once, the env's rule)
        if not (math.isfinite(lag_s) and lag_s >= 0):
            raise ValueError(f"lag_s must be a number >= 0, got {lag_s}")
        self.lag_s = float(lag_s)
        # each robot's true (speed, turn) multipliers on its F_s velocities, on top of the
        # factors the scenario (and the header's "factors") state: what a pool robot that is
        # a little off the model looks like, for checking an identification against a truth
        self.scale = {int(k): (float(v[0]), float(v[1])) for k, v in (scale or {}).items()}
        for rid, (sv, sw) in self.scale.items():
            if rid not in robots:
                raise ValueError(f"scale: robot {rid} is not one of {sorted(robots)}")
            if not all(math.isfinite(x) and 0 < x <= 5 for x in (sv, sw)):
                raise ValueError(f"scale: robot {rid}: ({sv}, {sw}), expected numbers in (0, 5]")
        self.scale_v = torch.tensor([self.scale.get(rid, (1.0, 1.0))[0] for rid in self.ids])
        self.scale_w = torch.tensor([self.scale.get(rid, (1.0, 1.0))[1] for rid in self.ids])
        self.v0 = torch.zeros(self.N)  # the velocities each robot's motion started from
        self.w0 = torch.zeros(self.N)
        self.f = torch.zeros(self.N, dtype=torch.float64)
        self.b = torch.zeros(self.N, dtype=torch.float64)
        self.stopped = torch.ones(self.N, dtype=torch.bool)
        self.last_frame_t: dict[int, float] = {}
        self.max_steps = max_steps or scenario.max_steps
        self.speedup = speedup
        self.robot_timeout_s = robot_timeout_s if robot_timeout_s is not None else ROBOT_WATCHDOG_S
        self.faults = faults
        self.plan = plan
        self.tracker_period = 1.0 / tracker_hz
        # what the pose packets carry: the true poses, or what a camera + tracker make of them
        # (camera(t_s, poses [N, 3], wire ids in slot order) -> RobotPose list, e.g.
        # shoal.deploy.vision.CameraTracker); the session log keeps the truth either way
        self.camera = camera
        self.linger_s = linger_s
        self._clock = clock
        self.t0 = clock()
        port, self.serial_path = (
            open_serial(serial_port) if isinstance(serial_port, str) else (serial_port, None)
        )
        self.reader = SerialCommandReader(port, known_ids=set(self.ids))
        self.tx = UdpSender(poses_to[1], poses_to[0])
        self.estop_tx = UdpSender(estop_to[1], estop_to[0]) if estop_to else None
        self.pending: deque[tuple[float, bytes]] = deque()
        self.seq = 0
        self.next_publish = 0.0
        self.round_t: float | None = None
        # the decision record of the round under way, written once every commanded robot has
        # its command of the round (or when the next round starts or the episode ends)
        self._pending: dict[str, Any] | None = None
        self._heard: set[int] = set()
        self.steps = 0
        self.captured = False
        self.done_t: float | None = None
        self.ended_by: str | None = None
        self.fault_t: float | None = None
        self.estop_clear_t: float | None = None
        self.estop_state: str | None = None
        self.resumed_t: float | None = None
        self.stop_record: dict[int, tuple[float, str]] = {}
        self.counts = {"poses_sent": 0, "poses_dropped": 0, "poses_corrupted": 0}
        self.counts.update(commands_corrupted=0, link_bytes_lost=0)
        self.stop_flag = False
        victim = plan.robot if plan.robot is not None else self.commanded[0]
        if plan.kind == "stale-pose" and victim not in self.commanded:
            raise ValueError(f"stale-pose: robot {victim} is not commanded ({self.commanded})")
        self.victim = victim
        self.log = None
        if log_path is not None:
            self.log = SessionLog(
                log_path, self._header(robots, commanded, opponent, seed, episode, batch)
            )

    def _header(
        self,
        robots: dict[int, int],
        commanded: str,
        opponent: str,
        seed: int,
        episode: int,
        batch: int,
    ) -> dict[str, Any]:
        return {
            "role": "virtual-robot",
            "scenario": to_dict(self.scenario),
            "robots": {str(k): v for k, v in robots.items()},
            "commanded": self.commanded,
            "team": commanded,
            "opponent": opponent,
            "seed": seed,
            "episode": episode,
            "batch": batch,
            "n_pursuers": self.scenario.n_pursuers,
            "pool": list(self.scenario.pool),
            "capture_radius": self.scenario.capture_radius,
            "dt": self.dt,
            "speedup": self.speedup,
            "fault": self.plan.kind,
            "lag_s": self.lag_s,
            "scale": {str(k): list(v) for k, v in sorted(self.scale.items())},
            "factors": {
                str(k): [float(self.limits.speed_factor[k]), float(self.limits.yaw_factor[k])]
                for k in range(self.N)
            },
        }

    # -- time and motion -----------------------------------------------------------------------

    def now(self) -> float:
        """Session seconds since the start (scaled by the speedup)."""
        return (self._clock() - self.t0) * self.speedup

    def poses_at(self, t: float) -> torch.Tensor:
        """Every robot's pose [N, 3] at session time t (clamped to the pool)."""
        tau = (t - self.t_start).clamp(min=0.0).float()
        if self.lag_s > 0:
            pose = self._lagged(tau)
        else:
            pose = unicycle(self.start, self.v, self.w, tau)
        pose[:, 0].clamp_(-self.half[0], self.half[0])
        pose[:, 1].clamp_(-self.half[1], self.half[1])
        return pose

    LAG_SUBSTEPS = 32  # midpoint sub-steps of the lagged motion over one interval

    def _lagged(self, tau: torch.Tensor) -> torch.Tensor:
        """Poses [N, 3] after ``tau`` [N] s of motion whose velocities relax from (v0, w0) to
        (v, w) with time constant ``lag_s`` (:func:`shoal.robot.motion.lagged_unicycle`)."""
        pose, _, _ = lagged_unicycle(
            self.start, self.v0, self.w0, self.v, self.w, self.lag_s, tau, self.LAG_SUBSTEPS
        )
        return pose

    def velocities_at(self, t: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Every robot's actual (v m/s, omega rad/s) [N] at session time t."""
        if self.lag_s <= 0:
            return self.v.clone(), self.w.clone()
        tau = (t - self.t_start).clamp(min=0.0).float()
        d = torch.exp(-tau / self.lag_s)
        return self.v + (self.v0 - self.v) * d, self.w + (self.w0 - self.w) * d

    def _restart(self, rows: torch.Tensor, t: float, pose: torch.Tensor | None = None) -> None:
        """Restart the motion of robots ``rows`` [N] bool at time t: from their pose then, at
        their command's F_s velocities with a fresh noise draw (zero when stopped)."""
        pose = self.poses_at(t) if pose is None else pose
        action = self.model.command_to_action(self.f.float(), torch.rad2deg(self.b).float())
        v, w = self.model.noisy_velocities(action, self.limits, self.gen)
        v, w = v * self.scale_v, w * self.scale_w  # the robots' own deviation from F_s
        halt = self.stopped.clone()
        if self.opp_holds:
            halt[self.opp_team.agents] = True
        v, w = v.masked_fill(halt, 0.0), w.masked_fill(halt, 0.0)
        if self.lag_s > 0:  # the new motion starts from the velocities the robot has now
            v_now, w_now = self.velocities_at(t)
            stop = rows & self.stopped  # a halted robot stops at once (no coasting)
            self.v0 = torch.where(rows, v_now.masked_fill(stop, 0.0), self.v0)
            self.w0 = torch.where(rows, w_now.masked_fill(stop, 0.0), self.w0)
        self.start = torch.where(rows[:, None], pose, self.start)
        self.t_start = torch.where(rows, torch.tensor(t, dtype=torch.float64), self.t_start)
        self.v = torch.where(rows, v, self.v)
        self.w = torch.where(rows, w, self.w)

    def _renew(self, now: float) -> None:
        """Robots that held a command for a whole step start their next step (new noise)."""
        while True:
            hold = RENEW_AFTER * self.dt
            due = (~self.stopped) & (now - self.t_start >= hold)
            if not bool(due.any()):
                return
            t_end = float(self.t_start[due].min()) + hold
            rows = due & (self.t_start + hold <= t_end + 1e-9)
            self._restart(rows, t_end)

    # -- inputs ----------------------------------------------------------------------------------

    def _read_commands(self, now: float) -> list[CommandFrame]:
        if self.plan.kind == "link-loss" and self.fault_t is not None and now >= self.fault_t:
            try:  # the radio is dead: bytes go nowhere
                self.counts["link_bytes_lost"] += len(self.reader.port.read(4096))
            except OSError:
                pass
            return []
        p = self.faults.corrupt_commands
        if self.plan.kind == "corrupt-frames" and self.fault_t is not None and now >= self.fault_t:
            p = max(p, 0.2)
        if p <= 0:
            return self.reader.poll()
        try:
            chunk = bytearray(self.reader.port.read(self.reader.max_read))
        except OSError:
            return []
        q = p / 28  # per byte, so a 28-byte frame is hit with probability ~p
        for k in range(len(chunk)):
            if self.rng.random() < q:
                chunk[k] ^= 1 << self.rng.randrange(8)
                self.counts["commands_corrupted"] += 1
        frames = self.reader.splitter.push(bytes(chunk))
        return [f for f in map(self.reader.decoder.feed, frames) if f is not None]

    def _on_frame(self, frame: CommandFrame, now: float) -> None:
        rid = frame.robot_id
        if rid not in self.commanded or self.done_t is not None:
            return
        k = self.slot[rid]
        self.last_frame_t[rid] = now
        if self.log is not None:
            self.log.write(
                "frame",
                now,
                id=rid,
                seq=frame.seq,
                f=frame.f_hz,
                b=frame.b_rad,
                flags=int(frame.flags),
            )
        if frame.stopped:
            if not bool(self.stopped[k]):
                self._halt(k, now, "ESTOP frame" if frame.flags & 2 else "STOP frame")
            return
        if frame.flags & Flags.KEEPALIVE:
            return  # the current command again: the watchdog is fed, nothing else changes
        if self.estop_clear_t is not None and self.resumed_t is None and now >= self.estop_clear_t:
            self.resumed_t = now
        if self.round_t is None or now - self.round_t >= 0.5 * self.dt:
            self._round(now)
            if self.done_t is not None:
                return
        rows = torch.zeros(self.N, dtype=torch.bool)
        rows[k] = True
        self.f[k], self.b[k] = frame.f_hz, frame.b_rad
        self.stopped[k] = False
        self._restart(rows, now)
        self._heard.add(rid)
        if self._pending is not None and self._heard >= set(self.commanded):
            self._write_decision(now)

    def _halt(self, k: int, now: float, why: str) -> None:
        rows = torch.zeros(self.N, dtype=torch.bool)
        rows[k] = True
        pose = self.poses_at(now)
        self.stopped[k] = True
        self._restart(rows, now, pose)
        rid = self.ids[k]
        if self.fault_t is not None and now >= self.fault_t and rid not in self.stop_record:
            self.stop_record[rid] = (now, why)
        if self.log is not None:
            self.log.write("event", now, what="halt", robot=rid, detail=why)

    # -- episode ---------------------------------------------------------------------------------

    def _captured(self, pose: torch.Tensor) -> bool:
        P = self.scenario.n_pursuers
        d = (pose[:P, :2] - pose[P:, :2]).norm(dim=-1)
        return bool((d <= self.scenario.capture_radius).any())

    def _round(self, now: float) -> None:
        """A decision step starts: judge capture, count, let the world's team decide."""
        pose = self.poses_at(now)
        if self.round_t is not None:
            self.steps += 1
            if self._captured(pose):
                return self._end(now, "capture")
            if self.steps >= self.max_steps:
                return self._end(now, "max_steps")
        self._write_decision(now)  # the last round's, if a robot never got its command
        self.round_t = now
        if self.plan.kind != "none" and self.steps == self.plan.at_step and self.fault_t is None:
            self.fault_t = now + 0.25 * self.dt
        obs = self._observe(pose)
        with torch.no_grad():
            action = torch.as_tensor(self.opp_policy(obs[self.opp_team.name]))
        f, b = self.opp_team.commands(action[0])
        sl = self.opp_team.agents
        self.f[sl], self.b[sl] = f, b
        self.stopped[sl] = False
        rows = torch.zeros(self.N, dtype=torch.bool)
        rows[sl] = True
        self._restart(rows, now, pose)
        self._pending = {"step": self.steps, "poses": pose.tolist()}
        self._heard = set()

    def _write_decision(self, now: float) -> None:
        """The pending round's decision record: its poses at the round's start and the
        commands every robot plays in it (the world team's, and the commanded robots' frames
        of the round, which arrive just after the round starts)."""
        if self._pending is None:
            return
        rec, self._pending = self._pending, None
        if self.log is not None:
            commands = [
                [self.ids[k], float(self.f[k]), float(self.b[k]), int(bool(self.stopped[k]))]
                for k in range(self.N)
            ]
            self.log.write("decision", now, step=rec["step"], poses=rec["poses"], commands=commands)

    def _observe(self, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        return observe(self.scenario, pose[None])  # the env's own observation code

    def _end(self, now: float, why: str) -> None:
        self._write_decision(now)
        self.done_t = now
        self.ended_by = why
        self.captured = why == "capture"
        halt = torch.ones(self.N, dtype=torch.bool)
        pose = self.poses_at(now)
        self.stopped[:] = True
        self._restart(halt, now, pose)
        if self.log is not None:
            self.log.write(
                "event",
                now,
                what="captured" if self.captured else "end",
                detail=why,
                step=self.steps,
            )

    # -- outputs ---------------------------------------------------------------------------------

    def _publish(self, now: float) -> None:
        pose = self.poses_at(now)
        if self.done_t is None and self.round_t is not None and self._captured(pose):
            # the tracker shows the contact; the runtime, judging its next decision on these
            # poses, stops its robots instead of deciding, so no round would judge it
            self.steps += 1  # the step in progress
            self._end(now, "capture")
            pose = self.poses_at(now)
        fault = self.plan.kind if self.fault_t is not None and now >= self.fault_t else "none"
        robots = [RobotPose(rid, *map(float, pose[self.slot[rid]])) for rid in self.ids]
        seen = robots if self.camera is None else self.camera(now, pose, list(self.ids))
        packet = PosePacket(seq=self.seq % (1 << 32), t_s=now, robots=tuple(seen))
        self.seq += 1
        if self.log is not None:
            rows = [[r.id, r.x, r.y, r.heading, r.quality] for r in robots]
            self.log.write("pose", now, seq=packet.seq, t_s=now, robots=rows)
        if fault == "feed-loss" or self.rng.random() < self.faults.drop:
            self.counts["poses_dropped"] += 1
            return
        if fault == "stale-pose":
            packet = PosePacket(
                seq=packet.seq, t_s=now, robots=tuple(r for r in seen if r.id != self.victim)
            )
        data = bytearray(encode_poses(packet))
        if fault == "corrupt-frames" or self.rng.random() < self.faults.corrupt:
            k = self.rng.randrange(len(data))
            data[k] ^= 1 << self.rng.randrange(8)
            self.counts["poses_corrupted"] += 1
        self.pending.append((now + self.faults.delay_s, bytes(data)))

    def _flush(self, now: float) -> None:
        while self.pending and self.pending[0][0] <= now:
            self.tx.send(self.pending.popleft()[1])
            self.counts["poses_sent"] += 1

    def _estop(self, now: float) -> None:
        if self.plan.kind != "e-stop" or self.fault_t is None or self.estop_tx is None:
            return
        if self.estop_state is None and now >= self.fault_t:
            self.estop_tx.send_estop(True, now)
            self.estop_state = "engaged"
        elif self.estop_state == "engaged" and now >= self.fault_t + self.plan.estop_hold_s:
            self.estop_tx.send_estop(False, now)
            self.estop_state, self.estop_clear_t = "cleared", now

    def tick(self) -> None:
        """Advance to now: frames in, robots' watchdogs, steps, faults, poses out."""
        now = self.now()
        for frame in self._read_commands(now):
            self._on_frame(frame, now)
        if self.done_t is None:
            for rid in self.commanded:
                k = self.slot[rid]
                last = self.last_frame_t.get(rid)
                if (
                    last is not None
                    and not bool(self.stopped[k])
                    and now - last > self.robot_timeout_s
                ):
                    self._halt(k, now, "robot watchdog")
            self._renew(now)
            if self.round_t is not None and now - self.round_t >= RENEW_AFTER * self.dt:
                self._round(self.round_t + RENEW_AFTER * self.dt)
            if self.fault_t is not None and now >= self.fault_t + self.plan.window_s:
                self._end(now, "fault_window")
        self._estop(now)
        if now >= self.next_publish:
            self._publish(now)
            self.next_publish += self.tracker_period * max(
                1, math.ceil((now - self.next_publish) / self.tracker_period)
            )
        self._flush(now)

    @property
    def finished(self) -> bool:
        """The episode ended and the lingering poses went out."""
        return self.done_t is not None and self.now() >= self.done_t + self.linger_s

    def run(
        self,
        duration_s: float | None = None,
        on_finish: Callable[[dict[str, Any]], None] | None = None,
        hold_s: float = 0.0,
    ) -> dict[str, Any]:
        """Loop until the episode ends (or SIGTERM / SIGINT, or ``duration_s`` session s).

        ``on_finish(result)`` is called as soon as the episode is over; the robots then keep
        hearing the radio (the runtime's last STOP frames) for ``hold_s`` wall seconds or
        until a signal, before the port closes."""
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            handlers = {
                s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)
            }
        port = self.reader.port
        fds = [port.fileno()] if hasattr(port, "fileno") else []
        try:
            while not self.finished and not self.stop_flag:
                self.tick()
                if duration_s is not None and self.now() >= duration_s:
                    if self.done_t is None:
                        self._end(self.now(), "duration")
                    break
                wait = min(self.next_publish - self.now(), 0.01 * self.speedup) / self.speedup
                select.select(fds, [], [], max(0.0, min(wait, 0.002)))
            if on_finish is not None:
                on_finish(self.result())
            until = time.monotonic() + hold_s
            while not self.stop_flag and time.monotonic() < until:
                for frame in self._read_commands(self.now()):
                    if self.log is not None:
                        self.log.write(
                            "frame",
                            self.now(),
                            id=frame.robot_id,
                            seq=frame.seq,
                            f=frame.f_hz,
                            b=frame.b_rad,
                            flags=int(frame.flags),
                        )
                select.select(fds, [], [], 0.01)
        except BaseException:
            self.close()  # the port and sockets are closed on an error too
            raise
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
        return self.close()

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop_flag = True

    def result(self) -> dict[str, Any]:
        """The episode's figures: outcome, steps, each robot's stop after the fault."""
        kind = self.plan.kind
        affected = {
            rid: kind in ("feed-loss", "corrupt-frames", "e-stop", "link-loss")
            or (kind == "stale-pose" and rid == self.victim)
            for rid in self.commanded
        }
        robots = []
        for rid in self.ids:
            rec = self.stop_record.get(rid)
            ts = None if rec is None or self.fault_t is None else rec[0] - self.fault_t
            robots.append(
                {
                    "id": rid,
                    "slot": self.slot[rid],
                    "commanded": rid in self.commanded,
                    "affected": affected.get(rid, False),
                    "time_to_stop_s": None if ts is None else round(ts, 4),
                    "time_to_stop_wall_s": None if ts is None else round(ts / self.speedup, 5),
                    "stopped_by": None if rec is None else rec[1],
                }
            )
        return {
            "captured": self.captured,
            "steps": self.steps,
            "ended_by": self.ended_by,
            "fault": kind,
            "fault_at_s": self.fault_t,
            "fault_step": self.plan.at_step if kind != "none" else None,
            "estop_cleared_at_s": self.estop_clear_t,
            "resumed_after_clear_s": None
            if self.resumed_t is None or self.estop_clear_t is None
            else round(self.resumed_t - self.estop_clear_t, 4),
            "robots": robots,
            "frames_received": self.reader.decoder.accepted,
            "frames_rejected": dict(self.reader.rejected),
            **self.counts,
            "spawn": self.spawn.tolist(),
        }

    def close(self) -> dict[str, Any]:
        """The result; closes the log and the transports."""
        res = self.result()
        if self.log is not None:
            self.log.write("footer", self.now(), **res)
            self.log.close()
        self.reader.close()
        self.tx.close()
        if self.estop_tx is not None:
            self.estop_tx.close()
        return res


__all__ = [
    "FAULTS",
    "FaultPlan",
    "Faults",
    "PtyPort",
    "VirtualRobots",
    "open_serial",
]
