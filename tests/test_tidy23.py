"""Session 23's leftovers (eval/results/tidy23_notes.md): the last copies of shared checks, helpers and imports.
Each test fails on the code before its change."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.errors import InputError


# --- review22a #18: one "finite number, not a bool or string" check -----------------------------------------
def test_a_pose_reads_any_finite_number_and_refuses_an_integer_past_float_range_by_name():
    from bevclassic.geometry import Pose2D

    # numpy's integers are numbers, as they are for the dataset reader and the grid
    assert Pose2D.from_dict({"x": np.int64(3), "y": 1.5, "yaw": 0}) == Pose2D(3.0, 1.5, 0.0)
    # math.isfinite(10 ** 400) raised OverflowError, a traceback instead of the key
    with pytest.raises(InputError) as e:
        Pose2D.from_dict({"x": 10 ** 400, "y": 0, "yaw": 0}, file="s.jsonl", line=4)
    assert e.value.key == "pose.x" and e.value.line == 4 and "finite number" in e.value.reason
    for bad in (True, "1.0", math.nan):
        with pytest.raises(ValueError, match="finite number"):
            Pose2D(bad, 0.0, 0.0)  # True was the pose x = 1


@pytest.mark.parametrize("value", [True, "0.5", math.inf, 0, -1])
def test_a_positive_number_for_a_raster_is_no_bool_and_no_text(value):
    from bevclassic.builders.from_map import check_cell_m
    from bevclassic.vector.rasterize import check_resolution

    # positive_finite took True as 1.0 and "0.5" as 0.5, where every other reader refuses them
    with pytest.raises(InputError) as e:
        check_resolution(value, key="--res")
    assert e.value.key == "--res" and "positive number" in e.value.reason
    with pytest.raises(InputError):
        check_cell_m(value, 0.5)
    assert check_resolution(np.float32(0.5)) == 0.5


def test_a_limit_from_the_environment_is_still_read_from_its_text(monkeypatch):
    from bevclassic.raster import MAX_RASTER_ENV, max_raster_mb
    from bevclassic.vector._file_limit import MAX_MAP_FILE_ENV, _LIMIT

    monkeypatch.setenv(MAX_RASTER_ENV, " 512 ")
    assert max_raster_mb() == 512.0
    monkeypatch.setenv(MAX_MAP_FILE_ENV, "64")
    assert _LIMIT.get() == 64.0
    for text in ("lots", "-3"):  # named as the variable holds it
        monkeypatch.setenv(MAX_RASTER_ENV, text)
        with pytest.raises(InputError) as e:
            max_raster_mb()
        assert e.value.key == MAX_RASTER_ENV and f"got {text!r}" in e.value.reason


def test_icp_and_ransac_settings_are_numbers_not_bools():
    from bevclassic.alignment.ransac import ransac_fit
    from bevclassic.lidar.icp import IcpConfig

    with pytest.raises(ValueError, match="voxel_m"):
        IcpConfig(voxel_m=True)
    with pytest.raises(ValueError, match="max_distances_m"):
        IcpConfig(max_distances_m=(3.0, "1"))  # a TypeError from math.isfinite("1")
    assert IcpConfig(voxel_m=np.float64(0.5)).voxel_m == 0.5
    pts = np.zeros((4, 2))
    with pytest.raises(ValueError, match="threshold"):
        ransac_fit(pts, pts, model="rigid", threshold=True, iterations=10)


# --- review22a #9: one inside-the-map test for a frame and for an index (which holds no pixel size) ---------
def test_a_window_a_rounding_past_the_map_is_inside_it_for_the_frame_and_the_index_alike():
    from bevclassic.geometry import MapFrame, bounds_within
    from bevclassic.retrieval.pyramid import PyramidRetriever
    from bevclassic.retrieval.pyramid_index import PyramidMapIndex
    from bevclassic.grid import SearchGrid

    frame = MapFrame((0.0, 0.0, 500.0, 500.0), 0.5)
    for over, inside in ((5e-7, True), (5e-6, False)):
        window = (0.0, -over, 500.0 + over, 500.0)
        assert bounds_within(window, frame.bounds) is inside and frame.contains(window) is inside
    r = PyramidRetriever(PyramidRetriever.Config())
    index = PyramidMapIndex.__new__(PyramidMapIndex)  # only its bounds and channels are read before the test
    object.__setattr__(index, "map_bounds", frame.bounds)
    object.__setattr__(index, "channels", tuple(s.name for s in r.specs))
    with pytest.raises(InputError, match="not inside the indexed map"):
        r.view(index, SearchGrid((0.0, -5e-6, 500.0, 500.0), 10))


# --- review22a #29: a simulated sweep streams into the one atomic writer ------------------------------------
def test_a_simulated_sweep_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    import io

    from bevclassic.lidar.io import PointCloud
    from bevclassic.lidar.simulate import _save_npy

    rng = np.random.default_rng(0)
    cloud = PointCloud(rng.normal(size=(500, 3)).astype(np.float32), intensity=rng.random(500).astype(np.float32))
    path = tmp_path / "sensors" / "s0.npy"
    _save_npy(path, cloud)
    want = io.BytesIO()
    np.save(want, np.c_[cloud.xyz, cloud.intensity, np.zeros(500, np.float32)].astype(np.float32))
    assert path.read_bytes() == want.getvalue()

    def torn(f, arr):  # half a file, then a full disk
        f.write(b"\x93NUMPY half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "save", torn)
    with pytest.raises(OSError) as e:
        _save_npy(path, PointCloud(np.zeros((3, 3), np.float32)))
    assert str(path) in str(e.value)
    assert path.read_bytes() == want.getvalue() and [p.name for p in path.parent.iterdir()] == ["s0.npy"]


# --- review22a #22: shapely loads with the vector functions that use it, not with the package ---------------
def test_importing_the_vector_package_does_not_load_shapely():
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, bevclassic.vector, bevclassic.vector.osm, bevclassic.vector.lanelet2, bevclassic.vector.demo; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'shapely'))")
    root = str(Path(__file__).resolve().parents[1])
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, check=True, cwd=root,
                         env={**os.environ, "PYTHONPATH": root}).stdout
    assert out.strip() == "[]", out
    from bevclassic.vector.demo import demo_map

    vmap = demo_map()  # and each function finds it when it needs it
    assert vmap.area("drivable_area").area > 0 and vmap.query((290.0, 290.0, 310.0, 310.0))


# --- the index command reads a lone map's sidecar with the dataset reader's parser (read_georeference) --
@pytest.mark.parametrize("sidecar, key, fragment", [
    ([0, 0, 100, 100], None, "must be a JSON object"),  # d.get: an AttributeError traceback
    ({"resolution_m": 0.5, "bounds": [0, 0, 100.2, 100]}, "bounds", "not a whole number of 0.5 m"),  # ValueError
    ({"resolution_m": True, "bounds": [0, 0, 100, 100]}, "resolution_m", "finite number"),
    ({"resolution_m": 0.5, "bounds": [0, 0, 100]}, "bounds", "must be [x_min, y_min, x_max, y_max]"),
])
def test_index_of_a_map_png_names_its_sidecar_and_key(tmp_path, capsys, sidecar, key, fragment):
    import json

    from bevclassic.cli import main
    from bevclassic.cli.index import _load_map_png
    from bevclassic.errors import DatasetError
    from bevclassic.raster import CLASSES, write_bitmask_png

    png = tmp_path / "town.png"
    write_bitmask_png(png, np.zeros((len(CLASSES), 200, 200), bool))
    png.with_suffix(".json").write_text(json.dumps(sidecar))
    with pytest.raises(DatasetError) as e:
        _load_map_png(png, CLASSES)
    assert str(e.value.file) == str(png.with_suffix(".json")) and e.value.key == key and fragment in e.value.reason
    assert main(["index", str(png), "--out", str(tmp_path / "town.npz")]) == 1
    err = capsys.readouterr().err
    assert "town.json" in err and "Traceback" not in err, err


# --- probe23: a query whose edge is no whole multiple of the retriever's pixels ----------------------------
@pytest.mark.parametrize("crop, qres, want", [
    ((100, 100), 0.5, "query 100 x 100 px at 0.5 m/px is 50 m x 50 m, not a whole number of the retriever's 4 m "
                      "pixels (an edge of 48 m (96 px) or 52 m (104 px) would be"),
    ((200, 200), 0.25, "query 200 x 200 px at 0.25 m/px is 50 m x 50 m, not a whole number of the retriever's 4 m "
                       "pixels (an edge of 48 m (192 px) or 52 m (208 px) would be"),
    ((200, 100), 0.5, "query 100 x 200 px at 0.5 m/px is 50 m x 100 m, not a whole number of the retriever's 4 m "
                      "pixels (a width of 48 m (96 px) or 52 m (104 px) would be"),
])
def test_a_query_of_no_whole_number_of_retriever_pixels_says_its_size_and_what_would_fit(crop, qres, want):
    import bevclassic as bc
    from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
    from bevclassic.raster import CLASSES, MapRaster, render_query

    rng = np.random.default_rng(1)
    layers = np.zeros((len(CLASSES), 400, 400), bool)
    for _ in range(30):  # some structure, so nothing else refuses the query first
        x, y = rng.integers(0, 380, 2)
        layers[0, y:y + 20, x:x + 6] = True
    town = MapRaster(layers, CLASSES, MapFrame((0.0, 0.0, 200.0, 200.0), 0.5))
    q = render_query(town, Pose2D(100.0, 100.0, 0.3), EgoFrame((400, 400), 0.25 if qres == 0.25 else 0.5))
    h, w = crop
    with pytest.raises(InputError) as e:  # "query shape (100, 100) does not divide into 4.0 m pixels"
        bc.localize(q.layers[:, :h, :w].astype(np.float32), town, query_resolution=qres)
    assert e.value.key == "query" and want in e.value.reason, e.value.reason


# --- probe23: a sample searched over its whole map has no prior ---------------------------------------------
def test_samples_without_a_window_are_left_out_of_the_robustness_plot_and_named_in_the_report(tmp_path):
    import json

    from test_dataset import _hand_made

    from bevclassic.dataset import Dataset
    from bevclassic.geometry import Pose2D
    from bevclassic.metrics import score
    from bevclassic.plots import robustness
    from bevclassic.predictions import Prediction
    from bevclassic.report import render_report

    ds = Dataset(_hand_made(tmp_path / "ds"))  # s0 names a window, s1 none (its whole map)
    preds = {s.id: Prediction(s.id, (0, 0), Pose2D(s.pose.x + 0.5, s.pose.y, s.pose.yaw)) for s in ds}
    metrics, per = score(ds, preds)
    assert [(s.id, s.windowed) for s in per] == [("s0", True), ("s1", False)]
    assert metrics["n_whole_map"] == 1
    # s1's "perturbation" was its truth's distance from the map's centre: no prior's error
    assert robustness(tmp_path / "r.png", [per[1]]) is None and not (tmp_path / "r.png").exists()
    assert robustness(tmp_path / "r.png", per) is not None
    config = {"segmenter": {"name": "query"}, "retriever": {"name": "r"}, "aligner": {"name": "a"}, "frames": 1,
              "top_k": 1}
    text = render_report(metrics, config=config, label="x", dataset="d")
    assert "1 of the 2 samples named no window: searched over their whole map, so without a prior" in text
    assert "the robustness plot leaves them out" in text
    windowed, _ = score(ds, preds, ids=["s0"])  # a windowed run's metrics.json keeps its keys
    assert "n_whole_map" not in windowed and "no window" not in render_report(windowed, config=config, label="x",
                                                                              dataset="d")
    json.dumps(metrics)


# --- review22a #26: the benchmarks' one thread per process through eval/_common.setup_process ---------------
def test_the_eval_scripts_set_opencv_to_one_thread_through_the_one_helper():
    from pathlib import Path

    eval_dir = Path(__file__).resolve().parents[1] / "eval"
    # bench_speed.py is the lead's (tidy23_notes.md: left); _common.py holds the helper
    by_hand = sorted(p.name for p in eval_dir.glob("*.py") if "cv2.setNumThreads(" in p.read_text(encoding="utf-8")
                     and p.name not in ("_common.py", "bench_speed.py"))
    assert by_hand == []


def test_a_synthetic_town_takes_numpy_sizes_and_refuses_a_bool():
    from bevclassic.synth import make_town

    town = make_town(4, size_m=np.float32(200.0))  # was "must be between 100 and 20000 metres, got 200.0"
    assert np.array_equal(town.map.layers, make_town(4, size_m=200.0).map.layers)
    with pytest.raises(ValueError, match="size_m"):
        make_town(4, size_m=True)
