"""Scripted opponents and teams: they solve what they should, and speak every model.

The data-driven model builds its tracker table once per env (seconds), so the p2 envs that
drive tracker-steered policies are built once per module and reused: run_episodes reseeds and
resets every slot of the env it is given, so a reused env plays exactly like a fresh one.
What each policy does: docs/environment.md, "Scripted opponents".
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from shoal.env.core import PursuitEnv
from shoal.evaluate import run_episodes, wilson_interval
from shoal.make import make_env
from shoal.policies import EVADERS, PURSUERS, make_evader, make_pursuers
from shoal.policies.pursuers import _assign, voronoi_targets

POOL = (5.0, 4.0)
COOPERATIVE = ["pronav", "voronoi", "encircle"]


def play(env: PursuitEnv, team: str, episodes: int = 200, seed: int = 0):
    """run_episodes over one reused env of ``episodes`` slots."""
    assert env.num_envs == episodes

    def factory(n: int) -> PursuitEnv:
        assert n == episodes
        return env

    def pursuers(e):
        g = torch.Generator().manual_seed(seed)
        return make_pursuers(team, e.team("pursuer"), generator=g)

    return run_episodes(factory, pursuers, episodes, seed=seed, record=False, progress=False)


@pytest.fixture(scope="module")
def p2_flee() -> PursuitEnv:
    return make_env("p2", num_envs=200, evader="flee")


# ------------------------------------------------------------------------------------------
# scripted teams solve what they should
# ------------------------------------------------------------------------------------------


def test_pure_pursuit_always_catches_a_stationary_evader_p2():
    res = play(make_env("p2", num_envs=200, evader="stationary"), "pure-pursuit")
    assert res.successes == 200
    # 2 m or more at 0.3 m/s-ish closing speed over 0.5 s steps
    assert 8 < res.mean_success_steps < 40


def test_pure_pursuit_always_catches_a_stationary_evader_p1():
    res = play(make_env("p1", num_envs=200, evader="stationary"), "pure-pursuit")
    assert res.successes == 200


def test_cooperative_teams_beat_a_random_team_against_flee(p2_flee):
    base = play(p2_flee, "random")
    assert base.success_rate < 0.05
    for team in COOPERATIVE:
        res = play(p2_flee, team)
        assert res.success_rate >= 0.9, team
        assert res.success_rate - base.success_rate >= 0.8, team
        assert res.success_rate_ci[0] > base.success_rate_ci[1], team  # intervals apart
        assert res.mean_success_steps < 60, team


def test_run_episodes_is_deterministic_and_its_interval_is_wilson(p2_flee):
    a = play(p2_flee, "pure-pursuit", seed=3)
    b = play(p2_flee, "pure-pursuit", seed=3)
    assert a.summary() == b.summary()
    assert a.success_rate == a.successes / 200
    assert a.success_rate_ci == wilson_interval(a.successes, 200)
    assert a.success_rate_ci[0] <= a.success_rate <= a.success_rate_ci[1]


# ------------------------------------------------------------------------------------------
# Voronoi targets and the encirclement assignment, against analytic / reference answers
# ------------------------------------------------------------------------------------------


def test_voronoi_targets_symmetric_square_cell():
    # four pursuers 1 m from the evader on the axes: the cell is the square |x|, |y| <= 0.5
    evader = torch.tensor([[0.0, 0.0]])
    pursuers = torch.tensor([[[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]])
    tgt = voronoi_targets(pursuers, evader, POOL)
    expect = torch.tensor([[[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]]])
    assert torch.allclose(tgt, expect, atol=1e-6)


def test_voronoi_targets_edges_clipped_by_the_walls():
    # batch of three cases, evader at the origin
    evader = torch.zeros(3, 2)
    # a) one pursuer at (1, 1): bisector x + y = 1 runs from (-1, 2) (top wall) to
    #    (2.5, -1.5) (right wall); midpoint (0.75, 0.25)
    # b) two pursuers at (+-1, 0): edges x = +-0.5 from y = -2 to 2; midpoints (+-0.5, 0)
    # c) (1, 0) hides (2, 0): the cell is x <= 0.5, so (2, 0) shares no edge -> at the evader
    a = torch.tensor([[1.0, 1.0], [50.0, 50.0]])  # a far generator bounds nothing
    b = torch.tensor([[1.0, 0.0], [-1.0, 0.0]])
    c = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    tgt = voronoi_targets(torch.stack([a, b, c]), evader, POOL)
    assert torch.allclose(tgt[0, 0], torch.tensor([0.75, 0.25]), atol=1e-5)
    assert torch.allclose(tgt[1], torch.tensor([[0.5, 0.0], [-0.5, 0.0]]), atol=1e-5)
    assert torch.allclose(tgt[2, 0], torch.tensor([0.5, 0.0]), atol=1e-5)
    assert torch.allclose(tgt[2, 1], torch.tensor([0.0, 0.0]), atol=1e-6)


def test_voronoi_targets_off_centre_evader():
    # evader at (1, 0.5), pursuer at (2, 0.5): shared edge x = 1.5 over the full height
    tgt = voronoi_targets(torch.tensor([[[2.0, 0.5]]]), torch.tensor([[1.0, 0.5]]), POOL)
    assert torch.allclose(tgt[0, 0], torch.tensor([1.5, 0.0]), atol=1e-5)


@pytest.mark.parametrize("P", [3, 6, 7])
def test_encircle_assignment_equals_scipy(P):
    g = torch.Generator().manual_seed(P)
    cost = torch.rand(64, P, P, generator=g) * 4
    pick = _assign(cost)
    assert pick.shape == (64, P)
    c = cost.numpy()
    for e in range(64):
        rows, cols = linear_sum_assignment(c[e])
        ref = np.empty(P, dtype=np.int64)
        ref[rows] = cols
        assert pick[e].tolist() == ref.tolist()
        assert sorted(pick[e].tolist()) == list(range(P))  # a permutation


# ------------------------------------------------------------------------------------------
# every scripted policy speaks every model and action encoding
# ------------------------------------------------------------------------------------------


def check_actions(env: PursuitEnv, act: torch.Tensor, n: int, name: str) -> None:
    E = env.num_envs
    assert torch.is_tensor(act), name
    if env.discrete:
        assert act.shape == (E, n), name
        assert not act.is_floating_point(), name
        assert int(act.min()) >= 0 and int(act.max()) < env.model.n_discrete, name
    else:
        assert act.shape == (E, n, 2), name
        assert act.is_floating_point() and torch.isfinite(act).all(), name
        assert act.abs().max() <= 1.0 + 1e-6, name


def exercise_policies(env: PursuitEnv, steps: int = 4) -> None:
    obs, _ = env.reset(seed=7)
    teams = {t: make_pursuers(t, env.team("pursuer"), torch.Generator()) for t in PURSUERS}
    evaders = {e: make_evader(e, env.team("evader"), torch.Generator()) for e in EVADERS}
    for _ in range(steps):
        for name, policy in teams.items():
            check_actions(env, policy(obs["pursuer"]), env.n_pursuers, name)
        for name, policy in evaders.items():
            check_actions(env, policy(obs["evader"]), 1, name)
        obs, *_ = env.step(teams["voronoi"](obs["pursuer"]))  # the env accepts them too


@pytest.mark.parametrize(
    "scenario,actions", [("p1", "continuous"), ("p1", "discrete"), ("p2", "discrete")]
)
def test_scripted_policies_return_valid_actions(scenario, actions):
    exercise_policies(make_env(scenario, num_envs=64, actions=actions))


def test_scripted_policies_return_valid_actions_p2_continuous(p2_flee):
    exercise_policies(p2_flee)


def test_unknown_policy_names_fail_with_the_choices(p2_flee):
    with pytest.raises(ValueError, match="choose one of random, pure-pursuit"):
        make_pursuers("chase", p2_flee.team("pursuer"))
    with pytest.raises(ValueError, match="choose one of stationary, random, flee, sampling"):
        make_evader("hide", p2_flee.team("evader"))


# ------------------------------------------------------------------------------------------
# a callable can play the evader
# ------------------------------------------------------------------------------------------


def straight_ahead(obs: torch.Tensor) -> torch.Tensor:
    """A user's evader for p1 continuous / p2 discrete: full speed, no steering."""
    E = obs.shape[0]
    if obs.shape[-1] == 7:  # p1's global observation (2 pursuers): tail-beat (dpsi 0, dd max)
        return torch.tensor([0.0, 1.0]).expand(E, 1, 2)
    return torch.full((E, 1), 17, dtype=torch.long)  # data-driven grid: f = 1.0 Hz, b = 0


