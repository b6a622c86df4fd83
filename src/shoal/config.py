"""Typed config records: YAML (safe_load) + ``key=value`` overrides, validated once at the edge.

Every record is a frozen-ish dataclass; :func:`from_dict` builds one from plain data, coercing
scalars and failing with a :class:`ConfigError` that names the key, the source and the allowed
keys or values. Dotted overrides (``train.total_episodes=2000``) reach nested records.

Numbers are checked in one place, :func:`check_fields` (run by every :class:`Record` when it
is built, and by :func:`from_dict` for any other record): every float is finite, and every
number a record lists in its ``RANGES`` table lies in its :class:`Range`. YAML files are read
with a safe loader that also refuses duplicate keys, and an empty file is an error.
"""

from __future__ import annotations

import copy
import difflib
import math
import re
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, get_args, get_origin

import yaml

T = TypeVar("T")

CONFIG_DIR = resources.files("shoal") / "configs"


class ConfigError(ValueError):
    """A config value or key is invalid; the message names the key and the source."""


class FieldError(ConfigError):
    """A record field holds a bad value; :func:`from_dict` adds the source and the section."""

    def __init__(self, key: str, detail: str) -> None:
        super().__init__(f"{key}: {detail}")
        self.key = key
        self.detail = detail


# -- numbers: finite and in range, checked in one place ------------------------------------------


