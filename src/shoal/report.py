"""Benchmark tables: statistics over seeds, results.csv, report.md, curves, marl-eval.

Reads the records that :mod:`shoal.bench` collects, one per cell (a JSON-able dict:
``cell`` - the cell's fields: suite, method, seed, n_pursuers, evaders, config (None for a
scripted team), overrides -, ``evaders`` - the final evaluation per evader
(:meth:`shoal.evaluate.EvalResult.summary`) -, ``episodes_to_convergence``,
``train_episodes``, ``train_wall_s`` and ``curve`` - the periodic evaluations), and writes
the outputs of a suite. Intervals over seeds are Student-t intervals (n-1 degrees of freedom)
of the per-seed figures; per-cell intervals are the evaluation's Wilson intervals.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy import stats

from shoal.checkpoint import atomic_write, write_json
from shoal.viz import plot_learning_curve, plot_panels

FLAGSHIP = "MARL-MHSA"  # the method P2's claim is about
P2_VARIANT = "MARL-MHSA (P2)"  # the same method with P2's formulas read literally
COTRAIN_VARIANT = "MARL-MHSA (co-trained)"  # ours, with a live attacker in the pool
# P2's own table (paper-marl-mhsa-pursuit, the comparison table): success %, avg success
# steps, training episodes to convergence, from P2's simulator (reference, not our result).
P2_REPORTED = {
    "MAPPO": (74, 82, 4800),
    "QMIX": (83, 65, 8300),
    "COMA": (89, 72, 9700),
    "AC": (82, 73, 9500),
    "MARL-MHSA": (92, 63, 7500),
}
FLOOR_TEAMS = ("random",)  # scripted, but not a pursuit strategy: out of the mean reduction
P1_CLAIM_REDUCTION = 30.0  # % shorter capture time than non-learning pursuers (P1)


class BudgetLabel(Protocol):
    """What the tables say about a budget: its name (``quick``, ``full``) and a note."""

    @property
    def name(self) -> str:  # noqa: D102
        ...

    @property
    def note(self) -> str:  # noqa: D102
        ...


# -- statistics --------------------------------------------------------------------------------


def t_interval(
    values: list[float], level: float = 0.95
) -> tuple[float, float | None, float | None]:
    """(mean, lo, hi): the mean and its Student-t interval over ``values`` (n-1 degrees of
    freedom); lo and hi are None with fewer than two values."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


# -- outputs -----------------------------------------------------------------------------------

RESULT_FIELDS = [
    "suite",
    "budget",
    "method",
    "kind",
    "seed",
    "n_pursuers",
    "evader",
    "episodes",
    "success",
    "success_lo",
    "success_hi",
    "mean_success_steps",
    "mean_capture_time_s",
    "mean_energy",
    "mean_turn_jerk",
    "episodes_to_convergence",
    "train_episodes",
]
TIMING_FIELDS = ["suite", "budget", "method", "kind", "seed", "n_pursuers", "train_wall_s"]


def _num(x: Any, digits: int = 6) -> str:
    return "" if x is None else (str(x) if isinstance(x, int) else f"{float(x):.{digits}f}")


def result_rows(records: list[dict[str, Any]], budget: str) -> list[dict[str, str]]:
    """results.csv's rows: one per cell and evader (no wall-clock: the file is bitwise
    reproducible across backends and reruns)."""
    rows = []
    for r in records:
        c = r["cell"]
        kind = "scripted" if c["config"] is None else "learned"
        for ev in c["evaders"]:
            s = r["evaders"][ev]
            lo, hi = s["success_rate_ci"]
            rows.append(
                {
                    "suite": c["suite"],
                    "budget": budget,
                    "method": c["method"],
                    "kind": kind,
                    "seed": str(c["seed"]),
                    "n_pursuers": str(c["n_pursuers"]),
                    "evader": ev,
                    "episodes": str(s["episodes"]),
                    "success": _num(s["success_rate"]),
                    "success_lo": _num(lo),
                    "success_hi": _num(hi),
                    "mean_success_steps": _num(s["mean_success_steps"], 3),
                    "mean_capture_time_s": _num(s["mean_capture_time_s"], 3),
                    # P1's other measures (shoal.evaluate; absent from older records)
                    "mean_energy": _num(s.get("mean_energy"), 4),
                    "mean_turn_jerk": _num(s.get("mean_turn_jerk"), 4),
                    "episodes_to_convergence": _num(r["episodes_to_convergence"]),
                    "train_episodes": _num(r["train_episodes"]),
                }
            )
    return rows


