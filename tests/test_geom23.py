"""geom23: one way to do each geometry thing (review22a items 7, 8, 9, 10, 19, 25)."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, MapFrame


# --- 7: world point -> flat pixel index, inside? --------------------------------------------------

def test_map_frame_flat_index_round_trips_pixel_centres():
    f = MapFrame((10.0, -5.0, 13.0, -3.0), 0.5)  # 4 rows x 6 cols
    h, w = f.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    xy = f.pixel_center(rows, cols)
    flat, inside = f.flat_index(xy)
    assert inside.all()
    assert np.array_equal(flat, rows * w + cols)
    # the north-west corner pixel is flat 0; y grows northwards, rows southwards
    assert f.flat_index(np.array([[10.1, -3.1]]))[0][0] == 0
    assert f.flat_index(np.array([[10.1, -4.9]]))[0][0] == (h - 1) * w


def test_flat_index_inside_is_false_exactly_off_the_canvas():
    f = MapFrame((0.0, 0.0, 2.0, 1.0), 0.5)
    # pixels span [corner, next corner): the west and north edges are on the canvas, east and south not
    xy = np.array([[-0.01, 0.5], [0.0, 0.5], [1.99, 0.5], [2.0, 0.5], [1.0, 1.0], [1.0, 1.001], [1.0, 0.0]])
    _, inside = f.flat_index(xy)
    assert inside.tolist() == [False, True, True, False, True, False, False]


def test_ego_frame_flat_index_forward_is_row_zero():
    f = EgoFrame((4, 6), 1.0)
    flat, inside = f.flat_index(np.array([[1.5, 2.5], [-1.5, -2.5], [2.5, 0.0]]))
    # +x forward -> row 0, +y left -> col 0
    assert inside.tolist() == [True, True, False]
    assert flat[0] == 0 * 6 + 0 and flat[1] == 3 * 6 + 5


def test_lookup_reads_the_grid_and_fills_off_canvas():
    f = MapFrame((0.0, 0.0, 3.0, 2.0), 1.0)
    grid = np.arange(6, dtype=np.float32).reshape(2, 3)
    xy = np.array([[[0.5, 1.5], [2.5, 0.5]], [[-1.0, 0.0], [0.5, 0.5]]])
    out = f.lookup(grid, xy, np.nan)
    assert out.dtype == np.float32 and out.shape == (2, 2)
    assert out[0].tolist() == [0.0, 5.0] and np.isnan(out[1, 0]) and out[1, 1] == 3.0
    with pytest.raises(ValueError, match="grid shape"):
        f.lookup(np.zeros((3, 3)), xy)


# --- 10: resampling a query keeps its extent or refuses ------------------------------------------

def _query(size_m=100.0, res=0.5):
    from bevclassic.raster import CLASSES, BEVRaster

    frame = EgoFrame.square(size_m, res)
    layers = np.zeros((len(CLASSES),) + frame.shape, np.float32)
    layers[0, : frame.shape[0] // 2] = 1.0
    return BEVRaster(layers, CLASSES, frame, np.ones(frame.shape, bool))


def test_resampled_refuses_an_extent_that_is_no_whole_number_of_pixels():
    q = _query()
    # before: 333 x 333 px = 99.9 m without a word
    with pytest.raises(ValueError, match="not a whole number of 0.3 m pixels"):
        q.resampled(0.3)


def test_resampled_keeps_the_extent_and_the_content():
    q = _query()
    r = q.resampled(1.0)
    assert r.frame.shape == (100, 100) and r.frame.extent_m == q.frame.extent_m
    assert r.layers[0, :50].min() == 1.0 and r.layers[0, 50:].max() == 0.0
    # an explicit shape is the caller's choice: no refusal
    assert q.resampled(0.3, (333, 333)).frame.shape == (333, 333)


def test_ego_frame_at_round_trips_and_refuses():
    f = EgoFrame((200, 120), 0.5)
    g = f.at(2.0)
    assert g.shape == (50, 30) and g.at(0.5) == f
    with pytest.raises(ValueError, match="lateral extent 60.5 m"):
        EgoFrame((200, 121), 0.5).at(1.0)
    with pytest.raises(ValueError, match="resolution"):
        f.at(0.0)
