"""Learner update throughput (not a test).

Usage: python benchmarks/update_throughput.py [--batch 1024] [--seconds 5] [--threads 1]

Replay learners (MARL-MHSA, AC, MADDPG, QMIX): gradient updates per second of ``learn`` on a
replay batch of ``--batch`` transitions. On-policy learners (MAPPO, COMA): ``learn`` on one
full rollout of ``--batch`` transitions (32 envs x batch / 32 steps) with their default
epochs and minibatches; the table gives those gradient steps per second and the rollout
transitions learned per second. Every algorithm updates all agents in one batched pass (no
Python loop over agents), so the figures are per update of the whole team.
"""

from __future__ import annotations

import argparse
import time

import torch

from shoal.algos.base import algorithm_class, env_step, registry
from shoal.algos.buffers import ReplayBuffer, RolloutBuffer
from shoal.make import make_env

CASES = [  # (algorithm, scenario, actions)
    ("mhsa", "p2", "discrete"),
    ("mhsa", "p2", "continuous"),
    ("ac", "p2", "discrete"),
    ("maddpg", "p1", "continuous"),
    ("maddpg", "p2", "discrete"),
    ("qmix", "p2", "discrete"),
    ("mappo", "p2", "discrete"),
    ("mappo", "p1", "continuous"),
    ("coma", "p2", "discrete"),
]
ROLLOUT_ENVS = 32


def env_steps(env, team, n):
    """n batched EnvSteps with random actions."""
    obs, _ = env.reset(seed=0)
    state = env.state()
    for _ in range(n):
        act = env.sample_actions()
        nxt, rew, term, trunc, info = env.step(act)
        yield env_step(team, obs, state, act, rew, nxt, env.state(), term, trunc, info)
        obs, state = nxt, env.state()


def replay_rate(algo, env, team, batch: int, seconds: float) -> tuple[float, float]:
    buf = ReplayBuffer(
        8192, team.n_agents, team.obs_dim, team.state_dim, team.action_shape, team.discrete
    )
    for step in env_steps(env, team, 8192 // env.num_envs):
        buf.add_step(step)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):  # warm-up
        algo.learn(buf.sample(batch, gen))
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        algo.learn(buf.sample(batch, gen))
        n += 1
    rate = n / (time.perf_counter() - start)
    return rate, rate * batch


def rollout_rate(algo, env, team, batch: int, seconds: float) -> tuple[float, float]:
    steps = max(1, batch // env.num_envs)
    buf = RolloutBuffer(
        steps,
        env.num_envs,
        team.n_agents,
        team.obs_dim,
        team.state_dim,
        team.action_shape,
        team.discrete,
    )
    for step in env_steps(env, team, steps):
        buf.add_step(step)
    algo.learn(buf.data)  # warm-up
    n, grads, start = 0, algo.updates, time.perf_counter()
    while time.perf_counter() - start < seconds:
        algo.learn(buf.data)
        n += 1
    wall = time.perf_counter() - start
    return (algo.updates - grads) / wall, n * steps * env.num_envs / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), batch {args.batch}")
    print(
        f"{'algorithm':<10} {'scenario':<9} {'actions':<11} {'agents':>6} {'updates/s':>10} "
        f"{'samples/s':>11}  data"
    )
    for name, scenario, actions in CASES:
        if name not in registry():
            continue
        cls = algorithm_class(name)
        on_policy = cls.capabilities.on_policy
        E = ROLLOUT_ENVS if on_policy else 256
        env = make_env(scenario, num_envs=E, evader="random", actions=actions)
        team = env.team("pursuer")
        algo = cls(team, cls.Config(), seed=0, num_envs=E)
        measure = rollout_rate if on_policy else replay_rate
        rate, samples = measure(algo, env, team, args.batch, args.seconds)
        data = "rollout" if on_policy else "replay"
        print(
            f"{name:<10} {scenario:<9} {actions:<11} {team.n_agents:>6} {rate:>10.1f} "
            f"{samples:>11.0f}  {data}"
        )


if __name__ == "__main__":
    main()
