"""Backstepping (Kanayama) tracker (SPEC 1.2c): target pose or waypoint -> (v, omega) -> action.

With robot-frame errors e_x, e_y (m) and e_theta (rad) to a reference pose moving at
(v_r m/s, omega_r rad/s)::

    v     = v_r cos(e_theta) + k_x e_x
    omega = omega_r + v_r (k_y e_y + k_theta sin(e_theta))

The requested velocities are then turned into the motion model's own action by
``model.velocity_to_action`` (for the data-driven model: the inverse of F_s over its box),
so one tracker drives every model. Batched over any leading dims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from shoal.robot.models import MotionModel, wrap_angle
from shoal.robot.spec import Limits


@dataclass(frozen=True)
class TrackerGains:
    k_x: float = 1.0  # 1/s
    k_y: float = 4.0  # 1/m^2 (scaled by v_r)
    k_theta: float = 2.0  # 1/m
    cruise_speed: float = 0.3  # m/s, reference speed toward a waypoint
    slow_radius: float = 0.3  # m, reference speed ramps down inside this distance


def tracking_errors(pose: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Robot-frame errors [..., 3] = (e_x m, e_y m, e_theta rad) of ref [..., 3] seen from pose."""
    dx = ref[..., 0] - pose[..., 0]
    dy = ref[..., 1] - pose[..., 1]
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    return torch.stack(
        [c * dx + s * dy, -s * dx + c * dy, wrap_angle(ref[..., 2] - pose[..., 2])], dim=-1
    )


def backstepping(
    pose: torch.Tensor,
    ref: torch.Tensor,
    v_ref: torch.Tensor | float,
    omega_ref: torch.Tensor | float,
    gains: TrackerGains = TrackerGains(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Kanayama law: pose, ref [..., 3]; v_ref m/s, omega_ref rad/s [...] -> (v, omega) [...]."""
    e = tracking_errors(pose, ref)
    v = v_ref * torch.cos(e[..., 2]) + gains.k_x * e[..., 0]
    omega = omega_ref + v_ref * (gains.k_y * e[..., 1] + gains.k_theta * torch.sin(e[..., 2]))
    return v, omega


def waypoint_velocity(
    pose: torch.Tensor, target: torch.Tensor, gains: TrackerGains = TrackerGains()
) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocities that steer pose [..., 3] toward a waypoint target [..., 2] (m).

    The reference pose sits on the waypoint, headed along the line of sight; its speed is the
    cruise speed, ramped down inside ``slow_radius``.
    """
    d = target - pose[..., :2]
    dist = d.norm(dim=-1)
    bearing = torch.atan2(d[..., 1], d[..., 0])
    ref = torch.stack([target[..., 0], target[..., 1], bearing], dim=-1)
    v_r = gains.cruise_speed * torch.clamp(dist / gains.slow_radius, max=1.0)
    # The robot cannot stop, so aim at the bearing: replace e_x by a bounded forward term.
    v, omega = backstepping(pose, ref, v_r, 0.0, gains)
    v = torch.minimum(v, torch.full_like(v, gains.cruise_speed))
    return v, omega


def track(
    model: MotionModel,
    pose: torch.Tensor,
    target: torch.Tensor,
    limits: Limits,
    discrete: bool = False,
    gains: TrackerGains = TrackerGains(),
) -> torch.Tensor:
    """Action of ``model`` that drives pose [..., N, 3] toward waypoints target [..., N, 2]."""
    v, omega = waypoint_velocity(pose, target, gains)
    return model.velocity_to_action(v, omega, limits, discrete=discrete)


def circle_reference(
    t: torch.Tensor | float, radius: float, speed: float, center=(0.0, 0.0)
) -> tuple[torch.Tensor, float, float]:
    """Pose [..., 3] on a counter-clockwise circle at time t (s), with its (v_r, omega_r)."""
    t = torch.as_tensor(t, dtype=torch.float32)
    w = speed / radius
    ang = w * t
    ref = torch.stack(
        [
            center[0] + radius * torch.cos(ang),
            center[1] + radius * torch.sin(ang),
            wrap_angle(ang + math.pi / 2),
        ],
        dim=-1,
    )
    return ref, speed, w
