"""The replay data path: only written rows are sampled, the ring wraps, dtypes and shapes hold,
time-outs are stored as not done and bootstrap from the episode's final observation; the
rollout keeps steps in order with captures and time-outs apart."""

from __future__ import annotations

import pytest
import torch

from shoal.algos.base import EnvStep, env_step
from shoal.algos.buffers import Replay, ReplayBuffer, ReplaySettings, RolloutBuffer
from shoal.make import make_env


def marked(n: int, start: int, P: int = 2, D: int = 3, S: int = 4) -> dict[str, torch.Tensor]:
    """n transitions whose every field holds its row's marker start..start+n-1."""
    m = torch.arange(start, start + n, dtype=torch.float32)
    return {
        "obs": m[:, None, None].expand(n, P, D).clone(),
        "state": m[:, None].expand(n, S).clone(),
        "actions": m.long()[:, None].expand(n, P).clone(),
        "rewards": m[:, None].expand(n, P).clone(),
        "next_obs": (m + 0.5)[:, None, None].expand(n, P, D).clone(),
        "next_state": (m + 0.5)[:, None].expand(n, S).clone(),
        "done": (m % 2),
    }


def test_sampling_draws_only_written_rows():
    buf = ReplayBuffer(100, 2, 3, 4, (), discrete=True)
    buf.add(**marked(5, start=1))  # markers 1..5; unwritten rows hold zeros
    batch = buf.sample(2000, torch.Generator().manual_seed(0))
    seen = set(batch.obs[:, 0, 0].tolist())
    assert seen == {1.0, 2.0, 3.0, 4.0, 5.0}
    # every field of a sampled transition comes from the same row
    assert torch.equal(batch.state[:, 0], batch.obs[:, 0, 0])
    assert torch.equal(batch.next_obs[:, 0, 0], batch.obs[:, 0, 0] + 0.5)
    assert torch.equal(batch.done, batch.obs[:, 0, 0] % 2)


def test_ring_wraps_around_and_keeps_the_newest():
    buf = ReplayBuffer(5, 2, 3, 4, (), discrete=True)
    buf.add(**marked(3, start=1))
    buf.add(**marked(4, start=4))  # 1..7 written into 5 rows: 6 and 7 overwrite 1 and 2
    assert (len(buf), buf.pos) == (5, 2)
    assert buf.data["obs"][:, 0, 0].tolist() == [6.0, 7.0, 3.0, 4.0, 5.0]
    seen = set(buf.sample(500, torch.Generator().manual_seed(1)).obs[:, 0, 0].tolist())
    assert seen == {3.0, 4.0, 5.0, 6.0, 7.0}
    with pytest.raises(ValueError, match="capacity"):
        buf.add(**marked(6, start=0))


@pytest.mark.parametrize("discrete", [True, False])
def test_dtypes_and_shapes(discrete):
    shape = () if discrete else (2,)
    buf = ReplayBuffer(10, 3, 7, 16, shape, discrete)
    items = {
        "obs": torch.randn(4, 3, 7),
        "state": torch.randn(4, 16),
        "actions": torch.randint(0, 28, (4, 3)) if discrete else torch.rand(4, 3, 2),
        "rewards": torch.randn(4, 3),
        "next_obs": torch.randn(4, 3, 7),
        "next_state": torch.randn(4, 16),
        "done": torch.zeros(4),
    }
    buf.add(**items)
    b = buf.sample(8, torch.Generator().manual_seed(0))
    assert b.obs.shape == (8, 3, 7) and b.state.shape == (8, 16)
    assert b.actions.shape == (8, 3, *shape)
    assert b.actions.dtype == (torch.long if discrete else torch.float32)
    assert b.rewards.shape == (8, 3) and b.done.shape == (8,) and b.done.dtype == torch.float32


