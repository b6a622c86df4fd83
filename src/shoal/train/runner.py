"""The training runner: a short loop that calls the learner in order and holds no maths.

    act -> env.step -> learner.process_env_step -> learner.update -> count episodes
        -> curriculum -> log / evaluate / checkpoint

A run folder holds config.yaml (resolved), metrics.csv, tensorboard/, checkpoints/{last.pt,
best.pt}, eval.json and plots. ``--resume`` restores every piece of state (the learner's
networks, optimisers, data and RNG, the env's state including its policies' RNG, the
curriculum), so a resumed run ends with bitwise the same parameters as an uninterrupted one.

One training at a time owns a run folder (:meth:`Runner.lock`, :mod:`shoal.train.runfolder`);
the final evaluation and report are :mod:`shoal.train.finish`. A run starts by tidying what a
kill -9 can leave behind: temp files of an interrupted checkpoint write, and metrics.csv rows
logged after the checkpoint it continues from.
Either team can learn; the other is played by the env (a scripted, shipped or learned policy,
see :mod:`shoal.make`).
"""

from __future__ import annotations

import csv
import math
import signal
import time
from pathlib import Path
from types import FrameType
from typing import Any

import torch
import yaml
from tqdm.auto import tqdm

from shoal.algos.base import env_step, make_learner
from shoal.checkpoint import (
    CheckpointError,
    atomic_write,
    load_checkpoint,
    save_checkpoint,
)
from shoal.config import ExperimentConfig, from_dict, load_scenario, to_dict
from shoal.env.core import PursuitEnv
from shoal.evaluate import MAX_BATCH, EvalResult, run_episodes
from shoal.logs import RunLogger, check_metrics
from shoal.make import PolicySpec, attach, resolve_policy
from shoal.policies.actors import actor_record
from shoal.policies.learned import LearnedPolicy
from shoal.policies.mixture import MixturePolicy
from shoal.train.curriculum import Curriculum, apply_stage
from shoal.train.finish import final_opponents
from shoal.train.live import LiveOpponent
from shoal.train.runfolder import RunLock, check_same_run

METRIC_FIELDS = [
    "episodes",
    "env_steps",
    "updates",
    "wall_s",
    "stage",
    "train_success",
    "success_rate",
    "success_rate_lo",
    "success_rate_hi",
    "mean_success_steps",
    "mean_episode_steps",  # over every evaluation episode: the evader's survival time
    "critic_loss",
    "actor_loss",
    "entropy",
]
SUCCESS_WINDOW = 200  # training episodes in the rolling success rate shown and logged


class TrainingDiverged(RuntimeError):
    """A loss became non-finite; the last good checkpoint is kept."""


