"""Session 16's probe (eval/results/probe16_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file / line / key, or the right result)."""
from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from bevclassic.errors import InputError


def _png(path, img: np.ndarray, depth: int, color: int = 0) -> None:
    """A grey PNG of ``depth`` bits per pixel written by hand (cv2 writes only 8 and 16)."""
    h, w = img.shape
    per = 8 // depth
    rows = []
    for r in range(h):
        vals = np.concatenate([img[r].astype(np.uint8), np.zeros((-w) % per, np.uint8)]).reshape(-1, per)
        packed = np.zeros(len(vals), np.uint8)
        for k in range(per):
            packed |= (vals[:, k] << (8 - depth * (k + 1))).astype(np.uint8)
        rows.append(b"\x00" + packed.tobytes())

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"".join(rows)))
                     + chunk(b"IEND", b""))


# --- a query PNG of fewer than 8 bits is refused from its header, not decoded scaled ---------------
def test_a_query_png_of_4_or_1_bit_is_refused_naming_line_key_and_depth(tmp_path):
    import cv2

    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=31, samples=2, town_size_m=800.0)
    lines = [json.loads(t) for t in (d / "samples.jsonl").read_text().splitlines()]
    q = cv2.imread(str(d / lines[0]["query"]), cv2.IMREAD_UNCHANGED)
    # drivable_area alone, as a 4-bit grey PNG: the decoder gives 17 (bits 0 and 4), which read as
    # drivable_area + carpark_area without a word
    _png(d / lines[0]["query"], (q & 1).astype(np.uint8), 4)
    assert cv2.imread(str(d / lines[0]["query"]), cv2.IMREAD_UNCHANGED).max() == 17
    _png(d / lines[1]["query"], (q & 1).astype(np.uint8), 1)  # PIL's Image.fromarray(bool mask).save
    _, errors, _ = validate_dataset(d)
    assert len(errors) == 2, errors
    assert "samples.jsonl:1, key 'query'" in errors[0] and "8-bit PNG bitmask, got grayscale at 4 bit" in errors[0]
    assert "samples.jsonl:2, key 'query'" in errors[1] and "at 1 bit" in errors[1]


# --- a .pcd whose FIELDS name a column twice, or whose ascii rows hold a word, is refused ------------
def _pcd_text(fields: str, rows: list[str]) -> str:
    k = len(fields.split())
    return (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
            f"COUNT {' '.join(['1'] * k)}\nWIDTH {len(rows)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(rows)}\nDATA ascii\n" + "\n".join(rows) + "\n")


def test_a_pcd_with_a_field_named_twice_or_a_word_in_its_data_names_line_and_key(tmp_path):
    from bevclassic.lidar.io import read_point_cloud

    rng = np.random.default_rng(0)
    rows = [f"{x:.3f} {y:.3f} -1.8 {i:.1f}" for x, y, i in zip(*rng.uniform(-30, 30, (2, 200)),
                                                              rng.uniform(0, 100, 200))]
    # "x y z z": open3d kept the last z, so the intensity column (0-100) became the height
    (tmp_path / "dup.pcd").write_text(_pcd_text("x y z z", rows))
    with pytest.raises(InputError) as e:
        read_point_cloud(tmp_path / "dup.pcd")
    assert "dup.pcd:3, key 'FIELDS'" in str(e.value) and "['z'] named twice" in str(e.value)
    # a torn or hand-edited row: open3d read "zz" as 0.0 (the point 1.8 m above the ground)
    bad = rows[:5] + ["1.0 2.0 zz 4.0"] + rows[6:]
    (tmp_path / "word.pcd").write_text(_pcd_text("x y z intensity", bad))
    with pytest.raises(InputError) as e:
        read_point_cloud(tmp_path / "word.pcd")
    assert "word.pcd:17, key 'DATA'" in str(e.value) and "'1.0 2.0 zz 4.0'" in str(e.value)
    # nan / inf are numbers (dropped and counted as before), and so is an exponent
    ok = rows[:5] + ["nan 2.0 -1.8 4.0", "1e1 -2E+0 -1.8 inf"] + rows[7:]
    (tmp_path / "ok.pcd").write_text(_pcd_text("x y z intensity", ok))
    pytest.importorskip("open3d")
    assert read_point_cloud(tmp_path / "ok.pcd").n_dropped == 2


def test_reading_a_pcd_open3d_cannot_parse_prints_nothing(tmp_path, capfd):
    pytest.importorskip("open3d")
    from bevclassic.lidar.io import read_point_cloud

    rows = [f"{x:.1f} {x:.1f} -1.8 1.0" for x in np.linspace(-20, 20, 200)]
    # lower-case keywords pass our header check (keys are compared in capitals) but not open3d's parser,
    # which printed two "[Open3D WARNING] ..." lines to stdout: into a script's JSON output
    (tmp_path / "lower.pcd").write_text(_pcd_text("x y z intensity", rows).lower())
    with pytest.raises(InputError, match="open3d read 0 points where the header declares 200"):
        read_point_cloud(tmp_path / "lower.pcd")
    out, err = capfd.readouterr()
    assert out == "" and err == ""


