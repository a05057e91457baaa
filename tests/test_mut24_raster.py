"""Kill tests for the raster and vector-rasterizer mutants of the mut24 audit (/work/wt/mut24_findings.md):
each asserts a value known by hand on a small synthetic raster."""
from __future__ import annotations

import numpy as np

from bevclassic.geometry import EgoFrame
from bevclassic.raster import BEVRaster


def test_a_layer_exactly_at_the_threshold_is_set_in_the_bitmask():
    """RAS01: ``to_bitmask`` sets a class where its evidence is at least the threshold (the dataset writer's
    ``>= 0.5`` rule); an unknown pixel stays 0 whatever its evidence."""
    layers = np.zeros((2, 4, 4), np.float32)
    layers[0, 0, 0] = 0.5
    layers[0, 0, 1] = 0.49
    layers[1, 1, 1] = 0.5
    valid = np.ones((4, 4), bool)
    valid[1, 1] = False
    bits = BEVRaster(layers, ("a", "b"), EgoFrame((4, 4), 1.0), valid).to_bitmask()
    want = np.zeros((4, 4), np.uint8)
    want[0, 0] = 1
    np.testing.assert_array_equal(bits, want)
    assert BEVRaster(layers, ("a", "b"), EgoFrame((4, 4), 1.0)).to_bitmask(0.49)[0, 1] == 1


def test_a_resampled_query_pixel_is_valid_when_mostly_observed():
    """RAS10: 0.5 m -> 1 m, the observed part a 5 x 5 block in the corner. Whole coarse pixels inside are
    valid, the one pixel a quarter observed is not, and with the mask inverted the pixel three quarters
    observed is. (Half-observed pixels are left out: they come out invalid, where the docstring says
    "a half-covered pixel is valid"; see the findings.)"""
    v = np.zeros((8, 8), bool)
    v[:5, :5] = True
    frame = EgoFrame((8, 8), 0.5)
    lay = np.zeros((1, 8, 8), np.float32)
    quarter = BEVRaster(lay, ("a",), frame, v).resampled(1.0).valid
    three_quarters = BEVRaster(lay, ("a",), frame, ~v).resampled(1.0).valid
    assert quarter.shape == (4, 4)
    assert quarter[:2, :2].all() and not quarter[2, 2] and not quarter[3:, :].any() and not quarter[:, 3:].any()
    assert three_quarters[2, 2] and three_quarters[3, :].all() and not three_quarters[:2, :2].any()


def test_a_disc_is_drawn_at_its_radius_in_metres():
    """RAS11: ``fill_disc`` of 5 m at 0.5 m/px is a disc of 10 px radius round the point's pixel (the synthetic
    town's roundabouts and the lidar stand-ins): about pi r^2 = 314 px, none farther than r + 1 px."""
    from bevclassic.geometry import MapFrame
    from bevclassic.raster import fill_disc

    frame = MapFrame((0.0, 0.0, 20.0, 20.0), 0.5)
    img = np.zeros(frame.shape, np.uint8)
    fill_disc(img, frame, (10.0, 10.0), 5.0)
    rows, cols = np.nonzero(img)
    assert abs(len(rows) - np.pi * 10 ** 2) < 40
    assert np.hypot(rows + 0.5 - 20, cols + 0.5 - 20).max() <= 11.0


def test_an_empty_raster_is_refused_by_the_size_check():
    """RAS15: no allocation of 0 pixels along an edge passes the size check (an empty map window, a 0 px
    query): an InputError naming what it was."""
    import pytest

    from bevclassic.errors import InputError
    from bevclassic.raster import check_raster_size

    assert check_raster_size((1, 10), 2, 3.0) == 60
    for shape in ((0, 10), (10, 0)):
        with pytest.raises(InputError, match=r"map window: empty raster \((0 x 10|10 x 0) px\)"):
            check_raster_size(shape, 2, 3.0, what="map window")


