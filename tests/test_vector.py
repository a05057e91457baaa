"""Vector-map model, readers and rasterizer on small hand-made maps with known answers."""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from bevclassic.errors import InputError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.raster import CLASSES
from bevclassic.vector import (VectorMap, make_area, make_line, map_frame_for, rasterize,
                               read_vector_map, render_vector_query)


# --- model ------------------------------------------------------------------------------
def test_self_intersecting_polygon_is_repaired_and_reported():
    bowtie = [(0, 0), (10, 10), (10, 0), (0, 10)]
    repairs: list[str] = []
    f = make_area(bowtie, id="poly-7", cls="drivable_area", repairs=repairs)
    assert f is not None and f.geometry.is_valid
    assert f.geometry.area == pytest.approx(50.0)  # two triangles of 25 m^2
    assert len(repairs) == 1 and "poly-7" in repairs[0] and "Self-intersection" in repairs[0]
    with pytest.raises(InputError, match="poly-7.*invalid polygon"):
        make_area(bowtie, id="poly-7", cls="drivable_area")


def test_degenerate_inputs_name_the_element():
    with pytest.raises(InputError, match="key 'a1'.*fewer than 3"):
        make_area([(0, 0), (1, 1), (0, 0)], id="a1", cls="walkway", source="m.json")
    with pytest.raises(InputError, match="l1.*NaN"):
        make_line([(0, 0), (float("nan"), 1)], id="l1", cls="divider")
    with pytest.raises(InputError, match="empty map"):
        VectorMap((), source="m.json")


# --- rasterizer ---------------------------------------------------------------------------
def _square_map(x0, y0, x1, y1, cls="drivable_area", holes=()):
    return VectorMap((make_area([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], holes, id="sq", cls=cls),))


@pytest.mark.parametrize("offset", [0.0, 0.3, 0.6])
def test_polygon_fill_is_subpixel_accurate(offset):
    # a 5 m x 3 m box at 1 m/px: exactly the pixels whose centres are inside are set
    vm = _square_map(2 + offset, 2, 7 + offset, 5)
    r = rasterize(vm, MapFrame((0, 0, 10, 10), 1.0))
    lay = r.layer("drivable_area")
    cols = np.flatnonzero(lay.any(0))
    centres = np.arange(10) + 0.5
    expect = np.flatnonzero((centres > 2 + offset) & (centres < 7 + offset))
    assert list(cols) == list(expect)
    assert lay.sum() == 15


def test_holes_stay_empty_and_windows_agree():
    vm = _square_map(0, 0, 40, 40, holes=[[(10, 10), (30, 10), (30, 30), (10, 30)]])
    full = rasterize(vm, MapFrame((0, 0, 40, 40), 0.5))
    lay = full.layer("drivable_area")
    assert lay.sum() == 80 * 80 - 40 * 40
    assert not lay[30:50, 30:50].any()
    win = rasterize(vm, MapFrame((5, 5, 25, 25), 0.5))
    assert np.array_equal(win.layers, full.crop((5, 5, 25, 25)).layers)


def test_lines_have_physical_width_but_at_least_one_pixel():
    thin = VectorMap((make_line([(1, 10), (19, 10)], id="d", cls="divider", width_m=0.15),))
    lay = rasterize(thin, MapFrame((0, 0, 20, 20), 0.5)).layer("divider")
    assert lay.any(0).sum() >= 35 and lay.sum(0).max() == 1        # 1 px wide, unbroken
    wide = VectorMap((make_line([(1, 10), (19, 10)], id="s", cls="stop_line", width_m=3.0),))
    lay = rasterize(wide, MapFrame((0, 0, 20, 20), 0.5)).layer("stop_line")
    assert lay[:, 20].sum() in (6, 7)                              # 3 m at 0.5 m/px
    diag = VectorMap((make_line([(1, 1), (19, 17)], id="g", cls="divider", width_m=0.05),))
    lay = rasterize(diag, MapFrame((0, 0, 20, 20), 0.5)).layer("divider")
    from scipy import ndimage
    assert ndimage.label(lay, structure=np.ones((3, 3)))[1] == 1   # connected


