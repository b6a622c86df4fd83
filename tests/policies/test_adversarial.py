"""The shipped learned evader ("adversarial") works wherever an evader is named."""

from dataclasses import replace

import pytest
import torch

from shoal.env.pettingzoo import parallel_env
from shoal.evaluate import run_episodes
from shoal.make import make_env
from shoal.policies import make_pursuers
from shoal.policies.learned import ADVERSARIAL, load_adversarial

pytestmark = pytest.mark.skipif(not ADVERSARIAL.is_file(), reason="no shipped evader weights")


@pytest.mark.parametrize("actions", ["discrete", "continuous"])
@pytest.mark.parametrize("n_pursuers", [1, 3, 5])
def test_adversarial_plays_any_team_size_and_action_encoding(actions, n_pursuers):
    env = make_env("p2", num_envs=64, evader="adversarial", actions=actions, n_pursuers=n_pursuers)
    obs, _ = env.reset(seed=0)
    act = env.policies["evader"](obs["evader"])
    if actions == "discrete":
        assert act.dtype == torch.long and act.shape == (64, 1)
        assert int(act.min()) >= 0 and int(act.max()) < 28
    else:
        assert act.shape == (64, 1, 2) and float(act.abs().max()) <= 1.0
    # it is a policy, not noise: the same observation gives the same action
    assert torch.equal(act, env.policies["evader"](obs["evader"]))
    env.step(env.sample_actions())


def test_adversarial_escapes_pure_pursuit_more_than_a_random_evader():
    def rate(evader):
        return run_episodes(
            lambda n: make_env("p2", num_envs=n, evader=evader),
            lambda env: make_pursuers("pure-pursuit", env.team("pursuer")),
            200,
            seed=0,
            record=False,
            progress=False,
        ).success_rate

    assert rate("adversarial") < rate("random") - 0.2


def test_adversarial_in_pettingzoo_and_clear_errors():
    env = parallel_env("p2", evader="adversarial")
    obs, _ = env.reset(seed=1)
    assert "evader_0" not in env.agents
    env.step({a: env.action_space(a).sample() for a in env.agents})
    p1 = make_env("p1", evader="random")
    with pytest.raises(ValueError, match="observations"):
        load_adversarial(p1.team("evader"))


def test_a_learned_policy_lives_on_its_envs_device():
    """The actor moves to the team's device (CUDA envs here on the meta device, which every
    build has): observations on the device meet weights there, not on the CPU."""
    team = make_env("p2", num_envs=2).team("evader")
    assert team.device == torch.device("cpu")
    on_meta = replace(team, limits=team.limits.to("meta"))
    policy = load_adversarial(on_meta)
    assert {p.device.type for p in policy.actor.parameters()} == {"meta"}
    assert {p.device.type for p in load_adversarial(team).actor.parameters()} == {"cpu"}
