"""Co-training with a live opponent: its data path, its resume, its record and its errors."""

import pytest
import torch
import yaml

from helpers import TINY, params
from shoal.config import ConfigError, deep_merge, load_experiment
from shoal.make import make_env
from shoal.train.finish import finish_run
from shoal.train.live import LIVE_FILE
from shoal.train.runner import Runner, resume_runner

LIVE_RECIPE = {
    "base": "p2_evader",
    "name": "tiny_evader",
    "algo": {
        "name": "mhsa",
        "params": {"hidden": 16, "heads": 2, "warmup_steps": 24, "batch_size": 16},
    },
}


@pytest.fixture
def recipe(tmp_path):
    path = tmp_path / "tiny_evader.yaml"
    path.write_text(yaml.safe_dump(LIVE_RECIPE))
    return str(path)


def live_cfg(recipe, **train):
    return load_experiment(
        None,
        deep_merge(
            TINY,
            {
                "evader": ["flee", "random"],
                "train": {"live_opponent": recipe, "live_share": 0.4, **train},
                "eval": {"episodes": 4, "evaders": ["flee"]},
            },
        ),
    )


def test_live_opponent_stores_exactly_its_own_slots_transitions(tmp_path, recipe):
    runner = Runner(live_cfg(recipe), tmp_path / "run", progress=False)
    live = runner.live
    assert live is not None and runner.env.policies["evader"].names[-1] == "live"
    buf = live.learner.replay.buffer
    seen, env_step = {}, runner.env.step

    def spy(actions):
        seen["out"] = env_step(actions)
        return seen["out"]

    runner.env.step = spy
    P = runner.env.n_pursuers
    expected = 0
    for _ in range(40):
        before = runner.env.policies["evader"].assignment.clone()
        obs = runner.env.observations()["evader"].clone()
        size = len(buf)
        runner.step()
        mine = (before == live.index).nonzero().view(-1)
        expected += mine.numel()
        assert len(buf) == size + mine.numel()
        if mine.numel():  # the rows just written are its slots' observations, in slot order
            rows = (buf.pos - mine.numel() + torch.arange(mine.numel())) % buf.capacity
            assert torch.equal(buf.data["obs"][rows], obs[mine])
            _, rewards, term, _, _ = seen["out"]
            assert torch.equal(buf.data["rewards"][rows], rewards[mine][:, P:])  # the evader's
            assert torch.equal(buf.data["done"][rows], term[mine].float())
    assert live.env_steps == expected > 0
    assert live.learner.updates > 0  # past its warm-up it learns


def test_live_opponent_run_resumes_bitwise_and_writes_its_actor(tmp_path, recipe):
    cfg = live_cfg(recipe)
    full = Runner(cfg, tmp_path / "full", progress=False)
    full.run(max_iterations=60)
    part = Runner(cfg, tmp_path / "part", progress=False)
    part.run(max_iterations=25)
    resumed = resume_runner(tmp_path / "part", progress=False)
    resumed.run(max_iterations=35)
    assert resumed.live.env_steps == full.live.env_steps
    assert resumed.live.learner.updates == full.live.learner.updates > 0
    for net in ("actor", "critic"):
        a = getattr(full.live.learner, net).state_dict()
        b = getattr(resumed.live.learner, net).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), net
    a, b = params(full), params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    results = finish_run(full)
    rec = results["live_opponent"]
    assert rec["env_steps"] == full.live.env_steps and 0.0 <= rec["win_rate"] <= 1.0
    # its actor file plays the evader wherever one is named
    env = make_env("p2", num_envs=3, evader=str(tmp_path / "full" / LIVE_FILE), actions="discrete")
    env.reset(seed=0)
    obs, *_ = env.step(env.sample_actions())
    assert obs["evader"].shape[0] == 3


def test_live_opponent_refuses_what_it_cannot_play(tmp_path, recipe):
    one = load_experiment(
        None, deep_merge(TINY, {"evader": "flee", "train": {"live_opponent": recipe}})
    )
    with pytest.raises(ConfigError, match="inside a pool"):  # one evader, no pool
        Runner(one, tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="trains the pursuer team"):
        Runner(live_cfg("p2_mhsa"), tmp_path / "b", progress=False)
    onpolicy = tmp_path / "mappo_evader.yaml"
    onpolicy.write_text(yaml.safe_dump({"base": "p2_evader_mappo", "name": "m"}))
    with pytest.raises(ConfigError, match="on-policy"):
        Runner(live_cfg(str(onpolicy)), tmp_path / "c", progress=False)
    with pytest.raises(ConfigError, match="nope"):
        Runner(live_cfg(str(tmp_path / "nope.yaml")), tmp_path / "d", progress=False)
    with pytest.raises(ConfigError, match="live_share"):
        live_cfg(recipe, live_share=0)


def test_added_member_is_drawn_and_counted():
    env = make_env("p2", num_envs=64, evader=["flee", "random"], actions="discrete")
    pool = env.policies["evader"]
    pool.prioritize(floor=0.1)
    k = pool.add_member(lambda obs: torch.zeros(obs.shape[0], 1, dtype=torch.long), 0.5, "x")
    assert k == 2 and pool.names == ["flee", "random", "x"]
    assert torch.allclose(pool.base, torch.tensor([0.25, 0.25, 0.5]))
    with pytest.raises(ValueError, match="would reach 1"):
        pool.add_member(lambda obs: obs, 0.5, "y")
    env.reset(seed=0)
    counts = pool.counts()
    assert counts["x"] > counts["flee"] and sum(counts.values()) == 64
    before = pool.probs.clone()
    pool.episode_end(torch.ones(64, dtype=torch.bool), torch.zeros(64, dtype=torch.bool))
    assert pool.games[2] == counts["x"] and not torch.equal(pool.probs, before)
    assert pool.probs[2] == 0.5 and torch.isclose(pool.probs.sum(), torch.tensor(1.0))
