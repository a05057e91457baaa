"""Session 21's tidy-up (eval/results/tidy21_notes.md): defects earlier sessions found and left (probe18-20
notes), each test asserting what a user now sees."""
from __future__ import annotations

import json

import numpy as np
import pytest


# --- synth --frames K --sensors lidar: K lidar sweeps, not one ------------------------------------------
@pytest.fixture(scope="module")
def small_town():
    from bevclassic.synth import make_town

    return make_town(5, size_m=600)


def _on_obstacles(town, cloud, pose) -> float:
    """Fraction of a sweep's returns above 1 m that land on (or next to) a town obstacle when placed at ``pose``."""
    import cv2

    near = cv2.dilate((np.asarray(town.obstacle_height) > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    rc = town.frame.rowcol(pose.transform(cloud.xyz[cloud.xyz[:, 2] > 1.0][:, :2])).astype(int)
    inside = (rc >= 0).all(1) & (rc[:, 0] < near.shape[0]) & (rc[:, 1] < near.shape[1])
    return float(near[rc[inside, 0], rc[inside, 1]].mean())


def test_synth_lidar_history_holds_one_sweep_per_history_frame_at_its_pose(tmp_path, small_town):
    """probe20: `synth --frames 3 --sensors lidar` wrote the history as query PNGs only, so a simulated lidar
    dataset had one sweep whatever `frames` said. Each history frame now has its sweep in
    sensors.lidar_history, simulated at that frame's pose and carrying its (drifted) odometry rel_pose."""
    pytest.importorskip("bevclassic.lidar.simulate")
    from bevclassic.dataset import Dataset, validate_dataset
    from bevclassic.geometry import Pose2D
    from bevclassic.lidar import read_point_cloud
    from bevclassic.segmentation.lidar import load_sweeps
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "f3", seed=5, samples=2, frames=3, sensors=("lidar",), town=small_town)
    write_dataset(tmp_path / "f1", seed=5, samples=2, frames=1, sensors=("lidar",), town=small_town)
    _, errors, _ = validate_dataset(tmp_path / "f3")
    assert errors == []
    ds, one = Dataset(tmp_path / "f3"), Dataset(tmp_path / "f1")
    for s, s1 in zip(ds.samples, one.samples):
        hist = s.sensors["lidar_history"]
        assert len(hist) == 2 == len(s.history)
        # the segmenter reads the current sweep and both earlier ones
        assert len(load_sweeps(s.sensors, ds.root)) == 3
        # the current sweep is the one a frames=1 dataset holds (history sweeps draw from their own stream)
        assert (ds.sensor_path(s.sensors["lidar"]).read_bytes() == one.sensor_path(s1.sensors["lidar"]).read_bytes())
        for rec, frame in zip(hist, s.history):
            rel = Pose2D.from_dict(rec["rel_pose"])
            assert rel == frame.rel_pose and rec["lidar_format"] == "nuscenes_bin"
            cloud = read_point_cloud(ds.sensor_path(rec["lidar"]), rec["lidar_format"])
            assert len(cloud) > 1000
            # placed by its rel_pose the sweep's walls fall on the town's buildings; placed at now's pose they do not
            assert _on_obstacles(small_town, cloud, s.pose.compose(rel)) > 0.9
            assert _on_obstacles(small_town, cloud, s.pose) < 0.6


# --- point-cloud intensity: every reader's field read, one range check, the field named --------------
@pytest.mark.parametrize("data", ["binary", "ascii"])
@pytest.mark.parametrize("field", ["intensity", "reflectance", "i"])
def test_pcd_intensity_fields_kept_exactly_by_open3d_and_a_bad_one_named_by_its_field(tmp_path, field, data):
    """open3d's legacy reader dropped a .pcd's intensity; the tensor reader keeps every field, and 'i' /
    'reflectance' are read as intensity. A negative one was named "key 'intensity'" whatever the file calls it."""
    pytest.importorskip("open3d")
    from bevclassic.errors import InputError
    from bevclassic.lidar.io import read_point_cloud
    from test_lidar_io import _sweep, write_pcd

    xyz, inten, ring = _sweep()
    cloud = read_point_cloud(write_pcd(tmp_path / "s.pcd", xyz, {field: inten, "ring": ring}, data=data))
    assert np.array_equal(cloud.xyz, xyz) and np.array_equal(cloud.ring, ring)
    assert cloud.intensity is not None and np.array_equal(cloud.intensity, inten)
    inten[:4] = -2.0
    bad = write_pcd(tmp_path / "neg.pcd", xyz, {field: inten}, data=data)
    with pytest.raises(InputError) as e:
        read_point_cloud(bad)
    assert e.value.file == str(bad) and e.value.key == field
    assert "4 of 300 intensities are outside 0..65535 (e.g. -2)" in str(e.value)


def test_npy_intensity_out_of_range_names_its_column_or_field(tmp_path):
    from bevclassic.errors import InputError
    from bevclassic.lidar.io import read_point_cloud
    from test_lidar_io import _sweep

    xyz, inten, _ = _sweep()
    inten[7] = 70000.0  # above 16 bits
    np.save(tmp_path / "plain.npy", np.c_[xyz, inten])
    rec = np.zeros(len(xyz), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("reflectance", "f4")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["reflectance"] = inten
    np.save(tmp_path / "named.npy", rec)
    for name, key in (("plain.npy", "intensity (column 3)"), ("named.npy", "reflectance")):
        with pytest.raises(InputError) as e:
            read_point_cloud(tmp_path / name)
        assert e.value.file == str(tmp_path / name) and e.value.key == key
        assert "1 of 300 intensities are outside 0..65535 (e.g. 70000)" in str(e.value)


# --- train-retriever: max_offset_m bounded by the training windows -------------------------------------------
@pytest.fixture(scope="module")
def query_set(tmp_path_factory, small_town):
    from bevclassic.synth import write_dataset

    root = tmp_path_factory.mktemp("q") / "d"
    write_dataset(root, seed=6, samples=3, town=small_town)  # 500 m windows
    return root


def test_train_retriever_refuses_an_offset_beyond_any_window_naming_the_key(tmp_path, capsys, query_set):
    """probe20: `--set max_offset_m=1e9` trained: every random window was clamped to the map's corner, left
    the truth out and fell back to the sample's own window, without a word."""
    pytest.importorskip("torch")
    from bevclassic.cli import main
    from bevclassic.errors import ConfigError
    from bevclassic.learned.train import TrainConfig

    out = tmp_path / "m.pt"
    assert main(["train-retriever", str(query_set), "--out", str(out), "--quiet", "--epochs", "1",
                 "--backbone", "tiny", "--set", "max_offset_m=1e9"]) == 2
    assert ("train-retriever.max_offset_m: 1000000000.0 is out of range (allowed: in [0, 10000])"
            in capsys.readouterr().err)
    assert not out.exists() and not (tmp_path / "m.pt.partial").exists()
    with pytest.raises(ConfigError) as e:  # the library too
        TrainConfig(max_offset_m=1e9)
    assert str(e.value) == "TrainConfig.max_offset_m: 1000000000.0 is out of range (allowed: in [0, 10000])"


def test_train_retriever_says_when_offsets_leave_windows_without_their_truth(tmp_path, capsys, query_set):
    """An offset within the range but not below half a window's edge (250 m on 500 m windows) replaces many
    draws by the sample's own window: said, naming the sample; 249 m is not."""
    pytest.importorskip("torch")
    from bevclassic.cli import main

    for offset, said in ((250, True), (249, False)):
        out = tmp_path / f"m{offset}.pt"
        assert main(["train-retriever", str(query_set), "--out", str(out), "--quiet", "--epochs", "1",
                     "--backbone", "tiny", "--set", f"max_offset_m={offset}"]) == 0
        err = capsys.readouterr().err
        note = (f"note: max_offset_m {offset} is not below half the smallest training window's edge, 250 m "
                f"(sample synth6_00000, {query_set / 'samples.jsonl'}:1)")
        assert (note in err) is said, err
        assert out.is_file()


def test_train_retriever_offset_below_half_the_window_draws_windows_that_hold_the_truth(query_set):
    pytest.importorskip("torch")
    from bevclassic.dataset import Dataset
    from bevclassic.learned.nets import ModelConfig
    from bevclassic.learned.train import TrainingSet

    data = TrainingSet(Dataset(query_set), ModelConfig(backbone="tiny"))
    pairs = data.draw(np.random.default_rng(0), windows_per_sample=8, max_offset_m=249.0)
    moved = [(item, w) for item, w in pairs if w != item.window]
    assert len(moved) >= 15  # 7 random draws per sample, nearly all kept
    for item, (x0, y0, x1, y1) in moved:
        assert x0 <= item.xy[0] <= x1 and y0 <= item.xy[1] <= y1


# --- a learned model of other classes than the data's is refused, naming the classes and the model file ----
def _renamed_classes(src, dst, old: str, new: str):
    import shutil

    shutil.copytree(src, dst)
    head = json.loads((dst / "dataset.json").read_text())
    head["classes"] = [new if c == old else c for c in head["classes"]]
    (dst / "dataset.json").write_text(json.dumps(head))
    return dst


def test_a_learned_model_of_other_classes_is_refused_naming_them_and_the_model(tmp_path, capsys, query_set):
    """probe20: a model trained with `divider` scored a dataset whose bit 5 is `lane_line` without a word (the
    divider input all empty, classes being matched by name)."""
    pytest.importorskip("torch")
    from bevclassic.cli import main
    from bevclassic.dataset import Dataset
    from bevclassic.errors import DatasetError
    from bevclassic.learned.nets import load_model
    from bevclassic.learned.train import TrainConfig, evaluate, train

    model = tmp_path / "m.pt"
    assert main(["train-retriever", str(query_set), "--out", str(model), "--quiet", "--epochs", "1",
                 "--backbone", "tiny"]) == 0
    other = _renamed_classes(query_set, tmp_path / "lane", "divider", "lane_line")
    capsys.readouterr()
    assert main(["eval", str(other), "--preset", "learned", "--set", f"retriever.options.model={model}",
                 "--out", str(tmp_path / "run"), "--no-plots", "-q"]) == 1
    # refused before any work since tidy22 (it was an error row per sample): tests/test_tidy22.py
    said = (f"key 'classes': retriever 'learned': the model {model} was trained on classes drivable_area, "
            f"ped_crossing, walkway, stop_line, carpark_area, divider; the data has no 'divider' (its classes: "
            f"drivable_area, ped_crossing, walkway, stop_line, carpark_area, lane_line; the model does not read "
            f"'lane_line')")
    err = capsys.readouterr().err
    assert said in err and not (tmp_path / "run").exists()
    # training on both, or scoring the model on the other: refused naming that dataset's dataset.json
    with pytest.raises(DatasetError) as e:
        train([Dataset(query_set), Dataset(other)], config=TrainConfig(epochs=1), max_steps=1)
    assert e.value.file == str(other / "dataset.json") and e.value.key == "classes"
    with pytest.raises(DatasetError) as e:
        evaluate(load_model(model), Dataset(other))
    assert e.value.file == str(other / "dataset.json") and "the data has no 'divider'" in str(e.value)


# --- bev --T: what is taken, said by the help and by each error, naming the option --------------------------
@pytest.mark.parametrize("given, said, code", [  # a bad value is a usage error, a bad file's content bad data
    ("missing.json", "--T missing.json: JSON file not found; --T takes a 4x4 matrix as JSON text ([[1, 0, 0, 0], "
                     "...]) or a JSON file holding only that matrix", 2),
    ("eye", "--T eye: not a JSON matrix and no such file; --T takes a 4x4 matrix", 2),
    ("cal.json", "cal.json: holds a JSON object (keys: T_ego_lidar), not a matrix; --T takes a 4x4 matrix", 1),
])
def test_bev_T_says_what_it_takes(tmp_path, capsys, monkeypatch, given, said, code):
    """A mistyped file name was "--T is not valid JSON: Expecting value: line 1 column 1 (char 0)", and a
    calibration record {"T_ego_lidar": ...} "must be a finite 4x4 matrix of numbers" (probe19)."""
    from bevclassic.cli import main
    from test_session19 import _sweep

    monkeypatch.chdir(tmp_path)
    _sweep().tofile("a.bin")
    eye = np.eye(4).tolist()
    (tmp_path / "cal.json").write_text(json.dumps({"T_ego_lidar": eye}))
    (tmp_path / "only.json").write_text(json.dumps(eye))
    base = ["bev", "a.bin", "--format", "kitti_bin", "-q"]
    assert main(base + ["--out", "bad", "--T", given]) == code
    err = capsys.readouterr().err
    assert said in err and "sensors.T_ego_lidar" not in err, err
    assert not (tmp_path / "bad" / "bev.png").exists()
    assert main(base + ["--out", "good", "--T", "only.json"]) == 0  # the file holding only the matrix is taken


def test_bev_of_a_sweep_without_intensity_warns_nothing(small_town):
    """All-zero intensities (a sensor that gives none, stored as 0) divided 0 by 0 in the paint score: a
    RuntimeWarning on stderr from the library."""
    import warnings

    from bevclassic.geometry import EgoFrame
    from bevclassic.lidar import lidar_bev, simulate_sweep
    from bevclassic.lidar.io import PointCloud
    from bevclassic.synth.poses import sample_drive_pose

    pose = sample_drive_pose(small_town, np.random.default_rng(0))
    sweep = simulate_sweep(small_town, pose, rng=np.random.default_rng(1))
    dark = PointCloud(sweep.xyz, np.zeros(len(sweep), np.float32), sweep.ring)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bev = lidar_bev(dark, frame=EgoFrame.square(100.0, 0.5))
    layers = dict(zip(bev.raster.classes, bev.raster.layers.sum(axis=(1, 2))))
    assert layers["drivable_area"] > 1000  # the road still comes from the geometry
    assert layers["ped_crossing"] == layers["stop_line"] == layers["divider"] == 0  # no paint from no intensity


# --- synth: a town too large says what the size counts ---------------------------------------------------
def test_a_town_too_large_says_what_is_counted_and_what_fits(capsys, tmp_path):
    """probe20: "--town-size 20000: ... would be 40000 x 40000 px x 1 layer(s), about 47.68 GiB": the 32 bytes
    a pixel of the town builder's peak were behind the size, which "1 layer(s)" did not explain."""
    from bevclassic.cli import main
    from bevclassic.raster import set_max_raster_mb
    from bevclassic.synth import make_town

    assert main(["synth", "--out", str(tmp_path / "big"), "--town-size", "20000", "--samples", "1", "-q"]) == 2
    err = capsys.readouterr().err
    assert ("20000 m synthetic town at 0.5 m/px (its builder holds 32 bytes a pixel at its peak, counted as that "
            "many one-byte layers: masks, height fields, the class map; a town of at most about 4096 m fits the "
            "limit) would be 40000 x 40000 px x 32 layer(s), about 47.68 GiB, above the 2048 MiB raster limit") in err
    assert not (tmp_path / "big").exists()
    set_max_raster_mb(100)
    try:  # the size said to fit does, and just above it does not
        with pytest.raises(ValueError, match="a town of at most about 905 m fits the limit"):
            make_town(0, size_m=910)
        assert make_town(0, size_m=900).map.frame.shape == (1800, 1800)
    finally:
        set_max_raster_mb(None)


# --- eval-compare --split: the CPU column is the run's, and says so -------------------------------------------
def test_eval_compare_of_a_split_marks_the_cpu_column_as_the_runs(tmp_path, capsys):
    """probe20: `eval-compare --split night` set the run's overall CPU ms/query beside the split's numbers (a
    split of 0 samples too), as if it were the split's."""
    from bevclassic.cli import main
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    make_planted_dataset(tmp_path / "d", n=3, seed=2)
    run = tmp_path / "r"
    assert main(["eval", str(tmp_path / "d"), "--out", str(run), "-q", "--no-plots", *PLANTED_SET]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["splits"]["night"]["n"] < 3 and metrics["timing"]["mean_cpu_ms"] is not None
    # since tidy22 each split is timed (tests/test_tidy22.py); a folder of a version before is marked
    del metrics["timing"]["split_mean_cpu_ms"]
    (run / "metrics.json").write_text(json.dumps(metrics))
    mark = ("CPU ms/query of r is the run's overall mean, not the night split's (its metrics.json times the whole "
            "run only; eval it again to time each split)")
    capsys.readouterr()
    assert main(["eval-compare", str(run), "--split", "night", "--out", str(tmp_path / "t.md")]) == 0
    assert f"note: {mark}" in capsys.readouterr().err
    assert f"Note: {mark}" in (tmp_path / "t.md").read_text()
    assert main(["eval-compare", str(run)]) == 0  # overall: the column is the split's own, no note
    assert "CPU ms/query is" not in capsys.readouterr().err


# --- Lanelet2: streamed (iterparse), the same records, a fraction of the memory -------------------------------
def _tree_records(path):
    """The nodes, ways and relations a whole ElementTree gives (what read_lanelet2 read before streaming)."""
    import xml.etree.ElementTree as ET

    from bevclassic.vector.lanelet2 import _deleted

    root = ET.parse(path).getroot()
    live = [e for e in root.iter() if e.tag in ("node", "way", "relation") and not _deleted(e)]
    live_nodes = [n for n in live if n.tag == "node"]
    nodes = ([n.get("id") for n in live_nodes], [float(n.get("lat")) for n in live_nodes],
             [float(n.get("lon")) for n in live_nodes])
    ways = {w.get("id"): ({t.get("k"): t.get("v") for t in w.findall("tag")}, [nd.get("ref") for nd in w.findall("nd")])
            for w in live if w.tag == "way"}
    relations = {r.get("id"): ({t.get("k"): t.get("v") for t in r.findall("tag")},
                               [(m.get("role"), m.get("ref"), m.get("type")) for m in r.findall("member")])
                 for r in live if r.tag == "relation"}
    deleted = sum(1 for e in root.iter() if e.tag in ("node", "way", "relation") and _deleted(e))
    return nodes, ways, relations, deleted


def test_lanelet2_streamed_records_equal_the_whole_tree_on_the_karlsruhe_map():
    """The reader built the whole ElementTree (about 10x the file); it now streams the file into records. On the
    real Karlsruhe map they are those of the whole tree, element for element (and the VectorMap read from them
    is byte-identical to the one before the change: eval/results/tidy21_notes.md)."""
    from bevclassic.vector.lanelet2 import _read_elements, read_lanelet2
    from conftest import real_data

    path = real_data("lanelet2-karlsruhe", "mapping_example.osm")
    streamed = _read_elements(path)
    tree = _tree_records(path)
    assert streamed == tree
    assert [list(streamed[k]) for k in (1, 2)] == [list(tree[k]) for k in (1, 2)]  # by id in file order, too
    assert len(streamed[0][0]) > 2000 and len(streamed[1]) > 1000 and len(streamed[2]) > 400
    vm = read_lanelet2(path)
    assert {f.cls for f in vm.features} >= {"drivable_area", "ped_crossing", "stop_line", "divider"}


def _write_lanelets(path, n_lanes: int, points: int) -> None:
    """Straight road lanelets side by side near Karlsruhe, each bound a `line_thin` of ``points`` nodes."""
    with open(path, "w") as f:
        f.write("<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6' generator='tidy21'>\n")
        nid, bounds = 1, []
        for k in range(n_lanes):
            pair = []
            for side in (0, 1):
                refs = list(range(nid, nid + points))
                lat = 49.0 + (k * 3.5 + side * 3) * 9e-6
                f.writelines(f"  <node id='{r}' version='1' lat='{lat:.9f}' lon='{8.4 + j * 1.37e-5:.9f}' />\n"
                             for j, r in enumerate(refs))
                nid += points
                pair.append(refs)
            bounds.append(pair)
        for k, pair in enumerate(bounds):
            for side, refs in enumerate(pair):
                f.write(f"  <way id='{10 ** 7 + 2 * k + side}' version='1'>\n")
                f.writelines(f"    <nd ref='{r}' />\n" for r in refs)
                f.write("    <tag k='type' v='line_thin' />\n    <tag k='subtype' v='dashed' />\n  </way>\n")
            f.write(f"  <relation id='{2 * 10 ** 7 + k}' version='1'>\n"
                    f"    <member type='way' ref='{10 ** 7 + 2 * k}' role='left' />\n"
                    f"    <member type='way' ref='{10 ** 7 + 2 * k + 1}' role='right' />\n"
                    "    <tag k='type' v='lanelet' />\n    <tag k='subtype' v='road' />\n  </relation>\n")
        f.write("</osm>\n")


def test_lanelet2_reading_a_large_file_takes_a_fraction_of_a_whole_tree(tmp_path):
    """Peak memory of read_lanelet2 on a 13 MB map, against ElementTree.parse of it alone (what the reader did
    first): measured in fresh processes, after the imports."""
    import subprocess
    import sys

    from conftest import REPO

    path = tmp_path / "big.osm"
    _write_lanelets(path, 150, 450)
    assert path.stat().st_size > 12e6
    # VmHWM, the peak of this process's memory since exec (ru_maxrss keeps the forking parent's peak: pytest's)
    probe = ("import re, sys, xml.etree.ElementTree as ET\n"
             "from bevclassic.vector.lanelet2 import read_lanelet2\n"
             "rss = lambda: int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1))\n"
             "base = rss()\n"
             "out = len(read_lanelet2(sys.argv[1]).features) if sys.argv[2] == 'read' else ET.parse(sys.argv[1])\n"
             "print(rss() - base, out if sys.argv[2] == 'read' else 0)\n")

    def grew(how: str) -> tuple[int, int]:
        done = subprocess.run([sys.executable, "-c", probe, str(path), how], capture_output=True, text=True,
                              cwd=REPO, check=True, env={**__import__("os").environ, "PYTHONPATH": str(REPO)})
        kb, features = done.stdout.split()
        return int(kb), int(features)

    tree_kb, _ = grew("tree")
    read_kb, features = grew("read")
    assert features == 450  # 150 road areas and 300 dashed dividers
    assert read_kb < 0.75 * tree_kb, (read_kb, tree_kb)  # measured: 0.54 (the whole-tree reader: 1.44)


# --- GeoJSON in degrees: a position that is no (lon, lat) pair is named, with the (lat, lon) hint -----------
def _degrees_file(path, positions_by_feature):
    feats = [{"type": "Feature", "properties": {"layer": "divider", "width_m": 0.2},
              "geometry": {"type": "LineString", "coordinates": pts}} for pts in positions_by_feature]
    crs = {"type": "name", "properties": {"name": "EPSG:4326"}}
    path.write_text(json.dumps({"type": "FeatureCollection", "crs": crs, "features": feats}))
    return path


@pytest.mark.parametrize("bad, said", [
    # Singapore written (lat, lon): the second value is no latitude, the pair swapped would be one
    ([[1.2905, 103.8520], [1.2906, 103.8521]],
     "position [1.2905, 103.852] is not (longitude, latitude) degrees: its latitude 103.852 is outside +-90; written "
     "(latitude, longitude)? GeoJSON positions are (longitude, latitude)"),
    ([[103.8520, 1.2905], [200.0, 1.2906]],
     "position [200, 1.2906] is not (longitude, latitude) degrees: its longitude 200 is outside +-180"),
])
def test_geojson_degrees_out_of_range_name_the_feature_and_position(tmp_path, bad, said):
    """probe19: a GeoJSON under EPSG:4326 written (lat, lon) was "coordinates are not longitude/latitude degrees
    (outside +-180 / +-90)", naming neither the feature nor the position, nor the likely swap."""
    from bevclassic.errors import InputError
    from bevclassic.vector.geojson import read_geojson

    good = [[103.8520, 1.2905], [103.8530, 1.2905]]
    path = _degrees_file(tmp_path / "m.geojson", [good, bad])
    with pytest.raises(InputError) as e:
        read_geojson(path)
    k = 0 if bad[0][1] > 90 else 1
    assert e.value.file == str(path) and e.value.key == f"features[1].geometry.coordinates[{k}]"
    assert str(e.value).endswith(said) and ("(latitude, longitude)?" in said) == (k == 0)


def test_geojson_degrees_valid_both_ways_are_read_as_given(tmp_path):
    """Karlsruhe written (lat, lon) is (49.0, 8.4), a valid (lon, lat) pair too: nothing tells them apart (the
    docstring says so); it is read as given, in another UTM zone, and not refused."""
    from bevclassic.vector.geojson import read_geojson

    right = read_geojson(_degrees_file(tmp_path / "r.geojson", [[[8.4, 49.0], [8.4001, 49.0]]]))
    swapped = read_geojson(_degrees_file(tmp_path / "s.geojson", [[[49.0, 8.4], [49.0, 8.4001]]]))
    assert "utm32N" in right.frame and "utm39N" in swapped.frame


# --- synth --seed: bounded before the town is built ------------------------------------------------------
def test_synth_seed_beyond_64_bits_is_refused_before_any_work(tmp_path, capsys, small_town):
    """probe17: `synth --seed 10**250` built the town, then failed "could not write .../queries/synth1000...0_00000.png"
    (a file name too long): a usage error now, and the library says it too; 2**64 - 1 writes."""
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    out = tmp_path / "d"
    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", str(out), "--seed", str(10 ** 250), "--samples", "1", "--town-size", "500"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "argument --seed: expected a seed in 0..18446744073709551615" in err
    assert not out.exists()
    with pytest.raises(ValueError, match="seed must be an integer in 0..18446744073709551615"):
        write_dataset(out, seed=2 ** 64, samples=1, town=small_town)
    assert not out.exists()
    write_dataset(out, seed=2 ** 64 - 1, samples=1, frames=2, town=small_town)
    assert (out / "queries" / "synth18446744073709551615_00000_h0_valid.png").is_file()


# --- mend21 (review21 findings 6, 9, 11) --------------------------------------------------------------------
@pytest.mark.parametrize("given, said", [
    # inline JSON text of an object, or of a number, was "--T ...: not a JSON matrix and no such file"
    ('{"T_ego_lidar": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}',
     "--T: holds a JSON object (keys: T_ego_lidar), not a matrix; --T takes a 4x4 matrix as JSON text"),
    ("1", "--T: must be a finite 4x4 matrix, got shape ()"),
    ('{"T_ego_lidar": [[1, 0',
     "--T is not valid JSON (Expecting ',' delimiter: line 1 column 23 (char 22)); --T takes"),
    ("[[1, 0", "--T is not valid JSON (Expecting ',' delimiter: line 1 column 7 (char 6)); --T takes"),
])
def test_bev_T_inline_json_text_is_read_as_json_before_any_file(tmp_path, capsys, monkeypatch, given, said):
    """review21 (6): JSON text not starting with "[" was taken for a file name; the object message was reachable
    only through a file."""
    from bevclassic.cli import main
    from test_session19 import _sweep

    monkeypatch.chdir(tmp_path)
    _sweep().tofile("a.bin")
    base = ["bev", "a.bin", "--format", "kitti_bin", "-q"]
    assert main(base + ["--out", "bad", "--T", given]) == 2  # inline text: a usage error (probe26)
    err = capsys.readouterr().err
    assert said in err and "no such file" not in err, err
    assert not (tmp_path / "bad" / "bev.png").exists()
    inline = json.dumps([[0, -1, 0, 0.5], [1, 0, 0, 0], [0, 0, 1, 1.8], [0, 0, 0, 1]])
    assert main(base + ["--out", "good", "--T", inline]) == 0  # the matrix as text, as before
    assert (tmp_path / "good" / "bev.png").is_file()


def test_lanelet2_member_of_empty_type_is_no_way_of_the_map_frame(tmp_path):
    """review21 (9): the streamed reader took a relation member with type="" for a way (the old reader did not):
    a stray way at (0, 0) so listed moved the map's UTM zone, and every coordinate with it."""
    from bevclassic.vector.lanelet2 import read_lanelet2

    def write(path, stray_member: str):
        nodes = "".join(f"  <node id='{i + 1}' lat='{49.0 + (i // 5) * 3e-5:.6f}' lon='{8.4 + (i % 5) * 1e-4:.6f}' />\n"
                        for i in range(10))
        path.write_text(
            "<?xml version='1.0'?>\n<osm version='0.6'>\n" + nodes
            + "  <node id='90' lat='0.0' lon='0.0' />\n  <node id='91' lat='0.0' lon='0.0001' />\n"
            + "".join(f"  <way id='{w}'>" + "".join(f"<nd ref='{r}' />" for r in refs)
                      + "<tag k='type' v='line_thin' /><tag k='subtype' v='solid' /></way>\n"
                      for w, refs in ((100, range(1, 6)), (101, range(6, 11))))
            + "  <way id='102'><nd ref='90' /><nd ref='91' /></way>\n"
            + "  <relation id='200'><member type='way' ref='100' role='left' />"
            + "<member type='way' ref='101' role='right' />" + stray_member
            + "<tag k='type' v='lanelet' /><tag k='subtype' v='road' /></relation>\n</osm>\n")
        return path

    plain = read_lanelet2(write(tmp_path / "plain.osm", ""))
    empty = read_lanelet2(write(tmp_path / "empty.osm", "<member type='' ref='102' role='centerline' />"))
    assert plain.projection.zone == 32  # Karlsruhe
    assert empty.projection == plain.projection
    assert [f.geometry.wkb for f in empty.features] == [f.geometry.wkb for f in plain.features]
    typed = read_lanelet2(write(tmp_path / "typed.osm", "<member type='way' ref='102' role='centerline' />"))
    assert typed.projection.zone == 31  # a member of type way counts: the rule tells the two apart


def test_train_says_an_offset_leaving_windows_without_their_truth_to_the_library_too(query_set):
    """review21 (11): only the CLI said it, from a second pass over the datasets repeating TrainingSet's sample
    filter; `learned.train.train()` with the same offset said nothing."""
    pytest.importorskip("torch")
    from bevclassic.dataset import Dataset
    from bevclassic.learned.nets import ModelConfig
    from bevclassic.learned.train import TrainConfig, train

    note = (f"max_offset_m 250 is not below half the smallest training window's edge, 250 m (sample synth6_00000, "
            f"{query_set / 'samples.jsonl'}:1): a random window drawn further from the truth does not hold it and "
            f"is replaced by the sample's own window")
    for offset, notes in ((250, [note]), (249, [])):
        heard = []
        result = train(Dataset(query_set), config=TrainConfig(epochs=1, max_offset_m=offset,
                                                              model=ModelConfig(backbone="tiny")),
                       max_steps=1, on_note=heard.append)
        assert result.notes == notes and heard == notes
