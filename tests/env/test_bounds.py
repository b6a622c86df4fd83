"""Per-component observation and state bounds (shoal.env.bounds) hold on batched rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shoal.env.bounds import observation_bounds, state_bounds
from shoal.make import make_env


@pytest.mark.parametrize(
    "scenario, overrides",
    [("p2", {}), ("p2", {"mask_evader": True, "n_pursuers": 4}), ("p1", {})],
)
def test_random_play_stays_inside_the_bounds(scenario, overrides):
    # random play for both teams pushes robots into the walls and corners
    env = make_env(scenario, num_envs=256, evader="agent", **overrides)
    obs, _ = env.reset(seed=0)
    pool = tuple(env.cfg.pool)
    bounds = {}
    for team in ("pursuer", "evader"):
        t = env.team(team)
        bounds[team] = [torch.as_tensor(b) for b in observation_bounds(t.obs_kind, t.n_slots, pool)]
        assert bounds[team][0].shape == (env.obs_dim(team),)
    s_lo, s_hi = (torch.as_tensor(b) for b in state_bounds(env.n_agents, pool))
    at_wall = 0
    for _ in range(150):
        for team, o in obs.items():
            lo, hi = bounds[team]
            assert bool(((o >= lo) & (o <= hi)).all()), team
        st = env.state()
        assert bool(((st >= s_lo) & (st <= s_hi)).all())
        at_wall += int((env.pose[..., 0].abs() == float(env.half[0])).sum())
        acts = {t: env.sample_actions(t) for t in ("pursuer", "evader")}
        obs, *_ = env.step(acts)
    assert at_wall > 0  # the walls were reached, so the position bounds were tested at their edge


def test_bounds_layout_and_errors():
    lo, hi = observation_bounds("local", 2, (5.0, 4.0))
    assert lo.dtype == hi.dtype == np.float32 and lo.shape == (22,)
    assert (lo <= hi).all()
    lo, hi = observation_bounds("global", 3, (6.0, 2.0))
    np.testing.assert_allclose(hi[:3], [3.0, 1.0, np.pi], rtol=1e-6)
    np.testing.assert_allclose(hi[3:6], np.hypot(6.0, 2.0), rtol=1e-5)
    with pytest.raises(ValueError, match="local.*global"):
        observation_bounds("pixels", 1, (5.0, 4.0))
