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


# --- option ranges (issue 15): one validator for every int/float option ------------------
def test_nan_and_negative_stage_options_are_refused_naming_key_and_range(tmp_path, capsys):
    from bevclassic.cli import main
    from test_pipeline import make_planted_dataset

    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=2, seed=3)
    for value, shown in (("NaN", "nan"), ("-5", "-5.0"), ("Infinity", "inf")):
        out = tmp_path / f"run{value}"
        assert main(["eval", str(ds), "--out", str(out), "--quiet",
                     "--set", f"retriever.options.edge_sigma_m={value}"]) == 2
        err = capsys.readouterr().err
        assert f"retriever[pyramid].edge_sigma_m: {shown} is out of range (allowed: in [0, 50])" in err, err
        assert not (out / "config.json").exists()  # NaN never reaches config.json


@pytest.mark.parametrize("kind,name,options,match", [
    ("retriever", "pyramid", {"coarse_resolution": 0}, r"coarse_resolution: 0\.0 is out of range \(allowed: in \(0, inf\)\)"),
    ("retriever", "correlation", {"min_valid_fraction": 1.5}, r"min_valid_fraction: 1\.5 .*in \[0, 1\]"),
    ("retriever", "pyramid", {"max_candidates": 0}, r"max_candidates: 0 .*in \[1, inf\)"),
    ("aligner", "correlation", {"resolutions": [2.0, float("nan")]}, r"resolutions\[1\]: nan"),
    ("aligner", "correlation", {"hypotheses": 0}, r"hypotheses: 0 .*in \[1, inf\)"),
    ("aligner", "correlation", {"exclusion_m": -1}, r"exclusion_m: -1\.0 .*in \[0, inf\)"),
    ("aligner", "correlation", {"class_weights": {"walkway": float("nan")}}, r"class_weights\.walkway: nan"),
    ("aligner", "correlation", {"hypotheses": 2.5}, r"hypotheses: expected an integer, got 2\.5"),
    ("aligner", "correlation", {"hypotheses": 10 ** 400}, r"hypotheses: 1000.* is out of range"),
    ("aligner", "orb", {"mutual": 1}, r"mutual: expected true/false, got 1"),
    ("aligner", "orb", {"ratio": True}, r"ratio: expected a number, got True"),
    ("segmenter", "lidar", {"bev": {"ground_tol_m": -0.1}}, r"segmenter\[lidar\]\.bev\.ground_tol_m: -0\.1"),
    ("segmenter", "fusion", {"day": {"camera": {"divider": [3.5, float("inf")]}}}, r"divider\[1\]: inf"),
    ("retriever", "pyramid", {"channels": {"walkway": float("nan")}}, r"channels\.walkway: nan"),
])
def test_every_stage_option_is_range_checked(kind, name, options, match):
    from bevclassic.registry import create

    with pytest.raises(ConfigError, match=match):
        create(kind, name, options)


def test_signed_options_and_int_valued_floats_stay_accepted():
    from bevclassic.registry import create

    # a negative marking margin / channel area switches a test off; ground_z_m is a coordinate
    assert create("retriever", "pyramid", {"marking_margin_m": -1, "min_channel_area_m2": -1.0}).config.marking_margin_m == -1
    assert create("segmenter", "camera", {"ipm": {"ground_z_m": -0.3}}).config.ipm.ground_z_m == -0.3
    assert create("aligner", "correlation", {"hypotheses": 3.0}).config.hypotheses == 3


def test_defaults_of_every_registered_stage_and_preset_pass_their_ranges():
    from bevclassic import registry
    from bevclassic.learned.train import TrainConfig
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import PRESETS, resolve

    for kind in registry.KINDS:
        for name in registry.available(kind):
            cls = registry.get(kind, name).cls.Config
            assert from_mapping(cls, to_mapping(cls())) == cls()
    for cls in (LocalizerConfig, TrainConfig):
        assert to_mapping(from_mapping(cls, to_mapping(cls()))) == to_mapping(cls())
    for p in PRESETS:
        _, cfg = resolve(p)
        for kind in registry.KINDS:
            from_mapping(registry.get(kind, cfg[kind]["name"]).cls.Config, cfg[kind]["options"])


def test_declared_range_overrides_the_name_rule():
    from bevclassic.config import check_options, option

    @dataclass
    class Opts:
        offset_m: float = option(0.0, ge=-10.0, le=10.0)
        gain: float = option(1.0, gt=0.0)

    assert from_mapping(Opts, {"offset_m": -3}).offset_m == -3.0
    with pytest.raises(ConfigError, match=r"config\.offset_m: 11\.0 is out of range \(allowed: in \[-10, 10\]\)"):
        from_mapping(Opts, {"offset_m": 11})
    with pytest.raises(ConfigError, match=r"gain: 0\.0 .*\(0, inf\)"):
        from_mapping(Opts, {"gain": 0})
    with pytest.raises(ConfigError, match=r"o\.gain: -1"):
        check_options(Opts(gain=-1), "o")


def test_plugins_lists_each_options_range(capsys):
    from bevclassic.cli import main
    from bevclassic.registry import describe

    pyramid = next(r for r in describe("retriever") if r["name"] == "pyramid")
    assert pyramid["ranges"]["edge_sigma_m"] == "in [0, 50]" and pyramid["ranges"]["coarse_resolution"] == "in (0, inf)"
    lidar = next(r for r in describe("segmenter") if r["name"] == "lidar")
    assert lidar["ranges"]["bev.ground.plane_iterations"] == "in [1, inf)"  # 0 iterations is refused (probe15)
    assert main(["plugins"]) == 0
    assert "      min_valid_fraction = 0.02   (in [0, 1])" in capsys.readouterr().out
