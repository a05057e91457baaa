"""Dataset format v1: a dataset written by hand from the format document alone must load,
and every kind of bad input must fail with a message naming the file, line and key."""
import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from bevclassic.dataset import (Dataset, DatasetWriter, Prediction, PredictionWriter, Sample,
                                read_predictions, validate_dataset)
from bevclassic.errors import DatasetError, InputError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.raster import CLASSES, MapRaster, render_query


def _hand_made(root, *, version=1, sample_lines=None, map_shape=(400, 600)):
    """Write a dataset with plain json/cv2 calls, as a third party would from the document."""
    (root / "maps").mkdir(parents=True)
    (root / "queries").mkdir()
    (root / "dataset.json").write_text(json.dumps({
        "format": "bevclassic-dataset", "version": version,
        "classes": ["drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider"],
        "grid_cells": 10}))
    m = np.zeros(map_shape, np.uint8)
    m[150:250, :] |= 1            # an east-west road (drivable_area, bit 0)
    m[195:205, 100:110] |= 1 << 5  # a divider blob (bit 5)
    m[100:150, 300:340] |= 1 << 2  # walkway (bit 2)
    cv2.imwrite(str(root / "maps" / "town.png"), m)
    # 600 x 400 px at 0.5 m/px: 300 m x 200 m starting at (1000, 2000)
    (root / "maps" / "town.json").write_text(json.dumps({"resolution_m": 0.5, "bounds": [1000, 2000, 1300, 2200]}))
    q = np.zeros((200, 200), np.uint8)
    q[:, 80:120] = 1
    cv2.imwrite(str(root / "queries" / "s0.png"), q)
    cv2.imwrite(str(root / "queries" / "s0_prev.png"), q)
    lines = sample_lines if sample_lines is not None else [
        {"id": "s0", "map": "maps/town.png", "window": [1000, 2000, 1200, 2200],
         "pose": {"x": 1100.0, "y": 2100.0, "yaw": 0.0}, "query": "queries/s0.png",
         "query_resolution_m": 0.5,
         "history": [{"query": "queries/s0_prev.png", "rel_pose": {"x": -5.0, "y": 0.0, "yaw": 0.0}}],
         "context": {"night": True, "rain": False}, "future_key": {"anything": 1}},
        {"id": "s1", "map": "maps/town.png", "pose": {"x": 1150.0, "y": 2100.0, "yaw": 3.1},
         "query": "queries/s0.png"},
    ]
    with open(root / "samples.jsonl", "w") as f:
        for ln in lines:
            f.write((ln if isinstance(ln, str) else json.dumps(ln)) + "\n")
    return root


def test_hand_made_dataset_validates_and_loads(tmp_path):
    root = _hand_made(tmp_path / "ds")
    ds, errors, summary = validate_dataset(root)
    assert errors == []
    assert summary["samples"] == 2 and summary["maps"] == 1
    assert summary["optional_fields"]["history"] == 1 and summary["contexts"]["night"] == 1
    s0 = ds["s0"]
    assert s0.extra == {"future_key": {"anything": 1}}  # unknown keys kept, ignored
    window, grid = ds.load_window(s0)
    assert window.frame.bounds == (1000.0, 2000.0, 1200.0, 2200.0) and window.layers.shape == (6, 400, 400)
    # map row 0 is the north edge: the road rows 150-250 are y in (2125, 2175]
    assert window.layer("drivable_area")[200, 50] and not window.layer("drivable_area")[100, 50]
    assert window.frame.to_world([50.5, 200.5])[1] == pytest.approx(2099.75)
    assert grid.cell_of((s0.pose.x, s0.pose.y)) == (5, 5)
    q = ds.load_query(s0)
    assert q.shape == (200, 200) and q.resolution == 0.5 and q.valid.all()
    (hq, rel), = ds.load_history(s0)
    assert rel == Pose2D(-5.0, 0.0, 0.0)
    # no window -> the whole map
    assert ds.grid(ds["s1"]).window == (1000.0, 2000.0, 1300.0, 2200.0)


def _expect_error(root, *, file_part, line=None, key=None, match=None):
    _, errors, _ = validate_dataset(root)
    assert len(errors) >= 1, "expected a validation error"
    msg = errors[0]
    assert file_part in msg, msg
    if line is not None:
        assert f":{line}" in msg, msg
    if key is not None:
        assert f"'{key}'" in msg, msg
    if match is not None:
        assert match in msg, msg
    return msg


def test_broken_json_line_names_file_and_line(tmp_path):
    lines = [{"id": "a", "map": "maps/town.png", "query": "queries/s0.png"}, '{"id": "b", "map": ']
    root = _hand_made(tmp_path / "ds", sample_lines=lines)
    _expect_error(root, file_part="samples.jsonl", line=2, match="malformed JSON")


def test_missing_map_file_names_line_and_key(tmp_path):
    lines = [{"id": "a", "map": "maps/town.png", "query": "queries/s0.png"},
             {"id": "b", "map": "maps/nowhere.png", "query": "queries/s0.png"}]
    root = _hand_made(tmp_path / "ds", sample_lines=lines)
    _expect_error(root, file_part="samples.jsonl", line=2, key="map", match="nowhere.png")


