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