def test_a_raster_with_a_class_named_twice_is_refused():
    """RAS16: ``layer("a")`` would read the first of two layers named alike, and ``with_classes`` drop the
    second: refused when built."""
    import pytest

    from bevclassic.geometry import MapFrame
    from bevclassic.raster import MapRaster

    with pytest.raises(ValueError, match="duplicate class names"):
        BEVRaster(np.zeros((2, 4, 4), np.float32), ("a", "a"), EgoFrame((4, 4), 1.0))
    with pytest.raises(ValueError, match="duplicate class names"):
        MapRaster(np.zeros((2, 4, 4), bool), ("a", "a"), MapFrame((0.0, 0.0, 4.0, 4.0), 1.0))


def test_a_truncated_bitmask_png_is_named_as_cut_short(tmp_path):
    """RAS18: a PNG cut short (a copy interrupted) is refused before the decoder, which printed "libpng error"
    and then failed as "not a PNG?"."""
    import pytest

    from bevclassic.errors import InputError
    from bevclassic.raster import read_bitmask_png, write_bitmask_png

    layers = np.zeros((2, 64, 64), bool)
    layers[0, ::3] = True
    layers[1, :, ::5] = True
    p = tmp_path / "m.png"
    write_bitmask_png(p, layers)
    np.testing.assert_array_equal(read_bitmask_png(p, 2), layers)
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(InputError, match="without its IEND chunk: a truncated file"):
        read_bitmask_png(p, 2)


def test_a_map_frame_grows_by_its_margin_on_every_side_and_snaps_outwards():
    """VRA01: ``map_frame_for`` adds the margin on all four sides, then snaps outwards to whole pixels of the
    global grid (10.2 -> 10.0, 30.3 -> 30.5 at 0.5 m)."""
    from bevclassic.vector.rasterize import map_frame_for

    assert map_frame_for((10.0, 20.0, 30.0, 40.0), 0.5, margin_m=5.0).bounds == (5.0, 15.0, 35.0, 45.0)
    assert map_frame_for((10.2, 20.0, 30.3, 40.0), 0.5).bounds == (10.0, 20.0, 30.5, 40.0)


def test_a_map_frame_of_a_degenerate_extent_is_one_pixel_wide():
    """VRA03: bounds of no width (a map holding one north-south line) still make a frame: one pixel wide."""
    from bevclassic.vector.rasterize import map_frame_for

    f = map_frame_for((10.0, 10.0, 10.0, 20.0), 0.5)
    assert f.bounds == (10.0, 10.0, 10.5, 20.0) and f.shape == (20, 1)


def test_a_render_window_inverted_or_outside_the_map_is_refused():
    """VRA04, VRA05: ``map render --window`` needs x1 > x0 and y1 > y0 (a window given y1 first was rendered as
    an empty strip), and refuses one that only touches the map's west edge (nothing of the map in it)."""
    import pytest

    from bevclassic.errors import InputError
    from bevclassic.vector.rasterize import window_frame

    assert window_frame((0, 0, 10, 5), 0.5).shape == (10, 20)
    for w in ((0, 10, 10, 5), (10, 0, 0, 5), (0, 0, 0, 5)):
        with pytest.raises(InputError, match="inverted or empty"):
            window_frame(w, 0.5)
    assert window_frame((-10, 0, 1, 5), 0.5, map_bounds=(0, 0, 100, 100)).bounds == (-10.0, 0.0, 1.0, 5.0)
    with pytest.raises(InputError, match="lies wholly outside the map"):
        window_frame((-10, 0, 0, 5), 0.5, map_bounds=(0, 0, 100, 100))


