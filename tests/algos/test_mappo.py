"""MAPPO: GAE on a hand-computed sequence, the clipped objectives at their edges, log-probs,
value normalisation, the time-out bootstrap, a bitwise resume, and a short run that learns."""

import pytest
import torch

from helpers import wide_net_success
from shoal.algos.base import EnvStep, env_step, make_learner
from shoal.algos.mappo import (
    MAPPO,
    ValueNorm,
    clipped_policy_loss,
    clipped_value_loss,
    gae,
    log_prob_and_entropy,
)
from shoal.make import make_env


def col(*xs):
    """[T] values -> [T, 1, 1] (one env, one agent)."""
    return torch.tensor(xs)[:, None, None]


def test_gae_on_a_hand_computed_four_step_sequence_with_a_time_out_and_a_capture():
    # t0 goes on, t1 times out (bootstraps from V(final state) = 5), t2 starts a new episode
    # and goes on, t3 is a capture (no bootstrap: V(s'_3) = 9 must not count)
    r, v, v_next = col(1.0, 2.0, 3.0, 4.0), col(0.5, 1.0, 1.5, 2.0), col(1.0, 5.0, 2.0, 9.0)
    term = torch.tensor([0.0, 0.0, 0.0, 1.0])[:, None]
    trunc = torch.tensor([0.0, 1.0, 0.0, 0.0])[:, None]
    adv, ret = gae(r, v, v_next, term, trunc, gamma=0.9, lam=0.8)
    # by hand, gamma lambda = 0.72:
    # d3 = 4 - 2 = 2;  d2 = 3 + 0.9 * 2 - 1.5 = 3.3;  d1 = 2 + 0.9 * 5 - 1 = 5.5;
    # d0 = 1 + 0.9 * 1 - 0.5 = 1.4
    # A3 = 2;  A2 = 3.3 + 0.72 * 2 = 4.74;  A1 = 5.5 (the time-out stops the sum);
    # A0 = 1.4 + 0.72 * 5.5 = 5.36
    torch.testing.assert_close(adv.flatten(), torch.tensor([5.36, 5.5, 4.74, 2.0]))
    torch.testing.assert_close(ret.flatten(), torch.tensor([5.86, 6.5, 6.24, 4.0]))
    # the same rows without the capture: the last row bootstraps from V(s'_3) = 9, and the
    # change stops at the time-out (A1, A0 unchanged: nothing leaks across episodes)
    adv2, _ = gae(r, v, v_next, torch.zeros_like(term), trunc, gamma=0.9, lam=0.8)
    # d3 = 4 + 8.1 - 2 = 10.1;  A2 = 3.3 + 0.72 * 10.1 = 10.572
    torch.testing.assert_close(adv2.flatten(), torch.tensor([5.36, 5.5, 10.572, 10.1]))


def test_gae_with_lambda_one_and_no_ends_is_the_discounted_return_minus_the_value():
    g = torch.Generator().manual_seed(0)
    r, v = torch.randn(5, 2, 3, generator=g), torch.randn(5, 2, 3, generator=g)
    v_next = torch.cat([v[1:], torch.randn(1, 2, 3, generator=g)])
    zeros = torch.zeros(5, 2)
    adv, ret = gae(r, v, v_next, zeros, zeros, gamma=0.9, lam=1.0)
    mc = v_next[-1] * 0.9**5 + sum(0.9**k * r[k] for k in range(5))
    torch.testing.assert_close(ret[0], mc)
    torch.testing.assert_close(adv[0], mc - v[0])


def surrogate_and_grad(ratio: float, adv: float, clip: float = 0.2):
    logp = torch.tensor([float(torch.log(torch.tensor(ratio)))], requires_grad=True)
    loss = clipped_policy_loss(logp, torch.zeros(1), torch.tensor([adv]), clip)
    loss.backward()
    return loss.item(), logp.grad.item()


@pytest.mark.parametrize(
    ("ratio", "adv", "loss", "moves"),
    [
        (1.0, 1.0, -1.0, True),  # inside the clip range: the plain ratio A
        (1.2, 1.0, -1.2, None),  # at the upper edge: (1 + eps) A either way
        (1.5, 1.0, -1.2, False),  # beyond it with A > 0: clipped, no gradient
        (1.5, -1.0, 1.5, True),  # beyond it with A < 0: the pessimistic unclipped term
        (0.8, -1.0, 0.8, None),  # at the lower edge: (1 - eps) A
        (0.5, -1.0, 0.8, False),  # below it with A < 0: clipped, no gradient
        (0.5, 1.0, -0.5, True),  # below it with A > 0: unclipped, the gradient pushes up
    ],
)
def test_clipped_policy_objective_at_and_beyond_the_clip_edges(ratio, adv, loss, moves):
    value, grad = surrogate_and_grad(ratio, adv)
    assert value == pytest.approx(loss, abs=1e-6)
    if moves is True:  # d loss / d log pi = -rho A
        assert grad == pytest.approx(-ratio * adv, abs=1e-6)
    elif moves is False:
        assert grad == 0.0