# --- a GeoJSON in a projected CRS of feet is scaled to metres; a geocentric one is refused ----------
def _fc(crs: str, coords) -> dict:
    return {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": crs}},
            "features": [{"type": "Feature", "properties": {"layer": "drivable_area"},
                          "geometry": {"type": "Polygon", "coordinates": [coords]}}]}


def test_geojson_in_a_crs_of_feet_is_scaled_to_metres_and_a_geocentric_crs_is_refused(tmp_path):
    pytest.importorskip("pyproj")
    from bevclassic.vector.geojson import read_geojson

    sq = [[0, 0], [1000, 0], [1000, 1000], [0, 1000], [0, 0]]
    p = tmp_path / "ny.geojson"  # NAD83 / New York Long Island (ftUS): 1000 ft = 304.8 m, read as 1000 m
    p.write_text(json.dumps(_fc("EPSG:2263", sq)))
    vm = read_geojson(p)
    x0, y0, x1, y1 = vm.features[0].geometry.bounds
    assert (x1 - x0, y1 - y0) == pytest.approx((304.8006, 304.8006), abs=1e-3)
    assert any("US survey foot scaled to metres" in n for n in vm.notes)
    p.write_text(json.dumps(_fc("EPSG:32632", sq)))  # metres: as given
    assert read_geojson(p).features[0].geometry.bounds == (0.0, 0.0, 1000.0, 1000.0)
    p.write_text(json.dumps(_fc("EPSG:4978", sq)))  # Earth-centred X, Y, Z: was read as map metres
    with pytest.raises(InputError) as e:
        read_geojson(p)
    assert "ny.geojson, key 'crs'" in str(e.value) and "is geocentric" in str(e.value)


@pytest.mark.parametrize("props, key, text", [
    ({"layer": "divider", "dashed": "false"}, "features[1].properties.dashed", "must be true or false, got 'false'"),
    ([1], "features[1].properties", "must be an object (or null), got list"),
    ({"layer": ["divider"]}, "features[1].properties.layer", "must be a class name"),
])
def test_geojson_properties_of_the_wrong_type_are_named_not_read_as_true_or_a_traceback(tmp_path, props, key, text):
    from bevclassic.vector.geojson import read_geojson

    sq = [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]
    d = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"}, "geometry": {"type": "Polygon", "coordinates": sq}},
        {"type": "Feature", "properties": props, "geometry": {"type": "LineString", "coordinates": [[10, 50], [90, 50]]}}]}
    p = tmp_path / "m.geojson"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:  # "false": bool("false") drew the solid line dashed
        read_geojson(p)
    assert f"m.geojson, key '{key}'" in str(e.value) and text in str(e.value)
    d["features"][1]["properties"] = {"layer": "divider", "dashed": 0}  # 0 / 1 of a GIS export: read
    p.write_text(json.dumps(d))
    assert read_geojson(p).features[1].dash_m is None
    d["crs"] = {"type": "name", "properties": [1]}  # an AttributeError traceback
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="key 'crs': unknown coordinate reference system"):
        read_geojson(p)


# --- bc.localize(preset=...) takes what bc.preset returns, and a Path -----------------------------
def test_localize_takes_a_preset_mapping_or_a_path_and_names_a_wrong_type():
    import bevclassic as bc
    from bevclassic.errors import ConfigError
    from bevclassic.presets import resolve

    cfg = bc.preset("accurate")
    cfg["frames"] = 2  # a researcher's edited baseline: was "expected str, bytes or os.PathLike ..., not dict"
    label, resolved = resolve(cfg, {"top_k": 3})
    assert label == "custom" and resolved["frames"] == 2 and resolved["top_k"] == 3
    assert resolved["aligner"]["name"] == "ecc"
    from pathlib import Path

    mirror = Path(__file__).resolve().parents[1] / "eval" / "presets" / "accurate.json"
    assert resolve(mirror) == ("accurate", resolve("accurate")[1])  # a Path: was an AttributeError
    with pytest.raises(ConfigError, match="a preset is a name .* got int 5"):
        resolve(5)
    # the whole call, on a map of one road: the mapping is used (ecc refines: the accurate preset's aligner)
    m = np.zeros((6, 400, 400), bool)
    m[0, 190:210, :] = True
    m[0, :, 100:115] = True
    m[0, :, 300:312] = True
    m[2, 185:190, :] = True
    world = bc.MapRaster(m, bc.CLASSES, bc.MapFrame((0.0, 0.0, 200.0, 200.0), 0.5))
    truth = bc.Pose2D(60.0, 100.0, 0.3)
    q = bc.render_query(world, truth)
    r = bc.localize(q, world, window=(0, 0, 200, 200), grid_cells=4, preset=bc.preset("accurate"))
    assert r.ok and np.hypot(r.pose.x - truth.x, r.pose.y - truth.y) < 2.0


