"""Every registered learner on the shared interface: the registry's capability checks, the
time-out bootstrap of its targets, its own transitions (replay or rollout), and its target
networks."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from shoal.algos import base
from shoal.algos.base import ALGORITHMS, EnvStep, algorithm_class, env_step, make_learner
from shoal.algos.buffers import Batch
from shoal.config import ConfigError, load_experiment
from shoal.make import make_env
from shoal.train.runner import Runner, resume_runner

LEARNERS = sorted(ALGORITHMS)
REPLAY = [n for n in LEARNERS if not algorithm_class(n).capabilities.on_policy]
ON_POLICY = [n for n in LEARNERS if algorithm_class(n).capabilities.on_policy]
# learners with soft (Polyak) target updates; QMIX and COMA copy theirs (test_qmix.py, test_coma.py)
POLYAK = [
    n for n in LEARNERS if "tau" in {f.name for f in dataclasses.fields(algorithm_class(n).Config)}
]


def learner_and_env(name: str, discrete: bool = True, **params):
    if not (algorithm_class(name).capabilities.continuous or discrete):
        pytest.skip(f"{name} learns discrete actions only")
    scenario = "p1" if name == "maddpg" else "p2"
    env = make_env(
        scenario, num_envs=8, evader="flee", actions="discrete" if discrete else "continuous"
    )
    team = env.team("pursuer")
    if name in ON_POLICY:
        defaults = {"rollout_steps": 3}
    else:
        defaults = {"warmup_steps": 0, "batch_size": 16}
    learner = make_learner(name, team, {**defaults, **params}, 0, 8)
    return learner, env, team


def scaled_reward(learner, rewards: torch.Tensor) -> torch.Tensor:
    """c r as the learner's targets see it: per agent, or the team's mean (QMIX, COMA)."""
    c = learner.cfg.reward_scale
    if getattr(learner, "shared_reward", False):
        return c * rewards.mean(-1)
    return c * rewards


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


@pytest.mark.parametrize("name", REPLAY)
@pytest.mark.parametrize("discrete", [True, False])
def test_terminated_transitions_do_not_bootstrap_and_truncated_ones_do(name, discrete):
    learner, env, team = learner_and_env(name, discrete)
    b = batch_of(env, team)
    cr = scaled_reward(learner, b.rewards)
    term = Batch(**{**b.__dict__, "done": torch.ones_like(b.done)})
    y_term = learner.critic_target(term)
    torch.testing.assert_close(y_term, cr)  # y = c r exactly: no bootstrap
    y_boot = learner.critic_target(b)  # done = 0, as stored for a time-out
    assert (y_boot - cr).abs().min() > 0  # gamma Q'(o') is added everywhere


@pytest.mark.parametrize("name", REPLAY)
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


@pytest.mark.parametrize("name", POLYAK)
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


@pytest.mark.parametrize("name", REPLAY)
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
    # env is continuous: every learner that lacks continuous actions is refused by the
    # registry with the fix in the message, and every other one is built
    for name in LEARNERS:
        caps = algorithm_class(name).capabilities
        assert caps.discrete or caps.continuous
        if caps.continuous:
            assert make_learner(name, env.team("pursuer"), {}, 0, 2) is not None
        else:
            with pytest.raises(ConfigError, match="discrete actions only"):
                make_learner(name, env.team("pursuer"), {}, 0, 2)
    assert not all(algorithm_class(n).capabilities.continuous for n in LEARNERS)


def run_steps(learner, env, team, n: int, seed: int = 0) -> tuple[list, EnvStep]:
    """n env steps acted by ``learner``, each passed to it and followed by update(); returns
    the update results and the last EnvStep."""
    obs, _ = env.reset(seed=seed)
    state = env.state()
    results = []
    for _ in range(n):
        a = learner.act(obs["pursuer"], state, explore=True)
        nxt, rew, term, trunc, info = env.step(a)
        step = env_step(team, obs, state, a, rew, nxt, env.state(), term, trunc, info)
        learner.process_env_step(step)
        results.append(learner.update())
        obs, state = nxt, env.state()
    return results, step


@pytest.mark.parametrize("name", ON_POLICY)
def test_on_policy_update_waits_for_a_full_rollout_then_learns_and_clears_it(name):
    learner, env, team = learner_and_env(name, rollout_steps=3)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    results, _ = run_steps(learner, env, team, 4)
    assert results[0] == {} and results[1] == {} and results[2] != {} and results[3] == {}
    assert len(learner.rollout) == 1  # cleared after learning, then one more step
    moved = [not torch.equal(b, p) for b, p in zip(before, learner.actor.parameters(), strict=True)]
    assert any(moved) and learner.updates > 0


@pytest.mark.parametrize("name", ON_POLICY)
def test_on_policy_rollout_stores_time_outs_with_the_final_observation(name):
    learner, _, _ = learner_and_env(name, rollout_steps=2)
    env = make_env("p2", num_envs=8, evader="flee", actions="discrete", max_steps=2)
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
    data = learner.rollout.data
    assert bool((term | trunc).all()) and learner.rollout.full
    assert torch.equal(data["terminated"][1], term.float())
    assert torch.equal(data["truncated"][1], trunc.float())  # kept apart from captures
    assert torch.equal(data["next_obs"][1], info["final_observation"]["pursuer"])
    assert torch.equal(data["next_state"][1], info["final_state"])


@pytest.mark.parametrize("name", ON_POLICY)
@pytest.mark.parametrize("discrete", [True, False])
def test_on_policy_targets_drop_captures_and_bootstrap_time_outs_from_the_final_state(
    name, discrete
):
    learner, env, team = learner_and_env(name, discrete, rollout_steps=1)
    b = batch_of(env, team, n_steps=1)
    E = b.obs.shape[0]
    final_state, final_obs = b.next_state + 0.5, b.next_obs + 0.5

    def targets(terminated: bool, final_state=final_state, next_state=b.next_state):
        learner.rollout.clear()
        flag = torch.full((E,), True)
        learner.process_env_step(
            EnvStep(
                obs=b.obs,
                state=b.state,
                actions=b.actions,
                rewards=b.rewards,
                next_obs=b.next_obs,
                next_state=next_state,
                terminated=flag if terminated else ~flag,
                truncated=~flag if terminated else flag,
                final_obs=final_obs,
                final_state=final_state,
            )
        )
        gen = learner.gen.get_state()
        out = learner.targets()[0]  # [E, n]
        learner.gen.set_state(gen)  # a sampled bootstrap action (COMA) draws the same
        return out

    cr = scaled_reward(learner, b.rewards)
    cr = cr[:, None].expand(E, team.n_agents) if cr.dim() == 1 else cr
    torch.testing.assert_close(targets(terminated=True), cr)  # a capture: c r exactly
    y = targets(terminated=False)  # a time-out: c r + gamma V(final state)
    assert (y - cr).abs().min() > 0
    # it reads the episode's final state, not the auto-reset one that follows it
    assert torch.equal(targets(False, next_state=b.next_state + 3.0), y)
    assert not torch.allclose(targets(False, final_state=final_state + 3.0), y)


@pytest.mark.parametrize("name", ["mappo", "coma", "qmix"])
def test_runner_resume_mid_rollout_or_replay_ends_bitwise_equal(tmp_path, name):
    # a checkpoint taken mid-rollout (5-step rollouts, stopped after 23 steps) holds the
    # partial rollout; the resumed run ends with the uninterrupted run's parameters
    data = {"rollout_steps": 5} if name in ON_POLICY else {"warmup_steps": 40, "batch_size": 16}
    cfg = load_experiment(
        f"p2_{name}",
        {
            "scenario_overrides": {"max_steps": 15},
            "train": {"num_envs": 4, "eval_every": 8, "eval_episodes": 4, "time_limit_s": None},
            "algo": {"params": {"hidden": 16, **data}},
        },
    )
    full = Runner(cfg, tmp_path / "full", progress=False)
    full.run(max_iterations=33)
    Runner(cfg, tmp_path / "part", progress=False).run(max_iterations=23)
    resumed = resume_runner(tmp_path / "part", progress=False)
    resumed.run(max_iterations=10)
    a, b = full.learner.state_dict(), resumed.learner.state_dict()
    assert resumed.env_steps == full.env_steps and resumed.learner.updates == full.learner.updates
    assert all(torch.equal(a["actor"][k], b["actor"][k]) for k in a["actor"])


def test_every_learner_meets_the_contract_and_a_broken_one_is_refused(monkeypatch):

    team = make_env("p2", num_envs=2, actions="discrete").team("pursuer")
    for name in base.ALGORITHMS:
        assert isinstance(base.make_learner(name, team, {}, 0, 2), base.Learner), name
    real = base.algorithm_class("mhsa")

    class NoUpdate:  # everything but update()
        Config = real.Config
        capabilities = real.capabilities
        name = "broken"

        def __init__(self, team, cfg, seed, num_envs):
            self.inner = real(team, cfg, seed, num_envs)
            self.actor, self.updates = self.inner.actor, 0
            self.act, self.process_env_step = self.inner.act, self.inner.process_env_step
            self.state_dict, self.load_state_dict = (
                self.inner.state_dict,
                self.inner.load_state_dict,
            )

    monkeypatch.setattr(base, "algorithm_class", lambda name: NoUpdate)
    with pytest.raises(TypeError, match="does not implement the Learner contract"):
        base.make_learner("mhsa", team, {}, 0, 2)
