"""One geodesy module: WGS84 lat/lon <-> map metres, checked against pyproj's own UTM and
against known distances; its use by Lanelet2 and lon/lat GeoJSON."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from bevclassic.errors import InputError
from bevclassic.geodesy import Projection, looks_like_lonlat, projection_for, utm_zone
from bevclassic.vector import read_vector_map
from tests.conftest import real_data


def _utm(epsg: int, lat, lon) -> np.ndarray:
    from pyproj import Transformer

    e, n = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True).transform(lon, lat)
    return np.c_[e, n]


def test_utm_zones_including_the_norway_and_svalbard_exceptions():
    assert utm_zone(49.0, 8.43) == (32, "N")        # Karlsruhe
    assert utm_zone(60.17, 24.94) == (35, "N")      # Helsinki
    assert utm_zone(60.39, 5.32) == (32, "N")       # Bergen: 31 by the 6-degree rule
    assert utm_zone(78.2, 15.6) == (33, "N")        # Longyearbyen (Svalbard)
    assert utm_zone(-33.87, 151.21) == (56, "S")    # Sydney


def test_forward_matches_pyproj_utm_and_inverse_undoes_it():
    rng = np.random.default_rng(0)
    lat = 49.0 + rng.uniform(-0.05, 0.05, 500)
    lon = 8.43 + rng.uniform(-0.05, 0.05, 500)
    p = projection_for(lat, lon)
    assert (p.kind, p.zone, p.hemisphere) == ("utm", 32, "N")
    assert p.offset_m[0] % 1000 == 0 and p.offset_m[1] % 1000 == 0
    xy = p.forward(lat, lon)
    assert np.abs(xy).max() < 10_000                 # small numbers about the map
    assert np.abs(xy + p.offset_m - _utm(32632, lat, lon)).max() < 1e-6
    back = p.inverse(xy[:, 0], xy[:, 1])
    assert np.abs(back - np.c_[lat, lon]).max() < 1e-10   # ~ 10 micrometres
    # the record written into sidecars rebuilds the same projection
    q = Projection.from_json(json.loads(json.dumps(p.to_json())))
    assert q == p and np.array_equal(q.forward(lat, lon), xy)


def test_local_transverse_mercator_is_scale_one_at_its_centre_and_round_trips():
    p = projection_for([49.0], [8.4], kind="tmerc")
    assert p.kind == "tmerc" and p.name == "tmerc(49.0000000,8.4000000)"
    en = p.forward([49.0, 49.01, 49.0], [8.4, 8.4, 8.41])
    # WGS84 at 49 N: 0.01 deg of latitude is 1112.1 m, 0.01 deg of longitude 731.7 m
    assert np.allclose(en[0], 0, atol=1e-6)
    assert en[1, 1] == pytest.approx(1112.1, abs=0.3) and abs(en[1, 0]) < 1e-6
    assert en[2, 0] == pytest.approx(731.7, abs=0.3)
    back = p.inverse(en[:, 0], en[:, 1])
    assert np.abs(back - [[49.0, 8.4], [49.01, 8.4], [49.0, 8.41]]).max() < 1e-10


def test_auto_picks_tmerc_for_maps_too_wide_or_too_polar_for_utm():
    assert projection_for([50.0, 50.1], [8.0, 9.0]).kind == "utm"
    assert projection_for([50.0, 50.1], [2.0, 16.0]).kind == "tmerc"    # 14 degrees wide
    assert projection_for([85.0, 85.1], [10.0, 10.1]).kind == "tmerc"   # beyond 84 N
    with pytest.raises(ValueError, match="within"):
        projection_for([95.0], [8.0])


def test_lonlat_is_recognised_only_where_metres_make_no_sense():
    assert looks_like_lonlat(np.array([[8.4, 49.0], [8.41, 49.01]]))
    assert not looks_like_lonlat(np.array([[0.0, 0.0], [100.0, 80.0]]))   # a 100 m x 80 m metric map
    assert not looks_like_lonlat(np.array([[400.0, 1100.0], [420.0, 1130.0]]))


def test_lanelet2_positions_equal_pyproj_utm32n_to_a_millimetre():
    path = real_data("lanelet2-karlsruhe", "mapping_example.osm")
    vm = read_vector_map(path, "lanelet2")
    assert vm.frame.startswith("lanelet2:utm32N-(") and vm.projection.zone == 32
    root = ET.parse(path).getroot()
    nodes = {n.get("id"): (float(n.get("lat")), float(n.get("lon"))) for n in root.iter("node")}
    ways = {w.get("id"): [nd.get("ref") for nd in w.findall("nd")] for w in root.iter("way")}
    stops = [f for f in vm.of_class("stop_line")]
    assert len(stops) == 28
    worst = 0.0
    for f in stops:
        ll = np.array([nodes[r] for r in ways[f.id.split()[1]]])
        truth = _utm(32632, ll[:, 0], ll[:, 1]) - vm.projection.offset_m
        got = np.asarray(f.geometry.coords)
        worst = max(worst, float(np.abs(got - truth).max()))
    assert worst < 1e-3


def test_lonlat_geojson_without_a_hint_is_projected_and_info_says_its_size(tmp_path, capsys):
    # issue 15: read as metres, "map info" said "0 m x 0 m" and "map render" wrote 1 x 1 px
    from bevclassic.cli import main as cli_main

    ring = [[24.94, 60.17], [24.942, 60.17], [24.942, 60.171], [24.94, 60.171], [24.94, 60.17]]
    p = tmp_path / "square.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "walkway"}, "geometry": {"type": "Polygon", "coordinates": [ring]}}]}))
    assert cli_main(["map", "info", str(p)]) == 0
    out = capsys.readouterr().out
    # 0.002 deg lon x 0.001 deg lat at 60.17 N is 111 m x 111 m on the ground; UTM 35N's grid is
    # turned by 1.8 deg there (2 deg west of the central meridian), so its bounding box is 114 x 115 m
    assert "114 m x 115 m" in out and "utm35N-(" in out
    from pyproj import Geod

    area_ground = abs(Geod(ellps="WGS84").polygon_area_perimeter([c[0] for c in ring], [c[1] for c in ring])[0])
    vm = read_vector_map(p)
    assert vm.features[0].geometry.area == pytest.approx(area_ground * 0.9998 ** 2, rel=2e-4)  # UTM scale
    out_png = tmp_path / "sq.png"
    assert cli_main(["map", "render", str(p), "--res", "0.5", "--out", str(out_png), "--no-preview"]) == 0
    side = json.loads(out_png.with_suffix(".json").read_text())
    b = side["bounds"]
    assert b[2] - b[0] == pytest.approx(114.5, abs=1.0) and b[3] - b[1] == pytest.approx(115.0, abs=1.0)
    assert side["projection"]["zone"] == 35 and side["frame"].endswith(side["projection"]["name"])
    # the sidecar's record turns a map position back into the file's lon/lat
    xy = np.asarray(vm.features[0].geometry.exterior.coords)
    back = Projection.from_json(side["projection"]).inverse(xy[:, 0], xy[:, 1])
    assert {(round(lon, 9), round(lat, 9)) for lat, lon in back} == {tuple(c) for c in ring}


def test_geojson_crs_member_decides_degrees_or_metres(tmp_path):
    ring_deg = [[8.4, 49.0], [8.401, 49.0], [8.401, 49.001], [8.4, 49.001], [8.4, 49.0]]
    crs84 = {"type": "name", "properties": {"name": "urn:ogc:def:crs:OGC:1.3:CRS84"}}
    p = tmp_path / "a_walkway.geojson"
    p.write_text(json.dumps({"type": "Polygon", "coordinates": [ring_deg], "crs": crs84}))
    vm = read_vector_map(p, "geojson")
    assert vm.features[0].geometry.area == pytest.approx(73.17 * 111.21, rel=1e-3)
    # a tiny metric map whose numbers look like degrees, declared metric by its crs: kept as metres
    ring_m = [[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0], [1.0, 1.0]]
    p.write_text(json.dumps({"type": "Polygon", "coordinates": [ring_m],
                             "crs": {"type": "name", "properties": {"name": "EPSG:32632"}}}))
    vm = read_vector_map(p, "geojson")
    assert vm.bounds == (1.0, 1.0, 3.0, 3.0) and vm.projection is None
    p.write_text(json.dumps({"type": "Polygon", "coordinates": [ring_m], "crs": "EPSG:999999"}))
    with pytest.raises(InputError, match="crs.*unknown coordinate reference system"):
        read_vector_map(p, "geojson")
