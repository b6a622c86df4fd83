"""Re-run the final evaluation of finished bench cells with the code as it is now.

A bench record keeps each cell's final evaluation as the code of its day played it. When the
environment changes under a finished suite (a spawn fix, say), this replays the same
evaluation (the same checkpoint the cell's report used, the same evaluation seed, episode
count and evaders) on each learned cell's run folder, without training or writing anything
there, and prints the recorded and the new capture rate and mean success steps side by side.
Scripted and exploit cells are skipped (a scripted row has no checkpoint; an attack is a
training, not an evaluation).

    OMP_NUM_THREADS=1 python benchmarks/reevaluate_cells.py runs/bench_full scaling \
        --match n8 --evaders adversarial,sampling --csv runs/reeval_n8.csv

Run from the folder the suite ran in (its held-out evader files are named relative to it).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import torch
from tqdm import tqdm

from shoal.policies.learned import load_policy, policy_checkpoint
from shoal.train.finish import FINAL_EVAL_SEED
from shoal.train.runner import resume_runner


def reevaluate(folder: Path, evaders: list[str], episodes: int) -> dict[str, dict]:
    """The final evaluation of the run in ``folder`` against ``evaders``, replayed now:
    {evader: {"success_rate", "mean_success_steps"}}. Writes nothing."""
    runner = resume_runner(folder, progress=False)
    checkpoint = policy_checkpoint(folder)
    actor = None if checkpoint == "last.pt" else load_policy(folder, checkpoint).actor
    out = {}
    for ev in evaders:
        res = runner.evaluate(ev, episodes, seed=FINAL_EVAL_SEED, actor=actor)
        out[ev] = {"success_rate": res.success_rate, "mean_success_steps": res.mean_success_steps}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="the bench's --out folder")
    p.add_argument("suite", help="the suite whose cells to replay (p2-table, scaling)")
    p.add_argument("--match", default="", help="only cells whose key contains this")
    p.add_argument("--evaders", default="", help="comma-separated (default: each cell's own)")
    p.add_argument("--csv", type=Path, help="also write the rows here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cells = sorted((args.out / "cells" / args.suite).glob("*/cell.json"))
    cells = [c for c in cells if args.match in c.parent.name]
    if not cells:
        print(f"no finished {args.suite} cell under {args.out} matches {args.match!r}")
        return 2
    records = [json.loads(c.read_text()) for c in cells]
    learned = [r for r in records if r["cell"]["config"] and not r["cell"].get("attack_seeds")]
    if not learned:
        print(f"no learned cell to replay among {len(records)} (scripted or exploit cells)")
        return 2
    wanted = args.evaders.split(",") if args.evaders else None
    for r in learned:
        missing = [ev for ev in wanted or [] if ev not in r["evaders"]]
        if missing:
            print(f"{r['cell']['key']} was not evaluated against {', '.join(missing)}")
            return 2
    sinks = [sys.stdout] + ([args.csv.open("w", newline="")] if args.csv else [])
    writers = [csv.DictWriter(f, fieldnames=FIELDS) for f in sinks]
    for w in writers:
        w.writeheader()
    for record in tqdm(learned, desc="cells"):
        cell = record["cell"]
        trains_in = cell.get("trains_in") or f"{cell['suite']}/{cell['key']}"
        evaders = wanted or list(record["evaders"])
        # the final evaluation's own episode count (the run's eval.episodes), as recorded
        episodes = int(record["evaders"][evaders[0]]["episodes"])
        now = reevaluate(args.out / "cells" / trains_in, evaders, episodes)
        for ev in evaders:
            was = record["evaders"][ev]
            row = {
                "cell": cell["key"], "method": cell["method"], "seed": cell["seed"],
                "n_pursuers": cell["n_pursuers"], "evader": ev, "episodes": episodes,
                "recorded_success": was["success_rate"], "now_success": now[ev]["success_rate"],
                "recorded_steps": was["mean_success_steps"],
                "now_steps": now[ev]["mean_success_steps"],
            }  # fmt: skip
            for w, f in zip(writers, sinks, strict=True):
                w.writerow(row)  # row by row: a long replay keeps what it measured
                f.flush()
    for f in sinks[1:]:
        f.close()
    return 0


FIELDS = [
    "cell", "method", "seed", "n_pursuers", "evader", "episodes",
    "recorded_success", "now_success", "recorded_steps", "now_steps",
]  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
