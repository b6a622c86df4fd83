"""Sim-to-real perturbations: a pursuer team's capture under a command lag and robots that are
slower, less agile or outpaced, side by side with the scripted teams measured the same way.

Each team plays the same evader on its own training scenario (a learned team's run overrides,
e.g. the flagship's discrete actions and boundary weight, less any lag or randomisation it
trained with; scripted teams on the flagship's) with one perturbation applied on top, as
scenario fields (docs/environment.md, "Command lag and
domain randomisation"):

==================  ========================================================================
``nominal``          the papers' model
``lag 0.25 s``       ``command_lag_s: 0.25`` (every robot settles into a command in ~0.25 s)
``lag 0.5 s``        ``command_lag_s: 0.5``
``pursuers' lag``    ``command_lag_s: 0.5, actuation_team: pursuer`` (the evader as the model)
``pursuers 0.8x``    ``pursuer_speed_factor: 0.8``
``evader 1.4x``      ``evader_speed_factor`` 1.4 times the scenario's (1.2 -> 1.68)
``turn 0.75x``       ``pursuer_yaw_factor: 0.75``
``random robots``    per episode and robot: speed x U[0.8, 1.2], turn x U[0.75, 1.25], lag
                     U[0, 0.5] s
==================  ========================================================================

Usage::

    python benchmarks/perturbations.py                        # flagship, voronoi, pronav
    python benchmarks/perturbations.py --teams flagship,runs/x --evader adversarial_4
    python benchmarks/perturbations.py --episodes 200 --json perturb.json --markdown perturb.md
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from shoal.config import load_scenario, merge_scenario_overrides
from shoal.evaluate import env_factory, run_episodes, team_policy
from shoal.make import pursuer_names
from shoal.policies.learned import load_policy

ACTUATION_KEYS = (
    "command_lag_s",
    "actuation_team",
    "randomize_speed",
    "randomize_turn",
    "randomize_lag_s",
)
RANDOM_ROBOTS = {
    "randomize_speed": [0.8, 1.2],
    "randomize_turn": [0.75, 1.25],
    "randomize_lag_s": [0.0, 0.5],
}


def perturbations(nominal_evader_speed: float) -> dict[str, dict[str, Any]]:
    """Name -> scenario fields of each perturbation."""
    return {
        "nominal": {},
        "lag 0.25 s": {"command_lag_s": 0.25},
        "lag 0.5 s": {"command_lag_s": 0.5},
        "pursuers' lag 0.5 s": {"command_lag_s": 0.5, "actuation_team": "pursuer"},
        "pursuers 0.8x": {"pursuer_speed_factor": 0.8},
        "evader 1.4x": {"evader_speed_factor": round(1.4 * nominal_evader_speed, 6)},
        "turn 0.75x": {"pursuer_yaw_factor": 0.75},
        "random robots": RANDOM_ROBOTS,
    }


def measure(
    team: str, evader: str, episodes: int, seed: int, base: dict[str, Any]
) -> dict[str, dict[str, float | None]]:
    """{perturbation: {capture, lo, hi, steps}} for one pursuer team (scripted name or run)."""
    scripted = team in pursuer_names()
    trained = None if scripted else load_policy(team)
    overrides = dict(base) if scripted else dict(trained.cfg.scenario_overrides)
    # the perturbation alone sets the actuation: a team trained with randomised robots is
    # measured on the same nominal and perturbed robots as the others
    overrides = merge_scenario_overrides(overrides)  # one form: flat keys or the robots group
    for key in ACTUATION_KEYS:
        overrides.pop(key, None)
        overrides.get("robots", {}).pop(key, None)
    scenario_name = "p2" if scripted else trained.cfg.scenario
    nominal = load_scenario(scenario_name, overrides)
    out: dict[str, dict[str, float | None]] = {}
    for name, fields in perturbations(nominal.robots.evader.speed_factor).items():
        scenario = load_scenario(scenario_name, {**overrides, **fields})
        factory = env_factory(scenario, {}, "cpu", evader=evader, pursuers=None)
        if scripted:
            policy = team_policy(team, "pursuer", seed)
        else:
            policy = lambda env: trained.policy_for(env.team("pursuer"))  # noqa: E731
        res = run_episodes(
            factory, policy, episodes, seed=seed, record=False, progress=False, team="pursuer"
        )
        s = res.summary()
        lo, hi = s["success_rate_ci"]
        out[name] = {
            "capture": s["success_rate"],
            "lo": lo,
            "hi": hi,
            "steps": s["mean_success_steps"],
        }
        print(f"  {team:<12} {name:<14} {s['success_rate']:6.1%} [{lo:.1%}, {hi:.1%}]", flush=True)
    return out


def markdown(table: dict[str, dict[str, dict]], evader: str, episodes: int) -> str:
    """One row per team, one column per perturbation: capture % and mean capture steps."""
    names = list(next(iter(table.values())))
    lines = [
        f"Capture against `{evader}` ({episodes} episodes per cell; mean steps to capture in "
        "brackets)",
        "",
        "| team | " + " | ".join(names) + " |",
        "|---|" + "---:|" * len(names),
    ]
    for team, row in table.items():
        cells = []
        for n in names:
            c = row[n]
            steps = "n/a" if c["steps"] is None else f"{c['steps']:.1f}"
            cells.append(f"{c['capture']:.1%} ({steps})")
        lines.append(f"| {team} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--teams", default="flagship,voronoi,pronav", help="comma-separated")
    p.add_argument("--evader", default="adversarial_4")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--markdown", type=Path, default=None)
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    # scripted teams play the flagship's scenario (its discrete actions, boundary weight)
    base = dict(load_policy("flagship").cfg.scenario_overrides)
    table: dict[str, dict[str, dict]] = {}
    t0 = time.perf_counter()
    for team in [t.strip() for t in args.teams.split(",") if t.strip()]:
        table[team] = measure(team, args.evader, args.episodes, args.seed, base)
    md = markdown(table, args.evader, args.episodes)
    print(md)
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps({"evader": args.evader, "episodes": args.episodes,
                                         "table": table}, indent=1))  # fmt: skip
    if args.markdown:
        args.markdown.write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
