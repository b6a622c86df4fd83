"""The actuation dynamics: a command lag and per-episode domain randomisation (scenario
fields command_lag_s, randomize_speed, randomize_turn, randomize_lag_s)."""

from __future__ import annotations

import math

import pytest
import torch

from shoal.config import ConfigError, load_scenario
from shoal.make import make_env
from shoal.robot.motion import lagged_unicycle, unicycle

NOISE_FREE = {"sigma_v": 0.0, "sigma_omega": 0.0}


def test_lagged_motion_against_a_fine_numerical_integration():
    pose = torch.tensor([[0.3, -0.2, 0.5], [0.0, 0.0, -2.0]])
    v0, w0 = torch.tensor([0.05, 0.2]), torch.tensor([0.4, -0.3])
    v, w = torch.tensor([0.25, 0.1]), torch.tensor([-0.6, 0.9])
    lag, dt = torch.tensor([0.3, 0.05]), 0.5
    got, v1, w1 = lagged_unicycle(pose, v0, w0, v, w, lag, dt, substeps=64)
    # Euler with 20000 sub-steps of v(s), psi(s) from their ODEs: dv = (v - v(s)) / lag
    n = 20000
    h = dt / n
    p, vv, ww = pose.clone().double(), v0.double(), w0.double()
    for _ in range(n):
        p[:, 0] += vv * torch.cos(p[:, 2]) * h
        p[:, 1] += vv * torch.sin(p[:, 2]) * h
        p[:, 2] += ww * h
        vv = vv + (v.double() - vv) / lag.double() * h
        ww = ww + (w.double() - ww) / lag.double() * h
    torch.testing.assert_close(got[:, :2].double(), p[:, :2], atol=2e-4, rtol=0)
    wrapped = torch.remainder(p[:, 2] + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(got[:, 2].double(), wrapped, atol=1e-4, rtol=0)
    torch.testing.assert_close(v1.double(), vv, atol=1e-4, rtol=0)
    torch.testing.assert_close(w1.double(), ww, atol=1e-4, rtol=0)


def test_no_lag_is_the_instant_unicycle():
    pose = torch.tensor([[0.3, -0.2, 0.5]])
    v, w = torch.tensor([0.25]), torch.tensor([-0.6])
    got, v1, w1 = lagged_unicycle(pose, torch.zeros(1), torch.zeros(1), v, w, 0.0, 0.5)
    torch.testing.assert_close(got, unicycle(pose, v, w, 0.5), atol=1e-3, rtol=0)
    assert v1.item() == pytest.approx(0.25) and w1.item() == pytest.approx(-0.6)


def _fast_steps(env, n_steps: int) -> list[float]:
    """Distances (m) pursuer 0 covers in each of n steps of the fastest straight command."""
    env.reset(seed=0)
    idx = env.model.fast_indices[len(env.model.fast_indices) // 2]
    a = env.model.grid_action(torch.full((env.num_envs, env.n_agents), idx), env.discrete)
    out = []
    for _ in range(n_steps):
        before = env.pose[0, 0, :2].clone()
        env.step({"pursuer": a[:, :3], "evader": a[:, 3:]})
        out.append((env.pose[0, 0, :2] - before).norm().item())
    return out


def test_a_lagged_robot_starts_slow_and_settles_to_the_same_speed():
    base = dict(actions="discrete", spawn_min_separation=0.0, **NOISE_FREE)
    instant = _fast_steps(make_env("p2", num_envs=1, evader="agent", **base), 4)
    lagged = _fast_steps(make_env("p2", num_envs=1, evader="agent", command_lag_s=0.5, **base), 4)
    # from rest, step k (0-based) covers dt - lag (e^(-k dt/lag) - e^(-(k+1) dt/lag)) of the
    # instant distance's dt: with lag = dt = 0.5 s, 1 - (e^-k - e^-(k+1))
    for k in range(4):
        ratio = 1 - (math.exp(-k) - math.exp(-(k + 1)))
        assert lagged[k] == pytest.approx(instant[k] * ratio, rel=0.01), k
    assert lagged[0] < lagged[1] < lagged[2]
    # a drawn speed multiplier scales the distance (a range of one value: a fixed draw)
    slow = make_env("p2", num_envs=1, evader="agent", randomize_speed=[0.6, 0.6], **base)
    assert _fast_steps(slow, 1)[0] == pytest.approx(0.6 * instant[0], rel=1e-3)


def test_randomised_robots_draw_per_episode_within_the_ranges_and_resume_bitwise():
    kw = dict(randomize_speed=[0.8, 1.2], randomize_turn=[0.75, 1.25], randomize_lag_s=[0, 0.5])
    env = make_env("p2", num_envs=16, evader="flee", **kw)
    env.reset(seed=3)
    a = env.actuation
    assert (a[..., 0] >= 0.8).all() and (a[..., 0] <= 1.2).all()
    assert (a[..., 1] >= 0.75).all() and (a[..., 1] <= 1.25).all()
    assert (a[..., 2] >= 0).all() and (a[..., 2] <= 0.5).all()
    assert a[..., 0].std() > 0.05 and a[..., 2].std() > 0.05  # robots and envs differ
    first = a.clone()
    env.reset(seed=3)
    assert torch.equal(env.actuation, first)  # a seed repeats its draws
    rand_pursuers = make_env("p2", num_envs=16, evader="flee", **kw)
    pol = rand_pursuers  # the env plays flee; the test drives the pursuers at random
    g = torch.Generator().manual_seed(0)

    def run(e, n):
        acts = []
        for _ in range(n):
            act = torch.rand(e.num_envs, 3, 2, generator=g) * 2 - 1
            acts.append(act)
            e.step(act)
        return acts

    pol.reset(seed=5)
    run(pol, 150)  # past the 120-step episodes: some envs reset and redraw
    assert not torch.equal(pol.actuation, first)
    state = pol.state_dict()
    g_state = g.get_state()
    run(pol, 30)
    after = (pol.pose.clone(), pol.velocity.clone(), pol.actuation.clone())
    again = make_env("p2", num_envs=16, evader="flee", **kw)
    again.load_state_dict(state)
    g.set_state(g_state)
    run(again, 30)
    assert torch.equal(again.pose, after[0]) and torch.equal(again.velocity, after[1])
    assert torch.equal(again.actuation, after[2])


def test_an_auto_reset_starts_its_robots_at_rest_with_fresh_draws():
    kw = dict(randomize_speed=[0.8, 1.2], randomize_turn=[0.75, 1.25], randomize_lag_s=[0.1, 0.5])
    env = make_env("p2", num_envs=4, evader="flee", max_steps=5, **kw)
    env.reset(seed=0)
    first = env.actuation.clone()
    for _ in range(4):
        env.step(torch.ones(4, 3, 2))
    assert env.velocity.abs().amax() > 0.1  # the robots are moving before the episodes end
    _, _, _, trunc, _ = env.step(torch.ones(4, 3, 2))
    assert trunc.all() and (env.steps == 0).all()  # every env ended and reset inside step
    assert torch.equal(env.velocity, torch.zeros_like(env.velocity))  # at rest, as a reset
    assert not torch.equal(env.actuation[..., 0], first[..., 0])  # redrawn per episode
    a = env.actuation
    assert (a[..., 0] >= 0.8).all() and (a[..., 0] <= 1.2).all()
    assert (a[..., 2] >= 0.1).all() and (a[..., 2] <= 0.5).all()


def test_one_teams_actuation_leaves_the_other_as_the_model():
    kw = dict(randomize_speed=[0.5, 0.6], command_lag_s=0.3, actuation_team="pursuer")
    env = make_env("p2", num_envs=8, evader="flee", **kw)
    env.reset(seed=0)
    a = env.actuation
    assert (a[:, :3, 0] <= 0.6).all() and (a[:, :3, 2] == 0.3).all()
    assert torch.equal(a[:, 3], torch.tensor([1.0, 1.0, 0.0]).expand(8, 3))
    # the evader moves exactly as without any actuation setting (same actions, no noise)
    base = dict(actions="discrete", spawn_min_separation=0.0, **NOISE_FREE)
    lagged = make_env("p2", num_envs=1, evader="agent", command_lag_s=0.5,
                      actuation_team="pursuer", **base)  # fmt: skip
    plain = make_env("p2", num_envs=1, evader="agent", **base)
    moved = []
    for e in (lagged, plain):
        e.reset(seed=0)
        idx = e.model.fast_indices[0]
        act = e.model.grid_action(torch.full((1, 4), idx), e.discrete)
        e.step({"pursuer": act[:, :3], "evader": act[:, 3:]})
        moved.append(e.pose[0].clone())
    assert torch.equal(moved[0][3], moved[1][3])  # the evader, bitwise
    assert not torch.allclose(moved[0][0], moved[1][0], atol=1e-3)  # a lagged pursuer


def test_the_default_scenario_draws_nothing_for_the_actuation():
    # no lag, no ranges: the env's random stream is the papers' model's (runs reproduce)
    plain = make_env("p2", num_envs=4, evader="flee")
    plain.reset(seed=1)
    assert not plain.cfg.robots.has_actuation_dynamics
    assert torch.equal(plain.actuation[..., :2], torch.ones(4, 4, 2))


@pytest.mark.parametrize(
    "over, needle",
    [
        ({"randomize_speed": [1.2, 0.8]}, "randomize_speed [1.2, 0.8]"),
        ({"randomize_turn": [0.0, 1.0]}, "randomize_turn"),
        ({"randomize_lag_s": [0.0, 9.0]}, "randomize_lag_s"),
        ({"command_lag_s": -0.1}, "command_lag_s"),
        ({"model": "tailbeat", "command_lag_s": 0.2}, "data-driven robot only"),
    ],
)
def test_bad_actuation_settings_are_refused(over, needle):
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[")):
        load_scenario("p2", over)