def test_clipped_value_loss_takes_the_larger_error_at_and_beyond_the_edge():
    v_old, target, clip = torch.zeros(1), torch.ones(1), 0.2
    for v, loss, grad in [
        (0.1, 0.81, -1.8),  # inside: (v - y)^2 and its gradient 2 (v - y)
        (0.2, 0.64, None),  # at the edge: both terms equal
        (0.5, 0.64, 0.0),  # beyond (towards y): the clipped term's larger error, no gradient
        (1.5, 0.64, 0.0),  # overshooting y: still the clipped error (0.2 - 1)^2
        (-0.5, 2.25, -3.0),  # beyond, away from y: the unclipped error is the larger
    ]:
        x = torch.tensor([v], requires_grad=True)
        out = clipped_value_loss(x, v_old, target, clip)
        out.backward()
        assert out.item() == pytest.approx(loss, abs=1e-6)
        if grad is not None:
            assert x.grad.item() == pytest.approx(grad, abs=1e-6)


@pytest.mark.parametrize("discrete", [True, False])
def test_log_prob_of_a_sampled_action_is_the_samplers(discrete):
    env = make_env("p2", num_envs=16, actions="discrete" if discrete else "continuous")
    algo = MAPPO(env.team("pursuer"), MAPPO.Config(), seed=0, num_envs=16)
    obs, _ = env.reset(seed=0)
    with torch.no_grad():
        a, logp, _, _ = algo.actor.sample(obs["pursuer"], torch.Generator().manual_seed(1))
        mine, entropy = log_prob_and_entropy(algo.actor, obs["pursuer"], a)
    torch.testing.assert_close(mine, logp, atol=2e-3, rtol=1e-4)
    assert entropy.shape == logp.shape
    if discrete:  # the new policy head starts near uniform: entropy log 28
        torch.testing.assert_close(entropy, torch.full_like(entropy, 28.0).log(), atol=1e-3, rtol=0)


def test_value_norm_tracks_mean_and_std_and_inverts():
    norm = ValueNorm(beta=0.9)
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        norm.update(3.0 + 2.0 * torch.randn(4096, generator=g))
    mean, std = norm.stats()
    assert mean.item() == pytest.approx(3.0, abs=0.05) and std.item() == pytest.approx(
        2.0, abs=0.05
    )
    x = torch.randn(10, generator=g)
    torch.testing.assert_close(norm.denormalize(norm.normalize(x)), x)
    assert set(norm.state_dict()) == {"mean", "mean_sq", "debias"}  # checkpointed


def one_step(env, team, seed=0):
    obs, _ = env.reset(seed=seed)
    state = env.state()
    a = env.sample_actions()
    nxt, rew, term, trunc, info = env.step(a)
    return env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info)


def test_a_time_out_bootstraps_from_the_value_of_the_final_state():
    env = make_env("p2", num_envs=4, evader="flee", actions="discrete")
    team = env.team("pursuer")
    algo = make_learner("mappo", team, {"rollout_steps": 1, "gamma": 0.9}, 0, 4)
    step = one_step(env, team)
    final_state = step.next_state + 1.0  # the episode's last state (before an auto-reset)
    step = EnvStep(
        **{
            **step.__dict__,
            "terminated": torch.tensor([False, True, False, False]),
            "truncated": torch.tensor([False, False, True, True]),
            "final_obs": step.next_obs + 1.0,
            "final_state": final_state,
        }
    )
    algo.process_env_step(step)
    with torch.no_grad():
        v_next = algo.values(step.next_state)
        v_final = algo.values(final_state)
    R = algo.targets()[0]
    r = step.rewards
    torch.testing.assert_close(R[0], r[0] + 0.9 * v_next[0])  # goes on: V(s')
    torch.testing.assert_close(R[1], r[1])  # captured: no bootstrap
    torch.testing.assert_close(R[2:], r[2:] + 0.9 * v_final[2:])  # timed out: V(final)


def test_state_dict_round_trip_continues_bitwise_rollout_included():
    env = make_env("p2", num_envs=4, evader="flee", actions="discrete")
    team = env.team("pursuer")
    params = {"rollout_steps": 4, "epochs": 2, "minibatches": 2, "hidden": 16}
    obs, _ = env.reset(seed=0)
    state = env.state()
    steps = []
    for _ in range(10):
        a = env.sample_actions()
        nxt, rew, term, trunc, info = env.step(a)
        steps.append(env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info))
        obs, state = nxt, env.state()
    a = make_learner("mappo", team, params, 0, 4)
    for s in steps[:6]:  # one update, then half a rollout
        a.process_env_step(s)
        a.update()
    b = make_learner("mappo", team, params, 7, 4)
    b.load_state_dict(a.state_dict())
    assert len(b.rollout) == 2
    for s in steps[6:]:
        for learner in (a, b):
            learner.process_env_step(s)
            learner.update()
    sa, sb = a.state_dict(), b.state_dict()
    for part in ("actor", "critic", "value_norm"):
        assert all(torch.equal(sa[part][k], sb[part][k]) for k in sa[part])
    assert a.updates == b.updates == 8
    o = steps[0].obs
    assert torch.equal(a.act(o, explore=True), b.act(o, explore=True))


@pytest.mark.slow
def test_short_training_run_beats_a_random_team(tmp_path):
    # 300 wide-net episodes (10-14 s): measured 100 % on seeds 0-2, the random team 2 %
    learned, rand = wide_net_success("p2_mappo", 300, tmp_path / "run")
    assert learned >= rand + 0.3
