"""A BenchMARL experiment on shoal's p2: MAPPO's pursuers against the scripted ``flee`` evader.

BenchMARL (https://github.com/facebookresearch/BenchMARL) is where MARL algorithms are
compared on common tasks; ``shoal.env.benchmarl.ShoalTask`` makes shoal's scenarios two of
them. This script is BenchMARL's own "run an experiment from Python" recipe with the task
swapped in: its experiment, algorithm and model configs as BenchMARL ships them, a few
experiment fields set for a small CPU run (collected frames per iteration, minibatches,
evaluation interval, csv logging only), and ``Experiment.run()``. BenchMARL writes its own
output under ``--out``: the experiment folder with its csv logs (``scalars/``), the
``config.pkl`` and, with ``create_json``, the marl-eval JSON.

Needs the benchmarl extra (``pip install 'shoal[benchmarl]'``)::

    python examples/benchmarl_mappo.py --iterations 2            # seconds: the plumbing
    python examples/benchmarl_mappo.py --iterations 200 --algorithm ippo
    python examples/benchmarl_mappo.py --algorithm qmix --actions discrete --iterations 50
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig, QmixConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig

from shoal.env.benchmarl import ShoalTask

ALGORITHMS = {"mappo": MappoConfig, "ippo": IppoConfig, "qmix": QmixConfig}


def experiment(args: argparse.Namespace) -> Experiment:
    """The BenchMARL experiment of the command line's settings."""
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_iters = args.iterations
    cfg.max_n_frames = None
    cfg.loggers = ["csv"]
    cfg.save_folder = str(args.out)
    cfg.render = False
    cfg.prefer_continuous_actions = args.actions == "continuous"
    frames = args.envs * args.frames_per_env
    cfg.on_policy_collected_frames_per_batch = frames
    cfg.on_policy_n_envs_per_worker = args.envs
    cfg.on_policy_minibatch_size = min(400, frames)
    cfg.on_policy_n_minibatch_iters = args.minibatch_iters
    cfg.off_policy_collected_frames_per_batch = frames
    cfg.off_policy_n_envs_per_worker = args.envs
    cfg.off_policy_n_optimizer_steps = args.minibatch_iters
    cfg.off_policy_train_batch_size = min(128, frames)
    cfg.evaluation_interval = frames * max(1, args.iterations // 2)
    cfg.evaluation_episodes = args.eval_episodes
    cfg.checkpoint_at_end = False
    task = ShoalTask.P2.get_task({"evader": args.evader, "max_steps": args.max_steps})
    return Experiment(
        task=task,
        algorithm_config=ALGORITHMS[args.algorithm].get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=args.seed,
        config=cfg,
    )


def main(argv: list[str] | None = None) -> Path:
    """Run the experiment of ``argv`` (the command line); returns BenchMARL's output folder."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=2, help="collect-and-train iterations")
    p.add_argument("--algorithm", choices=sorted(ALGORITHMS), default="mappo")
    p.add_argument("--actions", choices=["continuous", "discrete"], default="continuous")
    p.add_argument("--evader", default="flee", help="the scripted opponent")
    p.add_argument("--envs", type=int, default=32, help="batched envs per collection")
    p.add_argument("--frames-per-env", type=int, default=60, help="steps per env per iteration")
    p.add_argument("--minibatch-iters", type=int, default=8)
    p.add_argument("--eval-episodes", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=120, help="episode length, steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/benchmarl"))
    args = p.parse_args(argv)
    if args.iterations < 1 or args.envs < 1 or args.frames_per_env < 1:
        p.error("--iterations, --envs and --frames-per-env must be positive")
    if args.algorithm == "qmix" and args.actions != "discrete":
        p.error("qmix needs --actions discrete")
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    exp = experiment(args)
    exp.run()
    print(f"BenchMARL output: {exp.folder_name}")
    return Path(exp.folder_name)


if __name__ == "__main__":
    main()