def test_dashed_lines_have_gaps_with_the_pattern():
    vm = VectorMap((make_line([(0, 5), (60, 5)], id="d", cls="divider", width_m=0.15, dash_m=(3.0, 6.0)),))
    lay = rasterize(vm, MapFrame((0, 0, 60, 10), 0.5)).layer("divider")
    on = lay.any(0)
    assert 0.25 < on.mean() < 0.45                                  # 3 of every 9 m
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0])))[::2]
    assert len(runs) == 7 and all(5 <= n <= 7 for n in runs)


def test_map_frame_for_snaps_to_the_pixel_grid_and_min_size():
    f = map_frame_for((10.2, 3.1, 20.7, 9.9), 0.5)
    assert f.bounds == (10.0, 3.0, 21.0, 10.0)
    g = map_frame_for((0, 0, 100, 390), 0.5, min_size_m=500)
    assert g.bounds[2] - g.bounds[0] == 500 and g.bounds[3] - g.bounds[1] == 500


def test_vector_query_matches_the_pose():
    # a 4 m wide road along x; an ego heading along +y sees it running left-right
    vm = VectorMap((make_area([(-60, -2), (60, -2), (60, 2), (-60, 2)], id="r", cls="drivable_area"),))
    q = render_vector_query(vm, Pose2D(0, 0, math.pi / 2), EgoFrame.square(20, 0.5))
    lay = q.layer("drivable_area") > 0.5
    assert lay.any(0).all() and lay.any(1).sum() == 8             # horizontal band 8 px tall
    assert q.valid[lay].all() and not q.valid.all()               # beyond the map: unknown


# --- readers ------------------------------------------------------------------------------
def _nuscenes_json(tmp_path, **edit):
    nodes = [{"token": f"n{i}", "x": x, "y": y} for i, (x, y) in enumerate(
        [(0, 0), (100, 0), (100, 50), (0, 50), (40, 20), (60, 20), (60, 30), (40, 30),
         (10, 5), (20, 5), (20, 45), (10, 45)])]
    d = {"version": "1.3", "node": nodes,
         "polygon": [{"token": "p0", "exterior_node_tokens": ["n0", "n1", "n2", "n3"],
                      "holes": [{"node_tokens": ["n4", "n5", "n6", "n7"]}]},
                     {"token": "p1", "exterior_node_tokens": ["n8", "n9", "n10", "n11"], "holes": []}],
         "line": [{"token": "l0", "node_tokens": ["n0", "n2"]}],
         "drivable_area": [{"token": "da0", "polygon_tokens": ["p0"]}],
         "ped_crossing": [{"token": "pc0", "polygon_token": "p1"}],
         "lane_divider": [{"token": "ld0", "line_token": "l0"}]}
    d.update(edit)
    p = tmp_path / "singapore-test.json"
    p.write_text(json.dumps(d))
    return p


def test_nuscenes_reader_layers_and_holes(tmp_path):
    vm = read_vector_map(_nuscenes_json(tmp_path), "nuscenes")
    assert vm.count()["drivable_area"] == 1 and vm.count()["ped_crossing"] == 1 and vm.count()["divider"] == 1
    r = rasterize(vm, MapFrame((0, 0, 100, 50), 1.0))
    assert r.layer("drivable_area").sum() == 5000 - 200
    assert not r.layer("drivable_area")[25, 50]                    # inside the hole
    div = r.layer("divider")
    assert div[47:, :3].any() and div[:3, 97:].any() and div.sum() < 200   # corner to corner


