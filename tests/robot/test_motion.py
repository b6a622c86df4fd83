"""Motion models (docs/robot.md): limits, encodings, noise, batching, the shared protocol."""

import math
from types import SimpleNamespace

import pytest
import torch

from shoal.config import load_scenario
from shoal.make import make_env
from shoal.policies.evaders import stationary
from shoal.robot.dynamics import DEFAULT_WEIGHTS, default_forward_model
from shoal.robot.motion import (
    B_GRID_DEG,
    F_GRID_HZ,
    DataDrivenModel,
    ModelChoice,
    TailBeatModel,
    TrackedTailBeatModel,
    build_model,
    wrap_angle,
)
from shoal.robot.spec import Agility, Limits

# P1's figures (docs/robot.md), independent of any scenario's defaults
PURSUER = Agility(omega_max=0.9, dd_min=0.15)
EVADER = Agility(omega_max=1.2, dd_min=0.20, yaw_factor=1.33)
LIMITS = Limits.from_agilities([PURSUER, PURSUER, EVADER])


def random_poses(n_envs, g):
    pose = torch.rand(n_envs, 3, 3, generator=g) * 2 - 1
    pose[..., 2] *= math.pi
    return pose


@pytest.mark.parametrize("dt", [1.0, 0.5])
def test_tailbeat_limits_hold_for_any_action(dt):
    model = TailBeatModel(dt=dt)
    g = torch.Generator().manual_seed(1)
    pose = random_poses(512, g)
    action = torch.randn(512, 3, 2, generator=g) * 5  # far outside [-1, 1]
    new = model.step(pose, action, LIMITS)
    dpsi = torch.remainder(new[..., 2] - pose[..., 2] + math.pi, 2 * math.pi) - math.pi
    dd = (new[..., :2] - pose[..., :2]).norm(dim=-1)
    bound = torch.clamp(LIMITS.omega_max * dt, max=math.pi / 4)
    assert (dpsi.abs() <= bound + 1e-6).all()
    assert (dd >= LIMITS.dd_min - 1e-6).all()
    assert (dd <= 0.578 * dt + 1e-6).all()
    # out-of-range actions are clamped: identical to the clamped action
    torch.testing.assert_close(new, model.step(pose, action.clamp(-1, 1), LIMITS))
    # the evader turns more: pursuer bound 0.9*dt, evader 1.2*dt (both capped at pi/4)
    assert bound[0] == pytest.approx(min(math.pi / 4, 0.9 * dt))
    assert bound[2] == pytest.approx(min(math.pi / 4, 1.2 * dt))


def test_tailbeat_equations_and_discrete_grid():
    model = TailBeatModel(dt=1.0)
    pose = torch.tensor([[[0.0, 0.0, 0.0]] * 3])
    # full left turn, full length
    new = model.step(pose, torch.tensor([[[1.0, 1.0]] * 3]), LIMITS)
    dpsi = math.pi / 4  # min(pi/4, 0.9) = 0.785 for pursuers
    assert new[0, 0, 0] == pytest.approx(0.578 * math.cos(dpsi), abs=1e-6)
    assert new[0, 0, 1] == pytest.approx(0.578 * math.sin(dpsi), abs=1e-6)
    # discrete k = 3*i + j: i over dpsi {-1,-1/2,0,1/2,1}, j over dd {min, mid, max}
    cont = model.discrete_to_continuous(torch.arange(15))
    assert cont[0].tolist() == [-1.0, -1.0]
    assert cont[7].tolist() == [0.0, 0.0]
    assert cont[14].tolist() == [1.0, 1.0]
    straight_min = model.step(pose, torch.full((1, 3), 6), LIMITS)  # i=2, j=0
    assert straight_min[0, 0, 0] == pytest.approx(0.15)
    assert straight_min[0, 2, 0] == pytest.approx(0.20)  # evader's dd_min


