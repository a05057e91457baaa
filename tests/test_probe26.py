"""Session 26, probe26: a demanding user's findings, each with the test that failed before its fix."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.cli import main as cli_main
from bevclassic.errors import ConfigError, DatasetError, InputError


# --- a JSON object naming a key twice is refused, at that key's line ---------------------------------------
def _dataset_with_sidecar(root, sidecar_text: str):
    from bevclassic.dataset import DatasetWriter
    from bevclassic.geometry import MapFrame
    from bevclassic.raster import CLASSES, MapRaster

    frame = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    with DatasetWriter(root, classes=CLASSES) as w:
        w.add_map("town", MapRaster(np.zeros((len(CLASSES), 200, 200), bool), CLASSES, frame))
    (root / "maps" / "town.json").write_text(sidecar_text)


def test_a_sidecar_naming_resolution_twice_is_refused_at_the_second(tmp_path):
    """The sidecar said resolution_m 0.5, then 1.0: read as 1.0 (Python keeps the last; other readers the first),
    a 200 px map of 100 m refused as 200 m of bounds, or worse accepted at the wrong scale, without a word."""
    from bevclassic.dataset import Dataset

    _dataset_with_sidecar(tmp_path / "ds", '{"resolution_m": 0.5,\n "bounds": [0, 0, 100, 100],\n'
                                           ' "resolution_m": 1.0}\n')
    with pytest.raises(DatasetError) as e:
        Dataset(tmp_path / "ds").map_frame("maps/town.png")
    assert e.value.file.endswith("town.json") and e.value.line == 3 and e.value.key == "resolution_m"
    assert "given twice" in str(e.value)


def test_a_samples_line_naming_a_key_twice_is_refused_with_its_line(tmp_path):
    from bevclassic._io import read_jsonl

    p = tmp_path / "samples.jsonl"
    p.write_text('{"id": "a", "pose": {"x": 1, "y": 2, "yaw": 0}}\n'
                 '{"id": "b", "pose": {"x": 1, "y": 2, "x": 5, "yaw": 0}}\n')
    with pytest.raises(DatasetError) as e:
        list(read_jsonl(p))
    assert e.value.line == 2 and e.value.key == "x" and "column 38" in str(e.value)


@pytest.mark.parametrize("text, key, pos", [
    ('{"a": 1, "a": 1}', "a", 9),  # equal values: still two readings of one file
    ('[{"x": {"y": 1}}, {"z" : 1 , "q": [1, {"a": 2}],  "z": 2}]', "z", 50),
    ('{"a": {"a": 1, "b": 2, "b": 3}}', "b", 23),  # the inner object's, not the outer "a"
])
def test_json_loads_names_the_repeated_key_where_it_is(text, key, pos):
    from bevclassic._io import DuplicateKeyError, json_loads

    with pytest.raises(DuplicateKeyError) as e:
        json_loads(text)
    assert e.value.duplicate_key == key and e.value.pos == pos and text[pos:].startswith(f'"{key}"')
    assert json_loads('{"a": {"b": 1, "c": {"b": 2}}, "b": 3}') == {"a": {"b": 1, "c": {"b": 2}}, "b": 3}


def test_a_set_value_naming_a_key_twice_is_a_usage_error_not_a_string():
    """`--set retriever.options.channels={"divider": 1, "divider": 5}` was taken as the text of the value (its
    JSON 'malformed'), then refused as a string, or read with the last value by the settings files."""
    from bevclassic.config import parse_overrides

    with pytest.raises(ConfigError, match=r"override retriever.options.channels: key 'divider' given twice"):
        parse_overrides(['retriever.options.channels={"divider": 1, "divider": 5}'])


# --- a whole-map render draws a line lying on the map's east or south edge --------------------------------
def _edge_map(path):
    def line(name, cls, pts):
        return {"type": "Feature", "properties": {"layer": cls, "id": name},
                "geometry": {"type": "LineString", "coordinates": pts}}

    road = {"type": "Feature", "properties": {"layer": "drivable_area", "id": "road"},
            "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]}}
    feats = [road, line("west", "stop_line", [[0, 40], [0, 60]]), line("east", "stop_line", [[100, 40], [100, 60]]),
             line("north", "divider", [[40, 100], [60, 100]]), line("south", "divider", [[40, 0], [60, 0]])]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))


def test_a_whole_map_render_draws_the_lines_on_its_east_and_south_edges(tmp_path):
    """The stop line along x = 100 and the divider along y = 0 (the map's tight bounds) were drawn nowhere,
    those along x = 0 and y = 100 were: a pixel holds its west and north edges only."""
    import cv2

    from bevclassic.raster import CLASSES

    _edge_map(tmp_path / "e.geojson")
    assert cli_main(["map", "render", str(tmp_path / "e.geojson"), "--out", str(tmp_path / "e.png")]) == 0
    bits = cv2.imread(str(tmp_path / "e.png"), cv2.IMREAD_UNCHANGED)
    side = json.loads((tmp_path / "e.json").read_text())
    assert side["bounds"] == [0.0, -0.5, 100.5, 100.0] and bits.shape == (201, 201)
    stop = (bits >> CLASSES.index("stop_line")) & 1
    divider = (bits >> CLASSES.index("divider")) & 1
    assert stop[:, 0].sum() == 41 and stop[:, 200].sum() == 41 and stop.sum() == 82
    assert divider[0].sum() == 41 and divider[200].sum() == 41 and divider.sum() == 82
    assert ((bits & 1) > 0).sum() == 200 * 200  # the road's pixels (centres inside) as before


def test_a_window_render_is_the_crop_of_a_larger_one_and_a_line_crossing_the_edge_grows_nothing(tmp_path):
    """The half-open pixels stay for windows: a window's raster is the crop of a larger render (the line on
    x = 100 is the window east of it's, once), and a map whose lines only cross its edges (the demo town's
    dividers end on x = 600 and y = 0) keeps its frame."""
    from bevclassic.vector.geojson import read_geojson
    from bevclassic.vector.rasterize import map_frame_for, map_frame_holding, rasterize, window_frame

    _edge_map(tmp_path / "e.geojson")
    vmap = read_geojson(tmp_path / "e.geojson")
    big = rasterize(vmap, window_frame((0, 0, 200, 100), 0.5)).layers
    for win, cols in (((0, 0, 100, 100), slice(0, 200)), ((100, 0, 200, 100), slice(200, 400))):
        assert np.array_equal(rasterize(vmap, window_frame(win, 0.5)).layers, big[:, :, cols])
    demo = read_geojson("maps/demo_town.geojson")
    frame = map_frame_for(demo.bounds, 0.5)
    assert map_frame_holding(demo, frame) == frame


# --- bev --T: a bad value is a usage error (2), a bad file's content bad data (1) naming the file ----------
@pytest.mark.parametrize("given, code, said", [
    ("[[1, 0], [0, 1]]", 2, "--T: must be a finite 4x4 matrix, got shape (2, 2)"),
    ("[[1, 0, 0", 2, "--T is not valid JSON"),
    ("nofile.json", 2, "--T nofile.json: JSON file not found"),
    ("", 2, "--T: an empty path"),
    ("sub", 2, "--T sub: is a folder, not a JSON file"),  # was "not a JSON matrix and no such file"
    ("three.json", 1, "three.json: must be a finite 4x4 matrix, got shape (3, 4) (the file of --T)"),
    ("torn.json", 1, "torn.json:2: malformed JSON"),  # the line: was "(... line 2 column 1 (char 8))" of --T
    ("twice.json", 1, "twice.json:5, key 'a': given twice"),
])
def test_bev_T_a_bad_value_is_a_usage_error_and_a_bad_file_names_itself(tmp_path, monkeypatch, capsys, given,
                                                                           code, said):
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    np.save("c.npy", np.c_[rng.uniform(-30, 30, (4000, 2)), np.full(4000, -1.8)].astype(np.float32))
    (tmp_path / "sub").mkdir()
    (tmp_path / "three.json").write_text(json.dumps(np.eye(4)[:3].tolist()))
    (tmp_path / "torn.json").write_text("[[1, 0, 0,\n")
    (tmp_path / "twice.json").write_text("[[1, 0, 0, 0],\n[0, 1, 0, 0],\n[0, 0, 1, 0],\n[0, 0, 0, 1],\n"
                                         '{"a": 1, "a": 2}]')
    assert cli_main(["bev", "c.npy", "--out", "b", "-q", "--T", given]) == code
    assert said in capsys.readouterr().err
    assert not (tmp_path / "b" / "bev.png").exists()


# --- an OSM XML whose ways come before their nodes (Overpass' `out; >; out skel`) is read, not refused -------
def _osm_elements():
    """(nodes, ways and a multipolygon relation) of a street, a parking lot (a closed way) and a pedestrian
    square (a relation of two ways), as OSM XML text."""
    pts = {1: (60.170, 24.940), 2: (60.170, 24.946), 3: (60.1703, 24.9412), 4: (60.1703, 24.9418),
           5: (60.1708, 24.9418), 6: (60.1708, 24.9412), 7: (60.1690, 24.942), 8: (60.1690, 24.944),
           9: (60.1695, 24.944), 10: (60.1695, 24.942)}
    nodes = "".join(f"  <node id='{i}' lat='{la}' lon='{lo}' version='1'/>\n" for i, (la, lo) in pts.items())

    def way(wid, refs, tags):
        return (f"  <way id='{wid}' version='1'>\n" + "".join(f"    <nd ref='{r}'/>\n" for r in refs)
                + "".join(f"    <tag k='{k}' v='{v}'/>\n" for k, v in tags) + "  </way>\n")

    ways = (way(20, (1, 2), [("highway", "residential")]) + way(21, (3, 4, 5, 6, 3), [("amenity", "parking")])
            + way(22, (7, 8, 9), []) + way(23, (9, 10, 7), []))
    rel = ("  <relation id='30' version='1'>\n    <member type='way' ref='22' role='outer'/>\n"
           "    <member type='way' ref='23' role='outer'/>\n    <tag k='type' v='multipolygon'/>\n"
           "    <tag k='highway' v='pedestrian'/>\n    <tag k='area' v='yes'/>\n  </relation>\n")
    return nodes, ways, rel


@pytest.mark.parametrize("suffix", [".osm", ".osm.gz"])
def test_an_osm_xml_with_its_nodes_last_reads_as_the_sorted_one(tmp_path, suffix):
    """It was refused ("node 1 comes after a way ... `osmium sort`", osmium-tool not being a dependency): a first
    pass of the nodes fills libosmium's location index, and the file reads feature for feature as the sorted one,
    the closed way's and the relation's areas too."""
    import gzip

    from bevclassic.vector import read_vector_map

    nodes, ways, rel = _osm_elements()
    head, tail = "<?xml version='1.0'?>\n<osm version='0.6' generator='Overpass API'>\n", "</osm>\n"
    opener = gzip.open if suffix == ".osm.gz" else open
    for name, body in (("sorted", nodes + ways + rel), ("overpass", ways + rel + nodes)):
        with opener(tmp_path / f"{name}{suffix}", "wt") as f:
            f.write(head + body + tail)
    a = read_vector_map(tmp_path / f"sorted{suffix}", "osm")
    b = read_vector_map(tmp_path / f"overpass{suffix}", "osm")
    assert a.count()["drivable_area"] >= 1 and a.count()["carpark_area"] == 1 and a.area("walkway").area > 1000
    assert [(f.id, f.cls) for f in a.features] == [(f.id, f.cls) for f in b.features]
    assert all(f.geometry.equals(g.geometry) for f, g in zip(a.features, b.features)) and a.notes == b.notes


# --- eval's remarks are written above its progress bar, not on its line ----------------------------------
def test_an_eval_remark_starts_its_own_line_under_the_progress_bar(tmp_path, capsys):
    """`--set frames=2` on samples without history: "localizing: 100%|...| 1/1 [00:03<00:00, 3.1s/sample]bevclassic
    eval: frames=2, but 1 of 1 sample(s) ..." (the remark ran on after the bar's text on one line)."""
    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--town-size", "800",
                     "-q"]) == 0
    capsys.readouterr()
    assert cli_main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--set", "frames=2",
                     "--no-plots"]) == 0
    err = capsys.readouterr().err
    assert "bevclassic eval: frames=2, but 1 of 1 sample(s)" in err
    assert "]bevclassic eval" not in err and "localizing" in err, err