def test_nuscenes_reader_errors_name_file_and_element(tmp_path):
    p = _nuscenes_json(tmp_path, polygon=[{"token": "p0", "exterior_node_tokens": ["n0", "n1", "zz"]}])
    with pytest.raises(InputError, match=r"singapore-test.json.*polygon\(p0\).*node 'zz' does not exist"):
        read_vector_map(p, "nuscenes")
    p = _nuscenes_json(tmp_path, walkway=[])
    with pytest.raises(InputError, match="key 'walkway'.*present but empty"):
        read_vector_map(p, "nuscenes")
    p.write_text('{"node": [1, 2,,]}')
    with pytest.raises(InputError, match="singapore-test.json:1.*malformed JSON"):
        read_vector_map(p, "nuscenes")


def test_geojson_layers_by_property_and_bare_multipolygon(tmp_path):
    ring = [[0, 0], [20, 0], [20, 20], [0, 20], [0, 0]]
    hole = [[5, 5], [15, 5], [15, 15], [5, 15], [5, 5]]
    fc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "walkway"}, "geometry": {"type": "MultiPolygon",
                                                                            "coordinates": [[ring, hole]]}},
        {"type": "Feature", "properties": {"layer": "lane_divider", "dashed": True},
         "geometry": {"type": "LineString", "coordinates": [[0, 10], [20, 10]]}},
        {"type": "Feature", "properties": {"layer": "building"},
         "geometry": {"type": "Polygon", "coordinates": [ring]}}]}
    p = tmp_path / "city.geojson"
    p.write_text(json.dumps(fc))
    vm = read_vector_map(p)
    assert vm.count()["walkway"] == 1 and vm.count()["divider"] == 1
    assert any("building" in n for n in vm.notes)
    r = rasterize(vm, MapFrame((0, 0, 20, 20), 0.5))
    assert r.layer("walkway").sum() == 1600 - 400
    bare = tmp_path / "town_drivable_area.json"
    bare.write_text(json.dumps({"type": "MultiPolygon", "coordinates": [[ring]]}))
    assert read_vector_map(bare).classes_present() == ("drivable_area",)
    empty = tmp_path / "e.geojson"
    empty.write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    with pytest.raises(InputError, match="key 'features'.*empty"):
        read_vector_map(empty)


def test_av2_reader(tmp_path):
    pt = lambda x, y: {"x": x, "y": y, "z": 0.0}  # noqa: E731
    d = {"drivable_areas": {"1": {"id": 1, "area_boundary": [pt(0, 0), pt(50, 0), pt(50, 8), pt(0, 8)]}},
         "lane_segments": {"7": {"id": 7, "lane_type": "VEHICLE",
                                 "left_lane_boundary": [pt(0, 4), pt(50, 4)], "left_lane_mark_type": "DASHED_WHITE",
                                 "right_lane_boundary": [pt(50, 0), pt(0, 0)], "right_lane_mark_type": "NONE"}},
         "pedestrian_crossings": {"3": {"id": 3, "edge1": [pt(20, 0), pt(20, 8)], "edge2": [pt(23, 8), pt(23, 0)]}}}
    p = tmp_path / "log_map_archive_x.json"
    p.write_text(json.dumps(d))
    vm = read_vector_map(p)
    assert vm.count() == {"drivable_area": 1, "ped_crossing": 1, "walkway": 0, "stop_line": 0,
                          "carpark_area": 0, "divider": 1}
    assert vm.of_class("ped_crossing")[0].geometry.area == pytest.approx(24.0)  # edge2 re-oriented
    assert vm.of_class("divider")[0].dash_m is not None
    lane = np.asarray(vm.lanes[0].coords)
    assert np.allclose(lane[:, 1], 2.0) and lane[-1, 0] > lane[0, 0]


