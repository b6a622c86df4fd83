"""Trained policies outside training: load a run, act in PettingZoo loops or batched envs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from shoal.algos.base import TeamSpec, make_algorithm
from shoal.checkpoint import CheckpointError, load_checkpoint
from shoal.config import ExperimentConfig, from_dict


class LearnedEvader:
    """A learned evader actor as an env evader policy: obs [E, 1, D] -> actions (mode)."""

    __name__ = "learned"

    def __init__(self, actor: torch.nn.Module) -> None:
        self.actor = actor

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.mode(obs)


class TrainedTeam:
    """A trained team's decentralized actors.

    ``act(observations)`` maps the PettingZoo adapter's observation dict (the pursuers'
    entries ``pursuer_i``: arrays [D]) to an action dict; ``team_policy(env)`` gives the
    batched callable obs [E, P, D] -> actions for :class:`shoal.env.core.PursuitEnv`.
    """

    def __init__(
        self, actor: torch.nn.Module, spec: TeamSpec, cfg: ExperimentConfig, team: str = "pursuer"
    ) -> None:
        self.actor = actor.eval()
        self.spec = spec
        self.cfg = cfg
        self.team = team

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.mode(obs)

    def team_policy(self, env=None):
        if env is not None and env.obs_dim(self.team) != self.spec.obs_dim:
            raise ValueError(
                f"policy expects observations of length {self.spec.obs_dim}, "
                f"the env gives {env.obs_dim(self.team)}"
            )
        return self

    @torch.no_grad()
    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray | int]:
        prefix = f"{self.team}_"
        names = sorted(
            (k for k in observations if k.startswith(prefix)), key=lambda k: int(k.split("_")[-1])
        )
        if not names:
            return {}
        obs = torch.as_tensor(np.stack([observations[k] for k in names]), dtype=torch.float32)
        out = self.actor.mode(obs)  # every agent's actor runs on its own observation
        if self.spec.discrete:
            return {k: int(a) for k, a in zip(names, out.tolist(), strict=True)}
        return {k: a.numpy().astype(np.float32) for k, a in zip(names, out, strict=True)}


def load_policy(run_dir: str | Path, checkpoint: str = "last.pt") -> TrainedTeam:
    """The trained team of a run folder (its checkpoints/<checkpoint>)."""
    run_dir = Path(run_dir)
    path = run_dir / "checkpoints" / checkpoint if run_dir.is_dir() else run_dir
    blob = load_checkpoint(path)
    try:
        cfg = from_dict(ExperimentConfig, blob["config"], str(path))
        spec = TeamSpec(**blob["spec"])
        algo = make_algorithm(blob["algo_name"], spec, cfg.algo.params, cfg.seed)
        algo.actor.load_state_dict(blob["algo"]["actor"])
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: not a loadable policy checkpoint ({exc})") from exc
    return TrainedTeam(algo.actor, spec, cfg, cfg.train.team)
