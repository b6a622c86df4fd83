"""MADDPG (P1): targets, updates, action ranges, the Gumbel path, checkpoints, per-agent actors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from helpers import TeamStub
from shoal.algos.base import make_learner
from shoal.algos.buffers import Batch
from shoal.algos.maddpg import MADDPG
from shoal.config import CONFIG_DIR, ConfigError, load_experiment
from shoal.env.observations import GlobalLayout
from shoal.policies.learned import load_policy
from shoal.train.runner import Runner

torch.set_num_threads(1)

CONT = TeamStub(
    n_agents=2, obs_dim=7, state_dim=12, obs_kind="global", n_slots=2, discrete=False, n_actions=2
)
DISC = TeamStub(
    n_agents=3, obs_dim=9, state_dim=16, obs_kind="global", n_slots=3, discrete=True, n_actions=15
)


def make(spec: TeamStub = CONT, seed: int = 0, **params) -> MADDPG:
    return make_learner("maddpg", spec, {"warmup_steps": 0, **params}, seed, 1)


def batch_for(spec: TeamStub, B: int = 16, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    P, D, S = spec.n_agents, spec.obs_dim, spec.state_dim
    if spec.discrete:
        actions = torch.randint(0, spec.n_actions, (B, P), generator=g)
    else:
        actions = torch.rand(B, P, spec.n_actions, generator=g) * 2 - 1
    return Batch(
        obs=torch.randn(B, P, D, generator=g),
        state=torch.randn(B, S, generator=g),
        actions=actions,
        rewards=torch.randn(B, P, generator=g) * 5,
        next_obs=torch.randn(B, P, D, generator=g),
        next_state=torch.randn(B, S, generator=g),
        done=(torch.rand(B, generator=g) < 0.3).float(),
    )


def params_of(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def manual_q(algo: MADDPG, critic, state, joint) -> torch.Tensor:
    """Q_i(s, joint) for every agent i by running agent i's slice of each layer by hand."""
    x = torch.cat([state, joint.flatten(1)], -1)  # [B, S + N A]
    out = []
    for i in range(algo.spec.n_agents):  # a loop is fine here: it is the reference
        h = x
        layers = critic.net.layers
        for k, layer in enumerate(layers):
            h = h @ layer.weight[i] + layer.bias[i, 0]
            if k < len(layers) - 1:
                h = torch.relu(h)
        out.append(h.squeeze(-1))
    return torch.stack(out, -1)


def manual_actor(algo: MADDPG, actor, obs_i: torch.Tensor, i: int) -> torch.Tensor:
    h = GlobalLayout.for_dim(obs_i.shape[-1]).angle_features(obs_i)
    layers = actor.net.layers
    for k, layer in enumerate(layers):
        h = h @ layer.weight[i] + layer.bias[i, 0]
        if k < len(layers) - 1:
            h = torch.relu(h)
    return h


def test_critic_target_matches_hand_computation():
    algo = make(reward_scale=0.5, gamma=0.9)
    # move the target nets away from the online ones so the test uses the targets
    with torch.no_grad():
        for p in algo.target_actor.parameters():
            p.add_(0.3)
        for p in algo.target_critic.parameters():
            p.mul_(1.5)
    b = batch_for(CONT, B=8)
    y = algo.critic_target(b)
    a_next = torch.stack(
        [torch.tanh(manual_actor(algo, algo.target_actor, b.next_obs[:, i], i)) for i in range(2)],
        1,
    )
    q_next = manual_q(algo, algo.target_critic, b.next_state, a_next)
    expected = 0.5 * b.rewards + 0.9 * (1 - b.done[:, None]) * q_next
    assert y.shape == (8, 2)
    torch.testing.assert_close(y, expected, rtol=1e-5, atol=1e-5)
    # terminal transitions: y = c r exactly
    term = b.done.bool()
    assert term.any()
    torch.testing.assert_close(y[term], 0.5 * b.rewards[term])


