"""Robot models: spec, CPG, motion models, the dynamics fit and the tracker."""

from shoal.robot.models import DataDrivenModel, ForwardModel, TailBeatModel, wrap_angle
from shoal.robot.spec import EVADER_AGILITY, PROTOTYPE, PURSUER_AGILITY, Agility, Limits, RobotSpec

__all__ = [
    "EVADER_AGILITY",
    "PROTOTYPE",
    "PURSUER_AGILITY",
    "Agility",
    "DataDrivenModel",
    "ForwardModel",
    "Limits",
    "RobotSpec",
    "TailBeatModel",
    "wrap_angle",
]