def _write_csv(path: Path, fields: list[str], rows: list[dict[str, Any]]) -> None:
    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
            w.writeheader()
            w.writerows(rows)

    atomic_write(path, write)


def _groups(records: list[dict[str, Any]]) -> dict[tuple[str, int], list[dict[str, Any]]]:
    """(method, n_pursuers) -> its records over seeds, in plan order."""
    out: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in records:
        out.setdefault((r["cell"]["method"], r["cell"]["n_pursuers"]), []).append(r)
    return out


def _fmt(values: list[float], scale: float = 1.0, digits: int = 1, clip: bool = False) -> str:
    """``mean [lo, hi]`` (95 % t-interval over seeds) or ``mean`` for one value; n/a if none."""
    if not values:
        return "n/a"
    mean, lo, hi = t_interval([v * scale for v in values])
    if lo is None or hi is None:
        return f"{mean:.{digits}f}"
    lo = max(lo, 0.0)  # every figure here is non-negative
    if clip:
        hi = min(hi, 100.0)
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _values(rs: list[dict[str, Any]], evader: str, key: str) -> list[float]:
    vals = [r["evaders"][evader][key] for r in rs]
    return [float(v) for v in vals if v is not None]


def _success(rs: list[dict[str, Any]], evader: str) -> str:
    return _fmt(_values(rs, evader, "success_rate"), 100.0, clip=True)


def _convergence(rs: list[dict[str, Any]]) -> str:
    if rs[0]["cell"]["config"] is None:
        return "-"
    return _fmt(
        [float(r["episodes_to_convergence"]) for r in rs if r["episodes_to_convergence"]], 1.0, 0
    )


def _header(suite: str, budget: BudgetLabel, records: list[dict[str, Any]]) -> list[str]:
    seeds = sorted({r["cell"]["seed"] for r in records})
    label = budget.name.upper()
    lines = [f"# shoal bench: {suite} ({label} budget)", ""]
    note = budget.note or "a small budget to check the plumbing, not results"
    if budget.name != "full":
        lines += [f"**{label} budget**: {note}.", ""]
    else:
        lines += [f"Budget: {note}.", ""]
    lines += [
        f"Seeds: {', '.join(map(str, seeds))} ({len(seeds)}). Each figure is the mean over "
        "seeds with, from two seeds on, its 95 % Student-t interval over seeds "
        "(t with n-1 degrees of freedom; clipped at 0, and rates at 100); one seed gives no "
        "interval (results.csv has each cell's 95 % Wilson interval). Evaluations: the "
        "deterministic policy on the full task, one episode per env slot.",
        "",
    ]
    return lines


def _wall(rs: list[dict[str, Any]]) -> str:
    if rs[0]["cell"]["config"] is None:
        return "-"
    return f"{sum(float(r['train_wall_s']) for r in rs) / len(rs):.0f}"


