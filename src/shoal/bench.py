"""``shoal bench``: the papers' comparisons as method x seed matrices, local or on Ray.

Suites
------
* ``p2-table``: P2's table. MARL-MHSA (as ours, as P2 writes it, and co-trained with a live
  attacker), AC (no attention), MAPPO, QMIX, COMA and MADDPG on p2
  (discrete actions: every one of them learns them; MADDPG through Gumbel-softmax), each trained
  with P2's protocol, against the adversarial evader pool of ``configs/experiments/p2_mhsa.yaml``
  (read from that config), and evaluated against ``adversarial``, ``sampling`` and ``flee``;
  the scripted ``voronoi`` and ``pronav`` teams are reference rows (evaluated, not trained).
* ``scaling``: MARL-MHSA, AC, MAPPO and MADDPG at 3, 5 and 8 pursuers, the same protocol.
* ``p2-exploit``: exploitability as a curve for the p2-table's teams (by default MARL-MHSA,
  co-trained MARL-MHSA, MAPPO, QMIX and the scripted ``voronoi``): each team seed's trained
  cell (the p2-table's own run folder, ``DIR/cells/p2-table/<method>-s<seed>``, trained here
  if the table has not yet) is attacked by fresh best-response evaders (two attacker seeds,
  MARL-MHSA, the ``shoal exploit`` budget: 1.6M env steps at ``full``), and the report gives
  the capture rate at 0.4M / 0.8M / 1.6M attacker steps (the worst attacker per team seed,
  mean over seeds).
* ``p1-scripted``: the learned p1 teams (``p1_maddpg``, ``p1_mappo``) and every scripted
  pursuer team against every scripted evader on p1: capture rate, capture time and the
  learned teams' capture-time reduction (P1 claims 30 %).

One cell per (method, seed[, team size]); each learned cell is a normal training run folder,
``DIR/cells/<suite>/<method>[-n<N>]-s<seed>``, trained and evaluated by
:func:`shoal.train.selfplay.run_phase` (the one "train to the end, resuming, then evaluate"
helper), so a finished cell is skipped and a killed one resumes from its checkpoint. The
driver keeps what each cell returned in ``cell.json`` beside it (the tables are built from
those, so a Ray worker's run folder may live on another machine) and writes
(:mod:`shoal.report`), per suite, ``DIR/<suite>/``: ``results.csv`` (one row per cell and
evader; bitwise reproducible, hence no wall-clock in it), ``timings.csv`` (the wall-clock
per cell), ``report.md``, learning curves with bands over seeds (PNG) and ``marl_eval.json``
(marl-eval's raw-data format).

Budgets: ``full`` is the flagship's episode budget for every learned p2 cell (each config's
own on p1) without its time limit (a wall-clock limit makes a cell's length depend on the
machine's load); ``quick`` trains a few hundred
episodes per cell, to check the plumbing in minutes: every output says so.

Backends: ``local`` runs every cell in a fresh process (spawned, one torch thread), ``jobs``
at a time; ``ray`` makes each cell a Ray task (``num_cpus=1``, a fresh worker process per
task) on a local instance or, with ``address``, on an existing cluster. Cells are
deterministic, so both give the same ``results.csv``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager, suppress
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from shoal.algos.base import algorithm_class
from shoal.checkpoint import write_json
from shoal.config import load_experiment, load_scenario
from shoal.evaluate import env_factory, run_episodes, team_policy
from shoal.logs import read_metrics
from shoal.make import pursuer_names
from shoal.policies.evaders import EVADERS
from shoal.report import write_outputs
from shoal.train.finish import FINAL_EVAL_SEED
from shoal.train.runfolder import first_difference
from shoal.train.selfplay import EXPLOIT_BUDGET_STEPS, Interrupted, exploit, run_phase

SUITES = ("p2-table", "scaling", "p1-scripted", "p2-exploit")
BACKENDS = ("local", "ray")
PROTOCOL_CONFIG = "p2_mhsa"  # P2's protocol: its `evader:` pool trains every learned p2 cell
P2_EVADERS = ("adversarial", "sampling", "flee")
P2_METHODS = {  # row label -> (folder slug, experiment config)
    "MARL-MHSA": ("mhsa", "p2_mhsa"),
    "MARL-MHSA (P2)": ("mhsa-p2", "p2_mhsa_p2"),  # P2's formulas read literally
    # the robust recipe: the flagship's with a live attacker co-trained inside its pool
    "MARL-MHSA (co-trained)": ("mhsa-cotrain", "p2_mhsa_cotrain"),
    "AC": ("ac", "p2_ac"),
    "MAPPO": ("mappo", "p2_mappo"),
    "QMIX": ("qmix", "p2_qmix"),
    "COMA": ("coma", "p2_coma"),
    "MADDPG": ("maddpg", "p2_maddpg"),
}
P2_SCRIPTED = ("voronoi", "pronav")
# p2-exploit: the methods attacked by default (the flagship method pool-trained and
# co-trained, the two best of the full table, the scripted reference) and the attackers'
# seeds (the budget sets their length; exploit_attack_seeds moves them per seed of a
# scripted team)
EXPLOIT_DEFAULT = ("MARL-MHSA", "MARL-MHSA (co-trained)", "MAPPO", "QMIX", "voronoi")
EXPLOIT_ATTACK_SEEDS = (101, 102)
QUICK_POOL = ("adversarial", "sampling", "flee")  # the quick budget's training pool
# MAPPO: the best baseline of the FULL p2-table; MADDPG: the best of the earlier table the
# suite was first planned on (its cells kept, so both baselines stand beside AC)
SCALING_METHODS = ("MARL-MHSA", "AC", "MAPPO", "MADDPG")
SCALING_SIZES = (3, 5, 8)
P1_METHODS = {"MADDPG": ("maddpg", "p1_maddpg"), "MAPPO": ("mappo", "p1_mappo")}
P1_REFERENCE_CONFIG = "p1_maddpg"
SCRIPTED_EVAL_SEED = FINAL_EVAL_SEED  # scripted seed 0 meets the final evaluation's spawns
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
    attack_steps: int = EXPLOIT_BUDGET_STEPS  # p2-exploit: each best response's env steps
    attack_episodes: int = 500  # p2-exploit: the final evaluation of each attack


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
    attack_steps=20_000,
    attack_episodes=50,
)
FULL = Budget(
    "full",
    {"p2": {"train.time_limit_s": None}, "p1": {"train.time_limit_s": None}},
    "the flagship's episode budget on p2, each config's own on p1 (the time limit dropped: "
    "cells must not depend on the machine's load)",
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
    # an exploit cell (p2-exploit): the team above is attacked by one best response per seed
    attack_seeds: tuple[int, ...] = ()
    attack_steps: int | None = None
    attack_episodes: int = 500
    # a learned cell that is another suite's cell under another name trains (or reads back)
    # in that cell's run folder, ``DIR/cells/<trains_in>`` (``p2-table/mhsa-s0``): the
    # scaling suite at the flagship's team size is the p2-table's cell, trained once
    trains_in: str = ""

    @property
    def kind(self) -> str:
        """``learned`` or ``scripted`` (the team's kind; an exploit cell attacks it)."""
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
    if suite == "p2-exploit":
        return [*P2_METHODS, *P2_SCRIPTED]
    raise BenchError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")


def _pick(suite: str, methods: Iterable[str] | None) -> list[str]:
    known = suite_methods(suite)
    if methods is None:
        return list(EXPLOIT_DEFAULT) if suite == "p2-exploit" else known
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
        # one selection rule for every method: its best checkpoint on the training opponents
        "train.policy_checkpoint": "best",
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


def exploit_attack_seeds(cell: Cell) -> tuple[int, ...]:
    """The attackers' seeds of a p2-exploit cell: 101 and 102 for every seed of a learned
    team (each team seed is another team). A scripted team is one deterministic team whatever
    its seed, so its seed s moves the attackers instead (101 + 1000 s, 102 + 1000 s): its
    seeds are 2 x seeds distinct attacks, not copies of seed 0's."""
    if cell.config is not None:
        return EXPLOIT_ATTACK_SEEDS
    return tuple(a + 1000 * cell.seed for a in EXPLOIT_ATTACK_SEEDS)


def _shared_with_table(cell: Cell, table: dict[str, Cell]) -> Cell:
    """A scaling cell at the p2-table's own team size is the p2-table's cell (``table``: its
    cells by key; the same training, the explicit ``n_pursuers`` only restates the
    default), so it trains in, or reads back, that cell's run folder, evaluated there
    against the table's evaders (a superset of the scaling suite's); any other cell is
    returned as it is."""
    twin = table.get(f"{P2_METHODS[cell.method][0]}-s{cell.seed}")
    if twin is None or twin.n_pursuers != cell.n_pursuers:
        return cell
    return replace(twin, suite=cell.suite, key=cell.key, evaders=cell.evaders,
                   trains_in=f"{twin.suite}/{twin.key}")  # fmt: skip


def table_evaders(suite: str, budget: Budget, heldout: str | Path | None = None) -> tuple[str, ...]:
    """The evaders the cells of a p2 suite are evaluated against: P2's three (``adversarial``,
    ``sampling``, ``flee``) first; for the p2-table at the full budget also the rest of the
    flagship's own evaluation list (every shipped learned evader) and every actor file
    (``*.pt``) in ``heldout``, evaders no team trained against.

    The files are named relative to the working directory when they lie under it, else by
    their absolute path, so ``--heldout benchmarks/heldout_evaders`` and its absolute
    spelling plan the same cells (a run folder planned one way was refused the other way).

    Raises BenchError for a ``heldout`` folder that does not exist or holds no actor file.
    """
    evaders = list(P2_EVADERS)
    if suite == "p2-table" and budget.name == "full":
        evaders += [e for e in load_experiment(PROTOCOL_CONFIG).eval.evaders if e not in evaders]
    if heldout is not None:
        folder = Path(heldout)
        files = sorted(folder.glob("*.pt")) if folder.is_dir() else []
        if not files:
            raise BenchError(f"--heldout {heldout}: not a folder of evader actor files (*.pt)")
        evaders += [_as_planned(f) for f in files]
    return tuple(evaders)


def _as_planned(path: Path) -> str:
    """``path`` relative to the working directory when under it, else absolute."""
    full, here = path.resolve(), Path.cwd().resolve()
    return str(full.relative_to(here)) if full.is_relative_to(here) else str(full)


def plan(
    suite: str,
    seeds: int = 3,
    budget: Budget = FULL,
    methods: Iterable[str] | None = None,
    heldout: str | Path | None = None,
) -> list[Cell]:
    """Every cell of ``suite`` for seeds 0..seeds-1 (validated: a bad name fails here);
    ``heldout``: a folder of held-out evaders every cell is also evaluated against
    (:func:`table_evaders`)."""
    if seeds < 1:
        raise BenchError(f"--seeds must be >= 1, got {seeds}")
    picked = _pick(suite, methods)
    if suite == "p2-exploit":
        # the p2-table's own cells (the same run folders), each then attacked
        return [
            replace(
                c,
                suite=suite,
                attack_seeds=exploit_attack_seeds(c),
                attack_steps=budget.attack_steps,
                attack_episodes=budget.attack_episodes,
            )
            for c in plan("p2-table", seeds, budget, picked, heldout)
        ]
    cells: list[Cell] = []
    if suite in ("p2-table", "scaling"):
        evaders = table_evaders(suite, budget, heldout)
        protocol = load_experiment(PROTOCOL_CONFIG)
        # every learned cell meets the same pool, drawn the same way, for the same reward and
        # (full budget) as many episodes as the flagship
        flagship_scenario = load_scenario(protocol.scenario, protocol.scenario_overrides)
        extra = {
            # the quick budget checks the plumbing: a small fixed pool (one learned member
            # and the two scripted ones), so a quick cell trains in tens of seconds
            "evader": list(QUICK_POOL) if budget.name == "quick" else protocol.evader,
            "train.opponent_sampling": protocol.train.opponent_sampling,
            "train.pfsp_floor": protocol.train.pfsp_floor,
            "scenario_overrides.distance_term": flagship_scenario.reward.distance_term,
            "train.total_episodes": protocol.train.total_episodes,
        }
        # a co-trained recipe (a live attacker inside the pool) keeps its own episode budget:
        # it meets the pool in the other share of its episodes
        own = {
            config: extra
            if load_experiment(config).train.live_opponent is None
            else {k: v for k, v in extra.items() if k != "train.total_episodes"}
            for label, (_, config) in P2_METHODS.items()
            if label in picked
        }
        ref = load_experiment(PROTOCOL_CONFIG, budget.overrides.get("p2", {}))
        sizes: tuple[int | None, ...] = SCALING_SIZES if suite == "scaling" else (None,)
        table: dict[str, Cell] = {}
        if suite == "scaling":  # the p2-table's cells, which the scaling suite shares
            learned = [m for m in picked if m in P2_METHODS]
            table = {c.key: c for c in plan("p2-table", seeds, budget, learned, heldout)}
        for label in picked:
            for n in sizes:
                for seed in range(seeds):
                    if label in P2_METHODS:
                        slug, config = P2_METHODS[label]
                        cell = _learned_cell(
                            suite, label, slug, config, seed, budget, evaders, own[config], n
                        )
                        cells.append(_shared_with_table(cell, table))
                    else:
                        cells.append(_scripted_cell(suite, label, seed, ref, evaders))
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
    """DIR/cells/<suite>/<key>: the cell's folder (its cell.json; its run folder unless the
    cell trains in another suite's, :func:`run_dir`)."""
    return Path(root) / "cells" / cell.suite / cell.key


def run_dir(root: str | Path, cell: Cell) -> Path:
    """The run folder a learned cell trains in: its own :func:`cell_dir`, or
    DIR/cells/<trains_in> for a cell shared with another suite."""
    return Path(root) / "cells" / cell.trains_in if cell.trains_in else cell_dir(root, cell)


def team_dir(root: str | Path, cell: Cell) -> Path:
    """The run folder of the team a learned p2-exploit cell attacks: the p2-table's cell of
    the same key (trained there once, shared by both suites)."""
    return cell_dir(root, replace(cell, suite="p2-table"))


def _quiet(*_: Any) -> None:
    pass


def _evaluate_scripted(cell: Cell, folder: Path) -> dict[str, Any]:
    done = folder / "eval.json"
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
    write_json(done, report)
    return report


def run_cell(cell: Cell, root: str) -> dict[str, Any]:
    """Train (resuming) and evaluate a learned cell, or evaluate a scripted one, in
    ``root``; returns the cell's record (JSON-able: the final evaluation per evader, the
    learning curve, episodes to convergence, wall-clock). Meant for a fresh process."""
    torch.set_num_threads(1)
    if cell.attack_seeds:
        return _run_exploit_cell(cell, root)
    folder = run_dir(root, cell)
    if cell.config is None:
        report = _evaluate_scripted(cell, folder)
    else:
        cfg = load_experiment(cell.config, cell.overrides)
        report = run_phase(cfg, folder, progress=False, log=_quiet)
    for ev in cell.evaders:
        if "error" in report["evaders"].get(ev, {"error": "not evaluated"}):
            raise BenchError(f"{cell.key}: no evaluation against {ev}: {report['evaders'].get(ev)}")
    curve = [{k: r[k] for k in CURVE_KEYS if k in r} for r in read_metrics(folder)]
    return {
        "cell": _plain(asdict(cell)),
        "evaders": {ev: report["evaders"][ev] for ev in cell.evaders},
        "episodes_to_convergence": report.get("episodes_to_convergence"),
        "train_episodes": report.get("train_episodes", 0),
        "train_wall_s": report.get("train_wall_s", 0.0),
        "curve": curve,
    }


def _run_exploit_cell(cell: Cell, root: str) -> dict[str, Any]:
    """Train (or reuse) the p2-table's cell of this team, then attack it once per attacker
    seed (``shoal exploit``, resumable); the record holds each attack's summary and curve."""
    if cell.config is None:
        team: str = str(cell.team)
        overrides: dict[str, Any] | None = dict(cell.scenario_overrides)
    else:
        team_run = team_dir(root, cell)
        run_phase(load_experiment(cell.config, cell.overrides), team_run, False, _quiet)
        team, overrides = str(team_run), None
    attacks = []
    for seed in cell.attack_seeds:
        summary = exploit(
            team,
            cell_dir(root, cell) / f"attack-s{seed}",
            cell.attack_steps,
            seed=seed,
            episodes=cell.attack_episodes,
            overrides=overrides,
            progress=False,
        )
        attacks.append({k: summary[k] for k in EXPLOIT_KEYS})
    return {
        "cell": _plain(asdict(cell)),
        "evaders": {},
        "attacks": attacks,
        "episodes_to_convergence": None,
        "train_episodes": 0,
        "train_wall_s": round(sum(a["train_wall_s"] for a in attacks), 1),
        "curve": [],
    }


EXPLOIT_KEYS = (
    "seed",
    "success_rate",
    "success_rate_ci",
    "mean_success_steps",
    "episodes",
    "budget_steps",
    "train_wall_s",
    "capture_at_steps",
    "first_steps_below",
    "curve",
)


def _plain(data: Any) -> Any:
    """Through JSON and back (tuples become lists), so saved and planned cells compare."""
    return json.loads(json.dumps(data))


# -- backends ----------------------------------------------------------------------------------


@contextmanager
def _sigterm_as_interrupt() -> Any:
    """In the main thread, SIGTERM to the driver acts as Ctrl-C while the cells run (its
    default action killed the driver at once and left the workers training, orphaned);
    the previous handler is restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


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


def _worker_start() -> None:
    """A bench worker ignores Ctrl-C except inside its runner's training loop (which stops
    at a loop boundary and saves its checkpoint; the driver also sends SIGTERM): one
    landing after its cell, while the pool winds down, printed a worker's traceback. The
    worker was started with SIGINT blocked (:func:`_sigint_held`), so one that arrived
    while it booted is dropped here, not raised in its imports."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@contextmanager