# --- bc.evaluate takes numpy whole numbers for limit and workers ------------------------------------
def test_evaluate_takes_a_numpy_whole_number_as_limit_and_workers(tmp_path):
    import bevclassic as bc
    from bevclassic.errors import ConfigError
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=32, samples=2, town_size_m=800.0)
    n = np.int64(1)  # e.g. len(ids) // 2 over a numpy array: "limit must be a whole number ..., got np.int64(1)"
    run = bc.evaluate(tmp_path / "d", tmp_path / "r", limit=n, workers=np.int32(1), plots=False)
    assert run.metrics["n_samples"] == 1
    assert json.loads((tmp_path / "r" / "config.json").read_text())["limit"] == 1  # an int in the record
    with pytest.raises(ConfigError, match="limit must be a whole number"):
        bc.evaluate(tmp_path / "d", tmp_path / "r2", limit=np.float64(1.0), plots=False)


# --- a later --set object merges into the earlier keys instead of dropping them ----------------------
def test_a_later_set_of_an_object_keeps_the_earlier_keys_and_a_plain_value_over_them_is_a_conflict():
    from bevclassic.config import parse_overrides
    from bevclassic.errors import ConfigError
    from bevclassic.presets import resolve

    o = parse_overrides(["retriever.options.coarse_rotations=72", 'retriever.options={"supersample": 2}'])
    assert o == {"retriever": {"options": {"coarse_rotations": 72, "supersample": 2}}}  # 72 was dropped
    got = resolve("fast", o)[1]["retriever"]["options"]  # every option written out, these two as set
    assert (got["coarse_rotations"], got["supersample"]) == (72, 2)
    assert parse_overrides(["frames=2", "frames=3"]) == {"frames": 3}  # a plain value: the last wins
    with pytest.raises(ConfigError, match="'aligner=5' conflicts with an earlier one"):
        parse_overrides(["aligner.name=orb", "aligner=5"])  # the other order already said so


# --- a file of no map format says so, instead of "malformed JSON" -----------------------------------
def test_a_map_file_of_no_known_format_is_named_as_such_not_as_malformed_json(tmp_path):
    import cv2

    from bevclassic.vector import read_vector_map

    (tmp_path / "roads.shp").write_bytes(b"\x00\x00\x27\x0a" + bytes(96))  # a shapefile
    cv2.imwrite(str(tmp_path / "town.png"), np.zeros((8, 8), np.uint8))  # a base map raster
    for name in ("roads.shp", "town.png"):
        with pytest.raises(InputError) as e:  # was "roads.shp:1: malformed JSON (Expecting value ...)"
            read_vector_map(tmp_path / name)
        assert f"{name}: cannot tell the map format from the file" in str(e.value)
        assert "--format nuscenes|geojson|av2|lanelet2|osm" in str(e.value)
    assert "(a raster" in str(e.value)
    (tmp_path / "m.json").write_text("{")  # a .json is still read as nuScenes, and named as before
    with pytest.raises(InputError, match="m.json:1: malformed JSON"):
        read_vector_map(tmp_path / "m.json")


def test_a_geojson_line_wider_than_any_road_is_refused_not_drawn_wrong(tmp_path):
    from bevclassic.vector import rasterize, read_vector_map
    from bevclassic.vector.rasterize import map_frame_for

    def fc(width):
        return {"type": "FeatureCollection", "features": [
            {"type": "Feature", "properties": {"layer": "drivable_area"}, "geometry": {
                "type": "Polygon", "coordinates": [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]}},
            {"type": "Feature", "properties": {"layer": "divider", "width_m": width},
             "geometry": {"type": "LineString", "coordinates": [[10, 50], [90, 50]]}}]}

    p = tmp_path / "m.geojson"
    for width in (350, 1e7):  # centimetres; 1e7 m filled half the band's pixels (int32 overflow), no word
        p.write_text(json.dumps(fc(width)))
        with pytest.raises(InputError) as e:
            read_vector_map(p)
        assert "m.geojson, key 'features[1]'" in str(e.value) and "more than 100 m" in str(e.value)
    p.write_text(json.dumps(fc(40)))  # a wide road drawn as a line: read and drawn whole
    vm = read_vector_map(p)
    m = rasterize(vm, map_frame_for(vm.bounds, 0.5))
    assert m.layer("divider")[:, 20:180].all(axis=1).sum() == 80  # 40 m = 80 rows across the 80 m line