def report_p2(
    budget: BudgetLabel, records: list[dict[str, Any]], curves: list[str], protocol: str
) -> str:
    """report.md of the p2-table suite."""
    groups = _groups(records)
    pool = next(
        (r["cell"]["overrides"].get("evader") for r in records if r["cell"]["config"]), None
    )
    evaders = list(records[0]["cell"]["evaders"])
    lines = _header("p2-table", budget, records)
    episodes = sorted({r["evaders"][e]["episodes"] for r in records for e in evaders})
    lines += [
        "P2's protocol: every learned team trains against the evader pool of "
        f"configs/experiments/{protocol}.yaml (`{json.dumps(pool)}`) and is evaluated "
        f"against {', '.join(f'`{e}`' for e in evaders)} "
        f"({'/'.join(map(str, episodes))} episodes each). voronoi and pronav are scripted "
        "reference rows (evaluated, not trained).",
        "",
        "## P2's table: against the adversarial evader",
        "",
        "| method | seeds | success % | avg success steps | episodes to convergence | "
        "train wall-clock (s, mean) | P2: success % | P2: avg success steps | "
        "P2: episodes to convergence |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (method, _), rs in groups.items():
        ref = P2_REPORTED.get(method)
        p2 = [f"{ref[0]}", f"{ref[1]}", f"~{ref[2]:,}"] if ref else ["-", "-", "-"]
        lines.append(
            f"| {method} | {len(rs)} | {_success(rs, 'adversarial')} | "
            f"{_fmt(_values(rs, 'adversarial', 'mean_success_steps'))} | {_convergence(rs)} | "
            f"{_wall(rs)} | " + " | ".join(p2) + " |"
        )
    lines += [
        "",
        "The P2 columns are P2's own numbers, **from P2's simulator** (its comparison table), "
        "not from this one: references, not results of this project. P2 has no MADDPG or "
        "scripted rows. Episodes to convergence as docs/bench.md defines it, on the periodic "
        "evaluations against the training pool.",
        "",
        "## Success % against every evader",
        "",
    ]
    lines += _every_evader_table(groups, evaders)
    lines += [
        "",
        "## P2's claim: MARL-MHSA above every baseline against the adversarial evader",
        "",
    ]
    lines += [_claim(groups), ""]
    lines += _curve_lines(curves)
    return "\n".join(lines) + "\n"


def evader_label(evader: str) -> str:
    """An evader as a table heading: its name, or ``held-out <stem>`` for an actor file."""
    return f"held-out {Path(evader).stem}" if evader.endswith(".pt") else evader


def _every_evader_table(
    groups: dict[tuple[str, int], list[dict[str, Any]]], evaders: list[str]
) -> list[str]:
    """Success % of every method against every evader (mean [t-interval] over seeds), one
    row per evader and a last row with each seed's worst evader (mean over seeds)."""
    methods = [m for m, _ in groups]
    lines = [
        "| evader | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for e in evaders:
        cells = [_success(rs, e) for rs in groups.values()]
        lines.append(f"| {evader_label(e)} | " + " | ".join(cells) + " |")
    worst = [
        _fmt([min(r["evaders"][e]["success_rate"] for e in evaders) for r in rs], 100.0, clip=True)
        for rs in groups.values()
    ]
    lines.append("| **the worst of them (per seed)** | " + " | ".join(worst) + " |")
    return lines


def _claim(groups: dict[tuple[str, int], list[dict[str, Any]]]) -> str:
    """P2's claim (MARL-MHSA above every learned baseline, intervals not overlapping) for the
    flagship and, when the suite ran them, for MARL-MHSA as P2 writes it and co-trained (the
    variants of MARL-MHSA are not each other's baselines)."""
    variants = [
        m for m in (FLAGSHIP, P2_VARIANT, COTRAIN_VARIANT) if any(k == m for k, _ in groups)
    ]
    parts = [_claim_for(groups, m) for m in variants] or [_claim_for(groups, FLAGSHIP)]
    return " ".join(parts)


def _claim_for(groups: dict[tuple[str, int], list[dict[str, Any]]], method: str) -> str:
    ours = next((rs for (m, _), rs in groups.items() if m == method), None)
    others = {
        m: rs
        for (m, _), rs in groups.items()
        if rs[0]["cell"]["config"] is not None and not m.startswith(FLAGSHIP)
    }
    if ours is None or not others:
        return f"Not testable: the suite ran without {method} or without a learned baseline."
    _, lo, _ = t_interval(_values(ours, "adversarial", "success_rate"))
    if lo is None:
        return f"{method}: not testable with one seed (no interval over seeds); run with --seeds 3."
    beaten, not_beaten = [], []
    for m, rs in others.items():
        _, _, hi = t_interval(_values(rs, "adversarial", "success_rate"))
        (beaten if hi is not None and lo > hi else not_beaten).append(m)
    if not not_beaten:
        return (
            f"{method}: holds here: its interval lies above every learned baseline's "
            f"({', '.join(beaten)})."
        )
    return (
        f"{method}: does not hold here: its interval does not lie above those of "
        f"{', '.join(not_beaten)}"
        + (f" (it does above {', '.join(beaten)})" if beaten else "")
        + ". See the learning curves."
    )


def _curve_lines(curves: list[str]) -> list[str]:
    if not curves:
        return []
    lines = [
        "## Learning curves",
        "",
        "Success in the periodic evaluations against the training opponent(s), mean over "
        "seeds with a 95 % t-band over seeds (one seed: that run's Wilson band).",
        "",
    ]
    return lines + [f"![{name}]({name})" for name in curves] + [""]


SCALING_FIGURE = "scaling.png"


def _interval_row(n: int, values: list[float], top: float | None = None) -> dict[str, Any]:
    """The mean and t-interval of ``values`` at team size ``n``, the interval clipped to
    [0, top] (every value plotted is a non-negative quantity; a rate has top 1)."""
    mean, lo, hi = t_interval(values) if values else (None, None, None)
    if lo is not None and hi is not None:
        lo, hi = max(0.0, lo), hi if top is None else min(top, hi)
    return {"n_pursuers": n, "value": mean, "value_lo": lo, "value_hi": hi}


def scaling_panels(
    records: list[dict[str, Any]], evader: str = "adversarial"
) -> list[tuple[str, dict[str, list[dict[str, Any]]]]]:
    """The scaling figure's data: success rate against ``evader``, each seed's lowest
    success rate over every evader its cell was evaluated against (the worst evader, a
    robustness measure), mean success steps against ``evader`` and episodes to convergence,
    per method against team size; each point the mean over
    seeds with its 95 % t-interval (``value``, ``value_lo``, ``value_hi``; no interval with
    one seed, None where no seed has a value, e.g. no capture at all; clipped to the
    quantity's range: a rate to [0, 1], the others to >= 0)."""
    groups = _groups(records)
    panels: list[tuple[str, dict[str, list[dict[str, Any]]]]] = []
    for label, values, top in (
        (f"success rate vs {evader}", lambda rs: _values(rs, evader, "success_rate"), 1.0),
        (
            "success rate vs the worst evader (per seed)",
            lambda rs: [
                min(float(r["evaders"][e]["success_rate"]) for e in r["cell"]["evaders"])
                for r in rs
                if r["cell"]["evaders"]
            ],
            1.0,
        ),
        (
            f"mean success steps vs {evader}",
            lambda rs: _values(rs, evader, "mean_success_steps"),
            None,
        ),
        (
            "episodes to convergence",
            lambda rs: [
                float(r["episodes_to_convergence"]) for r in rs if r["episodes_to_convergence"]
            ],
            None,
        ),
    ):
        curves: dict[str, list[dict[str, Any]]] = {}
        for (method, n), rs in groups.items():
            curves.setdefault(method, []).append(_interval_row(n, values(rs), top))
        panels.append((label, curves))
    return panels


def report_scaling(
    budget: BudgetLabel, records: list[dict[str, Any]], curves: list[str], protocol: str
) -> str:
    """report.md of the scaling suite."""
    groups = _groups(records)
    evaders = list(records[0]["cell"]["evaders"])
    sizes = sorted({n for _, n in groups})
    methods = list(dict.fromkeys(m for m, _ in groups))
    lines = _header("scaling", budget, records)
    lines += [
        f"{', '.join(methods)} at {', '.join(map(str, sizes))} pursuers, trained "
        f"against the evader pool of configs/experiments/{protocol}.yaml (P2's "
        "protocol), evaluated against every evader below.",
        "",
        "| method | pursuers | seeds | "
        + " | ".join(f"success % vs {e}" for e in evaders)
        + " | avg success steps vs adversarial | episodes to convergence | "
        "train wall-clock (s, mean) |",
        "|---|---|---|" + "---|" * len(evaders) + "---|---|---|",
    ]
    for (method, n), rs in sorted(groups.items(), key=lambda kv: kv[0][1]):
        lines.append(
            f"| {method} | {n} | {len(rs)} | "
            + " | ".join(_success(rs, e) for e in evaders)
            + f" | {_fmt(_values(rs, 'adversarial', 'mean_success_steps'))} | "
            f"{_convergence(rs)} | {_wall(rs)} |"
        )
    lines += [
        "",
        "## Against team size",
        "",
        "Success against `adversarial` and against each seed's worst evader (its lowest "
        "success over the evaders above), mean success steps against `adversarial`, and "
        "episodes to convergence, per method against the number of pursuers: mean over seeds "
        "with its 95 % t-interval.",
        "",
        f"![against team size]({SCALING_FIGURE})",
        "",
    ]
    lines += _curve_lines(curves)
    return "\n".join(lines) + "\n"


def report_p1(
    budget: BudgetLabel, records: list[dict[str, Any]], curves: list[str], protocol: str = ""
) -> str:
    """report.md of the p1-scripted suite: capture rate and time, and the reduction."""
    groups = _groups(records)
    evaders = list(records[0]["cell"]["evaders"])
    lines = _header("p1-scripted", budget, records)
    lines += [
        "Learned p1 teams (trained against their configs' evader, `flee`) and every scripted "
        "pursuer team on p1, against every scripted evader. Capture time: mean over the "
        "episodes that ended in a capture (s; p1's dt is 1 s).",
        "",
        "## Capture rate % / capture time (s)",
        "",
        "| team | kind | " + " | ".join(evaders) + " |",
        "|---|---|" + "---|" * len(evaders),
    ]
    for (method, _), rs in groups.items():
        kind = "scripted" if rs[0]["cell"]["config"] is None else "learned"
        cells = [
            f"{_success(rs, e)} / {_fmt(_values(rs, e, 'mean_capture_time_s'), digits=2)}"
            for e in evaders
        ]
        lines.append(f"| {method} | {kind} | " + " | ".join(cells) + " |")
    learned = {m: rs for (m, _), rs in groups.items() if rs[0]["cell"]["config"] is not None}
    scripted = {m: rs for (m, _), rs in groups.items() if rs[0]["cell"]["config"] is None}
    lines += [
        "",
        "## Capture-time reduction of the learned teams, % (P1: 30 % shorter than "
        "non-learning pursuers)",
        "",
        "100 x (1 - t_learned / t_scripted), on the mean capture times over seeds; positive: "
        "the learned team captures sooner. Capture times count successful episodes only, so a "
        "team that rarely captures can show a short time: read them with the capture rates "
        "above. The mean column (and the overall mean) leaves out the random team: a floor, "
        "not a pursuit strategy.",
        "",
        "| learned team | evader | " + " | ".join(scripted) + " | mean |",
        "|---|---|" + "---|" * (len(scripted) + 1),
    ]
    all_red: list[float] = []
    for m, rs in learned.items():
        for e in evaders:
            t_l = _values(rs, e, "mean_capture_time_s")
            reds = []
            cols = []
            for team, s_rs in scripted.items():
                t_s = _values(s_rs, e, "mean_capture_time_s")
                if t_l and t_s:
                    red = 100.0 * (1.0 - (sum(t_l) / len(t_l)) / (sum(t_s) / len(t_s)))
                    if team not in FLOOR_TEAMS:
                        reds.append(red)
                    cols.append(f"{red:+.1f}")
                else:
                    cols.append("n/a")
            all_red += reds
            mean = f"{sum(reds) / len(reds):+.1f}" if reds else "n/a"
            lines.append(f"| {m} | {e} | " + " | ".join(cols) + f" | {mean} |")
    if all_red:
        avg = sum(all_red) / len(all_red)
        verdict = "at least" if avg >= P1_CLAIM_REDUCTION else "less than"
        lines += [
            "",
            f"Mean reduction over every learned team, evader and scripted heuristic: {avg:+.1f} % "
            f"({verdict} P1's {P1_CLAIM_REDUCTION:.0f} %; P1's figure is from its own "
            "experiments, not this simulator).",
        ]
    lines.append("")
    lines += _curve_lines(curves)
    return "\n".join(lines) + "\n"


def mean_curves(
    records: list[dict[str, Any]],
) -> dict[str, list[dict[str, float]]]:
    """Learned method -> its learning curve over seeds: the k-th periodic evaluation of every
    seed averaged (episodes and success), with a 95 % t-band over seeds as
    ``success_rate_lo/hi`` (one seed: its own Wilson band). Curves are cut to the shortest
    seed."""
    out: dict[str, list[dict[str, float]]] = {}
    for (method, _), rs in _groups(records).items():
        runs = [r["curve"] for r in rs if r["curve"]]
        if not runs:
            continue
        k = min(len(c) for c in runs)
        rows = []
        for i in range(k):
            pts = [c[i] for c in runs]
            mean, lo, hi = t_interval([p["success_rate"] for p in pts])
            if lo is None or hi is None:
                lo, hi = pts[0].get("success_rate_lo", mean), pts[0].get("success_rate_hi", mean)
            rows.append(
                {
                    "episodes": sum(p["episodes"] for p in pts) / len(pts),
                    "success_rate": mean,
                    "success_rate_lo": max(0.0, lo),
                    "success_rate_hi": min(1.0, hi),
                }
            )
        out[method] = rows
    return out


def marl_eval_data(suite: str, budget: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    """marl-eval's raw-data structure (its README):
    ``{env: {task: {algo: {"run_<seed>": {"step_<k>": {"step_count": int, metric: [..]},
    ..., "absolute_metrics": {metric: [..]}}}}}}``.

    env ``shoal-<suite>[-<budget>]`` (lower case: marl-eval lower-cases the names it
    looks up); one task per (team size, final evader), ``<N>v1-vs-<evader>``; algos: the
    learned methods (scripted teams have no learning curve). The steps are the periodic
    evaluations (env steps; success against the training opponents, one value per
    evaluation, like a win rate), cut to the same count for every run as marl-eval
    requires; ``absolute_metrics`` is the final evaluation against the task's evader.
    """
    learned = [r for r in records if r["cell"]["config"] is not None and r["curve"]]
    if not learned:
        return {}
    k = min(len(r["curve"]) for r in learned)
    env = f"shoal-{suite}" + ("" if budget == "full" else f"-{budget}")
    data: dict[str, Any] = {env: {}}
    for r in learned:
        c = r["cell"]
        run = {
            f"step_{i}": {
                "step_count": int(p["env_steps"]),
                "success_rate": [float(p["success_rate"])],
            }
            for i, p in enumerate(r["curve"][:k])
        }
        for ev in c["evaders"]:
            task = f"{c['n_pursuers']}v1-vs-{ev}".lower()
            entry = dict(run)
            entry["absolute_metrics"] = {"success_rate": [float(r["evaders"][ev]["success_rate"])]}
            algo = re.sub(r"\s+", "-", c["method"].lower())
            data[env].setdefault(task, {}).setdefault(algo, {})[f"run_{c['seed']}"] = entry
    return data


# -- exploitability (p2-exploit) ------------------------------------------------------------------

EXPLOIT_FIELDS = [
    "suite",
    "budget",
    "method",
    "kind",
    "team_seed",
    "attack_seed",
    "budget_steps",
    "episodes",
    "success",
    "success_lo",
    "success_hi",
    "first_steps_below_90",
    "first_steps_below_50",
]


def _exploit_budgets(records: list[dict[str, Any]]) -> list[int]:
    """The attacker budgets (env steps) every attack reached, in order."""
    keys: set[int] | None = None
    for r in records:
        for a in r["attacks"]:
            reached = {int(k) for k, v in a["capture_at_steps"].items() if v is not None}
            keys = reached if keys is None else keys & reached
    return sorted(keys or ())


def exploit_rows(records: list[dict[str, Any]], budget: str) -> list[dict[str, str]]:
    """results.csv of p2-exploit: one row per (team seed, attacker seed), with the capture
    rate read off the curve at each budget it reached (``capture_at_<steps>``)."""
    budgets = _exploit_budgets(records)
    rows = []
    for r in records:
        c = r["cell"]
        for a in r["attacks"]:
            lo, hi = a["success_rate_ci"]
            row = {
                "suite": c["suite"],
                "budget": budget,
                "method": c["method"],
                "kind": "scripted" if c["config"] is None else "learned",
                "team_seed": str(c["seed"]),
                "attack_seed": str(a["seed"]),
                "budget_steps": _num(a["budget_steps"]),
                "episodes": str(a["episodes"]),
                "success": _num(a["success_rate"]),
                "success_lo": _num(lo),
                "success_hi": _num(hi),
                "first_steps_below_90": _num(a["first_steps_below"]["90"]),
                "first_steps_below_50": _num(a["first_steps_below"]["50"]),
            }
            row.update({f"capture_at_{b}": _num(a["capture_at_steps"][str(b)]) for b in budgets})
            rows.append(row)
    return rows


def _first_below(rs: list[dict[str, Any]], th: str) -> str:
    """The range over attacks of the first attacker budget where capture fell below th %."""
    firsts = [a["first_steps_below"][th] for r in rs for a in r["attacks"]]
    fell = [f / 1e6 for f in firsts if f is not None]
    if not fell:
        return "never"
    text = f"{min(fell):.2f}M" if len(fell) == 1 else f"{min(fell):.2f}-{max(fell):.2f}M"
    return text + (f" ({len(firsts) - len(fell)} never)" if len(fell) < len(firsts) else "")


def report_exploit(budget: BudgetLabel, records: list[dict[str, Any]], curve_png: str) -> str:
    """report.md of the p2-exploit suite."""
    budgets = _exploit_budgets(records)
    n_attacks = len(records[0]["attacks"]) if records else 0
    lines = _header("p2-exploit", budget, records)
    lines += [
        "Exploitability: every team is attacked by fresh best-response evaders (MARL-MHSA, "
        f"`shoal exploit`, {n_attacks} attacker seeds per team seed), trained from scratch "
        "against the frozen team. A cell is the team's capture rate against the **worst** of "
        "its attackers at that attacker budget (their periodic evaluations on a fixed seed; "
        "the final figure is a 500-episode evaluation at the full budget), mean over team "
        "seeds.",
        "",
        "| team | team seeds | "
        + " | ".join(f"capture at {b / 1e6:g}M" for b in budgets)
        + " | first < 90 % | first < 50 % | attacker training (s, mean) |",
        "|---|---:|" + "---:|" * len(budgets) + "---|---|---:|",
    ]
    for (method, _n), rs in _groups(records).items():
        cells = []
        for b in budgets:
            worst = [min(a["capture_at_steps"][str(b)] for a in r["attacks"]) for r in rs]
            cells.append(_fmt(worst, 100.0, clip=True) + " %")
        walls = [a["train_wall_s"] for r in rs for a in r["attacks"]]
        lines.append(
            f"| {method} | {len(rs)} | "
            + " | ".join(cells)
            + f" | {_first_below(rs, '90')} | {_first_below(rs, '50')} | "
            + f"{sum(walls) / max(len(walls), 1):.0f} |"
        )
    lines += [
        "",
        "Capture against the worst attacker as the attackers train (mean over team seeds, "
        "95 % t-band), and every attack's curve:",
        "",
        f"![capture against the attacker's budget]({curve_png})",
        "",
        "![every attack](exploit_curves_all.png)",
        "",
    ]
    return "\n".join(lines)


def _with_missing(text: str, missing: Sequence[str], total: int) -> str:
    """The report's text with, under its title, the line that says it is partial."""
    if not missing:
        return text
    title, _, rest = text.partition("\n\n")
    note = (
        f"**Partial**: {total - len(missing)} of {total} cells finished; not yet: "
        f"{', '.join(missing)} (the tables below cover the finished cells only)."
    )
    return f"{title}\n\n{note}\n\n{rest}"


def worst_attack_curves(
    records: list[dict[str, Any]], step_m: float = 0.05
) -> dict[str, list[dict[str, float]]]:
    """Team -> its capture rate against its worst attacker as the attackers train: every
    attack's curve interpolated onto a common grid of attacker budgets (every ``step_m``
    million env steps, up to the shortest attack), the minimum over each team seed's attacks,
    then the mean over team seeds with a 95 % t-band (``success_rate_lo/hi``; none with one
    seed). The grid runs from the latest first point of the curves (a curve's first
    evaluation comes some steps in; before it nothing was measured) to the shortest attack,
    both ends included; a team seed with an attack that has no curve is left out (its worst
    attacker is unknown). Rows: ``env_steps_m``, ``success_rate`` and the band."""
    out: dict[str, list[dict[str, float]]] = {}
    for (method, _), rs in _groups(records).items():
        attacks = [[a["curve"] for a in r["attacks"]] for r in rs]
        attacks = [seed for seed in attacks if seed and all(seed)]
        if not attacks:
            continue
        start = max(c[0]["env_steps"] for seed in attacks for c in seed) / 1e6
        end = min(c[-1]["env_steps"] for seed in attacks for c in seed) / 1e6
        if start > end:  # no budget that every attack has a measurement around
            continue
        inner = np.arange(math.ceil(start / step_m - 1e-9) * step_m, end + 1e-9, step_m)
        grid = np.unique(np.concatenate([[start], inner, [end]]).round(9))
        worst = []
        for seed in attacks:
            each = [
                np.interp(
                    grid,
                    [p["env_steps"] / 1e6 for p in c],
                    [p["success_rate"] for p in c],
                )
                for c in seed
            ]
            worst.append(np.min(each, axis=0))
        rows = []
        for i, x in enumerate(grid):
            mean, lo, hi = t_interval([float(w[i]) for w in worst])
            row = {"env_steps_m": float(x), "success_rate": mean}
            if lo is not None and hi is not None:
                row.update(success_rate_lo=max(0.0, lo), success_rate_hi=min(1.0, hi))
            rows.append(row)
        out[method] = rows
    return out


def write_exploit_outputs(
    out: Path, budget: BudgetLabel, records: list[dict[str, Any]], missing: Sequence[str] = ()
) -> dict[str, str]:
    """results.csv, report.md, exploit_curves.png (per team: the mean over team seeds of the
    capture against the worst attacker, with its t-band) and exploit_curves_all.png (every
    attack's curve, one panel per team) of the p2-exploit suite (``missing``: the keys of
    the planned cells not finished yet, named in the report)."""
    out.mkdir(parents=True, exist_ok=True)
    rows = exploit_rows(records, budget.name)
    fields = EXPLOIT_FIELDS + [f"capture_at_{b}" for b in _exploit_budgets(records)]
    _write_csv(out / "results.csv", fields, rows)
    plot_learning_curve(
        worst_attack_curves(records),
        out / "exploit_curves.png",
        x="env_steps_m",
        title=f"p2-exploit ({budget.name} budget): capture vs the worst attacker's budget",
        xlabel="best response's training (million env steps)",
        ylabel="capture rate, worst attacker (mean over team seeds)",
    )
    panels = [
        (
            f"capture rate: {method}",
            {
                f"s{r['cell']['seed']} a{a['seed']}": [
                    {"env_steps_m": p["env_steps"] / 1e6, "value": p["success_rate"]}
                    for p in a["curve"]
                ]
                for r in rs
                for a in r["attacks"]
            },
        )
        for (method, _), rs in _groups(records).items()
    ]
    plot_panels(
        panels,
        out / "exploit_curves_all.png",
        x="env_steps_m",
        xlabel="best response's training (million env steps)",
        title=f"p2-exploit ({budget.name} budget): every attack",
        dodge=0.0,
        markers=False,
    )
    text = _with_missing(
        report_exploit(budget, records, "exploit_curves.png"),
        list(missing),
        len(records) + len(missing),
    )
    atomic_write(out / "report.md", lambda p: p.write_text(text))
    return {
        "results.csv": str(out / "results.csv"),
        "exploit_curves.png": str(out / "exploit_curves.png"),
        "exploit_curves_all.png": str(out / "exploit_curves_all.png"),
        "report.md": str(out / "report.md"),
        "records.jsonl": write_records(out, records),
    }


def write_records(out: Path, records: list[dict[str, Any]]) -> str:
    """``out/records.jsonl``: every cell record behind the outputs, one JSON object a line
    (what each cell's cell.json holds), so the tables and figures can be written again, or
    the suite continued, from the committed file alone (``shoal bench --restore``)."""
    path = out / "records.jsonl"
    text = "".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records)
    atomic_write(path, lambda p: p.write_text(text))
    return str(path)


def write_outputs(
    out: Path,
    suite: str,
    budget: BudgetLabel,
    records: list[dict[str, Any]],
    protocol: str = "p2_mhsa",
    missing: Sequence[str] = (),
) -> dict[str, str]:
    """results.csv, timings.csv, report.md, learning-curve PNGs and marl_eval.json of
    ``suite``'s cell ``records`` in ``out`` (``protocol``: the config whose evader pool the
    p2 cells trained against, named in the report; ``missing``: the keys of the planned
    cells not finished yet, which the report names as such); returns name -> path."""
    if suite == "p2-exploit":
        return write_exploit_outputs(out, budget, records, missing)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, str] = {}
    _write_csv(out / "results.csv", RESULT_FIELDS, result_rows(records, budget.name))
    paths["results.csv"] = str(out / "results.csv")
    timings = [
        {
            "suite": r["cell"]["suite"],
            "budget": budget.name,
            "method": r["cell"]["method"],
            "kind": "scripted" if r["cell"]["config"] is None else "learned",
            "seed": r["cell"]["seed"],
            "n_pursuers": r["cell"]["n_pursuers"],
            "train_wall_s": r["train_wall_s"],
        }
        for r in records
    ]
    _write_csv(out / "timings.csv", TIMING_FIELDS, timings)
    paths["timings.csv"] = str(out / "timings.csv")
    curves: list[str] = []
    sizes = sorted({r["cell"]["n_pursuers"] for r in records})
    for n in sizes:
        subset = [r for r in records if r["cell"]["n_pursuers"] == n]
        mc = mean_curves(subset)
        if not mc:
            continue
        name = "learning_curves.png" if len(sizes) == 1 else f"learning_curves_n{n}.png"
        plot_learning_curve(
            mc,
            out / name,
            title=f"{suite}, {n} pursuers ({budget.name} budget): success vs training episodes",
            ylabel="capture rate vs the training opponents",
        )
        curves.append(name)
        paths[name] = str(out / name)
    for stale in out.glob("learning_curves*.png"):  # an earlier (partial) report's sizes
        if stale.name not in curves:
            stale.unlink()
    if suite == "scaling":
        plot_panels(
            scaling_panels(records),
            out / SCALING_FIGURE,
            x="n_pursuers",
            xlabel="pursuers",
            title=f"scaling ({budget.name} budget): against team size",
        )
        paths[SCALING_FIGURE] = str(out / SCALING_FIGURE)
    writer = {"p2-table": report_p2, "scaling": report_scaling, "p1-scripted": report_p1}[suite]
    text = _with_missing(
        writer(budget, records, curves, protocol), list(missing), len(records) + len(missing)
    )
    atomic_write(out / "report.md", lambda p: p.write_text(text))
    paths["report.md"] = str(out / "report.md")
    data = marl_eval_data(suite, budget.name, records)
    write_json(out / "marl_eval.json", data, indent=1)
    paths["marl_eval.json"] = str(out / "marl_eval.json")
    paths["records.jsonl"] = write_records(out, records)
    return paths


__all__ = [
    "FLAGSHIP",
    "P1_CLAIM_REDUCTION",
    "P2_REPORTED",
    "RESULT_FIELDS",
    "TIMING_FIELDS",
    "BudgetLabel",
    "marl_eval_data",
    "mean_curves",
    "report_p1",
    "report_p2",
    "report_scaling",
    "result_rows",
    "t_interval",
    "write_outputs",
    "write_records",
]
