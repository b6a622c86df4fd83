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


def _errors(x, y, psi, c, s, rx, ry, rpsi):
    """Robot-frame errors (e_x, e_y, e_theta) of a reference (rx, ry, rpsi) seen from a robot
    at (x, y, psi) with c, s = cos psi, sin psi; every argument broadcastable, [...]."""
    dx = rx - x
    dy = ry - y
    return c * dx + s * dy, c * dy - s * dx, wrap_angle(rpsi - psi)


def tracking_errors(pose: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Robot-frame errors [..., 3] = (e_x m, e_y m, e_theta rad) of ref [..., 3] seen from pose."""
    psi = pose[..., 2]
    e = _errors(pose[..., 0], pose[..., 1], psi, torch.cos(psi), torch.sin(psi), *ref.unbind(-1))
    return torch.stack(e, dim=-1)


def backstepping(
    pose: torch.Tensor,
    ref: torch.Tensor,
    v_ref: torch.Tensor | float,
    omega_ref: torch.Tensor | float,
    gains: TrackerGains = TrackerGains(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Kanayama law: pose, ref [..., 3]; v_ref m/s, omega_ref rad/s [...] -> (v, omega) [...]."""
    psi = pose[..., 2]
    ex, ey, eth = _errors(
        pose[..., 0], pose[..., 1], psi, torch.cos(psi), torch.sin(psi), *ref.unbind(-1)
    )
    v = v_ref * torch.cos(eth) + gains.k_x * ex
    omega = omega_ref + v_ref * (gains.k_y * ey + gains.k_theta * torch.sin(eth))
    return v, omega


def _waypoint_velocity(x, y, psi, c, s, tx, ty, gains: TrackerGains):
    """:func:`waypoint_velocity` on separate components (c, s = cos psi, sin psi), [...] each.

    Written for few kernel launches: the scripted policies call it every env step.
    """
    dx = tx - x
    dy = ty - y
    dist = torch.mul(dx, dx).addcmul_(dy, dy).sqrt_()
    bearing = torch.atan2(dy, dx)
    v_r = dist.div_(gains.slow_radius).clamp_(max=1.0).mul_(gains.cruise_speed)
    # Kanayama errors to the reference (tx, ty, bearing), as in _errors (dx, dy are shared)
    ex = torch.mul(c, dx).addcmul_(s, dy)
    ey = torch.mul(c, dy).sub_(torch.mul(s, dx))
    eth = wrap_angle(bearing.sub_(psi))
    # v = v_r cos(e_theta) + k_x e_x; omega = v_r (k_y e_y + k_theta sin(e_theta))
    v = torch.cos(eth).mul_(v_r).add_(ex if gains.k_x == 1.0 else ex.mul_(gains.k_x))
    turn = torch.sin(eth).mul_(gains.k_theta)
    omega = (ey if gains.k_y == 1.0 else ey.mul_(gains.k_y)).add_(turn).mul_(v_r)
    # The robot cannot stop, so aim at the bearing: replace e_x by a bounded forward term.
    return v.clamp_(max=gains.cruise_speed), omega


def waypoint_velocity(
    pose: torch.Tensor, target: torch.Tensor, gains: TrackerGains = TrackerGains()
) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocities that steer pose [..., 3] toward a waypoint target [..., 2] (m).

    The reference pose sits on the waypoint, headed along the line of sight; its speed is the
    cruise speed, ramped down inside ``slow_radius``.
    """
    x, y, psi = pose.unbind(-1)
    tx, ty = target.unbind(-1)
    return _waypoint_velocity(x, y, psi, torch.cos(psi), torch.sin(psi), tx, ty, gains)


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
