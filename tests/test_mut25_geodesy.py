"""Kill tests for the mut25 audit of geodesy.py: the UTM zone rule's edges, the EPSG code of each hemisphere,
the offset on each axis, the antimeridian, the choice of UTM or a local transverse Mercator, and which
coordinates read as degrees."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geodesy import Projection, looks_like_lonlat, projection_for, utm_zone


def test_the_norway_and_svalbard_zones_at_their_edges():
    assert utm_zone(56.0, 5.0) == (32, "N")   # 56 N belongs to Norway's widened 32V (31 by the 6-degree rule)
    assert utm_zone(60.0, 12.0) == (33, "N")  # 12 E is past 32V's eastern edge
    assert utm_zone(72.0, 10.0) == (33, "N")  # 72 N is Svalbard's band: 33X, not 32
    assert utm_zone(75.0, 9.0) == (33, "N")   # 9 E starts 33X
    assert utm_zone(75.0, 32.5) == (35, "N")  # 35X runs to 33 E
    assert utm_zone(0.0, 10.0) == (32, "N")   # the equator is north
    assert utm_zone(10.0, 190.0) == (2, "N")  # 190 E is 170 W


def test_each_hemisphere_s_epsg_code():
    assert Projection("utm", zone=32, hemisphere="N").crs == "EPSG:32632"
    assert Projection("utm", zone=32, hemisphere="S").crs == "EPSG:32732"
    with pytest.raises(ValueError, match="bad UTM zone"):
        Projection("utm", zone=0)


def test_the_offset_is_taken_off_each_axis_and_put_back():
    plain = Projection("utm", zone=32)
    moved = Projection("utm", zone=32, offset_m=(400000.0, 5000000.0))
    e, n = plain.forward([49.0], [8.43])[0]
    np.testing.assert_allclose(moved.forward([49.0], [8.43])[0], [e - 400000.0, n - 5000000.0], atol=1e-6)
    np.testing.assert_allclose(moved.inverse([e - 400000.0], [n - 5000000.0])[0], [49.0, 8.43], atol=1e-9)
    back = Projection.from_json(moved.to_json())
    assert back.offset_m == (400000.0, 5000000.0)


def test_the_offset_is_the_whole_kilometre_below_the_centre():
    # Karlsruhe's northing is 5427612 m: the offset is 5427 km, not the nearest 5428 km
    p = projection_for([49.0], [8.43])
    assert p.kind == "utm" and p.offset_m == (458000.0, 5427000.0)


def test_a_map_across_the_antimeridian_is_centred_on_it():
    p = projection_for([0.0, 0.0], [179.5, -179.5])
    assert (p.kind, p.zone) == ("utm", 1)
    assert projection_for([0.0, 0.0], [178.0, -176.0], kind="tmerc").lon0 == -179.0


def test_utm_is_kept_within_six_degrees_of_the_zone_s_meridian():
    # centre 6.25 E: zone 32, meridian 9 E; the map reaches 5.5 degrees west of it
    p = projection_for([45.0, 45.0], [3.5, 9.0])
    assert (p.kind, p.zone) == ("utm", 32)
    assert projection_for([45.0, 45.0], [2.9, 9.5]).kind == "tmerc"  # centre 6.2 E, 6.1 degrees west: too wide


def test_a_map_south_of_80_degrees_is_a_transverse_mercator():
    assert projection_for([-81.0, -81.01], [0.0, 0.01]).kind == "tmerc"
    assert projection_for([-79.0, -79.01], [0.0, 0.01]).kind == "utm"


def test_the_tangent_point_is_the_middle_of_the_extent():
    p = projection_for([10.0, 10.0, 10.0, 20.0], [5.0, 5.0, 5.0, 7.0], kind="tmerc")
    assert (p.lat0, p.lon0) == (15.0, 6.0)


def test_latitudes_past_90_are_refused():
    with pytest.raises(ValueError, match="latitude must be within"):
        projection_for([91.0], [0.0])


def test_degrees_span_at_most_5_and_latitude_is_the_second_column():
    assert not looks_like_lonlat(np.array([[8.0, 49.0], [14.0, 50.0]]))  # 6 degrees wide
    assert looks_like_lonlat(np.array([[100.0, 10.0], [100.1, 10.1]]))    # longitude 100 is fine
    assert not looks_like_lonlat(np.array([[10.0, 100.0], [10.1, 100.1]]))
    assert math.isclose(utm_zone(-0.001, 10.0)[0], 32) and utm_zone(-0.001, 10.0)[1] == "S"
