"""Curriculum: named stages over capture radius, evader agility and spawn distance.

Stages are data in the scenario config (``curriculum.stages``, easy to hard). The scenario's
own values are the full task, which is the stage after the last listed one. :class:`Curriculum`
tracks the rolling success rate and advances the stage past a threshold or on a schedule;
:func:`apply_stage` sets a stage on a running environment through its public
:meth:`~shoal.env.core.PursuitEnv.set_task`. User documentation: docs/environment.md,
"Curriculum".
"""

from __future__ import annotations

from collections import deque

from shoal.config import ScenarioConfig, StageConfig
from shoal.env.core import PursuitEnv

STAGE_FIELDS = (
    "capture_radius",
    "evader_speed_factor",
    "evader_yaw_factor",
    "spawn_min_separation",
)


def stages_of(cfg: ScenarioConfig) -> list[StageConfig]:
    """All stages, the last one being the full task (the scenario's own values)."""
    full = StageConfig(name="full", **{k: cfg.value(k) for k in STAGE_FIELDS})
    return [*cfg.curriculum.stages, full]


def apply_stage(env: PursuitEnv, stage: int) -> None:
    """Set stage ``stage`` (0-based; -1 = the full task) on a running env.

    Takes effect immediately for capture radius and agility, and at the next reset of each
    env for the spawn separation.
    """
    stages = stages_of(env.base_cfg)
    if not -len(stages) <= stage < len(stages):
        raise ValueError(f"stage {stage} out of range 0..{len(stages) - 1}")
    st = stages[stage]
    changes = {
        k: getattr(st, k) if getattr(st, k) is not None else env.base_cfg.value(k)
        for k in STAGE_FIELDS
    }
    env.set_task(**changes)


class Curriculum:
    """Rolling-success curriculum driver, checkpointable via state_dict."""

    def __init__(self, cfg: ScenarioConfig, enabled: bool = True) -> None:
        self.stages = stages_of(cfg)
        self.threshold = cfg.curriculum.threshold
        self.window = cfg.curriculum.window
        self.schedule = cfg.curriculum.schedule
        self.stage = 0 if enabled else len(self.stages) - 1
        self.history: deque[float] = deque(maxlen=self.window)
        self.episodes = 0

    @property
    def final(self) -> bool:
        """True on the last stage (the full task)."""
        return self.stage == len(self.stages) - 1

    @property
    def name(self) -> str:
        """The current stage's name."""
        return self.stages[self.stage].name

    def record(self, successes: list[float]) -> bool:
        """Add finished episodes' outcomes; returns True if the stage advanced."""
        self.history.extend(successes)
        self.episodes += len(successes)
        if self.final:
            return False
        if self.schedule is not None:
            target = sum(1 for e in self.schedule if self.episodes >= e)
            target = min(target, len(self.stages) - 1)
            if target > self.stage:
                self.stage = target
                self.history.clear()
                return True
            return False
        if len(self.history) >= self.window:
            rate = sum(self.history) / len(self.history)
            if rate >= self.threshold:
                self.stage += 1
                self.history.clear()
                return True
        return False

    def state_dict(self) -> dict:
        """Stage, rolling window and episode count."""
        return {"stage": self.stage, "history": list(self.history), "episodes": self.episodes}

    def load_state_dict(self, state: dict) -> None:
        """Inverse of :meth:`state_dict`."""
        self.stage = int(state["stage"])
        self.history = deque((float(x) for x in state["history"]), maxlen=self.window)
        self.episodes = int(state["episodes"])
