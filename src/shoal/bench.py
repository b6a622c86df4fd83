"""``shoal bench``: the papers' comparisons as method x seed matrices, local or on Ray (SPEC 5, 7).

Suites
------
* ``p2-table``: P2's table. MARL-MHSA, AC (no attention), MAPPO, QMIX, COMA and MADDPG on p2
  (discrete actions: every one of them learns them; MADDPG through Gumbel-softmax), each trained
  with P2's protocol, against the adversarial evader pool of ``configs/experiments/p2_mhsa.yaml``
  (read from that config), and evaluated against ``adversarial``, ``sampling`` and ``flee``;
  the scripted ``voronoi`` and ``pronav`` teams are reference rows (evaluated, not trained).
* ``scaling``: MARL-MHSA, AC and MADDPG at 3, 5 and 8 pursuers, the same protocol.
* ``p1-scripted``: the learned p1 teams (``p1_maddpg``, ``p1_mappo``) and every scripted
  pursuer team against every scripted evader on p1: capture rate, capture time and the
  learned teams' capture-time reduction (P1 claims 30 %).

One cell per (method, seed[, team size]); each learned cell is a normal training run folder,
``DIR/cells/<suite>/<method>[-n<N>]-s<seed>``, trained and evaluated by
:func:`shoal.train.selfplay.run_phase` (the one "train to the end, resuming, then evaluate"
helper), so a finished cell is skipped and a killed one resumes from its checkpoint. The
driver keeps what each cell returned in ``cell.json`` beside it (the tables are built from
those, so a Ray worker's run folder may live on another machine) and writes, per suite,
``DIR/<suite>/``: ``results.csv`` (one row per cell and evader; bitwise reproducible, hence
no wall-clock in it), ``timings.csv`` (the wall-clock per cell), ``report.md``, learning
curves with bands over seeds (PNG) and ``marl_eval.json`` (marl-eval's raw-data format).

Budgets: ``full`` is each config's own episode budget without its time limit (a wall-clock
limit makes a cell's length depend on the machine's load); ``quick`` trains a few hundred
episodes per cell, to check the plumbing in minutes: every output says so.

Backends: ``local`` runs every cell in a fresh process (spawned, one torch thread), ``jobs``
at a time; ``ray`` makes each cell a Ray task (``num_cpus=1``, a fresh worker process per
task) on a local instance or, with ``address``, on an existing cluster. Cells are
deterministic, so both give the same ``results.csv``.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
import os
import re
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from scipy import stats
from tqdm.auto import tqdm

from shoal.algos.base import algorithm_class
from shoal.checkpoint import atomic_write
from shoal.config import load_experiment, load_scenario
from shoal.evaluate import env_factory, run_episodes, team_policy
from shoal.logs import read_metrics
from shoal.make import pursuer_names
from shoal.policies.evaders import EVADERS
from shoal.train.selfplay import Interrupted, run_phase
from shoal.viz import plot_learning_curve

SUITES = ("p2-table", "scaling", "p1-scripted")
BACKENDS = ("local", "ray")
PROTOCOL_CONFIG = "p2_mhsa"  # P2's protocol: its `evader:` pool trains every learned p2 cell
P2_EVADERS = ("adversarial", "sampling", "flee")
P2_METHODS = {  # row label -> (folder slug, experiment config)
    "MARL-MHSA": ("mhsa", "p2_mhsa"),
    "AC": ("ac", "p2_ac"),
    "MAPPO": ("mappo", "p2_mappo"),
    "QMIX": ("qmix", "p2_qmix"),
    "COMA": ("coma", "p2_coma"),
    "MADDPG": ("maddpg", "p2_maddpg"),
}
P2_SCRIPTED = ("voronoi", "pronav")
SCALING_METHODS = ("MARL-MHSA", "AC", "MADDPG")
SCALING_SIZES = (3, 5, 8)
P1_METHODS = {"MADDPG": ("maddpg", "p1_maddpg"), "MAPPO": ("mappo", "p1_mappo")}
P1_REFERENCE_CONFIG = "p1_maddpg"
SCRIPTED_EVAL_SEED = 20_000  # finish_run's evaluation seed: scripted seed 0 meets the same spawns
# P2's own table (paper-marl-mhsa-pursuit, the comparison table): success %, avg success
# steps, training episodes to convergence, from P2's simulator (reference, not our result).
P2_REPORTED = {
    "MAPPO": (74, 82, 4800),
    "QMIX": (83, 65, 8300),
    "COMA": (89, 72, 9700),
    "AC": (82, 73, 9500),
    "MARL-MHSA": (92, 63, 7500),
}
P1_CLAIM_REDUCTION = 30.0  # % shorter capture time than non-learning pursuers (P1)
CURVE_KEYS = (
    "episodes",
    "env_steps",
    "success_rate",
    "success_rate_lo",
    "success_rate_hi",
    "mean_success_steps",
)


class BenchError(RuntimeError):
    """A benchmark cannot run as asked, or some of its cells failed."""


@dataclass(frozen=True)
class Budget:
    """How long each learned cell trains: experiment overrides per scenario (``p1``, ``p2``)
    and, on top of them, per experiment config (``p2_mappo``, ...), and the label every
    output carries (``quick`` or ``full``)."""

    name: str
    overrides: dict[str, dict[str, Any]]
    note: str = ""


QUICK = Budget(
    "quick",
    {
        "p2": {
            "train.total_episodes": 300,
            "train.eval_every": 100,
            "train.eval_episodes": 50,
            "eval.episodes": 100,
            "train.time_limit_s": None,
        },
        "p1": {
            "train.total_episodes": 1500,
            "train.eval_every": 250,
            "train.eval_episodes": 50,
            "eval.episodes": 100,
            "train.time_limit_s": None,
        },
    },
    "a few hundred training episodes per cell, to check the plumbing in minutes; these "
    "numbers are not the benchmark's results",
)
FULL = Budget(
    "full",
    {"p2": {"train.time_limit_s": None}, "p1": {"train.time_limit_s": None}},
    "each config's own episode budget (its time limit dropped: cells must not depend on the "
    "machine's load)",
)
BUDGETS = {"quick": QUICK, "full": FULL}


@dataclass(frozen=True)
class Cell:
    """One unit of work: a learned team trained and evaluated, or a scripted team evaluated.

    Self-contained (it travels to a worker process or a Ray task): ``config`` and
    ``overrides`` give the experiment of a learned cell; a scripted cell (``config`` None)
    plays ``team`` on ``scenario`` with ``scenario_overrides`` for ``episodes`` episodes per
    evader.
    """

    suite: str
    method: str  # the row label
    seed: int
    key: str  # the folder name under DIR/cells/<suite>/
    n_pursuers: int
    evaders: tuple[str, ...]
    config: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    team: str | None = None
    scenario: str = "p2"
    scenario_overrides: dict[str, Any] = field(default_factory=dict)
    episodes: int = 200

    @property
    def kind(self) -> str:
        """``learned`` or ``scripted``."""
        return "scripted" if self.config is None else "learned"


# -- the plan -----------------------------------------------------------------------------------


def suite_methods(suite: str) -> list[str]:
    """The row labels of ``suite`` (learned methods first, then scripted teams)."""
    if suite == "p2-table":
        return [*P2_METHODS, *P2_SCRIPTED]
    if suite == "scaling":
        return list(SCALING_METHODS)
    if suite == "p1-scripted":
        return [*P1_METHODS, *pursuer_names()]
    raise BenchError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")


def _pick(suite: str, methods: Iterable[str] | None) -> list[str]:
    known = suite_methods(suite)
    if methods is None:
        return known
    by_name = {m.lower(): m for m in known}
    by_name.update({slug: m for m, (slug, _) in {**P2_METHODS, **P1_METHODS}.items()})
    picked = []
    for m in methods:
        label = by_name.get(m.strip().lower())
        if label is None or label not in known:
            raise BenchError(f"--methods: {m!r} is not in suite {suite} ({', '.join(known)})")
        picked.append(label)
    return [m for m in known if m in picked]


def _learned_cell(
    suite: str,
    label: str,
    slug: str,
    config: str,
    seed: int,
    budget: Budget,
    evaders: tuple[str, ...],
    extra: dict[str, Any],
    n: int | None = None,
) -> Cell:
    base = load_experiment(config)
    over: dict[str, Any] = {
        "seed": seed,
        "eval.evaders": list(evaders),
        **extra,
        **budget.overrides.get(base.scenario, {}),
        **budget.overrides.get(config, {}),
    }
    if n is not None:
        over["scenario_overrides.n_pursuers"] = n
    cfg = load_experiment(config, over)
    # discrete actions where the method needs them (every p2 config asks for them already)
    caps = algorithm_class(cfg.algo.name).capabilities
    actions = load_scenario(cfg.scenario, cfg.scenario_overrides).actions
    if (actions == "continuous" and not caps.continuous) or (
        actions == "discrete" and not caps.discrete
    ):
        over["scenario_overrides.actions"] = "discrete" if caps.discrete else "continuous"
        cfg = load_experiment(config, over)
    if "evader" in extra and cfg.evader != extra["evader"]:
        raise BenchError(f"{config}: the evader pool did not take ({cfg.evader!r})")
    scen = load_scenario(cfg.scenario, cfg.scenario_overrides)
    key = f"{slug}-n{n}-s{seed}" if n is not None else f"{slug}-s{seed}"
    return Cell(suite, label, seed, key, scen.n_pursuers, evaders, config=config, overrides=over)


def _scripted_cell(suite: str, team: str, seed: int, ref: Any, evaders: tuple[str, ...]) -> Cell:
    scen = load_scenario(ref.scenario, ref.scenario_overrides)
    return Cell(
        suite,
        team,
        seed,
        f"{team}-s{seed}",
        scen.n_pursuers,
        evaders,
        team=team,
        scenario=ref.scenario,
        scenario_overrides=dict(ref.scenario_overrides),
        episodes=ref.eval.episodes,
    )


def plan(
    suite: str, seeds: int = 3, budget: Budget = FULL, methods: Iterable[str] | None = None
) -> list[Cell]:
    """Every cell of ``suite`` for seeds 0..seeds-1 (validated: a bad name fails here)."""
    if seeds < 1:
        raise BenchError(f"--seeds must be >= 1, got {seeds}")
    picked = _pick(suite, methods)
    cells: list[Cell] = []
    if suite in ("p2-table", "scaling"):
        pool = load_experiment(PROTOCOL_CONFIG).evader
        extra = {"evader": pool}
        ref = load_experiment(PROTOCOL_CONFIG, budget.overrides.get("p2", {}))
        sizes: tuple[int | None, ...] = SCALING_SIZES if suite == "scaling" else (None,)
        for label in picked:
            for n in sizes:
                for seed in range(seeds):
                    if label in P2_METHODS:
                        slug, config = P2_METHODS[label]
                        cells.append(
                            _learned_cell(
                                suite, label, slug, config, seed, budget, P2_EVADERS, extra, n
                            )
                        )
                    else:
                        cells.append(_scripted_cell(suite, label, seed, ref, P2_EVADERS))
    else:
        evaders = tuple(EVADERS)
        ref = load_experiment(P1_REFERENCE_CONFIG, budget.overrides.get("p1", {}))
        for label in picked:
            for seed in range(seeds):
                if label in P1_METHODS:
                    slug, config = P1_METHODS[label]
                    cells.append(
                        _learned_cell(suite, label, slug, config, seed, budget, evaders, {})
                    )
                else:
                    cells.append(_scripted_cell(suite, label, seed, ref, evaders))
    return cells


# -- one cell (runs in a worker process) ----------------------------------------------------------


def cell_dir(root: str | Path, cell: Cell) -> Path:
    """DIR/cells/<suite>/<key>: the cell's run folder."""
    return Path(root) / "cells" / cell.suite / cell.key


