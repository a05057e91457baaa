"""Strict configs: unknown keys raise with a hint; partial nested overrides keep defaults."""
from dataclasses import dataclass, field

import pytest

from bevclassic.config import from_mapping, parse_overrides, to_mapping
from bevclassic.errors import ConfigError


@dataclass
class Weights:
    road: float = 1.0
    paint: float = 1.0


@dataclass
class Table:
    day: Weights = field(default_factory=Weights)
    night: Weights = field(default_factory=lambda: Weights(road=0.1, paint=0.2))
    name: str = "x"
    levels: tuple[float, ...] = (2.0, 1.0)
    origin_xy: tuple[float, int] = (0.5, 3)


def test_unknown_key_names_the_key_and_the_closest_one():
    with pytest.raises(ConfigError, match=r"table\.night: unknown key 'piant'; did you mean 'paint'"):
        from_mapping(Table, {"night": {"piant": 1.0}}, where="table")


def test_partial_nested_override_keeps_that_fields_defaults():
    cfg = from_mapping(Table, parse_overrides(["night.paint=0.5"]))
    assert cfg.night == Weights(road=0.1, paint=0.5)   # road stays the *night* default
    assert cfg.day == Weights()


def test_types_are_coerced_or_rejected():
    cfg = from_mapping(Table, {"levels": "4,2", "day": {"road": 2}})
    assert cfg.levels == (4.0, 2.0) and cfg.day.road == 2.0
    with pytest.raises(ConfigError, match=r"config\.day\.road: expected a number"):
        from_mapping(Table, {"day": {"road": "high"}})
    assert to_mapping(from_mapping(Table, to_mapping(cfg))) == to_mapping(cfg)


def test_fixed_length_tuples_coerce_each_value_to_its_own_type():
    cfg = from_mapping(Table, {"origin_xy": [2, "7"]})
    assert cfg.origin_xy == (2.0, 7) and type(cfg.origin_xy[0]) is float and type(cfg.origin_xy[1]) is int
    # A nested override round-trips the defaults of its neighbours unchanged.
    assert from_mapping(Table, to_mapping(Table())).origin_xy == (0.5, 3)
    with pytest.raises(ConfigError, match=r"config\.origin_xy: expected 2 values, got 3"):
        from_mapping(Table, {"origin_xy": [1, 2, 3]})
