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
