"""COMA: the counterfactual baseline against its definition, TD(lambda) on a hand-computed
sequence (and against GAE's lambda-return), the next actions, target copies, a bitwise resume,
and a short run that learns."""

import pytest
import torch

from helpers import wide_net_success
from shoal.algos.base import env_step, make_learner
from shoal.algos.coma import COMA, counterfactual_advantage, td_lambda_targets
from shoal.algos.mappo import gae
from shoal.config import ConfigError
from shoal.make import make_env


def coma_and_steps(n_steps=3, num_envs=8, seed=0, **params):
    env = make_env("p2", num_envs=num_envs, evader="flee", actions="discrete")
    team = env.team("pursuer")
    params = {"rollout_steps": n_steps, **params}
    algo = make_learner("coma", team, params, 0, num_envs)
    obs, _ = env.reset(seed=seed)
    state = env.state()
    steps = []
    for _ in range(n_steps):
        a = env.sample_actions()
        nxt, rew, term, trunc, info = env.step(a)
        steps.append(env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info))
        obs, state = nxt, env.state()
    return algo, team, steps


def test_counterfactual_advantage_on_an_analytic_case():
    q_all = torch.tensor([[1.0, 2.0, 3.0]])
    probs = torch.tensor([[0.2, 0.3, 0.5]])
    # A = Q[a] - sum_a' pi(a') Q[a'] = 3 - (0.2 + 0.6 + 1.5) = 0.7
    adv = counterfactual_advantage(q_all, probs, torch.tensor([2]))
    torch.testing.assert_close(adv, torch.tensor([0.7]))
    # the policy's average advantage is zero (the baseline adds no bias)
    avg = sum(
        probs[0, a] * counterfactual_advantage(q_all, probs, torch.tensor([a])) for a in range(3)
    )
    torch.testing.assert_close(avg, torch.zeros(1))


def test_counterfactual_baseline_matches_its_definition_by_a_loop():
    algo, team, steps = coma_and_steps(n_steps=1, num_envs=16)
    s = steps[0]
    with torch.no_grad():
        q_all = algo.critic(s.state, s.obs, s.actions)  # [B, n, A]
        probs = torch.softmax(algo.actor(s.obs), -1)
        adv = counterfactual_advantage(q_all, probs, s.actions)
        # the definition: A_i = Q(s, a) - sum_a' pi(a' | o_i) Q(s, (a', a_-i)), the critic
        # evaluated on each joint action in which agent i alone plays a'
        manual = torch.zeros(16, team.n_agents)
        for i in range(team.n_agents):
            q_taken = algo.critic(s.state, s.obs, s.actions)[:, i].gather(
                -1, s.actions[:, i : i + 1]
            )[:, 0]
            baseline = torch.zeros(16)
            for a in range(team.n_actions):
                joint = s.actions.clone()
                joint[:, i] = a
                q_a = algo.critic(s.state, s.obs, joint)[:, i, a]  # Q(s, (a, a_-i))
                baseline += probs[:, i, a] * q_a
            manual[:, i] = q_taken - baseline
    torch.testing.assert_close(adv, manual, atol=1e-5, rtol=1e-5)
    # row i of the critic does not read agent i's own action, but does read the others'
    other = s.actions.clone()
    other[:, 0] = (other[:, 0] + 1) % team.n_actions
    with torch.no_grad():
        q_other = algo.critic(s.state, s.obs, other)
    torch.testing.assert_close(q_other[:, 0], q_all[:, 0])
    assert not torch.allclose(q_other[:, 1], q_all[:, 1])


def col(*xs):
    return torch.tensor(xs)[:, None, None]


def test_td_lambda_targets_on_a_hand_computed_four_step_sequence():
    # t0 goes on, t1 times out (bootstraps from Q'(final) = 5), t2 goes on, t3 is a capture
    r, q_next = col(1.0, 2.0, 3.0, 4.0), col(1.0, 5.0, 2.0, 9.0)
    term = torch.tensor([0.0, 0.0, 0.0, 1.0])[:, None]
    trunc = torch.tensor([0.0, 1.0, 0.0, 0.0])[:, None]
    G = td_lambda_targets(r, q_next, term, trunc, gamma=0.9, lam=0.8)
    # G3 = 4;  G2 = 3 + 0.9 (0.2 * 2 + 0.8 * 4) = 6.24;  G1 = 2 + 0.9 * 5 = 6.5 (cut);
    # G0 = 1 + 0.9 (0.2 * 1 + 0.8 * 6.5) = 5.86
    torch.testing.assert_close(G.flatten(), torch.tensor([5.86, 6.5, 6.24, 4.0]))
    # no capture at t3: the last row bootstraps from Q'(s'_3, a'_3) = 9
    G2 = td_lambda_targets(r, q_next, torch.zeros_like(term), trunc, gamma=0.9, lam=0.8)
    # G3 = 4 + 8.1 = 12.1;  G2 = 3 + 0.9 (0.4 + 0.8 * 12.1) = 12.072; G1, G0 unchanged
    torch.testing.assert_close(G2.flatten(), torch.tensor([5.86, 6.5, 12.072, 12.1]))