def _quiet(*_: Any) -> None:
    pass


def _evaluate_scripted(cell: Cell, run_dir: Path) -> dict[str, Any]:
    done = run_dir / "eval.json"
    if done.is_file():
        return json.loads(done.read_text())
    eval_seed = SCRIPTED_EVAL_SEED + 1000 * cell.seed
    table = {}
    for evader in cell.evaders:
        res = run_episodes(
            env_factory(cell.scenario, cell.scenario_overrides, evader=evader),
            team_policy(cell.team, "pursuer", eval_seed),
            cell.episodes,
            seed=eval_seed,
            record=False,
            progress=False,
        )
        table[evader] = res.summary()
    report = {
        "pursuers": cell.team,
        "team": "pursuer",
        "scenario": cell.scenario,
        "scenario_overrides": cell.scenario_overrides,
        "seed": cell.seed,
        "eval_seed": eval_seed,
        "train_episodes": 0,
        "train_wall_s": 0.0,
        "episodes_to_convergence": None,
        "evaders": table,
    }
    atomic_write(done, lambda p: p.write_text(json.dumps(report, indent=2)))
    return report


def run_cell(cell: Cell, root: str) -> dict[str, Any]:
    """Train (resuming) and evaluate a learned cell, or evaluate a scripted one, in
    ``root``; returns the cell's record (JSON-able: the final evaluation per evader, the
    learning curve, episodes to convergence, wall-clock). Meant for a fresh process."""
    torch.set_num_threads(1)
    run_dir = cell_dir(root, cell)
    if cell.config is None:
        report = _evaluate_scripted(cell, run_dir)
    else:
        cfg = load_experiment(cell.config, cell.overrides)
        report = run_phase(cfg, run_dir, progress=False, log=_quiet)
    curve = [{k: r[k] for k in CURVE_KEYS if k in r} for r in read_metrics(run_dir)]
    return {
        "cell": _plain(asdict(cell)),
        "evaders": {ev: report["evaders"][ev] for ev in cell.evaders},
        "episodes_to_convergence": report.get("episodes_to_convergence"),
        "train_episodes": report.get("train_episodes", 0),
        "train_wall_s": report.get("train_wall_s", 0.0),
        "curve": curve,
    }


