"""shoal: cooperative pursuit for teams of CPG-driven robotic sharks.

``shoal.make_env(scenario, num_envs, ...)`` builds the batched environment;
``shoal.load_policy(run_dir)`` loads a trained team.
"""

from typing import Any

__version__ = "0.1.0"


def make_env(*args: Any, **kwargs: Any):
    """See :func:`shoal.env.core.make_env`."""
    from shoal.env.core import make_env as _make_env

    return _make_env(*args, **kwargs)


def load_policy(*args: Any, **kwargs: Any):
    """See :func:`shoal.policy.load_policy`."""
    from shoal.policy import load_policy as _load_policy

    return _load_policy(*args, **kwargs)


__all__ = ["__version__", "load_policy", "make_env"]