# --- eval-compare: two runs of one folder name keep their "different samples" note -----------------
def test_eval_compare_of_runs_with_one_folder_name_keeps_the_note_and_tells_them_apart(tmp_path, capsys):
    import bevclassic as bc
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=2, town_size_m=800.0)
    bc.evaluate(tmp_path / "d", tmp_path / "full" / "fast", plots=False)
    bc.evaluate(tmp_path / "d", tmp_path / "quick" / "fast", limit=1, plots=False)
    capsys.readouterr()
    a, b = str(tmp_path / "full" / "fast"), str(tmp_path / "quick" / "fast")
    assert main(["eval-compare", a, b]) == 0
    out, err = capsys.readouterr()
    # both rows were "fast", one entry in the note's table: the --limit run went without a word
    assert f"cover different samples ({a}: all; {b}: limit 1)" in err
    assert f"| {a} | fast |" in out and f"| {b} | fast |" in out
    assert main(["eval-compare", a, b, "--names", "x,x"]) == 2
    assert "--names must name each run once" in capsys.readouterr().err


# --- Lanelet2: what the editor deleted (JOSM's action='delete') is not drawn -------------------------
def _lanelet_osm(deleted: bool) -> str:
    nodes, k = [], 1
    for lat in (49.0, 49.00003, 49.00006):  # three parallel bounds ~3.3 m apart, 150 m long
        for lon in (8.4, 8.402):
            nodes.append(f"<node id='{k}' visible='true' lat='{lat}' lon='{lon}' />")
            k += 1
    ways = "".join(f"<way id='{10 + i}' visible='true'><nd ref='{2 * i + 1}' /><nd ref='{2 * i + 2}' />"
                   f"<tag k='type' v='line_thin' /></way>" for i in range(3))
    act = " action='delete'" if deleted else ""
    rels = (f"<relation id='20' visible='true'><member type='way' ref='10' role='right' />"
            f"<member type='way' ref='11' role='left' /><tag k='type' v='lanelet' /><tag k='subtype' v='road' />"
            f"</relation><relation id='21'{act} visible='true'><member type='way' ref='11' role='right' />"
            f"<member type='way' ref='12' role='left' /><tag k='type' v='lanelet' /><tag k='subtype' v='road' />"
            f"</relation>")
    return f"<?xml version='1.0'?><osm version='0.6' generator='JOSM'>{''.join(nodes)}{ways}{rels}</osm>"


def test_lanelet2_skips_what_the_editor_deleted_and_says_so(tmp_path):
    pytest.importorskip("pyproj")
    from bevclassic.vector import read_vector_map

    p = tmp_path / "m.osm"
    p.write_text(_lanelet_osm(deleted=False))
    both = read_vector_map(p)
    assert [f.cls for f in both.features].count("drivable_area") == 2
    p.write_text(_lanelet_osm(deleted=True))  # JOSM keeps a deletion not yet uploaded, with its members
    vm = read_vector_map(p)
    assert [f.id for f in vm.features if f.cls == "drivable_area"] == ["relation 20"]  # 21 was drawn
    assert any("1 elements deleted in the editor" in n for n in vm.notes)


def test_osm_skips_what_the_editor_deleted_and_says_so(tmp_path):
    pytest.importorskip("osmium")
    from bevclassic.vector import read_vector_map

    def osm(mark: str) -> str:
        return ("<?xml version='1.0'?><osm version='0.6' generator='JOSM'>"
                "<node id='1' visible='true' lat='49.0' lon='8.4' /><node id='2' visible='true' lat='49.0' lon='8.402' />"
                "<node id='3' visible='true' lat='49.001' lon='8.4' /><node id='4' visible='true' lat='49.001' "
                "lon='8.402' /><way id='10' visible='true'><nd ref='1' /><nd ref='2' /><tag k='highway' "
                f"v='residential' /></way><way id='11' {mark}><nd ref='3' /><nd ref='4' />"
                "<tag k='highway' v='residential' /></way></osm>")

    p = tmp_path / "m.osm"
    p.write_text(osm("visible='true'"))
    assert [f.id for f in read_vector_map(p).features] == ["way 10", "way 11"]
    for mark in ("action='delete' visible='true'", "visible='false'"):  # JOSM's unsent deletion, OSM history's
        p.write_text(osm(mark))
        vm = read_vector_map(p)
        assert [f.id for f in vm.features] == ["way 10"], mark  # way 11 was drawn as a road
        assert any("1 elements deleted in the editor" in n for n in vm.notes)


# --- bc.localize: a resolution / bounds / mask given with a raster object is not ignored -------------
def _crossing_world():
    """A 200 m map of two crossing roads and the query at a pose on one of them."""
    import bevclassic as bc

    m = np.zeros((6, 400, 400), bool)
    m[0, 190:210, :] = True
    m[0, :, 100:115] = True
    world = bc.MapRaster(m, bc.CLASSES, bc.MapFrame((0.0, 0.0, 200.0, 200.0), 0.5))
    return world, bc.render_query(world, bc.Pose2D(60.0, 100.0, 0.3))


