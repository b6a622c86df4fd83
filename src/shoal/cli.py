"""The ``shoal`` command line: train, eval, render, simulate, calibrate, fit-dynamics.

Every command validates its input first; bad input (an unknown option value, a scenario
override naming an unknown key, a malformed ``key=value``) prints one line
``shoal: error: ...`` on stderr and exits with status 2 before any work starts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from shoal.calibrate import calibration_rows, calibration_section, replace_section

EXIT_BAD_INPUT = 2


def _fail(msg: str) -> int:
    print(f"shoal: error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def cmd_fit_dynamics(args: argparse.Namespace) -> int:
    from shoal.robot.fit import DataError, fit_dynamics, load_trials, plot_fit, save_weights
    from shoal.robot.models import DEFAULT_TABLE, DEFAULT_WEIGHTS

    data = Path(args.data) if args.data else Path(str(DEFAULT_TABLE))
    try:
        trials = load_trials(data)
    except DataError as exc:
        return _fail(str(exc))
    out = Path(args.out) if args.out else Path(str(DEFAULT_WEIGHTS))
    print(
        f"fitting F_s to {len(trials)} trials from {data} (seed {args.seed}, "
        f"{len(trials)} leave-one-out refits batched alongside)"
    )
    result = fit_dynamics(trials, hidden=args.hidden, iters=args.iters, seed=args.seed)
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
    print(f"weights -> {out}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(rep, indent=2))
        print(f"report  -> {args.report}")
    if args.plot:
        plot_fit(result, trials, args.plot)
        print(f"plot    -> {args.plot}")
    return 0


# --------------------------------------------------------------------------------------------
# shared: validated scenario + scripted teams for run_episodes
# --------------------------------------------------------------------------------------------


class _BadInput(Exception):
    """A user error found while setting up a command (exit status 2, one-line message)."""


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _overrides(items: list[str] | None) -> dict[str, Any]:
    """``key=value`` words -> scenario overrides (values parsed as YAML scalars)."""
    from shoal.config import ConfigError, parse_overrides

    try:
        return parse_overrides(items)
    except ConfigError as exc:
        raise _BadInput(_one_line(exc)) from exc


def _env_factory(
    scenario: str, evader: str, overrides: dict[str, Any], device: str = "cpu"
) -> Callable[[int], Any]:
    """``factory(num_envs)`` for :func:`shoal.evaluate.run_episodes`, validated up front.

    Builds one env right away, so an unknown override key or evader fails before any work.
    One env is kept per batch size: run_episodes reseeds and resets every slot of the env it
    gets, so a reused env gives exactly the numbers of a fresh one without rebuilding the
    motion model (the data-driven model's tracker table costs seconds per instance).
    """
    from shoal.config import ConfigError
    from shoal.env.core import make_env

    def build(n: int):
        return make_env(scenario, num_envs=n, device=device, evader=evader, **overrides)

    try:
        probe = build(1)
    except (ConfigError, ValueError) as exc:
        raise _BadInput(_one_line(exc)) from exc
    cache: dict[int, Any] = {1: probe}

    def factory(n: int):
        if n not in cache:
            cache[n] = build(n)
        return cache[n]

    return factory


def _check_team(name: str) -> None:
    from shoal.policies import PURSUERS

    if name not in PURSUERS:
        raise _BadInput(f"unknown pursuer team {name!r}; choose one of {', '.join(PURSUERS)}")


def _team(name: str, seed: int) -> Callable[[Any], Callable]:
    """``pursuers(env)`` for run_episodes: the named scripted team, its generator seeded."""
    import torch

    from shoal.policies import make_pursuers

    def pursuers(env):
        g = torch.Generator(device=env.device).manual_seed(seed)
        return make_pursuers(name, env.context("pursuer"), generator=g)

    return pursuers


def _format_overrides(items: list[str] | None) -> str:
    """The override words as the user typed them (whitespace around ``=`` dropped)."""
    return " ".join(
        f"{k.strip()}={v.strip()}" for k, _, v in (w.partition("=") for w in items or [])
    )


# --------------------------------------------------------------------------------------------
# simulate
# --------------------------------------------------------------------------------------------


def cmd_simulate(args: argparse.Namespace) -> int:
    """Batched episodes of one scripted team against one evader: summary.json + pictures."""
    from shoal.evaluate import run_episodes

    if args.episodes < 1:
        return _fail(f"--episodes must be >= 1, got {args.episodes}")
    try:
        overrides = _overrides(args.overrides)
        _check_team(args.pursuers)
        factory = _env_factory(args.scenario, args.evader, overrides, args.device)
    except _BadInput as exc:
        return _fail(str(exc))
    env = factory(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = run_episodes(
        factory,
        _team(args.pursuers, args.seed),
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
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    title = f"{args.scenario}: {args.pursuers} x{env.n_pursuers} vs {args.evader}"
    if result.trajectory is not None:
        from shoal.plots import animate_episode, plot_trajectory

        plot_trajectory(result.trajectory, out / "trajectory.png", title=title)
        if not args.no_gif:
            animate_episode(result.trajectory, out / "episode.gif", title=title)
    print(f"{title}: {result.line()} ({wall:.1f} s) -> {out}/")
    return 0


# --------------------------------------------------------------------------------------------
# calibrate
# --------------------------------------------------------------------------------------------


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Every scripted team against every scripted evader; one markdown section per scenario."""
    from tqdm.auto import tqdm

    from shoal.evaluate import run_episodes
    from shoal.policies import EVADERS

    if args.episodes < 1:
        return _fail(f"--episodes must be >= 1, got {args.episodes}")
    evaders = list(EVADERS)
    try:
        overrides = _overrides(args.overrides)
        base = _env_factory(args.scenario, evaders[0], overrides, args.device)
    except _BadInput as exc:
        return _fail(str(exc))
    cfg = base(1).cfg
    rows = calibration_rows(cfg.n_pursuers)
    heading = args.scenario + (f" ({_format_overrides(args.overrides)})" if overrides else "")
    out = Path(args.out)
    factories: dict[tuple, Callable[[int], Any]] = {(evaders[0], ()): base}
    results: dict = {}
    t0 = time.perf_counter()
    bar = tqdm(total=len(rows) * len(evaders), desc=f"calibrate {heading}", unit="cell")
    try:
        for evader in evaders:
            for row in rows:
                key = (evader, row.extra)
                if key not in factories:  # one env per (evader, team size): see _env_factory
                    factories[key] = _env_factory(
                        args.scenario, evader, {**overrides, **dict(row.extra)}, args.device
                    )
                bar.set_postfix_str(f"{row.label} vs {evader}")
                results[(row, evader)] = run_episodes(
                    factories[key],
                    _team(row.team, args.seed),
                    args.episodes,
                    seed=args.seed,
                    record=False,
                    progress=False,
                )
                bar.update(1)
    except _BadInput as exc:
        return _fail(str(exc))
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    words = ["shoal calibrate", f"--scenario {args.scenario}", f"--episodes {args.episodes}"]
    if args.seed:
        words.append(f"--seed {args.seed}")
    if overrides:
        words.append(_format_overrides(args.overrides))
    section = calibration_section(
        heading, cfg, results, rows, evaders, args.episodes, args.seed, " ".join(words), wall
    )
    old = out.read_text() if out.is_file() else ""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(replace_section(old, heading, section))
    tmp.replace(out)
    print(section, end="")
    print(f"calibrated {len(results)} cells x {args.episodes} episodes in {wall:.1f} s -> {out}")
    return 0


# --------------------------------------------------------------------------------------------
# parser
# --------------------------------------------------------------------------------------------


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="p2", help="scenario name (p1, p2) or YAML path")
    p.add_argument("--episodes", type=int, default=200, help="episodes (per cell for calibrate)")
    p.add_argument("--seed", type=int, default=0)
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


