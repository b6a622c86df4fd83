"""The training loop: collect -> update -> log -> checkpoint -> evaluate -> curriculum.

No algorithm maths lives here; learners come from :mod:`shoal.algos`. A run folder holds
config.yaml (resolved), metrics.csv, tensorboard/, checkpoints/{last.pt, best.pt}, eval.json
and plots. ``--resume`` restores every piece of state (networks, optimisers, replay buffer,
every RNG stream, the env's state and the curriculum stage), so a resumed run ends with
bitwise the same parameters as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path
from typing import Any

import torch
import yaml
from tqdm.auto import tqdm

from shoal.algos.base import TeamSpec, make_algorithm
from shoal.algos.buffers import ReplayBuffer
from shoal.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from shoal.config import ExperimentConfig, from_dict, load_scenario, to_dict
from shoal.env.core import PursuitEnv
from shoal.env.curriculum import Curriculum, apply_stage
from shoal.evaluate import run_episodes
from shoal.logs import RunLogger, read_metrics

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
    "critic_loss",
    "actor_loss",
    "entropy",
]


class TrainingDiverged(RuntimeError):
    """A loss became non-finite; the last good checkpoint is kept."""


def episodes_to_convergence(rows: list[dict[str, float]], tol: float = 0.05) -> int | None:
    """SPEC 5: with S_final the mean success of the last three evaluations, the smallest
    training-episode count E such that every evaluation at or after E has success >=
    S_final - tol. None without evaluations."""
    rows = [r for r in rows if "success_rate" in r]
    if not rows:
        return None
    s_final = sum(r["success_rate"] for r in rows[-3:]) / len(rows[-3:])
    conv = int(rows[-1]["episodes"])
    for r in reversed(rows):
        if r["success_rate"] >= s_final - tol:
            conv = int(r["episodes"])
        else:
            break
    return conv


def _env_state(env: PursuitEnv) -> dict[str, Any]:
    return {
        "pose": env.pose.clone(),
        "steps": env.steps.clone(),
        "obs": {k: v.clone() for k, v in env.observations().items()},
        "gen": env.gen.get_state(),
        "sample_gen": env.sample_gen.get_state(),
    }


def _load_env_state(env: PursuitEnv, s: dict[str, Any]) -> None:
    env.pose = s["pose"].clone()
    env.steps = s["steps"].clone()
    env._obs = {k: v.clone() for k, v in s["obs"].items()}
    env.gen.set_state(s["gen"])
    env.sample_gen.set_state(s["sample_gen"])


class Trainer:
    """One training run in ``run_dir``."""

    def __init__(self, cfg: ExperimentConfig, run_dir: str | Path, progress: bool = True) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.progress = progress
        t = cfg.train
        torch.set_num_threads(max(1, t.threads))
        self.team = t.team
        self.scenario = load_scenario(cfg.scenario, cfg.scenario_overrides)
        opponent = self._opponent()
        self.env = PursuitEnv(self.scenario, num_envs=t.num_envs, evader=opponent)
        self.curriculum = Curriculum(self.scenario, enabled=t.curriculum)
        apply_stage(self.env, self.curriculum.stage)
        self.env.reset(seed=cfg.seed)
        self.spec = TeamSpec.from_env(self.env, self.team)
        self.algo = make_algorithm(
            cfg.algo.name, self.spec, cfg.algo.params, cfg.seed, source="algo"
        )
        self.buffer = ReplayBuffer(
            t.buffer_size,
            self.spec.n_agents,
            self.spec.obs_dim,
            self.spec.state_dim,
            self.spec.action_shape,
            self.spec.discrete,
        )
        self.sample_gen = torch.Generator().manual_seed(cfg.seed + 17)
        self.episodes = 0
        self.env_steps = 0
        self.wall_s = 0.0
        self.success_window: list[float] = []
        self.best = -1.0
        self.last_losses: dict[str, float] = {}
        self.stop_requested = False
        self.pursuer_policy = None
        if self.team == "evader":
            self.pursuer_policy = self._learned_pursuers()

    # -- opponents ------------------------------------------------------------------------

    def _opponent(self):
        if self.cfg.train.team == "pursuer":
            return self.cfg.evader
        return "agent"

    def _learned_pursuers(self):
        from shoal.policy import load_policy

        run = self.cfg.train.opponent_run
        if run is None:
            raise ValueError("train.team=evader needs train.opponent_run (a pursuer run folder)")
        return load_policy(run).team_policy(self.env)

    # -- checkpoints ----------------------------------------------------------------------

    def payload(self) -> dict[str, Any]:
        return {
            "config": to_dict(self.cfg),
            "algo_name": self.cfg.algo.name,
            "spec": to_dict(self.spec),
            "algo": self.algo.state_dict(),
            "buffer": self.buffer.state_dict(),
            "env": _env_state(self.env),
            "curriculum": self.curriculum.state_dict(),
            "sample_gen": self.sample_gen.get_state(),
            "counters": {
                "episodes": self.episodes,
                "env_steps": self.env_steps,
                "wall_s": self.wall_s,
                "best": self.best,
            },
            "success_window": list(self.success_window),
            "torch_rng": torch.get_rng_state(),
        }

    def save(self, name: str = "last.pt") -> Path:
        path = self.run_dir / "checkpoints" / name
        save_checkpoint(path, self.payload())
        return path

    def restore(self, blob: dict[str, Any]) -> None:
        self.algo.load_state_dict(blob["algo"])
        self.buffer.load_state_dict(blob["buffer"])
        self.curriculum.load_state_dict(blob["curriculum"])
        apply_stage(self.env, self.curriculum.stage)
        _load_env_state(self.env, blob["env"])
        self.sample_gen.set_state(blob["sample_gen"])
        c = blob["counters"]
        self.episodes, self.env_steps = int(c["episodes"]), int(c["env_steps"])
        self.wall_s, self.best = float(c["wall_s"]), float(c["best"])
        self.success_window = [float(x) for x in blob["success_window"]]
        torch.set_rng_state(blob["torch_rng"])

    # -- evaluation -----------------------------------------------------------------------

    def policy_for(self, env: PursuitEnv):
        actor = self.algo.actor

        def act(obs: torch.Tensor) -> torch.Tensor:
            return actor.mode(obs)

        return act

    def evaluate(self, evader: str, episodes: int, seed: int, record: bool = False):
        if self.team == "pursuer":
            return run_episodes(
                lambda n: PursuitEnv(self.scenario, num_envs=n, evader=evader),
                self.policy_for,
                episodes,
                seed=seed,
                record=record,
                progress=False,
            )
        # evader team: the learned evader plays against the learned pursuers
        from shoal.policy import LearnedEvader

        ev = LearnedEvader(self.algo.actor)
        pursuers = self.pursuer_policy
        return run_episodes(
            lambda n: PursuitEnv(self.scenario, num_envs=n, evader=ev),
            lambda env: pursuers,
            episodes,
            seed=seed,
            record=record,
            progress=False,
        )

    # -- the loop ---------------------------------------------------------------------------

    def _handle_sigint(self, signum, frame) -> None:
        if self.stop_requested:  # second Ctrl-C: give up at once
            raise KeyboardInterrupt
        self.stop_requested = True

    def run(self, max_iterations: int | None = None) -> dict[str, Any]:
        """Train until total_episodes (or the time limit, or Ctrl-C). Returns a summary."""
        cfg, t = self.cfg, self.cfg.train
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
        logger = RunLogger(self.run_dir, METRIC_FIELDS)
        old = signal.signal(signal.SIGINT, self._handle_sigint)
        bar = tqdm(
            total=t.total_episodes,
            initial=self.episodes,
            desc=cfg.name,
            disable=not self.progress,
            dynamic_ncols=True,
        )
        env, team = self.env, self.team
        idx = slice(0, env.n_pursuers) if team == "pursuer" else slice(env.n_pursuers, None)
        next_eval = (self.episodes // t.eval_every + 1) * t.eval_every
        iterations = 0
        status = "finished"
        start = time.perf_counter() - self.wall_s
        try:
            obs = env.observations()
            state = env.state()
            while self.episodes < t.total_episodes:
                if self.stop_requested:
                    status = "interrupted"
                    break
                if t.time_limit_s is not None and self.wall_s >= t.time_limit_s:
                    status = "time limit"
                    break
                if max_iterations is not None and iterations >= max_iterations:
                    status = "paused"
                    break
                my_obs = obs[team]
                if len(self.buffer) < t.warmup_steps:
                    action = env.sample_actions(team)
                else:
                    action = self.algo.act(my_obs, explore=True)
                if team == "pursuer":
                    step_actions = action
                else:
                    step_actions = {
                        "pursuer": self.pursuer_policy(obs["pursuer"]),
                        "evader": action,
                    }
                next_obs, rew, term, trunc, info = env.step(step_actions)
                done = term | trunc
                nxt = next_obs[team]
                nxt_state = env.state()
                if bool(done.any()):
                    nxt = torch.where(done[:, None, None], info["final_observation"][team], nxt)
                    nxt_state = torch.where(done[:, None], info["final_state"], nxt_state)
                self.buffer.add(
                    obs=my_obs,
                    state=state,
                    actions=action,
                    rewards=rew[:, idx],
                    next_obs=nxt,
                    next_state=nxt_state,
                    done=term.float(),
                )
                obs, state = next_obs, env.state()
                self.env_steps += env.num_envs
                if len(self.buffer) >= t.warmup_steps:
                    for _ in range(t.updates_per_step):
                        losses = self.algo.update(self.buffer.sample(t.batch_size, self.sample_gen))
                        if not all(math.isfinite(v) for v in losses.values()):
                            raise TrainingDiverged(
                                f"non-finite loss at update {self.algo.updates}: {losses}; "
                                f"kept the last good checkpoint in {self.run_dir / 'checkpoints'}"
                            )
                        self.last_losses = losses
                n_done = int(done.sum())
                if n_done:
                    caught = term[done].float().tolist()
                    if team == "evader":
                        caught = [1.0 - c for c in caught]  # evader's success = escape
                    self.success_window = (self.success_window + caught)[-200:]
                    self.episodes += n_done
                    bar.update(n_done)
                    if self.curriculum.record(caught):
                        apply_stage(env, self.curriculum.stage)
                    rate = sum(self.success_window) / len(self.success_window)
                    bar.set_postfix(success=f"{rate:.2f}", stage=self.curriculum.name)
                self.wall_s = time.perf_counter() - start
                iterations += 1
                if self.episodes >= next_eval:
                    self._periodic_eval(logger)
                    next_eval = (self.episodes // t.eval_every + 1) * t.eval_every
            self.save()
        finally:
            signal.signal(signal.SIGINT, old)
            bar.close()
            logger.close()
        summary = {
            "status": status,
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.algo.updates,
            "wall_s": round(self.wall_s, 2),
            "stage": self.curriculum.name,
        }
        return summary

    def _periodic_eval(self, logger: RunLogger) -> None:
        t = self.cfg.train
        evader = self.cfg.evader if self.team == "pursuer" else "learned"
        res = self.evaluate(evader, t.eval_episodes, seed=10_000)
        rate = sum(self.success_window) / max(1, len(self.success_window))
        row = {
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.algo.updates,
            "wall_s": round(self.wall_s, 2),
            "stage": self.curriculum.stage,
            "train_success": round(rate, 4),
            "success_rate": res.success_rate,
            "success_rate_lo": res.success_rate_ci[0],
            "success_rate_hi": res.success_rate_ci[1],
            "mean_success_steps": res.mean_success_steps or "",
            **{k: round(v, 5) for k, v in self.last_losses.items() if k in METRIC_FIELDS},
        }
        logger.log(row, self.episodes)
        self.save()
        # success_rate is always the pursuers' capture rate; the evader team wants it low
        score = res.success_rate if self.team == "pursuer" else 1.0 - res.success_rate
        if self.curriculum.final and score >= self.best:
            self.best = score
            self.save("best.pt")


def new_run_dir(cfg: ExperimentConfig, root: str | Path = "runs") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{cfg.name}-s{cfg.seed}-{stamp}"


def finish_run(trainer: Trainer, episodes: int | None = None, progress: bool = True) -> dict:
    """Final evaluation on the full task against each configured evader, eval.json, plots."""
    from shoal.plots import plot_learning_curve

    cfg = trainer.cfg
    n = episodes or cfg.eval.episodes
    results: dict[str, Any] = {
        "run": str(trainer.run_dir),
        "algo": cfg.algo.name,
        "scenario": cfg.scenario,
        "seed": cfg.seed,
        "train_episodes": trainer.episodes,
        "train_wall_s": round(trainer.wall_s, 2),
        "evaders": {},
    }
    evaders = cfg.eval.evaders if trainer.team == "pursuer" else ["learned"]
    for ev in evaders:
        try:
            res = trainer.evaluate(ev, n, seed=20_000)
        except (ValueError, FileNotFoundError) as exc:  # e.g. no shipped adversarial yet
            results["evaders"][ev] = {"error": str(exc)}
            continue
        results["evaders"][ev] = res.summary()
    rows = read_metrics(trainer.run_dir)
    results["episodes_to_convergence"] = episodes_to_convergence(rows)
    (trainer.run_dir / "eval.json").write_text(json.dumps(results, indent=2))
    if rows:
        plot_learning_curve(
            rows,
            trainer.run_dir / "learning_curve.png",
            x="episodes",
            title=f"{cfg.name}: success vs training episodes",
        )
        plot_learning_curve(
            rows,
            trainer.run_dir / "success_vs_wallclock.png",
            x="wall_s",
            title=f"{cfg.name}: success vs wall-clock",
            xlabel="wall-clock (s)",
        )
    return results


def resume_trainer(run_dir: str | Path, progress: bool = True) -> Trainer:
    """Rebuild a Trainer from run_dir/checkpoints/last.pt (CheckpointError if unusable)."""
    run_dir = Path(run_dir)
    blob = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    try:
        cfg = from_dict(ExperimentConfig, blob["config"], f"{run_dir}/checkpoints/last.pt")
    except Exception as exc:
        raise CheckpointError(f"{run_dir}: checkpoint config unreadable ({exc})") from exc
    trainer = Trainer(cfg, run_dir, progress=progress)
    trainer.restore(blob)
    return trainer


__all__ = [
    "Trainer",
    "TrainingDiverged",
    "episodes_to_convergence",
    "finish_run",
    "new_run_dir",
    "resume_trainer",
]
