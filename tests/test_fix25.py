"""fix25: the defects probe25r found in the sensor readers, dataset builders and map readers, each against a
known truth (tests/test_fix25.py fails on the code before each fix)."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.errors import InputError
from bevclassic.lidar.io import read_point_cloud


def _sweep(n=400, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    inten = rng.uniform(0, 200, n).round().astype(np.float32)
    ring = rng.integers(0, 32, n).astype(np.uint16)
    return xyz, inten, ring


def _ply(path, xyz, columns, types):
    """A binary little-endian PLY of x, y, z (float) and ``columns`` written with the PLY type names ``types``."""
    np_type = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int16": "<i2", "uint16": "<u2",
               "int": "<i4", "uint": "<u4", "int8": "i1", "uint32": "<u4", "float": "<f4", "double": "<f8"}
    dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + [(k, np_type[t]) for k, t in zip(columns, types)]
    rec = np.zeros(len(xyz), dt)
    rec["x"], rec["y"], rec["z"] = xyz.T
    for k, v in columns.items():
        rec[k] = v
    head = ("ply\nformat binary_little_endian 1.0\n" f"element vertex {len(xyz)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            + "".join(f"property {t} {k}\n" for k, t in zip(columns, types)) + "end_header\n")
    path.write_bytes(head.encode() + rec.tobytes())
    return path


# --- finding 2: intensity fields named Intensity / scalar_Intensity / REFLECTANCE ----------------------------
@pytest.mark.parametrize("name", ["Intensity", "scalar_Intensity", "REFLECTANCE"])
def test_intensity_field_matched_regardless_of_case(tmp_path, name):
    xyz, inten, ring = _sweep()
    rec = np.zeros(len(xyz), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (name, "<f4"), ("Ring", "<u2")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec[name], rec["Ring"] = inten, ring
    np.save(tmp_path / "c.npy", rec)
    np.savez(tmp_path / "c.npz", xyz=xyz, **{name: inten})
    _ply(tmp_path / "c.ply", xyz, {name: inten, "ring": ring}, ["float", "uchar"])
    for f in ("c.npy", "c.npz", "c.ply"):
        c = read_point_cloud(tmp_path / f)
        assert c.intensity is not None, f
        np.testing.assert_array_equal(c.intensity, inten)
    np.testing.assert_array_equal(read_point_cloud(tmp_path / "c.npy").ring, ring)


def test_feather_reflectance_column(tmp_path):
    pa = pytest.importorskip("pyarrow")
    feather = pytest.importorskip("pyarrow.feather")
    xyz, inten, ring = _sweep()
    feather.write_feather(pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "Reflectance": inten}),
                          tmp_path / "c.feather")
    np.testing.assert_array_equal(read_point_cloud(tmp_path / "c.feather").intensity, inten)


# --- finding 3: PLY properties of types open3d skips (ushort, short, char, uint) ------------------------------
@pytest.mark.parametrize("kind", ["binary_little_endian", "binary_big_endian", "ascii"])
@pytest.mark.parametrize("typ", ["ushort", "short", "uint"])
def test_ply_types_open3d_skips_are_read(tmp_path, typ, kind):
    pytest.importorskip("open3d")
    xyz, inten, ring = _sweep()
    inten16 = (inten * 100).astype(np.uint16)
    path = _ply(tmp_path / "o.ply", xyz, {"intensity": inten16, "ring": ring}, [typ, "ushort"])
    if kind != "binary_little_endian":  # the same values in the other two encodings
        text = path.read_bytes()
        head, data = text.split(b"end_header\n")
        rec = np.frombuffer(data, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", {
            "ushort": "<u2", "short": "<i2", "uint": "<u4"}[typ]), ("ring", "<u2")]))
        head = head.replace(b"binary_little_endian", kind.encode())
        if kind == "ascii":
            body = "".join(f"{float(x)!r} {float(y)!r} {float(z)!r} {int(i)} {int(r)}\n" for x, y, z, i, r in rec)
            path.write_bytes(head + b"end_header\n" + body.encode())
        else:
            path.write_bytes(head + b"end_header\n" + rec.astype(rec.dtype.newbyteorder(">")).tobytes())
    c = read_point_cloud(path)
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_array_equal(c.intensity, inten16.astype(np.float32))
    np.testing.assert_array_equal(c.ring, ring)


# --- finding 9: a cloud of zeros, or of byte-swapped floats -------------------------------------------------
def test_cloud_of_zeros_or_byteswapped_refused(tmp_path):
    np.zeros((5000, 4), np.float32).tofile(tmp_path / "zeros.bin")
    xyz, inten, _ = _sweep(5000)
    xyz = (xyz * 8).round() / 8  # short mantissas (as a real sweep's) byte-swap into denormals, ~1e-38 m
    np.c_[xyz, inten].astype(">f4").tofile(tmp_path / "be.bin")
    for f in ("zeros.bin", "be.bin"):
        with pytest.raises(InputError, match="within 0.001 m of the sensor") as e:
            read_point_cloud(tmp_path / f)
        assert e.value.file.endswith(f)
    np.c_[xyz, inten].astype("<f4").tofile(tmp_path / "le.bin")  # the same sweep in its byte order reads
    assert len(read_point_cloud(tmp_path / "le.bin")) == 5000


# --- finding 15: PCL padding fields '_' given twice crashed open3d -----------------------------------------
def test_pcd_with_two_padding_fields_read_with_numpy_or_refused(tmp_path):
    """open3d crashed on two padding fields (it corrupts its heap): a binary file is read with numpy, its values
    as written; an ascii one is refused at its FIELDS line (session 25: it had refused every such file)."""
    xyz, inten, _ = _sweep()
    n = len(xyz)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "<f4"), ("intensity", "<f4"), ("__", "<f4")])
    r = np.zeros(n, dt)
    r["x"], r["y"], r["z"] = xyz.T
    r["intensity"] = inten
    h = (f"VERSION 0.7\nFIELDS x y z _ intensity _\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\n"
         f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    (tmp_path / "pad2.pcd").write_bytes(h.encode() + r.tobytes())
    cloud = read_point_cloud(tmp_path / "pad2.pcd")
    assert np.array_equal(cloud.xyz, np.stack([r["x"], r["y"], r["z"]], 1))
    assert np.array_equal(cloud.intensity, r["intensity"])
    rows = "".join(f"{a} {b} {c} 0 {d} 0\n" for a, b, c, d in zip(r["x"][:5], r["y"][:5], r["z"][:5], inten[:5]))
    h = ("VERSION 0.7\nFIELDS x y z _ intensity _\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\n"
         "WIDTH 5\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 5\nDATA ascii\n")
    (tmp_path / "pad2a.pcd").write_text(h + rows)
    with pytest.raises(InputError, match="padding") as e:
        read_point_cloud(tmp_path / "pad2a.pcd")
    assert (e.value.line, e.value.key) == (2, "FIELDS")


# --- Lanelet2 fixtures: one lanelet 146 m x 5.6 m, its tags and extra elements given -------------------------
def _lanelet_osm(path, lanelet_tags=None, extra=""):
    def node(i, la, lo):
        return f"  <node id='{i}' lat='{la}' lon='{lo}'/>\n"

    def way(i, refs, tags):
        return (f"  <way id='{i}'>\n" + "".join(f"    <nd ref='{r}'/>\n" for r in refs)
                + "".join(f"    <tag k='{k}' v='{v}'/>\n" for k, v in tags.items()) + "  </way>\n")

    tags = {"type": "lanelet", "subtype": "road"} if lanelet_tags is None else lanelet_tags
    rel = ("  <relation id='100'>\n    <member type='way' ref='11' role='left'/>\n"
           "    <member type='way' ref='10' role='right'/>\n"
           + "".join(f"    <tag k='{k}' v='{v}'/>\n" for k, v in tags.items()) + "  </relation>\n")
    body = (node(1, 49.0, 8.40) + node(2, 49.0, 8.402) + node(3, 49.00005, 8.40) + node(4, 49.00005, 8.402)
            + way(10, [1, 2], {"type": "line_thin", "subtype": "solid"})
            + way(11, [3, 4], {"type": "line_thin", "subtype": "dashed"}))
    path.write_text("<?xml version='1.0'?>\n<osm version='0.6'>\n" + body + extra + rel + "</osm>\n")
    return path


# --- finding 6: Lanelet2 lanelets without subtype, bus / emergency lanes, play streets, shared walkways ------
def test_lanelet2_subtypes_by_the_specification(tmp_path):
    from bevclassic.vector.lanelet2 import read_lanelet2

    road = read_lanelet2(_lanelet_osm(tmp_path / "road.osm"))
    area = road.area("drivable_area").area
    assert 700 < area < 1000 and len(road.lanes) == 1  # 146 m x 5.6 m
    for sub, lanes in ((None, 1), ("play_street", 1), ("bus_lane", 0), ("emergency_lane", 0)):
        tags = {"type": "lanelet"} if sub is None else {"type": "lanelet", "subtype": sub}
        m = read_lanelet2(_lanelet_osm(tmp_path / f"{sub}.osm", tags))
        assert m.area("drivable_area").area == pytest.approx(area), sub
        assert len(m.lanes) == lanes, sub
        assert not m.notes, (sub, m.notes)
    m = read_lanelet2(_lanelet_osm(tmp_path / "sw.osm", {"type": "lanelet", "subtype": "shared_walkway"}))
    assert m.area("walkway").area == pytest.approx(area) and m.area("drivable_area").area == 0
    m = read_lanelet2(_lanelet_osm(tmp_path / "bike.osm", {"type": "lanelet", "subtype": "bicycle_lane"}))
    assert m.area("drivable_area").area == 0 and m.notes == ("skipped 1 lanelet subtype=bicycle_lane",)


# --- finding 5a: Lanelet2 ids given twice -------------------------------------------------------------------
@pytest.mark.parametrize("extra, element", [
    ("  <node id='2' lat='49.01' lon='8.45'/>\n", "node 2"),
    ("  <way id='10'>\n    <nd ref='1'/>\n    <nd ref='3'/>\n    <tag k='type' v='virtual'/>\n  </way>\n", "way 10"),
    ("  <relation id='100'>\n    <tag k='type' v='regulatory_element'/>\n  </relation>\n", "relation 100"),
])
def test_lanelet2_id_given_twice_refused(tmp_path, extra, element):
    from bevclassic.vector.lanelet2 import read_lanelet2

    path = _lanelet_osm(tmp_path / "dup.osm", extra=extra)
    tag, eid = element.split()
    lines = [i + 1 for i, t in enumerate(path.read_text().splitlines()) if f"<{tag} id='{eid}'" in t]
    assert len(lines) == 2
    with pytest.raises(InputError, match=f"{element} is given twice \\(lines {lines[0]} and {lines[1]}\\)") as e:
        read_lanelet2(path)
    assert (e.value.line, e.value.key) == (lines[1], element)
    # the second one deleted in the editor (JOSM's action='delete'): no duplicate, the map reads
    path.write_text(path.read_text().replace(extra, extra.replace(f"id='{eid}'", f"id='{eid}' action='delete'")))
    assert read_lanelet2(path).area("drivable_area").area > 700


# --- nuScenes builder: findings 5b (names / tokens twice), 12 (a next chain that comes back), 13 (bad records) -
def _nus(tmp_path, edit=None, table=None):
    import json
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from test_builders import write_nuscenes_fixture

    root = tmp_path / "nus"
    write_nuscenes_fixture(root)
    if edit is not None:
        p = root / "v1.0-trainval" / f"{table}.json"
        rows = json.loads(p.read_text())
        edit(rows)
        p.write_text(json.dumps(rows))
    return root


def test_nuscenes_scene_name_given_twice_refused(tmp_path):
    from bevclassic.builders import build_nuscenes

    def dup(rows):  # a second 'scene-0003', whose keyframes are those of train scene-0001
        rows.append(dict(rows[0], token="scX", first_sample_token="scene-0001_s0"))

    with pytest.raises(InputError, match="'scene-0003' is the name of records 0 and 2") as e:
        build_nuscenes(_nus(tmp_path, dup, "scene"), tmp_path / "ds")
    assert e.value.file.endswith("scene.json") and e.value.key == "[2].name"
    assert not (tmp_path / "ds" / "samples.jsonl").exists()


def test_nuscenes_token_given_twice_refused(tmp_path):
    from bevclassic.builders import build_nuscenes

    def dup(rows):
        rows.append(dict(rows[0], translation=[900.0, 250.0, 0.0]))

    with pytest.raises(InputError, match="is the token of records 0 and") as e:
        build_nuscenes(_nus(tmp_path, dup, "ego_pose"), tmp_path / "ds")
    assert e.value.file.endswith("ego_pose.json")


def test_nuscenes_sample_chain_that_comes_back_refused(tmp_path):
    from bevclassic.builders import build_nuscenes

    def cycle(rows):
        for r in rows:
            if r["token"] == "scene-0003_s2":
                r["next"] = "scene-0003_s0"

    with pytest.raises(InputError, match="comes back to 'scene-0003_s0'") as e:
        build_nuscenes(_nus(tmp_path, cycle, "sample"), tmp_path / "ds")
    assert e.value.file.endswith("sample.json") and e.value.key == "sample(scene-0003_s2).next"


@pytest.mark.parametrize("table, edit, key", [
    ("sample_data", lambda rows: rows[0].pop("calibrated_sensor_token"),
     "sample_data(sd_LIDAR_TOP_scene-0003_s0).calibrated_sensor_token"),
    ("ego_pose", lambda rows: rows[0].__setitem__("translation", [float("nan"), 250.0, 0.0]),
     "ego_pose(ego_scene-0003_s0).translation"),
    ("ego_pose", lambda rows: rows[0].__setitem__("translation", ["100", "250", "0"]),
     "ego_pose(ego_scene-0003_s0).translation"),
    ("ego_pose", lambda rows: rows[0].__setitem__("rotation", [0, 0, 0, 0]), "ego_pose(ego_scene-0003_s0).rotation"),
    ("ego_pose", lambda rows: rows[0].__setitem__("translation", [100e3, 250e3, 0.0]),
     "ego_pose(ego_scene-0003_s0).translation"),
])
def test_nuscenes_bad_records_named(tmp_path, table, edit, key):
    from bevclassic.builders import build_nuscenes

    with pytest.raises(InputError) as e:
        build_nuscenes(_nus(tmp_path, edit, table), tmp_path / "ds")
    assert e.value.file.endswith(f"{table}.json") and e.value.key == key, str(e.value)


# --- AV2 builder: findings 5c (a timestamp given two poses) and 13 (NaN, zero quaternion, millimetres) -------
@pytest.fixture
def av2_log(tmp_path):
    """A copy of the real AV2 log whose pose feather ``edit(columns, i)`` changes (i: the first sweep's row)."""
    import os
    from pathlib import Path

    from conftest import real_data

    src = Path(real_data("av2-pit-7fab2350"))
    pa = pytest.importorskip("pyarrow")
    pf = pytest.importorskip("pyarrow.feather")

    def make(edit):
        t = pf.read_table(src / "city_SE3_egovehicle.feather")
        cols = {k: t.column(k).to_numpy().copy() for k in t.column_names}
        i = int(np.flatnonzero(cols["timestamp_ns"] == 315966265259836000)[0])
        cols = edit(cols, i) or cols
        d = tmp_path / "log"
        (d / "sensors").mkdir(parents=True)
        os.symlink(src / "map", d / "map")
        os.symlink(src / "sensors" / "lidar", d / "sensors" / "lidar")
        pf.write_feather(pa.table(cols), d / "city_SE3_egovehicle.feather")
        return d
    return make


def _dup_east(c, i):
    c = {k: np.r_[v, v[i:i + 1]] for k, v in c.items()}
    c["tx_m"][-1] += 100
    return c


@pytest.mark.parametrize("edit, key, match", [
    (_dup_east, "timestamp_ns", "315966265259836000 has 2 poses"),
    (lambda c, i: c["tx_m"].__setitem__(i, np.nan), "tx_m", "timestamp 315966265259836000 is not a finite"),
    (lambda c, i: [c[q].__setitem__(i, 0) for q in ("qw", "qx", "qy", "qz")] and None, "qw", "zero quaternion"),
    (lambda c, i: c["qw"].__setitem__(i, np.nan), "qw", "not a finite number"),
    (lambda c, i: [c[q].__setitem__(slice(None), c[q] * 1000) for q in ("tx_m", "ty_m", "tz_m")] and None, "tx_m",
     "outside the map's extent .*millimetres"),
])
def test_av2_bad_poses_named(tmp_path, av2_log, edit, key, match):
    from bevclassic.builders import build_av2

    log = av2_log(edit)
    with pytest.raises(InputError, match=match) as e:
        build_av2(log, tmp_path / "ds")
    assert e.value.file.endswith("city_SE3_egovehicle.feather") and e.value.key == key


def test_av2_real_log_poses_unchanged(tmp_path, av2_log):
    """The real log's truth: the first sweep at x = 5223.81 (the data README), written as before."""
    import json

    from bevclassic.builders import build_av2

    build_av2(av2_log(lambda c, i: None), tmp_path / "ds")
    first = json.loads((tmp_path / "ds" / "samples.jsonl").read_text().splitlines()[0])
    assert first["pose"]["x"] == pytest.approx(5223.81, abs=0.01)


# --- CLI: finding 21 (usage errors exit 2), 16 (--frames bounded), 13 (--split a choice) ----------------------
def _exit_code(argv) -> int:
    from bevclassic.cli import main

    try:
        return main(argv)
    except SystemExit as e:  # argparse's own usage errors
        return e.code


@pytest.fixture
def karlsruhe():
    from conftest import real_data

    return str(real_data("lanelet2-karlsruhe") / "mapping_example.osm")


def test_dataset_usage_errors_exit_2(tmp_path, karlsruhe, capsys):
    from conftest import real_data

    av2 = str(real_data("av2-pit-7fab2350"))
    for extra in (["--res", "nan"], ["--max-raster-mb", "-5"]):
        assert _exit_code(["dataset", "from-map", karlsruhe, "--samples", "2", "--out", str(tmp_path / "a")]
                          + extra) == 2, extra
    assert _exit_code(["dataset", "av2", av2, "--out", str(tmp_path / "b"), "--res", "-1"]) == 2
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_from_map_frames_bounded(tmp_path, karlsruhe, capsys):
    from bevclassic.builders import build_from_map
    from bevclassic.builders.from_map import MAX_FRAMES
    from bevclassic.cli.dataset import MAX_FRAMES as CLI_MAX_FRAMES
    from bevclassic.vector import make_area, VectorMap

    assert CLI_MAX_FRAMES == MAX_FRAMES
    assert _exit_code(["dataset", "from-map", karlsruhe, "--samples", "2", "--out", str(tmp_path / "x"),
                       "--frames", "1000000"]) == 2
    assert "expected at most 100 frames" in capsys.readouterr().err and not (tmp_path / "x").exists()
    road = VectorMap((make_area([(0, 0), (300, 0), (300, 8), (0, 8)], id="r", cls="drivable_area"),))
    with pytest.raises(ValueError, match="frames must be a whole number from 1 to 100"):
        build_from_map(road, tmp_path / "y", samples=1, frames=MAX_FRAMES + 1)
    assert not (tmp_path / "y").exists()


def test_nuscenes_split_is_a_choice(tmp_path, capsys):
    assert _exit_code(["dataset", "nuscenes", "--dataroot", str(_nus(tmp_path)), "--out", str(tmp_path / "o"),
                       "--split", "foo"]) == 2
    assert "invalid choice: 'foo'" in capsys.readouterr().err


def test_bev_usage_errors_exit_2(tmp_path, capsys):
    xyz, inten, _ = _sweep()
    np.save(tmp_path / "sw.npy", np.c_[xyz, inten])
    ds = tmp_path / "ds"
    ds.mkdir()
    sw = str(tmp_path / "sw.npy")
    for argv in ([str(ds), "--out", str(tmp_path / "x1")], [sw, "--out", str(tmp_path / "x2"), "--id", "foo"],
                 [sw, "--out", str(tmp_path / "x3"), "--format", "xyz"],
                 [sw, "--out", str(tmp_path / "x4"), "--history", "2"]):
        assert _exit_code(["bev"] + argv) == 2, argv
    assert not any((tmp_path / f"x{i}").exists() for i in range(1, 5))
    assert _exit_code(["bev", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "x6")]) == 1  # bad data: 1
    assert _exit_code(["bev", sw, "--out", str(tmp_path / "x7"), "-q"]) == 0