def test_wrong_size_map_raster(tmp_path):
    root = _hand_made(tmp_path / "ds", map_shape=(400, 500))
    _expect_error(root, file_part="town.png", match="sidecar bounds")


def test_unknown_format_version(tmp_path):
    root = _hand_made(tmp_path / "ds", version=2)
    _expect_error(root, file_part="dataset.json", key="version", match="unsupported format version 2")


@pytest.mark.parametrize("bad, key", [
    ({"id": "a", "map": "maps/town.png", "query": "queries/s0.png", "pose": {"x": 1, "y": 2}}, "pose.yaw"),
    ({"id": "a", "map": "maps/town.png", "query": "queries/s0.png",
      "pose": {"x": 1, "y": 2, "yaw": "north"}}, "pose.yaw"),
    ({"id": "a", "map": "maps/town.png"}, "query"),
    ({"map": "maps/town.png", "query": "queries/s0.png"}, "id"),
    ({"id": "a", "map": "maps/town.png", "query": "queries/s0.png", "window": [0, 0, 10]}, "window"),
    ({"id": "a", "map": "maps/town.png", "query": "queries/missing.png"}, "query"),
    ({"id": "a", "map": "maps/town.png", "query": "queries/s0.png", "window": [0, 0, 100, 100]}, "window"),
    ({"id": "a", "map": "maps/town.png", "query": "queries/s0.png", "context": {"night": "yes"}}, "context.night"),
    ({"id": "a", "map": "maps/town.png", "query": "queries/s0.png",
      "sensors": {"lidar": "x.bin", "lidar_format": "las"}}, "sensors.lidar_format"),
])
def test_bad_fields_are_named(tmp_path, bad, key):
    root = _hand_made(tmp_path / "ds", sample_lines=[bad])
    _expect_error(root, file_part="samples.jsonl", line=1, key=key)


def test_nan_pose_is_rejected(tmp_path):
    root = _hand_made(tmp_path / "ds", sample_lines=[
        '{"id": "a", "map": "maps/town.png", "query": "queries/s0.png", "pose": {"x": NaN, "y": 0, "yaw": 0}}'])
    _expect_error(root, file_part="samples.jsonl", line=1, key="pose.x", match="finite")


def test_writer_round_trip(tmp_path):
    frame = MapFrame((0.0, 0.0, 400.0, 300.0), 0.5)
    layers = np.zeros((6,) + frame.shape, bool)
    layers[0, 250:350, :] = True
    layers[5, 299:301, ::10] = True
    m = MapRaster(layers, CLASSES, frame)
    pose = Pose2D(200.0, 125.0, 0.3)
    q = render_query(m, pose, EgoFrame.square(100.0, 0.5))
    q = type(q)(q.layers, q.classes, q.frame, q.valid & (np.arange(200)[None, :] > 20))
    with DatasetWriter(tmp_path / "w", grid_cells=10) as w:
        rel = w.add_map("town", m)
        qrel, vrel = w.write_query("a", q)
        w.add_sample(Sample("a", rel, window=(0.0, 0.0, 300.0, 300.0), pose=pose, query=qrel, query_valid=vrel))
    ds, errors, _ = validate_dataset(tmp_path / "w")
    assert errors == []
    back = ds.load_query(ds["a"])
    np.testing.assert_array_equal(back.valid, q.valid)
    np.testing.assert_array_equal(back.layers > 0.5, (q.layers > 0.5) & q.valid[None])
    np.testing.assert_array_equal(ds.load_map("maps/town.png").layers, layers)
    with pytest.raises(FileExistsError):
        DatasetWriter(tmp_path / "w")


def test_predictions_resume_and_torn_tail(tmp_path):
    path = tmp_path / "run" / "predictions.jsonl"
    with PredictionWriter(path) as w:
        w.write(Prediction("a", (1, 2), Pose2D(1.0, 2.0, 0.1), 0.9, True, 0.01))
        w.write(Prediction("b", (3, 4), None, 0.1, False, 0.02, {"reason": "no inliers"}))
    with open(path, "a") as f:
        f.write('{"id": "c", "cell": [0, ')   # killed mid-write
    with pytest.raises(InputError, match=":3"):
        read_predictions(path)
    w = PredictionWriter(path)  # resume repairs the torn line and keeps finished ones
    assert set(w.done) == {"a", "b"}
    w.write(Prediction("c", (0, 0), Pose2D(0.0, 0.0, 0.0)))
    w.close()
    preds = read_predictions(path)
    assert set(preds) == {"a", "b", "c"} and preds["b"].ok is False and preds["b"].extra["reason"] == "no inliers"
    assert preds["a"].pose.yaw == pytest.approx(0.1)


def test_validate_cli_exit_codes(tmp_path):
    good = _hand_made(tmp_path / "good")
    r = subprocess.run([sys.executable, "-m", "bevclassic", "validate", str(good)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "samples   2" in r.stdout
    bad = _hand_made(tmp_path / "bad", version=7)
    r = subprocess.run([sys.executable, "-m", "bevclassic", "validate", str(bad)], capture_output=True, text=True)
    assert r.returncode == 1 and "dataset.json" in r.stderr and "version" in r.stderr
    r = subprocess.run([sys.executable, "-m", "bevclassic", "validate"], capture_output=True, text=True)
    assert r.returncode == 2
    r = subprocess.run([sys.executable, "-m", "bevclassic", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("bevclassic ")