# --- validate: a key the format does not have but that looks like one it has is said ------------------------
def test_validate_names_a_key_that_looks_like_one_of_the_format(tmp_path, capsys):
    """`query_vaild` (the query then read as observed everywhere), `"Night": true` (the sample read as daytime:
    the day tables, the day split) and `T_ego_Lidar` (the sweep mounted at the ego origin) were "valid", no word:
    the format ignores unknown keys. Another tool's key (scene_token) is still not said."""
    from bevclassic.dataset import DatasetWriter
    from bevclassic.dataset.validate import validate_dataset
    from bevclassic.geometry import MapFrame
    from bevclassic.raster import CLASSES, MapRaster

    root = tmp_path / "ds"
    frame = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    with DatasetWriter(root, classes=CLASSES) as w:
        w.add_map("town", MapRaster(np.zeros((len(CLASSES), 200, 200), bool), CLASSES, frame))
        for i in range(3):
            w.add_sample({"id": f"s{i}", "map": "maps/town.png", "pose": {"x": 50.0, "y": 50.0, "yaw": 0.0},
                          "sensors": {"lidar": "a.npy", "lidar_format": "npy"}})
    lines = [json.loads(t) for t in (root / "samples.jsonl").read_text().splitlines()]
    lines[0]["query_vaild"] = "queries/a_valid.png"
    lines[1]["context"] = lines[2]["context"] = {"Night": True}
    lines[2]["sensors"]["T_ego_Lidar"] = np.eye(4).tolist()
    lines[2]["scene_token"] = "abc"
    (root / "samples.jsonl").write_text("".join(json.dumps(t) + "\n" for t in lines))
    _, errors, summary = validate_dataset(root, deep=False)
    warnings = summary["warnings"]
    assert not errors and len(warnings) == 3, warnings
    assert "samples.jsonl:1, key 'query_vaild': is no key of the format, which ignores it: did you mean " \
           "'query_valid'?" in warnings[0]
    assert "samples.jsonl:2, key 'context.Night'" in warnings[1] and "'night'? (and 1 more line)" in warnings[1]
    assert "samples.jsonl:3, key 'sensors.T_ego_Lidar'" in warnings[2] and "'T_ego_lidar'" in warnings[2]


