"""PursuitEnv (docs/environment.md): spaces, spawn, episode end, rewards, curriculum.

Poses are placed by hand where a number is asserted: set ``env.pose`` and rebuild the current
observations with ``env._obs = env._observe()``. ``sigma_v=0, sigma_omega=0`` makes the
data-driven model noise-free, so its steps are reproducible to the last bit.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace

import pytest
import torch

from shoal.config import ConfigError, RewardConfig, load_scenario
from shoal.env.core import PursuitEnv
from shoal.env.observations import LocalLayout, global_state
from shoal.env.rewards import boundary_term, compute_rewards
from shoal.make import make_env
from shoal.train.curriculum import STAGE_FIELDS, Curriculum, apply_stage, stages_of

HALF = torch.tensor([2.5, 2.0])  # the 5 m x 4 m pool, centred at the origin
NOISE_FREE = {"sigma_v": 0.0, "sigma_omega": 0.0}


def place(env: PursuitEnv, poses) -> None:
    """Put every robot of every env at ``poses`` [E, N, 3] and rebuild the observations."""
    pose = torch.as_tensor(poses, dtype=torch.float32).reshape(env.num_envs, env.n_agents, 3)
    env.pose = pose.clone()  # never alias another env's tensor
    env._obs = env._observe()


def slow(env: PursuitEnv, n: int) -> torch.Tensor:
    """The slowest, tightest command (0.5 Hz, +30 deg; tail-beat: +dpsi at dd_min) for n robots."""
    index = env.model.hold_index()
    idx = torch.full((env.num_envs, n), index, dtype=torch.long)
    return env.model.grid_action(idx, env.discrete)


# ------------------------------------------------------------------------------------------
# construction and spaces
# ------------------------------------------------------------------------------------------


def test_make_env_defaults_p2():
    env = make_env("p2", num_envs=5)
    assert (env.n_pursuers, env.n_agents, env.num_envs) == (3, 4, 5)
    c = env.cfg
    assert (c.robots.model, c.observation, c.reward.kind, c.actions) == (
        "datadriven",
        "local",
        "p2",
        "continuous",
    )
    assert (c.max_steps, c.dt, c.capture_radius, c.sensing_range) == (120, 0.5, 0.3, 2.5)
    assert (c.robots.evader.speed_factor, c.robots.evader.yaw_factor) == (1.2, 1.33)
    assert c.spawn.min_separation == 2.0
    obs, info = env.reset(seed=0)
    # local: 4 self + 6 evader + (P-1) x (5 + 1 mask); the evader sees all P pursuers
    assert env.obs_dim("pursuer") == LocalLayout(2).dim == 22
    assert env.obs_dim("evader") == LocalLayout(3).dim == 28
    assert obs["pursuer"].shape == (5, 3, env.obs_dim("pursuer"))
    assert obs["evader"].shape == (5, 1, env.obs_dim("evader"))
    assert env.state().shape == (5, env.state_dim) == (5, 16)
    assert info["pose"].shape == (5, 4, 3)
    ctx = env.team("pursuer")
    assert (ctx.n_agents, ctx.obs_dim, ctx.n_slots, ctx.action_shape) == (3, 22, 2, (2,))


def test_make_env_defaults_p1():
    env = make_env("p1", num_envs=2)
    c = env.cfg
    assert (env.n_pursuers, c.robots.model, c.observation, c.reward.kind) == (
        2,
        "tailbeat",
        "global",
        "p1",
    )
    assert (c.max_steps, c.dt, c.robots.evader.speed_factor, c.reward.capture_bonus) == (
        60,
        1.0,
        1.0,
        100.0,
    )
    obs, _ = env.reset(seed=0)
    assert env.obs_dim("pursuer") == env.obs_dim("evader") == 3 + 2 * 2
    assert obs["pursuer"].shape == (2, 2, 7)
    assert obs["evader"].shape == (2, 1, 7)
    assert env.state().shape == (2, 12)


def test_unknown_override_names_the_key_and_the_allowed_ones():
    with pytest.raises(ConfigError) as err:
        make_env("p2", n_pursuer=2)
    msg = str(err.value)
    assert "'n_pursuer'" in msg
    assert "allowed keys" in msg
    for key in ("n_pursuers", "max_steps", "evader_speed_factor", "capture_radius"):
        assert key in msg
    assert "\n" not in msg
    with pytest.raises(ConfigError, match="expected an integer"):
        make_env("p2", n_pursuers="three")
    with pytest.raises(ValueError, match="unknown evader 'nope'"):
        make_env("p2", evader="nope")


def test_overrides_reach_the_env():
    env = make_env("p2", num_envs=3, n_pursuers=5, max_steps=7, sensing_range=1.0)
    obs, _ = env.reset(seed=1)
    assert env.n_pursuers == 5 and env.cfg.max_steps == 7
    assert obs["pursuer"].shape == (3, 5, LocalLayout(4).dim)
    assert env.state().shape == (3, 24)


# ------------------------------------------------------------------------------------------
# seeding and spawn
# ------------------------------------------------------------------------------------------


def rollout(env: PursuitEnv, seed: int, steps: int = 30):
    obs, _ = env.reset(seed=seed)
    poses, rewards = [env.pose.clone()], []
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(env.sample_actions())
        poses.append(info["pose"])
        rewards.append(r)
    return torch.stack(poses), torch.stack(rewards)


@pytest.mark.parametrize("scenario", ["p1", "p2"])
def test_reset_seed_determinism(scenario):
    # p2 has motion noise; the random evader has its own seeded generator
    a = make_env(scenario, num_envs=16, evader="random", max_steps=12)
    b = make_env(scenario, num_envs=16, evader="random", max_steps=12)
    pa, ra = rollout(a, seed=3)
    pb, rb = rollout(b, seed=3)
    assert torch.equal(pa, pb) and torch.equal(ra, rb)
    pa2, _ = rollout(a, seed=3)  # reseeding the same env replays it
    assert torch.equal(pa, pa2)
    pc, _ = rollout(b, seed=4)
    assert not torch.allclose(pa[0], pc[0])  # other spawns
    assert (pa[1:] - pc[1:]).abs().max() > 0.5


def test_spawn_inside_the_pool_away_from_the_walls_over_4096_envs():
    for scenario, seed in (("p2", 0), ("p1", 1)):
        env = make_env(scenario, num_envs=4096)
        env.reset(seed=seed)
        pose = env.pose
        margin = env.cfg.spawn.wall_margin  # 0.4 m
        assert (pose[..., :2].abs() <= HALF - margin + 1e-6).all()
        assert (pose[..., 2].abs() <= math.pi).all()
        # headings and positions are spread over the pool, not constant
        assert pose[..., 2].std() > 1.5 and pose[..., 0].std() > 1.0


@pytest.mark.parametrize("scenario", ["p2", "p1"])
def test_spawn_separation_over_4096_envs(scenario):
    env = make_env(scenario, num_envs=4096)
    env.reset(seed=0)
    P = env.n_pursuers
    d = (env.pose[:, :P, :2] - env.pose[:, P:, :2]).norm(dim=-1)
    assert d.min() >= env.cfg.spawn.min_separation - 1e-6


def test_spawn_separation_holds_where_it_is_feasible():
    # one pursuer always leaves room for a 2 m gap in the 4.2 m x 3.2 m spawn box
    env = make_env("p2", num_envs=4096, n_pursuers=1)
    env.reset(seed=0)
    d = (env.pose[:, 0, :2] - env.pose[:, 1, :2]).norm(dim=-1)
    assert d.min() >= 2.0 - 1e-6
    # auto-resets apply the same rule
    far = make_env("p2", num_envs=512, n_pursuers=1, evader="agent", max_steps=1)
    far.reset(seed=2)
    far.step({"pursuer": far.sample_actions(), "evader": far.sample_actions("evader")})
    assert far.steps.eq(0).all()
    assert (far.pose[:, 0, :2] - far.pose[:, 1, :2]).norm(dim=-1).min() >= 2.0 - 1e-6


# ------------------------------------------------------------------------------------------
# episode end and auto-reset
# ------------------------------------------------------------------------------------------

FAR = [[-2.0, -1.5, 0.0], [-2.0, 1.5, 0.0], [2.0, -1.5, math.pi], [2.0, 1.5, math.pi]]


def test_capture_terminates_and_only_that_env_resets():
    env = make_env("p2", num_envs=2, evader="agent", **NOISE_FREE)
    env.reset(seed=0)
    near = [[0.0, 0.0, 0.0], [-2.0, 1.5, 0.0], [2.0, -1.5, 0.0], [0.1, 0.0, 0.0]]
    place(env, [near, FAR])
    env.steps[:] = torch.tensor([4, 9])
    a = slow(env, 4)
    obs, r, term, trunc, info = env.step({"pursuer": a[:, :3], "evader": a[:, 3:]})
    assert term.tolist() == [True, False]
    assert trunc.tolist() == [False, False]
    assert info["captured"].tolist() == [True, False]
    assert info["steps"].tolist() == [5, 10]
    # env 0 respawned (evader >= 2 m away again, step counter 0); env 1 untouched
    assert env.steps.tolist() == [0, 10]
    assert (env.pose[0, :3, :2] - env.pose[0, 3, :2]).norm(dim=-1).min() >= 2.0
    assert torch.equal(env.pose[1], info["pose"][1])
    assert (info["pose"][0, 0, :2] - info["pose"][0, 3, :2]).norm() < 0.3
    # the finished env's last observation is kept; the returned one is the fresh spawn's
    final = env._observe(info["pose"])
    assert torch.allclose(info["final_observation"]["pursuer"][0], final["pursuer"][0])
    fresh = env._observe()
    assert torch.allclose(obs["pursuer"], fresh["pursuer"])
    assert torch.allclose(obs["evader"], fresh["evader"])
    assert torch.allclose(info["final_state"], global_state(info["pose"]))
    assert torch.allclose(info["final_state"][1], env.state()[1])


def test_truncation_at_max_steps_is_not_termination():
    env = make_env("p2", num_envs=3, evader="agent", max_steps=3, **NOISE_FREE)
    env.reset(seed=0)
    place(env, [FAR] * 3)
    env.steps[:] = torch.tensor([0, 1, 2])  # staggered episodes
    a = slow(env, 4)
    seen = []
    for _ in range(3):
        obs, r, term, trunc, info = env.step({"pursuer": a[:, :3], "evader": a[:, 3:]})
        assert not term.any()
        assert not (term & trunc).any()
        seen.append(trunc.tolist())
    # env k reaches 3 steps after 3 - k calls, then restarts from 0
    assert seen == [[False, False, True], [False, True, False], [True, False, False]]
    assert env.steps.tolist() == [0, 1, 2]


@pytest.mark.parametrize("scenario", ["p1", "p2"])
def test_flags_over_random_play(scenario):
    env = make_env(scenario, num_envs=256, evader="random", max_steps=20)
    env.reset(seed=5)
    ends = 0
    for _ in range(45):
        before = env.steps.clone()
        _, _, term, trunc, info = env.step(env.sample_actions())
        assert not (term & trunc).any()
        assert torch.equal(trunc, (info["steps"] >= 20) & ~term)
        assert torch.equal(term, info["captured"])
        done = term | trunc
        assert torch.equal(env.steps[done], torch.zeros(int(done.sum()), dtype=torch.long))
        assert torch.equal(env.steps[~done], before[~done] + 1)
        ends += int(done.sum())
    assert ends >= 2 * 256  # every env finished at least twice


# ------------------------------------------------------------------------------------------
# rewards
# ------------------------------------------------------------------------------------------


def test_p2_boundary_term_values():
    r = torch.tensor([1.0, 1.5, 1.75, 2.0, 2.2, 3.2])
    pos = torch.stack([r, torch.zeros_like(r)], -1)
    expect = torch.tensor([0.0, 0.0, 0.5, 1.0, math.exp(0.4), 10.0])
    assert torch.allclose(boundary_term(pos), expect, atol=1e-6)


P2_REWARD = RewardConfig("p2", capture_bonus=10.0, alpha=0.15, beta=10.0)
R_C = 0.3  # the capture radius, m


def test_p2_rewards_on_hand_placed_positions():
    # pursuers at |p| = 1.0, 1.75, 2.2 m around an evader at the origin
    pos = torch.tensor([[[1.0, 0.0], [0.0, 1.75], [-2.2, 0.0], [0.0, 0.0]]])
    d = pos[:, :3].norm(dim=-1)
    stay = torch.zeros(1, 4, dtype=torch.bool)  # nobody left the pool
    r = compute_rewards(P2_REWARD, R_C, pos, d, torch.tensor([False]), stay, 3)
    expect = [-0.15, -0.15 * 1.75 - 0.5, -0.15 * 2.2 - math.exp(0.4), 0.15 * 1.0]
    assert torch.allclose(r[0], torch.tensor(expect), atol=1e-5)
    # capture: only the pursuer within R_c gets the bonus in p2
    pos[0, 0] = torch.tensor([0.2, 0.0])
    d = pos[:, :3].norm(dim=-1)
    r = compute_rewards(P2_REWARD, R_C, pos, d, torch.tensor([True]), stay, 3)
    assert r[0, 0].item() == pytest.approx(10 - 0.15 * 0.2, abs=1e-5)
    assert r[0, 1].item() == pytest.approx(expect[1], abs=1e-5)
    assert r[0, 3].item() == pytest.approx(-10 + 0.15 * 0.2, abs=1e-5)
    # the time term: taken from every pursuer, given to the evader, every step
    timed = compute_rewards(
        replace(P2_REWARD, time_penalty=0.25), R_C, pos, d, torch.tensor([True]), stay, 3
    )
    torch.testing.assert_close(timed - r, torch.tensor([[-0.25, -0.25, -0.25, 0.25]]))


def test_p2_nearest_distance_term_is_the_teams():
    # evader at the origin, pursuers 0.5, 1.75 and 2.2 m away, one env per row with a second
    # env mirrored so the nearest pursuer differs per env
    pos = torch.tensor(
        [
            [[0.5, 0.0], [0.0, 1.75], [-2.2, 0.0], [0.0, 0.0]],
            [[0.0, 1.75], [-2.2, 0.0], [0.5, 0.0], [0.0, 0.0]],
        ]
    )
    d = pos[:, :3].norm(dim=-1)
    stay = torch.zeros(2, 4, dtype=torch.bool)
    args = (R_C, pos, d, torch.tensor([False, False]), stay, 3)
    own = compute_rewards(P2_REWARD, *args)
    near = compute_rewards(replace(P2_REWARD, distance_term="nearest"), *args)
    # every pursuer's distance term becomes -0.15 * 0.5; boundary terms and the evader stay
    diff = torch.tensor([[0.0, 0.15 * 1.25, 0.15 * 1.7, 0.0], [0.15 * 1.25, 0.15 * 1.7, 0.0, 0.0]])
    torch.testing.assert_close(near - own, diff)
    with pytest.raises(ValueError, match="distance_term"):
        compute_rewards(replace(P2_REWARD, distance_term="mean"), *args)


def test_the_reward_record_is_the_scenarios():
    c = load_scenario("p2", {"alpha": 0.2, "beta": 3.0, "capture_radius": 0.5})
    env = PursuitEnv(c, num_envs=1)
    assert env.task.reward is env.cfg.reward
    assert (env.cfg.reward.kind, env.cfg.reward.alpha, env.cfg.reward.beta) == ("p2", 0.2, 3.0)
    # every field of the record can be set by its flat key (none left at its default) and
    # the flat keys give the same record as the group
    flat = {
        "reward": "p1", "capture_bonus": 7.0, "capture_bonus_shared": True, "alpha": 0.3,
        "beta": 2.0, "area_soft_radius": 1.2, "area_radius": 1.9, "boundary_weight": 0.4,
        "time_penalty": 0.1, "distance_term": "nearest",
    }  # fmt: skip
    got = load_scenario("p2", flat).reward
    assert all(getattr(got, f.name) != getattr(RewardConfig(), f.name) for f in fields(got))
    grouped = {"kind": "p1", **{k: v for k, v in flat.items() if k != "reward"}}
    assert load_scenario("p2", {"reward": grouped}).reward == got


def test_capture_is_exactly_a_pursuer_within_the_capture_radius():
    # one env per gap between pursuer 0 and the evader; the others far away. After one step
    # an episode terminates exactly where the nearest pursuer is within R_c = 0.3 m
    gaps = [0.1, 0.25, 0.4, 0.5, 0.6, 0.8, 1.2, 2.0]
    env = make_env("p2", num_envs=len(gaps), evader="agent", **NOISE_FREE)
    env.reset(seed=0)
    place(
        env,
        [[[-0.5 - g, 0.0, 0.0], [1.5, 1.2, 0.0], [1.5, -1.2, 0.0], [-0.5, 0.0, 0.0]] for g in gaps],
    )
    a = slow(env, 4)
    _, _, term, trunc, info = env.step({"pursuer": a[:, :3], "evader": a[:, 3:]})
    p = info["pose"][:, :, :2]
    d = (p[:, :3] - p[:, 3:]).norm(dim=-1).amin(1)  # [E] nearest pursuer, m
    assert torch.equal(term, d <= 0.3) and not trunc.any()
    assert term.any() and (~term).any()
    assert ((d > 0.3) & (d <= 0.6)).any()  # a near miss: a wider radius would capture it


def test_p2_rewards_through_step():
    env = make_env("p2", num_envs=1, evader="agent", **NOISE_FREE)
    env.reset(seed=0)
    place(env, [[[0.0, 0.0, 0.0], [1.75, 0.0, 0.0], [0.0, -1.9, 0.0], [0.1, 0.0, 0.0]]])
    a = slow(env, 4)
    _, r, term, _, info = env.step({"pursuer": a[:, :3], "evader": a[:, 3:]})
    assert bool(term[0])
    p = info["pose"][0, :, :2]
    d = (p[:3] - p[3]).norm(dim=-1)
    sub = boundary_term(p)
    expect = torch.stack(
        [10 * (d[0] <= 0.3) - 0.15 * d[0] - sub[0], -0.15 * d[1] - sub[1], -0.15 * d[2] - sub[2]]
    )
    assert torch.allclose(r[0, :3], expect, atol=1e-5)
    assert r[0, 0] > 9.9 and r[0, 1] < -0.2 and r[0, 2] < -0.9
    assert r[0, 3].item() == pytest.approx(-10 + 0.15 * d.min().item() - sub[3].item(), abs=1e-5)
    # the scenario's distance_term reaches the rewards: the team's nearest distance for all
    env = make_env("p2", num_envs=1, evader="agent", distance_term="nearest", **NOISE_FREE)
    env.reset(seed=0)
    place(env, [[[0.0, 0.0, 0.0], [1.75, 0.0, 0.0], [0.0, -1.9, 0.0], [0.1, 0.0, 0.0]]])
    _, r2, _, _, info2 = env.step({"pursuer": a[:, :3], "evader": a[:, 3:]})
    torch.testing.assert_close(info2["pose"], info["pose"])
    torch.testing.assert_close(r2[0, 1:3], -0.15 * d.min() - sub[1:3])


def test_p1_rewards_leaving_the_pool_and_capture():
    env = make_env("p1", num_envs=2, evader="agent")
    env.reset(seed=0)
    # env 0: pursuer 0 at the +x wall swims out at full step; evader far, backing off slowly.
    # env 1: the evader swims into pursuer 0 (capture); pursuer 1 far away.
    place(
        env,
        [
            [[2.4, 0.0, 0.0], [0.0, -1.0, math.pi / 2], [-2.0, 0.0, math.pi]],
            [[0.0, 0.0, 0.0], [-2.0, -1.5, 0.0], [0.3, 0.0, math.pi]],
        ],
    )
    a_p = torch.tensor([[[0.0, 1.0], [0.0, -1.0]], [[0.0, -1.0], [0.0, -1.0]]])
    a_e = torch.tensor([[[0.0, -1.0]], [[0.0, -1.0]]])
    _, r, term, _, info = env.step({"pursuer": a_p, "evader": a_e})
    pose = info["pose"]
    # env 0: 2.4 + 0.578 m -> clamped to the wall at 2.5 m, flagged as leaving
    assert pose[0, 0, 0].item() == pytest.approx(2.5)
    assert info["left_pool"][0].tolist() == [True, False, False]
    assert pose[0, 1, 1].item() == pytest.approx(-0.85, abs=1e-6)  # dd_min 0.15 m
    assert pose[0, 2, 0].item() == pytest.approx(-2.2, abs=1e-6)  # evader dd_min 0.20 m
    d0 = 2.5 + 2.2
    d1 = math.hypot(2.2, 0.85)
    assert r[0, 0].item() == pytest.approx(-0.1 * d0 - 10, abs=1e-5)
    assert r[0, 1].item() == pytest.approx(-0.1 * d1, abs=1e-5)
    assert r[0, 2].item() == pytest.approx(0.1 * d1, abs=1e-5)
    # env 1: pursuer at (0.15, 0), evader at (0.1, 0): +100 to every pursuer (shared)
    assert term.tolist() == [False, True]
    d = math.hypot(-1.85 - 0.1, 1.5)
    assert r[1, 0].item() == pytest.approx(100 - 0.1 * 0.05, abs=1e-4)
    assert r[1, 1].item() == pytest.approx(100 - 0.1 * d, abs=1e-4)
    assert r[1, 2].item() == pytest.approx(-100 + 0.1 * 0.05, abs=1e-4)


# ------------------------------------------------------------------------------------------
# physics limits
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("discrete", [False, True])
@pytest.mark.parametrize("scenario", ["p1", "p2"])
def test_nobody_leaves_the_pool_or_outruns_the_model(scenario, discrete):
    env = make_env(
        scenario,
        num_envs=1024,
        evader="agent",
        actions="discrete" if discrete else "continuous",
    )
    env.reset(seed=11)
    limit = env.model.max_step_length(env.limits)  # [N] m
    left = 0
    for _ in range(60 if discrete else 120):
        prev = env.pose.clone()
        a = {"pursuer": env.sample_actions("pursuer"), "evader": env.sample_actions("evader")}
        _, _, _, _, info = env.step(a)
        for p in (info["pose"], env.pose):
            assert (p[..., :2].abs() <= HALF + 1e-6).all()
        moved = (info["pose"][..., :2] - prev[..., :2]).norm(dim=-1)
        assert (moved <= limit + 1e-5).all()
        if env.model.name == "tailbeat":
            turn = torch.remainder(info["pose"][..., 2] - prev[..., 2] + math.pi, 2 * math.pi)
            assert ((turn - math.pi).abs() <= math.pi / 4 + 1e-5).all()
        left += int(info["left_pool"].sum())
    assert left > 0  # random play does push robots into the walls; they are clamped
    if env.model.name == "tailbeat":
        assert limit.tolist() == pytest.approx([0.578, 0.578, 0.578])
    else:
        # fastest command (~0.34 m/s), x1.2 for the evader, plus 5 sigma of noise, over 0.5 s
        assert limit[0].item() == pytest.approx((0.336 + 0.1) * 0.5, abs=0.01)
        assert limit[3].item() == pytest.approx((0.336 * 1.2 + 0.1) * 0.5, abs=0.012)


# ------------------------------------------------------------------------------------------
# observations and state
# ------------------------------------------------------------------------------------------


def test_local_observation_masks_teammates_beyond_sensing_range():
    env = make_env("p2", num_envs=1)
    env.reset(seed=0)
    # p0 -- 2.2 m -- p1 -- 2.2 m -- p2: p0 and p2 are 4.4 m apart (> R_s = 2.5 m)
    place(env, [[[-2.2, 0.0, 0.0], [0.0, 0.0, math.pi / 2], [2.2, 0.0, math.pi], [0.0, 1.5, 0.0]]])
    obs = env.observations()["pursuer"][0]
    s, t, slots, mask = LocalLayout(2).split(obs)
    assert mask.tolist() == [[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    assert torch.allclose(slots[0, 0], torch.tensor([2.2, 0.0, 2.2, 0.0, 1.0]), atol=1e-6)
    assert torch.equal(slots[0, 1], torch.zeros(5))  # masked slots are zeros
    assert torch.equal(slots[2, 0], torch.zeros(5))
    # p1 heads +y, so p0 (2.2 m in -x) lies to its left: robot frame (0, +2.2)
    assert torch.allclose(slots[1, 0, :3], torch.tensor([0.0, 2.2, 2.2]), atol=1e-6)
    # self block and the always-visible evader
    assert torch.allclose(s[0], torch.tensor([-2.2, 0.0, 1.0, 0.0]))
    d = math.hypot(2.2, 1.5)
    assert torch.allclose(t[0], torch.tensor([2.2, 1.5, d, 1.0, 0.0, 1.0]), atol=1e-6)
    assert t[:, 5].tolist() == [1.0, 1.0, 1.0]
    # the evader sees every pursuer; its target is the nearest one (p1, 1.5 m)
    ev = env.observations()["evader"][0, 0]
    es, et, eslots, emask = LocalLayout(3).split(ev)
    assert emask.tolist() == [1.0, 1.0, 1.0]
    assert et[2].item() == pytest.approx(1.5)


def test_mask_evader_hides_it_beyond_sensing_range():
    env = make_env("p2", num_envs=1, mask_evader=True)
    env.reset(seed=0)
    place(env, [[[-2.2, -1.5, 0.0], [0.0, 0.0, 0.0], [2.0, 1.0, 0.0], [0.5, 1.5, 0.0]]])
    t = LocalLayout(2).split(env.observations()["pursuer"][0])[1]
    assert t[:, 5].tolist() == [0.0, 1.0, 1.0]  # p0 is 4.0 m away, the others 1.6 m
    assert torch.equal(t[0], torch.zeros(6))


def test_global_observation_layout_p1():
    env = make_env("p1", num_envs=1)
    env.reset(seed=0)
    place(env, [[[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [0.0, 2.0, -math.pi]]])
    obs = env.observations()
    # s_i = [x, y, psi, d_i(others in agent order), bearing_i(others) in i's frame]
    p0 = [0.0, 0.0, 0.0, 1.0, 2.0, 0.0, math.pi / 2]
    b12 = math.atan2(2.0, -1.0) - math.pi / 2
    p1 = [1.0, 0.0, math.pi / 2, 1.0, math.sqrt(5), math.pi / 2, b12]
    be1 = math.atan2(-2.0, 1.0) + math.pi  # atan2(dy, dx) - psi, already in [-pi, pi)
    ev = [0.0, 2.0, -math.pi, 2.0, math.sqrt(5), math.pi / 2, be1]
    assert torch.allclose(obs["pursuer"][0, 0], torch.tensor(p0), atol=1e-5)
    assert torch.allclose(obs["pursuer"][0, 1], torch.tensor(p1), atol=1e-5)
    assert torch.allclose(obs["evader"][0, 0], torch.tensor(ev), atol=1e-5)


def test_state_layout():
    env = make_env("p2", num_envs=2)
    env.reset(seed=0)
    pose = torch.tensor([[0.5, -0.5, math.pi / 2]]).expand(2, 4, 3)
    place(env, pose)
    s = env.state()
    assert s.shape == (2, 16)
    assert torch.allclose(s[0, :4], torch.tensor([0.5, -0.5, 0.0, 1.0]), atol=1e-6)
    assert torch.allclose(s.reshape(2, 4, 4), s[0, :4].expand(2, 4, 4))


# ------------------------------------------------------------------------------------------
# curriculum
# ------------------------------------------------------------------------------------------


def test_apply_stage_sets_task_and_limits():
    env = make_env("p2", num_envs=1)
    stages = stages_of(env.base_cfg)  # the YAML's stages, easy to hard, then the full task
    assert stages[0].name == "wide-net" and stages[-1].name == "full"
    apply_stage(env, 0)
    c = env.cfg
    assert (c.capture_radius, c.robots.evader.speed_factor, c.robots.evader.yaw_factor) == (
        0.6,
        0.6,
        1.0,
    )
    assert c.spawn.min_separation == 1.0
    assert env.limits.speed_factor.tolist() == pytest.approx([1.0, 1.0, 1.0, 0.6])
    assert env.limits.yaw_factor.tolist() == pytest.approx([1.0, 1.0, 1.0, 1.0])
    for k, st in enumerate(stages):
        apply_stage(env, k)
        for f in STAGE_FIELDS:
            want = getattr(st, f) if getattr(st, f) is not None else env.base_cfg.value(f)
            assert env.cfg.value(f) == want, (st.name, f)
    apply_stage(env, -1)  # the full task: the scenario's own values again
    c = env.cfg
    assert (c.capture_radius, c.robots.evader.speed_factor, c.robots.evader.yaw_factor) == (
        0.3,
        1.2,
        1.33,
    )
    assert env.limits.speed_factor.tolist() == pytest.approx([1.0, 1.0, 1.0, 1.2])
    with pytest.raises(ValueError, match="out of range"):
        apply_stage(env, len(stages))
    staged = make_env("p2", evader="agent", **NOISE_FREE)
    apply_stage(staged, 0)
    assert staged.cfg.capture_radius == 0.6
    # the wider capture radius counts at once: 0.5 m apart is a capture in stage 0
    staged.reset(seed=0)
    place(staged, [[[0.0, 0.0, 0.0], [-2.0, 1.5, 0.0], [2.0, -1.5, 0.0], [0.5, 0.0, 0.0]]])
    a = slow(staged, 4)
    _, _, term, _, _ = staged.step({"pursuer": a[:, :3], "evader": a[:, 3:]})
    assert bool(term[0])


def test_curriculum_advances_on_rolling_success_and_round_trips():
    cfg = load_scenario("p2")
    n = len(stages_of(cfg))
    assert n >= 3
    cur = Curriculum(cfg)
    assert (cur.stage, cur.name, cur.threshold, cur.window) == (0, "wide-net", 0.8, 200)
    assert not cur.record([1.0] * 199)  # window not full yet
    assert cur.record([1.0])
    assert (cur.stage, len(cur.history)) == (1, 0)
    assert not cur.record([1.0] * 150 + [0.0] * 50)  # 0.75 < 0.8
    assert not cur.record([0.0] * 10)
    state = cur.state_dict()
    other = Curriculum(cfg)
    other.load_state_dict(state)
    assert other.state_dict() == state
    assert (other.stage, other.episodes) == (1, 410)
    # both continue identically: 160 more successes lift the last 200 to exactly 0.8
    assert cur.record([1.0] * 160) and other.record([1.0] * 160)
    assert cur.stage == other.stage == 2
    for _ in range(n - 3):
        assert cur.record([1.0] * 200)
    assert cur.final and cur.name == "full" and cur.stage == n - 1
    assert not cur.record([1.0] * 400)  # the full task is the last stage
    assert Curriculum(cfg, enabled=False).final


def test_curriculum_fixed_schedule():
    n = len(stages_of(load_scenario("p2")))
    cfg = load_scenario("p2", {"curriculum.schedule": [10 * (k + 1) for k in range(n - 1)]})
    cur = Curriculum(cfg)
    assert not cur.record([0.0] * 9)
    assert cur.record([0.0]) and cur.stage == 1
    assert not cur.record([0.0] * 9)
    assert cur.record([0.0]) and cur.stage == min(2, n - 1)
    cur.record([0.0] * 10 * n)
    assert cur.final


# ------------------------------------------------------------------------------------------
# action encodings and batching
# ------------------------------------------------------------------------------------------


def test_discrete_actions_p2_match_the_grid():
    disc = make_env("p2", num_envs=28, evader="agent", actions="discrete", **NOISE_FREE)
    cont = make_env("p2", num_envs=28, evader="agent", **NOISE_FREE)
    assert disc.team("pursuer").n_actions == 28 and disc.team("pursuer").action_shape == ()
    for env in (disc, cont):
        env.reset(seed=0)
        place(env, torch.tensor(FAR).expand(28, 4, 3))
    a = disc.sample_actions()
    assert a.dtype == torch.long and a.shape == (28, 3) and 0 <= a.min() and a.max() < 28
    k = torch.arange(28)[:, None].expand(28, 4)  # env k plays grid point k
    disc.step({"pursuer": k[:, :3], "evader": k[:, 3:]})
    c = cont.model.grid_action(k, False)
    cont.step({"pursuer": c[:, :3], "evader": c[:, 3:]})
    assert torch.allclose(disc.pose, cont.pose, atol=1e-5)
    # grid point (f = 1.0 Hz, b = 0): straight ahead at ~0.336 m/s, x1.2 for the evader
    moved = (disc.pose[17, :, :2] - torch.tensor(FAR)[:, :2]).norm(dim=-1)
    assert moved.tolist() == pytest.approx([0.168, 0.168, 0.168, 0.2016], abs=0.006)


def test_discrete_actions_p1_grid():
    env = make_env("p1", num_envs=15, evader="agent", actions="discrete")
    env.reset(seed=0)
    start = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.5, 0.0]]).expand(15, 3, 3)
    place(env, start)
    k = torch.arange(15)[:, None].expand(15, 3)
    env.step({"pursuer": k[:, :2], "evader": k[:, 2:]})
    moved = (env.pose[..., :2] - start[..., :2]).norm(dim=-1)
    turn = env.pose[..., 2]
    # k = 3 i + j: dpsi = (i/2 - 1) x bound, dd in {dd_min, midpoint, v_max dt}
    assert turn[14, 0].item() == pytest.approx(math.pi / 4)  # min(pi/4, 0.9 rad/s x 1 s)
    assert turn[0, 0].item() == pytest.approx(-math.pi / 4)
    assert turn[7, 0].item() == pytest.approx(0.0)
    assert moved[14].tolist() == pytest.approx([0.578, 0.578, 0.578], abs=1e-5)
    assert moved[12].tolist() == pytest.approx([0.15, 0.15, 0.20], abs=1e-5)
    assert moved[13, 0].item() == pytest.approx((0.15 + 0.578) / 2, abs=1e-5)


@pytest.mark.parametrize("scenario", ["p1", "p2"])
def test_a_batch_of_one_equals_the_first_env_of_a_batch(scenario):
    one = make_env(scenario, num_envs=1, evader="agent", **NOISE_FREE)
    many = make_env(scenario, num_envs=5, evader="agent", **NOISE_FREE)
    one.reset(seed=0)
    many.reset(seed=1)
    place(one, many.pose[:1])
    g = torch.Generator().manual_seed(0)
    N = many.n_agents
    for _ in range(15):
        a = torch.rand(5, N, 2, generator=g) * 2 - 1
        o1, r1, t1, u1, i1 = one.step({"pursuer": a[:1, : N - 1], "evader": a[:1, N - 1 :]})
        o5, r5, t5, u5, i5 = many.step({"pursuer": a[:, : N - 1], "evader": a[:, N - 1 :]})
        assert torch.allclose(i1["pose"][0], i5["pose"][0], atol=1e-6)
        assert torch.allclose(r1[0], r5[0], atol=1e-5)
        assert torch.allclose(o1["pursuer"][0], o5["pursuer"][0], atol=1e-5)
        assert bool(t1[0]) == bool(t5[0]) and bool(u1[0]) == bool(u5[0])
        if bool(t1[0] | u1[0]):
            break


def test_a_masked_reset_restarts_those_envs_only():
    env = make_env("p2", num_envs=3, evader="flee", capture_radius=0.01)
    with pytest.raises(RuntimeError, match="reset"):
        env.reset(mask=torch.ones(3, dtype=torch.bool))
    env.reset(seed=0)
    for _ in range(2):
        obs, *_ = env.step(torch.zeros(3, 3, 2))
    held = {k: v.clone() for k, v in obs.items()}
    pose = env.pose.clone()
    new, info = env.reset(mask=torch.tensor([False, True, False]))
    for k in obs:  # what the last step returned is not rewritten
        assert torch.equal(obs[k], held[k])
        assert torch.equal(new[k][[0, 2]], held[k][[0, 2]])
    assert torch.equal(env.pose[[0, 2]], pose[[0, 2]]) and not torch.equal(env.pose[1], pose[1])
    assert env.steps.tolist() == [2, 0, 2] and torch.equal(info["pose"], env.pose)
    assert torch.equal(new["evader"][1:2], env.task.observe(env.pose[1:2])["evader"])
    assert env.observations() is new
    with pytest.raises(ValueError, match="bool tensor of shape \\(3,\\)"):
        env.reset(mask=torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=1, mask=torch.ones(3, dtype=torch.bool))


def test_a_spawn_that_cannot_meet_the_separation_keeps_the_farthest_candidate():
    # 4 m from all three pursuers is rarely possible in the 5 x 4 m pool: most envs fall back
    env = make_env("p2", num_envs=2048, spawn={"min_separation": 4.0})
    env.reset(seed=0)
    P = env.n_pursuers
    d = (env.pose[:, :P, :2] - env.pose[:, P:, :2]).norm(dim=-1).amin(1)
    # the farthest of 32 candidates is about 2.5 m from its nearest pursuer on average; a
    # candidate chosen by another draw's distances (the old fallback) about 1.3 m
    assert float(d.mean()) > 2.0
