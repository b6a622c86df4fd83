"""The robotic shark's physical figures, and per-team agility as tensors.

Every other module reads the prototype's numbers from :data:`PROTOTYPE`; nothing else
hard-codes them. Units are SI (m, kg, s, rad) unless a field name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import torch

from shoal.config import Agility


@dataclass(frozen=True)
class RobotSpec:
    """Figures of the multi-joint robotic shark prototype (P1, Table 1)."""

    length_m: float = 0.68
    mass_kg: float = 3.05
    controller: str = "STM32F407"
    servo: str = "KingMax 4510s"
    radio: str = "RF200"
    imu: str = "JY901s"
    max_speed_bl_s: float = 0.85  # body lengths per second
    min_turn_radius_m: float = 0.15
    n_joints: int = 3
    tail_amplitude_deg: float = 35.0  # tail amplitude at 0.8 Hz (P1)

    @property
    def max_speed(self) -> float:
        """Maximum forward speed in m/s (0.85 BL/s * 0.68 m = 0.578 m/s)."""
        return self.max_speed_bl_s * self.length_m


PROTOTYPE = RobotSpec()


@dataclass(frozen=True)
class Limits:
    """Per-robot agility as tensors, broadcastable against a batch of poses [..., N].

    Built once per environment from one :class:`Agility` per agent, so the motion models
    apply team-specific limits without any Python loop over robots.
    """

    omega_max: torch.Tensor  # [N] rad/s
    dd_min: torch.Tensor  # [N] m
    speed_factor: torch.Tensor  # [N]
    yaw_factor: torch.Tensor  # [N]

    @staticmethod
    def from_agilities(agilities: list[Agility], device: str | torch.device = "cpu") -> Limits:
        """Stack one Agility per robot into [N] tensors."""

        def col(name: str) -> torch.Tensor:
            return torch.tensor(
                [getattr(a, name) for a in agilities], dtype=torch.float32, device=device
            )

        return Limits(col("omega_max"), col("dd_min"), col("speed_factor"), col("yaw_factor"))

    @staticmethod
    def of_scenario(
        cfg: Any, n_pursuers: int | None = None, device: str | torch.device = "cpu"
    ) -> Limits:
        """[P + 1] limits of a scenario's teams (``cfg``: a ScenarioConfig, whose
        ``robots.pursuer`` / ``robots.evader`` are the teams' :class:`Agility`): P pursuers
        (default ``cfg.n_pursuers``), then the evader."""
        team = cfg.robots
        P = cfg.n_pursuers if n_pursuers is None else n_pursuers
        return Limits.from_agilities([team.pursuer] * P + [team.evader], device)

    def to(self, device: str | torch.device) -> Limits:
        """These limits on ``device``."""
        return Limits(*(getattr(self, f.name).to(device) for f in fields(self)))
