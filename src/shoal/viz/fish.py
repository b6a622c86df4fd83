"""The drawn fish: body outline, tail angles from the CPG, robot colours and labels.

The outline itself (:func:`fish_shape`, its geometry documented there), the colours and labels
live in :mod:`shoal.viz.drawing` (so the env's adapters can draw without importing viz)
and are re-exported here.

The tail's joint angles come from one :class:`shoal.robot.cpg.CPG` batched over the robots
(:func:`tail_angles`), driven by each robot's per-step command (:func:`tail_commands`).
"""

from __future__ import annotations

import numpy as np
import torch

from shoal.config import ScenarioConfig
from shoal.robot.cpg import CPG, CPGParams
from shoal.robot.motion import ModelChoice, build_model
from shoal.robot.spec import Limits
from shoal.viz.common import Trajectory, check_trajectory
from shoal.viz.drawing import (
    EVADER_COLOR,
    FishShape,
    fish_shape,
    robot_colors,
    robot_labels,
)

__all__ = [
    "EVADER_COLOR",
    "FishShape",
    "fish_shape",
    "robot_colors",
    "robot_labels",
    "tail_angles",
    "tail_commands",
]


def tail_commands(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Per-step CPG commands of every robot: (f [T, N] Hz, offset [T, N] rad).

    The trajectory's motion model says what a CPG plays for each action (discrete [T, N] or
    continuous [T, N, 2]): :meth:`shoal.robot.motion.MotionModel.cpg_command`. An unknown
    model name raises ValueError.
    """
    check_trajectory(traj)
    a = torch.as_tensor(traj.actions).detach().cpu()
    model = build_model(ModelChoice(traj.model), traj.dt)
    # the robots' own agility (the tail-beat waypoints' bounds, which the commands depend
    # on); a record without it: the default scenario's robots
    limits = traj.limits
    if limits is None:
        limits = Limits.of_scenario(ScenarioConfig(), traj.n_pursuers)
    f, offset = model.cpg_command(a, limits, discrete=not a.is_floating_point())
    return f.numpy(), offset.numpy()


def tail_angles(
    f_hz: np.ndarray,
    offset: np.ndarray,
    dt: float,
    times: np.ndarray,
    params: CPGParams | None = None,
    warmup_s: float = 1.0,
) -> np.ndarray:
    """Joint angles [F, N, J] rad at ``times`` [F] s from one CPG batched over the N robots.

    Step k's command (f [T, N] Hz, offset [T, N] rad) holds over [k dt, (k+1) dt); the CPG
    first runs ``warmup_s`` on the first command so the tails already beat at t = 0.
    """
    T, N = f_hz.shape
    cpg = CPG(batch=N, params=params)
    h = cpg.p.dt_int
    f_t = torch.as_tensor(f_hz, dtype=cpg.dtype)
    o_t = torch.as_tensor(offset, dtype=cpg.dtype)
    cpg.command(f_t[0], o_t[0])
    if warmup_s > 0:
        for _ in range(round(warmup_s / h)):
            cpg.step()
    grab = np.round(times / h).astype(int)  # integration index of each frame
    out = np.empty((len(times), N, cpg.p.n_joints))
    theta = cpg.theta()
    current = 0
    k = 0
    for n in range(int(grab[-1]) + 1):
        step = min(int(n * h / dt + 1e-9), T - 1)
        if step != current:
            cpg.command(f_t[step], o_t[step])
            current = step
        while k < len(grab) and grab[k] == n:
            out[k] = theta.numpy()
            k += 1
        if k == len(grab):
            break
        theta = cpg.step()
    return out