def test_localize_refuses_a_resolution_bounds_or_mask_that_a_raster_object_would_ignore():
    import bevclassic as bc

    world, q = _crossing_world()
    # each was silently dropped: the raster's own frame / mask was used
    with pytest.raises(ValueError, match="query is a BEVRaster at 0.5 m/px; query_resolution=0.25"):
        bc.localize(q, world, query_resolution=0.25)
    with pytest.raises(ValueError, match="carries its own validity mask"):
        bc.localize(q, world, query_valid=np.zeros(q.shape, bool))
    with pytest.raises(ValueError, match="map is a MapRaster .* bounds apply to an array"):
        bc.localize(q, world, bounds=(100.0, 0.0, 300.0, 200.0))
    # the same values as the rasters' own are no conflict; an array still defaults to 0.5 m/px
    r = bc.localize(q, world, resolution=0.5, bounds=(0, 0, 200, 200), query_resolution=0.5, grid_cells=4)
    assert r.ok and abs(r.pose.x - 60.0) < 2 and abs(r.pose.y - 100.0) < 2
    assert bc.as_query(q.to_bitmask()).resolution == 0.5


def test_localize_refuses_preset_or_overrides_beside_a_localizer_they_would_not_change():
    import bevclassic as bc

    world, q = _crossing_world()
    loc = bc.Localizer()
    for kw in ({"overrides": {"top_k": 3}}, {"preset": "accurate"}):  # both were dropped: loc's config ran
        with pytest.raises(ValueError, match="localizer= is already configured"):
            bc.localize(q, world, localizer=loc, grid_cells=4, **kw)
    assert bc.localize(q, world, localizer=loc, grid_cells=4).ok


def test_evaluate_into_a_file_is_named_as_such_before_any_work(tmp_path):
    import bevclassic as bc
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=34, samples=1, town_size_m=800.0)
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    with pytest.raises(InputError, match="notes.txt: out must be a folder, but this is a file"):
        bc.evaluate(tmp_path / "d", notes, plots=False)  # was FileExistsError "[Errno 17] File exists"
    assert notes.read_text() == "mine"


# --- JSON a user hands over, too deep or with an integer past float range: one line, no traceback ------
def test_eval_into_a_folder_whose_config_json_is_nested_too_deeply_is_refused_in_one_line(tmp_path, capsys):
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=35, samples=1, town_size_m=800.0)
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.json").write_text("[" * 100_000 + "]" * 100_000)  # was a RecursionError traceback
    assert main(["eval", str(tmp_path / "d"), "--out", str(run), "-q", "--no-plots"]) == 1
    assert "is not a bevclassic run folder" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]


def test_bev_T_with_an_integer_past_float_range_and_av2_sweep_poses_too_deep_are_named(tmp_path, capsys):
    from bevclassic.builders.av2 import read_av2_poses
    from bevclassic.cli import main

    pts = np.random.default_rng(0).uniform(-20, 20, (3000, 4)).astype("<f4")
    pts[:, 2] = -1.8
    pts.tofile(tmp_path / "c.bin")
    big = "1" + "0" * 400
    T = f"[[{big},0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"  # was "OverflowError: int too large to convert to float"
    assert main(["bev", str(tmp_path / "c.bin"), "--out", str(tmp_path / "b"), "--T", T]) == 2  # a usage error (probe26)
    # named as the option (session 19; it was the dataset's key 'sensors.T_ego_lidar')
    assert "--T: must be a finite 4x4 matrix" in capsys.readouterr().err
    log = tmp_path / "log"
    (log / "derived").mkdir(parents=True)
    (log / "derived" / "sweep_poses.json").write_text("[" * 100_000 + "]" * 100_000)  # a RecursionError traceback
    with pytest.raises(InputError, match="sweep_poses.json: JSON nested too deeply"):
        read_av2_poses(log)
    (log / "derived" / "sweep_poses.json").write_text('{"sweeps": [1]}')  # an AttributeError traceback
    with pytest.raises(InputError, match="cannot read sweep poses"):
        read_av2_poses(log)


