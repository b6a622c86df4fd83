"""Sim-to-real identification: a dry run of a virtual fish with a known lag and noise, and the
estimate from its session log (docs/deploy.md, "Lag and noise from a log")."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from shoal.config import load_scenario, to_dict
from shoal.deploy.dry_run import dry_run
from shoal.deploy.identify import identify
from shoal.deploy.session_log import SessionLog, read_session_log
from shoal.deploy.virtual_robot import PtyPort, VirtualRobots
from shoal.robot.motion import DataDrivenModel


def _log(tmp_path, lag_s, seed=0):
    rep = dry_run(
        "p2_mhsa", max_steps=120, in_process=True, workdir=tmp_path / f"w{lag_s}", speedup=5.0,
        lag_s=lag_s, seed=seed,
    )  # fmt: skip
    return read_session_log(rep["runs"][0]["robots_log"])


@pytest.mark.parametrize("lag_s", [0.0, 0.2])
def test_lag_and_noise_are_recovered_from_one_dry_run_log(tmp_path, lag_s):
    session = _log(tmp_path, lag_s)
    assert session.header["lag_s"] == lag_s
    est = identify(session, boot=50)
    if lag_s == 0:
        assert est["lag_s"] < 0.03
    else:
        assert abs(est["lag_s"] - lag_s) <= 0.2 * lag_s
    scen = load_scenario("p2")
    assert abs(est["sigma_v"] - scen.robots.sigma_v) <= 0.3 * scen.robots.sigma_v
    assert abs(est["sigma_omega"] - scen.robots.sigma_omega) <= 0.3 * scen.robots.sigma_omega
    lo, hi = est["sigma_v_ci"]
    assert lo <= est["sigma_v"] <= hi and est["intervals"] >= 10


def test_each_robots_speed_and_turn_scale_is_recovered_from_one_dry_run_log(tmp_path):
    truth = {1: (0.8, 1.2), 2: (1.15, 0.85)}  # robot 3 as the model says
    rep = dry_run(
        "p2_mhsa", max_steps=120, in_process=True, workdir=tmp_path / "w", speedup=5.0,
        scale=truth,
    )  # fmt: skip
    session = read_session_log(rep["runs"][0]["robots_log"])
    assert session.header["scale"] == {"1": [0.8, 1.2], "2": [1.15, 0.85]}
    est = identify(session, boot=50)["scale"]
    assert sorted(est) == ["1", "2", "3"]  # the commanded pursuers
    for rid, (sv, sw) in {**truth, 3: (1.0, 1.0)}.items():
        got = est[str(rid)]
        assert abs(got["speed"] - sv) <= 0.1 * sv, (rid, got)
        assert abs(got["turn"] - sw) <= 0.15 * sw, (rid, got)
        assert got["speed_ci"][0] <= got["speed"] <= got["speed_ci"][1]


def test_a_lagged_fish_settles_into_its_command_exponentially():
    master, _ = PtyPort.open()
    world = VirtualRobots(
        load_scenario("p2", {"sigma_v": 0.0, "sigma_omega": 0.0}), {1: 0, 2: 1, 3: 2, 4: 3},
        ("127.0.0.1", 9), master, lag_s=0.3, clock=lambda: 0.0,
    )  # fmt: skip
    try:
        rows = torch.tensor([True, False, False, False])
        world.f[0], world.b[0], world.stopped[0] = 1.0, 0.3, False
        world._restart(rows, 0.0)
        target = float(world.v[0])
        assert target > 0 and float(world.velocities_at(0.0)[0][0]) == 0.0  # from rest
        v = float(world.velocities_at(0.3)[0][0])
        assert math.isclose(v, target * (1 - math.exp(-1.0)), rel_tol=1e-5)
        p0, p1 = world.poses_at(0.0), world.poses_at(0.3)
        moved = float(torch.hypot(*(p1[0, :2] - p0[0, :2])))
        expected = target * (0.3 - 0.3 * (1 - math.exp(-1.0)))  # v * (t - L (1 - e^(-t/L)))
        assert math.isclose(moved, expected, rel_tol=0.02)
        with pytest.raises(ValueError, match="lag_s"):
            VirtualRobots(load_scenario("p2"), {1: 0, 2: 1, 3: 2, 4: 3}, ("127.0.0.1", 9),
                          master, lag_s=-1.0)  # fmt: skip
    finally:
        master.close()


def test_too_short_a_log_is_refused(tmp_path):
    session = _log(tmp_path, 0.1)
    session.records["frame"] = session.of("frame")[:5]  # a few commands only
    with pytest.raises(ValueError, match="at least 10 clean command intervals"):
        identify(session)


def _synthetic_log(path, scenario, dt, n_cmd=120, seed=0, still=False):
    """A session log of one commanded fish swimming F_s's grid commands (20 Hz poses, a
    little noise), under ``scenario``'s header; ``still``: the fish never moves."""
    model, rng = DataDrivenModel(), np.random.default_rng(seed)
    grid = [(f, b) for f in (0.5, 0.8, 1.0, 1.2) for b in (-20, -10, 0, 10, 20)]
    header = {
        "role": "virtual-robot",
        "scenario": to_dict(load_scenario(scenario)),
        "robots": {"1": 0, "2": 1, "3": 2},
        "commanded": [1],
        "n_pursuers": 2,
        "pool": [20.0, 20.0],
        "capture_radius": 0.3,
        "dt": dt,
        "factors": {str(k): [1.0, 1.0] for k in range(3)},
    }
    pose, t, hz = np.zeros(3), 0.0, 20
    with SessionLog(path, header) as log:
        for k in range(n_cmd):
            f, b = grid[rng.integers(len(grid))]
            v, w = (float(x) for x in model.forward(torch.tensor(f), torch.tensor(float(b))))
            v, w = (0.0, 0.0) if still else (v + 0.02 * rng.normal(), w + 0.05 * rng.normal())
            log.write("frame", t, id=1, seq=k, f=f, b=math.radians(b), flags=0)
            for j in range(int(dt * hz)):
                tau = j / hz
                h = pose[2] + 0.5 * w * tau
                q = [pose[0] + v * tau * math.cos(h), pose[1] + v * tau * math.sin(h)]
                q.append(math.remainder(pose[2] + w * tau, 2 * math.pi))
                others = [[2, 5.0, 5.0, 0.0, 255], [3, -5.0, -5.0, 0.0, 255]]
                log.write(
                    "pose", t + tau, seq=k * 100 + j, t_s=t + tau, robots=[[1, *q, 255], *others]
                )
            h = pose[2] + 0.5 * w * dt
            pose = pose + np.array([v * dt * math.cos(h), v * dt * math.sin(h), w * dt])
            if abs(pose[0]) > 8 or abs(pose[1]) > 8:
                pose[:2] = 0
            t += dt
        log.write("frame", t, id=1, seq=n_cmd, f=0.0, b=0.0, flags=1)
    return read_session_log(path)


def test_a_p1_log_is_identified_and_a_still_robot_refused(tmp_path):
    """P1's scenarios command the same CPG fish: their logs identify as P2's (the model's F_s
    is the shipped fit when the tail-beat model names none); a robot that never moves gives
    no lag to identify and is refused, not given an arbitrary one."""
    for scenario, dt in (("p1", 1.0), ("p2", 0.5)):
        res = identify(_synthetic_log(tmp_path / f"{scenario}.jsonl", scenario, dt), boot=20)
        assert res["lag_s"] == 0.0 and 0.01 < res["sigma_v"] < 0.04, (scenario, res)
    with pytest.raises(ValueError, match="do not move"):
        identify(_synthetic_log(tmp_path / "still.jsonl", "p2", 0.5, still=True), boot=20)