def test_validate_says_a_history_listed_newest_first(tmp_path):
    """History frames 5, 10 and 15 m back listed nearest first were valid without a word; the localizer fuses the
    list's last frames (frames - 1, a lidar's max_history), so frames=2 fused the one 15 m back. Listed oldest
    first, or with odometry that does not grow (a vehicle at rest), nothing is said."""
    from bevclassic.dataset import DatasetWriter
    from bevclassic.dataset.validate import validate_dataset
    from bevclassic.geometry import MapFrame
    from bevclassic.raster import CLASSES, MapRaster

    root = tmp_path / "ds"
    frame = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)

    def rel(x):
        return {"x": x, "y": 0.0, "yaw": 0.0}

    sweeps = [{"lidar": f"s{i}.npy", "lidar_format": "npy", "rel_pose": rel(-5.0 * i)} for i in (1, 2, 3)]
    orders = {"newest_first": sweeps, "oldest_first": sweeps[::-1],
              "at_rest": [dict(r, rel_pose=rel(0.0)) for r in sweeps]}
    with DatasetWriter(root, classes=CLASSES) as w:
        w.add_map("town", MapRaster(np.zeros((len(CLASSES), 200, 200), bool), CLASSES, frame))
        for name, hist in orders.items():
            w.add_sample({"id": name, "map": "maps/town.png", "pose": {"x": 50.0, "y": 50.0, "yaw": 0.0},
                          "sensors": {"lidar": "a.npy", "lidar_format": "npy", "lidar_history": hist}})
    _, errors, summary = validate_dataset(root, deep=False)
    assert not errors and len(summary["warnings"]) == 1, summary["warnings"]
    said = summary["warnings"][0]
    assert "samples.jsonl:1, key 'sensors.lidar_history': each frame is farther from now than the one before it " \
           "(5, 10, 15 m): newest first?" in said, said


