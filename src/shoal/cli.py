"""The ``shoal`` command line: parses, checks, calls the library, prints. Nothing else.

Commands: train, eval, render, export-evader, simulate, calibrate, fit-dynamics, selfplay,
exploit, bench, and the deployment ones: export, deploy, virtual-robot, dry-run, replay.
Every command validates its input first; bad input (an unknown option value, a scenario
override naming an unknown key, a malformed ``key=value``, an output path that cannot be
written) prints one line ``shoal: error: ...`` on stderr and exits with status 2 before any
work starts and before anything is written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from shoal.bench import BACKENDS, BUDGETS, SUITES, BenchError, plan, run_bench
from shoal.calibrate import replace_section, run_calibration
from shoal.checkpoint import CheckpointError, atomic_write, inside_package, write_json
from shoal.config import (
    ConfigError,
    ScenarioConfig,
    load_experiment,
    load_scenario,
    load_yaml,
    merge_scenario_overrides,
    parse_overrides,
)
from shoal.deploy.commands import (
    FAULTS,
    missing_extra,
    parse_scale,
    parse_udp,
    run_deploy,
    run_dry_run,
    run_virtual_robots,
)
from shoal.deploy.export import ExportError, export_run, manifest_scenario, read_manifest
from shoal.deploy.identify import identify
from shoal.deploy.live import parse_live
from shoal.deploy.session_log import (
    LOG_FORMATS,
    read_session_log,
    trajectory_from_log,
    trials_from_logs,
)
from shoal.deploy.settings import load_deploy_config
from shoal.env.core import check_device
from shoal.evaluate import EvalResult, env_factory, run_episodes, team_policy
from shoal.make import evader_names, make_env, pursuer_names, team_names
from shoal.policies.learned import TrainedTeam, export_actor, load_policy
from shoal.robot.dynamics import DEFAULT_TABLE
from shoal.robot.fit import DataError, fit_dynamics, load_trials, plot_fit, save_weights
from shoal.train.finish import train_to_end
from shoal.train.runfolder import RunFolderBusy, new_run_dir
from shoal.train.runner import Runner, TrainingDiverged, resume_runner
from shoal.train.selfplay import (
    EVADER_CONFIG,
    EXPLOIT_BUDGET_STEPS,
    Interrupted,
    SelfPlayPlan,
    crossplay,
    exploit_seeds,
    selfplay,
    team_task,
)
from shoal.viz import animate_episode, plot_crossplay, plot_trajectory

EXIT_BAD_INPUT = 2


class BadInput(Exception):
    """A user error found while setting up a command (exit status 2, one-line message)."""


INT_LIMIT = 2**53  # every integer option: 0 .. 2**53 (counts, budgets, seeds)
NAME_MAX = 255  # one path component, in bytes (Linux, macOS)


def _check_common(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The checks every command shares, made before any of them runs (BadInput naming the
    option): integer options in 0 .. INT_LIMIT, float options finite, no option given as an
    empty string, every path component of a string option at most NAME_MAX bytes, and a
    ``--device`` torch can use. Each command then checks its own ranges and names."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for action in sub.choices[args.command]._actions:
        value = getattr(args, action.dest, None)
        if value is None or not action.option_strings:
            continue
        opt = action.option_strings[0]
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, bool):
                continue
            if isinstance(v, int) and not 0 <= v <= INT_LIMIT:
                raise BadInput(f"{opt} {v}: expected an integer in [0, {INT_LIMIT}]")
            if isinstance(v, float) and not math.isfinite(v):
                raise BadInput(f"{opt} {v}: expected a finite number")
            if isinstance(v, str):
                if not v.strip():
                    raise BadInput(f"{opt}: empty value")
                long = [c for c in v.split(os.sep) if len(c.encode()) > NAME_MAX]
                if long:
                    raise BadInput(f"{opt} {v[:40]}...: a name of {len(long[0])} characters")
    device = getattr(args, "device", None)
    if device is not None:
        try:
            check_device(device)
        except ValueError as exc:
            raise BadInput(f"--device: {_one_line(exc)}") from None


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _fail(msg: str) -> int:
    print(f"shoal: error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


# -- checks made before any work ----------------------------------------------------------------


def _writable_target(path: Path, what: str, is_dir: bool) -> None:
    """BadInput unless ``path`` can be written as a file (or folder) without touching
    anything else: not inside the installed package, not of the other kind, and its nearest
    existing ancestor is a writable folder."""
    if inside_package(path):
        raise BadInput(f"{what} {path}: inside the installed shoal package; write elsewhere")
    if path.exists():
        if is_dir and not path.is_dir():
            raise BadInput(f"{what} {path}: is a file, expected a folder")
        if not is_dir and path.is_dir():
            raise BadInput(f"{what} {path}: is a folder, expected a file path")
        target = path if is_dir else path.parent
        if not os.access(target, os.W_OK):
            raise BadInput(f"{what} {path}: not writable")
        return
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise BadInput(f"{what} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK):
        raise BadInput(f"{what} {path}: {parent} is not writable")


def _seed(text: str) -> int:
    """argparse type of ``--seed``: an integer >= 0 (numpy's SeedSequence takes no other)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


# the exit status of a command stopped by Ctrl-C or SIGTERM after saving its state (the shell's
# 128 + SIGINT): not a success, so `make` and `cmd && next` stop, and a job scheduler sees it
INTERRUPTED = 130


def _overrides(items: list[str] | None) -> dict[str, Any]:
    try:
        return parse_overrides(items)
    except ConfigError as exc:
        raise BadInput(_one_line(exc)) from exc


def _names(text: str) -> list[str]:
    """A comma-separated option value -> its non-empty, stripped names."""
    return [w.strip() for w in text.split(",") if w.strip()]


def _check_positive(name: str, value: int) -> None:
    if value < 1:
        raise BadInput(f"{name} must be >= 1, got {value}")


def _check_range(
    name: str,
    value: float | None,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> None:
    """BadInput naming option ``name`` unless ``value`` (None: not given) is a finite number
    in [lo, hi] (``lo_open``: (lo, hi]); one home for the numeric options' ranges."""
    if value is None:
        return
    left = "(" if lo_open else "["
    span = f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
    bad = not math.isfinite(value)
    bad = bad or (lo is not None and (value <= lo if lo_open else value < lo))
    bad = bad or (hi is not None and value > hi)
    if bad:
        raise BadInput(f"{name} {value}: expected a finite number in {span}")


def _format_overrides(items: list[str] | None) -> str:
    """The override words as the user typed them (whitespace around ``=`` dropped)."""
    return " ".join(
        f"{k.strip()}={v.strip()}" for k, _, v in (w.partition("=") for w in items or [])
    )


def _print_eval(name: str, summary: dict) -> None:
    lo, hi = summary["success_rate_ci"]
    steps = summary["mean_success_steps"]
    t = summary["mean_capture_time_s"]
    print(
        f"  vs {name:<12} capture {summary['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]  "
        f"mean success steps {'n/a' if steps is None else f'{steps:.1f}'}  "
        f"mean capture time {'n/a' if t is None else f'{t:.1f} s'}"
    )


# -- train ------------------------------------------------------------------------------------


def _check_fresh(run_dir: Path) -> None:
    if (run_dir / "checkpoints" / "last.pt").exists():
        raise BadInput(f"{run_dir} already holds a run; use --resume {run_dir} or another --out")


def _budget(t: Any) -> str:
    """A training budget in words: episodes, env steps, or both (whichever ends first)."""
    if t.total_env_steps is None:
        return f"{t.total_episodes} episodes"
    return f"{t.total_env_steps} env steps or {t.total_episodes} episodes, whichever first"


def cmd_train(args: argparse.Namespace) -> int:
    """Train a team (or resume a run), evaluate it, write its run folder. The run folder is
    locked from before the first write to the end of the final evaluation."""
    runner: Runner | None = None
    try:
        if args.resume:
            if args.config or args.overrides or args.out or args.time_limit is not None:
                raise BadInput(
                    "--resume takes no config, --out, --time-limit or overrides (the run's own)"
                )
            runner = resume_runner(args.resume)
            runner.lock()
            print(
                f"resuming {args.resume} at episode {runner.episodes} "
                f"(stage {runner.curriculum.name})"
            )
        else:
            config, words = args.config, list(args.overrides)
            if config is not None and "=" in config and not Path(config).exists():
                config, words = None, [config, *words]  # `shoal train seed=1`: the default
            over = _overrides(words)
            if args.time_limit is not None:
                if not math.isfinite(args.time_limit) or args.time_limit <= 0:
                    raise BadInput(
                        f"--time-limit must be a positive number of seconds, got {args.time_limit}"
                    )
                over["train.time_limit_s"] = args.time_limit
            cfg = load_experiment(config, over)
            run_dir = Path(args.out) if args.out else new_run_dir(cfg)
            _writable_target(run_dir, "--out", is_dir=True)
            _check_fresh(run_dir)
            runner = Runner(cfg, run_dir)
            runner.lock()
            _check_fresh(run_dir)  # again, now that no other training can start one here
            print(
                f"training {cfg.name} ({cfg.algo.name}, {cfg.train.team} team, on "
                f"{cfg.scenario}, seed {cfg.seed}) -> {run_dir}"
            )
    except (BadInput, ConfigError, CheckpointError, RunFolderBusy, ValueError) as exc:
        if runner is not None:
            runner.unlock()
        return _fail(_one_line(exc))
    try:
        return _train(runner, args)
    finally:
        runner.unlock()


def _exiting_after_interrupt(args: argparse.Namespace) -> None:
    """A command stopped by Ctrl-C has saved its state and only reports and exits now: in a
    process run from the command line (not ``main([...])`` in-process), a further Ctrl-C
    from here on is ignored, since one landing in the interpreter's clean-up (a progress
    bar's ``__del__``, a lock's release) would print a traceback or leave the lock."""
    if getattr(args, "process_exits", False):
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _train(runner: Runner, args: argparse.Namespace) -> int:
    if getattr(args, "process_exits", False):
        # between the runner's own handler (restored when its loop ends) and the exit, a
        # Ctrl-C after a stop is ignored (the checkpoint is saved; one landing in a clean-up
        # would print a traceback); before a stop it interrupts as usual (the final
        # evaluation, say)
        def after_stop(signum: int, frame: Any) -> None:
            if runner.stop_status != "interrupted":
                raise KeyboardInterrupt

        signal.signal(signal.SIGINT, after_stop)
    try:
        summary, results = train_to_end(runner)
    except TrainingDiverged as exc:
        return _fail(_one_line(exc))
    print(
        f"{summary['status']}: {summary['episodes']} episodes, {summary['updates']} updates, "
        f"{summary['wall_s']:.0f} s, stage {summary['stage']}"
    )
    if summary["status"] == "time limit":
        print(
            f"stopped by the time limit (train.time_limit_s={runner.cfg.train.time_limit_s}) "
            f"before its budget ({_budget(runner.cfg.train)}): the team is "
            "less trained than the recipe's; eval.json records it"
        )
    if results is None:  # interrupted
        print(f"checkpoint saved; continue with: shoal train --resume {runner.run_dir}")
        return INTERRUPTED
    table = results.get("evaders", results.get("pursuers", {}))
    for name, s in table.items():
        if "error" in s:
            print(f"  vs {name:<12} skipped: {s['error']}")
        else:
            _print_eval(name, s)
    print(f"episodes to convergence: {results['episodes_to_convergence']}")
    print(
        f"run folder: {runner.run_dir} (eval.json, metrics.csv, learning_curve.png, checkpoints/)"
    )
    return 0


# -- eval and render of a trained run ------------------------------------------------------------


def _load_run(run: str) -> TrainedTeam:
    try:
        return load_policy(run)
    except CheckpointError as exc:
        raise BadInput(_one_line(exc)) from exc


def _opponent(team: TrainedTeam, evader: str | None, pursuers: str | None) -> tuple[str, Any]:
    """(opponent team, its policy spec) for a trained team, from the options or its config."""
    if team.team_name == "pursuer":
        if pursuers:
            raise BadInput("--pursuers: this run trained the pursuers; pass --evader")
        return "evader", evader or team.cfg.evader
    if evader:
        raise BadInput("--evader: this run trained the evader; pass --pursuers")
    spec = pursuers or team.cfg.train.opponent_run
    if spec is None:
        raise BadInput("this evader run names no pursuers; pass --pursuers NAME|RUN")
    return "pursuer", spec


def _run_trained(
    args: argparse.Namespace, episodes: int, record: bool, overrides: dict[str, Any]
) -> tuple[TrainedTeam, str, EvalResult]:
    team = _load_run(args.run)
    side, spec = _opponent(team, args.evader, args.pursuers)
    try:
        scenario = load_scenario(
            team.cfg.scenario, merge_scenario_overrides(team.cfg.scenario_overrides, overrides)
        )
        # the env plays the opponent side; the trained team is the caller's
        kw = (
            {"evader": spec, "pursuers": None}
            if side == "evader"
            else {"evader": None, "pursuers": spec}
        )
        factory = env_factory(scenario, {}, "cpu", **kw)
        probe = factory(1)
        team.policy_for(probe.team(team.team_name))  # a size or encoding mismatch fails here
        res = run_episodes(
            factory,
            lambda env: team.policy_for(env.team(team.team_name)),
            episodes,
            seed=args.seed,
            record=record,
            progress=not record,
            team=team.team_name,
        )
    except (ConfigError, CheckpointError, ValueError) as exc:
        raise BadInput(_one_line(exc)) from exc
    return team, str(spec), res


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate a trained run against an opponent; print (and optionally write) the figures."""
    try:
        _check_positive("--episodes", args.episodes)
        if args.json:
            _writable_target(Path(args.json), "--json", is_dir=False)
        team, opponent, res = _run_trained(args, args.episodes, False, _overrides(args.overrides))
    except BadInput as exc:
        return _fail(str(exc))
    summary = {
        "run": str(args.run),
        "team": team.team_name,
        "checkpoint": Path(team.source).name,  # the run's policy (train.policy_checkpoint)
        "opponent": opponent,
        ("evader" if team.team_name == "pursuer" else "pursuers"): opponent,
        "seed": args.seed,
        "overrides": _overrides(args.overrides),
        **res.summary(),
    }
    print(f"{args.run} ({team.team_name}s, {summary['checkpoint']}) vs {opponent}: {res.line()}")
    if args.json:
        write_json(Path(args.json), summary)
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    """Trajectory picture and animation of one episode of a trained run."""
    out = Path(args.out) if args.out else Path(args.run)
    try:
        _writable_target(out, "--out", is_dir=True)
        team, opponent, res = _run_trained(args, 1, True, _overrides(args.overrides))
    except BadInput as exc:
        return _fail(str(exc))
    title = f"{team.cfg.name} ({team.team_name}s) vs {opponent} (seed {args.seed})"
    png = plot_trajectory(res.trajectory, out / "trajectory.png", title=title)
    gif = animate_episode(res.trajectory, out / "episode.gif")
    print(f"trajectory: {png}\nanimation:  {gif}")
    return 0


def cmd_export_evader(args: argparse.Namespace) -> int:
    """Write an evader run's actor as a weights file usable as ``evader=FILE``."""
    try:
        _writable_target(Path(args.out), "--out", is_dir=False)
        team = _load_run(args.run)
        if team.team_name != "evader":
            raise BadInput(f"{args.run} trained the {team.team_name} team, not an evader")
        out = export_actor(args.run, args.out)
    except (BadInput, CheckpointError, ValueError) as exc:
        return _fail(_one_line(exc))
    print(f"evader actor -> {out} (use it as: evader={out})")
    return 0


# -- scripted teams: simulate, calibrate ----------------------------------------------------------


def _scripted(args: argparse.Namespace) -> tuple[dict[str, Any], Callable]:
    _check_positive("--episodes", args.episodes)
    if args.pursuers not in pursuer_names():
        raise BadInput(
            f"unknown pursuer team {args.pursuers!r}; choose one of {', '.join(pursuer_names())}"
        )
    overrides = _overrides(args.overrides)
    try:
        factory = env_factory(args.scenario, overrides, args.device, evader=args.evader)
    except (ConfigError, CheckpointError, ValueError) as exc:
        raise BadInput(_one_line(exc)) from exc
    return overrides, factory


def cmd_simulate(args: argparse.Namespace) -> int:
    """Batched episodes of one scripted team against one evader: summary.json + pictures."""
    out = Path(args.out)
    try:
        _writable_target(out, "--out", is_dir=True)
        overrides, factory = _scripted(args)
    except BadInput as exc:
        return _fail(str(exc))
    env = factory(1)
    t0 = time.perf_counter()
    result = run_episodes(
        factory,
        team_policy(args.pursuers, "pursuer", args.seed),
        args.episodes,
        seed=args.seed,
        record=True,
        progress=not args.no_progress,
        desc=f"{args.pursuers} vs {args.evader}",
    )
    wall = time.perf_counter() - t0
    summary = {
        "scenario": args.scenario,
        "pursuers": args.pursuers,
        "evader": args.evader,
        "seed": args.seed,
        "overrides": overrides,
        "n_pursuers": env.n_pursuers,
        "max_steps": env.cfg.max_steps,
        "dt_s": env.cfg.dt,
        **result.summary(),
        "wall_s": round(wall, 3),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)
    title = f"{args.scenario}: {args.pursuers} x{env.n_pursuers} vs {args.evader}"
    if result.trajectory is not None:
        plot_trajectory(result.trajectory, out / "trajectory.png", title=title)
        if not args.no_gif:
            animate_episode(result.trajectory, out / "episode.gif", title=title)
    print(f"{title}: {result.line()} ({wall:.1f} s) -> {out}/")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Every scripted team against every scripted evader; one markdown section per scenario."""
    out = Path(args.out)
    try:
        _writable_target(out, "--out", is_dir=False)
        _check_positive("--episodes", args.episodes)
        try:  # the file the section goes into, read before any work
            old = out.read_text() if out.is_file() else ""
        except (OSError, UnicodeDecodeError) as exc:
            raise BadInput(f"--out {out}: not a readable text file ({exc})") from None
        overrides = _overrides(args.overrides)
        load_scenario(args.scenario, overrides)  # the scenario and overrides, before any work
        heading = args.scenario + (f" ({_format_overrides(args.overrides)})" if overrides else "")
        words = ["shoal calibrate", f"--scenario {args.scenario}", f"--episodes {args.episodes}"]
        if args.seed:
            words.append(f"--seed {args.seed}")
        if overrides:
            words.append(_format_overrides(args.overrides))
        section, cells = run_calibration(
            args.scenario,
            overrides,
            heading,
            args.episodes,
            args.seed,
            " ".join(words),
            args.device,
        )
    except (BadInput, ConfigError, ValueError) as exc:
        return _fail(_one_line(exc))
    atomic_write(out, lambda p: p.write_text(replace_section(old, heading, section)))
    print(section, end="")
    print(f"calibrated {cells} cells x {args.episodes} episodes -> {out}")
    return 0


# -- fit-dynamics -----------------------------------------------------------------------------


def cmd_fit_dynamics(args: argparse.Namespace) -> int:
    """Fit F_s: (f, b) -> (v, omega) to a CSV of trials; print the errors; write the weights."""
    data = Path(args.data) if args.data else Path(str(DEFAULT_TABLE))
    out = Path(args.out)
    try:
        _writable_target(out, "--out", is_dir=False)
        for opt, path in (("--report", args.report), ("--plot", args.plot)):
            if path:
                _writable_target(Path(path), opt, is_dir=False)
        _check_positive("--hidden", args.hidden)
        _check_positive("--iters", args.iters)
        identified: list[dict[str, Any]] = []
        if args.from_log:  # the lag and the noise first: they need no F_s refit
            for log in args.from_log:  # the lag and the noise, per log
                try:
                    ident = identify(read_session_log(log))
                except ValueError as exc:
                    print(f"{log}: no lag / noise estimate ({_one_line(exc)})")
                    continue
                identified.append({"log": str(log), **ident})
                lo, hi = ident["lag_s_ci"]
                print(
                    f"{log}: lag {ident['lag_s']:.3f} s [{lo:.3f}, {hi:.3f}], sigma_v "
                    f"{ident['sigma_v']:.4f} m/s [{ident['sigma_v_ci'][0]:.4f}, "
                    f"{ident['sigma_v_ci'][1]:.4f}], sigma_omega {ident['sigma_omega']:.4f} "
                    f"rad/s [{ident['sigma_omega_ci'][0]:.4f}, {ident['sigma_omega_ci'][1]:.4f}]"
                    f" ({ident['intervals']} intervals, 95 % bootstrap)"
                )
                for rid, sc in ident["scale"].items():
                    print(
                        f"  robot {rid}: speed x{sc['speed']:.3f} [{sc['speed_ci'][0]:.3f}, "
                        f"{sc['speed_ci'][1]:.3f}], turn x{sc['turn']:.3f} "
                        f"[{sc['turn_ci'][0]:.3f}, {sc['turn_ci'][1]:.3f}] of F_s and its "
                        f"factors ({sc['intervals']} intervals)"
                    )
            # logged (f, b) and pose-differenced velocities (docs/deploy.md)
            trials, log_report = trials_from_logs(args.from_log)
            data = Path(f"{len(args.from_log)} session log(s)")
            print(
                f"from logs: {log_report['samples_used']} clean intervals of "
                f"{log_report['intervals']}, dropped {log_report['dropped']}"
            )
        else:
            trials = load_trials(data)
    except (BadInput, DataError) as exc:
        return _fail(_one_line(exc))
    print(f"fitting F_s to {len(trials)} trials from {data} (seed {args.seed})")
    try:
        result = fit_dynamics(trials, hidden=args.hidden, iters=args.iters, seed=args.seed)
    except DataError as exc:
        return _fail(_one_line(exc))
    rep = result.report(trials)
    print(
        f"{'f_hz':>5} {'b_deg':>6} {'v':>7} {'v_pred':>7} {'v_loo':>7} "
        f"{'omega':>7} {'w_pred':>7} {'w_loo':>7}"
    )
    for p in rep["points"]:
        print(
            f"{p['f_hz']:5.2f} {p['b_deg']:6.1f} {p['v']:7.3f} {p['v_pred']:7.3f} "
            f"{p['v_loo']:7.3f} {p['omega']:7.3f} {p['omega_pred']:7.3f} {p['omega_loo']:7.3f}"
        )
    print(f"in-sample RMSE: v {result.rmse_v:.4f} m/s, omega {result.rmse_omega:.4f} rad/s")
    print(
        f"leave-one-out RMSE: v {result.loo_rmse_v:.4f} m/s, "
        f"omega {result.loo_rmse_omega:.4f} rad/s"
    )
    save_weights(result, out)
    print(f"weights -> {out} (simulate it with: dynamics_weights={out})")
    if args.report:
        write_json(Path(args.report), {**rep, **({"identified": identified} if identified else {})})
        print(f"report  -> {args.report}")
    if args.plot:
        plot_fit(result, trials, args.plot)
        print(f"plot    -> {args.plot}")
    return 0


# -- robustness: selfplay, exploit --------------------------------------------------------------


def cmd_selfplay(args: argparse.Namespace) -> int:
    """Population self-play: rounds of pursuers vs the evader pool, then a best response."""
    out = Path(args.out)
    try:
        _writable_target(out, "--out", is_dir=True)
        _check_positive("--rounds", args.rounds)
        _check_positive("--crossplay-episodes", args.crossplay_episodes)
        overrides = _overrides(args.overrides)
        if args.pool is None:
            # the pursuer experiment's own opponents (a weighted pool is played uniformly)
            spec = load_experiment(args.config, overrides).evader
            pool = [spec] if isinstance(spec, str) else [str(s) for s in spec]
        else:
            pool = _names(args.pool)
        # validate both configs and the pool (every member resolves) before any training
        cfg = load_experiment(args.config, {**overrides, "evader": pool})
        make_env(cfg.scenario, evader=pool, **cfg.scenario_overrides)
        if cfg.train.team != "pursuer":
            raise BadInput(
                f"--config {args.config}: trains the {cfg.train.team} team; self-play's first "
                "config trains the pursuers (train.team: pursuer)"
            )
        attacker = load_experiment(args.evader_config, {"train.opponent_run": "voronoi"})
        if attacker.train.team != "evader":
            raise BadInput(
                f"--evader-config {args.evader_config}: trains the {attacker.train.team} team; "
                "self-play's best responses need an evader config (train.team: evader)"
            )
        plan = SelfPlayPlan(
            pursuer_config=str(args.config),
            evader_config=str(args.evader_config),
            rounds=args.rounds,
            pool=pool,
            seed=args.seed,
            pursuer_overrides=overrides,
            evader_overrides={},
            crossplay_episodes=args.crossplay_episodes,
        )
        result = selfplay(plan, out)
    except Interrupted as exc:
        _exiting_after_interrupt(args)
        print(f"interrupted in {exc}; continue with the same command (it resumes)")
        return INTERRUPTED
    except (BadInput, ConfigError, CheckpointError, RunFolderBusy, ValueError) as exc:
        return _fail(_one_line(exc))
    width = max(len(n) for n in result["pursuers"])
    print(f"{'capture rate':<{width}}  " + "  ".join(f"{e[-22:]:>22}" for e in result["evaders"]))
    for name, row in zip(result["pursuers"], result["capture_rate"], strict=True):
        print(f"{name:<{width}}  " + "  ".join(f"{v:>22.1%}" for v in row))
    print(f"-> {out}/crossplay.json, {out}/crossplay.png, {out}/evader_latest.pt")
    return 0


def cmd_exploit(args: argparse.Namespace) -> int:
    """Exploitability: a fresh best-response evader against a frozen team, then its capture
    rate against that evader."""
    members = [m for m in args.team.split(",") if m] if "," in args.team else [args.team]
    label = "+".join(Path(m).name for m in members)
    out = Path(args.out) if args.out else Path("runs") / f"exploit-{label}"
    try:
        _writable_target(out, "--out", is_dir=True)
        if args.json:
            _writable_target(Path(args.json), "--json", is_dir=False)
        if args.budget_episodes is not None:
            _check_positive("--budget-episodes", args.budget_episodes)
        _check_positive("--budget-steps", args.budget_steps)
        _check_positive("--episodes", args.episodes)
        if not members or len(set(members)) != len(members):
            raise BadInput(f"team {args.team!r}: name each ensemble member once")
        for m in members:
            if not Path(m).is_dir() and m not in team_names():
                raise BadInput(
                    f"team {m!r}: not a run folder nor a scripted or pretrained team "
                    f"({', '.join(team_names())})"
                )
        name, base = team_task(members)  # an ensemble's run folders share one scenario
        try:
            attacker = load_experiment(args.attacker, {"train.opponent_run": "voronoi"})
        except ConfigError as exc:
            raise BadInput(f"--attacker: {_one_line(exc)}") from None
        overrides = _overrides(args.overrides)
        load_scenario(name or attacker.scenario, merge_scenario_overrides(base, overrides))
        if attacker.train.team != "evader":
            raise BadInput(
                f"--attacker {args.attacker}: trains the {attacker.train.team} team; a best "
                "response needs an evader config (train.team: evader)"
            )
        res = exploit_seeds(
            members if len(members) > 1 else members[0],
            out,
            args.seed,
            evader_config=args.attacker,
            budget_steps=args.budget_steps,
            episodes=args.episodes,
            overrides=overrides,
            budget_episodes=args.budget_episodes,
        )
    except Interrupted as exc:
        _exiting_after_interrupt(args)
        print(f"interrupted in {exc}; continue with the same command (it resumes)")
        return INTERRUPTED
    except (BadInput, ConfigError, CheckpointError, RunFolderBusy, ValueError) as exc:
        return _fail(_one_line(exc))
    for r in res.get("per_seed", [res]):
        lo, hi = r["success_rate_ci"]
        print(
            f"{args.team}: capture {r['success_rate']:.1%} [{lo:.1%}, {hi:.1%}] against a "
            f"best-response evader ({r['train_episodes']} training episodes, seed {r['seed']}, "
            f"{r['train_wall_s']:.0f} s) -> {r['evader_run']}"
        )
    if "per_seed" in res:
        print(
            f"exploitability (the worst of seeds {res['seeds']}): capture {res['success_rate']:.1%}"
            f" (seed {res['seed']}); mean over the seeds {res['mean_success_rate']:.1%}"
        )
    at = ", ".join(
        f"{int(b) / 1e6:g}M: {v:.1%}" for b, v in res["capture_at_steps"].items() if v is not None
    )
    knees = ", ".join(
        f"< {th} % first at {'never' if v is None else f'{v / 1e6:.2f}M'}"
        for th, v in res["first_steps_below"].items()
    )
    worst = "the worst attacker's " if "per_seed" in res else ""
    print(f"capture against {worst}best response by its budget (env steps): {at}; {knees}")
    print(f"curve: {out / 'exploit_curve.png'} (points in {out / 'exploit.json'})")
    if args.json:
        write_json(Path(args.json), res)
    return 0


# -- bench: the papers' comparisons (the work is in shoal.bench) --------------------------------


def cmd_bench(args: argparse.Namespace) -> int:
    """Run (or continue) a benchmark suite; print where its tables and pictures are."""
    out = Path(args.out)
    try:
        _writable_target(out, "--out", is_dir=True)
        _check_positive("--seeds", args.seeds)
        _check_positive("--jobs", args.jobs)
        if args.address and args.backend != "ray":
            raise BadInput("--address joins a Ray cluster: use it with --backend ray")
        if args.restore is not None and not Path(args.restore).is_file():
            raise BadInput(f"--restore {args.restore}: no such file (a suite's records.jsonl)")
        methods = _names(args.methods) if args.methods else None
        plan(args.suite, args.seeds, BUDGETS[args.budget], methods, args.heldout)  # every cell
        res = run_bench(
            args.suite,
            out,
            seeds=args.seeds,
            budget=args.budget,
            backend=args.backend,
            address=args.address,
            methods=methods,
            jobs=args.jobs,
            heldout=args.heldout,
            report_only=args.report_only,
            restore=args.restore,
            exiting=getattr(args, "process_exits", False),
        )
    except Interrupted as exc:
        _exiting_after_interrupt(args)
        print(f"interrupted in {exc}; continue with the same command (it resumes)")
        return INTERRUPTED
    except (BadInput, BenchError, ConfigError, CheckpointError, RunFolderBusy, ValueError) as exc:
        return _fail(_one_line(exc))
    print(f"{len(res['ran'])} cell(s) run, {len(res['skipped'])} already done")
    if res["missing"]:
        print(f"partial outputs: {len(res['missing'])} cell(s) not finished yet")
    for name, path in res["outputs"].items():
        print(f"  {name:<22} {path}")
    return 0


# -- deployment: export, deploy, virtual-robot, dry-run, replay (the work is in shoal.deploy) --


def _deploy_extra() -> None:
    msg = missing_extra()
    if msg:
        raise BadInput(msg)


def cmd_export(args: argparse.Namespace) -> int:
    """Export a run's actor to ONNX (+ policy.json) and check onnxruntime against torch."""
    try:
        _writable_target(Path(args.out), "--out", is_dir=True)
        _deploy_extra()
        _load_run(args.run)  # a clear error for a folder that is not a run
        if args.checkpoint is not None:
            if Path(args.checkpoint).name != args.checkpoint:
                raise BadInput(
                    f"--checkpoint {args.checkpoint}: a file name in {args.run}/checkpoints "
                    "(e.g. best.pt), not a path"
                )
            load_policy(args.run, args.checkpoint)  # it exists and holds a policy
        res = export_run(args.run, args.out, checkpoint=args.checkpoint)
    except (BadInput, CheckpointError, ConfigError, ExportError, ValueError) as exc:
        return _fail(_one_line(exc))
    par = res.parity
    print(
        f"exported {args.run} -> {res.out_dir}/ (actor.onnx, actor.pt, policy.json); "
        f"parity on {par['batch']} observations: action {par['max_abs_action']:.2e}, "
        f"raw {par['max_abs_raw']:.2e} max abs (tolerance {par['tolerance']:g})"
    )
    return 0


def cmd_deploy(args: argparse.Namespace) -> int:
    """Run the deployment runtime: poses -> observations -> actor -> commands."""
    try:
        _deploy_extra()
        read_manifest(args.policy)
        cfg = load_deploy_config(args.config, _overrides(args.overrides))
        _check_range("--duration", args.duration, 0, lo_open=True)
        if cfg.log:
            _new_log(Path(cfg.log), "log=")
    except (BadInput, ConfigError, ExportError) as exc:
        return _fail(_one_line(exc))
    try:
        summary = run_deploy(args.policy, cfg, duration_s=args.duration)
    except (OSError, ValueError) as exc:  # a port in use, a serial device missing
        return _fail(_one_line(exc))
    lat = summary["latency_ms"]
    p50 = "n/a" if lat["p50"] is None else f"{lat['p50']:.2f}"
    p99 = "n/a" if lat["p99"] is None else f"{lat['p99']:.2f}"
    print(
        f"session ended ({summary['ended_by']}): {summary['steps']} decisions, "
        f"{summary['frames_sent']} frames, latency p50 {p50} ms p99 {p99} ms"
    )
    return 0


def _new_log(path: Path, option: str) -> None:
    """BadInput unless ``path`` can be a new session log (an existing one is never replaced)."""
    if path.exists():
        raise BadInput(
            f"{option} {path}: exists; session logs are never overwritten: give a new path"
        )
    _writable_target(path, option, is_dir=False)


def _fresh_workdir(work: Path) -> None:
    """BadInput if the dry-run folder ``work`` holds an earlier dry run's logs."""
    if work.is_dir() and (any(work.glob("*.jsonl")) or any(work.glob("*.mcap"))):
        raise BadInput(
            f"--workdir {work}: holds an earlier dry run's session logs, which would be "
            "overwritten; give a new or empty folder"
        )


def _add_virtual_fish_options(p: argparse.ArgumentParser) -> None:
    """``--lag`` and ``--scale``: how the virtual fish differ from the model (virtual-robot,
    dry-run)."""
    p.add_argument("--lag", type=float, default=0.0, help="the fish's command-response lag (s)")
    p.add_argument(
        "--scale",
        default=None,
        metavar="ID=SPEED:TURN,...",
        help="fish that are off the model: multipliers on their F_s speed and turn rate",
    )


def _scale_option(text: str | None, ids: list[int]) -> dict[int, tuple[float, float]] | None:
    """``--scale ID=SPEED:TURN,...``: each named robot's (speed, turn) multipliers on its F_s
    velocities (finite, in (0, 5]); BadInput naming the option and the bad item."""
    if text is None:
        return None
    try:
        scale = parse_scale(text)
    except ValueError as exc:
        raise BadInput(f"--scale {text!r}: {exc}") from None
    for rid, pair in scale.items():
        if rid not in ids:
            raise BadInput(f"--scale: robot {rid} is not one of the robots {ids}")
        if not all(math.isfinite(x) and 0 < x <= 5 for x in pair):
            raise BadInput(f"--scale: robot {rid}: {pair[0]}:{pair[1]}, expected numbers in (0, 5]")
    return scale


def cmd_virtual_robot(args: argparse.Namespace) -> int:
    """Simulate N robots behind the wire formats (serial commands in, UDP poses out)."""
    try:
        _deploy_extra()
        poses_to = parse_udp(args.poses)
        estop_to = parse_udp(args.estop) if args.estop else None
        if args.policy:
            manifest = read_manifest(args.policy)
            scenario = manifest_scenario(manifest)
            team = manifest["team"]["name"]
        else:
            scenario = load_scenario(args.scenario, _overrides(args.overrides))
            team = args.team
        n = scenario.n_pursuers + 1
        if args.robots != n:
            raise BadInput(f"--robots {args.robots}: the scenario has {n} robots")
        other = "evader" if team == "pursuer" else "pursuers"
        try:  # the other team's policy resolves on this scenario
            make_env(scenario, **{other: args.opponent})
        except (ValueError, CheckpointError) as exc:
            raise BadInput(f"--opponent {args.opponent}: {_one_line(exc)}") from None
        try:
            ids = [int(x) for x in args.ids.split(",")] if args.ids else list(range(1, n + 1))
        except ValueError:
            raise BadInput(f"--ids {args.ids!r}: expected comma-separated integers") from None
        if len(ids) != n or len(set(ids)) != n:
            raise BadInput(f"--ids: {n} distinct robot ids expected, got {args.ids!r}")
        if not all(0 <= i <= 255 for i in ids):
            raise BadInput(f"--ids {args.ids!r}: robot ids are one byte on the wire (0-255)")
        _check_range("--batch", args.batch, 1)
        _check_range("--episode", args.episode, 0, args.batch - 1)
        _check_range("--speedup", args.speedup, 0.1, 100)
        _check_range("--tracker-hz", args.tracker_hz, 0, 1000, lo_open=True)
        _check_range("--lag", args.lag, 0, 5)
        scale = _scale_option(args.scale, ids)
        for opt in ("drop", "corrupt", "corrupt_commands"):
            _check_range(f"--{opt.replace('_', '-')}", getattr(args, opt), 0, 1)
        _check_range("--delay", args.delay, 0, 60)
        _check_range("--hold", args.hold, 0)
        _check_range("--duration", args.duration, 0, lo_open=True)
        _check_range("--fault-step", args.fault_step, 0)
        _check_range("--max-steps", args.max_steps, 1)
        for path in (args.result, args.ready):
            if path:
                _writable_target(Path(path), "--result/--ready", is_dir=False)
        if args.log:
            _new_log(Path(args.log), "--log")
    except (BadInput, ConfigError, ExportError, ValueError) as exc:
        return _fail(_one_line(exc))
    result = run_virtual_robots(
        scenario,
        {rid: k for k, rid in enumerate(ids)},
        poses_to,
        args.serial,
        ready=args.ready,
        result=args.result,
        hold_s=args.hold,
        duration_s=args.duration,
        faults={
            "drop": args.drop,
            "delay_s": args.delay,
            "corrupt": args.corrupt,
            "corrupt_commands": args.corrupt_commands,
        },
        plan={"kind": args.fault, "at_step": args.fault_step},
        commanded=team,
        opponent=args.opponent,
        seed=args.seed,
        episode=args.episode,
        batch=args.batch,
        tracker_hz=args.tracker_hz,
        speedup=args.speedup,
        estop_to=estop_to,
        max_steps=args.max_steps,
        log_path=args.log,
        lag_s=args.lag,
        scale=scale,
    )
    print(
        f"episode ended ({result['ended_by']}): captured {result['captured']}, "
        f"{result['steps']} steps, {result['frames_received']} frames received"
    )
    return 0


def cmd_dry_run(args: argparse.Namespace) -> int:
    """Virtual robots + runtime as two processes over loopback, one fault, one report."""
    try:
        _deploy_extra()
        _check_positive("--episodes", args.episodes)
        if args.json:
            _writable_target(Path(args.json), "--json", is_dir=False)
        if (Path(args.policy) / "policy.json").is_file():
            manifest = read_manifest(args.policy)
            scenario, team = manifest_scenario(manifest), manifest["team"]["name"]
        else:
            trained = _load_run(args.policy)
            cfg = trained.cfg
            scenario = load_scenario(cfg.scenario, cfg.scenario_overrides)
            team = trained.team_name
        other = "evader" if team == "pursuer" else "pursuers"
        try:  # the scripted opponent resolves on the policy's scenario
            make_env(scenario, **{other: args.evader})
        except (ValueError, CheckpointError) as exc:
            raise BadInput(f"--evader {args.evader}: {_one_line(exc)}") from None
        _check_range("--speedup", args.speedup, 1, 100)  # the runtime never runs slowed
        _check_range("--lag", args.lag, 0, 5)
        scale = _scale_option(args.scale, list(range(1, scenario.n_pursuers + 2)))
        _check_range("--fault-step", args.fault_step, 0)
        _check_range("--max-steps", args.max_steps, 1)
        if args.live is not None:
            try:
                parse_live(args.live)
            except ValueError as exc:
                raise BadInput(f"--live: {exc}") from None
        if args.workdir:
            _writable_target(Path(args.workdir), "--workdir", is_dir=True)
            _fresh_workdir(Path(args.workdir))
        report = run_dry_run(
            args.policy,
            fault=args.fault,
            episodes=args.episodes,
            seed=args.seed,
            speedup=args.speedup,
            fault_step=args.fault_step,
            opponent=args.evader,
            max_steps=args.max_steps,
            workdir=args.workdir,
            log_format=args.log_format,
            live=args.live,
            lag_s=args.lag,
            scale=scale,
        )
    except (BadInput, CheckpointError, ConfigError, ExportError, RuntimeError, ValueError) as exc:
        return _fail(_one_line(exc))
    if args.json:
        write_json(Path(args.json), report)
    lo, hi = report["capture_rate_ci"]
    print(
        f"dry run of {args.policy} (fault {args.fault}, x{args.speedup:g}): captured "
        f"{report['capture_rate']:.1%} [{lo:.1%}, {hi:.1%}] of {args.episodes} episode(s)"
    )
    for r in report["robots"]:
        if r["affected"]:
            t = r["time_to_stop_s"]
            by = r["stopped_by"] or "not stopped"
            print(f"  robot {r['id']}: stop {'n/a' if t is None else f'{t:.3f} s'} ({by})")
    lat = report["latency_ms"] or {}
    if lat.get("n"):
        print(f"  pose-to-command latency p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms")
    print(f"  logs: {report['workdir']}")
    return 0


def _vision() -> Any:
    """shoal.deploy.vision with OpenCV, or BadInput naming the extra."""
    from shoal.deploy import vision  # noqa: PLC0415 (OpenCV only for shoal track)

    try:
        vision.cv2_module()
    except ImportError as exc:
        raise BadInput(_one_line(exc)) from None
    return vision


def _read_layout(vision: Any, path: str | None, scenario: ScenarioConfig) -> Any:
    if path is None:
        return vision.MarkerLayout.default(scenario.n_pursuers + 1, tuple(scenario.pool))
    try:
        return vision.MarkerLayout.from_dict(load_yaml(Path(path), path), path)
    except (ConfigError, ValueError, OSError) as exc:
        raise BadInput(f"--layout {path}: {_one_line(exc)}") from None


def cmd_track(args: argparse.Namespace) -> int:
    """The overhead tracker: synthetic frames, calibration, tracking (docs/deploy.md)."""
    try:
        vision = _vision()
        scenario = load_scenario(args.scenario, _overrides(args.overrides))
        layout = _read_layout(vision, args.layout, scenario)
        _check_range("--rate", args.rate, 0.0, 1000.0, lo_open=True)
        if args.action == "synth":
            _check_range("--seconds", args.seconds, 0.0, 3600.0, lo_open=True)
            out = Path(args.out or "runs/track-synth")
            _writable_target(out, "--out", is_dir=True)
            if out.is_dir() and any(out.iterdir()):
                raise BadInput(f"--out {out}: not empty; synthetic frames go to a new folder")
            poses = vision.simulate_poses(
                scenario, args.seed, args.pursuers, args.evader, args.rate or 20.0, args.seconds
            )
            summary = vision.write_synthetic(out, poses, args.rate or 20.0, layout, seed=args.seed)
            print(
                f"{summary['frames']} frames of {summary['robots']} robots at "
                f"{summary['rate_hz']:g} Hz -> {out} (truth.csv, layout.yaml)"
            )
            return 0
        if args.source is None:
            raise BadInput(f"track {args.action}: --source is required")
        if args.action == "calibrate":
            out = Path(args.out or "calibration.json")
            _writable_target(out, "--out", is_dir=False)
            t_s, gray = next(vision.frames(args.source, args.rate))
            cal = vision.calibrate(gray, layout)
            write_json(out, {**cal.to_dict(), "layout": layout.to_dict(), "frame_t_s": t_s})
            print(f"calibration: rms {cal.rms_m * 1000:.2f} mm at the markers -> {out}")
            return 0
        if args.calibration is None:
            raise BadInput("track run: --calibration is required (shoal track calibrate)")
        try:
            data = json.loads(Path(args.calibration).read_text())
            cal = vision.Calibration.from_dict(data, args.calibration)
        except (OSError, ValueError) as exc:
            raise BadInput(f"--calibration {args.calibration}: {_one_line(exc)}") from None
        send_to = parse_udp(args.send) if args.send else None
        if args.log:
            _writable_target(Path(args.log), "--log", is_dir=False)
        if args.json:
            _writable_target(Path(args.json), "--json", is_dir=False)
        report = vision.track_source(
            args.source,
            layout,
            cal,
            rate_hz=args.rate,
            send_to=send_to,
            log=args.log,
            truth=args.truth,
        )
    except (BadInput, ValueError, ConfigError, StopIteration) as exc:
        return _fail(_one_line(exc) if not isinstance(exc, StopIteration) else "no frames")
    fixes = ", ".join(f"robot {k}: {v}" for k, v in report["fixes"].items()) or "none"
    print(f"{report['frames']} frames; fixes per robot: {fixes}")
    if "position_error_m" in report:
        pe, he = report["position_error_m"], report["heading_error_deg"]
        print(
            f"against the truth: position error median {pe['median'] * 100:.2f} cm "
            f"(95 % {pe['p95'] * 100:.2f} cm), heading error median {he['median']:.2f} deg "
            f"(95 % {he['p95']:.2f} deg), identity swaps {report['identity_swaps']}"
        )
    if args.json:
        write_json(Path(args.json), report)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Draw a session log with the trajectory plot and the animation."""
    log = Path(args.log)
    out = Path(args.out) if args.out else log.with_suffix("")
    try:
        _writable_target(out, "--out", is_dir=True)
        traj = trajectory_from_log(read_session_log(log))
    except (BadInput, DataError) as exc:
        return _fail(_one_line(exc))
    title = f"session {log.name}"
    png = plot_trajectory(traj, out / "trajectory.png", title=title)
    print(f"trajectory: {png}")
    if not args.no_gif:
        print(f"animation:  {animate_episode(traj, out / 'episode.gif', title=title)}")
    return 0


def cmd_crossplay(args: argparse.Namespace) -> int:
    """Capture rate of every named pursuer team against every named evader: JSON + heat-map."""
    out = Path(args.out)
    try:
        _writable_target(out, "--out", is_dir=True)
        _check_positive("--episodes", args.episodes)
        pursuers, evaders = _names(args.pursuers), _names(args.evaders)
        if not pursuers or not evaders:
            raise BadInput("--pursuers and --evaders each need at least one name")
        cfg = load_experiment(args.config, _overrides(args.overrides))
        for e in evaders:  # every name resolves before any episode is played
            env_factory(cfg.scenario, cfg.scenario_overrides, evader=e)
        for p in pursuers:
            env_factory(cfg.scenario, cfg.scenario_overrides, evader="flee", pursuers=p)
        res = crossplay(
            [(p, p) for p in pursuers], [(e, e) for e in evaders], cfg, args.episodes, args.seed
        )
    except (BadInput, ConfigError, CheckpointError, ValueError) as exc:
        return _fail(_one_line(exc))
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "crossplay.json", res)
    plot_crossplay(
        res["capture_rate"], pursuers, evaders, out / "crossplay.png", title="capture rate"
    )
    for name, row in zip(pursuers, res["capture_rate"], strict=True):
        cells = "  ".join(f"{e[-18:]}: {v:.1%}" for e, v in zip(evaders, row, strict=True))
        print(f"{name}: {cells}")
    print(f"-> {out}/crossplay.json, {out}/crossplay.png")
    return 0


# -- parser -----------------------------------------------------------------------------------


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="p2", help="scenario name (p1, p2) or YAML path")
    p.add_argument("--episodes", type=int, default=200, help="episodes (per cell for calibrate)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: the env's tensors are small, so thread hand-offs "
        "cost more than they save, most of all on a busy machine; results do not depend on it)",
    )
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="scenario fields, e.g. n_pursuers=1 max_steps=200 (unknown keys fail)",
    )


def _add_trained_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run folder")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="scenario fields")
    p.add_argument(
        "--evader",
        help="evader for a pursuer run (default: its training evader): "
        + ", ".join(evader_names())
        + ", a run folder or an actor file",
    )
    p.add_argument(
        "--pursuers",
        help="pursuers for an evader run (default: its training opponent): a scripted team "
        "or a run folder",
    )
    p.add_argument("--seed", type=_seed, default=0)


def _add_deploy_parsers(sub: Any) -> None:
    """The deployment commands: export, deploy, virtual-robot, dry-run, replay."""
    p = sub.add_parser("export", help="export a run's actor to ONNX with its policy.json")
    p.add_argument("run", help="training run folder")
    p.add_argument("--out", required=True, help="export folder to write")
    p.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint in the run (default: the run's policy, train.policy_checkpoint)",
    )
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("deploy", help="run the deployment runtime on an exported policy")
    p.add_argument("--policy", required=True, help="export folder (shoal export)")
    p.add_argument("--config", required=True, help="deploy.yaml (docs/deploy.md)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="deploy.yaml fields")
    p.add_argument("--duration", type=float, help="end the session after this many seconds")
    p.set_defaults(func=cmd_deploy)

    p = sub.add_parser("virtual-robot", help="simulated robots behind the wire formats")
    p.add_argument("--robots", type=int, required=True, help="number of robots (pursuers + 1)")
    p.add_argument("--serial", required=True, help="'pty' (a new pair), fd:N, or a port URL")
    p.add_argument("--poses", required=True, help="udp://HOST:PORT the runtime listens on")
    p.add_argument("--estop", help="udp://HOST:PORT of the runtime's e-stop (fault e-stop)")
    p.add_argument("--policy", help="export folder: its scenario and team (else --scenario)")
    p.add_argument("--scenario", default="p2", help="scenario without --policy (default p2)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="scenario fields")
    p.add_argument(
        "--team",
        default="pursuer",
        choices=("pursuer", "evader"),
        help="team the runtime commands (no --policy)",
    )
    p.add_argument("--opponent", default="flee", help="the other team's scripted policy")
    p.add_argument("--ids", help="robot ids in agent order, comma-separated (default 1..N)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--episode", type=int, default=0, help="env slot of the spawn batch")
    p.add_argument("--batch", type=int, default=1, help="spawn batch size (as shoal eval)")
    p.add_argument("--speedup", type=float, default=1.0, help="faster than real time")
    p.add_argument("--tracker-hz", type=float, default=20.0, help="pose rate (session Hz)")
    _add_virtual_fish_options(p)
    p.add_argument("--drop", type=float, default=0.0, help="drop pose datagrams (prob.)")
    p.add_argument("--delay", type=float, default=0.0, help="delay pose datagrams (s)")
    p.add_argument("--corrupt", type=float, default=0.0, help="corrupt pose datagrams (prob.)")
    p.add_argument(
        "--corrupt-commands", type=float, default=0.0, help="corrupt command frames (prob.)"
    )
    p.add_argument("--fault", default="none", choices=FAULTS, help="scheduled fault")
    p.add_argument("--fault-step", type=int, default=4, help="step of the fault")
    p.add_argument("--max-steps", type=int, help="episode length (default the scenario's)")
    p.add_argument("--duration", type=float, help="end after this many session seconds")
    p.add_argument("--hold", type=float, default=0.0, help="keep the radio open (wall s)")
    p.add_argument("--result", help="JSON file of the episode's figures")
    p.add_argument("--ready", help="JSON file written once listening (the pty's path)")
    p.add_argument("--log", help="session log of the robots' ground truth (JSON lines)")
    p.set_defaults(func=cmd_virtual_robot)

    p = sub.add_parser("dry-run", help="runtime + virtual robots end to end, with a fault")
    p.add_argument("--policy", required=True, help="run folder or export folder")
    p.add_argument("--fault", default="none", choices=FAULTS)
    p.add_argument("--json", help="write the report to this JSON file")
    p.add_argument("--episodes", type=int, default=1, help="episodes (spawns as shoal eval)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--speedup", type=float, default=10.0, help="x real time (default 10)")
    _add_virtual_fish_options(p)
    p.add_argument("--fault-step", type=int, default=4, help="decision step of the fault")
    p.add_argument("--evader", default="flee", help="scripted opponent (default flee)")
    p.add_argument("--max-steps", type=int, help="episode length (default the scenario's)")
    p.add_argument("--workdir", help="folder of the logs (default a new temporary folder)")
    p.add_argument(
        "--log-format",
        default="jsonl",
        choices=LOG_FORMATS,
        help="session logs as JSON lines (default) or MCAP (Foxglove, ROS tools)",
    )
    p.add_argument(
        "--live",
        help="serve a live view for Foxglove on PORT or HOST:PORT (host 127.0.0.1 by default)",
    )
    p.set_defaults(func=cmd_dry_run)

    p = sub.add_parser("track", help="overhead-camera tracker: synth frames, calibrate, run")
    p.add_argument("action", choices=("synth", "calibrate", "run"))
    p.add_argument("overrides", nargs="*", metavar="key=value", help="scenario fields")
    p.add_argument("--source", help="camera index (0), video file or image folder")
    p.add_argument("--layout", help="marker layout YAML (default: robots 0..N-1, corners 46-49)")
    p.add_argument("--calibration", help="calibration JSON of shoal track calibrate (run)")
    p.add_argument("--scenario", default="p2", help="scenario: pool size, robots (default p2)")
    p.add_argument("--rate", type=float, help="frame rate, Hz (image folders: default 20)")
    p.add_argument("--send", help="udp://HOST:PORT: send a pose packet per frame (run)")
    p.add_argument("--log", help="JSON lines of every frame's poses (run; a new file)")
    p.add_argument("--truth", help="truth.csv of synthetic frames: measure the errors (run)")
    p.add_argument("--json", help="write the report to this JSON file (run)")
    p.add_argument("--out", help="synth: frames folder; calibrate: calibration JSON")
    p.add_argument("--seconds", type=float, default=12.0, help="synth: episode length (s)")
    p.add_argument("--seed", type=_seed, default=0, help="synth: the episode's seed")
    p.add_argument("--pursuers", default="voronoi", help="synth: scripted pursuers")
    p.add_argument("--evader", default="flee", help="synth: scripted evader")
    p.set_defaults(func=cmd_track)

    p = sub.add_parser("replay", help="draw a session log: trajectory.png and episode.gif")
    p.add_argument("log", help="session log (JSON lines, or MCAP for a .mcap file)")
    p.add_argument("--out", help="output folder (default: the log's name without its suffix)")
    p.add_argument("--no-gif", action="store_true", help="skip the animation")
    p.set_defaults(func=cmd_replay)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2 (its own convention, kept)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        """Print ``shoal: error: message`` and exit with status 2."""
        self.exit(EXIT_BAD_INPUT, f"shoal: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    parser = _Parser(prog="shoal", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("train", help="train a team: shoal train CONFIG [key=value ...] [--out DIR]")
    p.add_argument(
        "config",
        nargs="?",
        default=None,
        help="experiment YAML or name in configs/experiments (default: p2_mhsa)",
    )
    p.add_argument(
        "overrides",
        nargs="*",
        help="experiment fields, e.g. seed=1 train.total_episodes=2000 (unknown keys fail)",
    )
    p.add_argument("--out", help="run folder (default: runs/<name>-s<seed>-<time>)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its checkpoint")
    p.add_argument(
        "--time-limit",
        type=float,
        metavar="SECONDS",
        default=None,
        help="stop training after this much wall-clock time (train.time_limit_s; default: "
        "none, the run trains its whole episode budget); the summary and eval.json say so",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a trained run: capture rate with interval, steps")
    _add_trained_args(p)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--json", help="write the summary to this JSON file")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render", help="trajectory picture and animation of a trained team")
    _add_trained_args(p)
    p.add_argument("--out", help="output folder (default: the run folder)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("export-evader", help="write an evader run's actor as a weights file")
    p.add_argument("run", help="evader training run folder")
    p.add_argument("--out", required=True, help="weights file to write (e.g. my_evader.pt)")
    p.set_defaults(func=cmd_export_evader)

    p = sub.add_parser(
        "simulate",
        help="run a scripted team against an evader: summary.json, trajectory.png, episode.gif",
    )
    _add_scenario_args(p)
    p.add_argument(
        "--pursuers", default="voronoi", help="scripted pursuer team: " + ", ".join(pursuer_names())
    )
    p.add_argument(
        "--evader",
        default="flee",
        help="evader: " + ", ".join(evader_names()) + ", a run folder or an actor file",
    )
    p.add_argument("--out", default="runs/simulate", help="output folder")
    p.add_argument("--no-gif", action="store_true", help="skip the episode animation")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "calibrate",
        help="table of every scripted team against every scripted evader into a markdown file",
    )
    _add_scenario_args(p)
    p.add_argument(
        "--out",
        default="docs/calibration.md",
        help="markdown file; only this scenario's section is replaced",
    )
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("fit-dynamics", help="fit the data-driven dynamics F_s to motion trials")
    p.add_argument("--data", help="CSV with columns f_hz,b_deg,v,omega (default: P2's table)")
    p.add_argument(
        "--from-log",
        nargs="+",
        metavar="LOG",
        help="fit to session logs instead (shoal deploy / dry-run): logged (f, b) and the "
        "velocities differenced from the logged poses, outliers rejected",
    )
    p.add_argument(
        "--out",
        default="fs_weights.pt",
        help="weights file to write (default: ./fs_weights.pt; the shipped one is read-only)",
    )
    p.add_argument("--report", help="JSON report to write")
    p.add_argument("--plot", help="PNG of fitted surfaces against the data")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--hidden", type=int, default=16, help="hidden width of the MLP")
    p.add_argument("--iters", type=int, default=3000, help="optimiser iterations")
    p.set_defaults(func=cmd_fit_dynamics)

    p = sub.add_parser(
        "selfplay",
        help="population self-play: pursuers vs the evader pool, then a best-response evader",
    )
    p.add_argument("config", help="the pursuers' experiment (e.g. p2_mhsa)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="pursuer experiment fields")
    p.add_argument("--rounds", type=int, default=2, help="rounds (default 2)")
    p.add_argument("--out", required=True, help="self-play folder (rerun to resume)")
    p.add_argument(
        "--pool",
        default=None,
        help="initial evader pool, comma-separated specs (default: the config's evader)",
    )
    p.add_argument("--evader-config", default="p2_evader", help="the evaders' experiment")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--crossplay-episodes", type=int, default=200)
    p.set_defaults(func=cmd_selfplay)

    p = sub.add_parser(
        "crossplay", help="capture rate of pursuer teams x evaders: crossplay.json + heat-map"
    )
    p.add_argument("--pursuers", required=True, help="comma-separated run folders / team names")
    p.add_argument("--evaders", required=True, help="comma-separated evader specs")
    p.add_argument("--config", default="p2_mhsa", help="experiment whose scenario is played")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="experiment fields")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=30_000)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_crossplay)

    p = sub.add_parser(
        "exploit",
        help="exploitability: capture rate against a best-response evader trained from scratch",
    )
    p.add_argument(
        "team",
        help="a pursuer run folder or a scripted team (voronoi, pronav, ...); several, "
        "comma-separated, make a team ensemble (one member drawn per episode)",
    )
    p.add_argument("overrides", nargs="*", metavar="key=value", help="scenario fields")
    p.add_argument(
        "--budget-steps",
        type=int,
        default=EXPLOIT_BUDGET_STEPS,
        help=f"env steps of the best response's training (default {EXPLOIT_BUDGET_STEPS})",
    )
    p.add_argument(
        "--budget-episodes",
        type=int,
        help="also stop the best response's training after this many episodes",
    )
    p.add_argument("--episodes", type=int, default=500, help="evaluation episodes")
    p.add_argument(
        "--seed",
        type=_seed,
        nargs="+",
        default=[0],
        help="the best response's seed; several train one each and report the worst",
    )
    p.add_argument(
        "--attacker",
        default=EVADER_CONFIG,
        help=f"the best response's experiment config (default {EVADER_CONFIG}: MARL-MHSA; "
        "p2_evader_mappo: MAPPO)",
    )
    p.add_argument("--out", help="folder of the evader's run (default runs/exploit-<team>)")
    p.add_argument("--json", help="write the result to this JSON file")
    p.set_defaults(func=cmd_exploit)

    p = sub.add_parser(
        "bench",
        help="benchmark suites: P2's table, the scaling study, P1's scripted comparison, "
        "exploitability curves of the table's teams",
    )
    p.add_argument("--suite", required=True, choices=SUITES)
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 per method (default 3)")
    p.add_argument(
        "--budget",
        choices=list(BUDGETS),
        default="full",
        help="full: each config's episode budget; quick: small budgets, minutes (labelled)",
    )
    p.add_argument("--backend", choices=BACKENDS, default="local")
    p.add_argument("--address", help="Ray cluster to join (e.g. HEAD:6379 or auto)")
    p.add_argument("--methods", help="only these rows, comma-separated (e.g. MARL-MHSA,MAPPO)")
    p.add_argument("--jobs", type=int, default=1, help="local: cells at a time (default 1)")
    p.add_argument(
        "--heldout",
        help="a folder of held-out evader actor files (*.pt) every p2 cell is also evaluated "
        "against (e.g. benchmarks/heldout_evaders)",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write the tables of the cells finished so far (partial, marked so)",
    )
    p.add_argument(
        "--restore",
        help="a suite's records.jsonl (its outputs hold one, e.g. a committed table's): its "
        "cells count as finished in --out, so the suite continues, or --report-only "
        "rewrites the tables, from that file",
    )
    p.add_argument("--out", required=True, help="bench folder (rerun to resume)")
    p.set_defaults(func=cmd_bench)
    _add_deploy_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # key=value words may come anywhere after the command (argparse stops collecting a
    # positional list at the first option): gather the stray ones as overrides
    stray = [w for w in extra if w.startswith("-") or "=" not in w]
    if stray or (extra and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(stray or extra)}")
    if extra:
        args.overrides = [*(args.overrides or []), *extra]
    try:
        _check_common(parser, args)
    except BadInput as exc:
        return _fail(str(exc))
    threads = getattr(args, "threads", None)
    if threads is not None and threads < 1:
        return _fail(f"--threads must be >= 1, got {threads}")
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    args.process_exits = argv is None  # the command line's process, not an in-process call
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # a path the user named cannot be used: one line, no traceback
        where = f"{exc.filename}: " if exc.filename else ""
        return _fail(f"{where}{exc.strerror or _one_line(exc)}")
    finally:
        torch.set_num_threads(previous)  # main() is also called in-process (tests)
        if argv is None:
            # the command is over (a stopped run has saved its checkpoint) and the process
            # only exits now: a second Ctrl-C here would break the interpreter's exit
            # handlers with a traceback, so from here on it is ignored
            signal.signal(signal.SIGINT, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())