def _plain(data: Any) -> Any:
    """Through JSON and back (tuples become lists), so saved and planned cells compare."""
    return json.loads(json.dumps(data))


# -- backends ----------------------------------------------------------------------------------


@contextmanager
def _one_thread_env() -> Any:
    """OMP/MKL at one thread in the processes spawned inside (restored after)."""
    keys = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_local(
    todo: list[Cell], root: str, jobs: int, done: Callable[[Cell, Any, BaseException | None], None]
) -> None:
    ctx = multiprocessing.get_context("spawn")
    with (
        _one_thread_env(),
        ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1) as pool,
    ):
        futures = {pool.submit(run_cell, c, root): c for c in todo}
        try:
            for fut in as_completed(futures):
                exc = fut.exception()
                done(futures[fut], None if exc else fut.result(), exc)
        except (KeyboardInterrupt, Interrupted):
            # a Ctrl-C reaches the cells too: each running one saves its checkpoint and stops
            for fut in futures:
                fut.cancel()
            raise Interrupted(f"{root} (the running cells saved their checkpoints)") from None


def missing_ray() -> str | None:
    """None when Ray can be imported, else the one-line reason (naming the extra)."""
    try:
        import ray  # noqa: F401, PLC0415 - optional extra, imported only for --backend ray
    except ImportError:
        return "--backend ray needs the ray extra: pip install 'shoal[ray]'"
    return None