# --- a ring column that is no laser index is dropped, not cast to int16 with a printed warning -------
def test_a_ring_of_nan_or_past_int16_is_dropped_not_cast_with_a_printed_warning(tmp_path, capfd):
    import warnings

    from bevclassic.lidar.io import read_point_cloud

    rng = np.random.default_rng(0)
    n = 3000
    xyz = np.c_[rng.uniform(-30, 30, (n, 2)), np.full(n, -1.8)]
    np.savez(tmp_path / "nan.npz", xyz=xyz, intensity=np.ones(n), ring=np.where(np.arange(n) % 2, np.nan, 3.0))
    np.savez(tmp_path / "big.npz", xyz=xyz, intensity=np.ones(n), ring=np.full(n, 10 ** 6))
    np.savez(tmp_path / "ok.npz", xyz=xyz, intensity=np.ones(n), laser_number=np.arange(n) % 32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "RuntimeWarning: invalid value encountered in cast" was printed
        assert read_point_cloud(tmp_path / "nan.npz").ring is None  # NaN was read as laser 0
        assert read_point_cloud(tmp_path / "big.npz").ring is None  # 10**6 wrapped round to 16960
        ok = read_point_cloud(tmp_path / "ok.npz")
    assert ok.ring.dtype == np.int16 and list(ok.ring[:4]) == [0, 1, 2, 3]
    np.save(tmp_path / "five.npy", np.c_[xyz, np.ones(n), np.arange(n) % 32])  # an .npy's 5th column: as before
    assert list(read_point_cloud(tmp_path / "five.npy").ring[:3]) == [0, 1, 2]
    assert capfd.readouterr().err == ""


def test_an_npy_of_points_as_columns_says_transpose_it(tmp_path):
    from bevclassic.lidar.io import read_point_cloud

    xyz = np.random.default_rng(0).uniform(-30, 30, (3000, 3))
    np.save(tmp_path / "t.npy", xyz.T.copy())  # (3, 3000): read as 3 points of 3000 columns
    with pytest.raises(InputError, match=r"t.npy: array of shape \(3, 3000\) holds the points as columns.*"
                                         r"transpose it"):
        read_point_cloud(tmp_path / "t.npy")  # was "only 3 of 3 points are finite ...; at least 50 are needed"


# --- a run folder's run.lock that is a link is refused: it emptied the file it pointed to ------------
def test_a_run_lock_that_is_a_symlink_is_refused_and_its_target_kept(tmp_path):
    from bevclassic._io import FolderLock

    precious = tmp_path / "notes.txt"
    precious.write_text("my notes")
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.lock").symlink_to(precious)  # e.g. a run folder copied with cp -rs
    with pytest.raises(InputError, match="run.lock: is a symbolic link .* remove the link"):
        FolderLock(run)
    assert precious.read_text() == "my notes"  # the lock wrote its holder there, and emptied it on release
    (run / "run.lock").unlink()
    (run / "run.lock").symlink_to(tmp_path / "nowhere")
    with pytest.raises(InputError, match="is a symbolic link"):
        FolderLock(run)
    assert not (tmp_path / "nowhere").exists()  # was created through the link
    (run / "run.lock").unlink()
    import os

    with FolderLock(run):  # a plain lock file as before: the holder written, emptied on release
        assert json.loads((run / "run.lock").read_text())["pid"] == os.getpid()
    assert (run / "run.lock").read_text() == ""


def test_eval_refuses_a_predictions_file_that_is_a_link_and_leaves_its_target_alone(tmp_path, capsys):
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=36, samples=2, town_size_m=800.0)
    assert main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "a"), "--limit", "1", "-q", "--no-plots"]) == 0
    b = tmp_path / "b"
    b.mkdir()
    (b / "predictions.jsonl").symlink_to(tmp_path / "a" / "predictions.jsonl")  # "resume a copy" of run a
    before = (tmp_path / "a" / "predictions.jsonl").read_bytes()
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "d"), "--out", str(b), "-q", "--no-plots"]) == 1
    assert "predictions.jsonl: is a symbolic link" in capsys.readouterr().err
    assert (tmp_path / "a" / "predictions.jsonl").read_bytes() == before  # run a got b's second sample appended


