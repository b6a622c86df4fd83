"""The end of a training run: the final evaluation, eval.json and the learning curves.

:func:`finish_run` evaluates the run's policy (``train.policy_checkpoint``: the learner as it
ends, or best.pt's actor) on the full task against each final opponent (``eval.evaders``,
or an evader run's pursuers), writes eval.json (with how training ended and the episodes to
convergence) and the plots. :func:`train_to_end` is the one start-to-finish path the CLI and
self-play share.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from shoal.checkpoint import CheckpointError, write_json
from shoal.logs import read_metrics
from shoal.make import PolicySpec
from shoal.policies.learned import load_policy, policy_checkpoint
from shoal.train.live import LIVE_FILE
from shoal.viz import plot_learning_curve

if TYPE_CHECKING:
    from shoal.train.runner import Runner

FINAL_EVAL_SEED = 20_000  # the final evaluation's seed (periodic evaluations use others)


def episodes_to_convergence(
    rows: list[dict[str, float]], tol: float = 0.05, team: str = "pursuer"
) -> int | None:
    """Episodes to convergence (docs/bench.md): with S_final the mean success of the last
    three evaluations, the smallest training-episode count E such that every evaluation at or
    after E has success >= S_final - tol (up to float rounding: a rate exactly on the
    threshold qualifies). Success is the team's own: capture for the pursuers, escape
    (1 - capture) for an evader run. None without evaluations."""
    rows = [r for r in rows if "success_rate" in r]
    if not rows:
        return None
    own = [r["success_rate"] if team == "pursuer" else 1.0 - r["success_rate"] for r in rows]
    s_final = sum(own[-3:]) / len(own[-3:])
    conv = int(rows[-1]["episodes"])
    for r, rate in zip(reversed(rows), reversed(own), strict=True):
        if rate >= s_final - tol - 1e-9:
            conv = int(r["episodes"])
        else:
            break
    return conv


def final_opponents(runner: Runner) -> list[PolicySpec]:
    """Who the final evaluation plays: the configured evaders, or an evader run's pursuers."""
    if runner.team.name == "pursuer":
        return list(runner.cfg.eval.evaders)
    return [runner.opponent_spec]


def finish_run(runner: Runner, episodes: int | None = None) -> dict:
    """Final evaluation on the full task against each opponent, eval.json, learning curves
    (under the run folder's lock: taken here unless the runner holds it)."""
    took = runner.lock()
    try:
        return _finish(runner, episodes)
    finally:
        if took:
            runner.unlock()


def _finish(runner: Runner, episodes: int | None) -> dict:
    cfg = runner.cfg
    n = episodes or cfg.eval.episodes
    # the run's policy (train.policy_checkpoint): the learner as it ends, or best.pt's actor
    checkpoint = policy_checkpoint(runner.run_dir)
    actor = None
    if checkpoint != "last.pt":
        actor = load_policy(runner.run_dir, checkpoint).actor
    results: dict[str, Any] = {
        "run": str(runner.run_dir),
        "algo": cfg.algo.name,
        "team": runner.team.name,
        "scenario": cfg.scenario,
        "seed": cfg.seed,
        "checkpoint": checkpoint,
        "train_episodes": runner.episodes,
        "train_env_steps": runner.env_steps,
        "train_wall_s": round(runner.wall_s, 2),
        # how training ended: "finished" (its whole budget) or "time limit" (the explicit
        # train.time_limit_s cap stopped it first: a less trained team than the recipe's)
        "train_status": runner.stop_status or "finished",
        "train_budget_episodes": cfg.train.total_episodes,
        "train_time_limit_s": cfg.train.time_limit_s,
        "evaders" if runner.team.name == "pursuer" else "pursuers": {},
    }
    table = results["evaders" if runner.team.name == "pursuer" else "pursuers"]
    for opp in final_opponents(runner):
        try:
            res = runner.evaluate(opp, n, seed=FINAL_EVAL_SEED, actor=actor)
        except (ValueError, FileNotFoundError, CheckpointError) as exc:
            table[str(opp)] = {"error": str(exc)}
            continue
        table[str(opp)] = res.summary()
    if runner.live is not None:
        runner.live.export(runner.run_dir / LIVE_FILE, str(runner.run_dir))
        results["live_opponent"] = runner.live.summary()
    rows = read_metrics(runner.run_dir)
    results["episodes_to_convergence"] = episodes_to_convergence(rows, team=runner.team.name)
    write_json(runner.run_dir / "eval.json", results)
    if rows:
        plot_learning_curve(
            rows,
            runner.run_dir / "learning_curve.png",
            x="episodes",
            title=f"{cfg.name}: success vs training episodes",
        )
        plot_learning_curve(
            rows,
            runner.run_dir / "success_vs_wallclock.png",
            x="wall_s",
            title=f"{cfg.name}: success vs wall-clock",
            xlabel="wall-clock (s)",
        )
        survival = [
            {"episodes": r["episodes"], "survival_s": r["mean_episode_steps"] * runner.scenario.dt}
            for r in rows
            if r.get("mean_episode_steps") is not None and r.get("episodes") is not None
        ]
        if runner.team.name == "evader" and survival:
            # how long the evader lasts at each periodic evaluation (P1's survival time)
            plot_learning_curve(
                survival,
                runner.run_dir / "survival_vs_episodes.png",
                x="episodes",
                y="survival_s",
                title=f"{cfg.name}: the evader's survival time vs training episodes",
                ylabel="mean episode length (s): capture or time-out",
            )
    return results


def train_to_end(runner: Runner) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Run ``runner`` to its budget (or its stop) and, unless it was interrupted, its final
    evaluation: (the run's summary, eval.json's content or None when interrupted)."""
    summary = runner.run()
    if summary["status"] == "interrupted":
        return summary, None
    return summary, finish_run(runner)


__all__ = [
    "FINAL_EVAL_SEED",
    "episodes_to_convergence",
    "final_opponents",
    "finish_run",
    "train_to_end",
]