def _run_ray(
    todo: list[Cell],
    root: str,
    address: str | None,
    done: Callable[[Cell, Any, BaseException | None], None],
) -> None:
    reason = missing_ray()
    if reason:
        raise BenchError(reason)
    import ray  # noqa: PLC0415 - optional extra

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, log_to_driver=False)
    # one CPU per cell, and a fresh worker process for every cell (max_calls=1), as locally
    task = ray.remote(num_cpus=1, max_calls=1)(run_cell)
    pending = {task.remote(c, root): c for c in todo}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                cell = pending.pop(ref)
                try:
                    done(cell, ray.get(ref), None)
                except ray.exceptions.RayTaskError as exc:
                    done(cell, None, exc.as_instanceof_cause())
    except (KeyboardInterrupt, Interrupted):
        for ref in pending:
            ray.cancel(ref)  # a KeyboardInterrupt in the task: the cell checkpoints and stops
        raise Interrupted(f"{root} (the running cells saved their checkpoints)") from None
    finally:
        if started:
            ray.shutdown()


# -- the driver --------------------------------------------------------------------------------


def _saved_record(root: Path, cell: Cell) -> dict[str, Any] | None:
    path = cell_dir(root, cell) / "cell.json"
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    if record.get("cell") != _plain(asdict(cell)):
        raise BenchError(
            f"{path.parent} holds a cell with other settings (another budget or config); "
            "use another --out"
        )
    return record