def test_state_dict_round_trip_and_empty_buffer():
    buf = ReplayBuffer(10, 2, 3, 4, (), discrete=True)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    buf.add(**marked(7, start=1))
    other = ReplayBuffer(10, 2, 3, 4, (), discrete=True)
    other.load_state_dict(buf.state_dict())
    assert (other.pos, other.size) == (buf.pos, buf.size)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(buf.sample(20, g1).obs, other.sample(20, g2).obs)


def handmade_step(E: int = 4) -> EnvStep:
    """Env 0 goes on, env 1 is captured (terminated), env 2 times out, env 3 goes on."""
    return EnvStep(
        obs=torch.full((E, 2, 3), 1.0),
        state=torch.full((E, 4), 1.0),
        actions=torch.zeros(E, 2, dtype=torch.long),
        rewards=torch.ones(E, 2),
        next_obs=torch.full((E, 2, 3), 2.0),  # after auto-reset for envs 1 and 2
        next_state=torch.full((E, 4), 2.0),
        terminated=torch.tensor([False, True, False, False]),
        truncated=torch.tensor([False, False, True, False]),
        final_obs=torch.full((E, 2, 3), 9.0),
        final_state=torch.full((E, 4), 9.0),
    )


def test_add_step_stores_time_outs_as_not_done_and_final_observations():
    buf = ReplayBuffer(10, 2, 3, 4, (), discrete=True)
    buf.add_step(handmade_step())
    assert buf.data["done"][:4].tolist() == [0.0, 1.0, 0.0, 0.0]  # the time-out is not done
    # finished envs bootstrap from their episode's last observation, not the reset one
    assert buf.data["next_obs"][:4, 0, 0].tolist() == [2.0, 9.0, 9.0, 2.0]
    assert buf.data["next_state"][:4, 0].tolist() == [2.0, 9.0, 9.0, 2.0]


def test_env_step_from_a_real_env_uses_the_final_observation_at_time_outs():
    env = make_env("p2", num_envs=3, evader="flee", actions="discrete", max_steps=2)
    team = env.team("pursuer")
    obs, _ = env.reset(seed=0)
    state = env.state()
    buf = ReplayBuffer(20, 3, team.obs_dim, team.state_dim, (), discrete=True)
    for _ in range(2):
        a = env.sample_actions()
        nxt, rew, term, trunc, info = env.step(a)
        step = env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info)
        buf.add_step(step)
        obs, state = nxt, env.state()
    done = term | trunc
    assert bool(trunc.all()) and not bool(term.any())  # 2 steps: every env timed out
    rows = buf.data["next_obs"][3:6]
    assert torch.equal(rows[done], info["final_observation"]["pursuer"][done])
    assert not torch.equal(rows, nxt["pursuer"])  # not the post-reset observations
    assert buf.data["done"][3:6].tolist() == [0.0, 0.0, 0.0]
    assert torch.equal(buf.data["rewards"][3:6], rew[:, team.agents])


def test_replay_warm_up_and_schedule():
    env = make_env("p2", num_envs=2, evader="flee", actions="discrete")
    team = env.team("pursuer")
    rep = Replay(ReplaySettings(batch_size=4, warmup_steps=4, updates_per_step=3), team, seed=0)
    step = env_step(
        team,
        *_one_step(env),
    )
    assert rep.warming_up and list(rep.batches()) == []
    rep.store(step)
    assert rep.warming_up
    rep.store(step)
    assert not rep.warming_up
    batches = list(rep.batches())
    assert len(batches) == 3 and all(b.obs.shape == (4, 3, team.obs_dim) for b in batches)
    a = rep.random_actions(torch.zeros(50, 3, team.obs_dim))
    assert a.dtype == torch.long and 0 <= int(a.min()) and int(a.max()) < team.n_actions


