"""The Gymnasium vector env over one batched core: layout, autoreset, seeding, errors."""

import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics

from shoal.env.vector import PursuitVectorEnv, vector_env
from shoal.make import make_env


def test_layout_is_one_sub_env_per_pursuer_of_the_core():
    v = vector_env("p2", num_envs=5, actions="discrete", seed=3)
    P = v.core.n_pursuers
    assert v.num_envs == 5 * P and v.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, infos = v.reset()
    assert obs.shape == (5 * P, v.core.obs_dim("pursuer")) and obs.dtype == np.float32
    assert v.observation_space.contains(obs) and infos == {}
    core_obs = v.core.observations()["pursuer"]
    assert np.array_equal(obs[2 * P + 1], core_obs[2, 1].numpy())  # sub-env k = (k // P, k % P)
    acts = v.action_space.sample()
    expected = torch.as_tensor(acts).reshape(5, P)
    seen = {}
    step = v.core.step

    def spy(a):
        seen["actions"] = a.clone()
        seen["out"] = step(a)
        return seen["out"]

    v.core.step = spy
    obs, rew, term, trunc, infos = v.step(acts)
    assert torch.equal(seen["actions"], expected)
    _, core_rew, core_term, _, _ = seen["out"]
    assert np.array_equal(rew, core_rew[:, :P].reshape(-1).numpy()) and rew.dtype == np.float32
    assert np.array_equal(term, core_term.repeat_interleave(P).numpy())
    assert infos["captured"].shape == (5 * P,) and infos["_captured"].all()


def test_same_step_autoreset_reports_the_final_observation():
    v = vector_env("p2", num_envs=4, actions="discrete", seed=0, max_steps=6)
    v.reset()
    D, step, seen = v.observation_space.shape[1], v.core.step, {}

    def spy(a):
        seen["out"] = step(a)
        return seen["out"]

    v.core.step = spy
    for _ in range(6):  # max_steps=6: every env ends by the sixth step
        obs, _, term, trunc, infos = v.step(v.action_space.sample())
        if "final_obs" in infos:
            break
    done = term | trunc
    assert done.any() and np.array_equal(infos["_final_obs"], done)
    last = seen["out"][4]["final_observation"]["pursuer"].reshape(-1, D)
    for k in np.flatnonzero(done):
        assert np.array_equal(infos["final_obs"][k], last[k].numpy())
    assert all(infos["final_obs"][k] is None for k in np.flatnonzero(~done))
    # the returned observations are the core's own after its reset: the next episode's first
    assert np.array_equal(obs, v.core.observations()["pursuer"].reshape(-1, D).numpy())
    fi = infos["final_info"]
    assert np.array_equal(fi["episode_captured"][done], term[done])
    assert (fi["episode_steps"][done] >= 1).all() and (fi["episode_steps"][done] <= 6).all()


def test_seeded_resets_repeat_and_gymnasium_wrappers_run():
    a = vector_env("p2", num_envs=3, actions="discrete")
    b = vector_env("p2", num_envs=3, actions="discrete")
    acts = np.arange(a.num_envs) % a.single_action_space.n
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    for _ in range(5):
        oa, ra, *_ = a.step(acts)
        ob, rb, *_ = b.step(acts)
    assert np.array_equal(oa, ob) and np.array_equal(ra, rb)
    c = vector_env("p2", num_envs=3, actions="discrete")
    assert not np.array_equal(c.reset()[0], vector_env("p2", 3, actions="discrete").reset()[0])
    w = RecordEpisodeStatistics(vector_env("p2", num_envs=2, actions="discrete", max_steps=5))
    w.reset(seed=0)
    lengths = []
    for _ in range(5):
        *_, infos = w.step(w.action_space.sample())
        if "episode" in infos:
            lengths += infos["episode"]["l"][infos["_episode"]].tolist()
    assert lengths and all(1 <= n <= 5 for n in lengths)  # every episode ended by step 5


def test_continuous_actions_and_bad_input():
    v = vector_env("p2", num_envs=2, seed=0)
    assert v.single_action_space.shape == (2,)
    v.reset()
    obs, *_ = v.step(np.zeros((6, 2), np.float32))
    assert obs.shape[0] == 6
    with pytest.raises(ValueError, match="shape"):
        v.step(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="finite"):
        v.step(np.full((6, 2), np.nan))
    d = vector_env("p2", num_envs=2, actions="discrete", seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        d.step(np.zeros(6, int))
    d.reset()
    with pytest.raises(ValueError, match="lie in"):
        d.step(np.full(6, 99))
    with pytest.raises(ValueError, match="whole numbers"):
        d.step(np.full(6, 0.5))
    with pytest.raises(ValueError, match="one seed"):
        d.reset(seed=[1, 2, 3, 4, 5, 6])
    with pytest.raises(ValueError, match="2 seeds for 6"):
        d.reset(seed=[1, 1])
    with pytest.raises(ValueError, match="numbers"):
        d.step(np.ones(6, bool))  # not grid index 1
    with pytest.raises(ValueError, match="'bogus'"):
        d.reset(options={"bogus": 1})
    with pytest.raises(ValueError, match="name the evader"):
        vector_env("p2", evader="agent")
    with pytest.raises(ValueError, match="pursuers itself"):
        PursuitVectorEnv(make_env("p2", num_envs=2, pursuers="voronoi"))


def test_a_reset_mask_restarts_only_the_masked_core_envs():
    v = vector_env("p2", num_envs=3, actions="discrete", seed=0, capture_radius=0.01)
    with pytest.raises(RuntimeError, match="before a partial reset"):
        v.reset(options={"reset_mask": np.ones(9, bool)})
    first, _ = v.reset()
    for _ in range(3):
        obs, *_ = v.step(np.full(9, 5))
    held = obs.copy()
    pose = v.core.pose.clone()
    steps = v.core.steps.clone()
    mask = np.zeros(9, bool)
    mask[3:6] = True  # core env 1's three pursuers
    again, infos = v.reset(options={"reset_mask": mask})
    assert infos == {} and again.shape == obs.shape
    assert np.array_equal(again[~mask], held[~mask])  # the others go on untouched
    assert np.array_equal(obs, held)  # the arrays returned before are not rewritten
    assert torch.equal(v.core.pose[[0, 2]], pose[[0, 2]])
    assert not torch.equal(v.core.pose[1], pose[1])  # a new spawn
    assert v.core.steps.tolist() == [int(steps[0]), 0, int(steps[2])]
    fresh = v.core.task.observe(v.core.pose[1:2])["pursuer"].reshape(3, -1).numpy()
    assert np.array_equal(again[3:6], fresh)  # its first observation of the new episode
    nxt, *_ = v.step(np.full(9, 5))  # and stepping goes on from there
    assert v.core.steps.tolist() == [int(steps[0]) + 1, 1, int(steps[2]) + 1]
    with pytest.raises(ValueError, match="core env 0 .*all or none"):
        v.reset(options={"reset_mask": np.eye(1, 9, 0, dtype=bool)[0]})
    with pytest.raises(ValueError, match="bool array of shape \\(9,\\)"):
        v.reset(options={"reset_mask": np.ones(9, int)})
    with pytest.raises(ValueError, match="cannot go with"):
        v.reset(seed=1, options={"reset_mask": mask})
    w = RecordEpisodeStatistics(vector_env("p2", num_envs=2, actions="discrete", seed=0))
    w.reset()
    w.step(np.zeros(6, int))
    w.reset(options={"reset_mask": np.array([True] * 3 + [False] * 3)})
    assert w.episode_lengths.tolist() == [0, 0, 0, 1, 1, 1]  # the wrapper's books agree