# --- finding 17: a lon/lat GeoJSON took ~27 times its size in memory ------------------------------------------
def test_lonlat_geojson_memory_and_projection(tmp_path):
    import json
    import tracemalloc

    from bevclassic.geodesy import projection_for
    from bevclassic.vector.geojson import read_geojson

    rng = np.random.default_rng(0)
    feats, rings = [], []
    t = np.linspace(0, 2 * np.pi, 60)
    for _ in range(400):
        x0, y0 = rng.uniform(24.9, 24.96), rng.uniform(60.15, 60.2)
        r = [[round(x0 + 1e-4 * np.cos(a), 7), round(y0 + 5e-5 * np.sin(a), 7)] for a in t]
        r[-1] = r[0]
        rings.append(r)
        feats.append({"type": "Feature", "properties": {"layer": "walkway"},
                      "geometry": {"type": "Polygon", "coordinates": [r]}})
    path = tmp_path / "ll.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    read_geojson(path)  # imports and caches out of the measure
    tracemalloc.start()
    m = read_geojson(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 14 * path.stat().st_size, peak / path.stat().st_size  # the parsed JSON alone is ~8x; was 23x
    a = np.array([p for r in rings for p in r])
    proj = projection_for(a[:, 1], a[:, 0])
    for f, r in zip(m.features, rings):  # every vertex where the projection puts it
        r = np.array(r)[:-1]
        np.testing.assert_array_equal(np.asarray(f.geometry.exterior.coords)[:-1], proj.forward(r[:, 1], r[:, 0]))


# --- finding 7: GeoJSON lines of an area class without width_m; 14: from-map on a map whose road is only lines -
def _fc(path, feats):
    import json

    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": p, "geometry": {"type": t, "coordinates": c}} for p, t, c in feats]}))
    return path


_WALK = ({"layer": "walkway"}, "Polygon", [[[0, 0], [300, 0], [300, 300], [0, 300], [0, 0]]])


def test_geojson_area_class_line_needs_width(tmp_path):
    from bevclassic.vector.geojson import read_geojson

    for layer in ("road", "drivable_area", "sidewalk", "carpark_area"):
        p = _fc(tmp_path / "l.geojson", [_WALK, ({"layer": layer}, "LineString", [[10, 50], [290, 50]])])
        with pytest.raises(InputError, match="needs width_m") as e:
            read_geojson(p)
        assert e.value.key == "features[1].properties.width_m", layer
    p = _fc(tmp_path / "w.geojson", [_WALK, ({"layer": "road", "width_m": 7}, "LineString", [[10, 50], [290, 50]])])
    assert read_geojson(p).area("drivable_area").area == pytest.approx(280 * 7)
    p = _fc(tmp_path / "d.geojson", [_WALK, ({"layer": "divider"}, "LineString", [[10, 50], [290, 50]])])
    assert read_geojson(p).area("divider").area == pytest.approx(280 * 0.15)  # a line class keeps its width


def test_from_map_without_drivable_area_refused_before_writing(tmp_path):
    from bevclassic.builders import build_from_map
    from bevclassic.vector import VectorMap, make_area, make_line

    walk = make_area([(0, 0), (300, 0), (300, 300), (0, 300)], id="w", cls="walkway")
    lines = VectorMap((walk, make_line([(10, 50), (290, 50)], id="r", cls="drivable_area", width_m=None)))
    with pytest.raises(InputError, match="only lines") as e:
        build_from_map(lines, tmp_path / "a", samples=2)
    assert e.value.key == "drivable_area" and not (tmp_path / "a").exists()
    # a map of lon/lat degrees read as metres: 0.01 m x 0.005 m of road, queries that observe nothing
    tiny = VectorMap((make_area([(24.94, 60.17), (24.95, 60.17), (24.95, 60.175), (24.94, 60.175)], id="t",
                                cls="drivable_area"),))
    with pytest.raises(InputError, match="less than one 0.5 m pixel") as e:
        build_from_map(tiny, tmp_path / "b", samples=2)
    assert e.value.key == "drivable_area" and not (tmp_path / "b").exists()


# --- finding 10: a sweep without ground returns got a ground above the car ------------------------------------
def test_sweep_without_ground_returns_is_unobserved():
    from conftest import real_data

    from bevclassic.lidar.bev import lidar_bev
    from bevclassic.lidar.io import PointCloud

    z = np.load(real_data("av2-pit-7fab2350") / "derived" / "315966265259836000.npz")
    xyz, inten = z["xyz"], z["intensity"].astype(np.float32)
    full = lidar_bev(PointCloud(xyz, inten))
    assert full.raster.valid.sum() * full.raster.resolution ** 2 > 500  # the real sweep: ~1000 m2 observed
    high = xyz[:, 2] > 2.0  # walls, trees and lamp posts only
    bev = lidar_bev(PointCloud(xyz[high], inten[high]))
    assert bev.raster.valid.sum() == 0 and bev.raster.layers.sum() == 0
