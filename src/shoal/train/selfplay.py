"""Population self-play and exploitability (docs/robustness.md): robust pursuers, measured honestly.

``selfplay`` is fictitious self-play in the simplest PSRO form: round k trains the pursuers
against the current evader pool (the initial pool plus every earlier round's best-response
evader, with equal weights: the uniform meta-strategy of fictitious play), then trains a
best-response evader against those frozen pursuers and adds it to the pool. Every phase is a
normal run folder (``DIR/round<k>/pursuers``, ``DIR/round<k>/evader``); a phase that has its
``eval.json`` is done, one with only a checkpoint is resumed, so the whole command can be
stopped and restarted at any point. Phases run without a time limit (their results do not
depend on the machine's load), to their configs' episode budgets. At the end (and after
every round) it writes the cross-play matrix (every pursuer generation against every evader
generation and the initial pool's members, capture rate) as ``crossplay.json`` and
``crossplay.png``, each round's learning curves, and ``evader_latest.pt`` (the last
evader's actor, usable as ``evader=DIR/evader_latest.pt``).

``exploit`` trains a fresh best-response evader from scratch against a frozen team (a run
folder or a scripted team) with a fixed budget and reports the team's capture rate against it:
the lower, the more exploitable. ``exploit_seeds`` does it for several best-response seeds
and reports the worst: one seed's best response can miss what another finds (measured: the
same team caught 79.6 % by one seed's, 37.2 % by another's).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shoal.checkpoint import write_json
from shoal.config import (
    ExperimentConfig,
    load_experiment,
    load_scenario,
    merge_scenario_overrides,
    to_dict,
)
from shoal.evaluate import env_factory, run_episodes, team_policy
from shoal.logs import read_metrics
from shoal.make import PolicySpec
from shoal.policies.learned import export_actor, load_policy, shipped_teams
from shoal.train.finish import train_to_end
from shoal.train.runner import Runner, resume_runner
from shoal.viz import plot_crossplay, plot_learning_curve

EVADER_CONFIG = "p2_evader"
DEFAULT_POOL = ("flee", "sampling")
# The default budget of `shoal exploit` (env steps of the best response's training): long
# enough to pass the knee where a best response starts to find a learned team's weakness
# (one of today's flagship seeds: 99 % capture at 0.37M steps, 70 % at 0.54M, 21 % at 1.02M);
# `--budget-steps 400000` gives the earlier, shorter figure.
EXPLOIT_BUDGET_STEPS = 1_600_000
# The budgets at which the exploitability curve is read off and reported (env steps).
CURVE_BUDGETS = (400_000, 800_000, 1_600_000, 3_200_000)
CURVE_THRESHOLDS = (0.9, 0.5)  # the summary names the budget where capture first falls below


class Interrupted(RuntimeError):
    """A phase was stopped (Ctrl-C / SIGTERM) after saving its checkpoint."""


def run_phase(
    cfg: ExperimentConfig, run_dir: Path, progress: bool = True, log: Callable = print
) -> dict[str, Any]:
    """Train ``cfg`` in ``run_dir`` to the end (resuming a checkpoint there), then its final
    evaluation; returns its eval.json. A finished phase (eval.json present) is read back."""
    saved = run_dir / "config.yaml"
    if saved.is_file() and to_dict(load_experiment(saved)) != to_dict(cfg):
        raise ValueError(f"{run_dir} holds a run with other settings ({saved}); use another --out")
    done = run_dir / "eval.json"
    if done.is_file():
        return json.loads(done.read_text())
    if (run_dir / "checkpoints" / "last.pt").is_file():
        runner = resume_runner(run_dir, progress=progress)
        log(f"  resuming {run_dir} at episode {runner.episodes}")
    else:
        runner = Runner(cfg, run_dir, progress=progress)
        log(f"  training {run_dir} ({cfg.name}, {cfg.train.team} team)")
    results = train_to_end(runner)[1]
    if results is None:
        raise Interrupted(str(run_dir))
    return results


@dataclass
class SelfPlayPlan:
    """What a self-play run does (saved as DIR/selfplay.json, checked on restart)."""

    pursuer_config: str
    evader_config: str
    rounds: int
    pool: list[str]
    seed: int
    pursuer_overrides: dict[str, Any]
    evader_overrides: dict[str, Any]
    crossplay_episodes: int


def _pursuer_cfg(plan: SelfPlayPlan, k: int, pool: list[str]) -> ExperimentConfig:
    # no time limit: a phase's result must not depend on how busy the machine was
    over = {
        "train.time_limit_s": None,
        **plan.pursuer_overrides,
        "seed": plan.seed + 100 * k,
        "evader": list(pool),
    }
    return load_experiment(plan.pursuer_config, over)


def _evader_cfg(
    plan: SelfPlayPlan, k: int, pursuers: Path, name: str, scenario: dict
) -> ExperimentConfig:
    over = {
        "train.time_limit_s": None,
        **plan.evader_overrides,
        "seed": plan.seed + 100 * k + 1,
        "scenario": name,  # the pursuers' task (p1 as well as p2), their actions too
        "scenario_overrides": with_actions(name, scenario),
        "train.opponent_run": str(pursuers),
    }
    return load_experiment(plan.evader_config, over)


def crossplay(
    pursuers: list[tuple[str, PolicySpec]],
    evaders: list[tuple[str, PolicySpec]],
    cfg: ExperimentConfig,
    episodes: int,
    seed: int = 30_000,
) -> dict[str, Any]:
    """Capture rate of every pursuer team against every evader on ``cfg``'s full task."""
    matrix: list[list[float]] = []
    for _, pspec in pursuers:
        row = []
        for _, espec in evaders:
            res = run_episodes(
                env_factory(cfg.scenario, cfg.scenario_overrides, evader=espec),
                team_policy(pspec, "pursuer", seed),
                episodes,
                seed=seed,
                record=False,
                progress=False,
            )
            row.append(res.success_rate)
        matrix.append(row)
    return {
        "pursuers": [n for n, _ in pursuers],
        "evaders": [n for n, _ in evaders],
        "capture_rate": matrix,
        "episodes": episodes,
        "seed": seed,
    }