def test_critic_target_with_zeroed_target_critic_is_scaled_reward():
    algo = make(reward_scale=0.1)
    with torch.no_grad():
        for p in algo.target_critic.parameters():
            p.zero_()
        algo.target_critic.net.layers[-1].bias.fill_(2.0)  # Q' = 2 everywhere
    b = batch_for(CONT)
    y = algo.critic_target(b)
    torch.testing.assert_close(y, 0.1 * b.rewards + 0.95 * 2.0 * (1 - b.done[:, None]))


def test_critic_reads_state_and_all_actions():
    algo = make()
    b = batch_for(CONT, B=5)
    q = algo.critic(b.state, b.actions)
    torch.testing.assert_close(q, manual_q(algo, algo.critic, b.state, b.actions))
    # changing agent 1's action changes both critics
    a2 = b.actions.clone()
    a2[:, 1] = -a2[:, 1]
    q2 = algo.critic(b.state, a2)
    assert ((q2 - q).abs() > 1e-7).all()


def test_actor_loss_uses_own_action_from_current_actor():
    algo = make()
    b = batch_for(CONT, B=6)
    own = torch.tanh(algo.actor(b.obs))
    joint = algo.masked_joint_actions(b.actions, own)  # [B, i, j, A]
    for i in range(2):
        for j in range(2):
            expect = own[:, j] if i == j else b.actions[:, j]
            torch.testing.assert_close(joint[:, i, j], expect)
    q_pi = algo.critic(b.state, joint)
    ref = torch.stack(
        [manual_q(algo, algo.critic, b.state, joint[:, i])[:, i] for i in range(2)], -1
    )
    torch.testing.assert_close(q_pi, ref)


def test_update_changes_parameters_and_critic_loss_decreases():
    algo = make(lr_critic=3e-3)
    b = batch_for(CONT, B=64)
    before_a, before_c = params_of(algo.actor), params_of(algo.critic)
    before_ta = params_of(algo.target_actor)
    first = algo.learn(b)
    assert set(first) >= {"critic_loss", "actor_loss", "q_mean"}
    assert all(np.isfinite(v) for v in first.values())
    assert any(
        not torch.equal(p, q) for p, q in zip(before_a, algo.actor.parameters(), strict=True)
    )
    assert any(
        not torch.equal(p, q) for p, q in zip(before_c, algo.critic.parameters(), strict=True)
    )
    # soft update moved the targets by tau
    assert any(
        not torch.equal(p, q)
        for p, q in zip(before_ta, algo.target_actor.parameters(), strict=True)
    )
    losses = [algo.learn(b)["critic_loss"] for _ in range(40)]
    assert losses[-1] < 0.5 * first["critic_loss"]
    assert algo.updates == 41


def test_soft_update_is_tau_interpolation():
    algo = make(tau=0.25)
    b = batch_for(CONT)
    t0 = params_of(algo.target_critic)
    algo.learn(b)
    for t_old, t_new, p in zip(
        t0, algo.target_critic.parameters(), algo.critic.parameters(), strict=True
    ):
        torch.testing.assert_close(t_new, 0.75 * t_old + 0.25 * p.detach())


def test_continuous_actions_in_box_and_noise():
    algo = make(noise_std=2.0, noise_final=2.0)
    with torch.no_grad():  # large outputs: tanh saturates
        algo.actor.net.layers[-1].weight.mul_(1000)
    obs = torch.randn(64, 2, 7) * 3
    for explore in (False, True):
        a = algo.act(obs, explore=explore)
        assert a.shape == (64, 2, 2)
        assert a.min() >= -1.0 and a.max() <= 1.0
    det = algo.act(obs, explore=False)
    torch.testing.assert_close(det, algo.actor.mode(obs))
    noisy = algo.act(obs, explore=True)
    assert not torch.equal(noisy, det)