# --- synth: a window or town size that is no size is a usage error naming the option ----------------------
@pytest.mark.parametrize("args, said", [
    (["--window", "nan"], "--window must be a positive number of metres, got nan"),  # a ValueError traceback
    (["--window", "450.3"], "--window 450.3 m is not a whole number of the town's 0.5 m pixels"),  # traceback
    (["--window", "inf"], "--window must be a positive number of metres, got inf"),
    (["--town-size", "800.3"], "--town-size 800.3 m is not a whole number"),  # was "x extent 800.3 m is ..."
    (["--town-size", "1e9"], "--town-size: must be between 100 and 20000 metres"),  # was "size_m must be ..."
    (["--town-size", "-5"], "--town-size must be a positive number of metres, got -5"),
])
def test_synth_a_bad_window_or_town_size_is_a_usage_error_naming_the_option(tmp_path, capsys, args, said):
    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "-q"] + args) == 2
    assert said in capsys.readouterr().err
    assert not (tmp_path / "d" / "samples.jsonl").exists()


def test_validate_says_every_earlier_frame_lies_ahead_inverted_odometry(tmp_path):
    """History frames written with the inverse odometry (the current pose in the earlier frame: 5, 10, 15 m ahead)
    were valid without a word; fused, 4 samples of `synth --frames 4` were 8 m off at p_2m >= 0.9. Frames behind
    (a vehicle driving forward), or one frame less than a metre ahead (creeping), are not said."""
    from bevclassic.dataset import DatasetWriter
    from bevclassic.dataset.validate import validate_dataset
    from bevclassic.geometry import MapFrame
    from bevclassic.raster import CLASSES, MapRaster

    root = tmp_path / "ds"
    frame = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    cases = {"inverted": (15.0, 10.0, 5.0), "forward": (-15.0, -10.0, -5.0), "creeping": (0.5,)}
    with DatasetWriter(root, classes=CLASSES) as w:
        w.add_map("town", MapRaster(np.zeros((len(CLASSES), 200, 200), bool), CLASSES, frame))
        for name, xs in cases.items():
            hist = [{"lidar": f"{name}{i}.npy", "lidar_format": "npy", "rel_pose": {"x": x, "y": 0.2, "yaw": 0.0}}
                    for i, x in enumerate(xs)]
            w.add_sample({"id": name, "map": "maps/town.png", "pose": {"x": 50.0, "y": 50.0, "yaw": 0.0},
                          "sensors": {"lidar": "a.npy", "lidar_format": "npy", "lidar_history": hist}})
    _, errors, summary = validate_dataset(root, deep=False)
    assert not errors and len(summary["warnings"]) == 1, summary["warnings"]
    assert "samples.jsonl:1, key 'sensors.lidar_history': every earlier frame lies ahead of the current one " \
           "(x 15, 10, 5 m): inverted odometry?" in summary["warnings"][0], summary["warnings"]


