"""Backstepping tracker and the inverse of F_s (docs/robot.md)."""

import math

import pytest
import torch

from shoal.robot.dynamics import B_RANGE_DEG, F_RANGE_HZ
from shoal.robot.motion import DataDrivenModel, TailBeatModel
from shoal.robot.spec import Agility, Limits
from shoal.robot.tracker import (
    TrackerGains,
    backstepping,
    circle_reference,
    track,
    waypoint_velocity,
)

LIM1 = Limits.from_agilities([Agility(omega_max=0.9, dd_min=0.15)])  # P1's pursuer figures


@pytest.mark.parametrize("heading", [0.0, 1.3, math.pi, -2.0])
def test_reaches_waypoint_2m_away_under_noise(heading):
    model = DataDrivenModel()  # noise on: sigma_v 0.02 m/s, sigma_omega 0.05 rad/s
    g = torch.Generator().manual_seed(11)
    pose = torch.tensor([[0.0, 0.0, heading]])
    target = torch.tensor([[2.0 * math.cos(0.4), 2.0 * math.sin(0.4)]])
    closest = float("inf")
    for _ in range(80):  # 40 s
        pose = model.step(pose, track(model, pose, target, LIM1), LIM1, g)
        closest = min(closest, float((pose[0, :2] - target[0]).norm()))
    assert closest <= 0.1


def test_tailbeat_model_reaches_waypoint_through_tracker():
    model = TailBeatModel(dt=1.0)
    pose = torch.tensor([[0.0, 0.0, math.pi / 2]])
    target = torch.tensor([[2.0, 0.0]])
    closest = float("inf")
    for _ in range(30):
        pose = model.step(pose, track(model, pose, target, LIM1), LIM1)
        closest = min(closest, float((pose[0, :2] - target[0]).norm()))
    assert closest <= 0.15  # a step is never shorter than dd_min = 0.15 m


def test_follows_circle_with_bounded_error():
    model = DataDrivenModel()
    g = torch.Generator().manual_seed(2)
    radius, speed = 1.0, 0.2
    pose = torch.tensor([[radius + 0.2, 0.0, math.pi / 2]])  # 0.2 m off the circle
    errors = []
    for k in range(200):  # 100 s, about three laps
        ref, v_r, w_r = circle_reference(k * model.dt, radius, speed)
        v, w = backstepping(pose, ref[None], v_r, w_r)
        pose = model.step(pose, model.velocity_to_action(v, w, LIM1), LIM1, g)
        ref_next, _, _ = circle_reference((k + 1) * model.dt, radius, speed)
        errors.append(float((pose[0, :2] - ref_next[:2]).norm()))
    assert max(errors[40:]) < 0.1  # after a 20 s transient
    assert sum(errors[40:]) / len(errors[40:]) < 0.05


def test_inverse_is_admissible_and_closest():
    model = DataDrivenModel()
    g = torch.Generator().manual_seed(0)
    req_v = torch.rand(200, 1, generator=g) * 0.45
    req_w = (torch.rand(200, 1, generator=g) * 2 - 1) * 1.5
    f, b = model.inverse(req_v, req_w, LIM1)
    assert ((f >= F_RANGE_HZ[0]) & (f <= F_RANGE_HZ[1])).all()
    assert ((b >= B_RANGE_DEG[0]) & (b <= B_RANGE_DEG[1])).all()
    w = torch.tensor([1 / 0.35, 1 / 1.2])
    got = (((model.forward(f, b) - torch.stack([req_v, req_w], -1)) * w) ** 2).sum(-1)
    # brute force over 20,000 random admissible commands
    fs = F_RANGE_HZ[0] + torch.rand(20000, generator=g) * (F_RANGE_HZ[1] - F_RANGE_HZ[0])
    bs = B_RANGE_DEG[0] + torch.rand(20000, generator=g) * (B_RANGE_DEG[1] - B_RANGE_DEG[0])
    pred = model.forward(fs, bs)  # [20000, 2]
    req = torch.stack([req_v[:, 0], req_w[:, 0]], -1)
    brute = ((((pred[None] - req[:, None]) * w) ** 2).sum(-1)).min(1).values
    # within the refinement's resolution (weighted squared error 3e-4 ~ 6 mm/s or 0.02 rad/s)
    assert (got[:, 0] <= brute + 3e-4).all()
    # an achievable request is met almost exactly
    target = model.forward(torch.tensor([0.9]), torch.tensor([7.0]))
    f1, b1 = model.inverse(target[:, 0], target[:, 1])
    # ...to the inverse table's resolution (one cell: 4.7 mm/s, 0.023 rad/s)
    err = (model.forward(f1, b1) - target).abs()[0]
    assert err[0] <= 4.7e-3 and err[1] <= 0.023


def test_waypoint_velocity_is_backstepping_toward_the_line_of_sight_reference():
    # as documented: reference on the waypoint, headed along the line of sight, omega_r = 0,
    # v_r = cruise * min(1, d / slow_radius); v capped at the cruise speed
    g = torch.Generator().manual_seed(7)
    pose = torch.rand(500, 3, generator=g) * 4 - 2
    pose[:, 2] *= math.pi / 2
    target = torch.rand(500, 2, generator=g) * 4 - 2
    gains = TrackerGains(k_x=1.5, k_y=3.0)
    v, w = waypoint_velocity(pose, target, gains)
    d = target - pose[:, :2]
    dist = d.norm(dim=-1)
    ref = torch.cat([target, torch.atan2(d[:, 1], d[:, 0])[:, None]], dim=-1)
    v_r = gains.cruise_speed * (dist / gains.slow_radius).clamp(max=1.0)
    v_b, w_b = backstepping(pose, ref, v_r, 0.0, gains)
    torch.testing.assert_close(v, v_b.clamp(max=gains.cruise_speed), atol=1e-5, rtol=0)
    torch.testing.assert_close(w, w_b, atol=1e-5, rtol=0)
    assert (v < 0).any()  # not bounded below: a waypoint behind asks for a negative speed
