"""Learner update throughput: gradient updates per second at batch 1024 (not a test).

Usage: python benchmarks/update_throughput.py [--batch 1024] [--seconds 5] [--threads 1]

Every algorithm updates all agents in one batched pass (no Python loop over agents), so the
figure is per update of the whole team.
"""

from __future__ import annotations

import argparse
import time

import torch

from shoal.algos.base import TeamSpec, algorithm_class, registry
from shoal.algos.buffers import ReplayBuffer
from shoal.env.core import make_env

CASES = [  # (algorithm, scenario, actions)
    ("mhsa", "p2", "discrete"),
    ("mhsa", "p2", "continuous"),
    ("ac", "p2", "discrete"),
    ("maddpg", "p1", "continuous"),
    ("maddpg", "p2", "discrete"),
]


def fill_buffer(env, spec: TeamSpec, n: int) -> ReplayBuffer:
    buf = ReplayBuffer(
        n, spec.n_agents, spec.obs_dim, spec.state_dim, spec.action_shape, spec.discrete
    )
    obs, _ = env.reset(seed=0)
    while len(buf) < n:
        state = env.state()
        act = env.sample_actions()
        nxt, rew, term, _, _ = env.step(act)
        buf.add(
            obs=obs["pursuer"],
            state=state,
            actions=act,
            rewards=rew[:, : env.n_pursuers],
            next_obs=nxt["pursuer"],
            next_state=env.state(),
            done=term.float(),
        )
        obs = nxt
    return buf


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
        f"{'samples/s':>11}"
    )
    for name, scenario, actions in CASES:
        if name not in registry():
            continue
        env = make_env(scenario, num_envs=256, evader="random", actions=actions)
        spec = TeamSpec.from_env(env)
        cls = algorithm_class(name)
        algo = cls(spec, cls.Config(), seed=0)
        buf = fill_buffer(env, spec, 8192)
        gen = torch.Generator().manual_seed(0)
        for _ in range(3):  # warm-up
            algo.update(buf.sample(args.batch, gen))
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < args.seconds:
            algo.update(buf.sample(args.batch, gen))
            n += 1
        rate = n / (time.perf_counter() - start)
        print(
            f"{name:<10} {scenario:<9} {actions:<11} {spec.n_agents:>6} {rate:>10.1f} "
            f"{rate * args.batch:>11.0f}"
        )


if __name__ == "__main__":
    main()
