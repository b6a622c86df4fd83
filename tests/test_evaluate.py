"""Evaluation measures beyond capture: P1's energy proxy and turning stability, by hand."""

from __future__ import annotations

import math

import pytest
import torch

from shoal.evaluate import env_factory, run_episodes
from shoal.robot.motion import B_GRID_DEG, F_GRID_HZ


def _sequence_policy(indices: list[int]):
    """Every pursuer plays the grid command indices[t] at step t (then the last one)."""

    def policy(env):
        t = {"step": 0}

        def act(obs: torch.Tensor) -> torch.Tensor:
            k = indices[min(t["step"], len(indices) - 1)]
            t["step"] += 1
            return torch.full(obs.shape[:2], k, dtype=torch.long)

        return act

    return policy


def test_energy_is_the_teams_sum_of_f_squared_dt_for_a_fixed_command_sequence():
    # grid index k = 7 i + j: f = F_GRID_HZ[i], b = B_GRID_DEG[j] (the data-driven model)
    seq = [0, 7 * 3 + 2, 7 * 1 + 6, 7 * 3 + 0, 7 * 2 + 3]
    over = {"actions": "discrete", "max_steps": 5, "sigma_v": 0.0, "sigma_omega": 0.0}
    res = run_episodes(
        env_factory("p2", over, evader="stationary"),
        _sequence_policy(seq),
        episodes=4,
        seed=0,
        record=False,
        progress=False,
    )
    assert res.success_rate == 0.0  # nobody reaches the evader in 5 slow steps
    dt, n_pursuers = 0.5, 3
    by_hand = sum(F_GRID_HZ[k // len(B_GRID_DEG)] ** 2 for k in seq) * dt * n_pursuers
    assert res.mean_energy == pytest.approx(by_hand, rel=1e-6)  # float32 grid
    assert res.mean_turn_jerk is not None and res.mean_turn_jerk > 0  # the bias changes


def test_turn_jerk_is_zero_for_a_steady_command_and_counts_changes():
    over = {"actions": "discrete", "max_steps": 6, "sigma_v": 0.0, "sigma_omega": 0.0}
    factory = env_factory("p2", over, evader="stationary")
    steady = run_episodes(factory, _sequence_policy([7 * 2 + 1]), 3, record=False, progress=False)
    assert steady.mean_turn_jerk == pytest.approx(0.0, abs=1e-5)  # float32 poses
    summary = steady.summary()
    assert math.isfinite(summary["mean_energy"]) and "mean_turn_jerk" in summary
