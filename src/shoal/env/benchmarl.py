"""shoal's scenarios as BenchMARL tasks (optional: ``pip install 'shoal[benchmarl]'``).

BenchMARL builds an experiment from a task (a :class:`benchmarl.environments.Task` enum member
turned into a ``TaskClass`` holding a config), an algorithm and models. :class:`ShoalTask`
lists shoal's scenarios; :class:`ShoalTaskClass` tells BenchMARL how to build each one's
environment (the native batched TorchRL env of :mod:`shoal.env.torchrl`, one env object
stepping all of BenchMARL's ``num_envs`` at once) and how to read its specs::

    from shoal.env.benchmarl import ShoalTask

    task = ShoalTask.P2.get_task({"evader": "flee", "max_steps": 120})
    # or ShoalTask.P2.get_from_yaml(): the config shipped with shoal (evader flee)
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), ...).run()

The config's keys: ``evader`` (the opponent: any name :mod:`shoal.make` resolves, or
``agent`` for a second learning group, ``evader``), ``pursuers`` (a scripted pursuer team,
then only the evader learns) and any scenario field (``max_steps``, ``n_pursuers``, ...).
BenchMARL chooses the action encoding (``continuous_actions``); both are supported.

Groups: ``pursuer`` (and ``evader`` with ``evader: agent``), each with its
``(group, "observation")``; the global ``"state"`` (x, y, cos psi, sin psi of every robot)
is the task's state for centralised critics (MAPPO's, QMIX's mixer). ``max_steps`` is the
scenario's. ``examples/benchmarl_mappo.py`` runs a MAPPO experiment on p2.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from importlib import resources
from typing import Any

try:
    import yaml
    from benchmarl.environments.common import Task, TaskClass
    from torchrl.data import Composite
    from torchrl.envs import EnvBase
except ImportError as exc:  # the optional extra
    raise ImportError(
        f"shoal.env.benchmarl needs BenchMARL ({exc}); install it with "
        "pip install 'shoal[benchmarl]'"
    ) from exc

from shoal.env.torchrl import make_torchrl_env

__all__ = ["ShoalTask", "ShoalTaskClass", "task_config_path"]


def task_config_path(name: str) -> str:
    """Path of the task config shipped with shoal for scenario ``name`` (``p1``, ``p2``)."""
    return str(resources.files("shoal.env") / "data" / "benchmarl" / f"{name}.yaml")


class ShoalTaskClass(TaskClass):
    """How BenchMARL builds and reads a shoal task (see the module docstring)."""

    def get_env_fun(
        self,
        num_envs: int,
        continuous_actions: bool,
        seed: int | None,
        device: Any,
    ) -> Callable[[], EnvBase]:
        """A function that builds the batched TorchRL env of ``num_envs`` envs."""
        config = copy.deepcopy(self.config)
        reserved = sorted({"actions", "seed", "num_envs", "device"} & set(config))
        if reserved:  # BenchMARL sets these itself (continuous_actions, seed, num_envs, device)
            raise ValueError(
                f"shoal task {self.name}: remove {reserved[0]!r} from the task config; "
                "BenchMARL's experiment sets it"
            )
        actions = "continuous" if continuous_actions else "discrete"
        scenario = self.name.lower()
        return lambda: make_torchrl_env(
            scenario, num_envs=num_envs, device=device, seed=seed, actions=actions, **config
        )

    def supports_continuous_actions(self) -> bool:
        """Both motion models take continuous actions."""
        return True

    def supports_discrete_actions(self) -> bool:
        """And a grid of commands."""
        return True

    def has_render(self, env: EnvBase) -> bool:
        """BenchMARL's video rendering is not offered (``shoal render`` draws episodes)."""
        return False

    def max_steps(self, env: EnvBase) -> int:
        """The scenario's episode length, decision steps."""
        return int(env.core.cfg.max_steps)

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        """Group name -> agent names, pursuers first."""
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        """Every group's ``(group, "observation")``, without the global state."""
        spec = env.full_observation_spec_unbatched.clone()
        del spec["state"]
        return spec

    def state_spec(self, env: EnvBase) -> Composite | None:
        """The global ``"state"`` [4N] for centralised critics."""
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        """Every group's ``(group, "action")``."""
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        """Every action is always allowed."""
        return None

    def info_spec(self, env: EnvBase) -> Composite | None:
        """No per-agent info."""
        return None

    @staticmethod
    def env_name() -> str:
        """The environment's name in BenchMARL's records."""
        return "shoal"


class ShoalTask(Task):
    """shoal's scenarios as BenchMARL tasks."""

    P1 = None
    P2 = None

    @staticmethod
    def associated_class() -> type[ShoalTaskClass]:
        """The class that builds these tasks."""
        return ShoalTaskClass

    def get_from_yaml(self, path: str | None = None) -> ShoalTaskClass:
        """The task with its config from ``path`` (default: the one shipped with shoal)."""
        with open(path or task_config_path(self.name.lower()), encoding="utf-8") as fh:
            config = yaml.safe_load(fh) or {}
        return self.associated_class()(name=self.name, config=config)
