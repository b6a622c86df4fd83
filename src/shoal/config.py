"""Typed config records: YAML (safe_load) + ``key=value`` overrides, validated once at the edge.

Every record is a frozen-ish dataclass; :func:`from_dict` builds one from plain data, coercing
scalars and failing with a :class:`ConfigError` that names the key, the source and the allowed
keys or values. Dotted overrides (``train.total_episodes=2000``) reach nested records.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

import yaml

T = TypeVar("T")

CONFIG_DIR = resources.files("shoal") / "configs"


class ConfigError(ValueError):
    """A config value or key is invalid; the message names the key and the source."""


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=1", "c=p2"]`` -> ``{"a.b": 1, "c": "p2"}`` (values parsed as YAML scalars)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value")
        key, _, raw = item.partition("=")
        out[key.strip()] = yaml.safe_load(raw) if raw.strip() else ""
    return out


def nest(flat: dict[str, Any]) -> dict[str, Any]:
    """Turn dotted keys into nested dicts."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key!r}: {p!r} is not a section")
        node[parts[-1]] = value
    return out


def deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``base`` with ``top`` merged in: nested dicts merge, other values replace."""
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{source}: {key}: {value!r} is not one of {list(allowed)}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key, source)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{source}: {key}: bad value {value!r}")
    if is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: {key}: expected a mapping, got {value!r}")
        return from_dict(tp, value, source, prefix=f"{key}.")
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}: {key}: expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{source}: {key}: expected {len(args)} values, got {value!r}")
            return tuple(
                _coerce(v, a, f"{key}[{i}]", source)
                for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: {key}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{source}: {key}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise ConfigError(f"{source}: {key}: expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: {key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {key}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], source: str = "<config>", prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys fail naming the allowed ones."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at {prefix or 'top level'}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in fields(cls) if f.init]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ConfigError(
            f"{source}: unknown key {prefix}{unknown[0]!r}; allowed keys: {', '.join(names)}"
        )
    kwargs = {k: _coerce(v, hints[k], f"{prefix}{k}", source) for k, v in data.items()}
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: {prefix.rstrip('.') or cls.__name__}: {exc}") from exc
    return obj


def to_dict(obj: Any) -> Any:
    """Dataclass record -> plain YAML-able data."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, list | tuple):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def load_yaml(path: str | Path) -> dict[str, Any]:
    """The mapping in the YAML file ``path`` ({} if empty); ConfigError if missing or invalid."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at top level")
    return data


# --------------------------------------------------------------------------------------------
# Scenario
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageConfig:
    """One curriculum stage: the task parameters it sets (None keeps the scenario's value)."""

    name: str = "stage"
    capture_radius: float | None = None
    evader_speed_factor: float | None = None
    evader_yaw_factor: float | None = None
    spawn_min_separation: float | None = None


@dataclass(frozen=True)
class CurriculumConfig:
    """Stages from easy to the full task; the last stage is the scenario itself."""

    stages: list[StageConfig] = field(default_factory=list)
    threshold: float = 0.8  # rolling success rate that advances a stage
    window: int = 200  # episodes in the rolling window
    schedule: list[int] | None = None  # fixed episode counts at which stages advance (optional)


@dataclass(frozen=True)
class ScenarioConfig:
    """A pursuit scenario (SPEC 2). Units: m, s, rad; ``*_factor`` are multipliers.

    The field defaults are the default scenario, p2: the one source of its figures
    (configs/p2.yaml names it and adds its curriculum; other scenarios list what differs).
    ``pursuer_*`` / ``evader_*`` build each team's :class:`shoal.robot.spec.Agility`; P1's
    turning-radius figures are carried by ``*_dd_min`` (SPEC 1.2a).
    """

    name: str = "p2"
    version: int = 1
    n_pursuers: int = 3
    model: Literal["datadriven", "tailbeat"] = "datadriven"
    actions: Literal["continuous", "discrete"] = "continuous"
    observation: Literal["local", "global"] = "local"
    reward: Literal["p1", "p2"] = "p2"
    dt: float = 0.5
    max_steps: int = 120
    pool: tuple[float, float] = (5.0, 4.0)
    capture_radius: float = 0.3
    sensing_range: float = 2.5
    mask_evader: bool = False
    spawn_min_separation: float = 2.0
    spawn_wall_margin: float = 0.4
    sigma_v: float = 0.02
    sigma_omega: float = 0.05
    dynamics_weights: str | None = None  # path to fitted F_s weights; None = shipped
    pursuer_speed_factor: float = 1.0
    pursuer_yaw_factor: float = 1.0
    pursuer_omega_max: float = 0.9
    pursuer_dd_min: float = 0.15
    evader_speed_factor: float = 1.2
    evader_yaw_factor: float = 1.33
    evader_omega_max: float = 1.2
    evader_dd_min: float = 0.20
    # rewards (SPEC 2): p1 uses capture_bonus 100, alpha 0.1, beta 10; p2 capture 10, alpha 0.15
    capture_bonus: float = 10.0
    capture_bonus_shared: bool = False
    alpha: float = 0.15
    beta: float = 10.0
    # Multiplier on the p2 boundary term r_sub (and on beta for p1). 1.0 is the paper's
    # reward; the flagship training config lowers it (docs/learning.md says why).
    boundary_weight: float = 1.0
    area_radius: float = 2.0  # P2's operational area |p| < 2 m
    area_soft_radius: float = 1.5
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)

    def __post_init__(self) -> None:
        if not 1 <= self.n_pursuers <= 16:
            raise ValueError(f"n_pursuers must be in 1..16, got {self.n_pursuers}")
        positive = ("dt", "capture_radius", "sensing_range", "max_steps", "area_radius")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if min(self.pool) <= 2 * self.spawn_wall_margin:
            raise ValueError(f"pool {self.pool} too small for spawn_wall_margin")
        if self.sigma_v < 0 or self.sigma_omega < 0:
            raise ValueError("sigma_v and sigma_omega must be >= 0")

    def replace(self, **changes: Any) -> ScenarioConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


