"""The shipped learned evader ("adversarial") and the tool that exports it from a run.

The weights file holds only the evader's actor (a mean-embedding actor over the pursuers it
sees), so it plays against any number of pursuers. It was trained by the project's own
command (configs/experiments/p2_evader.yaml: self-play against learned pursuers, see
docs/learning.md for the recipe) and exported with :func:`export_evader`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import torch

from shoal.algos.nets import Actor, ObsEncoder
from shoal.checkpoint import load_checkpoint, save_checkpoint

ADVERSARIAL = resources.files("shoal.policies") / "data" / "adversarial.pt"


def export_evader(run_dir: str | Path, out: str | Path = str(ADVERSARIAL)) -> Path:
    """Write the evader actor of an evader-training run as a small weights file."""
    blob = load_checkpoint(Path(run_dir) / "checkpoints" / "last.pt")
    if blob["config"]["train"]["team"] != "evader":
        raise ValueError(f"{run_dir} trained the pursuer team, not an evader")
    spec = blob["spec"]
    params = blob["config"]["algo"]["params"]
    save_checkpoint(
        out,
        {
            "actor": blob["algo"]["actor"],
            "hidden": int(params.get("hidden", 64)),
            "obs_kind": spec["obs_kind"],
            "discrete": bool(spec["discrete"]),
            "n_actions": int(spec["n_actions"]),
            "source_run": str(run_dir),
            "algo": blob["algo_name"],
        },
    )
    return Path(out)


def load_adversarial(ctx, path: str | Path | None = None):
    """The learned evader as a policy for the evader team's context ``ctx``."""
    src = Path(str(ADVERSARIAL)) if path is None else Path(path)
    if not src.is_file():
        raise ValueError(
            f"no learned evader weights at {src}; train one with "
            "`shoal train configs/experiments/p2_evader.yaml`"
        )
    blob = load_checkpoint(src)
    if ctx.obs_kind != blob["obs_kind"]:
        raise ValueError(
            f"the adversarial evader was trained on {blob['obs_kind']} "
            f"observations; this scenario gives {ctx.obs_kind} ones"
        )
    enc = ObsEncoder(ctx.obs_kind, ctx.obs_dim, ctx.n_slots, blob["hidden"])
    actor = Actor(enc, blob["n_actions"], blob["discrete"])
    actor.load_state_dict(blob["actor"])
    actor.eval()
    model = ctx.model

    @torch.no_grad()
    def act(obs: torch.Tensor) -> torch.Tensor:
        out = actor.mode(obs)
        if blob["discrete"]:
            return model.grid_action(out, ctx.discrete)
        if ctx.discrete:
            raise ValueError(
                "the adversarial evader has continuous actions; use a continuous-action scenario"
            )
        return out

    act.__name__ = "adversarial"
    return act
