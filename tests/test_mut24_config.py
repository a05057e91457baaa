"""Kill tests for the config mutants of the mut24 audit (/work/wt/mut24_findings.md): option ranges at their
bounds, and the coercion of option values."""
from __future__ import annotations

import pytest

from bevclassic.config import Range
from bevclassic.errors import ConfigError


def test_an_open_upper_bound_refuses_the_bound_itself():
    """CFG02: ``lt=1.0`` is ``< 1``: ``fine_min_coarse_ratio`` 1.0 would search no pair but the best one (and
    ``place_refine_min_ratio`` likewise), so the bound is open."""
    from bevclassic.retrieval.pyramid import PyramidRetriever

    r = Range(0.0, 1.0, hi_open=True)
    assert 0.0 in r and 0.999999 in r and 1.0 not in r
    assert 1.0 in Range(0.0, 1.0)
    with pytest.raises(ConfigError, match=r"fine_min_coarse_ratio: 1\.0 is out of range \(allowed: in \[0, 1\)\)"):
        PyramidRetriever.Config(fine_min_coarse_ratio=1.0)
    assert PyramidRetriever.Config(fine_min_coarse_ratio=0.99).fine_min_coarse_ratio == 0.99


def test_an_option_named_ratio_without_a_declared_range_is_a_unit_fraction():
    """CFG06: the name rules range the fields that declare none (a plugin's config too): ``ratio`` is in
    [0, 1]. No built-in stage has such a field today, so only a config of its own tells."""
    from dataclasses import dataclass

    from bevclassic.config import check_options

    @dataclass
    class Opts:
        ratio: float = 0.5

    check_options(Opts(1.0), "o")
    for bad in (1.5, -0.1):
        with pytest.raises(ConfigError, match=r"o\.ratio: .* is out of range \(allowed: in \[0, 1\]\)"):
            check_options(Opts(bad), "o")


def test_a_negative_channel_weight_is_refused_not_dropped():
    """FT01: a channel weight below 0 is an error naming the channel (weight 0 drops a channel on purpose;
    -0.5 silently dropping it hid a typo'd sign)."""
    from bevclassic.retrieval._features import parse_channels
    from bevclassic.retrieval.pyramid import PyramidRetriever

    assert [s.name for s in parse_channels({"drivable_area": 1.0, "walkway": 0.0})] == ["drivable_area"]
    with pytest.raises(ConfigError, match=r"channels\.walkway: weight must be a finite number >= 0, got -0\.5"):
        parse_channels({"drivable_area": 1.0, "walkway": -0.5})
    with pytest.raises(ConfigError, match="walkway"):
        PyramidRetriever.Config(channels={"drivable_area": 1.0, "walkway": -0.5})


def test_an_integer_option_without_a_rule_or_range_is_at_least_zero():
    """CFG07: an int field no name rule covers falls back to >= 0 (floats to any finite number):
    ``fine_wide_pairs`` -1 is refused, 0 (off) accepted."""
    from bevclassic.retrieval.pyramid import PyramidRetriever

    assert PyramidRetriever.Config(fine_wide_pairs=0).fine_wide_pairs == 0
    with pytest.raises(ConfigError, match=r"fine_wide_pairs: -1 is out of range \(allowed: in \[0, inf\)\)"):
        PyramidRetriever.Config(fine_wide_pairs=-1)


def test_a_config_built_directly_refuses_a_choice_it_does_not_offer():
    """CFG10: ``check_options`` checks ``Literal`` fields of a config built in Python (not only through
    ``from_mapping``): a feature aligner's ``model="affine"`` is no transform it fits."""
    from bevclassic.alignment.features import OrbAligner

    assert OrbAligner.Config(model="homography").model == "homography"
    with pytest.raises(ConfigError, match=r"aligner\[features\]\.model: 'affine' is not one of 'rigid', 'homography'"):
        OrbAligner.Config(model="affine")


def test_a_boolean_option_reads_text_true_and_false_spellings():
    """CFG12: a config file's ``"1"`` / ``"yes"`` / ``"true"`` is True and ``"0"`` / ``"no"`` / ``"false"``
    False (any case); other text is refused naming the key."""
    from bevclassic.config import from_mapping
    from bevclassic.retrieval.pyramid import PyramidRetriever

    def read(v):
        return from_mapping(PyramidRetriever.Config, {"coarse_subpixel": v}, where="r").coarse_subpixel

    got = [read(v) for v in ("1", "yes", "TRUE", "0", "no", "False", True, False)]
    assert got == [True] * 3 + [False] * 3 + [True, False]
    with pytest.raises(ConfigError, match=r"r\.coarse_subpixel: expected true/false, got 'on'"):
        read("on")


