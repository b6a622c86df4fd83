"""Learned policies, one home: load a run folder's team or an exported actor file, and act.

A run's checkpoint holds its actor's weights and the record that rebuilds the network
(:func:`shoal.policies.actors.actor_record`), so nothing here needs a learner. The shipped
``adversarial`` evader is such an exported actor file (``policies/data/adversarial.pt``);
:func:`export_actor` writes one from any run.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from shoal.checkpoint import CheckpointError, inside_package, load_checkpoint, save_checkpoint
from shoal.config import ConfigError, ExperimentConfig, from_dict, load_experiment, to_dict
from shoal.env.core import Team
from shoal.policies.actors import RESIZABLE, Actor, build_actor
from shoal.robot.motion import ACTION_ENCODING

DATA_DIR = Path(str(resources.files("shoal.policies") / "data"))
ADVERSARIAL = DATA_DIR / "adversarial.pt"


def shipped_evaders() -> dict[str, Path]:
    """The learned evaders shipped with the package, by name (``adversarial``, ...): every
    ``policies/data/<name>.pt`` (docs/robustness.md says how each was made)."""
    return {p.stem: p for p in sorted(DATA_DIR.glob("*.pt"))}


TEAMS_DIR = DATA_DIR / "teams"


# other names of shipped teams: ``flagship`` is the most robust shipped team (co-trained)
TEAM_ALIASES = {"flagship": "p2_mhsa_cotrain"}


def shipped_teams() -> dict[str, Path]:
    """The pretrained pursuer teams shipped with the package, by name (``p2_mhsa``: the
    main job's recipe, seed 0; ``p2_mhsa_cotrain``: the co-trained recipe, seed 6, also named
    ``flagship``): every
    ``policies/data/teams/<name>.pt``, a team file (:func:`export_team`) that
    :func:`load_policy` reads wherever a run folder is named."""
    teams = {p.stem: p for p in sorted(TEAMS_DIR.glob("*.pt"))}
    return {**teams, **{a: teams[t] for a, t in TEAM_ALIASES.items() if t in teams}}


class LearnedPolicy:
    """A trained actor as a team policy: observations [E, n, D] -> its most likely actions
    ([E, n] grid indices or [E, n, A] in [-1, 1]), without gradients."""

    def __init__(self, actor: nn.Module, name: str = "learned", grid: Any = None) -> None:
        self.actor = actor.eval()
        self.__name__ = name
        self.grid = grid  # a motion model: play a grid actor's choices as continuous actions

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [E, n, D] -> actions."""
        out = self.actor.mode(obs)
        return out if self.grid is None else self.grid.grid_action(out, False)


def _policy(actor: nn.Module, record: dict[str, Any], team: Team, name: str) -> LearnedPolicy:
    """The policy of ``actor`` for ``team``, on the team's env device (a CUDA env's
    observations meet weights on CUDA; a pool stacks its members from there)."""
    grid = team.model if record["kwargs"]["discrete"] and not team.discrete else None
    return LearnedPolicy(actor.to(team.device), name=name, grid=grid)


def fit_actor_to_team(
    record: dict[str, Any],
    weights: dict,
    team: Team,
    source: str,
    trained_model: str | None = None,
) -> nn.Module:
    """Rebuild an actor for ``team``; a mean-embedding actor adapts to the team size, and a
    grid (discrete) actor may play a continuous-action scenario through the model's grid.
    ``trained_model``: the motion model's name the actor was trained on (its checkpoint's
    ``team["model"]``; None where the file does not record it).

    Raises ValueError when the actor cannot play this team (other observation kind, action
    encoding or motion model's action meaning, e.g. a (f, b) policy on P1's waypoint
    actions, or a fixed-size actor at another team size).
    """
    kw = record["kwargs"]
    if kw["obs_kind"] != team.obs_kind:
        raise ValueError(
            f"{source}: the policy reads {kw['obs_kind']} observations; this scenario gives "
            f"{team.obs_kind} ones"
        )
    grid_on_continuous = (
        kw["discrete"] and not team.discrete and int(kw["n_actions"]) == team.model.n_discrete
    )
    if not grid_on_continuous and (
        bool(kw["discrete"]) != team.discrete or int(kw["n_actions"]) != team.n_actions
    ):
        enc = "discrete" if kw["discrete"] else "continuous"
        raise ValueError(
            f"{source}: the policy plays {enc} actions ({kw['n_actions']}); this scenario "
            f"needs {'discrete' if team.discrete else 'continuous'} ({team.n_actions}): "
            f"set actions={enc} to match (shoal.make.make_env_for(RUN) builds the run's env)"
        )
    trained_as = ACTION_ENCODING.get(trained_model or "")
    if trained_as is not None and trained_as != team.model.action_encoding:
        raise ValueError(
            f"{source}: the policy was trained on the {trained_model} motion model, whose "
            f"actions are {trained_as} commands; this scenario's {team.model.name} model "
            f"reads {team.model.action_encoding} ones: set model={trained_model} to match"
        )
    changes: dict[str, Any] = {}
    if record["kind"] in RESIZABLE and team.obs_kind == "local":
        changes = {"n_slots": team.n_slots, "obs_dim": team.obs_dim}
    elif int(kw["obs_dim"]) != team.obs_dim or int(kw.get("n_agents", team.n_agents)) != (
        team.n_agents
    ):
        raise ValueError(
            f"{source}: policy expects observations of length {kw['obs_dim']} for "
            f"{kw.get('n_agents', '?')} agents; the env gives {team.obs_dim} for "
            f"{team.n_agents} (only mean-embedding actors on local observations change size)"
        )
    actor = build_actor(record, **changes)
    try:
        actor.load_state_dict(weights)
    except RuntimeError as exc:
        raise ValueError(f"{source}: weights do not fit the actor ({_first_line(exc)})") from None
    return actor.eval()