def selfplay(plan: SelfPlayPlan, out: Path, progress: bool = True, log: Callable = print) -> dict:
    """Run (or continue) the self-play of ``plan`` in ``out``; returns the cross-play record."""
    out.mkdir(parents=True, exist_ok=True)
    record = out / "selfplay.json"
    if record.is_file():
        saved = json.loads(record.read_text())
        if saved != to_dict(plan):
            raise ValueError(
                f"{out} holds a self-play with other settings ({record}); use another --out"
            )
    else:
        write_json(record, to_dict(plan))
    pool = list(plan.pool)
    gens: list[tuple[str, Path, Path]] = []
    t0 = time.perf_counter()
    for k in range(plan.rounds):
        pdir, edir = out / f"round{k}" / "pursuers", out / f"round{k}" / "evader"
        log(f"round {k}: pursuers against {pool}")
        pcfg = _pursuer_cfg(plan, k, pool)
        run_phase(pcfg, pdir, progress, log)
        log(f"round {k}: best-response evader against {pdir}")
        run_phase(
            _evader_cfg(plan, k, pdir, pcfg.scenario, pcfg.scenario_overrides), edir, progress, log
        )
        pool.append(str(edir))
        gens.append((f"round{k}", pdir, edir))
        result = _write_crossplay(plan, pcfg, gens, out)
        log(f"round {k} done ({time.perf_counter() - t0:.0f} s): capture rates {result}")
    export_actor(gens[-1][2], out / "evader_latest.pt")
    return json.loads((out / "crossplay.json").read_text())


def _write_crossplay(
    plan: SelfPlayPlan, cfg: ExperimentConfig, gens: list[tuple[str, Path, Path]], out: Path
) -> list[list[float]]:
    pursuers = [(f"{g} pursuers", str(p)) for g, p, _ in gens]
    evaders = [(name, name) for name in plan.pool] + [(f"{g} evader", str(e)) for g, _, e in gens]
    res = crossplay(pursuers, evaders, cfg, plan.crossplay_episodes)
    write_json(out / "crossplay.json", res)
    plot_crossplay(
        res["capture_rate"],
        res["pursuers"],
        res["evaders"],
        out / "crossplay.png",
        title="self-play: capture rate, pursuer generation x evader",
    )
    return res["capture_rate"]


def team_scenario(team: str | Sequence[str]) -> dict[str, Any]:
    """The scenario overrides a team (a run folder, a pretrained team's name or a scripted
    name) or a team ensemble (several of them, one drawn per episode) plays on: the trained
    members' own ``scenario_overrides``, which must agree; {} for scripted teams only.

    Raises ValueError when two run folders of an ensemble were trained on other scenarios.
    """
    return team_task(team)[1]