def test_datadriven_encodings():
    model = DataDrivenModel()
    f, b = model.discrete_to_command(torch.arange(28))
    for k in range(28):
        assert f[k] == pytest.approx(F_GRID_HZ[k // 7])
        assert b[k] == pytest.approx(B_GRID_DEG[k % 7])
    f, b = model.action_to_command(torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [9, -9]]))
    assert f.tolist() == pytest.approx([0.5, 1.2, 0.85, 1.2])
    assert b.tolist() == pytest.approx([-30.0, 30.0, 0.0, -30.0])
    # a discrete index and the continuous action at the same grid point move alike
    vw_d = model.velocities(torch.tensor([[10]]), Limits.from_agilities([PURSUER]))
    act = model.command_to_action(torch.tensor([[0.8]]), torch.tensor([[0.0]]))
    vw_c = model.velocities(act, Limits.from_agilities([PURSUER]))
    torch.testing.assert_close(vw_d, vw_c, atol=1e-5, rtol=0)
    # the fitted model is close to the measured table at that point (0.217 m/s, 0 rad/s)
    assert vw_d[0, 0, 0] == pytest.approx(0.217, abs=0.02)
    assert vw_d[0, 0, 1] == pytest.approx(0.0, abs=0.03)


def test_datadriven_unicycle_noise_and_agility():
    model = DataDrivenModel(sigma_v=0.0, sigma_omega=0.0)
    lim = Limits.from_agilities([PURSUER, EVADER])
    pose = torch.zeros(1, 2, 3)
    act = torch.tensor([[[0.5, 0.7], [0.5, 0.7]]])
    vw = model.velocities(act, lim)
    new = model.step(pose, act, lim)
    # yaw factor 1.33 for the evader, speed factor 1.0
    assert vw[0, 1, 1] == pytest.approx(1.33 * float(vw[0, 0, 1]), rel=1e-5)
    w, v = vw[0, 0, 1], vw[0, 0, 0]
    assert new[0, 0, 2] == pytest.approx(float(w * 0.5), abs=1e-6)
    assert new[0, 0, 0] == pytest.approx(float(v * 0.5 * torch.cos(w * 0.25)), abs=1e-6)
    # noise: same seed -> same trajectory; different seed -> different; spread matches sigma
    noisy = DataDrivenModel()
    big = torch.zeros(20000, 1, 3)
    one = Limits.from_agilities([PURSUER])
    a = torch.zeros(20000, 1, 2)
    s1 = noisy.step(big, a, one, torch.Generator().manual_seed(3))
    s2 = noisy.step(big, a, one, torch.Generator().manual_seed(3))
    s3 = noisy.step(big, a, one, torch.Generator().manual_seed(4))
    assert torch.equal(s1, s2) and not torch.equal(s1, s3)
    assert (s1[..., 2] / 0.5).std() == pytest.approx(0.05, rel=0.05)  # sigma_omega
    # v noise is seen along x (heading ~ 0): std of x / dt ~ sigma_v
    assert (s1[..., 0] / 0.5).std() == pytest.approx(0.02, rel=0.05)


