"""The scenario record's groups and the flat keys of its earlier layout."""

from __future__ import annotations

import pytest

from shoal.config import (
    FLAT_KEYS,
    ConfigError,
    ScenarioConfig,
    from_dict,
    load_scenario,
    scenario_tree,
    to_dict,
)
from shoal.env.core import PursuitEnv


def _odd_value(value):
    """A valid value other than ``value`` (for a field of that type)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, float):
        return value * 0.5 + 0.25
    if isinstance(value, tuple):
        return tuple(v * 0.9 for v in value)
    return value


@pytest.mark.parametrize("key", sorted(FLAT_KEYS))
def test_every_flat_key_sets_its_field_in_its_group(key):
    path = FLAT_KEYS[key]
    default = ScenarioConfig().value(key)
    value = {
        "model": "tracked",
        "dynamics_weights": "w.pt",
        "actuation_team": "evader",
        "distance_term": "nearest",
        "randomize_lag_s": (0.0, 0.5),
    }.get(key, _odd_value(default))
    assert value != default, key
    flat = load_scenario("p2", {key: value})
    nested: dict = {}
    node = nested
    for part in path[:-1]:
        node = node.setdefault(part, {})
    node[path[-1]] = value
    grouped = load_scenario("p2", nested)
    assert flat == grouped and flat.value(key) == value
    assert flat.value(".".join(path)) == value


def test_a_group_given_in_part_keeps_its_other_defaults():
    c = load_scenario("p2", {"robots": {"evader": {"speed_factor": 1.0}}, "reward": "p1"})
    assert c.robots.evader.speed_factor == 1.0
    assert (c.robots.evader.omega_max, c.robots.evader.yaw_factor) == (1.2, 1.33)
    assert c.robots.pursuer == ScenarioConfig().robots.pursuer
    assert c.reward.kind == "p1" and c.reward.alpha == ScenarioConfig().reward.alpha


def test_a_field_given_both_ways_with_two_values_is_one_error():
    with pytest.raises(ConfigError, match=r"reward\.alpha given twice"):
        scenario_tree({"alpha": 0.2, "reward": {"alpha": 0.3}}, "x.yaml")
    # the same value twice is accepted; a later layer overrides an earlier one's flat key
    assert scenario_tree({"alpha": 0.2, "reward": {"alpha": 0.2}}) == {"reward": {"alpha": 0.2}}
    c = load_scenario({"reward": {"alpha": 0.3}}, {"alpha": 0.2})
    assert c.reward.alpha == 0.2


def test_the_flat_layout_of_a_saved_scenario_still_loads():
    """A scenario written by an earlier release (one flat record) gives the same record."""
    c = load_scenario("p1")
    flat = {}
    for key, value in to_dict(c).items():
        if isinstance(value, dict) and key in ("robots", "reward", "spawn"):
            continue
        flat[key] = value
    for key, path in FLAT_KEYS.items():
        flat[key] = to_dict(c.value(".".join(path)))
    flat["reward"] = c.reward.kind
    assert from_dict(ScenarioConfig, flat, "old checkpoint") == c
    # and an env state saved with it (the engine's "task") loads into today's env
    env = PursuitEnv(c, num_envs=2)
    env.reset(seed=0)
    state = env.state_dict()
    state["task"] = flat
    other = PursuitEnv(c, num_envs=2)
    other.load_state_dict(state)
    assert other.cfg == c


def test_replace_takes_flat_keys_and_groups():
    c = ScenarioConfig()
    assert c.replace(evader_speed_factor=1.0).robots.evader.speed_factor == 1.0
    assert c.replace(spawn={"min_separation": 1.0}).spawn.min_separation == 1.0
    assert c.replace(reward=c.reward).reward == c.reward
    assert c.replace(reward="p1").reward.kind == "p1"
    assert c.replace() is c


def test_an_old_attribute_names_its_new_place():
    with pytest.raises(AttributeError, match=r"scenario\.robots\.evader\.speed_factor"):
        _ = ScenarioConfig().evader_speed_factor
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = ScenarioConfig().nope


def test_messages_name_the_flat_key_beside_the_field():
    with pytest.raises(
        ConfigError, match=r"robots\.pursuer\.speed_factor \(pursuer_speed_factor\)"
    ):
        load_scenario("p2", {"pursuer_speed_factor": 0.0})
    with pytest.raises(ConfigError, match=r"did you mean 'capture_radius'"):
        load_scenario("p2", {"capture_radius_m": 0.3})