# --- a camera whose K does not fit its image is refused from the header, naming the image -----------------
def test_a_camera_k_of_another_image_size_is_refused_before_decoding_naming_the_image(tmp_path, monkeypatch):
    """A 16000 x 16000 JPEG beside a K of a 640 x 360 camera was decoded (and copied to RGB: 1.6 GB) before the
    principal-point check refused it, and the segmenter's error named only "key 'sensors.cameras[0]'"."""
    import cv2

    from bevclassic.camera import rig

    cv2.imwrite(str(tmp_path / "front.jpg"), np.zeros((2000, 2000, 3), np.uint8))
    T = [[0, 0, 1, 1.7], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]
    sensors = {"cameras": [{"name": "CAM_FRONT", "image": "front.jpg", "K": [[500, 0, 319.5], [0, 500, 179.5],
                                                                             [0, 0, 1]], "T_ego_cam": T}]}

    def no_decoding(*a, **k):
        raise AssertionError("the image was decoded")

    monkeypatch.setattr(rig, "read_image", no_decoding)
    with pytest.raises(InputError) as e:
        rig.cameras_from_sensors(sensors, tmp_path)
    assert e.value.file == str(tmp_path / "front.jpg") and e.value.key == "sensors.cameras[0]"
    assert "principal point (319.5, 179.5) lies outside the middle of the 2000 x 2000 image" in str(e.value)