def test_noise_decays_linearly():
    algo = make(noise_std=0.3, noise_final=0.1, noise_decay_updates=100)
    assert algo.noise_std() == pytest.approx(0.3)
    algo.updates = 50
    assert algo.noise_std() == pytest.approx(0.2)
    algo.updates = 500
    assert algo.noise_std() == pytest.approx(0.1)
    assert make(noise_decay_updates=0, noise_std=0.4).noise_std() == pytest.approx(0.4)


def test_discrete_gumbel_path():
    algo = make(DISC, gumbel_temperature=0.5)
    obs = torch.randn(32, 3, 9)
    mode = algo.actor.mode(obs)
    assert mode.dtype == torch.long and mode.shape == (32, 3)
    assert mode.min() >= 0 and mode.max() < 15
    torch.testing.assert_close(mode, algo.actor(obs).argmax(-1))
    sample = algo.act(obs, explore=True)
    assert sample.dtype == torch.long and sample.shape == (32, 3)
    assert sample.min() >= 0 and sample.max() < 15
    torch.testing.assert_close(algo.act(obs, explore=False), mode)
    # straight-through: forward is exactly one-hot, backward reaches the logits
    a, u = algo.policy_action(algo.actor, obs, differentiable=True)
    assert a.shape == (32, 3, 15)
    torch.testing.assert_close(a.sum(-1), torch.ones(32, 3))
    assert set(a.detach().unique().tolist()) <= {0.0, 1.0}
    (a * torch.randn(15)).sum().backward()
    assert algo.actor.net.layers[0].weight.grad.abs().sum() > 0
    # targets: one-hot of the argmax
    t, _ = algo.policy_action(algo.target_actor, obs, differentiable=False)
    torch.testing.assert_close(t, F.one_hot(algo.target_actor.mode(obs), 15).float())
    # the critic takes one-hot actions: Q of indices == Q of their one-hot
    b = batch_for(DISC, B=10)
    onehot = F.one_hot(b.actions, 15).float()
    q = algo.critic(b.state, onehot)
    torch.testing.assert_close(q, manual_q(algo, algo.critic, b.state, onehot))
    out = algo.learn(b)
    assert all(np.isfinite(v) for v in out.values())


def test_discrete_exploration_samples_the_softmax():
    spec = TeamStub(1, 7, 8, "global", 1, True, 3)
    algo = make(spec)
    with torch.no_grad():
        for p in algo.actor.parameters():
            p.zero_()
        algo.actor.net.layers[-1].bias[0, 0] = torch.log(torch.tensor([0.2, 0.3, 0.5]))
    a = algo.act(torch.zeros(20000, 1, 7), explore=True)
    freq = torch.bincount(a.flatten(), minlength=3).float() / a.numel()
    torch.testing.assert_close(freq, torch.tensor([0.2, 0.3, 0.5]), atol=0.02, rtol=0)


@pytest.mark.parametrize("spec", [CONT, DISC], ids=["continuous", "discrete"])
def test_state_dict_round_trip(spec):
    a1 = make(spec, seed=3)
    b = batch_for(spec, B=32)
    for _ in range(3):
        a1.learn(b)
    a1.act(b.obs, explore=True)  # advance the generator
    saved = a1.state_dict()  # a snapshot: later updates must not change it
    snap = {k: v.clone() for k, v in saved["actor"].items()}
    steps = [s["step"].clone() for s in saved["critic_opt"]["state"].values()]
    a2 = make(spec, seed=99)
    a2.load_state_dict(saved)
    torch.testing.assert_close(a2.act(b.obs, explore=False), a1.act(b.obs, explore=False))
    torch.testing.assert_close(a2.act(b.obs, explore=True), a1.act(b.obs, explore=True))
    for _ in range(2):
        r1, r2 = a1.learn(b), a2.learn(b)
        assert r1 == r2
    for p, q in zip(a1.actor.parameters(), a2.actor.parameters(), strict=True):
        assert torch.equal(p, q)
    for p, q in zip(a1.target_critic.parameters(), a2.target_critic.parameters(), strict=True):
        assert torch.equal(p, q)
    assert all(torch.equal(saved["actor"][k], v) for k, v in snap.items())
    assert [s["step"] for s in saved["critic_opt"]["state"].values()] == steps


