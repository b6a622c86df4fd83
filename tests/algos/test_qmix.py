"""QMIX: the mixer's monotonicity and gradient signs, the greedy joint action, the double-Q
target, epsilon, hard target copies, the utilities as a loadable actor, a bitwise resume, and
a short run that learns."""

import dataclasses
import itertools

import pytest
import torch

from helpers import wide_net_success
from shoal.algos.base import env_step, make_learner
from shoal.algos.buffers import Batch
from shoal.algos.qmix import QMixer
from shoal.make import make_env
from shoal.policies.actors import QUtility, actor_record, build_actor
from shoal.policies.learned import fit_actor_to_team


@pytest.mark.parametrize("seed", range(5))
def test_mixer_is_monotonic_in_every_utility(seed):
    torch.manual_seed(seed)
    mixer = QMixer(n_agents=4, state_dim=6, embed=8, hyper_hidden=16)
    for p in mixer.parameters():  # large random weights, of both signs
        p.data.normal_(0.0, 2.0)
    q = (5 * torch.randn(256, 4)).requires_grad_(True)
    state = 3 * torch.randn(256, 6)
    q_tot = mixer(q, state)
    (grad,) = torch.autograd.grad(q_tot.sum(), q)
    assert q_tot.shape == (256,)
    assert bool((grad >= 0).all()) and bool((grad > 0).any())  # dQ_tot / dQ_i >= 0
    # and in finite steps: raising any one utility never lowers Q_tot
    with torch.no_grad():
        for i in range(4):
            up = q.clone()
            up[:, i] += torch.rand(256).mul(3)
            assert bool((mixer(up, state) >= mixer(q, state) - 1e-5).all())


def test_td_gradient_moves_every_utility_towards_the_target():
    torch.manual_seed(0)
    mixer = QMixer(n_agents=3, state_dim=5, embed=8, hyper_hidden=16)
    q = torch.randn(64, 3, requires_grad=True)
    state = torch.randn(64, 5)
    with torch.no_grad():
        y = mixer(q, state) + torch.randn(64)  # targets above and below Q_tot
    q_tot = mixer(q, state)
    loss = ((q_tot - y) ** 2).mean()
    (grad,) = torch.autograd.grad(loss, q)
    # dL/dQ_i = 2 (Q_tot - y) dQ_tot/dQ_i / B: a descent step raises every Q_i where the
    # target is above Q_tot and lowers it where it is below (never the wrong way)
    sign = torch.sign(y - q_tot.detach())[:, None]
    assert bool((-grad * sign >= 0).all())


def test_greedy_utilities_give_the_greedy_joint_action():
    torch.manual_seed(1)
    mixer = QMixer(n_agents=2, state_dim=3, embed=4, hyper_hidden=8)
    utilities = torch.randn(2, 5)  # two agents, five actions
    state = torch.randn(1, 3)
    with torch.no_grad():
        best = max(
            itertools.product(range(5), range(5)),
            key=lambda a: mixer(utilities[[0, 1], list(a)][None], state).item(),
        )
    assert best == tuple(utilities.argmax(-1).tolist())  # n argmaxes, not one over A^n


def qmix_and_batch(B=16, **params):
    env = make_env("p2", num_envs=B, evader="flee", actions="discrete")
    team = env.team("pursuer")
    algo = make_learner("qmix", team, {"warmup_steps": 0, "batch_size": 8, **params}, 0, B)
    obs, _ = env.reset(seed=0)
    state = env.state()
    a = env.sample_actions()
    nxt, rew, term, trunc, info = env.step(a)
    step = env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info)
    done = (torch.arange(B) % 3 == 0).float()
    batch = Batch(step.obs, step.state, a, step.rewards, step.next_obs, step.next_state, done)
    return algo, team, env, batch


def test_double_q_target_picks_with_the_online_and_scores_with_the_target_networks():
    algo, _, _, b = qmix_and_batch(gamma=0.9, reward_scale=2.0)
    with torch.no_grad():  # make the target utilities differ from the online ones
        for p in algo.target_actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
        a_online = algo.actor(b.next_obs).argmax(-1)
        a_target = algo.target_actor(b.next_obs).argmax(-1)
        q_next = algo.target_actor(b.next_obs).gather(-1, a_online[..., None])[..., 0]
        expected = 2.0 * b.rewards.mean(-1) + 0.9 * (1 - b.done) * algo.target_mixer(
            q_next, b.next_state
        )
    assert not torch.equal(a_online, a_target)  # the test tells the two apart
    torch.testing.assert_close(algo.critic_target(b), expected)