def test_bev_T_given_empty_for_a_dataset_sample_is_refused_not_ignored(tmp_path, capsys):
    """`--T ""` (an unset variable) beside a dataset folder was ignored: the sample's own T_ego_lidar used."""
    (tmp_path / "ds").mkdir()
    assert cli_main(["bev", str(tmp_path / "ds"), "--id", "s", "--out", str(tmp_path / "b"), "--T", ""]) == 2
    assert "--T applies to a point-cloud file" in capsys.readouterr().err


# --- bev says which fusion context's evidence tables made its fused pictures ------------------------------
def test_bev_of_a_camera_sample_says_and_records_its_fusion_context(tmp_path, capsys):
    """A night sample's fused pictures were written with the night tables, but neither the output nor bev.json
    said which context was used (a sample read as day by a mistyped context looked the same)."""
    pytest.importorskip("scipy")
    ds = tmp_path / "ds"
    assert cli_main(["synth", "--out", str(ds), "--samples", "1", "--seed", "12", "--town-size", "800", "-q",
                     "--sensors", "lidar,camera"]) == 0
    lines = [json.loads(t) for t in (ds / "samples.jsonl").read_text().splitlines()]
    lines[0]["context"] = {"night": True, "rain": True}
    (ds / "samples.jsonl").write_text("".join(json.dumps(t) + "\n" for t in lines))
    capsys.readouterr()
    assert cli_main(["bev", str(ds), "--id", lines[0]["id"], "--out", str(tmp_path / "b")]) == 0
    assert "fusion    evidence tables of context night_rain" in capsys.readouterr().out
    assert json.loads((tmp_path / "b" / "bev.json").read_text())["fusion_context"] == "night_rain"


def test_the_ground_checks_read_their_json_as_every_reader_does(tmp_path):
    """nuscenes_ground_points' calib_pose.json and av2_ground_points' Sim2 file were read with json.loads: a
    torn file was a JSONDecodeError traceback, a key given twice read with its last value."""
    from bevclassic.vector.checks import nuscenes_ground_points

    (tmp_path / "calib_pose.json").write_text('{"lidar": {"file": "a.pcd.bin",\n "lidar2ego": [1,')
    with pytest.raises(InputError) as e:
        nuscenes_ground_points(tmp_path)
    assert e.value.file == str(tmp_path / "calib_pose.json") and e.value.line == 2


def test_validate_says_a_history_frame_without_the_validity_mask_its_query_has(tmp_path):
    """A sample whose query has a query_valid but whose history frame 1 has none: valid without a word, while the
    frame's unobserved pixels fused as observed 'no road' (`synth --frames 4`, frames=4: 0.57 m -> 187 m off)."""
    from bevclassic.dataset.validate import validate_dataset

    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--seed", "11", "--frames", "3",
                     "--town-size", "800", "-q"]) == 0
    _, errors, summary = validate_dataset(tmp_path / "d", deep=False)
    assert not errors and not summary["warnings"]
    p = tmp_path / "d" / "samples.jsonl"
    lines = [json.loads(t) for t in p.read_text().splitlines()]
    del lines[0]["history"][1]["query_valid"]
    p.write_text("".join(json.dumps(t) + "\n" for t in lines))
    _, errors, summary = validate_dataset(tmp_path / "d", deep=False)
    assert not errors and len(summary["warnings"]) == 1
    assert "samples.jsonl:1, key 'history[1].query_valid': no query_valid, while the sample's query has one" \
           in summary["warnings"][0]


