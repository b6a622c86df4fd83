"""MARL-MHSA and its no-attention ablation: attention, baseline, targets, invariances."""

import math

import pytest
import torch

from helpers import TeamStub
from shoal.algos.ac import ActorCritic
from shoal.algos.base import make_learner
from shoal.algos.buffers import Batch
from shoal.algos.mhsa import MARLMHSA, attention
from shoal.algos.mhsa_p2 import p2_attention
from shoal.make import make_env


def spec_for(n_agents=3, discrete=True, **overrides):
    env = make_env(
        "p2", n_pursuers=n_agents, actions="discrete" if discrete else "continuous", **overrides
    )
    return env.team("pursuer"), env


def batch_from_env(env, B=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    e = make_env("p2", num_envs=B, n_pursuers=env.n_pursuers, actions=env.cfg.actions)
    obs, _ = e.reset(seed=seed)
    act = e.sample_actions()
    nxt, rew, term, _, _ = e.step(act)
    return Batch(
        obs["pursuer"],
        e.state(),
        act,
        rew[:, : e.n_pursuers],
        nxt["pursuer"],
        e.state(),
        (torch.rand(B, generator=g) < 0.3).float(),
    )


def test_attention_weights_sum_to_one_and_exclude_self():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(5, 4, 2, 8, generator=g) for _ in range(3))
    out, w, _ = attention(q, k, v)
    assert w.shape == (5, 2, 4, 4)
    torch.testing.assert_close(w.sum(-1), torch.ones(5, 2, 4))
    assert torch.all(torch.diagonal(w, dim1=-2, dim2=-1) == 0)
    # the output is the weighted sum of the *other* agents' values
    manual = torch.einsum("bhij,bjhd->bihd", w, v)
    torch.testing.assert_close(out, manual)
    # analytic case: identical keys -> uniform weights 1/(N-1) over the others
    k_same = torch.ones(1, 4, 1, 8)
    _, w2, _ = attention(torch.randn(1, 4, 1, 8, generator=g), k_same, k_same)
    torch.testing.assert_close(w2[0, 0], (1 - torch.eye(4)) / 3)
    # a single agent attends to nothing
    out1, w1, _ = attention(q[:, :1], k[:, :1], v[:, :1])
    assert torch.all(out1 == 0) and torch.all(w1 == 0)


def test_counterfactual_baseline_matches_its_definition():
    spec, env = spec_for()
    algo = MARLMHSA(spec, MARLMHSA.Config(), seed=0)
    b = batch_from_env(env)
    adv = algo.baseline_advantage(b.obs, b.actions)
    with torch.no_grad():
        q, q_all, _ = algo.critic(b.obs, b.actions)
        probs = torch.softmax(algo.actor(b.obs), -1)
        # b_i = sum_a pi(a | o_i) Q_i(o, (a, a_-i)), evaluated one own action at a time
        manual = torch.zeros_like(q)
        for a in range(spec.n_actions):
            acts = b.actions.clone()
            for i in range(spec.n_agents):
                acts_i = acts.clone()
                acts_i[:, i] = a
                qa, _, _ = algo.critic(b.obs, acts_i)
                manual[:, i] += probs[:, i, a] * qa[:, i]
    torch.testing.assert_close(adv, q - manual, atol=1e-5, rtol=1e-5)