class Runner:
    """One training run of ``cfg.train.team`` in ``run_dir``."""

    def __init__(self, cfg: ExperimentConfig, run_dir: str | Path, progress: bool = True) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.progress = progress
        t = cfg.train
        torch.set_num_threads(max(1, t.threads))
        self.scenario = load_scenario(cfg.scenario, cfg.scenario_overrides)
        self.env = PursuitEnv(self.scenario, num_envs=t.num_envs)
        self.team = self.env.team(t.team)
        attach(self.env, self.team.opponent, self.opponent_spec)
        pool = self.env.policies.get(self.team.opponent)
        if t.opponent_sampling == "pfsp" and isinstance(pool, MixturePolicy):
            pool.prioritize(floor=t.pfsp_floor)  # (a single opponent: nothing to prioritize)
        self.live: LiveOpponent | None = None  # co-training: a learning member of the pool
        if t.live_opponent is not None:
            self.live = LiveOpponent(
                self.env, self.team.opponent, t.live_opponent, t.live_share, cfg.seed
            )
        self.curriculum = Curriculum(self.scenario, enabled=t.curriculum)
        apply_stage(self.env, self.curriculum.stage)
        self.env.reset(seed=cfg.seed)
        self.state = self.env.state()
        self.learner = make_learner(
            cfg.algo.name,
            self.team,
            cfg.algo.params,
            cfg.seed,
            t.num_envs,
            source=f"experiment {cfg.name}",
        )
        self.episodes = 0
        self.env_steps = 0
        self.wall_s = 0.0
        self.limit_from_s = 0.0  # train.time_limit_s counts from here: 0, or where it resumed
        self.success_window: list[float] = []
        self.best = -1.0
        self.last_losses: dict[str, float] = {}
        self.stop_requested = False
        self.stop_status: str | None = None  # how the last run() ended (payload: "counters")
        self._eval_envs: dict[tuple[str, int], PursuitEnv] = {}
        self._lock = RunLock(self.run_dir)
        self.check_final_opponents()

    def check_final_opponents(self) -> None:
        """ValueError naming the first opponent of the final evaluation (``eval.evaders``)
        that does not resolve, before any training. Loading them leaves every random stream
        as it was."""
        team = self.env.team(self.team.opponent)
        with torch.random.fork_rng(devices=[]):
            for spec in final_opponents(self):
                try:
                    resolve_policy(spec, team, torch.Generator().manual_seed(0))
                except (ValueError, FileNotFoundError, CheckpointError) as exc:
                    raise ValueError(f"eval.evaders: {spec!r}: {exc}") from None

    # -- the run folder -------------------------------------------------------------------

    def lock(self) -> bool:
        """Own the run folder (RunFolderBusy if another training does). Returns True if this
        call took the lock, False if this runner held it already. Nothing else is written."""
        if self._lock.held:
            return False
        self._lock.acquire()
        return True

    def unlock(self) -> None:
        """Give the run folder back (the lock also goes with the process, or this runner)."""
        self._lock.release()

    def _tidy(self) -> None:
        """Remove what a kill -9 can leave: temp files of a checkpoint write, and metrics rows
        logged after the checkpoint this run continues from (they would be logged again)."""
        for tmp in (self.run_dir / "checkpoints").glob(".*.pt.*.tmp"):
            tmp.unlink(missing_ok=True)
        path = self.run_dir / "metrics.csv"
        if not path.is_file():
            return
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows or "episodes" not in rows[0]:
            return
        col = rows[0].index("episodes")

        def keep(row: list[str]) -> bool:
            try:
                return float(row[col]) <= self.episodes
            except (IndexError, ValueError):
                return False  # a row cut short by the kill

        kept = [rows[0]] + [r for r in rows[1:] if keep(r)]
        if len(kept) < len(rows):

            def write(tmp: Path) -> None:
                with tmp.open("w", newline="") as fh:
                    csv.writer(fh).writerows(kept)

            atomic_write(path, write)

    @property
    def opponent_spec(self) -> PolicySpec:
        """Who plays the other team: the configured evader, or the pursuers of an evader run."""
        if self.team.name == "pursuer":
            return self.cfg.evader
        run = self.cfg.train.opponent_run
        if run is None:
            raise ValueError("train.team=evader needs train.opponent_run (a pursuer run folder)")
        return run

    # -- checkpoints ----------------------------------------------------------------------

    def payload(self) -> dict[str, Any]:
        """Everything a resume needs, and what loading the policy needs."""
        return {
            "config": to_dict(self.cfg),
            "algo_name": self.cfg.algo.name,
            "team": self.team.describe(),
            "actor_record": actor_record(self.learner.actor),
            "algo": self.learner.state_dict(),
            "env": self.env.state_dict(),
            "curriculum": self.curriculum.state_dict(),
            "counters": {
                "episodes": self.episodes,
                "env_steps": self.env_steps,
                "wall_s": self.wall_s,
                "best": self.best,
                "stop_status": self.stop_status,
            },
            "success_window": list(self.success_window),
            "torch_rng": torch.get_rng_state(),
            **({} if self.live is None else {"live": self.live.state_dict()}),
        }

    def save(self, name: str = "last.pt") -> Path:
        """Write checkpoints/<name> atomically."""
        path = self.run_dir / "checkpoints" / name
        save_checkpoint(path, self.payload())
        return path

    def restore(self, blob: dict[str, Any], source: str = "checkpoint") -> None:
        """Continue from a :meth:`payload` (CheckpointError if it belongs to another task)."""
        if blob.get("team") != self.team.describe():
            raise CheckpointError(
                f"{source}: trained for {blob.get('team')}, this run's task is "
                f"{self.team.describe()}"
            )
        try:
            self.learner.load_state_dict(blob["algo"])
            self.curriculum.load_state_dict(blob["curriculum"])
            self.env.load_state_dict(blob["env"])
            if self.live is not None:
                self.live.load_state_dict(blob["live"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{source}: does not fit this run ({exc})") from exc
        self.state = self.env.state()
        c = blob["counters"]
        self.episodes, self.env_steps = int(c["episodes"]), int(c["env_steps"])
        self.wall_s, self.best = float(c["wall_s"]), float(c["best"])
        self.limit_from_s = self.wall_s  # a resumed run gets its time limit again
        self.stop_status = c.get("stop_status")
        self.success_window = [float(x) for x in blob["success_window"]]
        torch.set_rng_state(blob["torch_rng"])

    # -- evaluation -----------------------------------------------------------------------

    def evaluate(
        self,
        opponent: PolicySpec,
        episodes: int,
        seed: int,
        record: bool = False,
        actor: torch.nn.Module | None = None,
    ) -> EvalResult:
        """The learner's deterministic policy (or ``actor``'s, e.g. a saved checkpoint's)
        against ``opponent`` on the full task."""
        key = (str(opponent), min(episodes, MAX_BATCH))

        def factory(n: int) -> PursuitEnv:
            if (str(opponent), n) not in self._eval_envs:
                env = PursuitEnv(self.scenario, num_envs=n)
                attach(env, self.team.opponent, opponent)
                self._eval_envs[(str(opponent), n)] = env
            return self._eval_envs[(str(opponent), n)]

        factory(key[1])  # fail early on a bad opponent
        policy = LearnedPolicy(self.learner.actor if actor is None else actor)
        return run_episodes(
            factory,
            lambda env: policy,
            episodes,
            seed=seed,
            record=record,
            progress=False,
            team=self.team.name,
        )

    def score(self, res: EvalResult) -> float:
        """This team's success in an evaluation (the evader's is escape)."""
        return res.success_rate if self.team.name == "pursuer" else 1.0 - res.success_rate

    # -- the loop ---------------------------------------------------------------------------

    def _request_stop(self, signum: int, frame: FrameType | None) -> None:
        self.stop_requested = True  # checkpoint and exit at the next loop boundary

    def _stop_reason(self, iterations: int, max_iterations: int | None) -> str | None:
        t = self.cfg.train
        if self.stop_requested:
            return "interrupted"
        if t.time_limit_s is not None and self.wall_s - self.limit_from_s >= t.time_limit_s:
            return "time limit"
        if max_iterations is not None and iterations >= max_iterations:
            return "paused"
        return None

    def step(self) -> torch.Tensor:
        """One batched env step and the learning due after it. Returns done [E]."""
        env, team, learner, live = self.env, self.team, self.learner, self.live
        obs = env.observations()
        actions = learner.act(obs[team.name], self.state, explore=True)
        if live is not None:
            live.before_step()
        next_obs, rewards, term, trunc, info = env.step({team.name: actions})
        next_state = env.state()
        learner.process_env_step(
            env_step(
                team, obs, self.state, actions, rewards, next_obs, next_state, term, trunc, info
            )
        )
        if live is not None:
            live.after_step(obs, self.state, rewards, next_obs, next_state, term, trunc, info)
        self.state = next_state
        losses = learner.update()
        if not all(math.isfinite(v) for v in losses.values()):
            raise TrainingDiverged(
                f"non-finite loss at update {learner.updates}: {losses}; "
                f"the last good checkpoint is {self.run_dir / 'checkpoints' / 'last.pt'}"
                + ("" if (self.run_dir / "checkpoints" / "last.pt").exists() else " (none yet)")
            )
        if losses:
            self.last_losses = losses
        self.env_steps += env.num_envs
        done = term | trunc
        if bool(done.any()):
            self._count_episodes(team.success(term, trunc)[done].float().tolist())
        return done

    def _count_episodes(self, wins: list[float]) -> None:
        self.success_window = (self.success_window + wins)[-SUCCESS_WINDOW:]
        self.episodes += len(wins)
        if self.curriculum.record(wins):
            apply_stage(self.env, self.curriculum.stage)

    def run(self, max_iterations: int | None = None) -> dict[str, Any]:
        """Train until total_episodes or total_env_steps (or the time limit, Ctrl-C or
        SIGTERM). Returns a summary; the last checkpoint is always saved. Takes the run
        folder's lock unless the runner holds it (and then gives back only a lock it took)."""
        cfg = self.cfg
        took = self.lock()  # before anything is written
        try:
            self._tidy()
            text = yaml.safe_dump(to_dict(cfg), sort_keys=False)  # atomic: a resume reads it
            atomic_write(self.run_dir / "config.yaml", lambda p: p.write_text(text))
            return self._loop(max_iterations)
        finally:
            if took:
                self.unlock()

    def _loop(self, max_iterations: int | None) -> dict[str, Any]:
        cfg, t = self.cfg, self.cfg.train
        logger = RunLogger(self.run_dir, METRIC_FIELDS)
        handlers = {
            s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)
        }
        # an env-step budget (evader runs: short episodes) is what ends training: count it
        by_steps = t.total_env_steps is not None
        bar = tqdm(
            total=t.total_env_steps if by_steps else t.total_episodes,
            initial=self.env_steps if by_steps else self.episodes,
            desc=cfg.name,
            unit="step" if by_steps else "ep",
            unit_scale=by_steps,
            disable=not self.progress,
            dynamic_ncols=True,
        )
        next_eval = (self.episodes // t.eval_every + 1) * t.eval_every
        iterations, status = 0, "finished"
        self.stop_status = None
        start = time.perf_counter() - self.wall_s
        try:
            while self.episodes < t.total_episodes and (
                t.total_env_steps is None or self.env_steps < t.total_env_steps
            ):
                reason = self._stop_reason(iterations, max_iterations)
                if reason is not None:
                    status = reason
                    break
                before, steps_before = self.episodes, self.env_steps
                self.step()
                self.wall_s = time.perf_counter() - start
                iterations += 1
                if by_steps:
                    bar.update(self.env_steps - steps_before)
                if self.episodes > before:
                    if not by_steps:
                        bar.update(self.episodes - before)
                    rate = sum(self.success_window) / len(self.success_window)
                    extra = {"episodes": self.episodes} if by_steps else {}
                    bar.set_postfix(success=f"{rate:.2f}", stage=self.curriculum.name, **extra)
                if self.episodes >= next_eval:
                    self._periodic_eval(logger)
                    next_eval = (self.episodes // t.eval_every + 1) * t.eval_every
            self.stop_status = status
            self.save()
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
            bar.close()
            logger.close()
        return {
            "status": status,
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.learner.updates,
            "wall_s": round(self.wall_s, 2),
            "stage": self.curriculum.name,
        }

    def _periodic_eval(self, logger: RunLogger) -> None:
        t = self.cfg.train
        res = self.evaluate(self.opponent_spec, t.eval_episodes, seed=10_000)
        rate = sum(self.success_window) / max(1, len(self.success_window))
        row = {
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.learner.updates,
            "wall_s": round(self.wall_s, 2),
            "stage": self.curriculum.stage,
            "train_success": round(rate, 4),
            "success_rate": res.success_rate,
            "success_rate_lo": res.success_rate_ci[0],
            "success_rate_hi": res.success_rate_ci[1],
            "mean_success_steps": res.mean_success_steps or "",
            "mean_episode_steps": res.mean_episode_steps,
            **{k: round(v, 5) for k, v in self.last_losses.items() if k in METRIC_FIELDS},
        }
        logger.log(row, self.episodes)
        score = self.score(res)
        better = self.curriculum.final and score >= self.best
        if better:
            self.best = score  # before last.pt is written: a resume must know this best
        self.save()
        if better:
            self.save("best.pt")


def resume_runner(run_dir: str | Path, progress: bool = True) -> Runner:
    """Rebuild a Runner from run_dir/checkpoints/last.pt. Writes nothing: CheckpointError if
    the checkpoint is unusable, belongs to another run (its config is not the folder's
    config.yaml) or to another task; :meth:`Runner.run` then tidies the folder."""
    run_dir = Path(run_dir)
    path = run_dir / "checkpoints" / "last.pt"
    blob = load_checkpoint(path)
    try:
        cfg = from_dict(ExperimentConfig, blob["config"], str(path))
    except Exception as exc:
        raise CheckpointError(f"{path}: checkpoint config unreadable ({exc})") from exc
    check_same_run(run_dir, blob, str(path))
    try:
        check_metrics(run_dir)  # the file the run appends to, before any work
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None
    runner = Runner(cfg, run_dir, progress=progress)
    runner.restore(blob, str(path))
    return runner


__all__ = ["METRIC_FIELDS", "Runner", "TrainingDiverged", "resume_runner"]