def test_a_fixed_length_option_refuses_a_value_too_many():
    """CFG14: a ``tuple[float, float]`` option (the fusion evidence pairs) given three values is an error, not
    cut to two (zip stops at the shorter)."""
    from dataclasses import dataclass

    from bevclassic.config import from_mapping

    @dataclass
    class Opts:
        pair: tuple[float, float] = (0.0, 0.0)

    assert from_mapping(Opts, {"pair": [1, 2]}).pair == (1.0, 2.0)
    for bad in ([1, 2, 3], [1]):
        with pytest.raises(ConfigError, match=rf"o\.pair: expected 2 values, got {len(bad)}"):
            from_mapping(Opts, {"pair": bad}, where="o")


def test_a_later_object_override_merges_into_the_earlier_keys():
    """CFG16: ``--set a.options.x=1 --set 'a.options={"y": 2}'`` keeps x (it was dropped without a word);
    a plain value in place of the earlier keys is a conflict."""
    from bevclassic.config import parse_overrides

    assert parse_overrides(["a.options.x=1", 'a.options={"y": 2}']) == {"a": {"options": {"x": 1, "y": 2}}}
    assert parse_overrides(["a.options.x=1", 'a.options={"x": 3}']) == {"a": {"options": {"x": 3}}}
    with pytest.raises(ConfigError, match="conflicts with an earlier one"):
        parse_overrides(["a.options.x=1", "a.options=5"])


def test_a_resolution_that_is_no_whole_multiple_of_the_map_s_is_refused():
    """FT09: a retrieval level at 1.2 m on a 0.5 m map would be block-averaged as 1.0 m (2 x 2 pixels) and
    its positions placed 20 % off: refused naming both resolutions."""
    from bevclassic.errors import InputError
    from bevclassic.retrieval._features import block_factor

    assert block_factor(2.0, 0.5, "r") == 4 and block_factor(0.3, 0.1, "r") == 3
    with pytest.raises(InputError, match=r"r: 1\.2 m/px is not a whole multiple of 0\.5 m/px"):
        block_factor(1.2, 0.5, "r")


def test_an_override_naming_another_stage_starts_from_its_own_options():
    """CFG17: ``--set aligner.name=orb`` on a preset with correlation options gives orb with its own defaults
    (correlation's options belong to correlation); naming the same stage again merges the options."""
    from bevclassic.config import apply_overrides

    base = {"aligner": {"name": "correlation", "options": {"a": 1}}, "top_k": 3}
    assert apply_overrides(base, {"aligner": {"name": "orb"}}) == {"aligner": {"name": "orb"}, "top_k": 3}
    same = apply_overrides(base, {"aligner": {"name": "correlation", "options": {"b": 2}}})
    assert same == {"aligner": {"name": "correlation", "options": {"a": 1, "b": 2}}, "top_k": 3}
    assert base == {"aligner": {"name": "correlation", "options": {"a": 1}}, "top_k": 3}


def test_an_override_s_value_may_hold_an_equals_sign():
    """CFG19: ``key=value`` splits at the first ``=``: a JSON value or a text holding one keeps it."""
    from bevclassic.config import parse_overrides

    assert parse_overrides(['a.b={"q": "x=y"}', "c=d=e"]) == {"a": {"b": {"q": "x=y"}}, "c": "d=e"}


def test_an_angle_option_without_a_declared_range_is_not_negative():
    """CFG20: options in degrees (``..._deg``) fall under the non-negative name rule: a heading separation of
    -5 deg would keep every heading mode."""
    from bevclassic.retrieval.pyramid import PyramidRetriever

    assert PyramidRetriever.Config(heading_separation_deg=0.0).heading_separation_deg == 0.0
    with pytest.raises(ConfigError, match=r"heading_separation_deg: -5\.0 is out of range \(allowed: in \[0, inf\)\)"):
        PyramidRetriever.Config(heading_separation_deg=-5.0)