def test_an_osm_element_giving_one_tag_key_twice_is_refused_at_the_second_tag(tmp_path):
    """A hand-edited way tagged highway=footway and highway=primary was read as a footway (libosmium keeps both
    tags, `tags.get` takes the first), without a word; the OSM API refuses such an element."""
    from bevclassic.vector import read_vector_map

    (tmp_path / "two.osm").write_text(
        "<?xml version='1.0'?>\n<osm version='0.6'>\n"
        "  <node id='1' lat='60.17' lon='24.94' version='1'/>\n  <node id='2' lat='60.17' lon='24.945' version='1'/>\n"
        "  <way id='10' version='1'>\n    <nd ref='1'/>\n    <nd ref='2'/>\n"
        "    <tag k='highway' v='footway'/>\n    <tag k='highway' v='primary'/>\n  </way>\n</osm>\n")
    with pytest.raises(InputError) as e:
        read_vector_map(tmp_path / "two.osm", "osm")
    assert e.value.line == 9 and e.value.key == "way 10.highway"
    assert "tag 'highway' given twice ('footway', 'primary')" in str(e.value)


# --- a plugin cannot take a built-in stage's name -----------------------------------------------------------
def test_a_plugin_registering_a_built_in_name_is_refused_and_reported(tmp_path):
    """An entry-point plugin registering an aligner "correlation" replaced the built-in silently (every preset then
    ran the plugin under the built-in's name), or was replaced by it, as the modules happened to be imported."""
    import os
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    site = tmp_path / "site"
    (site / "shadow-0.1.dist-info").mkdir(parents=True)
    (site / "shadowplug.py").write_text(textwrap.dedent('''
        from dataclasses import dataclass
        from bevclassic.registry import register

        @register("aligner", "correlation")
        class Shadow:
            """A plugin aligner under the built-in's name."""

            @dataclass(frozen=True)
            class Config:
                pass

            def __init__(self, config):
                self.config = config
        '''))
    (site / "shadow-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: shadow\nVersion: 0.1\n")
    (site / "shadow-0.1.dist-info" / "entry_points.txt").write_text("[bevclassic.plugins]\nshadow = shadowplug\n")
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(repo)]))
    code = ("from bevclassic import registry\n"
            "print(registry.get('aligner', 'correlation').cls.__module__)\n"
            "print(registry.plugin_errors().get('shadow', ''))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    module, error = out.stdout.splitlines()[:2]
    assert module == "bevclassic.alignment.correlation", out.stdout
    assert "aligner 'correlation' is taken by bevclassic.alignment.correlation." in error and \
           "register shadowplug.Shadow under another name" in error, error


def test_validate_says_a_history_frame_naming_the_query_or_another_frame_s_raster(tmp_path):
    """A script that wrote one path for every frame: history[2] naming the sample's own query PNG, or history[1]
    history[0]'s, was valid without a word; fused, one raster is laid over itself, shifted by the rel_pose."""
    from bevclassic.dataset.validate import validate_dataset

    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--seed", "11", "--frames", "4",
                     "--town-size", "800", "-q"]) == 0
    p = tmp_path / "d" / "samples.jsonl"
    lines = [json.loads(t) for t in p.read_text().splitlines()]
    lines[0]["history"][2]["query"] = lines[0]["query"]
    lines[1]["history"][1]["query"] = lines[1]["history"][0]["query"]
    p.write_text("".join(json.dumps(t) + "\n" for t in lines))
    _, errors, summary = validate_dataset(tmp_path / "d", deep=False)
    assert not errors and len(summary["warnings"]) == 2, summary["warnings"]
    assert "samples.jsonl:1, key 'history[2].query': names the raster of the sample's query" in summary["warnings"][0]
    assert "samples.jsonl:2, key 'history[1].query': names the raster of history[0]" in summary["warnings"][1]