@pytest.mark.parametrize("scenario,actions", [("p1", "continuous"), ("p2", "discrete")])
def test_scripted_pursuers_against_a_callable_evader(scenario, actions):
    calls = []

    def evader(obs):
        calls.append(tuple(obs.shape))
        return straight_ahead(obs)

    kw = dict(actions=actions, evader=evader, sigma_v=0.0, sigma_omega=0.0)
    env = make_env(scenario, num_envs=32, **kw)
    assert env.policies["evader"] is evader and not env.controls_evader
    obs, _ = env.reset(seed=0)
    start = env.pose[:, -1].clone()
    team = make_pursuers("pure-pursuit", env.team("pursuer"))
    _, _, _, _, info = env.step(team(obs["pursuer"]))
    assert calls == [(32, 1, env.obs_dim("evader"))]
    end = info["pose"][:, -1]
    turn = torch.remainder(end[:, 2] - start[:, 2] + torch.pi, 2 * torch.pi) - torch.pi
    assert turn.abs().max() < 0.05  # it did not steer
    moved = (end[:, :2] - start[:, :2]).norm(dim=-1)
    top = 0.578 if scenario == "p1" else 0.5 * 1.2 * 0.336  # m per step
    assert moved.max().item() == pytest.approx(top, rel=0.05)
    # a scripted team plays it to the end of every episode, and catches it mostly
    res = run_episodes(
        lambda n: make_env(scenario, num_envs=n, **kw),
        lambda e: make_pursuers("voronoi", e.team("pursuer")),
        32,
        record=False,
        progress=False,
    )
    assert res.episodes == 32 and res.success_rate >= 0.75
    assert len(calls) > 5


def test_a_scripted_evader_passed_as_a_callable_plays_like_its_name():
    named = make_env("p1", num_envs=64, evader="flee")
    ctx_env = make_env("p1", num_envs=64)
    as_callable = make_env("p1", num_envs=64, evader=make_evader("flee", ctx_env.team("evader")))
    team = lambda e: make_pursuers("pure-pursuit", e.team("pursuer"))  # noqa: E731
    a = run_episodes(lambda n: named, team, 64, record=False, progress=False)
    b = run_episodes(lambda n: as_callable, team, 64, record=False, progress=False)
    assert a.summary() == b.summary()
    assert 0.5 < a.success_rate <= 1.0