class TrainedTeam:
    """A trained team's decentralized actors (a run folder's ``checkpoints/*.pt``).

    ``policy_for(team)`` gives the batched callable obs [E, n, D] -> actions for a
    :class:`~shoal.env.core.PursuitEnv` team (rebuilt for its team size where the actor
    allows); ``act(observations)`` maps the PettingZoo adapter's observation dict (entries
    ``pursuer_i`` / ``evader_0``: arrays [D]) to an action dict.
    """

    def __init__(
        self,
        record: dict[str, Any],
        weights: dict,
        cfg: ExperimentConfig,
        team: dict[str, Any],
        source: str,
    ) -> None:
        self.record = record
        self.weights = weights
        self.cfg = cfg
        self.team = team  # Team.describe() of the team it was trained as
        self.team_name: str = team["name"]
        self.source = source
        self.actor = build_actor(record).eval()
        self.actor.load_state_dict(weights)

    def policy_for(self, team: Team) -> LearnedPolicy:
        """The batched policy for ``team`` of an env."""
        if team.name != self.team_name:
            raise ValueError(
                f"{self.source} trained the {self.team_name} team; it cannot play {team.name}"
            )
        actor = fit_actor_to_team(
            self.record, self.weights, team, self.source, self.team.get("model")
        )
        return _policy(actor, self.record, team, f"run:{self.cfg.name}")

    @torch.no_grad()
    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray | int]:
        """{agent: observation [D]} -> {agent: action} for this team's agents present ({} for
        no observations). ValueError for observations of the other team only, of another
        length, or not finite, for an agent index given twice, and for a per-agent actor
        (MADDPG's) given other agents than exactly ``pursuer_0 .. pursuer_{n-1}``."""
        prefix = f"{self.team_name}_"
        names = [k for k in observations if k.startswith(prefix)]
        try:
            names.sort(key=lambda k: int(k[len(prefix) :]))
        except ValueError:
            bad = next(k for k in names if not k[len(prefix) :].isdigit())
            raise ValueError(
                f"observation key {bad!r}: expected {prefix}<index>, e.g. {prefix}0"
            ) from None
        if not names:
            if observations:
                raise ValueError(
                    f"this policy plays the {self.team_name} team; the observations hold "
                    f"only {', '.join(sorted(observations))} (no {prefix}<index> agent)"
                )
            return {}
        index = [int(k[len(prefix) :]) for k in names]
        if len(set(index)) != len(index):
            raise ValueError(f"agent index given twice in {', '.join(names)}")
        n = int(self.team["n_agents"])
        if self.record["kind"] not in RESIZABLE and index != list(range(n)):
            raise ValueError(  # one network per agent: row k is agent k's
                f"this policy has one network per agent: give exactly {prefix}0 .. "
                f"{prefix}{n - 1}, got {', '.join(names)}"
            )
        obs = torch.as_tensor(np.stack([observations[k] for k in names]), dtype=torch.float32)
        if obs.shape[-1] != self.team["obs_dim"]:
            raise ValueError(
                f"observations of length {obs.shape[-1]}; this policy reads {self.team['obs_dim']}"
            )
        finite = torch.isfinite(obs).all(-1)
        if not bool(finite.all()):
            bad = names[int((~finite).nonzero()[0, 0])]
            raise ValueError(f"observation of {bad}: not finite (NaN or inf)")
        out = self.actor.mode(obs)  # every agent's actor runs on its own observation
        if self.team["discrete"]:
            return {k: int(a) for k, a in zip(names, out.tolist(), strict=True)}
        return {k: a.numpy().astype(np.float32) for k, a in zip(names, out, strict=True)}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def policy_checkpoint(run_dir: str | Path) -> str:
    """The file name, in ``run_dir/checkpoints``, of a run folder's policy: ``best.pt`` when
    its config.yaml says ``train.policy_checkpoint: best`` and that file exists, else
    ``last.pt``."""
    run_dir = Path(run_dir)
    try:
        cfg = load_experiment(run_dir / "config.yaml")
    except (OSError, ConfigError):
        return "last.pt"
    if cfg.train.policy_checkpoint == "best" and (run_dir / "checkpoints" / "best.pt").is_file():
        return "best.pt"
    return "last.pt"