# --- a camera JPEG with an EXIF orientation is refused: OpenCV turned it, K describes one grid only ---
def test_a_camera_image_with_an_exif_orientation_is_refused_not_turned_silently(tmp_path):
    PIL = pytest.importorskip("PIL.Image")
    from bevclassic.camera.rig import read_image

    a = np.zeros((100, 200, 3), np.uint8)
    for o, shape in ((1, (100, 200, 3)), (6, None), (3, None)):
        im = PIL.fromarray(a)
        exif = im.getexif()
        exif[0x0112] = o
        im.save(tmp_path / f"o{o}.jpg", exif=exif.tobytes())
        if shape:
            assert read_image(tmp_path / f"o{o}.jpg").shape == shape
        else:  # 6 was read as 200 x 100 (turned) against a K of the 200 x 100 stored grid, without a word
            with pytest.raises(InputError, match=f"carries EXIF orientation {o}"):
                read_image(tmp_path / f"o{o}.jpg")
    PIL.fromarray(a).save(tmp_path / "plain.jpg")
    assert read_image(tmp_path / "plain.jpg").shape == (100, 200, 3)
    # a big-endian (Motorola) EXIF block, as many cameras write it
    from bevclassic.camera.rig import _image_header

    tiff = b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x08\x00\x00"
    app1 = b"Exif\x00\x00" + tiff + b"\x00\x00\x00\x00"
    sof = b"\xff\xc0\x00\x11\x08" + (100).to_bytes(2, "big") + (200).to_bytes(2, "big")
    (tmp_path / "mm.jpg").write_bytes(b"\xff\xd8\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + sof)
    assert _image_header(tmp_path / "mm.jpg") == ((200, 100), 8)


def test_a_camera_whose_principal_point_lies_outside_its_image_is_refused(tmp_path):
    import cv2

    from bevclassic.camera.rig import cameras_from_sensors

    K = [[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]]  # nuScenes CAM_FRONT, 1600 x 900
    T = [[0, 0, 1, 1.7], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]
    cv2.imwrite(str(tmp_path / "half.jpg"), np.zeros((450, 800, 3), np.uint8))  # the image halved, K kept
    cv2.imwrite(str(tmp_path / "full.jpg"), np.zeros((900, 1600, 3), np.uint8))
    sensors = {"cameras": [{"name": "CAM_FRONT", "image": "half.jpg", "K": K, "T_ego_cam": T}]}
    with pytest.raises(InputError) as e:  # was projected with cx 816 beyond the 800 px edge, without a word
        cameras_from_sensors(sensors, tmp_path, file_for_errors=tmp_path / "samples.jsonl", line=3)
    assert "samples.jsonl:3, key 'sensors.cameras[0]'" in str(e.value)
    assert "principal point (816, 491) lies outside the middle of the 800 x 450 image" in str(e.value)
    sensors["cameras"][0]["image"] = "full.jpg"
    (cam, img), = cameras_from_sensors(sensors, tmp_path)
    assert cam.size == (1600, 900) and img.shape == (900, 1600, 3)


def test_validate_takes_a_camera_size_from_images_without_a_readable_header_and_accepts_crops(tmp_path):
    # review16b: a BMP (no PNG / JPEG header) and a JPEG with 64 KiB before its frame header were checked
    # against a made-up 1600 x 900; a camera cut to its lower half (cy 41.5 of 450) was refused as "another size"
    import cv2

    from bevclassic.camera.rig import _image_header, cameras_from_sensors

    K = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]
    T = [[0, 0, 1, 1.7], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]
    cv2.imwrite(str(tmp_path / "a.bmp"), np.zeros((480, 640, 3), np.uint8))
    jpg = cv2.imencode(".jpg", np.zeros((480, 640, 3), np.uint8))[1].tobytes()
    pad = b"\xff\xfe" + (0xFFF0).to_bytes(2, "big") + bytes(0xFFEE)  # a 64 KiB comment segment
    (tmp_path / "padded.jpg").write_bytes(jpg[:2] + pad + jpg[2:])
    assert _image_header(tmp_path / "padded.jpg") == ((640, 480), None)
    for name in ("a.bmp", "padded.jpg"):
        sensors = {"cameras": [{"name": "c", "image": name, "K": K, "T_ego_cam": T}]}
        (cam, img), = cameras_from_sensors(sensors, tmp_path, load_images=False)  # validate's deep pass
        assert cam.size == (640, 480) and img is None
    nus = [[1266.0, 0.0, 816.0], [0.0, 1266.0, 41.5], [0.0, 0.0, 1.0]]  # CAM_FRONT's K, its lower half kept
    cv2.imwrite(str(tmp_path / "lower.jpg"), np.zeros((450, 1600, 3), np.uint8))
    sensors = {"cameras": [{"name": "CAM_FRONT", "image": "lower.jpg", "K": nus, "T_ego_cam": T}]}
    (cam, _), = cameras_from_sensors(sensors, tmp_path)
    assert cam.size == (1600, 450)


# --- a sensor -> ego transform in millimetres is named, not applied ----------------------------------
def test_a_sensor_mounting_in_millimetres_is_refused_naming_line_and_key(tmp_path):
    from bevclassic.dataset import validate_dataset
    from bevclassic.lidar.io import read_point_cloud
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=37, samples=1, town_size_m=800.0, sensors=("lidar",))
    line = json.loads((d / "samples.jsonl").read_text())
    mm = [[1, 0, 0, 900.0], [0, 1, 0, 0], [0, 0, 1, 1800.0], [0, 0, 0, 1]]  # the format's example, in mm
    line["sensors"]["T_ego_lidar"] = mm
    (d / "samples.jsonl").write_text(json.dumps(line) + "\n")
    _, errors, _ = validate_dataset(d)  # was valid: the sweep moved 2 km up, the BEV empty
    assert len(errors) == 1 and "samples.jsonl:1, key 'sensors.T_ego_lidar'" in errors[0]
    assert "places the sensor 2012.46 m from the ego origin" in errors[0] and "millimetres" in errors[0]
    with pytest.raises(InputError, match="more than 50 m"):
        read_point_cloud(d / line["sensors"]["lidar"], line["sensors"]["lidar_format"], T=np.array(mm))
    metres = np.array(mm) / np.array([[1, 1, 1, 1000], [1, 1, 1, 1000], [1, 1, 1, 1000], [1, 1, 1, 1]])
    assert len(read_point_cloud(d / line["sensors"]["lidar"], line["sensors"]["lidar_format"], T=metres)) > 0


