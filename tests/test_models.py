"""Motion models (SPEC 1.2a/b): limits, encodings, noise, batching."""

import math

import pytest
import torch

from shoal.robot import EVADER_AGILITY, PURSUER_AGILITY, DataDrivenModel, Limits, TailBeatModel
from shoal.robot.models import B_GRID_DEG, F_GRID_HZ

LIMITS = Limits.from_agilities([PURSUER_AGILITY, PURSUER_AGILITY, EVADER_AGILITY])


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
    vw_d = model.velocities(torch.tensor([[10]]), Limits.from_agilities([PURSUER_AGILITY]))
    act = model.command_to_action(torch.tensor([[0.8]]), torch.tensor([[0.0]]))
    vw_c = model.velocities(act, Limits.from_agilities([PURSUER_AGILITY]))
    torch.testing.assert_close(vw_d, vw_c, atol=1e-5, rtol=0)
    # the fitted model is close to the measured table at that point (0.217 m/s, 0 rad/s)
    assert vw_d[0, 0, 0] == pytest.approx(0.217, abs=0.02)
    assert vw_d[0, 0, 1] == pytest.approx(0.0, abs=0.03)


def test_datadriven_unicycle_noise_and_agility():
    model = DataDrivenModel(sigma_v=0.0, sigma_omega=0.0)
    lim = Limits.from_agilities([PURSUER_AGILITY, EVADER_AGILITY])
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
    one = Limits.from_agilities([PURSUER_AGILITY])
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