@dataclass(frozen=True)
class Range:
    """The allowed values of a number field: ``lo`` / ``hi`` bounds (None: unbounded), each
    closed unless ``*_open``."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, value: float) -> bool:
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return self.hi is None or (value < self.hi if self.hi_open else value <= self.hi)

    def __str__(self) -> str:
        if self.lo is not None and self.hi is not None:
            return (
                f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}"
                f"{')' if self.hi_open else ']'}"
            )
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}"
        return "any finite number"


POSITIVE = Range(0.0, lo_open=True)
NON_NEGATIVE = Range(0.0)
AT_LEAST_ONE = Range(1.0)
UNIT = Range(0.0, 1.0)  # a fraction or a probability
SEED = Range(0.0, float(2**53))  # what every RNG takes, and the command line's integer bound


def _numbers(key: str, value: Any) -> list[tuple[str, int | float]]:
    """The numbers of a field value: itself, or the items of a list or tuple (not dicts or
    records: those are checked by their own record)."""
    if isinstance(value, bool):
        return []
    if isinstance(value, int | float):
        return [(key, value)]
    if isinstance(value, list | tuple):
        return [(k, v) for i, item in enumerate(value) for k, v in _numbers(f"{key}[{i}]", item)]
    return []


def check_fields(record: Any) -> None:
    """FieldError unless every float of ``record`` is finite and every number in its class's
    ``RANGES`` (merged along the class hierarchy) lies in its :class:`Range`."""
    ranges: dict[str, Range] = {}
    for klass in reversed(type(record).__mro__):
        ranges.update(vars(klass).get("RANGES", {}))
    for f in fields(record):
        allowed = ranges.get(f.name)
        for key, v in _numbers(f.name, getattr(record, f.name)):
            if isinstance(v, float) and not math.isfinite(v):
                raise FieldError(
                    key, f"{v!r} is not a finite number; allowed: {allowed or 'a finite number'}"
                )
            if allowed is not None and v not in allowed:
                raise FieldError(key, f"{v!r} is out of range; allowed: {allowed}")


@dataclass(frozen=True)
class Record:
    """Base of the config records: building one runs :func:`check_fields`. A subclass lists
    its number ranges in ``RANGES``; one with its own ``__post_init__`` calls this one first."""

    RANGES: ClassVar[dict[str, Range]] = {}

    def __post_init__(self) -> None:
        check_fields(self)


# -- YAML --------------------------------------------------------------------------------------


class _DuplicateKey(yaml.YAMLError):
    def __init__(self, key: Any, line: int) -> None:
        super().__init__(f"duplicate key {key!r} (line {line})")
        self.key, self.line = key, line


class StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a mapping holding the same key twice (YAML itself
    keeps the last one, which hides a typo or a bad merge of two configs)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        """The mapping of ``node``; _DuplicateKey on a repeated scalar key."""
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag.endswith(":merge"):
                continue  # merge keys (<<) may be overridden; complex keys are left to yaml
            key = self.construct_object(key_node)
            if key in seen:
                raise _DuplicateKey(key, key_node.start_mark.line + 1)
            seen.add(key)
        return super().construct_mapping(node, deep)


def yaml_text(text: str, source: str) -> Any:
    """Parse YAML ``text`` safely (duplicate keys refused); ConfigError naming ``source``."""
    try:
        loader = StrictLoader(text)  # a SafeLoader subclass: builds plain data only
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except _DuplicateKey as exc:
        raise ConfigError(
            f"{source}: duplicate key {exc.key!r} (line {exc.line}); each key may appear once"
        ) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ConfigError(f"{source}: not valid YAML ({where}{exc.problem})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML ({_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=1", "c=p2"]`` -> ``{"a.b": 1, "c": "p2"}`` (values parsed as YAML scalars).

    ConfigError for a word without ``=``, an empty key, a key given twice or a value that is
    not valid YAML."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value")
        key, _, raw = item.partition("=")
        key = key.strip()
        if not key:
            raise ConfigError(f"override {item!r}: expected key=value, the key is empty")
        if key in out:
            raise ConfigError(f"override {key!r} given twice; give each key once")
        out[key] = yaml_text(raw, f"override {item!r}") if raw.strip() else ""
    return out


def nest(flat: dict[str, Any]) -> dict[str, Any]:
    """Turn dotted keys into nested dicts (a copy: the caller's mappings are not changed).

    ConfigError where two keys set one field to two values (``reward: {kind: p1}`` beside
    ``reward.kind: p2``), or a key below a value that is not a section."""
    out: dict[str, Any] = {}

    def put(node: dict[str, Any], key: str, value: Any, where: str) -> None:
        old = node.get(key)
        if isinstance(old, dict) and isinstance(value, dict):
            for k, v in value.items():
                put(old, k, v, f"{where}.{k}")
        elif isinstance(old, dict):
            raise ConfigError(
                f"override {where!r}: {where!r} is a section (a key below it is given)"
            )
        elif key in node and old != value:
            raise ConfigError(
                f"override {where!r} given twice ({old!r} and {value!r}); give it once"
            )
        else:
            node[key] = copy.deepcopy(value)

    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key!r}: {p!r} is not a section")
        put(node, parts[-1], value, key)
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
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or (isinstance(value, float) and not math.isfinite(value))
            or int(value) != value
        ):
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
    tree = getattr(cls, "tree", None)  # a record that reads an older, flat layout
    if tree is not None:
        data = tree(data, source)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in fields(cls) if f.init]
    unknown = [k for k in data if k not in names]
    if unknown:
        flat = getattr(cls, "FLAT_KEYS", {})  # the older layout's keys, also read
        close = difflib.get_close_matches(str(unknown[0]), [*names, *flat], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        also = f" (or a flat key: {', '.join(flat)})" if flat else ""
        raise ConfigError(
            f"{source}: unknown key {prefix + str(unknown[0])!r}{hint}; allowed keys: "
            f"{', '.join(names)}{also}"
        )
    for f in fields(cls):  # a group given in part keeps the rest of its default record
        if f.name in data and isinstance(data[f.name], dict) and is_dataclass(f.default):
            data = {**data, f.name: deep_merge(to_dict(f.default), data[f.name])}
    kwargs = {k: _coerce(v, hints[k], f"{prefix}{k}", source) for k, v in data.items()}
    try:
        obj = cls(**kwargs)
        check_fields(obj)  # a Record checked itself; this covers any other record too
    except FieldError as exc:
        raise ConfigError(f"{source}: {_label(prefix + exc.key)}: {exc.detail}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: {prefix.rstrip('.') or cls.__name__}: {exc}") from exc
    return obj


def _label(path: str) -> str:
    """A dotted key as messages name it: with its flat name where it has one."""
    flat = FLAT_NAMES.get(path)
    return f"{path} ({flat})" if flat and not path.endswith(f".{flat}") else path


def to_dict(obj: Any) -> Any:
    """Dataclass record -> plain YAML-able data."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, list | tuple):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def load_yaml(path: str | Path, source: str | None = None) -> dict[str, Any]:
    """The mapping in the YAML file ``path``; ConfigError (naming ``source``, default the
    path) if it is missing, unreadable, empty, not valid YAML, has a duplicate key or holds
    no mapping."""
    path = Path(path)
    source = source or str(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{source}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{source}: is a folder, expected a YAML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: cannot read ({_first_line(exc)})") from None
    data = yaml_text(text, source)
    if data is None:
        raise ConfigError(f"{source}: empty file; expected a mapping of config keys")
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at top level, got {type(data).__name__}")
    return data


# --------------------------------------------------------------------------------------------
# Scenario
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageConfig(Record):
    """One curriculum stage: the task parameters it sets (None keeps the scenario's value)."""

    RANGES: ClassVar[dict[str, Range]] = {
        "capture_radius": POSITIVE,
        "evader_speed_factor": POSITIVE,
        "evader_yaw_factor": POSITIVE,
        "spawn_min_separation": NON_NEGATIVE,
    }

    name: str = "stage"
    capture_radius: float | None = None
    evader_speed_factor: float | None = None
    evader_yaw_factor: float | None = None
    spawn_min_separation: float | None = None


@dataclass(frozen=True)
class CurriculumConfig(Record):
    """Stages from easy to the full task; the last stage is the scenario itself."""

    RANGES: ClassVar[dict[str, Range]] = {
        "threshold": UNIT,
        "window": AT_LEAST_ONE,
        "schedule": NON_NEGATIVE,
    }

    stages: list[StageConfig] = field(default_factory=list)
    threshold: float = 0.8  # rolling success rate that advances a stage
    window: int = 200  # episodes in the rolling window
    schedule: list[int] | None = None  # fixed episode counts at which stages advance (optional)


@dataclass(frozen=True)
class Agility(Record):
    """One team's motion limits (a scenario's ``robots.pursuer`` / ``robots.evader``).

    P1 also rates each team with a turning radius and ties it to the minimum step; here
    ``dd_min`` (with ``omega_max``) carries that figure, there is no separate field
    (docs/robot.md). :class:`shoal.robot.spec.Limits` stacks one per robot into tensors.

    Attributes:
        omega_max: yaw-rate bound of the tail-beat kinematics, rad/s.
        dd_min: minimum step length of the tail-beat kinematics, m.
        speed_factor: multiplier on the forward speed (data-driven v; tail-beat top step).
        yaw_factor: multiplier on the data-driven model's yaw rate omega.
    """

    RANGES: ClassVar[dict[str, Range]] = {
        "omega_max": POSITIVE,
        "dd_min": POSITIVE,
        "speed_factor": POSITIVE,
        "yaw_factor": POSITIVE,
    }

    omega_max: float
    dd_min: float
    speed_factor: float = 1.0
    yaw_factor: float = 1.0


@dataclass(frozen=True)
class RobotsConfig(Record):
    """The robots of both teams: the motion model, its noise, each team's agility and the
    sim-to-real actuation (docs/environment.md, "Command lag and domain randomisation").

    ``command_lag_s`` (s; 0: at once, the papers' model): a new command's (v, omega) is reached
    through a first-order lag of this time constant; per episode every robot may draw its own
    speed and turn multipliers and lag from the ``randomize_*`` [low, high] ranges (uniform;
    (1, 1) and None: no randomisation); ``actuation_team`` says whose robots: "all", or only
    the "pursuer" or the "evader" team's (the others as the papers' model). Data-driven model
    only (``datadriven``, or ``tracked`` for tail-beat actions on it).
    """

    RANGES: ClassVar[dict[str, Range]] = {
        "sigma_v": NON_NEGATIVE,
        "sigma_omega": NON_NEGATIVE,
        "command_lag_s": Range(0.0, 5.0),
    }

    model: Literal["datadriven", "tailbeat", "tracked"] = "datadriven"
    dynamics_weights: str | None = None  # path to fitted F_s weights; None = shipped
    sigma_v: float = 0.02  # m/s, noise on the data-driven model's v
    sigma_omega: float = 0.05  # rad/s, noise on its omega
    pursuer: Agility = Agility(omega_max=0.9, dd_min=0.15)
    evader: Agility = Agility(omega_max=1.2, dd_min=0.20, speed_factor=1.2, yaw_factor=1.33)
    command_lag_s: float = 0.0
    actuation_team: Literal["all", "pursuer", "evader"] = "all"
    randomize_speed: tuple[float, float] = (1.0, 1.0)
    randomize_turn: tuple[float, float] = (1.0, 1.0)
    randomize_lag_s: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("randomize_speed", "randomize_turn", "randomize_lag_s"):
            span = getattr(self, key)
            if span is None:
                continue
            lo, hi = span
            lag = key == "randomize_lag_s"
            ok = math.isfinite(lo) and math.isfinite(hi) and lo <= hi
            if not ok or (lo < 0 or hi > 5.0 if lag else lo <= 0):
                need = "0 <= low <= high <= 5 s" if lag else "0 < low <= high"
                raise ValueError(f"{key} {list(span)}: expected [low, high] with {need}")
        if self.model == "tailbeat" and self.has_actuation_dynamics:
            raise ValueError(
                "command_lag_s and randomize_* apply to the data-driven robot only "
                "(model: datadriven, or tracked for tail-beat actions on it); the tail-beat "
                "model moves by waypoints"
            )

    @property
    def randomized(self) -> bool:
        """Whether robots draw per-episode speed, turn or lag (domain randomisation)."""
        return (
            self.randomize_speed != (1.0, 1.0)
            or self.randomize_turn != (1.0, 1.0)
            or self.randomize_lag_s is not None
        )

    @property
    def has_actuation_dynamics(self) -> bool:
        """Whether a step goes beyond the papers' instant command response: a lag, or
        randomised robots."""
        return self.command_lag_s > 0 or self.randomized


@dataclass(frozen=True)
class RewardConfig(Record):
    """The reward's preset, terms and weights (docs/environment.md, "Rewards").

    ``kind`` "p1" or "p2" (the YAML shorthand ``reward: p2`` sets it); ``capture_bonus`` paid
    on capture (p2: to each pursuer within the capture radius, or to all with
    ``capture_bonus_shared``); ``alpha`` the weight of the d_ie distance term; ``beta`` p1's
    penalty for a move that would leave the pool; ``area_soft_radius`` / ``area_radius`` p2's
    operational area (m): its boundary term's ramp and wall; ``boundary_weight`` scales the
    boundary term (p2's r_sub, p1's beta), 1.0 the paper's (the flagship training config lowers
    it; docs/learning.md says why); ``time_penalty`` taken from every pursuer and given to the
    evader every decision step (0.0 the papers'; a positive value pays for shorter captures);
    ``distance_term`` whose distance a pursuer's term uses: ``own`` (the papers') or
    ``nearest`` (the team's nearest pursuer's, shared, so the others may cut the evader off).
    p1 uses capture_bonus 100, alpha 0.1, beta 10; p2 capture 10, alpha 0.15 (the defaults).
    A new term is one field here (with its range) and its line in
    :func:`shoal.env.rewards.compute_rewards`.
    """

    RANGES: ClassVar[dict[str, Range]] = {
        "capture_bonus": NON_NEGATIVE,
        "alpha": NON_NEGATIVE,
        "beta": NON_NEGATIVE,
        "boundary_weight": NON_NEGATIVE,
        "time_penalty": NON_NEGATIVE,
        "area_radius": POSITIVE,
        "area_soft_radius": POSITIVE,
    }

    kind: Literal["p1", "p2"] = "p2"
    capture_bonus: float = 10.0
    capture_bonus_shared: bool = False
    alpha: float = 0.15
    beta: float = 10.0
    boundary_weight: float = 1.0
    time_penalty: float = 0.0
    distance_term: Literal["own", "nearest"] = "own"
    area_radius: float = 2.0  # P2's operational area |p| < 2 m
    area_soft_radius: float = 1.5


@dataclass(frozen=True)
class SpawnConfig(Record):
    """Where episodes start: the evader at least ``min_separation`` (m) from every pursuer,
    every robot at least ``wall_margin`` (m) from the walls (an env redrawn up to 16 times
    until it holds; docs/environment.md describes the fallback)."""

    RANGES: ClassVar[dict[str, Range]] = {
        "min_separation": NON_NEGATIVE,
        "wall_margin": NON_NEGATIVE,
    }

    min_separation: float = 2.0
    wall_margin: float = 0.4


@dataclass(frozen=True)
class ScenarioConfig(Record):
    """A pursuit scenario (docs/environment.md). Units: m, s, rad; ``*_factor`` are multipliers.

    The task's own figures at the top, then one record per group: ``robots``
    (:class:`RobotsConfig`, with each team's :class:`Agility`), ``reward``
    (:class:`RewardConfig`), ``spawn`` (:class:`SpawnConfig`), ``curriculum``. The flat keys of
    earlier versions are read too (``capture_bonus: 12`` is ``reward: {capture_bonus: 12}``,
    ``evader_speed_factor`` is ``robots.evader.speed_factor``, ``spawn_min_separation`` is
    ``spawn.min_separation``, ``reward: p1`` is ``reward: {kind: p1}``; :data:`FLAT_KEYS`), and
    :meth:`replace` takes them. The field defaults are the default scenario, p2: the one source
    of its figures (configs/p2.yaml names it and adds its curriculum; other scenarios list what
    differs). Every float is finite; ``RANGES`` gives the allowed values of the numbers.
    """

    FLAT_KEYS: ClassVar[dict[str, tuple[str, ...]]]  # set below, with the records it names
    RANGES: ClassVar[dict[str, Range]] = {
        "version": AT_LEAST_ONE,
        "n_pursuers": Range(1, 16),
        "dt": POSITIVE,
        "max_steps": AT_LEAST_ONE,
        "pool": POSITIVE,
        "capture_radius": POSITIVE,
        "sensing_range": POSITIVE,
    }

    name: str = "p2"
    version: int = 1
    n_pursuers: int = 3
    actions: Literal["continuous", "discrete"] = "continuous"
    observation: Literal["local", "global"] = "local"
    dt: float = 0.5  # s per decision step
    max_steps: int = 120
    pool: tuple[float, float] = (5.0, 4.0)  # the pool's width and height (m)
    capture_radius: float = 0.3
    sensing_range: float = 2.5
    mask_evader: bool = False
    robots: RobotsConfig = RobotsConfig()
    reward: RewardConfig = RewardConfig()
    spawn: SpawnConfig = SpawnConfig()
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)

    def __post_init__(self) -> None:
        super().__post_init__()  # every number finite and in RANGES
        if min(self.pool) <= 2 * self.spawn.wall_margin:
            raise ValueError(
                f"pool {list(self.pool)} too small for spawn.wall_margin "
                f"{self.spawn.wall_margin}: each side must exceed twice the margin"
            )

    def __getattr__(self, name: str) -> Any:
        # only reached for a missing attribute: name the new home of a flat key
        path = FLAT_KEYS.get(name)
        if path is not None:
            raise AttributeError(
                f"ScenarioConfig has no attribute {name!r}: it is scenario.{'.'.join(path)}"
            )
        raise AttributeError(f"ScenarioConfig has no attribute {name!r}")

    def value(self, key: str) -> Any:
        """The value of a key, flat (``evader_speed_factor``, :data:`FLAT_KEYS`) or dotted
        (``robots.evader.speed_factor``)."""
        path = FLAT_KEYS.get(key, tuple(key.split(".")))
        node: Any = self
        for part in path:
            node = getattr(node, part)
        return node

    @classmethod
    def tree(cls, data: dict[str, Any], source: str = "<scenario>") -> dict[str, Any]:
        """Scenario data with every flat key moved into its group (:data:`FLAT_KEYS`), so that
        layers merge key by key; ConfigError if one field is given both ways."""
        return scenario_tree(data, source)

    def replace(self, **changes: Any) -> ScenarioConfig:
        """A copy with ``changes`` applied (validated again); flat keys and whole groups are
        both accepted (``capture_radius=0.4``, ``evader_speed_factor=1.0``,
        ``reward=RewardConfig(...)``)."""
        tree = scenario_tree({k: to_dict(v) for k, v in changes.items()}, "replace()")
        if not tree:
            return self
        return from_dict(ScenarioConfig, deep_merge(to_dict(self), tree), f"scenario {self.name}")


def _flat_keys() -> dict[str, tuple[str, ...]]:
    keys: dict[str, tuple[str, ...]] = {}
    for f in fields(RobotsConfig):
        if f.name in ("pursuer", "evader"):
            for g in fields(Agility):
                keys[f"{f.name}_{g.name}"] = ("robots", f.name, g.name)
        else:
            keys[f.name] = ("robots", f.name)
    keys.update({f.name: ("reward", f.name) for f in fields(RewardConfig) if f.name != "kind"})
    keys.update({f"spawn_{f.name}": ("spawn", f.name) for f in fields(SpawnConfig)})
    return keys


# The flat scenario keys of earlier versions and where each lives now (a path of fields).
FLAT_KEYS: dict[str, tuple[str, ...]] = _flat_keys()
ScenarioConfig.FLAT_KEYS = FLAT_KEYS  # from_dict names them beside the record's own keys
FLAT_NAMES = {".".join(path): key for key, path in FLAT_KEYS.items()}


def scenario_tree(data: dict[str, Any], source: str = "<scenario>") -> dict[str, Any]:
    """A copy of scenario data (YAML or overrides, dotted keys already nested) with each flat
    key of :data:`FLAT_KEYS` moved into its group; ConfigError if one field is given twice
    (flat and in its group) with two values."""
    out: dict[str, Any] = {}

    def put(path: tuple[str, ...], value: Any, key: str) -> None:
        node = out
        for i, p in enumerate(path[:-1]):
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{source}: {'.'.join(path[: i + 1])} is not a section")
            node = child
        last = path[-1]
        if isinstance(value, dict) and isinstance(node.get(last), dict):
            for k, v in value.items():
                put((*path, k), v, f"{key}.{k}")
            return
        if last in node and node[last] != value:
            raise ConfigError(
                f"{source}: {'.'.join(path)} given twice ({node[last]!r} and {key}={value!r}); "
                "give it once"
            )
        node[last] = copy.deepcopy(value)  # never the caller's dict, which later keys extend

    for key, value in data.items():
        if is_dataclass(value):  # a group given as its record
            value = to_dict(value)
        if key == "reward" and isinstance(value, str):  # `reward: p1`, the preset's name
            put(("reward", "kind"), value, key)
        elif key in FLAT_KEYS:
            put(FLAT_KEYS[key], value, key)
        elif key == "robots" and isinstance(value, dict):
            for k, v in value.items():  # robots.pursuer_speed_factor: the team's flat key too
                path = FLAT_KEYS.get(k)
                if path is not None and path[0] == "robots" and len(path) == 3:
                    put(path, v, f"robots.{k}")
                else:
                    put(("robots", k), v, f"robots.{k}")
        else:
            put((key,), value, key)
    return out


def _leaves(tree: dict[str, Any], prefix: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    """The field paths a grouped scenario tree sets (a mapping is a group, not a value)."""
    out: set[tuple[str, ...]] = set()
    for k, v in tree.items():
        out |= _leaves(v, (*prefix, k)) if isinstance(v, dict) else {(*prefix, k)}
    return out


def _layer(data: dict[str, Any]) -> dict[str, Any]:
    """One layer of scenario overrides as nested data: dotted keys nested, records as
    mappings, and a flat ``reward: <preset>`` read as ``reward: {kind: <preset>}`` (so that
    it and a ``reward.<field>`` key of the same layer both hold, and :func:`nest` refuses a
    ``reward.kind`` of the same layer with another value)."""
    flat = {k: to_dict(v) if is_dataclass(v) else v for k, v in data.items()}
    if isinstance(flat.get("reward"), str):
        flat["reward"] = {"kind": flat["reward"]}
    return nest(flat)


def _without(data: dict[str, Any], fields: set[tuple[str, ...]]) -> dict[str, Any]:
    """``data`` (one nested layer) without the entries that set one of ``fields`` (grouped
    paths), whichever form the layer gave them in; what is left keeps its form."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        tree = scenario_tree({k: v})
        leaves = _leaves(tree)
        if not leaves & fields:
            out[k] = v
        elif not isinstance(v, dict) or k in FLAT_KEYS:
            continue  # a flat key (or a whole value) that the later layer replaces
        else:  # a group in part: keep its other fields (in the grouped form)
            kept = {path: _lookup(tree, path) for path in leaves - fields}
            for path, value in kept.items():
                node = out
                for part in path[:-1]:
                    node = node.setdefault(part, {})
                node[path[-1]] = value
    return out


def _lookup(tree: dict[str, Any], path: tuple[str, ...]) -> Any:
    for part in path:
        tree = tree[part]
    return tree


def merge_scenario_overrides(*layers: dict[str, Any] | None) -> dict[str, Any]:
    """Scenario data or overrides (flat, dotted or grouped keys) merged, each layer over the
    ones before it: a later layer's field replaces an earlier layer's whichever form either
    gave it in (``boundary_weight: 0.1`` then ``reward.boundary_weight: 0.5`` gives 0.5). What
    a later layer does not touch keeps its form, so layers of flat keys merge to flat keys."""
    out: dict[str, Any] = {}
    for layer in layers:
        if not layer:
            continue
        top = _layer(layer)
        base = _without(out, _leaves(scenario_tree(top, "overrides")))
        if isinstance(base.get("reward"), str) and isinstance(top.get("reward"), dict):
            base["reward"] = {"kind": base["reward"]}
        out = deep_merge(base, top)
    return out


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
            data, source = (
                load_yaml(Path(str(path)), f"configs/{text}.yaml"),
                f"configs/{text}.yaml",
            )
    scenario_tree(data, source)  # a field given twice in the file itself is its error
    if overrides:
        data = merge_scenario_overrides(data, overrides)
        source = f"{source} (with overrides)"
    return from_dict(ScenarioConfig, data, source)


# --------------------------------------------------------------------------------------------
# Experiments (training runs)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AlgoSection(Record):
    """Which learner trains (a registered algorithm name) and its ``params``."""

    name: str = "mhsa"
    params: dict[str, Any] = field(default_factory=dict)  # validated by the algorithm's Config


@dataclass(frozen=True)
class TrainSection(Record):
    """How long and how a run trains (the learner's own settings are ``algo.params``)."""

    RANGES: ClassVar[dict[str, Range]] = {
        "total_episodes": AT_LEAST_ONE,
        "total_env_steps": AT_LEAST_ONE,
        "num_envs": AT_LEAST_ONE,
        "eval_every": AT_LEAST_ONE,
        "eval_episodes": AT_LEAST_ONE,
        "time_limit_s": POSITIVE,
        "threads": AT_LEAST_ONE,
        "pfsp_floor": POSITIVE,
        "live_share": Range(0.0, 1.0, lo_open=True, hi_open=True),  # a fraction, not 0 or 1
    }

    total_episodes: int = 3000
    # optional budget in env steps (transitions, E per batched step): training ends at
    # whichever budget is reached first. A losing evader's episodes are short, so an episode
    # budget gives it few updates; a step budget gives every learner the same data.
    total_env_steps: int | None = None
    num_envs: int = 32
    eval_every: int = 250  # training episodes between evaluations
    eval_episodes: int = 100
    curriculum: bool = True
    time_limit_s: float | None = None  # stop (and checkpoint) after this much training time
    threads: int = 1  # torch threads (1 lets two runs share 2 cores; `make demo` uses 2)
    team: Literal["pursuer", "evader"] = "pursuer"
    # evader training: who plays the pursuers (a run folder, a scripted team, or a pool
    # {spec: weight} / [spec, ...] of them, see shoal.make)
    opponent_run: str | list[str] | dict[str, float] | None = None
    # the run's policy, what the final evaluation, `shoal eval`, export, deploy and an
    # opponent naming the run folder load: "last" (checkpoints/last.pt, the end of training)
    # or "best" (checkpoints/best.pt, the highest periodic evaluation success on the full task
    # against the training opponents; last.pt where no evaluation reached the full task).
    # last.pt stays the checkpoint that --resume continues from.
    policy_checkpoint: Literal["last", "best"] = "last"
    # how a pool of opponents is drawn during training: "uniform" (by the pool's weights) or
    # "pfsp" (prioritized fictitious self-play: weight x (the member's win rate against the
    # learner + pfsp_floor), win rates over about the last 1000 batched steps;
    # shoal.policies.mixture).
    # Evaluations always play the pool's own weights; a single opponent is always played.
    opponent_sampling: Literal["uniform", "pfsp"] = "uniform"
    # pfsp's floor: the priority of a member that never wins (a member that always wins has
    # 1 + floor); larger is closer to uniform
    pfsp_floor: float = 0.1
    # co-training: an experiment (name or YAML) whose learner trains the opponent team inside
    # the pool while this team trains (a live member of the pool, e.g. p2_evader; replay
    # learners only; shoal.train.live), drawn for the fraction live_share of the episodes
    # whatever the prioritized draws give the others (a starting learner loses nearly every
    # game: by its win rate it would almost never be drawn, and never learn)
    live_opponent: str | None = None
    live_share: float = 0.25


@dataclass(frozen=True)
class EvalSection(Record):
    """The final evaluation: episodes per opponent and the scripted evaders played."""

    RANGES: ClassVar[dict[str, Range]] = {"episodes": AT_LEAST_ONE}

    episodes: int = 200
    evaders: list[str] = field(default_factory=lambda: ["flee", "sampling"])


@dataclass(frozen=True)
class ExperimentConfig(Record):
    """One training run: seed, scenario (with overrides), opponent, learner, train, eval."""

    RANGES: ClassVar[dict[str, Range]] = {"seed": SEED}

    name: str = "p2_mhsa"
    seed: int = 0
    scenario: str = "p2"
    scenario_overrides: dict[str, Any] = field(default_factory=dict)
    # the opponent while the pursuers train: an evader name, a run folder, an actor file, or a
    # pool {spec: weight} / [spec, ...] drawn per episode per env slot (see shoal.make)
    evader: str | list[str] | dict[str, float] = "flee"
    algo: AlgoSection = field(default_factory=AlgoSection)
    train: TrainSection = field(default_factory=TrainSection)
    eval: EvalSection = field(default_factory=EvalSection)

    def __post_init__(self) -> None:
        super().__post_init__()
        # the name becomes a run folder's name (runs/<name>-s<seed>-<time>): one plain name
        if not isinstance(self.name, str) or not RUN_NAME.fullmatch(self.name):
            raise ValueError(
                f"name: {str(self.name)[:60]!r} is not a plain name: 1-100 letters, digits, "
                "'.', '_', '+' or '-', starting with a letter or digit (no '/' or '..')"
            )


# an experiment's name: a folder name that stays inside runs/ on every file system
RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,99}")


def _experiment_data(path: str | Path | None, seen: tuple[str, ...] = ()) -> tuple[dict, str]:
    """An experiment YAML's data with its ``base`` resolved, and its source label.

    ``base: NAME`` (an experiment name or YAML path, a relative one read next to the file
    that names it) makes a config a variant of another: the
    base's data, then this file's keys merged over it (nested sections key by key), except
    ``algo``, which a variant that gives one replaces whole (another learner has other
    params)."""
    if path is None:
        source = "configs/experiments/p2_mhsa.yaml"
        data = load_yaml(Path(str(CONFIG_DIR / "experiments" / "p2_mhsa.yaml")), source)
    else:
        p = Path(path)
        if not p.is_file() and (CONFIG_DIR / "experiments" / f"{path}.yaml").is_file():
            p = Path(str(CONFIG_DIR / "experiments" / f"{path}.yaml"))  # (not a run folder)
        data, source = load_yaml(p), str(path)
    base = data.pop("base", None) if isinstance(data, dict) else None
    if base is None:
        return data, source
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{source}: base: expected an experiment name or path, got {base!r}")
    if base in seen or base == str(path):
        raise ConfigError(f"{source}: base: {base!r} extends itself (through {list(seen)})")
    if path is not None and Path(path).is_file() and not Path(base).is_absolute():
        beside = Path(path).parent / base  # a base path is read next to the file naming it
        if beside.is_file():
            base = str(beside)
    parent, _ = _experiment_data(base, (*seen, str(path)))
    if "algo" in data:
        parent = {k: v for k, v in parent.items() if k != "algo"}
    return _merge_experiment(parent, data), source


# experiment fields whose value is one opponent spec, a weighted pool {spec: weight} included:
# a later layer's value replaces the earlier one whole (a pool is one value, not a section)
WHOLE_VALUES = (("evader",), ("train", "opponent_run"))


def _merge_experiment(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """Experiment data ``top`` over ``base``: sections key by key, the two layers'
    ``scenario_overrides`` field by field (:func:`merge_scenario_overrides`), and an opponent
    (``evader``, ``train.opponent_run``) replaced whole, a weighted pool too."""
    out = deep_merge(base, top)
    lower, upper = base.get("scenario_overrides"), top.get("scenario_overrides")
    if isinstance(lower, dict) and isinstance(upper, dict):
        out["scenario_overrides"] = merge_scenario_overrides(lower, upper)
    for *sections, key in WHOLE_VALUES:
        src, dst = top, out
        for sec in sections:
            src = src.get(sec) if isinstance(src, dict) else None
            dst = dst.get(sec) if isinstance(dst, dict) else None
        if isinstance(src, dict) and key in src and isinstance(dst, dict):
            dst[key] = src[key]
    return out


def load_experiment(
    path: str | Path | None, overrides: dict[str, Any] | None = None
) -> ExperimentConfig:
    """An experiment from YAML (default: configs/experiments/p2_mhsa.yaml) plus overrides."""
    data, source = _experiment_data(path)
    if overrides:
        data = _merge_experiment(data, nest(overrides))
        source = f"{source} (with overrides)"
    cfg = from_dict(ExperimentConfig, data, source)
    try:  # validate the scenario part now, naming this experiment and the group
        load_scenario(cfg.scenario, cfg.scenario_overrides)
    except ConfigError as exc:
        if not cfg.scenario_overrides:
            raise
        raise ConfigError(f"{source}: scenario_overrides (on {cfg.scenario}): {exc}") from None
    return cfg