_OSM = """<?xml version='1.0' encoding='UTF-8'?>
<osm version='0.6'>
{nodes}
  <way id='10'><nd ref='1'/><nd ref='2'/><tag k='type' v='line_thin'/><tag k='subtype' v='dashed'/></way>
  <way id='11'><nd ref='4'/><nd ref='3'/><tag k='type' v='curbstone'/></way>
  <way id='12'><nd ref='5'/><nd ref='6'/><tag k='type' v='stop_line'/></way>
  <way id='13'><nd ref='7'/><nd ref='8'/><nd ref='9'/></way>
  <way id='14'><nd ref='9'/><nd ref='10'/><nd ref='7'/></way>
  <relation id='100'><member type='way' ref='10' role='left'/><member type='way' ref='11' role='right'/>
    <tag k='type' v='lanelet'/><tag k='subtype' v='road'/><tag k='one_way' v='yes'/></relation>
  <relation id='101'><member type='way' ref='13' role='outer'/><member type='way' ref='14' role='outer'/>
    <tag k='type' v='multipolygon'/><tag k='subtype' v='parking'/></relation>
</osm>
"""


def _osm(tmp_path, lat0=49.0, lon0=8.4):
    # metres -> degrees with the local radii (checked against the reader's projection)
    m_lat, m_lon = 111_211.0, 73_171.8   # WGS84 metres per degree at 49 N
    pts = {1: (0, 0), 2: (100, 0), 3: (100, -4), 4: (0, -4), 5: (50, 0), 6: (50, -4),
           7: (0, 20), 8: (30, 20), 9: (30, 40), 10: (0, 40)}
    nodes = "\n".join(f"  <node id='{i}' lat='{lat0 + y / m_lat:.10f}' lon='{lon0 + x / m_lon:.10f}'/>"
                      for i, (x, y) in pts.items())
    p = tmp_path / "t.osm"
    p.write_text(_OSM.format(nodes=nodes))
    return p


def test_lanelet2_reader_classes_and_geometry(tmp_path):
    vm = read_vector_map(_osm(tmp_path))
    c = vm.count()
    assert (c["drivable_area"], c["stop_line"], c["carpark_area"], c["divider"]) == (1, 1, 1, 1)
    road = vm.of_class("drivable_area")[0].geometry
    assert road.area == pytest.approx(400.0, rel=0.01)            # 100 m x 4 m lanelet
    park = vm.of_class("carpark_area")[0].geometry                 # two ways joined into a ring
    assert park.area == pytest.approx(600.0, rel=0.01)
    assert vm.of_class("divider")[0].dash_m == (3.0, 6.0)
    assert len(vm.lanes) == 1 and vm.lanes[0].length == pytest.approx(100.0, rel=0.01)
    assert vm.frame.startswith("lanelet2:utm32N-(") and vm.projection.zone == 32


def test_lanelet2_missing_node_and_bad_xml(tmp_path):
    p = _osm(tmp_path)
    p.write_text(p.read_text().replace("<nd ref='6'/>", "<nd ref='66'/>"))
    with pytest.raises(InputError, match="key 'way 12'.*node 66 does not exist"):
        read_vector_map(p)
    p.write_text("<osm><node id='1' lat='49' lon='8'></osm>")
    with pytest.raises(InputError, match="t.osm:1.*malformed OSM XML"):
        read_vector_map(p, "lanelet2")


def test_demo_map_round_trips_and_matches_the_committed_raster(tmp_path):
    from pathlib import Path

    from bevclassic.raster import read_bitmask_png
    from bevclassic.vector.demo import demo_map
    from bevclassic.vector.geojson import write_geojson

    vm = demo_map()
    assert all(n > 0 for n in vm.count().values())
    back = read_vector_map(write_geojson(vm, tmp_path / "d.geojson"))
    assert back.count() == vm.count()
    frame = map_frame_for(vm.bounds, 0.5)
    a, b = rasterize(vm, frame), rasterize(back, frame)
    assert np.array_equal(a.layers, b.layers)
    committed = Path(__file__).resolve().parents[1] / "maps" / "demo_town.png"
    assert np.array_equal(read_bitmask_png(committed, len(CLASSES)), a.layers)
    assert not a.layer("carpark_area")[frame.rowcol(np.array([170.0, 220.0]))[0],
                                       frame.rowcol(np.array([170.0, 220.0]))[1]]  # island hole


