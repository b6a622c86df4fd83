"""Flagship training throughput, this tree against an older release (not a test).

Usage:
    python benchmarks/train_throughput.py [--episodes 1000] [--against 5025670] [--threads 1]
        [--overrides key=value ...] [--old-overrides key=value ...] [--json out.json]

Trains ``p2_mhsa`` (seed 0 unless overridden) for ``--episodes`` episodes, once with the
package of this working tree and once with the package of git revision ``--against``
(extracted with ``git archive`` into a temporary folder and imported from there with the same
venv, so the comparison uses one interpreter, one torch and one machine). The two runs
alternate ``--repeats`` times, which spreads slow phases of a shared machine over both.
Each run is a separate process that trains through :class:`shoal.train.runner.Runner` (the
whole loop: acting, the env and its evader pool, learning, periodic evaluations and
checkpoints) and reports the episodes per second of its training (wall-clock and CPU time of
the process). The final evaluation is not timed.

``--overrides`` apply to this tree's run, ``--old-overrides`` to the old release's run
(default: the same overrides); e.g. compare today's recipe against the old one with a
recipe key that the old release does not know.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, tempfile, time, torch
from shoal.config import load_experiment, parse_overrides
from shoal.train.runner import Runner
episodes, threads, over = int(sys.argv[1]), int(sys.argv[2]), json.loads(sys.argv[3])
over = {**parse_overrides(over), "train.total_episodes": episodes, "train.threads": threads}
over["train.time_limit_s"] = None
cfg = load_experiment("p2_mhsa", over)
runner = Runner(cfg, tempfile.mkdtemp(prefix="shoal-tp-"), progress=False)
wall, cpu = time.perf_counter(), time.process_time()
summary = runner.run()
wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
print(json.dumps({"episodes": summary["episodes"], "env_steps": summary["env_steps"],
                  "updates": summary["updates"], "wall_s": wall, "cpu_s": cpu,
                  "shoal": __import__("shoal").__file__}))
"""


def extract(rev: str, into: Path) -> Path:
    """The ``src`` folder of revision ``rev``, extracted under ``into``."""
    archive = into / "src.tar"
    subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive), rev, "src"],
        check=True,
    )
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def run_once(src: Path, episodes: int, threads: int, overrides: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": str(threads)}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(episodes), str(threads), json.dumps(overrides)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode:
        raise SystemExit(f"training failed with {src}:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--against", default="5025670", help="the older git revision")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--overrides", nargs="*", default=[])
    ap.add_argument("--old-overrides", nargs="*", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    old_over = args.overrides if args.old_overrides is None else args.old_overrides
    with tempfile.TemporaryDirectory() as tmp:
        old_src = extract(args.against, Path(tmp))
        rows: dict[str, list[dict]] = {"new": [], "old": []}
        for r in range(args.repeats):
            for name, src, over in [
                ("old", old_src, old_over),
                ("new", ROOT / "src", args.overrides),
            ]:
                res = run_once(src, args.episodes, args.threads, over)
                res["eps_per_s"] = res["episodes"] / res["wall_s"]
                res["eps_per_cpu_s"] = res["episodes"] / res["cpu_s"]
                rows[name].append(res)
                print(
                    f"[{r}] {name:3s} {res['episodes']} episodes, {res['env_steps']} env steps, "
                    f"{res['updates']} updates: {res['wall_s']:.1f} s wall "
                    f"({res['eps_per_s']:.2f} ep/s), {res['cpu_s']:.1f} s CPU",
                    flush=True,
                )
    best = {k: max(v, key=lambda x: x["eps_per_s"]) for k, v in rows.items()}
    ratio = best["new"]["eps_per_s"] / best["old"]["eps_per_s"]
    cpu_ratio = best["new"]["eps_per_cpu_s"] / best["old"]["eps_per_cpu_s"]
    print(
        f"speed-up (best of {args.repeats}): {ratio:.2f}x episodes/s wall, "
        f"{cpu_ratio:.2f}x per CPU second (this tree vs {args.against}, "
        f"{args.episodes} episodes of p2_mhsa, {args.threads} thread(s))"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "against": args.against,
                    "episodes": args.episodes,
                    "threads": args.threads,
                    "overrides": args.overrides,
                    "old_overrides": old_over,
                    "runs": rows,
                    "ratio_wall": ratio,
                    "ratio_cpu": cpu_ratio,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
