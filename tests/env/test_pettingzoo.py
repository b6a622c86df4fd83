"""The PettingZoo adapter (docs/environment.md): official API/seed tests plus its own contract."""

from __future__ import annotations

import copy
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo.utils.conversions import parallel_to_aec

with warnings.catch_warnings():  # pettingzoo.test imports its deprecated classic envs
    warnings.simplefilter("ignore", DeprecationWarning)
    from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, state_test

from shoal import viz
from shoal.env.pettingzoo import parallel_env
from shoal.viz import drawing

SCENARIOS = ["p1", "p2"]
MODES = ["flee", "agent"]
N_PURSUERS = {"p1": 2, "p2": 3}
MAX_STEPS = {"p1": 60, "p2": 120}  # configs/p1.yaml, configs/p2.yaml
N_DISCRETE = {"p1": 15, "p2": 28}  # tailbeat, datadriven grids


def names(scenario: str, evader: str) -> list[str]:
    agents = [f"pursuer_{i}" for i in range(N_PURSUERS[scenario])]
    return agents + (["evader_0"] if evader == "agent" else [])


def run_episode(env, seed: int, action_seed: int = 0):
    """Reset with ``seed`` and play seeded random actions to the end; returns the step tuples."""
    obs, infos = env.reset(seed=seed)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(action_seed + i)
    out = [(obs, infos)]
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        out.append(env.step(actions))
    return out