def test_map_render_cli_writes_bitmask_sidecar_and_preview(tmp_path, capsys):
    from bevclassic.cli import main as cli_main
    from bevclassic.raster import read_bitmask_png

    src = _nuscenes_json(tmp_path)
    out = tmp_path / "out" / "town.png"
    rc = cli_main(["map", "render", str(src), "--format", "nuscenes", "--window", "10", "0", "60", "50",
                   "--res", "0.5", "--out", str(out)])
    assert rc == 0
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["bounds"] == [10.0, 0.0, 60.0, 50.0] and side["resolution_m"] == 0.5
    layers = read_bitmask_png(out, len(CLASSES))
    assert layers.shape == (6, 100, 100)
    assert layers[0, 50, 70] == 0 and layers[0, 50, 20] == 1      # the hole at x 40..60, y 20..30
    assert (out.parent / "town_preview.png").is_file()
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert cli_main(["map", "info", str(bad), "--format", "nuscenes"]) == 1
    assert "bad.json" in capsys.readouterr().err


def test_geojson_in_wgs84_is_projected_to_metres(tmp_path):
    # a 0.001 deg x 0.001 deg square at 49 N: 73.2 m east-west, 111.2 m north-south
    ring = [[8.4, 49.0], [8.401, 49.0], [8.401, 49.001], [8.4, 49.001], [8.4, 49.0]]
    p = tmp_path / "square_walkway.geojson"
    p.write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    for kw in ({"wgs84": True}, {}):           # explicit, and recognised by its coordinate ranges
        vm = read_vector_map(p, "geojson", **kw)
        # (the UTM 32N grid is turned by 0.45 deg at 8.4 E, so compare side lengths, not the box)
        ext = np.asarray(vm.features[0].geometry.exterior.coords)
        sides = sorted(np.round(np.linalg.norm(np.diff(ext, axis=0), axis=1), 1))
        assert sides[0] == pytest.approx(73.2, abs=0.2) and sides[-1] == pytest.approx(111.2, abs=0.2)
        assert ":utm32N-(" in vm.frame
    with pytest.raises(InputError, match=r"position \[500, 0\] is not \(longitude, latitude\) degrees"):
        (tmp_path / "m.geojson").write_text(json.dumps({"type": "Polygon", "coordinates": [
            [[0, 0], [500, 0], [500, 500], [0, 0]]]}))
        read_vector_map(tmp_path / "m.geojson", "geojson", default_class="walkway", wgs84=True)


# --- raster-size guard and render-window checks (issue 15) ----------------------------------
def _square_geojson(tmp_path):
    p = tmp_path / "square.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]}}]}))
    return p


# a flag's bad value is a usage error (2); a raster above the limit is a failure (1): the map is that big
@pytest.mark.parametrize("args, message, code", [
    # 20 km x 20 km at 0.5 m/px took 2 min and 18.8 GB; 0.0001 m/px died with _ArrayMemoryError
    (["--window", "0", "0", "20000", "20000", "--res", "0.5"], "26.83 GiB, above the 2048 MiB raster limit", 1),
    (["--res", "0.0001"], "above the 2048 MiB raster limit", 1),
    (["--window", "100", "100", "0", "0"], "'--window'.*inverted or empty", 2),      # rendered 1 x 1 px before
    (["--window", "0", "0", "0", "100"], "'--window'.*inverted or empty", 2),
    (["--window", "500", "500", "600", "600"], "'--window'.*wholly outside the map", 2),  # empty raster before
    (["--window", "nan", "0", "100", "100"], "'--window'.*4 finite numbers", 2),      # traceback before
    (["--res", "-1"], "'--res'.*positive", 2), (["--res", "nan"], "'--res'.*positive", 2),
    (["--res", "0"], "'--res'.*positive", 2), (["--res", "inf"], "'--res'.*positive", 2),
    (["--max-raster-mb", "-5"], "'--max-raster-mb'.*positive", 2),
])
def test_map_render_refuses_bad_windows_and_huge_rasters_in_one_line(tmp_path, capsys, args, message, code):
    import re
    import tracemalloc

    from bevclassic.cli import main as cli_main

    src = _square_geojson(tmp_path)
    out = tmp_path / "o" / "m.png"
    tracemalloc.start()
    rc = cli_main(["map", "render", str(src), *args, "--out", str(out)])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    err = capsys.readouterr().err.strip()
    assert rc == code and len(err.splitlines()) == 1 and re.search(message, err), err
    assert not out.exists() and peak < 50 * 2 ** 20                 # refused before allocating