def run_bench(
    suite: str,
    out: str | Path,
    seeds: int = 3,
    budget: Budget | str = FULL,
    backend: str = "local",
    address: str | None = None,
    methods: Iterable[str] | None = None,
    jobs: int = 1,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run (or continue) ``suite`` into ``out`` and write its outputs; returns a summary
    {"ran": [keys], "skipped": [keys], "outputs": {name: path}}. BenchError if some cells
    failed (the others are kept), :class:`~shoal.train.selfplay.Interrupted` on Ctrl-C."""
    budget = BUDGETS[budget] if isinstance(budget, str) else budget
    if backend not in BACKENDS:
        raise BenchError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "ray" and missing_ray():
        raise BenchError(missing_ray())
    if jobs < 1:
        raise BenchError(f"--jobs must be >= 1, got {jobs}")
    root = Path(out).resolve()
    cells = plan(suite, seeds, budget, methods)
    records: dict[str, dict[str, Any]] = {}
    for c in cells:
        saved = _saved_record(root, c)
        if saved is not None:
            records[c.key] = saved
    todo = [c for c in cells if c.key not in records]
    skipped = [c.key for c in cells if c.key in records]
    log(
        f"bench {suite} ({budget.name} budget, {seeds} seed(s), {backend}): {len(cells)} cells, "
        f"{len(skipped)} done already, {len(todo)} to run -> {root}"
    )
    bar = tqdm(
        total=len(cells),
        initial=len(skipped),
        desc=f"{suite} [{budget.name}]",
        unit="cell",
        disable=not progress,
        dynamic_ncols=True,
    )
    failed: list[str] = []

    def done(cell: Cell, record: dict[str, Any] | None, exc: BaseException | None) -> None:
        if isinstance(exc, Interrupted | KeyboardInterrupt):
            raise Interrupted(str(cell_dir(root, cell)))
        if exc is not None or record is None:
            failed.append(f"{cell.key}: {exc}")
            bar.write(f"cell {cell.key} failed: {exc}")
        else:
            path = cell_dir(root, cell) / "cell.json"
            atomic_write(path, lambda p: p.write_text(json.dumps(record, indent=1)))
            records[cell.key] = record
            main = record["evaders"][cell.evaders[0]]["success_rate"]
            bar.set_postfix_str(f"{cell.key}: {main:.0%} vs {cell.evaders[0]}")
        bar.update(1)

    try:
        if todo and backend == "local":
            _run_local(todo, str(root), jobs, done)
        elif todo:
            _run_ray(todo, str(root), address, done)
    finally:
        bar.close()
    if failed:
        raise BenchError(f"{len(failed)} cell(s) failed (rerun to retry): " + "; ".join(failed))
    outputs = write_outputs(root / suite, suite, budget, [records[c.key] for c in cells])
    return {"ran": [c.key for c in todo], "skipped": skipped, "outputs": outputs}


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
    if clip:
        lo, hi = max(lo, 0.0), min(hi, 100.0)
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


def _header(suite: str, budget: Budget, records: list[dict[str, Any]]) -> list[str]:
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
        "(t with n-1 degrees of freedom; rates clipped to [0, 100]); one seed gives no "
        "interval (results.csv has each cell's 95 % Wilson interval). Evaluations: the "
        "deterministic policy on the full task, one episode per env slot.",
        "",
    ]
    return lines


def _wall(rs: list[dict[str, Any]]) -> str:
    if rs[0]["cell"]["config"] is None:
        return "-"
    return f"{sum(float(r['train_wall_s']) for r in rs) / len(rs):.0f}"


def report_p2(budget: Budget, records: list[dict[str, Any]], curves: list[str]) -> str:
    """report.md of the p2-table suite."""
    groups = _groups(records)
    pool = next(
        (r["cell"]["overrides"].get("evader") for r in records if r["cell"]["config"]), None
    )
    lines = _header("p2-table", budget, records)
    episodes = sorted({r["evaders"][e]["episodes"] for r in records for e in P2_EVADERS})
    lines += [
        "P2's protocol: every learned team trains against the evader pool of "
        f"configs/experiments/{PROTOCOL_CONFIG}.yaml (`{json.dumps(pool)}`) and is evaluated "
        f"against {', '.join(f'`{e}`' for e in P2_EVADERS)} "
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
        "scripted rows. Episodes to convergence: SPEC 5's definition on the periodic "
        "evaluations against the training pool.",
        "",
        "## Success % against every evader",
        "",
        "| method | " + " | ".join(P2_EVADERS) + " |",
        "|---|" + "---|" * len(P2_EVADERS),
    ]
    for (method, _), rs in groups.items():
        lines.append(f"| {method} | " + " | ".join(_success(rs, e) for e in P2_EVADERS) + " |")
    lines += [
        "",
        "## P2's claim: MARL-MHSA above every baseline against the adversarial evader",
        "",
    ]
    lines += [_claim(groups), ""]
    lines += _curve_lines(curves)
    return "\n".join(lines) + "\n"


def _claim(groups: dict[tuple[str, int], list[dict[str, Any]]]) -> str:
    ours = next((rs for (m, _), rs in groups.items() if m == "MARL-MHSA"), None)
    others = {m: rs for (m, _), rs in groups.items() if m in P2_METHODS and m != "MARL-MHSA"}
    if ours is None or not others:
        return "Not testable: the suite ran without MARL-MHSA or without a learned baseline."
    _, lo, _ = t_interval(_values(ours, "adversarial", "success_rate"))
    if lo is None:
        return "Not testable with one seed (no interval over seeds); run with --seeds 3."
    beaten, not_beaten = [], []
    for m, rs in others.items():
        _, _, hi = t_interval(_values(rs, "adversarial", "success_rate"))
        (beaten if hi is not None and lo > hi else not_beaten).append(m)
    if not not_beaten:
        return (
            "Holds here: MARL-MHSA's interval lies above every learned baseline's "
            f"({', '.join(beaten)})."
        )
    return (
        "Does not hold here: MARL-MHSA's interval does not lie above those of "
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


def report_scaling(budget: Budget, records: list[dict[str, Any]], curves: list[str]) -> str:
    """report.md of the scaling suite."""
    groups = _groups(records)
    lines = _header("scaling", budget, records)
    lines += [
        f"MARL-MHSA, AC and MADDPG at {', '.join(map(str, SCALING_SIZES))} pursuers, trained "
        f"against the evader pool of configs/experiments/{PROTOCOL_CONFIG}.yaml (P2's "
        "protocol), evaluated against every evader below.",
        "",
        "| method | pursuers | seeds | "
        + " | ".join(f"success % vs {e}" for e in P2_EVADERS)
        + " | avg success steps vs adversarial | episodes to convergence | "
        "train wall-clock (s, mean) |",
        "|---|---|---|" + "---|" * len(P2_EVADERS) + "---|---|---|",
    ]
    for (method, n), rs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        lines.append(
            f"| {method} | {n} | {len(rs)} | "
            + " | ".join(_success(rs, e) for e in P2_EVADERS)
            + f" | {_fmt(_values(rs, 'adversarial', 'mean_success_steps'))} | "
            f"{_convergence(rs)} | {_wall(rs)} |"
        )
    lines.append("")
    lines += _curve_lines(curves)
    return "\n".join(lines) + "\n"


def report_p1(budget: Budget, records: list[dict[str, Any]], curves: list[str]) -> str:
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
        "above.",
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
            for s_rs in scripted.values():
                t_s = _values(s_rs, e, "mean_capture_time_s")
                if t_l and t_s:
                    red = 100.0 * (1.0 - (sum(t_l) / len(t_l)) / (sum(t_s) / len(t_s)))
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
            f"Mean reduction over every learned team, evader and scripted team: {avg:+.1f} % "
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


def write_outputs(
    out: Path, suite: str, budget: Budget, records: list[dict[str, Any]]
) -> dict[str, str]:
    """results.csv, timings.csv, report.md, learning-curve PNGs and marl_eval.json in
    ``out``; returns name -> path."""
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
        )
        curves.append(name)
        paths[name] = str(out / name)
    writer = {"p2-table": report_p2, "scaling": report_scaling, "p1-scripted": report_p1}[suite]
    text = writer(budget, records, curves)
    atomic_write(out / "report.md", lambda p: p.write_text(text))
    paths["report.md"] = str(out / "report.md")
    data = marl_eval_data(suite, budget.name, records)
    atomic_write(out / "marl_eval.json", lambda p: p.write_text(json.dumps(data, indent=1)))
    paths["marl_eval.json"] = str(out / "marl_eval.json")
    return paths


__all__ = [
    "BACKENDS",
    "BUDGETS",
    "FULL",
    "QUICK",
    "SUITES",
    "BenchError",
    "Budget",
    "Cell",
    "marl_eval_data",
    "mean_curves",
    "missing_ray",
    "plan",
    "result_rows",
    "run_bench",
    "run_cell",
    "suite_methods",
    "t_interval",
    "write_outputs",
]
