"""Opponent pools: one member per episode per env slot, batched, reproducible, resumable."""

from __future__ import annotations

import pytest
import torch

from shoal.make import make_env, resolve_policy
from shoal.policies.mixture import MixturePolicy


def test_each_slot_plays_its_drawn_member_and_draws_follow_the_weights():
    env = make_env("p2", num_envs=2000, evader={"flee": 3.0, "random": 1.0}, actions="discrete")
    obs, _ = env.reset(seed=0)
    mix: MixturePolicy = env.policies["evader"]
    counts = mix.counts()
    assert abs(counts["flee"] / 2000 - 0.75) < 0.04 and sum(counts.values()) == 2000
    flee, _ = resolve_policy("flee", env.team("evader"))
    acts = mix(obs["evader"])
    is_flee = mix.assignment == 0
    assert torch.equal(acts[is_flee], flee(obs["evader"][is_flee]))


def test_only_finished_slots_redraw_and_the_pool_resumes_bitwise():
    kw = dict(num_envs=64, evader=["flee", "sampling", "adversarial"], actions="discrete")
    env = make_env("p2", max_steps=6, **kw)
    env.reset(seed=1)
    before = env.policies["evader"].assignment.clone()
    _, _, term, trunc, _ = env.step(env.sample_actions())
    done = term | trunc
    after = env.policies["evader"].assignment
    assert torch.equal(after[~done], before[~done])
    for _ in range(5):  # every slot times out by step 6 and redraws
        env.step(env.sample_actions())
    assert not torch.equal(env.policies["evader"].assignment, before)
    saved = env.state_dict()
    twin = make_env("p2", max_steps=6, **kw)
    twin.reset(seed=99)
    twin.load_state_dict(saved)
    a, b = env.sample_actions(), twin.sample_actions()
    for _ in range(8):
        o1 = env.step(a)[0]["evader"]
        o2 = twin.step(b)[0]["evader"]
        assert torch.equal(o1, o2)
    assert torch.equal(env.policies["evader"].assignment, twin.policies["evader"].assignment)


def test_bad_pools_are_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="holds its place"):
        make_env("p2", evader=["flee", "stationary"])
    with pytest.raises(ValueError, match="unknown evader 'nope'"):
        make_env("p2", evader={"flee": 1.0, "nope": 1.0})
    with pytest.raises(ValueError, match="weights must be finite"):
        make_env("p2", evader={"flee": -1.0})
    with pytest.raises(ValueError, match="empty"):
        make_env("p2", evader=[])


def test_prioritized_pool_plays_the_members_that_win_more_often():
    # two evaders against pure pursuit: a stationary-like random one is caught far more
    # often than flee; prioritized draws must shift toward the member that wins (flee).
    env = make_env("p2", num_envs=256, evader=["random", "flee"], pursuers="pure-pursuit")
    mix: MixturePolicy = env.policies["evader"]
    mix.prioritize(decay=1.0, floor=0.1)
    env.reset(seed=3)
    assert torch.allclose(mix.probs, torch.tensor([0.5, 0.5]))
    for _ in range(200):
        env.step({})
    rates = mix.win_rates()
    assert mix.games.sum() > 100  # episodes were counted
    # the counts are each member's own: its decayed games and escapes (truncations)
    assert rates[1] > rates[0] + 0.1, rates
    expected = (rates + 0.1) / (rates + 0.1).sum()
    assert torch.allclose(mix.probs.double(), expected, atol=1e-6)
    assert mix.counts()["flee"] > mix.counts()["random"]


