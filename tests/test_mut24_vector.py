"""Kill tests for the vector-map reader mutants of the mut24 audit (/work/wt/mut24_findings.md): small
hand-written map files whose features, widths, dashes and lanes are known."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.vector import read_vector_map


def _pt(x, y):
    return {"x": x, "y": y, "z": 0.0}


def test_av2_lane_marks_give_the_divider_width_and_dashes_of_their_type(tmp_path):
    """AV01-AV03: a DOUBLE_* mark is drawn 0.4 m wide (single marks 0.15 m), DOUBLE_DASH_* and DASHED_* are
    dashed, SOLID and DOUBLE_SOLID are not, and NONE / UNKNOWN draw no divider at all."""
    marks = {"1": ("DOUBLE_SOLID_YELLOW", "DASHED_WHITE"), "2": ("DOUBLE_DASH_WHITE", "SOLID_WHITE"),
             "3": ("UNKNOWN", "NONE")}
    lanes = {}
    for k, (left, right) in marks.items():
        y = 10.0 * int(k)
        lanes[k] = {"id": int(k), "lane_type": "VEHICLE", "left_lane_boundary": [_pt(0, y + 3.5), _pt(50, y + 3.5)],
                    "left_lane_mark_type": left, "right_lane_boundary": [_pt(0, y), _pt(50, y)],
                    "right_lane_mark_type": right}
    d = {"drivable_areas": {"1": {"id": 1, "area_boundary": [_pt(0, 0), _pt(50, 0), _pt(50, 40), _pt(0, 40)]}},
         "lane_segments": lanes}
    p = tmp_path / "log_map_archive_marks.json"
    p.write_text(json.dumps(d))
    vm = read_vector_map(p)
    got = {f.id: (f.width_m, f.dash_m) for f in vm.of_class("divider")}
    assert got == {"lane_segments.1.left": (0.4, None), "lane_segments.1.right": (0.15, (3.0, 9.0)),
                   "lane_segments.2.left": (0.4, (3.0, 9.0)), "lane_segments.2.right": (0.15, None)}
    assert len(vm.lanes) == 3


def _osm_file(tmp_path, ways):
    """An OSM XML of ``ways`` [(id, [(x, y) metres...], tags)] around test_osm's base point."""
    from xml.sax.saxutils import quoteattr

    from test_osm import _ll

    lines = ["<?xml version='1.0' encoding='UTF-8'?>", "<osm version='0.6' generator='test'>"]
    refs, nid = [], 1
    for wid, pts, tags in ways:
        ids = []
        for x, y in pts:
            lat, lon = _ll(x, y)
            lines.append(f"  <node id='{nid}' version='1' lat='{lat:.10f}' lon='{lon:.10f}'/>")
            ids.append(nid)
            nid += 1
        refs.append((wid, ids, tags))
    for wid, ids, tags in refs:
        nd = "".join(f"<nd ref='{r}'/>" for r in ids)
        t = "".join(f"<tag k='{k}' v={quoteattr(v)}/>" for k, v in tags.items())
        lines.append(f"  <way id='{wid}' version='1'>{nd}{t}</way>")
    lines.append("</osm>")
    p = tmp_path / "t.osm"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_osm_widths_in_feet_and_out_of_range_one_way_against_the_way_and_a_left_sidewalk(tmp_path):
    """OSM02-OSM04, OSM13: width=24'6" is 7.4676 m; width=50 is no carriageway (1..40 m) and the class's 5.5 m
    is used, said in the notes; oneway=-1 drives against the way's node order; sidewalk=left draws the left
    side only (north of an eastward way)."""
    from test_osm import BASE, PROJ

    p = _osm_file(tmp_path, [(1, [(0, 0), (100, 0)], {"highway": "residential", "width": "24'6\"", "sidewalk": "left"}),
                             (2, [(0, 50), (100, 50)], {"highway": "residential", "width": "50"}),
                             (3, [(0, 100), (100, 100)], {"highway": "primary", "oneway": "-1"})])
    vm = read_vector_map(p, "osm", projection=PROJ)

    def height(fid):
        g = next(f.geometry for f in vm.features if f.id == fid)
        return g.bounds[3] - g.bounds[1]

    assert height("way 1") == pytest.approx((24 + 6 / 12) * 0.3048, abs=0.02)
    assert height("way 2") == pytest.approx(5.5, abs=0.02)
    assert any("width='50'" in n and "1..40" in n for n in vm.notes)
    walks = [f for f in vm.features if f.cls == "walkway"]
    assert [f.id for f in walks] == ["way 1.sidewalk:left"]
    assert walks[0].geometry.bounds[1] - BASE[1] == pytest.approx(3.73, abs=0.02)
    primary = [np.asarray(ln.coords) - BASE for ln in vm.lanes if abs(np.asarray(ln.coords)[0, 1] - BASE[1] - 100) < 5]
    assert len(primary) == 1 and primary[0][0, 0] > primary[0][-1, 0]  # westwards


def _geojson(tmp_path, features, **top):
    p = tmp_path / "m.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": features, **top}))
    return p


def _feature(layer, gtype, coords, **props):
    return {"type": "Feature", "properties": {"layer": layer, **props},
            "geometry": {"type": gtype, "coordinates": coords}}


