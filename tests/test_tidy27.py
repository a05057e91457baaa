"""tidy27: one check where two helpers did one job (eval/results/tidy27_notes.md). Each test of a behaviour change
fails on the code before it (main at 90a56a7)."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from bevclassic.errors import ConfigError


# --- item 5: the correlation retriever's channel weights are checked when its Config is made ----------------------
@pytest.mark.parametrize("channels, said", [
    ({"drivable_area": 1.0, "walkwy": 1.0}, "retriever[correlation].channels.walkwy: unknown class 'walkwy'"),
    ({"drivable_area": 1.0, "edge:roads": 1.0}, "retriever[correlation].channels.edge:roads: unknown class 'roads'"),
    ({"drivable_area": -0.5}, "retriever[correlation].channels.drivable_area: weight must be a finite number >= 0"),
    ({"drivable_area": 0.0, "divider": 0}, "retriever[correlation].channels: at least one channel needs a positive"),
])
def test_correlation_config_refuses_a_bad_channel_weight_when_made(channels, said):
    from bevclassic.config import from_mapping
    from bevclassic.retrieval.correlation import CorrelationRetriever

    with pytest.raises(ConfigError) as e:
        CorrelationRetriever.Config(channels=channels)
    assert said in str(e.value)
    with pytest.raises(ConfigError) as e:  # a --set or preset file's options: from_mapping builds the Config
        from_mapping(CorrelationRetriever.Config, {"channels": channels}, where="retriever[correlation]")
    assert said in str(e.value)


def test_correlation_config_nan_weight_and_good_channels():
    """NaN was refused at construction already (check_options' range); good channels keep their stage's specs."""
    from bevclassic.retrieval.correlation import CorrelationRetriever

    with pytest.raises(ConfigError, match=r"retriever\[correlation\]\.channels\.divider: nan is out of range"):
        CorrelationRetriever.Config(channels={"drivable_area": 1.0, "divider": math.nan})
    r = CorrelationRetriever(CorrelationRetriever.Config(channels={"drivable_area": 1.0, "divider": 0.0,
                                                                   "ped_crossing+stop_line": 0.5}))
    assert [(s.name, s.classes, s.weight) for s in r.specs] == [
        ("drivable_area", ("drivable_area",), 1.0), ("ped_crossing+stop_line", ("ped_crossing", "stop_line"), 0.5)]


@pytest.mark.parametrize("option, value", [("resolution", 0.0), ("max_candidates", 0), ("headings_per_candidate", 0),
                                           ("rotation_chunk", 0), ("supersample", 0)])
def test_correlation_config_ranges_are_check_options(option, value):
    """The Config's own 'must be positive' / '>= 1' checks were dead: check_options refused these first."""
    from bevclassic.retrieval.correlation import CorrelationRetriever

    with pytest.raises(ConfigError, match=rf"retriever\[correlation\]\.{option}: 0(\.0)? is out of range"):
        CorrelationRetriever.Config(**{option: value})