def test_window_partly_outside_the_map_is_rendered_with_a_note(tmp_path, capsys):
    from bevclassic.cli import main as cli_main

    out = tmp_path / "m.png"
    assert cli_main(["map", "render", str(_square_geojson(tmp_path)), "--window", "50", "50", "150", "150",
                     "--out", str(out), "--no-preview"]) == 0
    assert "75 % of the window lies outside the map" in capsys.readouterr().out


def test_raster_limit_is_raised_by_option_or_environment_and_guards_every_allocation(tmp_path, monkeypatch):
    from bevclassic.raster import (MAX_RASTER_ENV, RasterTooLargeError, read_bitmask_png, render_query,
                                   set_max_raster_mb, write_bitmask_png)

    vm = read_vector_map(_square_geojson(tmp_path))
    frame = map_frame_for((0, 0, 500, 500), 0.5)                    # 1000 x 1000 px x 6 classes ~ 18 MB
    monkeypatch.setenv(MAX_RASTER_ENV, "10")
    with pytest.raises(RasterTooLargeError, match="above the 10 MiB raster limit"):
        rasterize(vm, frame)
    try:
        set_max_raster_mb(100)                                       # what --max-raster-mb does
        base = rasterize(vm, frame)
    finally:
        set_max_raster_mb(None)
    # map loading: a PNG is measured from its header before it is decoded
    png = tmp_path / "big.png"
    write_bitmask_png(png, base.layers)
    monkeypatch.setenv(MAX_RASTER_ENV, "1")
    with pytest.raises(RasterTooLargeError, match="big.png"):
        read_bitmask_png(png, len(CLASSES))
    # a BEV query of absurd resolution
    monkeypatch.delenv(MAX_RASTER_ENV)
    with pytest.raises(RasterTooLargeError, match="BEV query"):
        render_query(base, Pose2D(50, 50, 0), EgoFrame.square(100.0, 0.001))
    monkeypatch.setenv(MAX_RASTER_ENV, "lots")
    with pytest.raises(InputError, match="BEVCLASSIC_MAX_RASTER_MB"):
        rasterize(vm, frame)


def test_dataset_from_map_checks_res_and_raster_size(tmp_path, capsys):
    from bevclassic.cli import main as cli_main

    src = _square_geojson(tmp_path)
    # a --res that is no resolution is a usage error (2), as map render's; one the map is too big for at it is the
    # map's size against the raster limit (1)
    for res, message, code in (("0", "'--res'.*positive", 2), ("nan", "'--res'.*positive", 2),
                               ("0.0001", "above the 2048 MiB raster limit", 1)):
        rc = cli_main(["dataset", "from-map", str(src), "--samples", "1", "--res", res,
                       "--out", str(tmp_path / f"ds{res}")])
        err = capsys.readouterr().err
        assert rc == code and re.search(message, err), err
        assert not (tmp_path / f"ds{res}").exists()                 # nothing half-written to trust


def test_byte_windows_find_a_pattern_cut_by_a_window_edge(tmp_path):
    from bevclassic._io import byte_windows

    p = tmp_path / "f.osm"
    p.write_bytes(b"x" * 97 + b"NEEDLE" + b"y" * 50)  # the window edge at byte 100 cuts NEEDLE
    windows = list(byte_windows(p, chunk=100, overlap=8))
    assert [len(w) for w in windows] == [100, 61] and b"NEEDLE" not in windows[0]
    assert any(b"NEEDLE" in w for w in windows)
    assert b"".join(w[8 if i else 0:] for i, w in enumerate(windows)) == p.read_bytes()  # nothing lost
