"""Episodes, metrics and intervals (docs/learning.md), shared by simulate, eval, train and bench.

Each of the requested episodes runs in its own env slot of one batch, so every slot plays
exactly one episode from its reset: no bias toward short episodes. Either team can be the one
evaluated; the env (from the factory) plays the other. The figures are always the capture
statistics: ``success_rate`` is the pursuers' capture rate, so an evader wants it low.

Beside capture rate and time, the two other measures P1 reports for a pursuit team, read
here as (docs/learning.md, "Evaluation measures"):

* energy: ``mean_energy`` = the mean over episodes of sum_t sum_pursuers f_t^2 dt (Hz^2 s),
  f the tail-beat frequency the CPG plays for the command (``cpg_command`` of the motion
  model). A fin beating at fixed amplitude needs power growing with its frequency; f^2 is a
  proxy, not watts.
* stability: ``mean_turn_jerk`` = the mean over episodes, pursuers and steps t >= 2 of
  |omega_t - omega_(t-1)| (rad/s), omega_t = wrap(psi_t - psi_(t-1)) / dt from the poses: how
  abruptly the fish change their turning; 0 for steady turns and straight runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from tqdm.auto import tqdm

from shoal.config import ScenarioConfig
from shoal.env.core import Policy, PursuitEnv
from shoal.episode import Trajectory
from shoal.make import PolicySpec, make_env, resolve_policy
from shoal.robot.motion import wrap_angle

MAX_BATCH = 4096


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval for a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class EvalResult:
    """What :func:`run_episodes` measured: success (capture) rate with its 95 % Wilson interval,
    mean steps and time (s) to capture over the successes, and optionally one trajectory."""

    episodes: int
    success_rate: float
    success_rate_ci: tuple[float, float]
    mean_success_steps: float | None
    mean_capture_time_s: float | None
    successes: int = 0
    mean_episode_steps: float | None = None  # over all episodes: the evader's survival time
    mean_energy: float | None = None  # Hz^2 s per episode (the team's sum of f^2 dt)
    mean_turn_jerk: float | None = None  # rad/s, mean |omega_t - omega_(t-1)| of pursuers
    trajectory: Trajectory | None = field(default=None, repr=False)

    def summary(self) -> dict:
        """JSON-able figures (no trajectory)."""
        d = asdict(self)
        d.pop("trajectory")
        d["success_rate_ci"] = list(self.success_rate_ci)
        return d

    def line(self) -> str:
        """One human-readable line of the figures."""
        lo, hi = self.success_rate_ci
        steps = "n/a" if self.mean_success_steps is None else f"{self.mean_success_steps:.1f}"
        t = "n/a" if self.mean_capture_time_s is None else f"{self.mean_capture_time_s:.1f} s"
        extra = ""
        if self.mean_energy is not None:
            extra += f", energy {self.mean_energy:.1f} Hz^2 s"
        if self.mean_turn_jerk is not None:
            extra += f", turn jerk {self.mean_turn_jerk:.3f} rad/s"
        return (
            f"success {self.success_rate:.1%} [{lo:.1%}, {hi:.1%}] over {self.episodes} "
            f"episodes, mean success steps {steps}, mean capture time {t}{extra}"
        )


def run_episodes(
    env_factory: Callable[[int], PursuitEnv],
    policy: Callable[[PursuitEnv], Callable[[torch.Tensor], torch.Tensor]],
    episodes: int,
    seed: int = 0,
    record: bool = True,
    progress: bool = True,
    desc: str = "episodes",
    team: str = "pursuer",
) -> EvalResult:
    """Play ``episodes`` episodes and measure them.

    env_factory(num_envs) builds an env whose policies play every team but ``team`` (it may
    reuse one: every slot is reseeded and reset); policy(env) returns ``team``'s policy for it
    (observations [E, n, D] -> actions). With ``record``, the first episode of the first batch
    (env slot 0) is kept as a :class:`Trajectory`. Deterministic for a seed.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    successes, steps_sum, done_count, all_steps = 0, 0, 0, 0
    energy_sum, jerk_sum, jerk_count = 0.0, 0.0, 0
    traj: Trajectory | None = None
    bar = tqdm(total=episodes, desc=desc, disable=not progress, leave=False)
    batch_idx = 0
    with torch.no_grad():
        while done_count < episodes:
            n = min(MAX_BATCH, episodes - done_count)
            env = env_factory(n)
            act = policy(env)
            obs, _ = env.reset(seed=seed + 7919 * batch_idx)
            finished = torch.zeros(n, dtype=torch.bool)
            succ = torch.zeros(n, dtype=torch.bool)
            steps = torch.zeros(n, dtype=torch.long)
            keep = record and batch_idx == 0
            poses, acts = [env.pose[0].clone()], []
            measures = TeamMeasures(env)
            while not bool(finished.all()):
                obs, _, term, trunc, info = env.step({team: act(obs[team])})
                measures.add(info, ~finished)
                end = (term | trunc).cpu() & ~finished
                succ |= term.cpu() & end
                steps[end] = info["steps"].cpu()[end]
                if keep and not bool(finished[0]):
                    poses.append(info["pose"][0].clone())
                    acts.append(info["actions"][0].clone())
                newly = int(end.sum())
                finished |= end
                bar.update(newly)
            if keep:
                traj = Trajectory(
                    torch.stack(poses),
                    torch.stack(acts),
                    bool(succ[0]),
                    env.cfg.dt,
                    env.n_pursuers,
                    tuple(env.cfg.pool),
                    env.cfg.capture_radius,
                    env.cfg.robots.model,
                    env.limits.to("cpu"),
                )
            successes += int(succ.sum())
            steps_sum += int(steps[succ].sum())
            all_steps += int(steps.sum())
            energy_sum += float(measures.energy.sum())
            jerk_sum += float(measures.jerk.sum())
            jerk_count += int(measures.jerk_n.sum())
            done_count += n
            dt = env.cfg.dt
            batch_idx += 1
    bar.close()
    mean_steps = steps_sum / successes if successes else None
    return EvalResult(
        episodes=episodes,
        success_rate=successes / episodes,
        success_rate_ci=wilson_interval(successes, episodes),
        mean_success_steps=mean_steps,
        mean_capture_time_s=None if mean_steps is None else mean_steps * dt,
        successes=successes,
        mean_episode_steps=all_steps / episodes,
        mean_energy=energy_sum / episodes,
        mean_turn_jerk=jerk_sum / jerk_count if jerk_count else None,
        trajectory=traj,
    )