def _print_eval(name: str, summary: dict) -> None:
    lo, hi = summary["success_rate_ci"]
    steps = summary["mean_success_steps"]
    t = summary["mean_capture_time_s"]
    print(
        f"  vs {name:<12} success {summary['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]  "
        f"mean success steps {'n/a' if steps is None else f'{steps:.1f}'}  "
        f"mean capture time {'n/a' if t is None else f'{t:.1f} s'}"
    )


def cmd_train(args: argparse.Namespace) -> int:
    from shoal.checkpoint import CheckpointError
    from shoal.config import ConfigError, load_experiment, parse_overrides
    from shoal.train import Trainer, TrainingDiverged, finish_run, new_run_dir, resume_trainer

    try:
        if args.resume:
            if args.config or args.overrides:
                return _fail("--resume takes no config or overrides (the run's own are used)")
            trainer = resume_trainer(args.resume)
            print(
                f"resuming {args.resume} at episode {trainer.episodes} "
                f"(stage {trainer.curriculum.name})"
            )
        else:
            cfg = load_experiment(args.config, parse_overrides(args.overrides))
            run_dir = Path(args.out) if args.out else new_run_dir(cfg)
            if (run_dir / "checkpoints" / "last.pt").exists():
                return _fail(
                    f"{run_dir} already holds a run; use --resume {run_dir} or another --out"
                )
            trainer = Trainer(cfg, run_dir)
            print(
                f"training {cfg.name} ({cfg.algo.name} on {cfg.scenario}, seed {cfg.seed}) "
                f"-> {run_dir}"
            )
    except (ConfigError, CheckpointError, ValueError) as exc:
        return _fail(str(exc))
    try:
        summary = trainer.run()
    except TrainingDiverged as exc:
        return _fail(str(exc))
    print(
        f"{summary['status']}: {summary['episodes']} episodes, {summary['updates']} updates, "
        f"{summary['wall_s']:.0f} s, stage {summary['stage']}"
    )
    if summary["status"] == "interrupted":
        print(f"checkpoint saved; continue with: shoal train --resume {trainer.run_dir}")
        return 0
    results = finish_run(trainer)
    for name, s in results["evaders"].items():
        if "error" in s:
            print(f"  vs {name:<12} skipped: {s['error']}")
        else:
            _print_eval(name, s)
    print(f"episodes to convergence: {results['episodes_to_convergence']}")
    print(
        f"run folder: {trainer.run_dir} (eval.json, metrics.csv, learning_curve.png, checkpoints/)"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from shoal.checkpoint import CheckpointError
    from shoal.config import ConfigError, load_scenario, parse_overrides
    from shoal.env.core import PursuitEnv
    from shoal.evaluate import run_episodes
    from shoal.policy import load_policy

    try:
        policy = load_policy(args.run)
        cfg = policy.cfg
        scenario = load_scenario(
            cfg.scenario, {**cfg.scenario_overrides, **parse_overrides(args.overrides)}
        )
        evader = args.evader or cfg.evader
        res = run_episodes(
            lambda n: PursuitEnv(scenario, num_envs=n, evader=evader),
            policy.team_policy,
            args.episodes,
            seed=args.seed,
            record=False,
        )
    except (CheckpointError, ConfigError, ValueError) as exc:
        return _fail(str(exc))
    summary = {"run": str(args.run), "evader": evader, "seed": args.seed, **res.summary()}
    print(f"{args.run} vs {evader}: {res.line()}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from shoal.checkpoint import CheckpointError
    from shoal.config import load_scenario
    from shoal.env.core import PursuitEnv
    from shoal.evaluate import run_episodes
    from shoal.plots import animate_episode, plot_trajectory
    from shoal.policy import load_policy

    try:
        policy = load_policy(args.run)
    except CheckpointError as exc:
        return _fail(str(exc))
    cfg = policy.cfg
    scenario = load_scenario(cfg.scenario, cfg.scenario_overrides)
    evader = args.evader or cfg.evader
    res = run_episodes(
        lambda n: PursuitEnv(scenario, num_envs=n, evader=evader),
        policy.team_policy,
        1,
        seed=args.seed,
        record=True,
        progress=False,
    )
    out = Path(args.out) if args.out else Path(args.run)
    png = plot_trajectory(
        res.trajectory, out / "trajectory.png", title=f"{cfg.name} vs {evader} (seed {args.seed})"
    )
    gif = animate_episode(res.trajectory, out / "episode.gif")
    print(f"trajectory: {png}\nanimation:  {gif}")
    return 0


def cmd_export_evader(args: argparse.Namespace) -> int:
    from shoal.checkpoint import CheckpointError
    from shoal.policies.learned import ADVERSARIAL, export_evader

    try:
        out = export_evader(args.run, args.out or str(ADVERSARIAL))
    except (CheckpointError, ValueError, KeyError) as exc:
        return _fail(str(exc))
    print(f"evader actor -> {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shoal", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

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
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a trained run: success with interval, steps")
    p.add_argument("run", help="run folder")
    p.add_argument("overrides", nargs="*", help="scenario fields for the evaluation")
    p.add_argument("--evader", help="evader to play (default: the run's training evader)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the summary to this JSON file")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render", help="trajectory picture and animation of a trained team")
    p.add_argument("run", help="run folder")
    p.add_argument("--evader", help="evader to play (default: the run's training evader)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="output folder (default: the run folder)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("export-evader", help="ship an evader run's actor as a weights file")
    p.add_argument("run", help="evader training run folder")
    p.add_argument("--out", help="weights file (default: the package's adversarial.pt)")
    p.set_defaults(func=cmd_export_evader)

    p = sub.add_parser(
        "simulate",
        help="run a scripted team against an evader: summary.json, trajectory.png, episode.gif",
    )
    _add_scenario_args(p)
    p.add_argument(
        "--pursuers",
        default="voronoi",
        help="scripted pursuer team: random, pure-pursuit, pronav, voronoi, encircle",
    )
    p.add_argument(
        "--evader", default="flee", help="evader: stationary, random, flee, sampling, adversarial"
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
    p.add_argument("--out", help="weights file to write (default: the package's shipped weights)")
    p.add_argument("--report", help="JSON report to write")
    p.add_argument("--plot", help="PNG of fitted surfaces against the data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", type=int, default=16, help="hidden width of the MLP")
    p.add_argument("--iters", type=int, default=3000, help="optimiser iterations")
    p.set_defaults(func=cmd_fit_dynamics)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    threads = getattr(args, "threads", None)
    if threads is not None and threads < 1:
        return _fail(f"--threads must be >= 1, got {threads}")
    previous = None
    if threads is not None:
        import torch

        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:  # main() is also called in-process (tests)
            torch.set_num_threads(previous)


if __name__ == "__main__":
    sys.exit(main())
