"""MAPPO from TorchRL on shoal's native batched env: 3 pursuers learn to catch ``flee``.

The structure of TorchRL's multi-agent PPO tutorial (``tutorials/sphinx-tutorials/
multiagent_ppo.py``, written for VMAS), with ``shoal.env.torchrl.make_torchrl_env`` in place
of ``VmasEnv``: a shared decentralised TanhNormal actor (``MultiAgentMLP``), a shared
centralised critic over all pursuers' observations (MAPPO), a ``Collector`` (the tutorial's
``SyncDataCollector``, renamed in TorchRL 0.15), a replay buffer sampled without replacement,
``ClipPPOLoss`` with GAE. With ``--actions discrete`` the actor is a Categorical over the motion
model's grid. ``build_policy``, ``build_critic``, ``train`` and ``first_episode_captures`` are
reused by ``benchmarks/peer_mappo.py`` (TorchRL's MAPPO against shoal's on one frame budget).
Nothing in it knows shoal beyond the env's group name (``pursuer``); the env hands over
per-group done / terminated flags, so the tutorial's expand-the-done step is not needed.

Reports the capture success of the pursuers against the scripted ``flee`` evader: during
training (finished episodes in each batch) and at the end, for the deterministic policy and
for random actions, over one episode per env (``--eval-envs``, a 95 % Wilson interval).

One run on a 2-core CPU shared with other work (1 torch thread, torch 2.13, torchrl 0.15.0,
the defaults: 256 envs, p2 with ``boundary_weight=0.1``, seed 0): after 4.0 min of training
(2.34 M env-steps, 143 iterations) the deterministic policy captured ``flee`` in 94.7 %
[92.4 %, 96.4 %] of 512 episodes, mean capture 22.5 steps (11.2 s); random actions capture
0.2 %. With the paper's ``boundary_weight=1.0`` the same run's training capture rate fell to
0-3 % by 1 M env-steps (the pursuers learn to stay inside the penalty-free disk).

Needs the torchrl extra (``pip install 'shoal[torchrl]'``)::

    OMP_NUM_THREADS=1 python examples/torchrl_mappo.py                 # ~5 min on 2 CPU cores
    python examples/torchrl_mappo.py --minutes 1 --num-envs 256        # a shorter run
"""

from __future__ import annotations

import argparse
import math
import time

import torch
import torchrl
from tensordict.nn import TensorDictModule
from tensordict.nn.distributions import NormalParamExtractor

try:
    from torchrl.collectors import Collector
except ImportError:  # torchrl < 0.11 calls it SyncDataCollector
    from torchrl.collectors import SyncDataCollector as Collector
from torchrl.data import Categorical
from torchrl.data.replay_buffers import ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.data.replay_buffers.storages import LazyTensorStorage
from torchrl.envs import EnvBase, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from shoal.env.torchrl import make_torchrl_env

# torchrl >= 0.12 registers policy transforms unless told not to (a feed-forward policy needs
# none); older releases (the benchmarl extra's 0.11) have no such option
COLLECTOR_OPTIONS = (
    {"auto_register_policy_transforms": False}
    if tuple(int(x) for x in torchrl.__version__.split(".")[:2]) >= (0, 12)
    else {}
)

GROUP = "pursuer"


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return mid - half, mid + half


def first_episode_captures(
    env: EnvBase, policy: TensorDictModule | None, steps: int
) -> tuple[int, int, float]:
    """Play every env until its first episode ends; (captures, episodes, mean capture steps)."""
    td = env.reset()
    E = env.batch_size[0]
    outcome = torch.full((E,), -1)  # -1 running, 0 escaped, 1 captured
    length = torch.zeros(E)
    for t in range(steps):
        td = policy(td) if policy is not None else env.rand_action(td)
        out, td = env.step_and_maybe_reset(td)
        done = out["next", "done"].squeeze(-1)
        new = done & (outcome < 0)
        outcome[new] = out["next", "terminated"].squeeze(-1)[new].long()
        length[new] = t + 1
        if bool((outcome >= 0).all()):
            break
    caught = outcome == 1
    mean_steps = float(length[caught].mean()) if bool(caught.any()) else float("nan")
    return int(caught.sum()), int((outcome >= 0).sum()), mean_steps