def test_a_failure_reason_with_a_bar_or_a_newline_keeps_the_report_table_whole(tmp_path):
    import bevclassic as bc
    from bevclassic.report import render_report
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=38, samples=1, town_size_m=800.0)
    run = bc.evaluate(tmp_path / "d", tmp_path / "r", plots=False)
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())["localizer"]
    m = dict(run.metrics, failures={"no match | low\nscore": 2})  # another tool's free-text reason
    text = render_report(m, config=cfg, label="x", dataset="d")
    table = text[text.index("| reason | samples |"):].split("\n\n")[0].splitlines()
    assert table[2] == "| no match \\| low score | 2 |" and len(table) == 3  # was split over two rows


def test_validate_reads_camera_image_headers_for_what_eval_would_refuse(tmp_path):
    import cv2

    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=39, samples=1, town_size_m=800.0, sensors=("camera",))
    assert validate_dataset(d)[1] == []
    line = json.loads((d / "samples.jsonl").read_text())
    img = d / line["sensors"]["cameras"][0]["image"]
    full = cv2.imread(str(img))
    cv2.imwrite(str(img), cv2.resize(full, (full.shape[1] // 2, full.shape[0] // 2)))  # halved, K kept
    _, errors, _ = validate_dataset(d)  # was valid; eval then failed the sample
    assert len(errors) == 1 and "samples.jsonl:1, key 'sensors.cameras[0]'" in errors[0]
    assert "principal point" in errors[0] and "lies outside" in errors[0]


def test_an_ascii_pcd_whose_data_is_one_endless_line_is_refused_at_the_row_cap(tmp_path):
    from bevclassic.lidar.io import read_point_cloud

    p = tmp_path / "zeros.pcd"  # an ascii header over binary bytes without a newline: read as one line, whole
    p.write_bytes(_pcd_text("x y z", ["0 0 0"] * 3).encode().rsplit(b"DATA ascii\n", 1)[0] + b"DATA ascii\n"
                  + bytes(8 << 20))
    with pytest.raises(InputError, match=r"zeros.pcd:12, key 'DATA': a data row longer than 65536 bytes"):
        read_point_cloud(p)
    q = tmp_path / "zeros.ply"  # the .ply reader counted its ascii rows the same way
    q.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"property float z\nend_header\n" + bytes(8 << 20))
    with pytest.raises(InputError, match=r"zeros.ply:8, key 'format': a data row longer than 65536 bytes"):
        read_point_cloud(q)


# --- a limit set in the process holds in eval's pool workers too --------------------------------------
def test_a_limit_set_by_the_library_holds_in_evals_pool_workers(tmp_path, monkeypatch):
    import bevclassic as bc
    from bevclassic.raster import set_max_raster_mb
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=30, samples=2, town_size_m=800.0)
    monkeypatch.setenv("BEVCLASSIC_MAX_RASTER_MB", "2")  # the environment's limit: below one map (17 MiB)
    set_max_raster_mb(4096)  # the script raises it for its own run
    try:
        one = bc.evaluate(tmp_path / "d", tmp_path / "r1", workers=1, plots=False)
        two = bc.evaluate(tmp_path / "d", tmp_path / "r2", workers=2, plots=False)
    finally:
        set_max_raster_mb(None)
    assert one.errors == 0
    assert two.errors == 0  # every sample failed on the 2 MiB limit in the spawned workers


# --- a heading in degrees is a validate warning ---------------------------------------------------------
def test_a_yaw_beyond_two_pi_is_a_validate_warning_naming_line_and_key(tmp_path):
    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=31, samples=2, town_size_m=800.0)
    lines = [json.loads(t) for t in (d / "samples.jsonl").read_text().splitlines()]
    lines[1]["pose"]["yaw"] = 90.0  # degrees: read as 14 turns + 1.7 rad, heading recall scored against that
    (d / "samples.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    _, errors, summary = validate_dataset(d)
    assert errors == []  # the format allows any yaw: a warning, as for a pose outside its window
    assert len(summary["warnings"]) == 1
    assert "samples.jsonl:2, key 'pose.yaw': yaw 90 is more than 2 pi: degrees?" in summary["warnings"][0]


def test_an_empty_options_mapping_is_a_custom_preset_and_an_empty_sweep_reads_quietly(tmp_path, recwarn):
    # review16b: preset={} ran as "fast"; a sweep with no finite point and a ring column was a bare
    # ValueError from an empty reduction, with numpy's "Mean of empty slice" printed
    from bevclassic.lidar.io import read_point_cloud
    from bevclassic.presets import resolve

    assert resolve({})[0] == "custom" and resolve(None)[0] == "fast"
    p = tmp_path / "empty.npy"
    np.save(p, np.full((10, 5), np.nan))
    pc = read_point_cloud(p, "npy", min_points=0)
    assert len(pc.xyz) == 0 and pc.n_dropped == 10
    assert not [w for w in recwarn.list if issubclass(w.category, RuntimeWarning)]