def test_dashes_are_cut_from_the_line_s_first_point_whatever_the_window():
    """VRA06, VRA07, VRA20: (3 m on, 6 m off) from x = 0 on a 28 m line: dashes [0, 3], [9, 12], [18, 21] and
    the last metre [27, 28]; a window from x = 10 gets the same dashes that meet it, the one it cuts whole."""
    from shapely.geometry import LineString

    from bevclassic.vector.rasterize import dashed

    line = LineString([(0, 0), (28, 0)])

    def spans(g):
        return [tuple(float(round(v, 6)) for v in (d.bounds[0], d.bounds[2])) for d in g.geoms]

    assert spans(dashed(line, (3.0, 6.0))) == [(0.0, 3.0), (9.0, 12.0), (18.0, 21.0), (27.0, 28.0)]
    assert spans(dashed(line, (3.0, 6.0), within=(10.0, -1.0, 28.0, 1.0))) == [(9.0, 12.0), (18.0, 21.0), (27.0, 28.0)]


def test_rasterized_areas_and_lines_cover_the_pixels_their_shapes_do():
    """VRA08-VRA14: at 0.5 m/px a 10 m square with a 2 m hole sets the 400 - 16 pixels whose centres are inside,
    at its place (rows 20-39, columns 0-19 of a 30 x 20 m frame); a 0.4 m strip (thinner than a pixel) is not
    lost; a 2 m line is 4 px wide, a 0.8 m one 2 px."""
    from bevclassic.geometry import MapFrame
    from bevclassic.vector.model import VectorMap, make_area, make_line
    from bevclassic.vector.rasterize import rasterize

    sq = make_area([(0, 0), (10, 0), (10, 10), (0, 10)], [[(4, 4), (6, 4), (6, 6), (4, 6)]], id="a",
                   cls="drivable_area")
    thin = make_area([(20, 0), (20.4, 0), (20.4, 10), (20, 10)], id="t", cls="walkway")
    wide = make_line([(0, 15), (30, 15)], id="l", cls="divider", width_m=2.0)
    mid = make_line([(0, 18), (30, 18)], id="l2", cls="stop_line", width_m=0.8)
    r = rasterize(VectorMap((sq, thin, wide, mid)), MapFrame((0, 0, 30, 20), 0.5))

    def extent(c):
        rows, cols = np.nonzero(r.layer(c))
        return int(r.layer(c).sum()), (rows.min(), rows.max(), cols.min(), cols.max())

    assert extent("drivable_area") == (384, (20, 39, 0, 19))
    assert not r.layer("drivable_area")[28:32, 8:12].any()  # the hole, x 4-6 and y 4-6
    assert extent("walkway") == (20, (20, 39, 40, 40))
    assert extent("divider") == (240, (8, 11, 0, 59))
    assert extent("stop_line") == (120, (3, 4, 0, 59))


def test_a_vector_query_is_unknown_past_the_map_s_extent():
    """VRA15-VRA17: a query drawn from a 100 m x 50 m vector map at x = 95 (facing east) is unknown where its
    pixels lie east of x = 100 or outside y 0..50, and known elsewhere, turned corners included."""
    import math

    from bevclassic.geometry import MapFrame, Pose2D
    from bevclassic.vector.model import VectorMap, make_area
    from bevclassic.vector.rasterize import render_vector_query

    road = make_area([(0, 20), (100, 20), (100, 30), (0, 30)], id="r", cls="drivable_area")
    edge = make_area([(0, 0), (1, 0), (1, 50), (0, 50)], id="e", cls="walkway")  # the map's extent: 0..100 x 0..50
    vm = VectorMap((road, edge, make_area([(99, 49), (100, 49), (100, 50), (99, 50)], id="c", cls="walkway")))
    assert vm.bounds == (0.0, 0.0, 100.0, 50.0)
    frame = EgoFrame((40, 40), 0.5)
    for yaw in (0.0, math.radians(30.0)):
        pose = Pose2D(95.0, 25.0, yaw)
        q = render_vector_query(vm, pose, frame)
        world = pose.transform(frame.pixel_centers_ego().reshape(-1, 2)).reshape(frame.shape + (2,))
        inside = (world[..., 0] <= 100.0) & (world[..., 1] >= 0.0) & (world[..., 1] <= 50.0)
        assert (~inside).sum() > 100
        np.testing.assert_array_equal(q.valid, inside)
