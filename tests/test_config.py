"""The scenario record's groups and the flat keys of its earlier layout."""

from __future__ import annotations

import pytest

from shoal.config import (
    FLAT_KEYS,
    ConfigError,
    RewardConfig,
    ScenarioConfig,
    from_dict,
    load_experiment,
    load_scenario,
    merge_scenario_overrides,
    nest,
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
    # the preset's name and reward.kind in one layer of overrides (both orders): one error,
    # not the last one silently kept; the same kind twice holds
    for layer in ({"reward": "p1", "reward.kind": "p2"}, {"reward.kind": "p2", "reward": "p1"}):
        with pytest.raises(ConfigError, match=r"reward\.kind' given twice"):
            load_scenario("p2", layer)
    assert load_scenario("p2", {"reward": "p1", "reward.kind": "p1"}).reward.kind == "p1"
    # a group given as a mapping beside a dotted key of the same field: one error too
    for layer in ({"reward": {"kind": "p1"}, "reward.kind": "p2"},
                  {"reward.kind": "p2", "reward": {"kind": "p1"}}):  # fmt: skip
        with pytest.raises(ConfigError, match=r"reward\.kind' given twice"):
            load_scenario("p2", layer)
    group = {"kind": "p1"}
    c = load_scenario("p2", {"reward": group, "reward.alpha": 0.3})  # two fields: both hold
    assert (c.reward.kind, c.reward.alpha, group) == ("p1", 0.3, {"kind": "p1"})  # not changed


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


def test_layers_merge_field_by_field_the_later_winning_in_either_form():
    # the shipped experiments' flat boundary_weight, replaced by a grouped override
    cfg = load_experiment("p2_mhsa", {"scenario_overrides.reward.boundary_weight": 0.5})
    assert load_scenario(cfg.scenario, cfg.scenario_overrides).reward.boundary_weight == 0.5
    assert load_scenario("p2", {"reward": {"alpha": 0.3}}).reward.alpha == 0.3
    m = merge_scenario_overrides
    assert load_scenario("p2", m({"boundary_weight": 0.1}, {"reward.boundary_weight": 0.5})) == (
        load_scenario("p2", {"boundary_weight": 0.5})
    )
    assert m({"reward": {"kind": "p1", "capture_bonus": 100}}, {"capture_bonus": 7}) == {
        "reward": {"kind": "p1"}, "capture_bonus": 7
    }  # fmt: skip
    # the preset's shorthand is the kind, not the whole group
    assert m({"reward": "p1", "capture_bonus": 100}, {"reward": {"alpha": 0.3}})["reward"] == {
        "kind": "p1", "alpha": 0.3
    }  # fmt: skip
    kept = load_scenario(
        "p2", m({"reward": {"kind": "p1", "capture_bonus": 100}}, {"reward": "p2"})
    )
    assert (kept.reward.kind, kept.reward.capture_bonus) == ("p2", 100.0)
    # in one layer, the preset beside a field of its group holds in either order
    assert m({"reward.alpha": 0.3, "reward": "p1"}) == {"reward": {"alpha": 0.3, "kind": "p1"}}
    # flat layers stay flat (a run's saved config keeps its form)
    assert m({"actions": "discrete", "boundary_weight": 0.1}, {"n_pursuers": 5}) == {
        "actions": "discrete", "boundary_weight": 0.1, "n_pursuers": 5
    }  # fmt: skip


def test_a_base_experiment_and_its_variant_merge_their_scenario_overrides(tmp_path):
    base = tmp_path / "base.yaml"
    base.write_text("name: b\nscenario: p2\nscenario_overrides: {reward: p1, capture_bonus: 100}\n")
    variant = tmp_path / "variant.yaml"
    variant.write_text(f"base: {base}\nname: v\nscenario_overrides: {{reward: {{alpha: 0.3}}}}\n")
    cfg = load_experiment(variant)
    r = load_scenario(cfg.scenario, cfg.scenario_overrides).reward
    assert (r.kind, r.capture_bonus, r.alpha) == ("p1", 100.0, 0.3)


def test_loading_a_scenario_leaves_the_callers_data_alone():
    overrides = {"reward": {"alpha": 0.3}, "capture_bonus": 100.0}
    load_scenario("p2", overrides)
    assert overrides == {"reward": {"alpha": 0.3}, "capture_bonus": 100.0}


def test_a_group_passed_as_its_record():
    c = load_scenario("p2", {"reward": RewardConfig(kind="p1")})
    assert c.reward == RewardConfig(kind="p1")


def test_a_value_never_silently_replaces_a_section():
    with pytest.raises(ConfigError, match="is a section"):
        nest({"train.total_episodes": 5, "train": 3})