def test_critic_target_on_analytic_case():
    spec, env = spec_for()
    cfg = MARLMHSA.Config(gamma=0.9, alpha=0.0)
    algo = MARLMHSA(spec, cfg, seed=0)
    # zero the target critic's last layer: Q' = bias = 1.5 everywhere
    last = algo.target_critic.head[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.constant_(last.bias, 1.5)
    b = batch_from_env(env)
    y = algo.critic_target(b)
    expected = b.rewards + 0.9 * (1 - b.done[:, None]) * 1.5
    torch.testing.assert_close(y, expected)
    # reward scale multiplies r only; terminal transitions drop the bootstrap entirely
    algo2 = MARLMHSA(spec, MARLMHSA.Config(gamma=0.9, alpha=0.0, reward_scale=2.0), seed=0)
    algo2.target_critic.load_state_dict(algo.target_critic.state_dict())
    b.done[:] = 1.0
    torch.testing.assert_close(algo2.critic_target(b), 2.0 * b.rewards)


def test_one_critic_serves_any_number_of_agents():
    spec3, env3 = spec_for(3)
    algo = MARLMHSA(spec3, MARLMHSA.Config(), seed=0)
    spec5, env5 = spec_for(5)
    b5 = batch_from_env(env5)
    with pytest.raises(RuntimeError):
        ActorCritic(spec3, ActorCritic.Config(), 0).critic(b5.obs, b5.actions)
    # attention critic and mean-embedding actor built for 3 agents run on 5 (shared encoders)
    spec5_local = TeamStub(5, spec5.obs_dim, spec5.state_dim, "local", spec5.n_slots, True, 28)
    algo5 = MARLMHSA(spec5_local, MARLMHSA.Config(), seed=0)
    algo5.critic.load_state_dict(algo.critic.state_dict())
    algo5.actor.load_state_dict(algo.actor.state_dict())
    q, q_all, _ = algo5.critic(b5.obs, b5.actions)
    assert q.shape == (16, 5) and q_all.shape == (16, 5, 28)
    # permuting the teammates' order leaves each agent's Q unchanged (permutation invariance)
    perm = torch.tensor([0, 2, 1, 4, 3])
    q_perm, _, _ = algo5.critic(b5.obs[:, perm], b5.actions[:, perm])
    torch.testing.assert_close(q_perm, q[:, perm], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("cls", [MARLMHSA, ActorCritic])
@pytest.mark.parametrize("discrete", [True, False])
def test_update_reduces_critic_loss_and_is_finite(cls, discrete):
    spec, env = spec_for(3, discrete)
    algo = cls(spec, cls.Config(lr_critic=3e-3), seed=0)
    b = batch_from_env(env, B=64)
    first = algo.learn(b)
    for _ in range(60):
        last = algo.learn(b)
    assert all(math.isfinite(v) for v in last.values())
    assert last["critic_loss"] < first["critic_loss"]
    act = algo.act(b.obs, explore=True)
    if discrete:
        assert act.dtype == torch.long and int(act.min()) >= 0 and int(act.max()) < 28
    else:
        assert act.shape == (64, 3, 2) and float(act.abs().max()) <= 1.0


def test_state_dict_round_trip_gives_identical_actions_and_updates():
    spec, env = spec_for()
    a = MARLMHSA(spec, MARLMHSA.Config(), seed=0)
    b = batch_from_env(env)
    a.learn(b)
    state = a.state_dict()
    c = MARLMHSA(spec, MARLMHSA.Config(), seed=123)
    c.load_state_dict(state)
    assert torch.equal(a.act(b.obs, explore=False), c.act(b.obs, explore=False))
    assert torch.equal(a.act(b.obs, explore=True), c.act(b.obs, explore=True))
    la, lc = a.learn(b), c.learn(b)
    assert la == lc


def test_p2_attention_is_p2s_formula_by_hand():
    """mhsa-p2's weights: exp(l_ik) / sum_{k' != i} exp(l_ik' + lambda Reg_k'), per head."""
    g = torch.Generator().manual_seed(0)
    B, N, H, d, lam = 2, 3, 2, 4, 0.5
    q, k, v = (torch.randn(B, N, H, d, generator=g) for _ in range(3))
    reg = torch.rand(B, N, generator=g) * 3
    out, w = p2_attention(q, k, v, reg, lam)
    for b in range(B):
        for h in range(H):
            for i in range(N):
                others = [j for j in range(N) if j != i]
                logit = {j: float(k[b, j, h] @ q[b, i, h]) for j in others}
                den = sum(math.exp(logit[j] + lam * float(reg[b, j])) for j in others)
                expect = {j: math.exp(logit[j]) / den for j in others}
                assert float(w[b, h, i, i]) == 0.0
                for j in others:
                    assert float(w[b, h, i, j]) == pytest.approx(expect[j], rel=1e-5)
                x = sum(expect[j] * v[b, j, h] for j in others)
                assert torch.allclose(out[b, i, h], x, atol=1e-5)
    # lambda 0: a plain softmax over the others; lambda > 0 shrinks every row below 1
    _, w0 = p2_attention(q, k, v, reg, 0.0)
    assert torch.allclose(w0.sum(-1), torch.ones(B, H, N), atol=1e-6)
    assert bool((w.sum(-1) < 1).all())


def test_p2_critic_reads_q_from_the_heads_and_learns_a_fixed_target():
    env = make_env("p2", num_envs=4, evader="flee", actions="discrete")
    team = env.team("pursuer")
    learner = make_learner("mhsa-p2", team, {"warmup_steps": 0, "batch_size": 8}, 0, 4)
    obs = torch.randn(64, 3, team.obs_dim)
    acts = torch.randint(0, team.n_actions, (64, 3))
    target = torch.randn(64, 3)
    critic, opt = learner.critic, torch.optim.Adam(learner.critic.parameters(), lr=3e-3)
    with torch.no_grad():
        first = float(torch.nn.functional.mse_loss(critic(obs, acts), target))
    for _ in range(300):
        loss = torch.nn.functional.mse_loss(critic(obs, acts), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert critic(obs, acts).shape == (64, 3)
    assert float(loss.detach()) < 0.5 * first


def test_small_team_attention_equals_the_square_masked_form():
    """The offset-by-offset path (N <= SMALL_TEAM) against the masked square computation."""
    g = torch.Generator().manual_seed(3)
    for n in (2, 3, 5):
        q, k, v = (torch.randn(6, n, 2, 8, generator=g) for _ in range(3))
        logits = torch.einsum("bihd,bjhd->bhij", q, k) / 8**0.5
        eye = torch.eye(n, dtype=torch.bool)
        w = torch.softmax(logits.masked_fill(eye, float("-inf")), -1)
        out, w_fast, l_fast = attention(q, k, v)
        torch.testing.assert_close(w_fast, w)
        torch.testing.assert_close(l_fast, logits.masked_fill(eye, 0.0))
        torch.testing.assert_close(out, torch.einsum("bhij,bjhd->bihd", w, v))


def test_critic_attention_weights_are_square_and_regulariser_counts_self_pairs():
    spec, env = spec_for()
    critic = MARLMHSA(spec, MARLMHSA.Config(), seed=0).critic
    b = batch_from_env(env)
    _, _, reg = critic(b.obs, b.actions)
    w = critic.last_weights
    n = spec.n_agents
    assert w.shape == (b.obs.shape[0], critic.heads, n, n)
    torch.testing.assert_close(w.sum(-1), torch.ones(b.obs.shape[0], critic.heads, n))
    # the regulariser is the mean of the square logit matrix (zero self-logits included)
    s = critic.enc(b.obs)
    e = critic.sa(torch.cat([s, torch.nn.functional.one_hot(b.actions.long(), spec.n_actions)], -1))
    B, H = s.shape[0], critic.heads
    _, _, logits = attention(
        critic.q_proj(s).reshape(B, n, H, -1),
        critic.k_proj(e).reshape(B, n, H, -1),
        critic.v_proj(e).reshape(B, n, H, -1),
    )
    torch.testing.assert_close(reg, (logits**2).mean())


def test_the_continuous_actor_gradient_is_the_score_function():
    """With a constant advantage the score-function gradient has mean zero (E[grad log pi]
    = 0); the log pi of the reparameterised sample, differentiated through the sample, has
    d/d mean = 2 tanh(pre) and misses it by about 1.5 here."""
    spec, env = spec_for(3, discrete=False)
    algo = MARLMHSA(spec, MARLMHSA.Config(alpha=0.0), seed=0)
    algo.baseline_advantage = lambda obs, a: torch.ones(a.shape[:-1])
    B = 4096
    out = torch.tensor([1.0, -0.5, -1.0, -1.0]).repeat(B, 3, 1).requires_grad_()
    g = torch.Generator().manual_seed(0)
    a, logp_sample, _, _ = algo.actor.sample_from_output(out.detach(), g)
    obs = torch.zeros(B, 3, spec.obs_dim)
    loss, logp = algo.continuous_actor_loss(obs, out, a)
    (grad,) = torch.autograd.grad(loss, out)
    total = grad.sum((0, 1))  # -E[score] per component: (mean_x, mean_y, log_std x2)
    assert total.abs().max() < 0.15, total
    assert torch.allclose(logp.detach(), logp_sample, atol=1e-3)  # the same density
    z = (torch.atanh(a) - out[..., :2].detach()) / math.exp(-1.0)  # the Gaussian score by hand
    want = -(z / math.exp(-1.0)) / (B * 3)
    assert torch.allclose(grad[..., :2], want, atol=1e-4)