def test_geojson_polygon_holes_dashes_and_a_text_boolean(tmp_path):
    """GJ01-GJ03: a polygon's inner rings are holes (100 - 4 m^2); ``"dashed": true`` dashes a line 3 m on, 6 m
    off, and the text "false" is refused (bool("false") is True: a GIS export's text drew a solid line dashed)."""
    from bevclassic.errors import InputError

    sq = [[[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]], [[4, 4], [6, 4], [6, 6], [4, 6], [4, 4]]]
    p = _geojson(tmp_path, [_feature("drivable_area", "Polygon", sq),
                            _feature("divider", "LineString", [[0, 20], [30, 20]], dashed=True, width_m=0.15),
                            _feature("divider", "LineString", [[0, 25], [30, 25]], dashed=False)])
    vm = read_vector_map(p, wgs84=False)
    assert vm.of_class("drivable_area")[0].geometry.area == pytest.approx(96.0)
    assert [f.dash_m for f in vm.of_class("divider")] == [(3.0, 6.0), None]
    bad = _geojson(tmp_path, [_feature("divider", "LineString", [[0, 20], [30, 20]], dashed="false")])
    with pytest.raises(InputError, match=r"features\[0\]\.properties\.dashed.*must be true or false, got 'false'"):
        read_vector_map(bad, wgs84=False)


def test_geojson_degrees_are_projected_longitude_first_and_a_bad_latitude_is_named(tmp_path):
    """GJ04, GJ06: (longitude, latitude) at 60 N: 0.001 deg of longitude is about 55.6 m and 0.001 deg of latitude
    about 111.4 m, so the segment is about 124.5 m long and runs north-north-east (the UTM grid turns it by under
    2 deg); a position with latitude 120 is named by its key, not refused as a whole file."""
    from bevclassic.errors import InputError

    p = _geojson(tmp_path, [_feature("divider", "LineString", [[24.940, 60.170], [24.941, 60.171]])],
                 crs={"type": "name", "properties": {"name": "EPSG:4326"}})
    (f,) = read_vector_map(p).of_class("divider")
    (x0, y0), (x1, y1) = np.asarray(f.geometry.coords)
    assert np.hypot(x1 - x0, y1 - y0) == pytest.approx(124.5, abs=1.0)
    assert np.degrees(np.arctan2(x1 - x0, y1 - y0)) == pytest.approx(26.5, abs=2.5)
    bad = _geojson(tmp_path, [_feature("divider", "LineString", [[24.94, 60.17], [24.94, 120.0]])], crs=
                   {"type": "name", "properties": {"name": "EPSG:4326"}})
    with pytest.raises(InputError, match=r"features\[0\]\.geometry\.coordinates\[1\].*latitude 120 is outside \+-90"):
        read_vector_map(bad)


def test_lanelet2_two_way_lanes_and_a_zebra_bounded_lanelet(tmp_path):
    """LL02, LL04: a road lanelet without ``one_way`` is one-way (the Lanelet2 default "yes": one lane line);
    ``one_way=no`` adds the reversed lane; a lanelet bounded by a ``zebra_marking`` way is a crossing too."""
    from test_vector import _osm

    p = _osm(tmp_path)
    xml = p.read_text()
    p.write_text(xml.replace("<tag k='one_way' v='yes'/>", ""))
    assert len(read_vector_map(p).lanes) == 1
    p.write_text(xml.replace("<tag k='one_way' v='yes'/>", "<tag k='one_way' v='no'/>"))
    lanes = [np.asarray(ln.coords) for ln in read_vector_map(p).lanes]
    assert len(lanes) == 2 and np.allclose(lanes[0], lanes[1][::-1])
    p.write_text(xml.replace("<tag k='type' v='curbstone'/>", "<tag k='type' v='zebra_marking'/>"))
    vm = read_vector_map(p)
    crossings = [f for f in vm.of_class("ped_crossing") if f.id == "relation 100"]
    assert len(crossings) == 1 and crossings[0].geometry.area == pytest.approx(400.0, rel=0.01)


def test_av2_empty_tables_an_empty_map_is_an_error_an_empty_layer_a_note(tmp_path):
    """AV06: an empty ``drivable_areas`` table is no map (an error naming it); empty ``lane_segments`` and
    ``pedestrian_crossings`` are legal (a log on a road without crossings) and listed in the notes."""
    from bevclassic.errors import InputError

    area = {"1": {"id": 1, "area_boundary": [_pt(0, 0), _pt(50, 0), _pt(50, 8), _pt(0, 8)]}}
    p = tmp_path / "log_map_archive_e.json"
    p.write_text(json.dumps({"drivable_areas": area, "lane_segments": {}, "pedestrian_crossings": []}))
    vm = read_vector_map(p)
    assert vm.count()["drivable_area"] == 1
    assert set(vm.notes) == {"lane_segments is empty", "pedestrian_crossings is empty"}
    p.write_text(json.dumps({"drivable_areas": {}, "lane_segments": {}}))
    with pytest.raises(InputError, match="key 'drivable_areas'.*layer is present but empty"):
        read_vector_map(p)


def test_geojson_in_us_survey_feet_is_scaled_to_metres(tmp_path):
    """GJ05: a projected CRS whose unit is the US survey foot (State Plane, EPSG:2263) is scaled to metres:
    1000 ft is 304.8006 m, and the frame says the factor."""
    p = _geojson(tmp_path, [_feature("divider", "LineString", [[1000.0, 2000.0], [2000.0, 2000.0]])],
                 crs={"type": "name", "properties": {"name": "EPSG:2263"}})
    vm = read_vector_map(p)
    (f,) = vm.of_class("divider")
    assert f.geometry.length == pytest.approx(1200 / 3937 * 1000, rel=1e-9)
    assert np.asarray(f.geometry.coords)[0] == pytest.approx([1200 / 3937 * 1000, 1200 / 3937 * 2000])
    assert any("scaled to metres" in n for n in vm.notes)
