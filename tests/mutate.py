"""Mutation check of the data path: each listed bug must make the fast test suite fail.

    python tests/mutate.py            # every mutation (`make mutate`)
    python tests/mutate.py --list     # the mutations
    python tests/mutate.py NAME ...   # some of them

Each mutation replaces one exact snippet of one source file (it must occur exactly once, so a
refactor that moves the code makes this script fail loudly instead of testing nothing), runs
the fast suite (``-m "not slow"``, stopping at the first failure) and restores the file. A
mutation "survives" when the suite still passes: the script then exits 1.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SRC = ROOT / "src" / "shoal"


@dataclass(frozen=True)
class Mutation:
    """One deliberate bug: ``old`` becomes ``new`` in ``path`` (relative to src/shoal)."""

    name: str
    path: str
    old: str
    new: str


MUTATIONS = [
    Mutation(
        "update schedule ignores update_every",
        "algos/buffers.py",
        "if self.warming_up or self.steps % self.settings.update_every:",
        "if self.warming_up:",
    ),
    Mutation(
        "stacked pool gives every slot the first stacked member's action",
        "policies/mixture.py",
        "return idx, every[k, rank]",
        "return idx, every[torch.zeros_like(k), rank]",
    ),
    Mutation(
        "time-outs stored as terminal",
        "algos/buffers.py",
        "done=step.terminated.float(),",
        "done=step.done.float(),",
    ),
    Mutation(
        "sampling unwritten buffer rows",
        "algos/buffers.py",
        "idx = torch.randint(0, self.size, (batch_size,), generator=generator)",
        "idx = torch.randint(0, self.capacity, (batch_size,), generator=generator)",
    ),
    Mutation(
        "post-reset observation stored as next observation",
        "algos/base.py",
        "if self.final_obs is None or not bool(done.any()):",
        "if True:",
    ),
    Mutation(
        "final observation dropped by the runner's step record",
        "algos/base.py",
        "final_obs=None if final is None else final[team.name],",
        "final_obs=None,",
    ),
    Mutation(
        "a learner's checkpoint restores no replay or rollout data",
        "algos/base.py",
        "getattr(self, self.DATA).load_state_dict(state[self.DATA])",
        "pass",
    ),
    Mutation(
        "capture bonus dropped (p2)",
        "env/rewards.py",
        "bonus = capture_bonus * (\n",
        "bonus = 0.0 * (\n",
    ),
    Mutation(
        "capture bonus dropped (p1)",
        "env/rewards.py",
        "bonus = (capture_bonus * captured.to(dtype))[:, None]",
        "bonus = (0.0 * captured.to(dtype))[:, None]",
    ),
    Mutation(
        "evader's capture penalty sign flipped",
        "env/rewards.py",
        "evader.sub_(torch.where(captured, capture_bonus, 0.0))",
        "evader.add_(torch.where(captured, capture_bonus, 0.0))",
    ),
    Mutation(
        "evader's distance reward sign flipped",
        "env/rewards.py",
        "evader = torch.mul(nearest, alpha, out=out[:, P])",
        "evader = torch.mul(nearest, -alpha, out=out[:, P])",
    ),
    Mutation(
        "nearest distance term uses each pursuer's own distance",
        "env/rewards.py",
        "torch.sub(bonus, torch.mul(nearest, alpha)[:, None], out=out[:, :P])",
        "torch.sub(bonus, torch.mul(d_pe, alpha), out=out[:, :P])",
    ),
    Mutation(
        "boundary term dropped from the rewards",
        "env/rewards.py",
        "return out.sub_(boundary)",
        "return out",
    ),
    Mutation(
        "time term dropped from the pursuers' rewards",
        "env/rewards.py",
        "out[:, :P] -= time_penalty",
        "pass",
    ),
    Mutation(
        "capture (termination) on the wrong distance",
        "env/task.py",
        "return (d_pe <= self.cfg.capture_radius).any(1), d_pe",
        "return (d_pe <= 2 * self.cfg.capture_radius).any(1), d_pe",
    ),
    Mutation(
        "episode truncated one step late",
        "env/task.py",
        "done = captured | (steps >= self.cfg.max_steps)",
        "done = captured | (steps > self.cfg.max_steps)",
    ),
    Mutation(
        "spawns that break the separation rule are never redrawn",
        "env/task.py",
        "bad = ~(dmin >= c.spawn.min_separation).any(1)",
        "bad = dmin[:, 0] != dmin[:, 0]",
    ),
    Mutation(
        "target network never updated",
        "algos/nets.py",
        "torch._foreach_add_(targets, sources, alpha=tau)",
        "torch._foreach_add_(targets, sources, alpha=0.0)",
    ),
    Mutation(
        "truncation reported as termination",
        "env/task.py",
        "return captured, done ^ captured, done",
        "return captured, done & captured, done",
    ),
    Mutation(
        "prioritized pool counts the learner's wins as the member's",
        "policies/mixture.py",
        'won = captured.cpu() if self.team == "pursuer" else ~captured.cpu()',
        'won = ~captured.cpu() if self.team == "pursuer" else captured.cpu()',
    ),
    Mutation(
        "a scenario group given in part loses the rest of its defaults",
        "config.py",
        "data = {**data, f.name: deep_merge(to_dict(f.default), data[f.name])}",
        "data = dict(data)",
    ),
    Mutation(
        "an evader's flat agility key lands on the pursuers",
        "config.py",
        'keys[f"{f.name}_{g.name}"] = ("robots", f.name, g.name)',
        'keys[f"{f.name}_{g.name}"] = ("robots", "pursuer", g.name)',
    ),
    Mutation(
        "a later override layer's field does not replace an earlier layer's",
        "config.py",
        'base = _without(out, _leaves(scenario_tree(top, "overrides")))',
        "base = out",
    ),
    Mutation(
        "prioritized pool never told of finished episodes",
        "env/core.py",
        'hook = getattr(pol, "episode_end", None)',
        "hook = None",
    ),
]


def run_suite(timeout: float) -> tuple[bool, float, str]:
    """(passed, seconds, last output line) of the fast suite."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-m", "not slow", "-p", "no:cacheprovider"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "1"},
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    failed = [ln for ln in lines if ln.startswith(("FAILED", "ERROR"))]
    last = failed[0] if failed else (lines[-1] if lines else "")
    return proc.returncode == 0, time.perf_counter() - t0, last