def test_td_lambda_equals_gaes_lambda_return_when_the_values_agree():
    g = torch.Generator().manual_seed(0)
    T, E, n = 7, 5, 3
    v = torch.randn(T, E, n, generator=g)
    ends = torch.rand(T, E, generator=g)
    term, trunc = (ends < 0.15).float(), (ends > 0.85).float()
    # the value of what follows step t: V(s_{t+1}) where the episode goes on, else anything
    v_next = torch.where(
        (term + trunc)[..., None] > 0,
        torch.randn(T, E, n, generator=g),
        torch.cat([v[1:], torch.randn(1, E, n, generator=g)]),
    )
    r = torch.randn(T, E, n, generator=g)
    _, lam_return = gae(r, v, v_next, term, trunc, 0.95, 0.8)
    torch.testing.assert_close(td_lambda_targets(r, v_next, term, trunc, 0.95, 0.8), lam_return)


def test_next_actions_are_the_next_rows_within_an_episode_and_samples_where_it_was_cut():
    algo, _, steps = coma_and_steps(n_steps=3)
    for s in steps:
        algo.process_env_step(s)
    data = {k: v.clone() for k, v in algo.rollout.data.items()}
    data["truncated"][0, :2] = 1.0  # envs 0 and 1 time out at t0
    gen = algo.gen.get_state()
    nxt = algo.next_actions(data)
    assert torch.equal(nxt[0, 2:], data["actions"][1, 2:])
    assert torch.equal(nxt[1], data["actions"][2])
    algo.gen.set_state(gen)
    with torch.no_grad():  # the samples: pi(. | o'_t) from the learner's generator
        sampled = algo.actor.sample(data["next_obs"], algo.gen)[0]
    assert torch.equal(nxt[0, :2], sampled[0, :2]) and torch.equal(nxt[-1], sampled[-1])


def test_target_critic_is_copied_every_interval_of_critic_steps():
    algo, _, steps = coma_and_steps(
        n_steps=2, critic_epochs=3, minibatches=1, target_update_interval=2
    )
    before = [p.clone() for p in algo.target_critic.parameters()]
    for s in steps:
        algo.process_env_step(s)
    assert algo.update() != {}  # 3 critic steps: copied after the 2nd, not after the 3rd
    assert algo.critic_steps == 3 and algo.updates == 4 and len(algo.rollout) == 0
    after = list(algo.target_critic.parameters())
    assert all(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
    assert any(not torch.equal(a, c) for a, c in zip(after, algo.critic.parameters(), strict=True))


def test_continuous_actions_are_refused():
    env = make_env("p2", num_envs=2, actions="continuous")
    with pytest.raises(ConfigError, match="discrete actions only"):
        make_learner("coma", env.team("pursuer"), {}, 0, 2)
    assert COMA.capabilities.on_policy and not COMA.capabilities.continuous


def test_state_dict_round_trip_continues_bitwise_rollout_included():
    params = {
        "rollout_steps": 4,
        "critic_epochs": 2,
        "minibatches": 2,
        "hidden": 16,
        "target_update_interval": 3,
    }
    a, team, steps = coma_and_steps(n_steps=10, num_envs=4, **params)
    for s in steps[:6]:
        a.process_env_step(s)
        a.update()
    b = make_learner("coma", team, params, 9, 4)
    b.load_state_dict(a.state_dict())
    assert len(b.rollout) == 2 and b.critic_steps == a.critic_steps == 4
    for s in steps[6:]:
        for learner in (a, b):
            learner.process_env_step(s)
            learner.update()
    sa, sb = a.state_dict(), b.state_dict()
    for part in ("actor", "critic", "target_critic"):
        assert all(torch.equal(sa[part][k], sb[part][k]) for k in sa[part])
    assert a.updates == b.updates == 10
    o = steps[0].obs
    assert torch.equal(a.act(o, explore=True), b.act(o, explore=True))


@pytest.mark.slow
def test_short_training_run_beats_a_random_team(tmp_path):
    # 300 wide-net episodes (12-19 s): measured 100 % on seeds 0-2, the random team 2 %
    learned, rand = wide_net_success("p2_coma", 300, tmp_path / "run")
    assert learned >= rand + 0.3
