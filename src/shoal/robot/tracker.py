"""Backstepping (Kanayama) tracker (docs/robot.md): target pose or waypoint -> (v, omega) -> action.

A robot at (x, y, psi) sees a reference pose (x_r, y_r, psi_r) moving at (v_r m/s,
omega_r rad/s) with the robot-frame errors::

    e_x     =  cos(psi) (x_r - x) + sin(psi) (y_r - y)    (m)
    e_y     = -sin(psi) (x_r - x) + cos(psi) (y_r - y)    (m)
    e_theta = wrap(psi_r - psi)                           (rad)

and :func:`backstepping` requests::

    v     = v_r cos(e_theta) + k_x e_x
    omega = omega_r + v_r (k_y e_y + k_theta sin(e_theta))

Toward a waypoint (:func:`waypoint_velocity`) the reference sits on the waypoint, headed along
the line of sight (so e_theta is the bearing error), with omega_r = 0 and
v_r = cruise_speed * min(1, distance / slow_radius); the requested v is then capped at
cruise_speed (it is not bounded below). :func:`track` turns the request into the motion
model's own action with ``model.velocity_to_action`` (for the data-driven model: the inverse
of F_s over its box; discrete actions: the nearest grid point), so one tracker drives every
model. Batched over any leading dims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from shoal.robot.motion import MotionModel, wrap_angle
from shoal.robot.spec import Limits


@dataclass(frozen=True)
class TrackerGains:
    """Gains of the Kanayama law and the waypoint reference (see the module docstring)."""

    k_x: float = 1.0  # 1/s
    k_y: float = 4.0  # 1/m^2 (scaled by v_r)
    k_theta: float = 2.0  # 1/m
    cruise_speed: float = 0.3  # m/s, reference speed toward a waypoint
    slow_radius: float = 0.3  # m, reference speed ramps down inside this distance


def _errors(
    x: torch.Tensor,
    y: torch.Tensor,
    psi: torch.Tensor,
    c: torch.Tensor,
    s: torch.Tensor,
    rx: torch.Tensor,
    ry: torch.Tensor,
    rpsi: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Robot-frame errors (e_x, e_y, e_theta) of a reference (rx, ry, rpsi) seen from a robot
    at (x, y, psi) with c, s = cos psi, sin psi; every argument broadcastable, [...]."""
    dx = rx - x
    dy = ry - y
    return c * dx + s * dy, c * dy - s * dx, wrap_angle(rpsi - psi)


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


def _waypoint_velocity(
    x: torch.Tensor,
    y: torch.Tensor,
    psi: torch.Tensor,
    c: torch.Tensor,
    s: torch.Tensor,
    tx: torch.Tensor,
    ty: torch.Tensor,
    gains: TrackerGains,
) -> tuple[torch.Tensor, torch.Tensor]:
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
    # cap v at the cruise speed: far from the waypoint k_x e_x alone would ask for k_x * dist
    return v.clamp_(max=gains.cruise_speed), omega


def waypoint_velocity(
    pose: torch.Tensor, target: torch.Tensor, gains: TrackerGains = TrackerGains()
) -> tuple[torch.Tensor, torch.Tensor]:
    """Requested (v m/s, omega rad/s) [...] that steer pose [..., 3] toward target [..., 2] (m).

    :func:`backstepping` toward a reference pose on the waypoint, headed along the line of
    sight, with omega_r = 0 and v_r = cruise_speed * min(1, distance / slow_radius); the
    resulting v is capped at ``cruise_speed`` (not bounded below).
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
    t: torch.Tensor | float,
    radius: float,
    speed: float,
    center: tuple[float, float] = (0.0, 0.0),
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