@pytest.mark.parametrize("evader", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_parallel_api(scenario, evader):
    # defaults (full max_steps): two whole episodes fit in the 1000 cycles
    env = parallel_env(scenario, evader=evader)
    parallel_api_test(env, num_cycles=1000)
    assert env.possible_agents == names(scenario, evader)


@pytest.mark.parametrize("evader", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_parallel_seed(scenario, evader):
    parallel_seed_test(lambda: parallel_env(scenario, evader=evader, max_steps=40))


@pytest.mark.filterwarnings("ignore:Agents have different observation space sizes")
@pytest.mark.filterwarnings("ignore:Observations are different shapes")
@pytest.mark.parametrize("evader", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_aec_conversion_and_state(scenario, evader):
    # the AEC api_test also checks that every observation lies in its observation space
    api_test(parallel_to_aec(parallel_env(scenario, evader=evader, max_steps=40)), num_cycles=100)
    state_test(
        parallel_to_aec(parallel_env(scenario, evader=evader, max_steps=40)),
        parallel_env(scenario, evader=evader, max_steps=40),
    )


@pytest.mark.parametrize("evader", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_whole_episode_reproducible(scenario, evader):
    # parallel_seed_test stops after one step; compare whole episodes here
    kw = dict(evader=evader, max_steps=40)
    a = run_episode(parallel_env(scenario, **kw), seed=7)
    b = run_episode(parallel_env(scenario, **kw), seed=7)
    assert len(a) == len(b) > 1
    for ta, tb in zip(a, b, strict=True):
        for da, db in zip(ta, tb, strict=True):
            assert da.keys() == db.keys()
            for k in da:
                if isinstance(da[k], dict):
                    for key in da[k]:
                        np.testing.assert_array_equal(da[k][key], db[k][key])
                else:
                    np.testing.assert_array_equal(da[k], db[k])
    c = run_episode(parallel_env(scenario, **kw), seed=8)
    assert not np.array_equal(a[0][0]["pursuer_0"], c[0][0]["pursuer_0"])
    # the same env reset with the same seed replays the episode
    env = parallel_env(scenario, **kw)
    run_episode(env, seed=3)
    first = run_episode(env, seed=7)
    np.testing.assert_array_equal(first[-1][0]["pursuer_0"], a[-1][0]["pursuer_0"])


def test_constructor_seed_used_on_first_reset():
    o1, _ = parallel_env("p2", seed=5).reset()
    o2, _ = parallel_env("p2").reset(seed=5)
    o3, _ = parallel_env("p2", seed=6).reset()
    np.testing.assert_array_equal(o1["pursuer_0"], o2["pursuer_0"])
    assert not np.array_equal(o1["pursuer_0"], o3["pursuer_0"])


@pytest.mark.parametrize("evader", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_agents_spaces_and_infos(scenario, evader):
    env = parallel_env(scenario, evader=evader)
    expected = names(scenario, evader)
    assert env.possible_agents == expected
    assert env.metadata["name"] == "shoal_pursuit_v1"
    assert env.metadata["is_parallelizable"] is True
    assert env.max_num_agents == len(expected)
    obs, infos = env.reset(seed=0)
    assert env.agents == expected and env.num_agents == len(expected)
    for a in expected:
        team = "evader" if a == "evader_0" else "pursuer"
        osp, asp = env.observation_space(a), env.action_space(a)
        assert osp is env.observation_space(a) and asp is env.action_space(a)
        assert isinstance(osp, spaces.Box) and osp.dtype == np.float32
        assert osp.shape == (env.core.obs_dim(team),)
        assert isinstance(asp, spaces.Box) and asp.shape == (2,) and asp.dtype == np.float32
        assert np.all(asp.low == -1) and np.all(asp.high == 1)
        assert obs[a].dtype == np.float32 and obs[a] in osp
        # reset infos share no key with step infos (see test_outcome_survives_reset_merge)
        assert set(infos[a]) == {"spawn_pose"} and infos[a]["spawn_pose"].shape == (3,)
    state = env.state()
    assert state.dtype == np.float32 and state.shape == (4 * (N_PURSUERS[scenario] + 1),)
    assert state in env.state_space
    assert env.render() is None  # no render_mode

    obs, rew, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    for d in (obs, rew, term, trunc, infos):
        assert set(d) == set(expected)
    for a in expected:
        assert isinstance(rew[a], float) and np.isfinite(rew[a])
        assert isinstance(term[a], bool) and isinstance(trunc[a], bool)
        assert {"pose", "captured", "left_pool", "steps"} <= set(infos[a])
        assert ("episode_captured" in infos[a]) == (term[a] or trunc[a])
        assert infos[a]["pose"].shape == (3,) and infos[a]["pose"].dtype == np.float32
        assert isinstance(infos[a]["captured"], bool)
        assert obs[a] in env.observation_space(a)
    env.close()


@pytest.mark.parametrize("evader", MODES)
def test_pose_info_matches_global_observation(evader):
    # p1's global observation starts with the robot's own pose: every step, including the last
    # (whose observation must be the pre-auto-reset one), obs[:3] equals info["pose"].
    env = parallel_env("p1", evader=evader, max_steps=30)
    steps = run_episode(env, seed=1)
    _, _, term, trunc, last = steps[-1]
    assert term["pursuer_0"] or (trunc["pursuer_0"] and len(steps) == 31)
    for obs, *_, infos in steps:
        assert obs.keys() == infos.keys()
        for a in obs:
            pose = infos[a].get("pose", infos[a].get("spawn_pose"))  # a reset: spawn_pose
            np.testing.assert_allclose(obs[a][:3], pose, atol=1e-6)
    # state() after the end is the last state, not the auto-reset one
    rows = env.state().reshape(-1, 4)
    for i, a in enumerate(last):
        x, y, psi = last[a]["pose"]
        np.testing.assert_allclose(rows[i], [x, y, np.cos(psi), np.sin(psi)], atol=1e-6)
    assert env.state() in env.state_space


@pytest.mark.parametrize("evader", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_full_episode_defaults_ends(scenario, evader):
    env = parallel_env(scenario, evader=evader)
    env.reset(seed=11)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(i)
    n = 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step(
            {a: env.action_space(a).sample() for a in env.agents}
        )
        n += 1
        assert n <= MAX_STEPS[scenario]
        for a in obs:
            assert obs[a] in env.observation_space(a)
    assert env.agents == []
    t, tr = term["pursuer_0"], trunc["pursuer_0"]
    assert t != tr  # exactly one of the two
    assert all(v == t for v in term.values()) and all(v == tr for v in trunc.values())
    captured = infos["pursuer_0"]["captured"]
    assert captured == t
    if tr:
        assert n == MAX_STEPS[scenario]
    assert infos["pursuer_0"]["steps"] == n
    for a in infos:  # the outcome, under keys no reset info uses
        assert infos[a]["episode_captured"] == t and infos[a]["episode_steps"] == n
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_capture_terminates():
    # a huge capture radius captures on the first step
    env = parallel_env("p2", capture_radius=10.0)
    env.reset(seed=0)
    _, rew, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert all(term.values()) and not any(trunc.values())
    assert infos["pursuer_0"]["captured"] is True
    assert infos["pursuer_0"]["TimeLimit.truncated"] is False  # a capture is a true end
    assert env.agents == []
    assert rew["pursuer_0"] > 0  # p2 capture reward (+10) dominates


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_truncation_at_max_steps(scenario):
    # spawns are ~2 m apart, robots move < 0.6 m per step: a 1 cm capture radius is not reached
    env = parallel_env(scenario, evader="agent", max_steps=3, capture_radius=0.01)
    env.reset(seed=0)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(i)
    for k in range(3):
        assert env.agents == names(scenario, "agent")
        _, _, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert not any(term.values())
        assert all(trunc.values()) == (k == 2)
        assert infos["evader_0"]["steps"] == k + 1
        assert ("TimeLimit.truncated" in infos["pursuer_0"]) == (k == 2)  # the final step only
    assert env.agents == []
    assert infos["pursuer_0"]["captured"] is False
    assert all(i["TimeLimit.truncated"] is True for i in infos.values())  # SB3 bootstraps it


@pytest.mark.parametrize("evader", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_discrete_actions(scenario, evader):
    env = parallel_env(scenario, evader=evader, actions="discrete", max_steps=40)
    for a in env.possible_agents:
        sp = env.action_space(a)
        assert isinstance(sp, spaces.Discrete) and sp.n == N_DISCRETE[scenario]
    parallel_api_test(env, num_cycles=1000)
    env.reset(seed=0)
    env.step({a: np.int64(3) for a in env.agents})  # numpy ints accepted
    env.step(dict.fromkeys(env.agents, 27 if scenario == "p2" else 14))
    with pytest.raises(ValueError, match="pursuer_0"):
        env.step(dict.fromkeys(env.agents, N_DISCRETE[scenario]))
    with pytest.raises(ValueError, match="pursuer_0: discrete action must be one integer"):
        env.step(dict.fromkeys(env.agents, np.inf))


def test_custom_callable_evader():
    calls = []

    def still(obs: torch.Tensor) -> torch.Tensor:
        calls.append(tuple(obs.shape))
        return torch.zeros(obs.shape[0], 1, 2)

    env = parallel_env("p2", evader=still, max_steps=5)
    assert env.possible_agents == ["pursuer_0", "pursuer_1", "pursuer_2"]
    env.reset(seed=0)
    n = 0
    while env.agents:
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
        n += 1
    assert calls == [(1, 1, env.core.obs_dim("evader"))] * n


@pytest.mark.parametrize("evader", ["sampling", "random", "stationary"])
def test_named_scripted_evaders(evader):
    env = parallel_env("p2", evader=evader, max_steps=10)
    assert "evader_0" not in env.possible_agents
    parallel_api_test(env, num_cycles=30)


def test_bad_actions_raise():
    env = parallel_env("p2", evader="agent")
    env.reset(seed=0)
    good = {a: np.zeros(2, np.float32) for a in env.agents}
    with pytest.raises(ValueError, match="evader_0"):
        env.step({a: v for a, v in good.items() if a != "evader_0"})
    with pytest.raises(ValueError, match="pursuer_1"):
        env.step({a: v for a, v in good.items() if a != "pursuer_1"})
    with pytest.raises(ValueError, match="pursuer_7"):
        env.step({**good, "pursuer_7": np.zeros(2)})
    with pytest.raises(ValueError, match="pursuer_2.*shape"):
        env.step({**good, "pursuer_2": np.zeros(3)})
    with pytest.raises(ValueError, match="finite"):
        env.step({**good, "pursuer_0": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="pursuer_0: action must be numbers"):
        env.step({**good, "pursuer_0": np.array(["0.1", "0.2"])})
    with pytest.raises(ValueError, match="pursuer_0: action must be numbers"):
        env.step({**good, "pursuer_0": np.array([0.1, 0.2], dtype=object)})
    env.step(good)  # still usable after rejected steps
    assert env.agents == names("p2", "agent")
    scripted = parallel_env("p2")
    scripted.reset(seed=0)
    with pytest.raises(ValueError, match="evader_0"):
        scripted.step({**{a: np.zeros(2) for a in scripted.agents}, "evader_0": np.zeros(2)})


# -- seeding: seed=None is fresh entropy, explicit seeds replay -------------------------------


def first_obs(env, **kw):
    obs, _ = env.reset(**kw)
    return obs["pursuer_0"]


def test_unseeded_copies_start_apart():
    # Gymnasium / PettingZoo: seed=None draws fresh entropy, so copies of an env (a
    # vectoriser's, or two runs of one script) play different episodes
    a, b = parallel_env("p2", max_steps=5), parallel_env("p2", max_steps=5)
    assert not np.array_equal(first_obs(a), first_obs(b))
    assert a.last_seed is not None and a.last_seed != b.last_seed
    for env in (a, b):  # play to the end with equal actions: the next resets differ too
        while env.agents:
            env.step({ag: np.zeros(2, np.float32) for ag in env.agents})
    assert not np.array_equal(first_obs(a), first_obs(b))
    # the drawn seed replays the episode's start
    np.testing.assert_array_equal(
        first_obs(parallel_env("p2"), seed=a.last_seed),
        run_episode(a, a.last_seed)[0][0]["pursuer_0"],
    )


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_same_seed_twice_same_episode_on_one_env(scenario):
    env = parallel_env(scenario, evader="flee", max_steps=30)
    first = run_episode(env, seed=4)
    run_episode(env, seed=9)  # something else in between
    again = run_episode(env, seed=4)
    assert len(first) == len(again) > 2
    for (o1, *_), (o2, *_) in zip(first, again, strict=True):
        for a in o1:
            np.testing.assert_array_equal(o1[a], o2[a])


def test_constructor_seed_applies_to_the_first_reset_only():
    a, b = parallel_env("p2", seed=5), parallel_env("p2", seed=5)
    first = first_obs(a)
    np.testing.assert_array_equal(first, first_obs(parallel_env("p2"), seed=5))
    second = first_obs(a)  # unseeded again: the streams go on, no replay of seed 5
    assert not np.array_equal(first, second)
    first_obs(b)
    np.testing.assert_array_equal(second, first_obs(b))  # ... deterministically
    assert a.last_seed == 5


# -- the outcome survives the usual wrappers --------------------------------------------------


def captured_on_first_step(env_infos_after_merge):
    for info in env_infos_after_merge:
        assert info["captured"] is True and info["steps"] == 1
        assert info["episode_captured"] is True and info["episode_steps"] == 1


def test_outcome_survives_reset_merge():
    # The merge SuperSuit's MarkovVectorEnv does on an auto-reset: reset infos over the final
    # step's, {**step_info, **reset_info}. Done here by hand so it runs without SuperSuit.
    env = parallel_env("p2", capture_radius=10.0, seed=0)  # captures on the first step
    env.reset()
    *_, term, _, step_infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert all(term.values())
    _, reset_infos = env.reset()
    assert not set().union(*map(set, reset_infos.values())) & set(step_infos["pursuer_0"])
    captured_on_first_step([{**step_infos[a], **reset_infos[a]} for a in step_infos])


def test_supersuit_vector_env_reports_the_capture():
    ss = pytest.importorskip("supersuit")
    env = parallel_env("p2", capture_radius=10.0)
    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(env), 2, num_cpus=0, base_class="gymnasium"
    )
    venv.reset(seed=0)
    _, _, term, trunc, infos = venv.step(np.zeros((venv.num_envs, 2), np.float32))
    assert venv.num_envs == 2 * 3 and term.all() and not trunc.any()
    captured_on_first_step(infos)
    assert all("terminal_observation" in i and "spawn_pose" in i for i in infos)


def test_copies_of_a_seeded_env_draw_distinct_reproducible_streams():
    def copies():
        env = parallel_env("p2", seed=0)
        return env, [copy.deepcopy(env) for _ in range(3)]

    env, made = copies()
    firsts = [first_obs(e) for e in (env, *made)]
    assert len({f.tobytes() for f in firsts}) == 4  # the original and three distinct copies
    np.testing.assert_array_equal(firsts[0], first_obs(parallel_env("p2"), seed=0))
    _, again = copies()  # the same copies on every run
    for f, e in zip(firsts[1:], again, strict=True):
        np.testing.assert_array_equal(f, first_obs(e))
    # a copy of a copy takes a child of the copy's sequence, not a sibling's seed
    grand = copy.deepcopy(again[0])
    assert first_obs(grand).tobytes() not in {f.tobytes() for f in firsts}
    # an explicit seed still decides everything
    np.testing.assert_array_equal(first_obs(made[1], seed=7), first_obs(made[2], seed=7))


def test_supersuit_copies_start_apart_and_a_seeded_vector_env_repeats():
    ss = pytest.importorskip("supersuit")

    def vector_env():
        base = ss.pettingzoo_env_to_vec_env_v1(parallel_env("p2", seed=0))
        return ss.concat_vec_envs_v1(base, 4, num_cpus=0, base_class="gymnasium")

    venv = vector_env()
    obs, _ = venv.reset()
    per_copy = obs.reshape(4, 3, -1)  # [copy, pursuer, D]
    assert len({c.tobytes() for c in per_copy}) == 4
    np.testing.assert_array_equal(vector_env().reset()[0], obs)  # reproducible unseeded
    a, _ = venv.reset(seed=11)
    b, _ = venv.reset(seed=11)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(vector_env().reset(seed=11)[0], a)


# -- rendering ----------------------------------------------------------------------------------


def red_pixels(frame: np.ndarray) -> int:
    """Pixels of the evader's colour (#d62728)."""
    return int((np.abs(frame.astype(int) - [214, 39, 40]).sum(-1) < 30).sum())


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_rgb_array_frames(scenario):
    env = parallel_env(scenario, render_mode="rgb_array", max_steps=4, capture_radius=0.01)
    assert "rgb_array" in env.metadata["render_modes"]
    assert env.metadata["render_fps"] == pytest.approx(1 / env.core.cfg.dt)
    assert env.render() is None  # nothing to draw before the first reset
    env.reset(seed=0)
    frames = [env.render()]
    while env.agents:
        env.step({a: env.action_space(a).sample() for a in env.agents})
        frames.append(env.render())
    assert len(frames) == 5
    for f in frames:
        assert f.dtype == np.uint8 and f.shape == (400, 500, 3)
        assert red_pixels(f) > 20  # the evader is drawn
    assert not np.array_equal(frames[0], frames[1])  # the robots moved
    np.testing.assert_array_equal(env.render(), frames[-1])  # after the end: the final poses
    parallel_api_test(env, num_cycles=20)  # rendering does not change the API


def test_render_frame_is_the_viz_function():
    assert viz.render_frame is drawing.render_frame
    pose = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 2.0]])
    frame = viz.render_frame(pose, n_pursuers=1)
    assert frame.shape == (400, 500, 3) and red_pixels(frame) > 20
    with pytest.raises(ValueError, match="pose"):
        drawing.FrameRenderer(1, 2, (5.0, 4.0), 0.3)(np.zeros((3, 3)))


def test_render_modes_refused_clearly(monkeypatch):
    with pytest.raises(ValueError, match="render_mode 'ansi'"):
        parallel_env("p2", render_mode="ansi")
    if "human" not in parallel_env("p2").metadata["render_modes"]:
        with pytest.raises(ValueError, match="no display"):
            parallel_env("p2", render_mode="human")
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setenv("MPLBACKEND", "")
    assert drawing.display_available() or not sys.platform.startswith("linux")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    assert not drawing.display_available()
    monkeypatch.delenv("MPLBACKEND")
    monkeypatch.delenv("DISPLAY")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert drawing.display_available() == (sys.platform in ("darwin", "win32"))


def test_the_adapters_load_no_drawing_code_until_a_frame_is_drawn():
    code = (
        "import sys, shoal.env.pettingzoo, shoal.env.vector; "
        "env = shoal.env.pettingzoo.parallel_env('p2', render_mode='rgb_array', seed=0); "
        "env.reset(); before = [m for m in sys.modules if m.startswith('shoal.viz')]; "
        "env.render(); after = [m for m in sys.modules if m.startswith('shoal.viz')]; "
        "print(before == [], 'shoal.viz.drawing' in after)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]


# -- per-component observation bounds ---------------------------------------------------------


def test_observation_bounds_per_component():
    env = parallel_env("p2", evader="agent")  # 3 pursuers, local observations
    sp = env.observation_space("pursuer_0")
    lo, hi = sp.low, sp.high
    diag = np.hypot(5.0, 4.0)
    np.testing.assert_array_equal(hi[:4], [2.5, 2.0, 1.0, 1.0])  # x, y, cos, sin
    np.testing.assert_array_equal(lo[:4], [-2.5, -2.0, -1.0, -1.0])
    np.testing.assert_allclose(hi[4:7], diag, rtol=1e-5)  # evader dx, dy, distance
    assert lo[6] == 0 and lo[4] == -hi[4]
    assert (hi[7], hi[8], hi[9], lo[9]) == (1, 1, 1, 0)  # cos, sin, visible flag
    assert (hi[-2:] == 1).all() and (lo[-2:] == 0).all()  # the two slots' mask
    ev = env.observation_space("evader_0")
    assert ev.shape == (28,) and ev.high[-3:].tolist() == [1, 1, 1]
    g = parallel_env("p1").observation_space("pursuer_0")  # x, y, psi, 2 distances, 2 bearings
    np.testing.assert_allclose(g.high, [2.5, 2.0, np.pi, diag, diag, np.pi, np.pi], rtol=1e-5)
    np.testing.assert_allclose(g.low, [-2.5, -2.0, -np.pi, 0, 0, -np.pi, -np.pi], rtol=1e-5)
    st = env.state_space
    assert st.shape == (16,) and st.high.tolist() == [2.5, 2.0, 1.0, 1.0] * 4
