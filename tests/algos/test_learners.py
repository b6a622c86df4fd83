"""Every registered learner on the shared interface: the registry's capability checks, the
time-out bootstrap of its critic target, its own transitions, and its target networks."""

from __future__ import annotations

import pytest
import torch

from shoal.algos.base import ALGORITHMS, algorithm_class, env_step, make_learner
from shoal.algos.buffers import Batch
from shoal.config import ConfigError
from shoal.make import make_env

LEARNERS = sorted(ALGORITHMS)


def learner_and_env(name: str, discrete: bool = True, **params):
    scenario = "p1" if name == "maddpg" else "p2"
    env = make_env(
        scenario, num_envs=8, evader="flee", actions="discrete" if discrete else "continuous"
    )
    team = env.team("pursuer")
    learner = make_learner(name, team, {"warmup_steps": 0, "batch_size": 16, **params}, 0, 8)
    return learner, env, team


def batch_of(env, team, n_steps: int = 3) -> Batch:
    obs, _ = env.reset(seed=1)
    state = env.state()
    rows = []
    for _ in range(n_steps):
        a = env.sample_actions()
        nxt, rew, term, trunc, info = env.step(a)
        rows.append(env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info))
        obs, state = nxt, env.state()
    cat = lambda f: torch.cat([getattr(r, f) for r in rows])  # noqa: E731
    return Batch(
        obs=cat("obs"),
        state=cat("state"),
        actions=cat("actions"),
        rewards=cat("rewards"),
        next_obs=cat("next_obs"),
        next_state=cat("next_state"),
        done=torch.zeros(cat("obs").shape[0]),
    )


@pytest.mark.parametrize("name", LEARNERS)
@pytest.mark.parametrize("discrete", [True, False])
def test_terminated_transitions_do_not_bootstrap_and_truncated_ones_do(name, discrete):
    learner, env, team = learner_and_env(name, discrete)
    b = batch_of(env, team)
    scale = learner.cfg.reward_scale
    term = Batch(**{**b.__dict__, "done": torch.ones_like(b.done)})
    y_term = learner.critic_target(term)
    torch.testing.assert_close(y_term, scale * b.rewards)  # y = c r exactly: no bootstrap
    y_boot = learner.critic_target(b)  # done = 0, as stored for a time-out
    assert (y_boot - scale * b.rewards).abs().min() > 0  # gamma Q'(o') is added everywhere


@pytest.mark.parametrize("name", LEARNERS)
def test_learner_stores_time_outs_as_not_done_with_the_final_observation(name):
    learner, _, _ = learner_and_env(name)
    scenario = "p1" if name == "maddpg" else "p2"
    env = make_env(scenario, num_envs=8, evader="flee", actions="discrete", max_steps=2)
    team = env.team("pursuer")
    obs, _ = env.reset(seed=0)
    state = env.state()
    for _ in range(2):
        a = learner.act(obs["pursuer"], state, explore=True)
        nxt, rew, term, trunc, info = env.step(a)
        learner.process_env_step(
            env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info)
        )
        obs, state = nxt, env.state()
    data = learner.replay.buffer.data
    done = term | trunc
    assert bool(done.all())
    assert torch.equal(data["done"][8:16], term.float())  # time-outs are not done
    assert torch.equal(data["next_obs"][8:16], info["final_observation"]["pursuer"])
    assert torch.equal(data["next_state"][8:16], info["final_state"])


@pytest.mark.parametrize("name", LEARNERS)
def test_update_moves_target_networks_by_polyak_averaging(name):
    learner, env, team = learner_and_env(name, tau=0.25)
    b = batch_of(env, team)
    before = [p.detach().clone() for p in learner.target_critic.parameters()]
    learner.learn(b)
    after = list(learner.target_critic.parameters())
    online = list(learner.critic.parameters())
    for t0, t1, s in zip(before, after, online, strict=True):
        torch.testing.assert_close(t1, 0.75 * t0 + 0.25 * s.detach())
    assert any(not torch.equal(t0, t1) for t0, t1 in zip(before, after, strict=True))


@pytest.mark.parametrize("name", LEARNERS)
def test_update_runs_only_after_warm_up(name):
    learner, env, team = learner_and_env(name, warmup_steps=16)
    obs, _ = env.reset(seed=0)
    state = env.state()
    results = []
    for _ in range(3):
        a = learner.act(obs["pursuer"], state, explore=True)
        nxt, rew, term, trunc, info = env.step(a)
        learner.process_env_step(
            env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info)
        )
        results.append(learner.update())
        obs, state = nxt, env.state()
    assert results[0] == {} and results[1] != {} and learner.updates == 2


def test_registry_checks_capabilities_and_names():
    env = make_env("p2", num_envs=2, evader="flee")
    with pytest.raises(ConfigError, match="unknown algorithm 'nope'; choose one of"):
        make_learner("nope", env.team("pursuer"), {}, 0, 2)
    for name in LEARNERS:
        caps = algorithm_class(name).capabilities
        assert caps.discrete or caps.continuous
        assert isinstance(caps.on_policy, bool)