def team_task(team: str | Sequence[str]) -> tuple[str | None, dict[str, Any]]:
    """(the scenario name, its overrides) a team or ensemble plays on (as
    :func:`team_scenario`; the name None for scripted teams only, which play the caller's)."""
    members = [team] if isinstance(team, str | Path) else list(team)
    found: dict[str, Any] | None = None
    name: str | None = None
    first = ""
    for m in members:
        run = Path(m)
        if run.is_dir():
            cfg = load_run_config(run)
        elif str(m) in shipped_teams():  # a pretrained team: the config it was trained with
            cfg = load_policy(str(m)).cfg
        else:
            continue
        base = json.loads(json.dumps(to_dict(cfg)))["scenario_overrides"]
        task = to_dict(load_scenario(cfg.scenario, base))  # the same task in either key form
        base = with_actions(cfg.scenario, base)
        if found is None:
            found, first, first_task, name = base, str(run), task, cfg.scenario
        elif task != first_task:
            raise ValueError(
                f"team ensemble: {run} was trained with scenario {base}, {first} with {found}; "
                "an ensemble's members must share one scenario"
            )
    return name, dict(found or {})


def with_actions(scenario: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """``overrides`` with the action encoding they give on ``scenario`` named explicitly:
    both teams of an env share it, so an attacker config's own ``actions`` must not win
    over the team's (a p1 team plays continuous actions, p2_evader's default is discrete)."""
    if "actions" in overrides:
        return dict(overrides)
    return {**overrides, "actions": load_scenario(scenario, overrides).actions}


def team_label(team: str | Sequence[str]) -> str:
    """A team or an ensemble as one string: its members joined by commas."""
    return str(team) if isinstance(team, str | Path) else ",".join(str(m) for m in team)


def exploit(
    team: str | Sequence[str],
    out: Path,
    budget_steps: int | None = EXPLOIT_BUDGET_STEPS,
    seed: int = 0,
    episodes: int = 500,
    evader_config: str = EVADER_CONFIG,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    budget_episodes: int | None = None,
) -> dict[str, Any]:
    """Train a best-response evader from scratch against the frozen ``team`` (a pursuer run
    folder or a scripted team name, or a team ensemble: a list of them, one member drawn per
    episode per env with equal weights) for ``budget_steps`` env steps and/or
    ``budget_episodes`` training episodes (whichever ends first; no time limit), then measure
    the team's capture rate against it over ``episodes`` episodes.

    For run folders the task is the runs' own scenario (:func:`team_scenario`); scripted teams
    play the evader config's scenario with ``overrides``.
    """
    if not isinstance(team, str | Path):
        team = [str(m) for m in team]
        if len(team) == 1:
            team = team[0]
    name, base = team_task(team)
    scenario = merge_scenario_overrides(base, overrides)
    cfg = load_experiment(
        evader_config,
        {
            **({"scenario": name} if name is not None else {}),  # the team's task, p1 too
            "seed": seed,
            "scenario_overrides": scenario,
            "train.opponent_run": team,
            "train.total_episodes": budget_episodes or 10**9,
            "train.total_env_steps": budget_steps,
            "train.time_limit_s": None,
            "eval.episodes": episodes,
        },
    )
    t0 = time.perf_counter()
    report = run_phase(cfg, out / "evader", progress)
    (res,) = report["pursuers"].values()  # the one opponent: the team (or ensemble)
    curve = exploit_curve(out / "evader", res, report.get("train_env_steps"))
    summary = {
        "team": team_label(team),
        "members": [team] if isinstance(team, str) else team,
        "success_rate": res["success_rate"],
        "success_rate_ci": res["success_rate_ci"],
        "mean_success_steps": res["mean_success_steps"],
        "episodes": res["episodes"],
        "budget_steps": budget_steps,
        "budget_episodes": budget_episodes,
        "train_episodes": report["train_episodes"],
        "seed": seed,
        "evader_run": str(out / "evader"),
        "train_wall_s": report["train_wall_s"],
        "wall_s": round(time.perf_counter() - t0, 1),
        **curve_summary(curve, budget_steps),
        "curve": curve,
    }
    plot_exploit_curves({f"seed {seed}": curve}, out / "exploit_curve.png", team_label(team))
    write_json(out / "exploit.json", summary)
    return summary


def exploit_curve(
    evader_run: Path, final: dict[str, Any], final_steps: int | None
) -> list[dict[str, Any]]:
    """The team's capture rate against the best response as its training goes on: one point
    per periodic evaluation of the evader run (its ``metrics.csv``: ``env_steps``, the capture
    rate over ``train.eval_episodes`` episodes on the fixed evaluation seed, its Wilson
    interval), then the final evaluation (``final``: the eval.json entry) at the budget."""
    points = [
        {
            "env_steps": int(r["env_steps"]),
            "success_rate": float(r["success_rate"]),
            "success_rate_lo": float(r.get("success_rate_lo", r["success_rate"])),
            "success_rate_hi": float(r.get("success_rate_hi", r["success_rate"])),
            "final": False,
        }
        for r in read_metrics(evader_run)
        if "success_rate" in r and "env_steps" in r
    ]
    if final_steps is not None:
        lo, hi = final["success_rate_ci"]
        points.append(
            {
                "env_steps": int(final_steps),
                "success_rate": float(final["success_rate"]),
                "success_rate_lo": float(lo),
                "success_rate_hi": float(hi),
                "final": True,
            }
        )
    return sorted(points, key=lambda p: (p["env_steps"], p["final"]))


def capture_at(curve: Sequence[dict[str, Any]], budget: int) -> float | None:
    """The capture rate of the last point of ``curve`` at or before ``budget`` env steps
    (None when the curve does not reach that far: the attack was shorter)."""
    if not curve or curve[-1]["env_steps"] < budget * 0.98:  # a budget's last batched step
        return None
    # the final evaluation counts at its budget even when the last batched step overshot it
    before = [
        p
        for p in curve
        if p["env_steps"] <= budget or (p.get("final") and p["env_steps"] <= budget * 1.02)
    ]
    return before[-1]["success_rate"] if before else None


def curve_summary(curve: Sequence[dict[str, Any]], budget_steps: int | None) -> dict[str, Any]:
    """What a reader of the curve wants: the capture rate at the standard budgets, and the
    first budget at which capture falls below 90 % and 50 % (None: it never did)."""
    at = {str(b): capture_at(curve, b) for b in CURVE_BUDGETS}
    if budget_steps is not None and str(budget_steps) not in at:
        at[str(budget_steps)] = capture_at(curve, budget_steps)
    below = {}
    for th in CURVE_THRESHOLDS:
        first = next((p["env_steps"] for p in curve if p["success_rate"] < th), None)
        below[f"{int(th * 100)}"] = first
    return {"capture_at_steps": at, "first_steps_below": below}


def plot_exploit_curves(
    curves: dict[str, Sequence[dict[str, Any]]], path: Path, team: str, title: str | None = None
) -> Path:
    """exploit_curve.png: capture rate against the attacker's env steps, one line per attack
    (``title`` replaces the default "exploitability of TEAM")."""
    rows = {k: [{**p, "env_steps_m": p["env_steps"] / 1e6} for p in v] for k, v in curves.items()}
    return plot_learning_curve(
        rows,
        path,
        x="env_steps_m",
        title=title or f"exploitability of {Path(team).name}: capture vs the attacker's budget",
        xlabel="best response's training (million env steps)",
    )


def exploit_seeds(
    team: str | Sequence[str], out: Path, seeds: Sequence[int], **kwargs: Any
) -> dict[str, Any]:
    """:func:`exploit` once per best-response seed, each in ``out/seed<S>``; the result is the
    worst seed's (lowest capture rate: the team's exploitability), with every seed's summary
    under ``per_seed`` and their mean capture rate. Written to ``out/exploit.json``. A single
    seed is plain :func:`exploit` in ``out``."""
    seeds = list(seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"exploit: give one or more distinct seeds, got {seeds}")
    if len(seeds) == 1:
        return exploit(team, out, seed=seeds[0], **kwargs)
    runs = [exploit(team, out / f"seed{s}", seed=s, **kwargs) for s in seeds]
    worst = min(runs, key=lambda r: r["success_rate"])
    budgets = sorted({b for r in runs for b in r["capture_at_steps"]}, key=int)
    worst_at = {}
    for b in budgets:
        vals = [r["capture_at_steps"].get(b) for r in runs]
        worst_at[b] = None if any(v is None for v in vals) else min(vals)
    below = {}
    for th in CURVE_THRESHOLDS:
        firsts = [r["first_steps_below"][f"{int(th * 100)}"] for r in runs]
        hits = [f for f in firsts if f is not None]
        below[f"{int(th * 100)}"] = min(hits) if hits else None
    summary = {
        **{k: v for k, v in worst.items() if k != "curve"},
        "seeds": seeds,
        "mean_success_rate": sum(r["success_rate"] for r in runs) / len(runs),
        # the worst attacker's capture rate at each budget, and the earliest knee of any seed
        "capture_at_steps": worst_at,
        "first_steps_below": below,
        "per_seed": runs,
        "wall_s": round(sum(r["wall_s"] for r in runs), 1),
    }
    plot_exploit_curves(
        {f"seed {r['seed']}": r["curve"] for r in runs},
        out / "exploit_curve.png",
        team_label(team),
    )
    write_json(out / "exploit.json", summary)
    return summary


def load_run_config(run: Path) -> ExperimentConfig:
    """A run folder's experiment config (its config.yaml)."""
    return load_experiment(run / "config.yaml")