def load_policy(run_dir: str | Path, checkpoint: str | None = None) -> TrainedTeam:
    """The trained team of a run folder (its checkpoints/<checkpoint>; by default the run's
    policy, :func:`policy_checkpoint`) or a checkpoint file.

    A shipped team's name (:func:`shipped_teams`, e.g. ``p2_mhsa``) loads that team when no
    file or folder of that name exists. Raises CheckpointError for a missing, corrupt or
    foreign file.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists() and str(run_dir) in shipped_teams():
        run_dir = shipped_teams()[str(run_dir)]
    if checkpoint is None and run_dir.is_dir():
        checkpoint = policy_checkpoint(run_dir)
    path = run_dir / "checkpoints" / str(checkpoint) if run_dir.is_dir() else run_dir
    if run_dir.is_dir() and not path.is_file():
        what = (
            "not a training run folder"
            if not (run_dir / "checkpoints").is_dir()
            else f"the run has no {checkpoint}"
        )
        raise CheckpointError(f"{run_dir}: no checkpoints/{checkpoint}: {what}")
    blob = load_checkpoint(path)
    try:
        cfg = from_dict(ExperimentConfig, blob["config"], str(path))
        return TrainedTeam(
            blob["actor_record"], blob["algo"]["actor"], cfg, blob["team"], str(path)
        )
    except (KeyError, TypeError, RuntimeError, ValueError, ConfigError) as exc:
        raise CheckpointError(f"{path}: not a loadable policy checkpoint ({exc})") from exc


def export_actor(run_dir: str | Path, out: str | Path) -> Path:
    """Write a run's actor (weights + the record that rebuilds it) as a small weights file,
    loadable wherever a learned policy is named (``evader=path/to/file.pt``). Refuses to
    write inside the installed package (its shipped files are read-only to the tools)."""
    out = Path(out)
    if inside_package(out):
        raise ValueError(
            f"{out}: refusing to overwrite a file shipped with shoal; write elsewhere "
            "(and pass that path where an evader is named)"
        )
    team = load_policy(run_dir)
    save_checkpoint(
        out,
        {
            "kind": "actor",
            "actor_record": team.record,
            "actor": team.weights,
            "team": team.team,
            "source_run": str(run_dir),
            "algo": team.cfg.algo.name,
        },
    )
    return out


def export_team(run_dir: str | Path, out: str | Path, figures: dict | None = None) -> Path:
    """Write a run's policy as a team file: what :func:`load_policy` needs (its config, the
    actor's record and weights, the team) and nothing of its learner (no replay, no critic),
    plus ``figures`` (e.g. its eval.json) and the source run. Refuses to write inside the
    installed package."""
    out = Path(out)
    if inside_package(out):
        raise ValueError(f"{out}: refusing to overwrite a file shipped with shoal; write elsewhere")
    team = load_policy(run_dir)
    save_checkpoint(
        out,
        {
            "kind": "team",
            "config": to_dict(team.cfg),
            "actor_record": team.record,
            "algo": {"actor": team.weights},
            "team": team.team,
            "source_run": str(run_dir),
            "figures": figures or {},
        },
    )
    return out


def load_actor_file(path: str | Path, team: Team) -> LearnedPolicy:
    """An exported actor file (:func:`export_actor`, or the shipped ``adversarial.pt``) as a
    policy for ``team``."""
    src = Path(path)
    blob = load_checkpoint(src)
    try:
        if "actor_record" in blob:
            record, weights = blob["actor_record"], blob["actor"]
            trained_as, model = blob["team"]["name"], blob["team"].get("model")
        else:  # the first shipped format: a mean-embedding evader actor and its sizes
            record = {
                "kind": "Actor",
                "kwargs": dict(
                    obs_kind=blob["obs_kind"],
                    obs_dim=team.obs_dim,
                    n_slots=team.n_slots,
                    hidden=int(blob["hidden"]),
                    n_actions=int(blob["n_actions"]),
                    discrete=bool(blob["discrete"]),
                ),
            }
            weights, trained_as, model = blob["actor"], "evader", None
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{src}: not an exported actor file ({exc})") from exc
    if trained_as != team.name:
        raise ValueError(f"{src} holds a {trained_as} actor; it cannot play the {team.name} team")
    actor = fit_actor_to_team(record, weights, team, str(src), model)
    return _policy(actor, record, team, src.stem)


def load_adversarial(team: Team, name: str = "adversarial") -> LearnedPolicy:
    """A shipped learned evader (default ``adversarial``) for the evader team ``team``."""
    shipped = shipped_evaders()
    if name not in shipped:
        raise ValueError(f"no shipped learned evader {name!r} (shipped: {', '.join(shipped)})")
    policy = load_actor_file(shipped[name], team)
    policy.__name__ = name
    return policy


__all__ = [
    "ADVERSARIAL",
    "Actor",
    "LearnedPolicy",
    "TrainedTeam",
    "export_actor",
    "export_team",
    "fit_actor_to_team",
    "load_actor_file",
    "load_adversarial",
    "load_policy",
    "policy_checkpoint",
    "shipped_evaders",
    "shipped_teams",
]