def build_policy(
    env: EnvBase, cells: int, device: torch.device, depth: int = 2
) -> ProbabilisticActor:
    """The tutorial's shared decentralised actor: a TanhNormal on the [-1, 1] action box, or
    with ``actions="discrete"`` a Categorical over the motion model's grid."""
    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    n_agents = env.observation_spec[GROUP, "observation"].shape[-2]
    act_spec = env.full_action_spec_unbatched[GROUP, "action"]
    discrete = isinstance(act_spec, Categorical)
    width = act_spec.space.n if discrete else 2 * act_spec.shape[-1]
    net = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=width,
        n_agents=n_agents,
        centralized=False,
        share_params=True,
        device=device,
        depth=depth,
        num_cells=cells,
        activation_class=torch.nn.Tanh,
    )
    if discrete:
        module = TensorDictModule(
            net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "logits")]
        )
        return ProbabilisticActor(
            module=module,
            spec=env.full_action_spec_unbatched,
            in_keys={"logits": (GROUP, "logits")},
            out_keys=[(GROUP, "action")],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
            log_prob_key=(GROUP, "sample_log_prob"),
        )
    module = TensorDictModule(
        torch.nn.Sequential(net, NormalParamExtractor()),
        in_keys=[(GROUP, "observation")],
        out_keys=[(GROUP, "loc"), (GROUP, "scale")],
    )
    return ProbabilisticActor(
        module=module,
        spec=env.full_action_spec_unbatched,
        in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[(GROUP, "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": act_spec.space.low, "high": act_spec.space.high},
        return_log_prob=True,
        log_prob_key=(GROUP, "sample_log_prob"),
    )


def build_critic(
    env: EnvBase, cells: int, device: torch.device, depth: int = 2
) -> TensorDictModule:
    """The tutorial's shared critic, centralised over all pursuers' observations (MAPPO)."""
    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    n_agents = env.observation_spec[GROUP, "observation"].shape[-2]
    return TensorDictModule(
        MultiAgentMLP(
            n_agent_inputs=obs_dim,
            n_agent_outputs=1,
            n_agents=n_agents,
            centralized=True,
            share_params=True,
            device=device,
            depth=depth,
            num_cells=cells,
            activation_class=torch.nn.Tanh,
        ),
        in_keys=[(GROUP, "observation")],
        out_keys=[(GROUP, "state_value")],
    )


def train(
    env: EnvBase,
    policy: ProbabilisticActor,
    critic: TensorDictModule,
    frames_per_batch: int,
    total_frames: int,
    minutes: float = math.inf,
    epochs: int = 4,
    minibatch: int = 4096,
    lr: float = 3e-4,
    gamma: float = 0.99,
    lmbda: float = 0.9,
    clip: float = 0.2,
    entropy: float = 0.01,
    device: torch.device | None = None,
    log_every: int = 5,
) -> tuple[int, float]:
    """The tutorial's loop (collector, GAE, minibatch epochs of ClipPPOLoss) until
    ``total_frames`` env-steps (or ``minutes``); returns (frames, seconds)."""
    device = device or torch.device("cpu")
    collector = Collector(
        env,
        policy,
        device=device,
        storing_device=device,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        **COLLECTOR_OPTIONS,
    )
    replay_buffer = ReplayBuffer(
        storage=LazyTensorStorage(frames_per_batch, device=device),
        sampler=SamplerWithoutReplacement(),
        batch_size=minibatch,
    )
    loss_module = ClipPPOLoss(
        actor_network=policy,
        critic_network=critic,
        clip_epsilon=clip,
        entropy_coeff=entropy,
        normalize_advantage=False,  # not across the agent dimension
    )
    loss_module.set_keys(
        reward=(GROUP, "reward"),
        action=(GROUP, "action"),
        sample_log_prob=(GROUP, "sample_log_prob"),
        value=(GROUP, "state_value"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss_module.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
    gae = loss_module.value_estimator
    optim = torch.optim.Adam(loss_module.parameters(), lr)
    t0 = time.perf_counter()
    frames = 0
    for it, batch in enumerate(collector):
        with torch.no_grad():
            gae(batch, params=loss_module.critic_network_params,
                target_params=loss_module.target_critic_network_params)  # fmt: skip
        frames += batch.numel()
        replay_buffer.extend(batch.reshape(-1))
        for _ in range(epochs):
            for _ in range(frames_per_batch // minibatch):
                sub = replay_buffer.sample()
                losses = loss_module(sub)
                loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), 1.0)
                optim.step()
                optim.zero_grad()
        collector.update_policy_weights_()

        done = batch["next", "done"].squeeze(-1)
        n_done = int(done.sum())
        caught = int(batch["next", "terminated"].squeeze(-1)[done].sum())
        elapsed = time.perf_counter() - t0
        if log_every and it % log_every == 0:
            print(
                f"iter {it:3d}  {frames / 1e6:5.2f} M env-steps  {elapsed:5.0f} s  "
                f"episodes {n_done:4d}  capture {caught / max(n_done, 1):6.1%}",
                flush=True,
            )
        if elapsed > minutes * 60:
            break
    collector.shutdown()
    return frames, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:  # noqa: D103
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="p2")
    p.add_argument(
        "--boundary-weight",
        type=float,
        default=0.1,
        help="scenario override (0.1, as the project's p2 training configs: at the paper's 1.0 "
        "the wall penalty outweighs the capture bonus and the pursuers learn to stay central, "
        "see docs/learning.md)",
    )
    p.add_argument("--actions", choices=("continuous", "discrete"), default="continuous")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--steps-per-batch", type=int, default=64, help="env steps per env per batch")
    p.add_argument("--minutes", type=float, default=4.0, help="training wall-clock budget")
    p.add_argument("--max-iters", type=int, default=10_000)
    p.add_argument("--frames", type=int, help="env-step budget (instead of --max-iters)")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatch", type=int, default=4096)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--lmbda", type=float, default=0.9)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--entropy", type=float, default=0.01)
    p.add_argument("--cells", type=int, default=128)
    p.add_argument("--eval-envs", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    # -- environment (the tutorial's VmasEnv) ------------------------------------------------
    task = dict(evader="flee", boundary_weight=args.boundary_weight, actions=args.actions)
    base = make_torchrl_env(
        args.scenario, num_envs=args.num_envs, device=device, seed=args.seed, **task
    )
    env = TransformedEnv(
        base,
        RewardSum(in_keys=[(GROUP, "reward")], out_keys=[(GROUP, "episode_reward")]),
    )
    frames_per_batch = args.num_envs * args.steps_per_batch
    max_steps = base.core.cfg.max_steps
    policy = build_policy(env, args.cells, device)
    critic = build_critic(env, args.cells, device)

    # -- reference: random actions -----------------------------------------------------------
    eval_env = make_torchrl_env(
        args.scenario, num_envs=args.eval_envs, device=device, seed=args.seed + 1, **task
    )
    k, n, _ = first_episode_captures(eval_env, None, max_steps)
    print(f"random actions: capture {k / n:.1%} of {n} episodes")

    # -- training ----------------------------------------------------------------------------
    print(
        f"training MAPPO: {args.num_envs} envs, {frames_per_batch} env-steps per batch, "
        f"budget {args.minutes:g} min"
    )
    frames, train_s = train(
        env,
        policy,
        critic,
        frames_per_batch,
        args.frames or frames_per_batch * args.max_iters,
        minutes=args.minutes,
        epochs=args.epochs,
        minibatch=args.minibatch,
        lr=args.lr,
        gamma=args.gamma,
        lmbda=args.lmbda,
        clip=args.clip,
        entropy=args.entropy,
        device=device,
    )

    # -- evaluation: the deterministic policy, one episode per env --------------------------
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        k, n, mean_steps = first_episode_captures(eval_env, policy, max_steps)
    lo, hi = wilson(k, n)
    print(
        f"MAPPO after {frames / 1e6:.2f} M env-steps ({train_s / 60:.1f} min): capture "
        f"{k / n:.1%} [{lo:.1%}, {hi:.1%}] of {n} episodes vs flee, mean capture "
        f"{mean_steps:.1f} steps ({mean_steps * base.core.cfg.dt:.1f} s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
