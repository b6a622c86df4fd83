"""shoal: cooperative pursuit for teams of CPG-driven robotic sharks.

``shoal.make_env(scenario, num_envs, evader="flee", ...)`` builds the batched environment with
its policies resolved by name; ``shoal.load_policy(run_dir)`` loads a trained team. Both are
looked up on first use, so ``import shoal.env.core`` loads only the env and the robot models.
"""

import importlib
import importlib.metadata
from typing import Any

try:  # one home for the version: pyproject.toml's, through the installed metadata
    __version__ = importlib.metadata.version("shoal")
except importlib.metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

_LAZY = {"make_env": "shoal.make", "load_policy": "shoal.policies.learned"}


def __getattr__(name: str) -> Any:
    """``shoal.make_env`` and ``shoal.load_policy``, imported when first asked for."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'shoal' has no attribute {name!r}")


__all__ = ["__version__", "load_policy", "make_env"]