def test_prioritized_counts_follow_the_member_and_the_outcome_exactly():
    mix = MixturePolicy([lambda o: o, lambda o: o, lambda o: o], [1, 1, 2], ["a", "b", "c"])
    mix.prioritize(decay=0.5, floor=0.1)
    mix.assignment = torch.tensor([0, 1, 2, 2, 0])
    done = torch.tensor([True, True, True, False, True])
    captured = torch.tensor([True, False, False, False, False])  # evader pool: escape = win
    mix.episode_end(done, captured)
    assert mix.games.tolist() == [2.0, 1.0, 1.0] and mix.wins.tolist() == [1.0, 1.0, 1.0]
    mix.episode_end(torch.tensor([False, False, False, True, False]), torch.zeros(5, dtype=bool))
    assert mix.games.tolist() == [1.0, 0.5, 1.5] and mix.wins.tolist() == [0.5, 0.5, 1.5]
    w = torch.tensor([1.0, 1.0, 2.0]) * (mix.win_rates().float() + 0.1)
    assert torch.allclose(mix.probs, w / w.sum())
    # a pursuer pool wins on capture
    pur = MixturePolicy([lambda o: o, lambda o: o], [1, 1], ["x", "y"], team="pursuer")
    pur.prioritize()
    pur.assignment = torch.tensor([0, 1])
    pur.episode_end(torch.tensor([True, True]), torch.tensor([True, False]))
    assert pur.wins.tolist() == [1.0, 0.0]
    # uniform pools keep their weights, and count (undecayed) for the report only
    uni = MixturePolicy([lambda o: o, lambda o: o], [1, 3], ["x", "y"])
    uni.assignment = torch.tensor([0, 1])
    uni.episode_end(torch.tensor([True, True]), torch.tensor([True, False]))
    uni.episode_end(torch.tensor([True, False]), torch.tensor([False, False]))
    assert torch.allclose(uni.probs, torch.tensor([0.25, 0.75]))
    assert uni.games.tolist() == [2.0, 1.0] and uni.wins.tolist() == [1.0, 1.0]
    assert uni.win_rates().tolist() == [0.5, 0.75]  # (wins + 1/2) / (games + 1)
    with pytest.raises(ValueError, match="floor > 0"):
        uni.prioritize(floor=0.0)


def test_prioritized_pool_resumes_bitwise():
    kw = dict(num_envs=64, evader=["flee", "sampling", "adversarial"], actions="discrete")
    env = make_env("p2", max_steps=6, **kw)
    env.policies["evader"].prioritize(decay=0.9)
    env.reset(seed=1)
    for _ in range(7):
        env.step(env.sample_actions())
    saved = env.state_dict()
    twin = make_env("p2", max_steps=6, **kw)
    twin.policies["evader"].prioritize(decay=0.9)
    twin.reset(seed=99)
    twin.load_state_dict(saved)
    assert torch.equal(twin.policies["evader"].probs, env.policies["evader"].probs)
    a, b = env.sample_actions(), twin.sample_actions()
    for _ in range(8):
        assert torch.equal(env.step(a)[0]["evader"], twin.step(b)[0]["evader"])
    assert torch.equal(env.policies["evader"].wins, twin.policies["evader"].wins)
    assert torch.equal(env.policies["evader"].assignment, twin.policies["evader"].assignment)


def test_stacked_learned_members_act_as_each_member_alone():
    """The learned members of one architecture act in one vmapped call; every slot still gets
    exactly its own member's action (checked member by member on a long run)."""
    names = ["adversarial", "adversarial_1", "adversarial_4", "flee", "adversarial_9"]
    env = make_env("p2", num_envs=96, evader=names, actions="discrete", max_steps=20)
    env.reset(seed=3)
    mix: MixturePolicy = env.policies["evader"]
    stacked = [members for members, stack in mix.groups if stack is not None]
    assert stacked == [[0, 1, 2, 4]]  # flee acts alone
    checked = 0
    for _ in range(40):
        obs = env.observations()["evader"]
        acts = mix(obs)
        for k, member in enumerate(mix.members):
            idx = (mix.assignment == k).nonzero().view(-1)
            if idx.numel():
                assert torch.equal(acts[idx], member(obs[idx])), mix.names[k]
                checked += idx.numel()
        env.step(env.sample_actions())
    assert checked == 40 * 96