@pytest.mark.parametrize("model", [TailBeatModel(), DataDrivenModel(sigma_v=0, sigma_omega=0)])
def test_batched_equals_single(model):
    g = torch.Generator().manual_seed(5)
    pose = random_poses(64, g)
    act = torch.rand(64, 3, 2, generator=g) * 2 - 1
    batched = model.step(pose, act, LIMITS)
    for k in range(0, 64, 9):
        single = model.step(pose[k : k + 1], act[k : k + 1], LIMITS)
        torch.testing.assert_close(single[0], batched[k], atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------------------
# the protocol's hold index and CPG command, and build_model
# ------------------------------------------------------------------------------------------


def test_hold_index_is_the_slowest_tightest_command():
    dd = DataDrivenModel(sigma_v=0.0, sigma_omega=0.0)
    k = dd.hold_index()
    f, b = dd.discrete_to_command(torch.tensor(k))
    assert (float(f), float(b)) == (min(F_GRID_HZ), max(B_GRID_DEG)) == (0.5, 30.0)
    assert k == 6
    vw = dd.velocities(torch.tensor([[k]]), Limits.from_agilities([PURSUER]))
    assert vw[0, 0, 0] < 0.05  # barely moves (P2's table: 0.045 m/s) and turns
    tb = TailBeatModel(dt=1.0)
    k = tb.hold_index()
    assert k == 12 and tb.discrete_to_continuous(torch.tensor(k)).tolist() == [1.0, -1.0]
    pose = torch.zeros(1, 3, 3)
    new = tb.step(pose, torch.full((1, 3), k), LIMITS)
    torch.testing.assert_close(new[0, :, :2].norm(dim=-1), LIMITS.dd_min)  # shortest step


@pytest.mark.parametrize("discrete", [True, False])
def test_stationary_evader_plays_the_hold_index(discrete):
    for model in (DataDrivenModel(), TailBeatModel()):
        ctx = SimpleNamespace(model=model, discrete=discrete)
        act = stationary(ctx)(torch.zeros(4, 1, 7))
        hold = model.grid_action(torch.full((4, 1), model.hold_index()), discrete)
        assert torch.equal(act, hold)


def test_cpg_command_of_the_datadriven_grid_is_the_table():
    model = DataDrivenModel()
    f, bias = model.cpg_command(torch.arange(28), discrete=True)
    assert f.dtype == bias.dtype == torch.float64
    for k in range(28):
        assert float(f[k]) == pytest.approx(F_GRID_HZ[k // 7])
        assert float(bias[k]) == pytest.approx(math.radians(B_GRID_DEG[k % 7]))
    # a continuous action at a grid point plays the same command; actions are clamped
    act = model.grid_action(torch.arange(28), discrete=False)
    fc, bc = model.cpg_command(act)
    torch.testing.assert_close(fc, f, atol=1e-6, rtol=0)
    torch.testing.assert_close(bc, bias, atol=1e-6, rtol=0)
    fc, bc = model.cpg_command(torch.tensor([[5.0, -5.0]]))
    assert fc.tolist() == pytest.approx([1.2]) and bc.tolist() == pytest.approx([-math.pi / 6])


def _waypoint_actions(n: int, seed: int = 0) -> torch.Tensor:
    """Tail-beat actions [n, 3, 2] whose waypoints F_s can swim in one step (|dpsi| <= 0.39
    rad, dd at most about 0.3 m: omega = 2 dpsi / dt and v = dd / dt within its range)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(n, 3, 2, generator=g) * 2 - 1
    a[..., 0] *= 0.5
    a[..., 1] = -1 + 0.5 * torch.rand(n, 3, generator=g)
    return a


def test_tracked_model_swims_the_tailbeat_waypoint():
    """P1's action through the one-decision tracker and F_s's inverse: the data-driven robot
    ends (noise-free) on the tail-beat kinematics' waypoint, heading psi + 2 dpsi."""
    model = TrackedTailBeatModel(dt=1.0)
    a = _waypoint_actions(256)
    pose = torch.zeros(256, 3, 3)
    pose[..., 2] = torch.linspace(-3.0, 3.0, 256)[:, None]
    waypoint = model.waypoints.step(pose, a, LIMITS)
    new = model.step(pose, a, LIMITS, noise=False)
    err = (new[..., :2] - waypoint[..., :2]).norm(dim=-1)
    # within the inverse of F_s's resolution (its table over the command box)
    assert err.median() < 0.005 and err.max() < 0.04  # m
    dpsi, _ = model.waypoints.native(a, LIMITS)
    turn = wrap_angle(new[..., 2] - pose[..., 2])
    assert (turn - 2 * dpsi).abs().max() < 0.06  # rad (the same resolution)
    # a request beyond F_s's range saturates: the robot never outruns the model
    far = model.step(pose, torch.ones(256, 3, 2), LIMITS, noise=False)
    assert ((far[..., :2] - pose[..., :2]).norm(dim=-1) <= model.max_step_length(LIMITS)).all()


def test_cpg_command_of_a_tailbeat_action_is_the_tracked_command():
    """Deploying a tail-beat team sends the (f, b) that makes an F_s fish swim each waypoint;
    the same command the tracked model plays, for grid indices and continuous actions."""
    tb, tracked = TailBeatModel(dt=1.0), TrackedTailBeatModel(dt=1.0)
    a = _waypoint_actions(64, seed=1)
    f, b = tb.cpg_command(a, LIMITS)
    f2, b2 = tracked.cpg_command(a, LIMITS)
    assert torch.equal(f, f2) and torch.equal(b, b2) and f.dtype == torch.float64
    robot = DataDrivenModel(dt=1.0, sigma_v=0.0, sigma_omega=0.0)
    pose = torch.zeros(64, 3, 3)
    moved = robot.step(pose, robot.command_to_action(f.float(), torch.rad2deg(b).float()), LIMITS)
    waypoint = tb.step(pose, a, LIMITS)
    err = (moved[..., :2] - waypoint[..., :2]).norm(dim=-1)
    assert err.median() < 0.005 and err.max() < 0.04  # m
    idx = torch.tensor([[0, 7, 14]])  # dpsi -1, 0, +1 at the shortest .. longest step
    fi, bi = tb.cpg_command(idx, LIMITS, discrete=True)
    assert bi[0, 0] * bi[0, 2] < 0 and abs(float(bi[0, 1])) < abs(float(bi[0, 0]))
    with pytest.raises(ValueError, match="limits"):
        tb.cpg_command(a)


def test_build_model_from_scenarios(tmp_path):
    p1, p2 = load_scenario("p1"), load_scenario("p2")
    tb, dd = build_model(p1.robots, p1.dt), build_model(p2.robots, p2.dt)
    assert isinstance(tb, TailBeatModel) and tb.dt == 1.0
    assert isinstance(dd, DataDrivenModel)
    assert (dd.dt, dd.sigma_v, dd.sigma_omega) == (p2.dt, p2.robots.sigma_v, p2.robots.sigma_omega)
    assert dd.forward is default_forward_model()
    # other F_s weights: the file is loaded
    blob = torch.load(str(DEFAULT_WEIGHTS), weights_only=True)
    path = tmp_path / "w.pt"
    torch.save(blob, path)
    own = build_model(p2.replace(dynamics_weights=str(path)).robots, p2.dt)
    assert own.forward is not default_forward_model()
    torch.testing.assert_close(own.forward(0.8, 0.0), dd.forward(0.8, 0.0))
    # a recorded trajectory keeps only the name and dt: noise-free
    assert build_model(ModelChoice("datadriven"), 0.5).sigma_v == 0.0
    with pytest.raises(ValueError, match="unknown motion model 'nope'"):
        build_model(ModelChoice("nope"), 1.0)


def test_a_p1_scenario_on_the_tracked_model():
    """``model: tracked`` on p1: the tracked model with the scenario's dt and noise; the env
    steps it (the data-driven robot's noise and lag apply), and the tail-beat kinematics
    still refuse a lag."""
    p1 = load_scenario("p1")
    tracked = build_model(p1.replace(model="tracked").robots, p1.dt)
    assert isinstance(tracked, TrackedTailBeatModel) and tracked.dt == p1.dt == 1.0
    assert tracked.robot.sigma_v == p1.robots.sigma_v and tracked.n_discrete == 15
    # from rest, a lagged fish covers less ground in its first step than an instant one
    moved = []
    for lag in (0.0, 0.5):
        env = make_env("p1", num_envs=64, evader="flee", model="tracked", command_lag_s=lag)
        env.reset(seed=0)
        start = env.pose[:, :2, :2].clone()
        straight = torch.zeros(64, 2, 2)
        straight[..., 1] = 1.0  # dpsi 0, the longest step
        env.step(straight)
        moved.append((env.pose[:, :2, :2] - start).norm(dim=-1).mean())
    assert moved[1] < 0.8 * moved[0] and moved[0] > 0.25  # m (F_s's top speed, 1 s)
    with pytest.raises(ValueError, match="data-driven robot only"):
        load_scenario("p1", {"command_lag_s": 0.3})