def apply(m: Mutation) -> tuple[Path, str]:
    """Write the mutant; returns (path, original text)."""
    path = SRC / m.path
    text = path.read_text()
    count = text.count(m.old)
    if count != 1:
        raise SystemExit(f"mutation {m.name!r}: snippet found {count} times in {m.path}")
    path.write_text(text.replace(m.old, m.new))
    return path, text


def main(argv: list[str] | None = None) -> int:
    """Run the mutations; exit status 1 if any survived."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("names", nargs="*", help="mutations to run (default: all)")
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per suite run")
    args = p.parse_args(argv)
    if args.list:
        for m in MUTATIONS:
            print(f"{m.name}: {m.path}")
        return 0
    chosen = [m for m in MUTATIONS if not args.names or m.name in args.names]
    unknown = set(args.names) - {m.name for m in MUTATIONS}
    if unknown:
        raise SystemExit(f"unknown mutation(s): {', '.join(sorted(unknown))}")
    survived = []
    for m in chosen:
        path, original = apply(m)
        try:
            passed, secs, last = run_suite(args.timeout)
        finally:
            path.write_text(original)
        verdict = "SURVIVED" if passed else "killed"
        print(f"{verdict:8}  {m.name}  ({secs:.0f} s: {last})", flush=True)
        if passed:
            survived.append(m.name)
    print(f"{len(chosen) - len(survived)} of {len(chosen)} mutations killed")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
