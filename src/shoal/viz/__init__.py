"""Pictures of episodes and training runs: trajectories, animations, learning curves.

* :func:`plot_trajectory` (``trajectory.py``) - P1-style figure of one episode: the 5 m x 4 m
  pool, P2's operational area (|p| = 2 m, dashed), every robot's path with arrows along its
  direction of motion, start markers and, on capture, the capture point. PNG.
* :func:`animate_episode` (``animation.py``) - a GIF of the episode in which every robot is
  drawn as a fish whose J-joint tail undulates with a :class:`shoal.robot.cpg.CPG` driven by
  the robot's command.
* :func:`plot_learning_curve` (``curves.py``) - success (or any metric) against training
  episodes or wall-clock time, with a shaded interval when the rows carry one; one or several
  curves; :func:`plot_panels`, side-by-side panels of metrics against one variable (the
  scaling suite's success, capture steps and episodes to convergence against team size).
* :func:`render_frame` - one frame of poses [N, 3] as an RGB array [H, W, 3] (what the
  PettingZoo adapter's ``render()`` returns); :class:`FrameRenderer` for many frames.
* :func:`fish_shape` and the tail's CPG angles (``fish.py``); the shared record protocol
  :class:`Trajectory`, checks, arena and canvas helpers (``common.py``).

viz reads an episode record by its fields only; it imports shoal.robot (whose
:mod:`shoal.viz.drawing` holds the arena, the fish outline and the frame renderer, so that
the env's adapters can draw without importing viz) but never the evaluation, environment,
training or command-line code. Everything renders off-screen on
matplotlib's Agg canvas. Units are SI: m, rad, s, Hz.
"""

from shoal.viz.animation import animate_episode, frame_times
from shoal.viz.common import Trajectory
from shoal.viz.curves import plot_crossplay, plot_learning_curve, plot_panels
from shoal.viz.drawing import FrameRenderer, render_frame
from shoal.viz.fish import (
    EVADER_COLOR,
    FishShape,
    fish_shape,
    robot_colors,
    tail_angles,
    tail_commands,
)
from shoal.viz.trajectory import plot_trajectory

__all__ = [
    "EVADER_COLOR",
    "FishShape",
    "FrameRenderer",
    "Trajectory",
    "animate_episode",
    "fish_shape",
    "frame_times",
    "plot_crossplay",
    "plot_learning_curve",
    "plot_panels",
    "plot_trajectory",
    "render_frame",
    "robot_colors",
    "tail_angles",
    "tail_commands",
]
