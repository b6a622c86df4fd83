"""ONNX export of a trained team's actor (docs/deploy.md): ``shoal export RUN --out DIR``.

An export folder holds everything the runtime needs, and nothing that needs a learner:

* ``actor.onnx``: the deterministic action function of the team's actor, one graph for every
  agent of the team. Input ``obs`` float32 [B, n, D] (B dynamic, n the team size, D the
  observation length); outputs ``action`` ([B, n] int64 grid index for a discrete actor, or
  [B, n, A] float32 in [-1, 1] for a continuous one: argmax / tanh(mean), the actor's
  ``mode``) and ``raw`` (the logits [B, n, A] of a discrete actor, the pre-activation of a
  continuous one: (mean, log_std) [B, n, 2A] for :class:`~shoal.policies.actors.Actor`,
  u [B, n, A] for :class:`~shoal.policies.actors.MADDPGActor`).
* ``actor.pt``: the same actor as a weights-only checkpoint (its record + weights), for the
  runtime's torch backend and for reloading with :func:`load_exported_actor`.
* ``policy.json``: the observation layout, the action encoding and how an action becomes a
  command (f Hz, b rad) through the motion model, the model, the robots' limits, dt, the
  scenario, and the parity figures measured at export.

Input normalisation: the actors read the raw observations (SI units, cos/sin, 0/1 flags);
none of the learners trains a normaliser, so the graph holds none and ``policy.json`` says so
(``normalisation.kind = "none"``). Were one added to an actor, it would be a module inside it
and so inside the traced graph, never a separate step the runtime could forget.

The graph is traced with torch's TorchScript exporter (``dynamo=False``): the dynamo exporter
needs ``onnxscript``, which the ``deploy`` extra does not carry.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import warnings
from dataclasses import dataclass
from importlib import resources
from importlib.util import find_spec
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from shoal.checkpoint import (
    atomic_write,
    inside_package,
    load_checkpoint,
    save_checkpoint,
    write_json,
)
from shoal.config import ScenarioConfig, load_scenario, to_dict
from shoal.env.core import PursuitEnv, Team
from shoal.env.observations import SELF_DIM, SLOT_DIM, TARGET_DIM, GlobalLayout
from shoal.policies.actors import Actor, build_actor
from shoal.policies.learned import TrainedTeam, load_policy
from shoal.robot.dynamics import B_RANGE_DEG, F_RANGE_HZ
from shoal.robot.spec import PROTOTYPE

FORMAT = "shoal-policy"
# 2: policy.json states its conventions and the continuous command rule as numbers, checked
# against the shipped JSON Schema (deploy/data/policy.schema.json) at export; version 1
# folders (without them) still load
# 3: a continuous command rule may be a table (the tail-beat and tracked models' waypoints
# through the inverse of F_s); 2 read as before
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
SCHEMA_FILE = Path(str(resources.files("shoal.deploy") / "data" / "policy.schema.json"))
ONNX_FILE = "actor.onnx"
TORCH_FILE = "actor.pt"
MANIFEST_FILE = "policy.json"
OPSET = 17
PARITY_TOLERANCE = 1e-5  # max abs difference of the outputs, onnxruntime vs torch


class ExportError(ValueError):
    """An export folder is missing, incomplete or of another format; the message names it."""


class DeterministicActor(nn.Module):
    """An actor's deterministic action function: obs [B, n, D] -> (action, raw output)."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor.eval()
        self.discrete = bool(actor.discrete)
        self.gaussian = isinstance(actor, Actor) and not self.discrete

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs [B, n, D] -> (action [B, n] long | [B, n, A] in [-1, 1], raw [B, n, *])."""
        raw = self.actor(obs)
        if self.discrete:
            return raw.argmax(-1), raw
        mean = raw.chunk(2, -1)[0] if self.gaussian else raw
        return torch.tanh(mean), raw


# -- what policy.json says ----------------------------------------------------------------------


def observation_layout(team: Team, scenario: ScenarioConfig) -> dict[str, Any]:
    """The observation vector's blocks (start, size, fields) as the env's code builds them."""
    if team.obs_kind == "local":
        K = team.n_slots
        k0 = SELF_DIM + TARGET_DIM
        target = "the evader" if team.name == "pursuer" else "the nearest pursuer"
        slots = "teammates" if team.name == "pursuer" else "every pursuer"
        return {
            "kind": "local",
            "builder": "shoal.env.observations.local_observations",
            "layout": "shoal.env.observations.LocalLayout",
            "obs_dim": team.obs_dim,
            "n_slots": K,
            "sensing_range_m": scenario.sensing_range,
            "mask_evader": scenario.mask_evader,
            "blocks": [
                {
                    "name": "self",
                    "start": 0,
                    "size": SELF_DIM,
                    "fields": ["x_m", "y_m", "cos_psi", "sin_psi"],
                },
                {
                    "name": "target",
                    "start": SELF_DIM,
                    "size": TARGET_DIM,
                    "what": f"{target}, in the robot frame",
                    "fields": ["dx_m", "dy_m", "distance_m", "cos_rel_psi", "sin_rel_psi", "seen"],
                },
                {
                    "name": "slots",
                    "start": k0,
                    "size": K * SLOT_DIM,
                    "shape": [K, SLOT_DIM],
                    "what": f"{slots} in agent order, in the robot frame, zero when unseen",
                    "fields": ["dx_m", "dy_m", "distance_m", "cos_rel_psi", "sin_rel_psi"],
                },
                {"name": "mask", "start": k0 + K * SLOT_DIM, "size": K, "fields": ["seen"]},
            ],
        }
    layout = GlobalLayout.for_dim(team.obs_dim)
    M = layout.n_others
    return {
        "kind": "global",
        "builder": "shoal.env.observations.global_observations",
        "layout": "shoal.env.observations.GlobalLayout",
        "obs_dim": team.obs_dim,
        "n_others": M,
        "blocks": [
            {"name": "xy", "start": 0, "size": 2, "fields": ["x_m", "y_m"]},
            {"name": "psi", "start": 2, "size": 1, "fields": ["psi_rad"]},
            {"name": "distances", "start": 3, "size": M, "what": "other robots, agent order"},
            {"name": "bearings", "start": 3 + M, "size": M, "what": "rad, robot frame"},
        ],
    }


def _team_commands(team: Team, actions: torch.Tensor, discrete: bool) -> torch.Tensor:
    """Commands (f Hz, b rad) [K, 2] float64 of actions [K] (grid indices) or [K, A], the
    same for every agent of the team (a command that depends on the robot's limits, as the
    tracked model's does, is computed for each agent and must agree across them)."""
    n = team.n_agents
    per_agent = actions[:, None].expand(actions.shape[0], n, *actions.shape[1:])
    f, b = team.model.cpg_command(per_agent, team.limits, discrete=discrete)  # [K, n] each
    fb = torch.stack([f, b], -1).double()
    if not torch.allclose(fb, fb[:, :1].expand_as(fb), atol=1e-9):
        raise ExportError(
            f"{team.model.name}: the team's agents have different limits, so one action "
            "maps to different commands; policy.json holds one map per team"
        )
    return fb[:, 0]


def action_encoding(team: Team) -> dict[str, Any]:
    """The action encoding and its command (f Hz, b rad) through ``model.cpg_command``."""
    model = team.model
    idx = torch.arange(model.n_discrete)
    fb = _team_commands(team, idx, discrete=True)
    grid = [
        {"index": int(k), "f_hz": float(fk), "b_rad": float(bk), "b_deg": math.degrees(bk)}
        for k, (fk, bk) in zip(idx.tolist(), fb.tolist(), strict=True)
    ]
    if model.name == "datadriven":
        rule = (
            "f_hz = 0.85 + 0.35 clip(a0, -1, 1); b_deg = 30 clip(a1, -1, 1); "
            "b_rad = radians(b_deg) on the wire (DataDrivenModel.action_to_command)"
        )
        grid_rule = "index k = 7 i + j over f_hz = F_GRID_HZ[i], b_deg = B_GRID_DEG[j]"
    else:  # tailbeat, tracked: P1's waypoints driven through the tracker and F_s's inverse
        rule = (
            "the tail-beat waypoint (dpsi, dd) of the action, v = dd / dt and omega = 2 dpsi / dt "
            "(motion.step_arc_velocity), then the inverse of F_s per robot "
            "(TrackedTailBeatModel.cpg_command); not affine: command_rule is a table"
        )
        grid_rule = "index k = 3 i + j over dpsi in {-1, -1/2, 0, 1/2, 1} x dd in {min, mid, max}"
    out: dict[str, Any] = {
        "encoding": "discrete" if team.discrete else "continuous",
        "to_command": "model.cpg_command(action, limits, discrete) -> (f_hz, b_rad)",
        "continuous_rule": rule,
        "grid_rule": grid_rule,
        "grid": grid,
    }
    if team.discrete:
        out.update(n=model.n_discrete, dtype="int64", shape=[])
    else:
        out.update(shape=[model.action_dim], dtype="float32", box=[-1.0, 1.0], out_of_box="clamped")
        out["command_rule"] = command_rule(team)
    return out


TABLE_POINTS = 41  # per action axis of a tabulated command rule (steps of 0.05)


def command_rule(team: Team) -> dict[str, Any]:
    """The continuous action -> command map as numbers a robot computer can apply.

    Affine maps (both CPG models'): each of f_hz and b_rad is ``offset + sum_k gain[k] *
    clip(a[k], -1, 1)``, read off ``model.cpg_command`` and checked on random actions. A map
    that is not affine (the tracked model's, through the inverse of F_s) is tabulated instead:
    f_hz and b_rad at every point of a ``TABLE_POINTS`` x ``TABLE_POINTS`` grid over the clipped
    box (``axis`` values for a0 and a1), interpolated bilinearly; the table's median and
    largest error on 1000 random actions against the exact map are stated.
    """
    model = team.model
    A = model.action_dim
    zero = torch.zeros(1, A)
    f0, b0 = _team_commands(team, zero, discrete=False)[0].tolist()
    gains_f, gains_b = [], []
    for k in range(A):
        e = torch.zeros(1, A)
        e[0, k] = 1.0
        fk, bk = _team_commands(team, e, discrete=False)[0].tolist()
        gains_f.append(fk - f0)
        gains_b.append(bk - b0)
    probe = torch.rand(64, A, generator=torch.Generator().manual_seed(0)) * 2.4 - 1.2
    exact = _team_commands(team, probe, discrete=False)
    clipped = probe.clamp(-1.0, 1.0).double()
    f_lin = f0 + clipped @ torch.tensor(gains_f, dtype=torch.float64)
    b_lin = b0 + clipped @ torch.tensor(gains_b, dtype=torch.float64)
    if torch.allclose(exact, torch.stack([f_lin, b_lin], -1), atol=1e-6):
        return {
            "form": "offset + sum_k gain[k] * clip(action[k], -1, 1)",
            "f_hz": {"offset": f0, "gain": gains_f},
            "b_rad": {"offset": b0, "gain": gains_b},
        }
    if A != 2:
        raise ExportError(f"{model.name}: its action -> command map is neither affine nor 2-d")
    axis = torch.linspace(-1.0, 1.0, TABLE_POINTS)
    pts = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    table = _team_commands(team, pts, discrete=False).reshape(TABLE_POINTS, TABLE_POINTS, 2)
    # the table's error on 1000 random actions: small almost everywhere, up to the jump where
    # the inverse of F_s switches between commands (interpolation blends the two sides)
    check = torch.rand(1000, A, generator=torch.Generator().manual_seed(1)) * 2 - 1
    err = (
        bilinear(axis.double(), table, check.double()) - _team_commands(team, check, False)
    ).abs()
    return {
        "form": "table: bilinear interpolation over clip(action, -1, 1)",
        "axis": axis.tolist(),
        "f_hz": table[..., 0].tolist(),
        "b_rad": table[..., 1].tolist(),
        "median_error": {"f_hz": float(err[:, 0].median()), "b_rad": float(err[:, 1].median())},
        "max_error": {"f_hz": float(err[:, 0].max()), "b_rad": float(err[:, 1].max())},
    }


def bilinear(axis: torch.Tensor, table: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation: axis [K] (increasing), table [K, K, C] at (axis[i], axis[j]),
    points a [M, 2] within the axis' range -> [M, C]."""
    K = axis.shape[0]
    pos = (a - axis[0]) / (axis[-1] - axis[0]) * (K - 1)
    i0 = pos.floor().long().clamp(0, K - 2)
    t = (pos - i0).clamp(0.0, 1.0)
    i, j = i0[:, 0], i0[:, 1]
    ti, tj = t[:, :1], t[:, 1:]
    top = table[i, j] * (1 - tj) + table[i, j + 1] * tj
    bottom = table[i + 1, j] * (1 - tj) + table[i + 1, j + 1] * tj
    return top * (1 - ti) + bottom * ti


def conventions(team: Team, scenario: ScenarioConfig) -> dict[str, Any]:
    """Every convention a robot computer needs to build the observations and apply the
    actions without shoal (docs/deploy.md, "A robot-side policy")."""
    P = scenario.n_pursuers
    return {
        "world_frame": (
            "the pool's frame: origin at the pool's centre, x along the pool's first side "
            f"(pool_m[0] = {scenario.pool[0]} m long, x in [-{scenario.pool[0] / 2}, "
            f"{scenario.pool[0] / 2}]), y along the second, counter-clockwise axes, metres"
        ),
        "heading": (
            "psi in rad, counter-clockwise from +x, wrapped to [-pi, pi) (psi mod 2 pi - pi "
            "after adding pi); observations read it through cos/sin except psi_rad of global "
            "observations, which must be wrapped"
        ),
        "robot_frame": (
            "x forward along the heading, y to the robot's left: a world offset (dx, dy) is "
            "(cos psi dx + sin psi dy, -sin psi dx + cos psi dy) in the robot frame"
        ),
        "relative_heading": "rel_psi = psi_other - psi_self (positive: the other turned left)",
        "bearing": "atan2(dy, dx) - psi_self, wrapped to [-pi, pi) (global observations)",
        "distance": "sqrt(dx^2 + dy^2), metres",
        "agent_order": (
            f"pursuer_0 .. pursuer_{P - 1}, then evader_0: a pose array is [N, 3] "
            "(x_m, y_m, psi_rad) in this order, N = n_pursuers + 1; the ONNX input holds "
            "every agent of the team in its order"
        ),
        "slots": (
            "agent i's teammate slots are the other agents of its team in increasing index, "
            "skipping i; a slot is seen when its distance <= sensing_range_m (inclusive), an "
            "unseen slot's five features are 0 and its mask entry 0"
        ),
        "target": (
            "a pursuer's target is the evader (with mask_evader: seen when within "
            "sensing_range_m, else the whole target block is 0); the evader's target is the "
            "nearest pursuer (the lowest index on ties) and its slots are every pursuer, "
            "always seen"
        ),
        "global_others": (
            "global observations list the other robots in agent order, skipping the agent "
            "itself: distances first, then bearings"
        ),
        "units": "metres, seconds, radians; f in Hz; b in rad on the wire (b_deg for reading)",
        "dtype": "float32 observations, one row per agent: [n, obs_dim] per decision",
    }


def motion_and_limits(team: Team, scenario: ScenarioConfig) -> dict[str, Any]:
    """The motion model's settings and the team's limits (per agent), SI units."""
    lim = team.limits
    per_agent = [
        {
            "omega_max_rad_s": float(lim.omega_max[k]),
            "dd_min_m": float(lim.dd_min[k]),
            "speed_factor": float(lim.speed_factor[k]),
            "yaw_factor": float(lim.yaw_factor[k]),
            "max_speed_m_s": PROTOTYPE.max_speed * float(lim.speed_factor[k]),
        }
        for k in range(team.n_agents)
    ]
    return {
        "model": {
            "name": team.model.name,
            "dt_s": scenario.dt,
            "sigma_v_m_s": scenario.robots.sigma_v,
            "sigma_omega_rad_s": scenario.robots.sigma_omega,
            "dynamics_weights": scenario.robots.dynamics_weights,
        },
        "limits": {
            "f_range_hz": list(F_RANGE_HZ),
            "b_range_rad": [math.radians(B_RANGE_DEG[0]), math.radians(B_RANGE_DEG[1])],
            "b_range_deg": list(B_RANGE_DEG),
            "robot_max_speed_m_s": PROTOTYPE.max_speed,
            "agents": per_agent,
        },
    }


# -- export -----------------------------------------------------------------------------------


def _trace(module: DeterministicActor, example: torch.Tensor) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # the TorchScript exporter is deprecated in favour of dynamo (needs onnxscript), and
        # the tracer notes the actors' shape checks, which hold for the fixed n and D
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (example,),
            buf,
            dynamo=False,
            input_names=["obs"],
            output_names=["action", "raw"],
            dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}, "raw": {0: "batch"}},
            opset_version=OPSET,
        )
    return buf.getvalue()