@pytest.mark.parametrize("spec", [CONT, DISC], ids=["continuous", "discrete"])
def test_batched_act_equals_each_agent_alone(spec):
    algo = make(spec)
    b = batch_for(spec, B=12)
    algo.learn(b)  # move away from the initialisation
    obs = b.obs
    batched = algo.actor(obs)
    for i in range(spec.n_agents):
        alone = manual_actor(algo, algo.actor, obs[:, i], i)
        torch.testing.assert_close(batched[:, i], alone, rtol=1e-5, atol=1e-6)
    # per-agent parameters really differ: agent 0's network on agent 1's obs differs
    other = manual_actor(algo, algo.actor, obs[:, 1], 0)
    assert not torch.allclose(other, batched[:, 1])
    # unbatched [P, D] (load_policy's stacking) equals the batched rows
    single = algo.actor.mode(obs[0])
    torch.testing.assert_close(single, algo.actor.mode(obs)[0])
    with pytest.raises(ValueError, match="expected observations"):
        algo.actor(obs[:, :1])


def test_angle_features_continuous_across_pi():
    o1 = torch.tensor([[0.0, 0.0, np.pi - 1e-4, 1.0, 2.0, -np.pi + 1e-4, 0.5]])
    o2 = torch.tensor([[0.0, 0.0, -np.pi + 1e-4, 1.0, 2.0, np.pi - 1e-4, 0.5]])
    f1, f2 = (
        GlobalLayout.for_dim(o1.shape[-1]).angle_features(o1),
        GlobalLayout.for_dim(o2.shape[-1]).angle_features(o2),
    )
    assert f1.shape == (1, 10)
    torch.testing.assert_close(f1, f2, atol=1e-3, rtol=0)


def test_config_validation_and_defaults():
    cfg = make().cfg
    assert (cfg.hidden, cfg.lr_actor, cfg.lr_critic, cfg.gamma, cfg.tau) == (
        64,
        1e-3,
        1e-3,
        0.95,
        0.01,
    )
    assert (cfg.noise_std, cfg.noise_final, cfg.noise_decay_updates) == (0.3, 0.05, 20000)
    assert (cfg.gumbel_temperature, cfg.grad_clip, cfg.reward_scale) == (1.0, 10.0, 0.1)
    with pytest.raises(ConfigError):
        make(gumbel_temperature=0.0)
    with pytest.raises(ConfigError):
        make(bogus=1)


def test_trainer_smoke_and_load_policy(tmp_path):
    cfg = load_experiment(
        CONFIG_DIR / "experiments" / "p1_maddpg.yaml",
        {
            "train.num_envs": 4,
            "algo.params.warmup_steps": 64,
            "algo.params.batch_size": 32,
            "train.total_episodes": 1000,
        },
    )
    tr = Runner(cfg, tmp_path / "run", progress=False)
    out = tr.run(max_iterations=40)
    assert out["updates"] > 0
    team = load_policy(tmp_path / "run")
    obs = tr.env.observations()["pursuer"]  # [E, P, D]
    names = {f"pursuer_{i}": obs[0, i].numpy() for i in range(obs.shape[1])}
    acts = team.act(names)
    assert set(acts) == set(names)
    expect = tr.learner.actor.mode(obs[:1])[0]
    for i in range(obs.shape[1]):
        np.testing.assert_allclose(acts[f"pursuer_{i}"], expect[i].detach().numpy(), atol=1e-6)
        assert acts[f"pursuer_{i}"].shape == (2,)
    torch.testing.assert_close(team.policy_for(tr.team)(obs), tr.learner.actor.mode(obs))
