"""Robot models: spec, CPG, motion models, the dynamics F_s and its fit, the tracker."""

from shoal.robot.dynamics import ForwardModel
from shoal.robot.motion import (
    DataDrivenModel,
    MotionModel,
    TailBeatModel,
    build_model,
    wrap_angle,
)
from shoal.robot.spec import PROTOTYPE, Agility, Limits, RobotSpec

__all__ = [
    "PROTOTYPE",
    "Agility",
    "DataDrivenModel",
    "ForwardModel",
    "Limits",
    "MotionModel",
    "RobotSpec",
    "TailBeatModel",
    "build_model",
    "wrap_angle",
]