def sample_observations(
    scenario: ScenarioConfig, team: str, batch: int = 64, steps: int = 8, seed: int = 0
) -> torch.Tensor:
    """Real observations [batch * steps, n, D] of ``team``: random play of both teams in
    ``batch`` envs for ``steps`` steps from seeded resets."""
    env = PursuitEnv(scenario, num_envs=batch)
    obs, _ = env.reset(seed=seed)
    out = [obs[team]]
    for _ in range(steps - 1):
        actions = {t: env.sample_actions(t) for t in ("pursuer", "evader")}
        obs, *_ = env.step(actions)
        out.append(obs[team])
    return torch.cat(out)


def onnx_session(path: str | Path) -> Any:
    """An onnxruntime session on one thread (the runtime's latency is one small batch)."""
    import onnxruntime as ort  # noqa: PLC0415  optional extra [deploy]

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def parity(module: DeterministicActor, session: Any, obs: torch.Tensor) -> dict[str, Any]:
    """Max abs difference of onnxruntime's outputs from torch's on ``obs`` [B, n, D]."""
    with torch.no_grad():
        ref_action, ref_raw = module(obs)
    action, raw = session.run(["action", "raw"], {"obs": obs.numpy().astype(np.float32)})
    return {
        "batch": int(obs.shape[0]),
        "max_abs_action": float(np.abs(action - ref_action.numpy()).max()),
        "max_abs_raw": float(np.abs(raw - ref_raw.numpy()).max()),
        "same_argmax": bool((action == ref_action.numpy()).all()) if module.discrete else None,
        "tolerance": PARITY_TOLERANCE,
    }


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_run` wrote: the folder, its manifest and the parity figures."""

    out_dir: Path
    manifest: dict[str, Any]

    @property
    def parity(self) -> dict[str, Any]:
        """The parity figures measured at export (onnxruntime vs torch)."""
        return self.manifest["parity"]


def export_run(
    run: str | Path | TrainedTeam,
    out_dir: str | Path,
    *,
    checkpoint: str | None = None,
    parity_batch: int = 64,
    seed: int = 0,
) -> ExportResult:
    """Export a run's actor to ``out_dir`` (actor.onnx, actor.pt, policy.json).

    The parity check runs onnxruntime and torch on real observations of the run's scenario
    (``parity_batch`` envs x 8 steps of random play) and raises ExportError if they differ by
    more than :data:`PARITY_TOLERANCE` (or pick another grid index).
    """
    out_dir = Path(out_dir)
    if inside_package(out_dir):
        raise ExportError(f"{out_dir}: inside the installed shoal package; write elsewhere")
    trained = run if isinstance(run, TrainedTeam) else load_policy(run, checkpoint)
    cfg = trained.cfg
    scenario = load_scenario(cfg.scenario, cfg.scenario_overrides)
    team = PursuitEnv(scenario, num_envs=1).team(trained.team_name)
    module = DeterministicActor(trained.actor)
    example = sample_observations(scenario, team.name, batch=2, steps=1, seed=seed)
    graph = _trace(module, example)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / ONNX_FILE, lambda p: p.write_bytes(graph))
    save_checkpoint(
        out_dir / TORCH_FILE,
        {"kind": "actor", "actor_record": trained.record, "actor": trained.weights},
    )
    obs = sample_observations(scenario, team.name, batch=parity_batch, seed=seed + 1)
    check = parity(module, onnx_session(out_dir / ONNX_FILE), obs)
    n, D = team.n_agents, team.obs_dim
    raw_dim = list(module(example)[1].shape[2:])
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "source": {
            "run": str(trained.source),
            "experiment": cfg.name,
            "algo": cfg.algo.name,
            "seed": cfg.seed,
        },
        "team": trained.team,
        "actor": trained.record,
        "onnx": {
            "file": ONNX_FILE,
            "sha256": hashlib.sha256(graph).hexdigest(),
            "opset": OPSET,
            "inputs": [{"name": "obs", "dtype": "float32", "shape": ["batch", n, D]}],
            "outputs": [
                {
                    "name": "action",
                    "dtype": "int64" if team.discrete else "float32",
                    "shape": ["batch", n] if module.discrete else ["batch", n, team.n_actions],
                    "what": "argmax of the logits" if module.discrete else "tanh(mean)",
                },
                {
                    "name": "raw",
                    "dtype": "float32",
                    "shape": ["batch", n, *raw_dim],
                    "what": "logits"
                    if module.discrete
                    else ("(mean, log_std)" if module.gaussian else "pre-tanh u"),
                },
            ],
        },
        "torch": {"file": TORCH_FILE},
        "normalisation": {
            "kind": "none",
            "inside_graph": True,
            "note": "the actors read raw observations; no learner trains a normaliser, so the "
            "graph holds none (one added to an actor would be traced inside the graph)",
        },
        "conventions": conventions(team, scenario),
        "observation": observation_layout(team, scenario),
        "action": action_encoding(team),
        **motion_and_limits(team, scenario),
        "dt_s": scenario.dt,
        "pool_m": list(scenario.pool),
        "capture_radius_m": scenario.capture_radius,
        "n_pursuers": scenario.n_pursuers,
        "scenario": to_dict(scenario),
        "parity": check,
    }
    check_manifest(manifest)
    if not parity_holds(check):
        # no manifest: the folder is not deployable (a previous export's policy.json would
        # name the graph just replaced)
        (out_dir / MANIFEST_FILE).unlink(missing_ok=True)
        raise ExportError(
            f"{out_dir}: onnxruntime and torch disagree: {check}; no {MANIFEST_FILE} written"
        )
    write_json(out_dir / MANIFEST_FILE, manifest)  # last: only a verified export has one
    return ExportResult(out_dir, manifest)


def parity_holds(check: dict[str, Any]) -> bool:
    """Whether parity figures (:func:`parity`'s) are within :data:`PARITY_TOLERANCE` with the
    same discrete choices."""
    worst = max(float(check["max_abs_action"]), float(check["max_abs_raw"]))
    return worst <= PARITY_TOLERANCE and check.get("same_argmax") is not False


# -- reading an export --------------------------------------------------------------------------


def policy_schema() -> dict[str, Any]:
    """The JSON Schema of policy.json (version :data:`FORMAT_VERSION`), shipped with shoal."""
    return json.loads(SCHEMA_FILE.read_text())


def check_manifest(manifest: dict[str, Any]) -> None:
    """Validate a manifest against :func:`policy_schema`; ExportError naming the first
    violation (its path in the document and the rule it breaks)."""
    import jsonschema  # noqa: PLC0415 - the deploy extra, as onnx

    validator = jsonschema.Draft202012Validator(policy_schema())
    errors = sorted(validator.iter_errors(manifest), key=lambda e: list(e.absolute_path))
    if errors:
        first = errors[0]
        where = "/".join(str(p) for p in first.absolute_path) or "(top level)"
        raise ExportError(f"policy.json breaks its schema at {where}: {first.message}")


def read_manifest(export_dir: str | Path) -> dict[str, Any]:
    """policy.json of an export folder; ExportError if missing or of another format."""
    path = Path(export_dir) / MANIFEST_FILE
    if not path.is_file():
        raise ExportError(f"{export_dir}: no {MANIFEST_FILE}: not a `shoal export` folder")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"{path}: unreadable ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ExportError(f"{path}: not a {FORMAT} manifest")
    if manifest.get("version") not in READABLE_VERSIONS:
        raise ExportError(
            f"{path}: format version {manifest.get('version')}, this shoal reads "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    if manifest["version"] == FORMAT_VERSION and find_spec("jsonschema") is not None:
        try:  # the current format has its schema (the deploy extra's jsonschema checks it)
            check_manifest(manifest)
        except ExportError as exc:
            raise ExportError(f"{path}: {str(exc).removeprefix('policy.json ')}") from None
    else:  # an older format, or no jsonschema: at least what loading it reads
        missing = [k for k in ("scenario", "team", "onnx", "torch") if k not in manifest]
        if missing:
            raise ExportError(f"{path}: no {missing[0]!r} (format version {manifest['version']})")
    check = manifest.get("parity")
    if isinstance(check, dict) and not parity_holds(check):
        raise ExportError(f"{path}: its parity check failed at export ({check}); export again")
    return manifest


def verify_graph(export_dir: str | Path, manifest: dict[str, Any]) -> Path:
    """The ONNX file of an export, checked against the sha256 its manifest records (a graph
    replaced or cut since the export is refused with ExportError); its path."""
    path = Path(export_dir) / manifest["onnx"]["file"]
    want = manifest["onnx"].get("sha256")
    try:
        got = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise ExportError(f"{path}: unreadable ({exc})") from None
    if want is not None and got != want:
        raise ExportError(
            f"{path}: not the graph {MANIFEST_FILE} was written for (sha256 {got[:12]}..., "
            f"recorded {want[:12]}...); export again"
        )
    return path


def manifest_scenario(manifest: dict[str, Any]) -> ScenarioConfig:
    """The scenario an export was made for."""
    return load_scenario(dict(manifest["scenario"]))


def load_exported_actor(export_dir: str | Path) -> nn.Module:
    """The torch actor of an export folder (its actor.pt), in eval mode."""
    manifest = read_manifest(export_dir)
    blob = load_checkpoint(Path(export_dir) / manifest["torch"]["file"])
    actor = build_actor(blob["actor_record"])
    actor.load_state_dict(blob["actor"])
    return actor.eval()


__all__ = [
    "DeterministicActor",
    "ExportError",
    "ExportResult",
    "PARITY_TOLERANCE",
    "action_encoding",
    "check_manifest",
    "bilinear",
    "command_rule",
    "conventions",
    "export_run",
    "load_exported_actor",
    "manifest_scenario",
    "observation_layout",
    "onnx_session",
    "parity",
    "parity_holds",
    "policy_schema",
    "read_manifest",
    "sample_observations",
    "verify_graph",
]
