"""The pursuit task: what :class:`~shoal.env.core.PursuitEnv` decides on top of its engine.

The engine (``core.py``) advances the robots (the motion model, the walls), holds the state
and the random streams, and resets finished envs. The task (this module) is everything the
scenario defines about the game played with them:

* ``spawn(n, gen)``: the poses of n new episodes [n, N, 3] (inside the pool, away from the
  walls, the evader at least ``spawn.min_separation`` from every pursuer where that is
  possible);
* ``observe(pose)``: the observations {"pursuer": [E, P, Dp], "evader": [E, 1, De]}
  (:mod:`shoal.env.observations`, the code the deployment runtime calls too);
* ``capture(pose)``: which envs ended in a capture [E] and the pursuer-evader distances
  [E, P] m;
* ``rewards(xy, d_pe, captured, left)``: [E, N] under the scenario's ``reward`` record
  (:class:`~shoal.config.RewardConfig`, :func:`~shoal.env.rewards.compute_rewards`);
* ``episode_end(captured, steps)``: (terminated, truncated, done) [E] (capture, ``max_steps``).

One :class:`PursuitTask` per scenario record: the engine builds a new one when its task
changes (a curriculum stage, ``set_task``, a loaded state). docs/environment.md describes
the task; docs/architecture.md "where is ..." points here.
"""

from __future__ import annotations

import torch

from shoal.config import ScenarioConfig
from shoal.env.observations import observe
from shoal.env.rewards import compute_rewards

__all__ = ["PursuitTask"]


class PursuitTask:
    """Spawns, observations, capture, rewards and the episode's end of one scenario.

    ``half`` [2] m: half the pool's sides (the engine's tensor, on its device).
    """

    def __init__(self, cfg: ScenarioConfig, half: torch.Tensor) -> None:
        self.cfg = cfg
        self.n_pursuers = cfg.n_pursuers
        self.n_agents = cfg.n_pursuers + 1
        self.half = half
        self.reward = cfg.reward

    def spawn(self, n: int, gen: torch.Generator) -> torch.Tensor:
        """Spawn poses [n, N, 3]: inside the pool away from walls, evader far from pursuers."""
        c = self.cfg
        P = self.n_pursuers
        device = self.half.device
        span = self.half - c.spawn.wall_margin
        scale = torch.cat([span, span.new_full((1,), torch.pi)])  # x, y, psi
        pose = torch.rand(n, self.n_agents, 3, generator=gen, device=device)
        pose.mul_(2).sub_(1).mul_(scale)
        # evader: 32 candidates, keep the first far enough from every pursuer (masking the
        # good ones with +inf makes argmax pick the first of them). Envs with no good
        # candidate redraw their whole configuration, so the separation rule always holds
        # where it can be met (16 rounds; then the farthest candidate is kept).
        k = 32
        cand = torch.rand(n, k, 2, generator=gen, device=device).mul_(2).sub_(1).mul_(span)
        for _ in range(16):
            dist = torch.cdist(cand, pose[:, :P, :2], compute_mode="donot_use_mm_for_euclid_dist")
            dmin = dist.amin(-1)  # [n, k]
            bad = ~(dmin >= c.spawn.min_separation).any(1)
            nb = int(bad.sum())
            if nb == 0:
                break
            redraw = torch.rand(nb, self.n_agents, 3, generator=gen, device=device)
            pose[bad] = redraw.mul_(2).sub_(1).mul_(scale)
            again = torch.rand(nb, k, 2, generator=gen, device=device)
            cand[bad] = again.mul_(2).sub_(1).mul_(span)
        else:  # the last round redrew some envs: their candidates' distances are new
            dist = torch.cdist(cand, pose[:, :P, :2], compute_mode="donot_use_mm_for_euclid_dist")
            dmin = dist.amin(-1)
        first = dmin.masked_fill_(dmin >= c.spawn.min_separation, float("inf")).argmax(1)
        pose[:, P, :2] = cand[torch.arange(n, device=device), first]
        return pose

    def observe(self, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        """Observations of poses [E, N, 3]: {"pursuer": [E, P, Dp], "evader": [E, 1, De]}."""
        return observe(self.cfg, pose)

    def capture(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(captured [E] bool: some pursuer within ``capture_radius`` of the evader, the
        pursuer-evader distances d_pe [E, P] m) of poses [E, N, 3]."""
        P = self.n_pursuers
        dx = pose[:, :P, 0] - pose[:, P:, 0]
        dy = pose[:, :P, 1] - pose[:, P:, 1]
        d_pe = torch.mul(dx, dx).addcmul_(dy, dy).sqrt_()  # [E, P], m
        return (d_pe <= self.cfg.capture_radius).any(1), d_pe

    def rewards(
        self, xy: torch.Tensor, d_pe: torch.Tensor, captured: torch.Tensor, left: torch.Tensor
    ) -> torch.Tensor:
        """Rewards [E, N] of the step that reached positions xy [E, N, 2] (m), with the
        distances d_pe [E, P], captures [E] and the robots that hit a wall ``left`` [E, N]."""
        return compute_rewards(
            self.reward, self.cfg.capture_radius, xy, d_pe, captured, left, self.n_pursuers
        )

    def episode_end(
        self, captured: torch.Tensor, steps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(terminated, truncated, done) [E] bool after a step: terminated on capture,
        truncated at ``max_steps`` decisions without one (never both); ``steps`` [E] counts
        the decisions of each env's episode, this one included."""
        done = captured | (steps >= self.cfg.max_steps)
        return captured, done ^ captured, done