def _sigint_held() -> Any:
    """SIGINT blocked (held pending) in the main thread while inside: the pool's manager
    thread, started by the first submit, and every worker process it starts (a worker is
    replaced after each cell) inherit the mask, so they boot with Ctrl-C held until
    :func:`_worker_start`. A Ctrl-C to the driver meanwhile lands on leaving."""
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not (
        threading.main_thread()
    ):
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@contextmanager
def _deaf_while_stopping(exiting: bool) -> Any:
    """Yields a function that makes the driver (main thread only) ignore SIGINT and SIGTERM
    from then on: called once the cells are told to stop, so a held Ctrl-C cannot break the
    pool's wait for their checkpoints. On the way out the previous handlers come back,
    unless ``exiting`` (the command line's process, which only reports and exits after an
    interrupt) and they were silenced: then they stay ignored to the end."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    deaf = False

    def deafen() -> None:
        nonlocal deaf
        deaf = True
        for s in old:
            signal.signal(s, signal.SIG_IGN)

    try:
        yield deafen
    finally:
        if deaf and exiting:
            deafen()  # SIGTERM too: the SIGTERM handler inside was restored on its way out
        else:
            for s, h in old.items():
                signal.signal(s, h)


def _run_local(
    todo: list[Cell],
    root: str,
    jobs: int,
    done: Callable[[Cell, Any, BaseException | None], None],
    exiting: bool = False,
) -> None:
    """Run ``todo`` in fresh spawned processes, ``jobs`` at a time.

    A cell is handed to the pool only when a worker is free (a pool fed every cell at once
    would start a queued one that an interrupt can no longer cancel). When a cell is
    interrupted (Ctrl-C, or SIGTERM to the driver or to one worker), the other running cells
    are sent SIGTERM too, so each saves its checkpoint and stops, and the driver stops;
    further Ctrl-C while they do is ignored (``exiting``: to the end, see
    :func:`_deaf_while_stopping`)."""
    ctx = multiprocessing.get_context("spawn")
    cells = iter(todo)
    with (
        _deaf_while_stopping(exiting) as deafen,
        _sigterm_as_interrupt(),
        _one_thread_env(),
        ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, max_tasks_per_child=1, initializer=_worker_start
        ) as pool,
    ):
        running: dict[Any, Cell] = {}

        def submit_next() -> None:
            cell = next(cells, None)
            if cell is None:
                return
            try:
                with _sigint_held():  # the workers it starts boot with Ctrl-C held
                    running[pool.submit(run_cell, cell, root)] = cell
            except BrokenProcessPool as exc:  # a worker died (OOM kill, crash): none can run
                for rest in (cell, *cells):
                    done(rest, None, exc)

        try:
            for _ in range(jobs):
                submit_next()
            while running:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    cell = running.pop(fut)
                    exc = fut.exception()
                    done(cell, None if exc else fut.result(), exc)
                    submit_next()
        except (KeyboardInterrupt, Interrupted):
            # the running cells save their checkpoints and stop (a terminal's Ctrl-C reached
            # them already; a SIGTERM to one worker did not reach the others)
            deafen()
            for worker in list(getattr(pool, "_processes", None) or {}):
                with suppress(OSError):
                    os.kill(worker, signal.SIGTERM)  # the pool's own worker processes only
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
        with _sigterm_as_interrupt():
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


def _same_cell(where: Path | str, record: dict[str, Any], cell: Cell) -> None:
    """BenchError unless ``record`` (a cell.json's contents, found at ``where``) is of
    ``cell``, the plan's: a record written before a Cell field existed has its default."""
    defaults = {
        f.name: f.default if f.default_factory is MISSING else f.default_factory()
        for f in fields(Cell)
        if f.default is not MISSING or f.default_factory is not MISSING
    }
    saved = {**_plain(defaults), **(record.get("cell") or {})}
    planned = _plain(asdict(cell))
    diff = first_difference(saved, planned)
    if diff is not None:
        key, theirs, ours = diff
        raise BenchError(
            f"{where} holds a cell with other settings: its {key} is {theirs!r}, this "
            f"run's is {ours!r} (another budget, config or --heldout); use another --out"
        )


def _saved_record(root: Path, cell: Cell) -> dict[str, Any] | None:
    path = cell_dir(root, cell) / "cell.json"
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    _same_cell(path.parent, record, cell)
    return record


def restore_records(root: str | Path, cells: list[Cell], source: str | Path) -> list[str]:
    """Take the finished cells of ``source`` (the ``records.jsonl`` a suite's outputs hold:
    one cell record per line, e.g. a committed table's) as finished in ``root``: each record
    of a planned cell becomes that cell's cell.json where it has none yet, so the run skips
    it and the outputs include it. Records of other cells are passed over. Every line is
    checked before anything is written. Returns the keys restored; BenchError for a line
    that is not a cell record, a record of a planned cell with other settings, or a file
    with no record of the plan's suite (a p2-table file does not stand in for the scaling
    suite's 3-pursuer cells, though they share the training: restore each suite's own)."""
    by_key = {(c.suite, c.key): c for c in cells}
    try:
        lines = Path(source).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BenchError(f"--restore {source}: cannot be read ({exc})") from None
    found: list[tuple[Cell, dict[str, Any]]] = []
    suites: set[str] = set()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            where = (str(record["cell"]["suite"]), str(record["cell"]["key"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise BenchError(
                f"--restore {source}, line {number}: not a cell record ({exc!r})"
            ) from None
        suites.add(where[0])
        cell = by_key.get(where)
        if cell is not None:
            _same_cell(f"{source} (line {number})", record, cell)
            found.append((cell, record))
    planned = {c.suite for c in cells}
    if not suites & planned:
        raise BenchError(
            f"--restore {source}: no record of suite {', '.join(sorted(planned))} (it holds "
            f"{', '.join(sorted(suites)) or 'no record'})"
        )
    restored: list[str] = []
    for cell, record in found:
        path = cell_dir(root, cell) / "cell.json"
        if not path.is_file():
            write_json(path, record, indent=1)
            restored.append(cell.key)
    return restored


def run_order(todo: list[Cell], root: str | Path) -> list[Cell]:
    """The order the cells of ``todo`` run in: those a killed run left a checkpoint of first
    (they are part-trained), then seed by seed, each seed in the plan's order. So a suite
    stopped part-way leaves whole rows at fewer seeds, which ``--report-only`` can tabulate,
    not some rows at every seed and others at none. The outputs keep the plan's order."""

    def started(cell: Cell) -> bool:  # its own folder, or a run folder it shares
        folders = {cell_dir(root, cell), run_dir(root, cell)}
        if cell.attack_seeds and cell.config is not None:
            folders.add(team_dir(root, cell))  # the table's team it attacks
        # a run folder with a checkpoint and no final evaluation (a finished run keeps its
        # last.pt beside its eval.json; an attack's run lies under the exploit cell's folder)
        return any(
            not (ckpt.parent.parent / "eval.json").is_file()
            for d in folders
            for ckpt in d.rglob("checkpoints/last.pt")
        )

    return sorted(todo, key=lambda c: (not started(c), c.seed))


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
    heldout: str | Path | None = None,
    report_only: bool = False,
    restore: str | Path | None = None,
    exiting: bool = False,
) -> dict[str, Any]:
    """Run (or continue) ``suite`` into ``out`` and write its outputs; returns a summary
    {"ran": [keys], "skipped": [keys], "missing": [keys], "outputs": {name: path}}.
    BenchError if some cells failed (the others are kept),
    :class:`~shoal.train.selfplay.Interrupted` on Ctrl-C.

    ``report_only``: run nothing; write the outputs of the cells finished so far (a long
    suite's partial tables, each report saying which cells are missing). BenchError when
    none has finished. ``restore``: a suite's ``records.jsonl`` whose cells are taken as
    finished first (:func:`restore_records`). ``exiting``: the caller's process exits after
    this (the command line), so once an interrupt has told the cells to stop, further
    Ctrl-C and SIGTERM stay ignored to the end (a library caller gets its handlers back)."""
    budget = BUDGETS[budget] if isinstance(budget, str) else budget
    if backend not in BACKENDS:
        raise BenchError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "ray" and missing_ray():
        raise BenchError(missing_ray())
    if jobs < 1:
        raise BenchError(f"--jobs must be >= 1, got {jobs}")
    root = Path(out).resolve()
    cells = plan(suite, seeds, budget, methods, heldout)
    if restore is not None:
        restored = restore_records(root, cells, restore)
        log(f"bench {suite}: {len(restored)} finished cell(s) restored from {restore}")
    records: dict[str, dict[str, Any]] = {}
    for c in cells:
        saved = _saved_record(root, c)
        if saved is not None:
            records[c.key] = saved
    todo = [c for c in cells if c.key not in records]
    skipped = [c.key for c in cells if c.key in records]
    if report_only:
        unreadable: dict[str, str] = {}
        for c in todo:  # a shared cell whose run has finished is read back, not trained
            if c.trains_in and (run_dir(root, c) / "eval.json").is_file():
                try:
                    records[c.key] = run_cell(c, str(root))
                except (BenchError, ValueError, OSError, KeyError, TypeError) as exc:
                    why = str(exc).replace(f"{root}{os.sep}", "") or type(exc).__name__
                    unreadable[c.key] = f"{c.key} (unreadable: {why})"  # one bad run folder
                    log(f"bench {suite}: {unreadable[c.key]}")
                    continue
                write_json(cell_dir(root, c) / "cell.json", records[c.key], indent=1)
        todo = [c for c in cells if c.key not in records]
        skipped = [c.key for c in cells if c.key in records]
        if not records:
            why = f" ({'; '.join(unreadable.values())})" if unreadable else ""
            raise BenchError(f"--report-only: no finished {suite} cell in {root} yet{why}")
        missing = [c.key for c in todo]
        outputs = write_outputs(
            root / suite,
            suite,
            budget,
            [records[c.key] for c in cells if c.key in records],
            PROTOCOL_CONFIG,
            [unreadable.get(k, k) for k in missing],  # the report says why, where it knows
        )
        log(f"bench {suite}: the outputs of {len(skipped)} of {len(cells)} cells -> {root}")
        return {"ran": [], "skipped": skipped, "missing": missing, "outputs": outputs}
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
            write_json(path, record, indent=1)
            records[cell.key] = record
            if cell.attack_seeds:
                worst = min(a["success_rate"] for a in record["attacks"])
                bar.set_postfix_str(f"{cell.key}: {worst:.0%} vs its worst best response")
            else:
                main = record["evaders"][cell.evaders[0]]["success_rate"]
                bar.set_postfix_str(f"{cell.key}: {main:.0%} vs {cell.evaders[0]}")
        bar.update(1)

    todo = run_order(todo, root)
    try:
        if todo and backend == "local":
            _run_local(todo, str(root), jobs, done, exiting)
        elif todo:
            _run_ray(todo, str(root), address, done)
    finally:
        bar.close()
    if failed:
        raise BenchError(f"{len(failed)} cell(s) failed (rerun to retry): " + "; ".join(failed))
    outputs = write_outputs(
        root / suite, suite, budget, [records[c.key] for c in cells], PROTOCOL_CONFIG
    )
    return {"ran": [c.key for c in todo], "skipped": skipped, "missing": [], "outputs": outputs}


__all__ = [
    "BACKENDS",
    "BUDGETS",
    "FULL",
    "P2_EVADERS",
    "QUICK_POOL",
    "table_evaders",
    "PROTOCOL_CONFIG",
    "QUICK",
    "SUITES",
    "BenchError",
    "Budget",
    "Cell",
    "cell_dir",
    "missing_ray",
    "plan",
    "restore_records",
    "run_bench",
    "run_cell",
    "suite_methods",
    "team_dir",
]