def test_epsilon_falls_linearly_then_stays_and_greedy_means_argmax():
    algo, _, _, b = qmix_and_batch(eps_start=1.0, eps_final=0.1, eps_anneal_steps=1000)
    assert algo.epsilon() == 1.0
    algo.env_steps = 500
    assert algo.epsilon() == pytest.approx(0.55)
    algo.env_steps = 5000
    assert algo.epsilon() == pytest.approx(0.1)
    greedy = algo.act(b.obs, explore=False)
    assert torch.equal(greedy, algo.actor(b.obs).argmax(-1))
    algo.env_steps = 0  # epsilon 1: uniform actions, nearly never all greedy
    explored = torch.cat([algo.act(b.obs, explore=True) for _ in range(20)])
    assert (explored == greedy.repeat(20, 1)).float().mean() < 0.2
    algo.env_steps = 5000
    algo.cfg = dataclasses.replace(algo.cfg, eps_final=0.0)  # epsilon 0: greedy
    assert torch.equal(algo.act(b.obs, explore=True), greedy)


def test_target_networks_are_hard_copies_every_interval():
    algo, _, _, b = qmix_and_batch(target_update_interval=3)
    start = [p.clone() for p in algo.target_actor.parameters()]
    algo.learn(b)
    algo.learn(b)
    assert all(
        torch.equal(p, s) for p, s in zip(algo.target_actor.parameters(), start, strict=True)
    )
    algo.learn(b)
    for t, o in zip(algo.target_actor.parameters(), algo.actor.parameters(), strict=True):
        assert torch.equal(t, o)
    for t, o in zip(algo.target_mixer.parameters(), algo.mixer.parameters(), strict=True):
        assert torch.equal(t, o)


def test_utilities_are_a_registered_actor_that_loads_for_another_team_size():
    algo, team, _, b = qmix_and_batch()
    record = actor_record(algo.actor)
    assert record["kind"] == "QUtility"
    rebuilt = build_actor(record)
    rebuilt.load_state_dict(algo.actor.state_dict())
    assert torch.equal(rebuilt.mode(b.obs), algo.actor(b.obs).argmax(-1))
    five = make_env("p2", num_envs=2, n_pursuers=5, actions="discrete").team("pursuer")
    actor5 = fit_actor_to_team(record, algo.actor.state_dict(), five, "test")
    assert isinstance(actor5, QUtility) and actor5.spec()["n_slots"] == five.n_slots
    obs5 = torch.zeros(2, 5, five.obs_dim)
    assert actor5.mode(obs5).shape == (2, 5)
    with pytest.raises(ValueError, match="discrete"):
        QUtility(team.obs_kind, team.obs_dim, team.n_slots, 16, 2, discrete=False)


def test_state_dict_round_trip_continues_bitwise_replay_included():
    env = make_env("p2", num_envs=4, evader="flee", actions="discrete")
    team = env.team("pursuer")
    params = {"warmup_steps": 8, "batch_size": 8, "hidden": 16, "target_update_interval": 3}
    a = make_learner("qmix", team, params, 0, 4)
    obs, _ = env.reset(seed=0)
    state = env.state()

    def advance(learners, n):
        nonlocal obs, state
        for _ in range(n):
            acts = [x.act(obs["pursuer"], state, explore=True) for x in learners]
            assert all(torch.equal(acts[0], y) for y in acts)
            nxt, rew, term, trunc, info = env.step(acts[0])
            s = env_step(team, obs, state, acts[0], rew, nxt, env.state(), term, trunc, info)
            for x in learners:
                x.process_env_step(s)
                x.update()
            obs, state = nxt, env.state()

    advance([a], 5)
    b = make_learner("qmix", team, params, 3, 4)
    b.load_state_dict(a.state_dict())
    assert len(b.replay.buffer) == 20 and b.env_steps == 20 and b.updates == a.updates == 4
    advance([a, b], 5)
    sa, sb = a.state_dict(), b.state_dict()
    for part in ("actor", "mixer", "target_actor", "target_mixer"):
        assert all(torch.equal(sa[part][k], sb[part][k]) for k in sa[part])
    assert a.updates == b.updates == 9


@pytest.mark.slow
def test_short_training_run_beats_a_random_team(tmp_path):
    # 300 wide-net episodes (14-24 s): measured 87-92 % on seeds 0-2, the random team 2 %
    learned, rand = wide_net_success("p2_qmix", 300, tmp_path / "run")
    assert learned >= rand + 0.3
