"""The override parser (mjx_vcf.config.overrides): dotted overrides, coercion from text, dict
round trips, and the aliases a field accepts (Stable-Baselines3's HER spellings)."""

from __future__ import annotations

import dataclasses

import pytest

from mjx_vcf.config.her import HERConfig
from mjx_vcf.config.overrides import apply_overrides, canonical_path, coerce, from_dict
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.errors import ConfigError


@pytest.mark.parametrize(
    ("tp", "text", "value"),
    [
        (int, "1_000", 1000),
        (int, "1e3", 1000),
        (float, "0.95", 0.95),
        (bool, "off", False),
        (int | None, "none", None),
        (int | None, "3", 3),
        (tuple[int, ...], "42, 123", (42, 123)),
        (str | None, "null", None),
    ],
)
def test_text_is_read_as_the_field_type(tp, text, value):
    assert coerce(tp, text, "x") == value


@pytest.mark.parametrize(
    ("tp", "text", "message"),
    [
        (int, "1.5", "x: expected an integer, got '1.5'"),
        (int, "inf", "x: expected an integer, got 'inf'"),
        (int, True, "x: expected an integer, got True"),
        (bool, "maybe", "x: expected a boolean, got 'maybe'"),
        (float, "high", "x: expected a number, got 'high'"),
        (int | None, "lots", "x: cannot read 'lots'"),
    ],
)
def test_unreadable_text_is_a_config_error(tp, text, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        coerce(tp, text, "x")


def test_sb3_spellings_set_the_her_fields():
    base = TrainConfig.for_method("her")
    config = apply_overrides(base, {"her.n_sampled_goal": "2", "her.goal_selection_strategy": "final"})
    assert config.her == HERConfig(strategy="final", k=2)
    assert config == apply_overrides(base, {"her.k": "2", "her.strategy": "final"})
    assert config.her.relabel_probability == pytest.approx(2 / 3)  # SB3's k/(k+1) future fraction
    # Through the method preset too (how a grid spec's overrides reach a cell).
    assert TrainConfig.for_method("her", **{"her.n_sampled_goal": 8}).her.k == 8
    # And from a dict (a hand-written config); to_dict writes the field's own name.
    rebuilt = from_dict(HERConfig, {"n_sampled_goal": 3})
    assert rebuilt == HERConfig(k=3) and dataclasses.asdict(rebuilt) == {"strategy": "future", "k": 3}


def test_sb3_episode_strategy_is_refused_in_one_line():
    with pytest.raises(ConfigError) as e:
        apply_overrides(TrainConfig(), {"her.goal_selection_strategy": "episode"})
    line = str(e.value)
    assert "\n" not in line and "HER strategy 'episode' is not implemented" in line, line
    assert "valid: future, final, none" in line, line
    with pytest.raises(ConfigError, match="unknown HER strategy 'random'"):
        apply_overrides(TrainConfig(), {"her.goal_selection_strategy": "random"})


def test_a_field_given_by_its_name_and_an_alias_is_refused():
    with pytest.raises(ConfigError, match="her.k and her.n_sampled_goal name the same field her.k: give one"):
        apply_overrides(TrainConfig(), {"her.k": 2, "her.n_sampled_goal": 4})
    with pytest.raises(ConfigError, match="name the same field"):
        from_dict(HERConfig, {"k": 2, "n_sampled_goal": 4})


def test_every_bad_override_is_named_in_one_line():
    with pytest.raises(ConfigError) as e:
        apply_overrides(TrainConfig(), {"sac.gama": 1, "bogus.x": 2, "her.k": "1.5", "total_steps": "x"})
    line = str(e.value)
    for text in (
        "unknown field sac.gama (valid sac fields:",
        "unknown config field 'bogus.x'",
        "her.k: expected an integer, got '1.5'",
        "total_steps: expected an integer, got 'x'",
    ):
        assert text in line, line
    with pytest.raises(ConfigError, match="env has no fields to set"):
        apply_overrides(TrainConfig(), {"env.name": "x"})


def test_canonical_path_names_the_field_behind_an_alias():
    assert canonical_path(TrainConfig, "her.n_sampled_goal") == "her.k"
    assert canonical_path(TrainConfig, "her.goal_selection_strategy") == "her.strategy"
    assert canonical_path(TrainConfig, "sac.gamma") == "sac.gamma"
    assert canonical_path(TrainConfig, "nope.n_sampled_goal") == "nope.n_sampled_goal"
    assert canonical_path(TrainConfig, "env.n_sampled_goal") == "env.n_sampled_goal"


def test_from_dict_round_trips_every_method():
    from mjx_vcf.config.train import METHODS

    for method in METHODS:
        config = TrainConfig.for_method(method)
        assert TrainConfig.from_dict(config.to_dict()) == config, method
    with pytest.raises(ConfigError, match="unknown TrainConfig field.s.: bogus; valid: backend"):
        TrainConfig.from_dict({"bogus": 1})


def test_a_grid_spec_takes_the_sb3_spellings_and_hashes_the_same_cells():
    from mjx_vcf.experiments.grid import cells, spec

    def hashes(her: dict) -> list[str]:
        data = {
            "name": "aliases",
            "envs": ["FetchReach"],
            "methods": ["her", "per"],
            "seeds": [1],
            "total_steps": 400,
            "overrides": {"her": her},
        }
        return [c.config_hash for c in cells.plan(spec.spec_from_dict(data))]

    sb3 = hashes({"n_sampled_goal": 2, "goal_selection_strategy": "final"})
    assert sb3 == hashes({"k": 2, "strategy": "final"})
    assert sb3 != hashes({"k": 4, "strategy": "final"})
