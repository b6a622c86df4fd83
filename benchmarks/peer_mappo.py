"""A cross-check against a peer implementation: TorchRL's MAPPO and shoal's on one task and budget.

Both learn the same task - p2 (3 pursuers, the data-driven model with noise), discrete actions,
``boundary_weight 0.1``, the scripted ``flee`` evader, the full task from the first episode (no
curriculum) - with the same seeds and the same frame budget (env steps summed over the batched
envs; 38,400 by default, the budget of issue 10), and are scored the same way: the capture rate
of the deterministic policy against ``flee`` over 100 episodes (one per env slot, from its
reset), with a 95 % Wilson interval.

* TorchRL: ``examples/torchrl_mappo.py`` (the structure of TorchRL's multi-agent PPO tutorial:
  a shared-parameter ``MultiAgentMLP`` policy, a centralised ``MultiAgentMLP`` critic,
  ``ClipPPOLoss`` with GAE) on ``shoal.env.torchrl.make_torchrl_env``, here with a Categorical
  actor, 32 envs x 60 steps per batch and the hyper-parameters of ``configs/experiments/
  p2_mappo.yaml`` where they have a counterpart (64 cells, lr 5e-4, gamma 0.99, lambda 0.95,
  clip 0.2, entropy 0.01, 10 epochs of 4 minibatches).
* shoal: ``configs/experiments/p2_mappo.yaml`` through the training runner (32 envs, 64-step
  rollouts), stopped after the same number of env steps; ``--with-curriculum`` adds a row with
  the config's own curriculum (an easier task first: not the same task, so not the comparison).

Needs the torchrl extra (``pip install 'shoal[torchrl]'``)::

    OMP_NUM_THREADS=1 python benchmarks/peer_mappo.py                  # seeds 0, 1, 2
    python benchmarks/peer_mappo.py --seeds 0 --frames 76800 --json peer.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

from shoal.config import load_experiment
from shoal.evaluate import wilson_interval
from shoal.train.runner import Runner

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "torchrl_mappo.py"
TASK = {"actions": "discrete", "boundary_weight": 0.1}


def load_example():
    """examples/torchrl_mappo.py as a module (reused, not copied)."""
    spec = importlib.util.spec_from_file_location("torchrl_mappo", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules["torchrl_mappo"] = module
    spec.loader.exec_module(module)
    return module


def torchrl_run(ex, seed: int, frames: int, episodes: int, num_envs: int, steps: int) -> dict:
    """TorchRL's MAPPO for ``frames`` env steps, then its deterministic capture rate."""
    from torchrl.envs import RewardSum, TransformedEnv  # noqa: PLC0415 - optional extra
    from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: PLC0415

    torch.manual_seed(seed)
    device = torch.device("cpu")
    base = ex.make_torchrl_env("p2", num_envs=num_envs, seed=seed, evader="flee", **TASK)
    env = TransformedEnv(
        base, RewardSum(in_keys=[(ex.GROUP, "reward")], out_keys=[(ex.GROUP, "episode_reward")])
    )
    policy = ex.build_policy(env, 64, device)
    critic = ex.build_critic(env, 64, device)
    per_batch = num_envs * steps
    got, train_s = ex.train(
        env,
        policy,
        critic,
        per_batch,
        frames,
        epochs=10,
        minibatch=per_batch // 4,
        lr=5e-4,
        gamma=0.99,
        lmbda=0.95,
        clip=0.2,
        entropy=0.01,
        log_every=0,
    )
    eval_env = ex.make_torchrl_env("p2", num_envs=episodes, seed=seed + 1, evader="flee", **TASK)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        k, n, mean_steps = ex.first_episode_captures(eval_env, policy, base.core.cfg.max_steps)
    return {"frames": got, "train_s": train_s, "captures": k, "episodes": n, "steps": mean_steps}


def shoal_run(seed: int, frames: int, episodes: int, curriculum: bool) -> dict:
    """shoal's MAPPO (configs p2_mappo) for ``frames`` env steps, then its capture rate."""
    cfg = load_experiment(
        "p2_mappo",
        {
            "seed": seed,
            "evader": "flee",
            "scenario_overrides": TASK,
            "train.curriculum": curriculum,
            "train.total_episodes": 10**9,  # the frame budget stops it
            "train.time_limit_s": None,
            "train.eval_every": 10**9,  # no periodic evaluations
        },
    )
    with tempfile.TemporaryDirectory() as tmp:
        runner = Runner(cfg, Path(tmp) / "run", progress=False)
        t0 = time.perf_counter()
        runner.run(max_iterations=frames // cfg.train.num_envs)
        train_s = time.perf_counter() - t0
        res = runner.evaluate("flee", episodes, seed=20_000 + seed)
    return {
        "frames": runner.env_steps,
        "train_s": train_s,
        "captures": res.successes,
        "episodes": res.episodes,
        "steps": res.mean_success_steps or float("nan"),
    }


def line(name: str, seed: str, r: dict) -> str:
    lo, hi = wilson_interval(r["captures"], r["episodes"])
    rate = r["captures"] / r["episodes"]
    return (
        f"{name:<26} {seed:>5} {r['frames']:>8} {r['train_s']:>8.1f} "
        f"{rate:>8.1%} [{lo:.1%}, {hi:.1%}] {r['steps']:>7.1f}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0,1,2", help="comma-separated (default 0,1,2)")
    p.add_argument("--frames", type=int, default=38_400, help="env steps per run (38,400)")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes (100)")
    p.add_argument("--num-envs", type=int, default=32, help="TorchRL's envs (32)")
    p.add_argument("--steps-per-batch", type=int, default=60, help="TorchRL's steps/env/batch")
    p.add_argument("--with-curriculum", action="store_true", help="also shoal with curriculum")
    p.add_argument("--json", help="write every run's figures to this file")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ex = load_example()
    seeds = [int(s) for s in args.seeds.split(",")]
    rows: dict[str, list[dict]] = {"torchrl MAPPO": [], "shoal MAPPO (p2_mappo)": []}
    if args.with_curriculum:
        rows["shoal MAPPO + curriculum"] = []
    print(
        f"p2, discrete actions, boundary_weight 0.1, vs flee; {args.frames} frames; "
        f"deterministic policy, {args.episodes} episodes"
    )
    print(
        f"{'implementation':<26} {'seed':>5} {'frames':>8} {'train s':>8} "
        f"{'capture':>8} [95 % Wilson] {'steps':>7}"
    )
    for seed in seeds:
        runs = {
            "torchrl MAPPO": lambda s=seed: torchrl_run(
                ex, s, args.frames, args.episodes, args.num_envs, args.steps_per_batch
            ),
            "shoal MAPPO (p2_mappo)": lambda s=seed: shoal_run(
                s, args.frames, args.episodes, False
            ),
            "shoal MAPPO + curriculum": lambda s=seed: shoal_run(
                s, args.frames, args.episodes, True
            ),
        }
        for name in rows:
            r = runs[name]()
            rows[name].append({"seed": seed, **r})
            print(line(name, str(seed), r), flush=True)
    for name, rs in rows.items():
        pooled = {
            "frames": rs[0]["frames"],
            "train_s": sum(r["train_s"] for r in rs) / len(rs),
            "captures": sum(r["captures"] for r in rs),
            "episodes": sum(r["episodes"] for r in rs),
            "steps": sum(r["steps"] * r["captures"] for r in rs)
            / max(1, sum(r["captures"] for r in rs)),
        }
        print(line(name, "all", pooled))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
