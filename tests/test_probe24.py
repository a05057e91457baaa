"""Session 24, probe24: a demanding user's findings, each with the test that failed before its fix."""
from __future__ import annotations

import bz2
import gzip
import json
import math

import numpy as np
import pytest

from bevclassic.cli import main as cli_main
from bevclassic.errors import ConfigError, DatasetError, InputError


# --- a channel weight is a number: "0.5" and True are not -----------------------------------------------
@pytest.mark.parametrize("weights, words", [
    ({"drivable_area": "0.5"}, "drivable_area: weight must be a finite number >= 0, got '0.5'"),  # was 0.5
    ({"drivable_area": True}, "drivable_area: weight must be a finite number >= 0, got True"),  # was 1.0
    ({"drivable_area": None}, "drivable_area: weight must be a finite number >= 0, got None"),  # a TypeError
    ({"drivable_area": float("nan")}, "weight must be a finite number >= 0, got nan"),
    ({"drivable_area": -1}, "weight must be a finite number >= 0, got -1"),
    ([["drivable_area", 1.0]], "must map channel names to weights"),  # an AttributeError ('items')
    ({3: 1.0}, "a channel name is a string of class names, got 3"),  # an AttributeError ('startswith')
])
def test_channel_weights_must_be_numbers(weights, words):
    from bevclassic.retrieval._features import parse_channels

    with pytest.raises(ConfigError) as e:
        parse_channels(weights, where="retriever[pyramid].channels")
    assert words in str(e.value) and "retriever[pyramid].channels" in str(e.value)
    specs = parse_channels({"drivable_area": np.float32(0.5), "edge:divider": 2, "walkway": 0})
    assert [(s.name, s.weight) for s in specs] == [("drivable_area", 0.5), ("edge:divider", 2.0)]


def test_a_retriever_config_built_in_python_with_a_text_weight_is_refused():
    # a config read from a file or --set converts text to numbers first (config._coerce, as every float option);
    # a Config dataclass built in Python reaches parse_channels as it is
    from bevclassic.retrieval.pyramid import PyramidRetriever

    with pytest.raises(ConfigError, match=r"retriever\[pyramid\].channels.drivable_area: weight must be a finite"):
        PyramidRetriever(PyramidRetriever.Config(channels={"drivable_area": "1.0", "divider": 1.0}))


# --- one parser of a map's georeference sidecar: the index command reads it as the dataset reader does ------
@pytest.mark.parametrize("sidecar, key, words", [
    ({"bounds": [0, 0, 100, 100]}, "resolution_m", "missing required key"),  # was "must be a finite number, got None"
    ({"resolution_m": 0.5}, "bounds", "missing required key"),  # was "bounds must be 4 finite numbers ..., got None"
    ({"resolution_m": 0.5, "bounds": [0, 0, "100", 100]}, "bounds[2]", "must be a finite number, got '100'"),
    ({"resolution_m": 0.5, "bounds": [100, 0, 0, 100]}, "bounds", "needs x_max > x_min"),
])
def test_index_and_the_dataset_reader_say_the_same_of_a_bad_sidecar(tmp_path, capsys, sidecar, key, words):
    from bevclassic.dataset import Dataset, DatasetWriter
    from bevclassic.raster import CLASSES, MapRaster, write_bitmask_png
    from bevclassic.geometry import MapFrame

    png = tmp_path / "town.png"
    write_bitmask_png(png, np.zeros((len(CLASSES), 200, 200), bool))
    png.with_suffix(".json").write_text(json.dumps(sidecar))
    assert cli_main(["index", str(png), "--out", str(tmp_path / "town.npz")]) == 1
    err = capsys.readouterr().err
    assert f"town.json, key '{key}': {words}" in err, err
    # the dataset reader's words for the same sidecar
    frame = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    with DatasetWriter(tmp_path / "ds", classes=CLASSES) as w:
        w.add_map("town", MapRaster(np.zeros((len(CLASSES), 200, 200), bool), CLASSES, frame))
    (tmp_path / "ds" / "maps" / "town.json").write_text(json.dumps(sidecar))
    with pytest.raises(DatasetError) as e:
        Dataset(tmp_path / "ds").map_frame("maps/town.png")
    assert e.value.key == key and words in str(e.value)
