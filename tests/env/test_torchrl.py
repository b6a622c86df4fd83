"""The native batched TorchRL env (shoal.env.torchrl; skipped without the torchrl extra)."""

from __future__ import annotations

import importlib
import importlib.util
import sys

import pytest
import torch

from shoal.make import make_env

HAS_TORCHRL = importlib.util.find_spec("torchrl") is not None
needs_torchrl = pytest.mark.skipif(not HAS_TORCHRL, reason="the torchrl extra is not installed")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.fixture(scope="module")
def trl():
    if not HAS_TORCHRL:
        pytest.skip("the torchrl extra is not installed")
    return importlib.import_module("shoal.env.torchrl")


@pytest.fixture(scope="module")
def check_env_specs():
    if not HAS_TORCHRL:
        pytest.skip("the torchrl extra is not installed")
    return importlib.import_module("torchrl.envs.utils").check_env_specs


def test_missing_extra_names_the_install(monkeypatch):
    # load the module file afresh while torchrl cannot be imported
    monkeypatch.setitem(sys.modules, "torchrl", None)
    monkeypatch.setitem(sys.modules, "torchrl.envs", None)
    spec = importlib.util.find_spec("shoal.env.torchrl")
    module = importlib.util.module_from_spec(spec)
    with pytest.raises(ImportError, match=r"pip install 'shoal\[torchrl\]'"):
        spec.loader.exec_module(module)


CASES = [
    ("p2", {"evader": "flee"}, ["pursuer"]),
    ("p2", {"evader": "agent"}, ["pursuer", "evader"]),
    ("p2", {"evader": "agent", "pursuers": "voronoi"}, ["evader"]),
    ("p1", {"evader": "agent", "actions": "discrete"}, ["pursuer", "evader"]),
    ("p2", {"evader": "sampling", "actions": "discrete", "mask_evader": True}, ["pursuer"]),
]


@pytest.mark.parametrize("scenario, kw, groups", CASES)
def test_check_env_specs(trl, check_env_specs, scenario, kw, groups):
    env = trl.make_torchrl_env(scenario, num_envs=16, seed=0, max_steps=6, **kw)
    assert env.groups == groups and list(env.group_map) == groups
    assert env.n_agents == sum(env.n_agents_of(g) for g in groups)
    assert env.n_agents == sum(env.core.team(g).n_agents for g in groups)
    with pytest.raises(KeyError, match="this env's groups"):
        env.n_agents_of("nope")
    assert env.batch_size == torch.Size([16])
    check_env_specs(env, break_when_any_done="both")
    td = env.rollout(20, break_when_any_done=False)  # three auto-resets
    assert td.batch_size == torch.Size([16, 20])
    for g in groups:
        n = len(env.group_map[g])
        assert td["next", g, "reward"].shape == (16, 20, n, 1)
        assert td["next", g, "done"].shape == (16, 20, n, 1)
        spec = env.full_observation_spec[g, "observation"]
        assert all(spec.is_in(td["next", g, "observation"][:, k]) for k in range(20))
    assert td["next", "state"].shape == (16, 20, 4 * (env.core.n_pursuers + 1))
    term, trunc = td["next", "terminated"], td["next", "truncated"]
    assert bool(trunc[:, 5].any() | term[:, :6].any()) and not bool((term & trunc).any())
    assert not bool(trunc[:, :5].any())  # a time-out only after max_steps


def test_both_teams_scripted_refused(trl):
    with pytest.raises(ValueError, match="both teams"):
        trl.make_torchrl_env("p2", num_envs=2, evader="flee", pursuers="voronoi")


def test_steps_match_the_core_including_auto_resets(trl):
    # the same seed and actions through the core directly: ("next", ...) is the terminal
    # data of a finished episode, the root of the following step its new first observation
    kw = dict(max_steps=4, capture_radius=1.9)  # spawns are >= 2 m apart
    env = trl.make_torchrl_env("p2", num_envs=64, seed=3, **kw)
    core = make_env("p2", num_envs=64, **kw)
    obs, _ = core.reset(seed=3)
    td = env.reset()
    torch.testing.assert_close(td["pursuer", "observation"], obs["pursuer"])
    gen = torch.Generator().manual_seed(0)
    captures = 0
    for _ in range(10):
        a = torch.rand(64, 3, 2, generator=gen) * 2 - 1
        td["pursuer", "action"] = a
        out, td = env.step_and_maybe_reset(td)
        obs, rew, term, trunc, info = core.step(a)
        final = info.get("final_observation", obs)
        torch.testing.assert_close(out["next", "pursuer", "observation"], final["pursuer"])
        torch.testing.assert_close(out["next", "pursuer", "reward"], rew[:, :3, None])
        torch.testing.assert_close(out["next", "terminated"][:, 0], term)
        torch.testing.assert_close(out["next", "pursuer", "truncated"][:, :, 0].all(1), trunc)
        torch.testing.assert_close(out["next", "state"], info.get("final_state", core.state()))
        torch.testing.assert_close(td["pursuer", "observation"], obs["pursuer"])  # after reset
        assert not bool(td["done"].any())
        captures += int(term.sum())
    assert captures > 0  # both kinds of episode end were exercised


def test_tensors_are_handed_over_without_copies(trl):
    env = trl.make_torchrl_env("p2", num_envs=8, seed=0, evader="agent", max_steps=50)
    td = env.rand_action(env.reset())
    out = env.step(td)["next"]
    core_obs = env.core.observations()
    for g in ("pursuer", "evader"):
        assert out[g, "observation"].data_ptr() == core_obs[g].data_ptr()
    # the two groups' rewards are views of one [E, N] reward tensor
    pr, er = out["pursuer", "reward"], out["evader", "reward"]
    assert pr.untyped_storage().data_ptr() == er.untyped_storage().data_ptr()


def test_partial_reset_of_a_running_env_refused(trl):
    env = trl.make_torchrl_env("p2", num_envs=4, seed=0)
    td = env.rand_action(env.reset())
    env.step(td)
    mask = torch.tensor([[True], [False], [False], [False]])
    with pytest.raises(ValueError, match="env slot 0"):
        env.reset(td.empty().set("_reset", mask))
    env.reset()  # a full reset is always fine


def test_seeding(trl):
    def first(**kw):
        env = trl.make_torchrl_env("p2", num_envs=4, **kw)
        return env, env.reset()["pursuer", "observation"]

    a, oa = first()
    b, ob = first()
    assert not torch.equal(oa, ob)  # unseeded: fresh entropy
    _, o1 = first(seed=11)
    _, o2 = first(seed=11)
    torch.testing.assert_close(o1, o2)
    a.set_seed(11)
    torch.testing.assert_close(a.reset()["pursuer", "observation"], o1)
    assert a.last_seed == 11
    assert not torch.equal(a.reset()["pursuer", "observation"], o1)  # the streams go on


@needs_cuda
@needs_torchrl
def test_cuda(trl, check_env_specs):
    env = trl.make_torchrl_env("p2", num_envs=64, device="cuda", seed=0)
    assert env.device.type == "cuda"
    check_env_specs(env)