def test_update_every_spaces_the_updates_and_resumes_on_schedule():
    env = make_env("p2", num_envs=2, evader="flee", actions="discrete")
    team = env.team("pursuer")
    settings = ReplaySettings(batch_size=4, warmup_steps=2, updates_per_step=2, update_every=3)
    rep = Replay(settings, team, seed=0)
    step = env_step(team, *_one_step(env))
    due = []
    for _ in range(9):
        rep.store(step)
        due.append(len(list(rep.batches())))
    # learning starts once warm (after step 1); then 2 updates after every 3rd stored step
    assert due == [0, 0, 2, 0, 0, 2, 0, 0, 2]
    twin = Replay(settings, team, seed=5)
    rep.store(step)  # step 10: not due
    twin.load_state_dict(rep.state_dict())
    twin.store(step)
    rep.store(step)
    assert len(list(twin.batches())) == len(list(rep.batches())) == 0
    twin.store(step)
    rep.store(step)
    assert len(list(twin.batches())) == len(list(rep.batches())) == 2  # step 12


def _one_step(env):
    obs, _ = env.reset(seed=0)
    state = env.state()
    a = env.sample_actions()
    nxt, rew, term, trunc, info = env.step(a)
    return obs, state, a, rew, nxt, env.state(), term, trunc, info


def test_rollout_keeps_steps_in_order_with_terminated_and_truncated_apart():
    buf = RolloutBuffer(2, 4, 2, 3, 4, (), discrete=True)
    assert len(buf) == 0 and not buf.full
    step = handmade_step()
    buf.add_step(step)
    assert not buf.full
    buf.add_step(EnvStep(**{**step.__dict__, "rewards": torch.full((4, 2), 7.0)}))
    assert buf.full and len(buf) == 2
    d = buf.data
    assert d["rewards"][:, 0, 0].tolist() == [1.0, 7.0]  # time order
    assert d["terminated"][0].tolist() == [0.0, 1.0, 0.0, 0.0]
    assert d["truncated"][0].tolist() == [0.0, 0.0, 1.0, 0.0]
    # finished envs bootstrap from their episode's last observation and state
    assert d["next_obs"][0, :, 0, 0].tolist() == [2.0, 9.0, 9.0, 2.0]
    assert d["next_state"][0, :, 0].tolist() == [2.0, 9.0, 9.0, 2.0]
    with pytest.raises(ValueError, match="full"):
        buf.add_step(step)
    buf.clear()
    assert len(buf) == 0 and not buf.full
    with pytest.raises(ValueError, match="4 envs"):
        buf.add_step(handmade_step(E=3))


def test_rollout_state_dict_round_trip_holds_a_partial_rollout():
    buf = RolloutBuffer(3, 4, 2, 3, 4, (), discrete=True)
    buf.add_step(handmade_step())
    other = RolloutBuffer(3, 4, 2, 3, 4, (), discrete=True)
    other.load_state_dict(buf.state_dict())
    assert len(other) == 1
    for k in RolloutBuffer.FIELDS:
        assert torch.equal(other.data[k][:1], buf.data[k][:1])
    with pytest.raises(ValueError, match="3 steps x 4 envs"):
        RolloutBuffer(5, 4, 2, 3, 4, (), discrete=True).load_state_dict(buf.state_dict())


def test_rollout_from_a_real_env_uses_the_final_observation_at_time_outs():
    env = make_env("p2", num_envs=3, evader="flee", actions="discrete", max_steps=2)
    team = env.team("pursuer")
    obs, _ = env.reset(seed=0)
    state = env.state()
    buf = RolloutBuffer(2, 3, 3, team.obs_dim, team.state_dim, (), discrete=True)
    for _ in range(2):
        a = env.sample_actions()
        nxt, rew, term, trunc, info = env.step(a)
        buf.add_step(env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info))
        obs, state = nxt, env.state()
    assert bool(trunc.all())
    assert torch.equal(buf.data["next_obs"][1], info["final_observation"]["pursuer"])
    assert torch.equal(buf.data["next_state"][1], info["final_state"])
    assert torch.equal(buf.data["next_state"][0], buf.data["state"][1])  # the episode goes on
    assert buf.data["truncated"][1].tolist() == [1.0, 1.0, 1.0]
    assert buf.data["terminated"].sum() == 0