class TeamMeasures:
    """P1's energy and stability measures of the pursuers, accumulated per env slot over one
    episode each (see the module docstring): ``energy`` [E] Hz^2 s, ``jerk`` [E] the sum of
    |omega_t - omega_(t-1)| over pursuers and steps, ``jerk_n`` [E] its number of terms."""

    def __init__(self, env: PursuitEnv) -> None:
        self.env = env
        self.P = env.n_pursuers
        self.team = env.team("pursuer")  # whose actions' CPG commands the energy counts
        self.dt = float(env.cfg.dt)
        E = env.num_envs
        self.prev_psi = env.pose[:, : self.P, 2].detach().cpu().double().clone()
        self.prev_omega: torch.Tensor | None = None
        self.energy = torch.zeros(E, dtype=torch.float64)
        self.jerk = torch.zeros(E, dtype=torch.float64)
        self.jerk_n = torch.zeros(E, dtype=torch.long)

    def add(self, info: dict[str, Any], live: torch.Tensor) -> None:
        """One env step's info (``actions`` [E, N, ...] as played, ``pose`` [E, N, 3] after the
        step, before any reset); ``live`` [E] bool: the slots still in their episode."""
        live = live.cpu()
        acts = info["actions"][:, : self.P]
        f, _ = self.team.commands(acts)
        self.energy += torch.where(live, (f.cpu() ** 2).sum(-1) * self.dt, 0.0)
        psi = info["pose"][:, : self.P, 2].detach().cpu().double()
        omega = wrap_angle(psi - self.prev_psi) / self.dt  # [E, P] rad/s
        if self.prev_omega is not None:  # a live slot was live one step earlier too
            d = (omega - self.prev_omega).abs().sum(-1)
            self.jerk += torch.where(live, d, 0.0)
            self.jerk_n += torch.where(live, self.P, 0)
        self.prev_omega = omega
        self.prev_psi = self.env.pose[:, : self.P, 2].detach().cpu().double().clone()


def env_factory(
    scenario: str | ScenarioConfig,
    overrides: dict[str, Any] | None = None,
    device: str = "cpu",
    evader: PolicySpec = "flee",
    pursuers: PolicySpec = None,
) -> Callable[[int], PursuitEnv]:
    """``factory(num_envs)`` for :func:`run_episodes`, validated up front.

    Builds one env right away, so a bad override, device or policy name fails before any
    work (ValueError). One env is kept per batch size: run_episodes reseeds and resets every
    slot of the env it gets, so a reused env gives exactly the numbers of a fresh one.
    """
    overrides = dict(overrides or {})

    def build(n: int) -> PursuitEnv:
        return make_env(
            scenario, num_envs=n, device=device, evader=evader, pursuers=pursuers, **overrides
        )

    cache: dict[int, PursuitEnv] = {1: build(1)}

    def factory(n: int) -> PursuitEnv:
        if n not in cache:
            cache[n] = build(n)
        return cache[n]

    return factory


def team_policy(spec: PolicySpec, team: str, seed: int = 0) -> Callable[[PursuitEnv], Policy]:
    """``policy(env)`` for :func:`run_episodes`: the policy ``spec`` names for ``team``, a
    scripted one drawing from a generator seeded with ``seed``."""

    def policy(env: PursuitEnv) -> Policy:
        g = torch.Generator(device=env.device).manual_seed(seed)
        return resolve_policy(spec, env.team(team), g)[0]

    return policy