def scenario_names() -> list[str]:
    """The shipped scenario names (configs/<name>.yaml), sorted."""
    return sorted(p.name[:-5] for p in CONFIG_DIR.iterdir() if p.name.endswith(".yaml"))


def load_scenario(
    scenario: str | Path | dict[str, Any] | ScenarioConfig = "p2",
    overrides: dict[str, Any] | None = None,
) -> ScenarioConfig:
    """A scenario by name (configs/<name>.yaml), path, mapping or record, plus overrides."""
    if isinstance(scenario, ScenarioConfig):
        data, source = to_dict(scenario), f"scenario {scenario.name}"
    elif isinstance(scenario, dict):
        data, source = dict(scenario), "<scenario dict>"
    else:
        text = str(scenario)
        if text.endswith((".yaml", ".yml")) or "/" in text:
            data, source = load_yaml(text), text
        else:
            path = CONFIG_DIR / f"{text}.yaml"
            if not path.is_file():
                raise ConfigError(
                    f"unknown scenario {text!r}; known scenarios: {', '.join(scenario_names())}"
                )
            data, source = yaml.safe_load(path.read_text()) or {}, f"configs/{text}.yaml"
    if overrides:
        data = deep_merge(data, nest(overrides))
        source = f"{source} (with overrides)"
    return from_dict(ScenarioConfig, data, source)


# --------------------------------------------------------------------------------------------
# Experiments (training runs)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AlgoSection:
    """Which learner trains (a registered algorithm name) and its ``params``."""

    name: str = "mhsa"
    params: dict[str, Any] = field(default_factory=dict)  # validated by the algorithm's Config


@dataclass(frozen=True)
class TrainSection:
    """How long and how a run trains (the learner's own settings are ``algo.params``)."""

    total_episodes: int = 3000
    num_envs: int = 32
    eval_every: int = 250  # training episodes between evaluations
    eval_episodes: int = 100
    curriculum: bool = True
    time_limit_s: float | None = None  # stop (and checkpoint) after this much training time
    threads: int = 1  # torch threads; 1 is fastest for these small networks on 2 cores
    team: Literal["pursuer", "evader"] = "pursuer"
    opponent_run: str | None = None  # evader training: run folder of the learned pursuers

    def __post_init__(self) -> None:
        for name in ("total_episodes", "num_envs", "eval_every", "eval_episodes", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.time_limit_s is not None and not (
            math.isfinite(self.time_limit_s) and self.time_limit_s > 0
        ):
            raise ValueError(f"time_limit_s must be a positive number, got {self.time_limit_s}")


@dataclass(frozen=True)
class EvalSection:
    """The final evaluation: episodes per opponent and the scripted evaders played."""

    episodes: int = 200
    evaders: list[str] = field(default_factory=lambda: ["flee", "sampling"])


@dataclass(frozen=True)
class ExperimentConfig:
    """One training run: seed, scenario (with overrides), opponent, learner, train, eval."""

    name: str = "p2_mhsa"
    seed: int = 0
    scenario: str = "p2"
    scenario_overrides: dict[str, Any] = field(default_factory=dict)
    evader: str = "flee"  # the opponent during training (pursuer team) / ignored for evader
    algo: AlgoSection = field(default_factory=AlgoSection)
    train: TrainSection = field(default_factory=TrainSection)
    eval: EvalSection = field(default_factory=EvalSection)


def load_experiment(
    path: str | Path | None, overrides: dict[str, Any] | None = None
) -> ExperimentConfig:
    """An experiment from YAML (default: configs/experiments/p2_mhsa.yaml) plus overrides."""
    if path is None:
        path = CONFIG_DIR / "experiments" / "p2_mhsa.yaml"
        data, source = yaml.safe_load(path.read_text()) or {}, "configs/experiments/p2_mhsa.yaml"
    else:
        p = Path(path)
        if not p.exists() and (CONFIG_DIR / "experiments" / f"{path}.yaml").is_file():
            p = Path(str(CONFIG_DIR / "experiments" / f"{path}.yaml"))
        data, source = load_yaml(p), str(path)
    if overrides:
        data = deep_merge(data, nest(overrides))
        source = f"{source} (with overrides)"
    cfg = from_dict(ExperimentConfig, data, source)
    load_scenario(cfg.scenario, cfg.scenario_overrides)  # validate the scenario part now
    return cfg
