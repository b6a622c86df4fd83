"""Runtime latency: pose-in to command-out for 4 robots (3 commanded pursuers + the evader).

Each sample sends one pose datagram (UdpSender, loopback) to a runtime whose decision is due,
runs its tick (drain the socket, watchdogs, observation code, actor, cpg_command, clamp,
three command frames written to a pseudo-terminal), and reads the three frames back from the
pty's other end: the time from ``sendto`` to the last frame's bytes in hand. The runtime's
own figure (from its poll to its last write, what the session log records) is the second
column. Both backends (onnxruntime, torch) on the same exported actor, untrained (the
network's size, not its weights, sets the time).

Usage::

    python benchmarks/runtime_latency.py              # 2000 decisions per backend
    python benchmarks/runtime_latency.py --quick      # 200
    python benchmarks/runtime_latency.py --json latency.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import select
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from shoal.config import load_experiment
from shoal.deploy.export import export_run
from shoal.deploy.link import UdpSender
from shoal.deploy.runtime import Runtime
from shoal.deploy.settings import load_deploy_config
from shoal.deploy.wire import FrameSplitter, RobotPose, command_decoder
from shoal.env.core import PursuitEnv
from shoal.train.runner import Runner

IDS = {1: 0, 2: 1, 3: 2, 4: 3}


class Clock:
    """Monotonic time plus an offset the benchmark moves to make every tick a decision."""

    def __init__(self) -> None:
        self.offset = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.offset


def exported_policy(root: Path) -> Path:
    """The flagship's actor shape (MHSA on P2, grid actions, hidden 64), untrained."""
    cfg = load_experiment(None, {"train": {"num_envs": 2, "curriculum": False}})
    Runner(cfg, root / "run", progress=False).run(max_iterations=1)
    return export_run(root / "run", root / "export").out_dir


def measure(export: Path, backend: str, n: int, root: Path) -> dict:
    master, slave = os.openpty()
    clock = Clock()
    cfg = load_deploy_config(None, {
        "robots": IDS, "serial": os.ttyname(slave), "pose_port": 0, "estop": False,
        "status": False, "backend": backend, "link_rate_hz": 1e6, "link_burst": 10,
    })  # fmt: skip
    rt = Runtime(export, cfg, clock=clock, log_path=root / f"{backend}.jsonl")
    rt.link._link.rate_hz = 1e6  # the benchmark measures the code, not the radio's budget
    tx = UdpSender(rt.poses.address[1])
    env = PursuitEnv(rt.scenario, num_envs=1)
    env.reset(seed=0)
    pose = env.pose[0]
    splitter, dec = FrameSplitter(), command_decoder()
    total, inner = [], []
    for k in range(n + 50):
        p = pose.clone()
        p[:, :2] += 0.001 * (k % 7)  # small plausible moves
        robots = [RobotPose(rid, *map(float, p[s])) for rid, s in IDS.items()]
        if rt.next_decision is not None:
            clock.offset += max(0.0, rt.next_decision - rt.now()) + 1e-6  # a decision is due
        t0 = time.perf_counter()
        tx.send_poses(rt.now(), robots)
        select.select([rt.poses], [], [], 1.0)
        rt.tick()
        got = 0
        while got < 3:
            select.select([master], [], [], 1.0)
            got += sum(dec.feed(f) is not None for f in splitter.push(os.read(master, 4096)))
        t1 = time.perf_counter()
        if k >= 50:  # warm-up: caches, onnxruntime's first runs
            total.append((t1 - t0) * 1e3)
            inner.append(rt.latency_ms[-1])
    rt.close("benchmark")
    tx.close()
    os.close(master)
    os.close(slave)
    stats = {}
    for name, v in (("pose_to_frames_ms", total), ("runtime_ms", inner)):
        a = np.asarray(v)
        stats[name] = {q: round(float(np.percentile(a, int(q[1:]))), 3) for q in ("p50", "p99")}
    return {"backend": backend, "decisions": n, **stats}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--decisions", type=int, default=2000)
    ap.add_argument("--quick", action="store_true", help="200 decisions per backend")
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args()
    n = 200 if args.quick else args.decisions
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        export = exported_policy(root)
        rows = [measure(export, b, n, root) for b in ("onnx", "torch")]
    print(
        f"runtime latency, 4 robots (3 commanded), {n} decisions, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"python {sys.version.split()[0]}, torch {torch.__version__}"
    )
    print(
        f"{'backend':<8} {'pose->frames p50':>17} {'p99':>8} {'runtime p50':>12} {'p99':>8}  (ms)"
    )
    for r in rows:
        a, b = r["pose_to_frames_ms"], r["runtime_ms"]
        cols = f"{a['p50']:>17.3f} {a['p99']:>8.3f} {b['p50']:>12.3f} {b['p99']:>8.3f}"
        print(f"{r['backend']:<8} {cols}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
