"""The dry run (docs/deploy.md): ``shoal dry-run --policy RUN [--fault KIND] --json OUT``.

The check a team runs before putting robots in the water: the virtual robots
(:mod:`shoal.deploy.virtual_robot`) and the runtime (:mod:`shoal.deploy.runtime`) start as
two separate processes (``python -m shoal.cli virtual-robot`` and ``... deploy``) talking
over loopback UDP (poses, e-stop) and a pseudo-terminal pair (the radio's serial link), play
episodes of the policy's scenario against a scripted evader, inject the fault, and report:

* ``captured`` / ``steps`` per episode (the virtual robots' ground truth) and the capture
  rate over the episodes with its 95 % Wilson interval;
* per robot ``time_to_stop_s``: from the fault to the robot's halt (a STOP/ESTOP frame it
  received, or its own watchdog for ``link-loss``), in session seconds;
* frames sent / dropped by the runtime, received / rejected (by reason) by the robots, pose
  packets rejected by the runtime (by reason);
* the runtime's pose-to-command latency (p50 / p99, wall ms) and the pose age at decisions.

``speedup`` plays the session that many times faster than real time; every bound of the
runtime and of the robots is in session seconds, so the figures read as in real time (the
wall-clock jitter of the loops is multiplied by the speedup: keep it modest, 10-20).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from contextlib import suppress
from pathlib import Path
from typing import Any

import yaml

from shoal.checkpoint import write_json
from shoal.deploy import virtual_robot as vr
from shoal.deploy.commands import format_scale
from shoal.deploy.export import MANIFEST_FILE, export_run, manifest_scenario, read_manifest
from shoal.deploy.runtime import Runtime
from shoal.deploy.session_log import LOG_FORMATS, read_session_log
from shoal.deploy.settings import load_deploy_config
from shoal.deploy.virtual_robot import FAULTS
from shoal.evaluate import wilson_interval


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free right now on ``host`` (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "shoal.cli", *args]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def prepare_policy(policy: str | Path, workdir: Path) -> Path:
    """An export folder for ``policy``: itself if it is one, else the run exported into
    ``workdir/export``."""
    policy = Path(policy)
    if (policy / MANIFEST_FILE).is_file():
        return policy
    return export_run(policy, workdir / "export").out_dir


def _stop(proc: subprocess.Popen, grace_s: float) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _processes(
    world_cmd: list[str], runtime_cmd: list[str], master: int, world_json: Path, timeout_s: float
) -> tuple[int | None, dict[str, str]]:
    """Run the two processes; the runtime is sent SIGTERM once the robots' result is out."""
    world = subprocess.Popen(
        world_cmd, pass_fds=(master,), env=_env(), stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    runtime = subprocess.Popen(
        runtime_cmd, env=_env(), stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + timeout_s
    while world.poll() is None and not world_json.is_file() and time.monotonic() < deadline:
        time.sleep(0.02)
    rc = _stop(runtime, 10.0)  # its last STOP frames reach the robots, still listening
    _stop(world, 10.0)
    return rc, {"robots": world.stderr.read().strip(), "runtime": runtime.stderr.read().strip()}


def _threads(
    world_kw: dict[str, Any], export_dir: Path, cfg: dict[str, Any], master: int, world_json: Path,
    duration: float, timeout_s: float,
) -> tuple[int | None, dict[str, str]]:  # fmt: skip
    """The same two loops as threads of this process (the fast path the tests use)."""
    kw = dict(world_kw)
    faults, plan = kw.pop("faults"), kw.pop("plan")
    port = vr.PtyPort(master)  # owns the master from here on, and closes it
    world = None
    try:
        world = vr.VirtualRobots(
            kw.pop("scenario"), kw.pop("robots"), kw.pop("poses_to"), port,
            faults=vr.Faults(**faults), plan=vr.FaultPlan(**plan), **kw,
        )  # fmt: skip
        runtime = Runtime(export_dir, load_deploy_config(None, cfg))
    except BaseException:
        if world is not None:
            world.close()
        port.close()
        raise
    errors: dict[str, str] = {}

    done = threading.Event()

    def finished(result: dict[str, Any]) -> None:
        write_json(world_json, result)
        done.set()

    def guard(name: str, fn: Any) -> None:
        try:
            fn()
        except Exception as exc:  # reported, never hangs the harness
            errors[name] = f"{type(exc).__name__}: {exc}"
            done.set()
        if name == "robots":
            done.set()  # (a runtime ending first, e.g. on capture, leaves the robots to end)

    robots = lambda: world.run(on_finish=finished, hold_s=30.0)  # noqa: E731
    tw = threading.Thread(target=guard, args=("robots", robots), daemon=True)
    tr = threading.Thread(target=guard, args=("runtime", lambda: runtime.run(duration)))
    tr.start()
    tw.start()
    done.wait(timeout_s)
    runtime.stop_requested = "SIGTERM"  # as the process harness's signal
    tr.join(30.0)
    world.stop_flag = True
    tw.join(30.0)
    if tw.is_alive():
        errors["robots"] = "the virtual robots did not stop within 30 s of the runtime"
    return 0, errors


def run_episode(
    export_dir: Path,
    workdir: Path,
    *,
    episode: int,
    batch: int,
    seed: int,
    fault: str,
    fault_step: int,
    speedup: float,
    opponent: str,
    max_steps: int | None,
    timeout_s: float,
    in_process: bool = False,
    log_format: str = "jsonl",
    live: str | None = None,
    camera: Any = None,
    lag_s: float = 0.0,
    scale: dict[int, tuple[float, float]] | None = None,
) -> dict[str, Any]:
    """One episode: the two processes (or threads, ``in_process``), the fault, the figures.
    ``camera`` (in-process only): the robots' poses reach the runtime through it (see
    :class:`shoal.deploy.virtual_robot.VirtualRobots`), e.g. a camera + tracker."""
    if camera is not None and not in_process:
        raise ValueError("a camera in the loop runs in process (in_process=True)")
    manifest = read_manifest(export_dir)
    scenario = manifest_scenario(manifest)
    n = scenario.n_pursuers + 1
    robots = {k + 1: k for k in range(n)}
    pose_port, estop_port = free_udp_port(), free_udp_port()
    tag = f"ep{episode:03d}"
    world_json = workdir / f"{tag}_robots.json"
    world_log = workdir / f"{tag}_robots.{log_format}"
    session_log = workdir / f"{tag}_session.{log_format}"
    deploy_yaml = workdir / f"{tag}_deploy.yaml"
    world_json.unlink(missing_ok=True)
    steps = max_steps or scenario.max_steps
    cfg: dict[str, Any] = {
        "robots": robots,
        "serial": "",
        "pose_port": pose_port,
        "estop_port": estop_port,
        "speedup": speedup,
        "status": False,
        "log": str(session_log),
        "live": live,
    }
    # a safety bound only: the harness ends the runtime when the robots are done
    duration = (steps + 40) * scenario.dt + 60.0 * speedup
    master, slave = os.openpty()
    t0 = time.monotonic()
    try:
        tty.setraw(slave)
        cfg["serial"] = os.ttyname(slave)
        deploy_yaml.write_text(yaml.safe_dump(cfg))
        if in_process:
            world_kw = dict(
                scenario=scenario, robots=robots, poses_to=("127.0.0.1", pose_port),
                faults={}, plan={"kind": fault, "at_step": fault_step},
                commanded=manifest["team"]["name"], opponent=opponent, seed=seed,
                episode=episode, batch=batch, speedup=speedup,
                estop_to=("127.0.0.1", estop_port), max_steps=steps, log_path=world_log,
                camera=camera, lag_s=lag_s, scale=scale,
            )  # fmt: skip
            rc_runtime, errors = _threads(
                world_kw, export_dir, cfg, master, world_json, duration, timeout_s
            )
        else:
            world_cmd = _cli(
                "virtual-robot",
                "--robots", str(n),
                "--serial", f"fd:{master}",
                "--poses", f"udp://127.0.0.1:{pose_port}",
                "--estop", f"udp://127.0.0.1:{estop_port}",
                "--policy", str(export_dir),
                "--opponent", opponent,
                "--seed", str(seed),
                "--episode", str(episode),
                "--batch", str(batch),
                "--speedup", str(speedup),
                "--fault", fault,
                "--fault-step", str(fault_step),
                "--max-steps", str(steps),
                "--result", str(world_json),
                "--hold", "30",
                "--log", str(world_log),
                "--lag", str(lag_s),
                *(["--scale", format_scale(scale)] if scale else []),
            )  # fmt: skip
            runtime_cmd = _cli(
                "deploy",
                "--policy", str(export_dir),
                "--config", str(deploy_yaml),
                "--duration", str(duration),
            )  # fmt: skip
            rc_runtime, errors = _processes(world_cmd, runtime_cmd, master, world_json, timeout_s)
    finally:
        # each descriptor closed once, by its owner: in-process the robots' PtyPort owns the
        # master (a second close could hit a file opened since under the same number)
        for fd in (slave,) if in_process else (master, slave):
            with suppress(OSError):
                os.close(fd)
    wall = time.monotonic() - t0
    if not world_json.is_file():
        raise RuntimeError(f"virtual robots wrote no result: {str(errors)[-2000:]}")
    truth = json.loads(world_json.read_text())
    session = read_session_log(session_log)
    footer = session.footer or {}
    return {
        "episode": episode,
        "captured": truth["captured"],
        "runtime_saw_capture": footer.get("captured"),
        "steps": truth["steps"],
        "ended_by": truth["ended_by"],
        "fault": fault,
        "fault_at_s": truth["fault_at_s"],
        "estop_cleared_at_s": truth["estop_cleared_at_s"],
        "resumed_after_clear_s": truth["resumed_after_clear_s"],
        "robots": truth["robots"],
        "frames": {
            "sent": footer.get("frames_sent"),
            "dropped": footer.get("frames_dropped"),
            "received": truth["frames_received"],
            "rejected": truth["frames_rejected"],
            "corrupted_bytes": truth["commands_corrupted"],
            "link_bytes_lost": truth["link_bytes_lost"],
        },
        "poses": {
            "sent": truth["poses_sent"],
            "dropped": truth["poses_dropped"],
            "corrupted": truth["poses_corrupted"],
            "accepted": footer.get("pose_packets"),
            "rejected": footer.get("pose_rejected"),
        },
        "latency_ms": footer.get("latency_ms"),
        "pose_age_ms": footer.get("pose_age_ms"),
        "runtime_ended_by": footer.get("ended_by"),
        "runtime_exit": rc_runtime,
        "session_log": str(session_log),
        "robots_log": str(world_log),
        "wall_s": round(wall, 2),
        "stderr": {k: v[-2000:] for k, v in errors.items() if v},
    }


def dry_run(
    policy: str | Path,
    *,
    fault: str = "none",
    episodes: int = 1,
    seed: int = 0,
    speedup: float = 10.0,
    fault_step: int = 4,
    opponent: str = "flee",
    max_steps: int | None = None,
    workdir: str | Path | None = None,
    timeout_s: float = 300.0,
    in_process: bool = False,
    log_format: str = "jsonl",
    live: str | None = None,
    lag_s: float = 0.0,
    scale: dict[int, tuple[float, float]] | None = None,
) -> dict[str, Any]:
    """Play ``episodes`` dry-run episodes of ``policy`` (a run or an export folder) with
    ``fault`` injected in each; the report (see the module docstring). ``in_process`` runs
    the two loops as threads of this process instead of two processes (same sockets, same
    pty, same code; the tests use it to skip two interpreter start-ups per episode)."""
    if fault not in FAULTS:
        raise ValueError(f"fault {fault!r}: choose one of {', '.join(FAULTS)}")
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format {log_format!r}: choose one of {', '.join(LOG_FORMATS)}")
    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="shoal-dry-"))
    work.mkdir(parents=True, exist_ok=True)
    export_dir = prepare_policy(policy, work)
    results = [
        run_episode(
            export_dir,
            work,
            episode=k,
            batch=episodes,
            seed=seed,
            fault=fault,
            fault_step=fault_step,
            speedup=speedup,
            opponent=opponent,
            max_steps=max_steps,
            timeout_s=timeout_s,
            in_process=in_process,
            log_format=log_format,
            live=live,
            lag_s=lag_s,
            scale=scale,
        )  # fmt: skip
        for k in range(episodes)
    ]
    captures = sum(r["captured"] for r in results)
    lat = [r["latency_ms"]["p99"] for r in results if r["latency_ms"] and r["latency_ms"]["n"]]
    first = results[0]
    affected = [r for ep in results for r in ep["robots"] if r["affected"]]
    stops = [r["time_to_stop_s"] for r in affected]
    return {
        "policy": str(policy),
        "export": str(export_dir),
        "fault": fault,
        "seed": seed,
        "speedup": speedup,
        "opponent": opponent,
        "episodes": episodes,
        "captured": first["captured"] if episodes == 1 else captures,
        "capture_rate": captures / episodes,
        "capture_rate_ci": list(wilson_interval(captures, episodes)),
        "steps": first["steps"] if episodes == 1 else [r["steps"] for r in results],
        "robots": first["robots"],
        "max_time_to_stop_s": None if not stops or None in stops else max(stops),
        "all_affected_stopped": all(s is not None for s in stops),
        "frames": first["frames"],
        "latency_ms": first["latency_ms"],
        "max_latency_p99_ms": max(lat) if lat else None,
        "pose_age_ms": first["pose_age_ms"],
        "workdir": str(work),
        "runs": results,
    }


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    """Write the dry-run report as JSON (atomically)."""
    write_json(path, report)


__all__ = ["dry_run", "free_udp_port", "prepare_policy", "run_episode", "write_report"]
