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


# --- 8: one continuous -> OpenCV conversion, one fixed-point drawing --------------------------

def test_to_cv_puts_pixel_centres_on_whole_numbers_both_frames():
    from bevclassic.geometry import cv_from_continuous

    m = MapFrame((2.0, 4.0, 6.0, 7.0), 0.5)
    rows, cols = np.meshgrid(np.arange(m.shape[0]), np.arange(m.shape[1]), indexing="ij")
    cv = m.to_cv(m.pixel_center(rows, cols))
    assert np.allclose(cv[..., 0], cols) and np.allclose(cv[..., 1], rows)
    e = EgoFrame((4, 6), 1.0)
    uv = e.to_pixel(e.pixel_centers_ego())
    assert np.allclose(e.to_cv(e.pixel_centers_ego()), uv - 0.5)
    assert np.allclose(cv_from_continuous(e.to_pixel(e.to_ego(uv))), uv - 0.5)  # round trip through to_ego
    fx = m.cv_fixed(m.pixel_center(np.array([1]), np.array([2])), 4, offset=3)
    assert fx.dtype == np.int32 and fx.tolist() == [[(2 + 3) * 16, (1 + 3) * 16]]


def test_fill_polygons_sets_the_pixels_inside_and_keeps_holes_empty():
    from bevclassic.raster import fill_polygons

    f = MapFrame((0.0, 0.0, 10.0, 10.0), 1.0)
    img = np.zeros(f.shape, np.uint8)
    outer = np.array([[1.5, 1.5], [8.5, 1.5], [8.5, 8.5], [1.5, 8.5]])  # pixel centres 1.5 .. 8.5
    hole = np.array([[3.5, 3.5], [6.5, 3.5], [6.5, 6.5], [3.5, 6.5]])
    fill_polygons(img, f, [outer, hole], 1)
    want = np.zeros(f.shape, np.uint8)
    want[1:9, 1:9] = 1
    want[4:6, 4:6] = 0  # inside the hole's outline (the outline itself is drawn)
    assert np.array_equal(img, want)
    # a crop whose top-left pixel is (col 1, row 1) gets the same pixels
    crop = np.zeros((8, 8), np.uint8)
    fill_polygons(crop, f, [outer, hole], 1, corner=(1, 1))
    assert np.array_equal(crop, want[1:9, 1:9])


def test_synth_canvas_and_vector_rasterizer_draw_the_same_pixels():
    from shapely.geometry import Polygon

    from bevclassic.synth.town import _Canvas
    import importlib

    vr = importlib.import_module("bevclassic.vector.rasterize")  # the package's ``rasterize`` is the function

    f = MapFrame((0.0, 0.0, 20.0, 15.0), 0.5)
    ring = np.array([[2.13, 3.07], [15.71, 1.9], [17.2, 12.33], [4.4, 13.9]])
    a = np.zeros(f.shape, np.uint8)
    _Canvas(f).polygon(a, ring)
    pad = vr._PAD
    b = np.zeros((f.shape[0] + 2 * pad, f.shape[1] + 2 * pad), np.uint8)
    vr._fill(b, f, Polygon(ring))
    assert a.sum() > 100 and np.array_equal(a, b[pad:-pad, pad:-pad])


# --- 9: grid snaps through grid_steps, Positions on a MapFrame --------------------------------

def test_positions_world_and_fractional_are_the_frames_conversions():
    from bevclassic.grid import SearchGrid
    from bevclassic.retrieval._common import Positions

    grid = SearchGrid((100.0, 200.0, 600.0, 700.0), 10)
    pos = Positions.of(grid, 4.0, (101.5, 698.5))
    assert pos.origin == (101.5, 698.5) and pos.resolution == 4.0
    assert pos.shape == (125, 125)  # (698.5 - 200) / 4 -> 124 steps + 1
    ij = (np.array([0.0, 3.0, 124.0, 2.25]), np.array([0.0, 7.0, 0.0, 1.5]))
    xy = pos.world(*ij)
    assert np.allclose(xy[:, 0], [101.5 + 0, 101.5 + 28, 101.5, 101.5 + 6])
    assert np.allclose(xy[:, 1], [698.5, 698.5 - 12, 698.5 - 496, 698.5 - 9])
    fi, fj = pos.fractional(xy)
    assert np.allclose(fi, ij[0]) and np.allclose(fj, ij[1])
    assert pos.indices_of(xy) == [(0, 0), (3, 7), (124, 0), (2, 2)]  # 2.25 -> 2, 1.5 -> 2 (halves to even)
    assert pos.cell(124, 0) == (9, 0)


def test_search_window_snap_refuses_a_window_of_no_whole_pixels():
    from bevclassic.synth.search_window import perturbed_window

    rng = np.random.default_rng(0)
    w = perturbed_window((500.0, 500.0), rng, map_bounds=(0.0, 0.0, 1000.0, 1000.0), window_m=450.0, resolution=0.3)
    assert all(abs(v / 0.3 - round(v / 0.3)) < 1e-6 for v in w[:2]) and w[2] - w[0] == pytest.approx(450.0)
    with pytest.raises(ValueError, match="not a whole number of 0.3 m pixels"):
        perturbed_window((500.0, 500.0), rng, map_bounds=(0.0, 0.0, 1000.0, 1000.0), window_m=500.0, resolution=0.3)


def test_descriptor_cells_mode_puts_each_candidate_at_its_cells_centre_on_a_rectangular_grid():
    from bevclassic.geometry import Pose2D
    from bevclassic.grid import SearchGrid
    from bevclassic.registry import create
    from bevclassic.synth.town import make_town

    town = make_town(5, size_m=400.0)
    grid = SearchGrid((50.0, 50.0, 350.0, 350.0), (6, 3))  # cells 100 m wide, 50 m tall
    r = create("retriever", "descriptors", {"mode": "cells", "max_candidates": 18})
    index = r.prepare(town.map, grid)
    res = r.retrieve(town.render(Pose2D(200.0, 120.0, 0.3)), index)
    assert len(res.candidates) >= 6
    for c in res.candidates:
        # before: row r was described and placed at y1 - 25 - 100 r (off the window from row 3 on)
        assert np.allclose(c.pose.xy, grid.cell_center(*c.cell)), (c.cell, c.pose)


# --- 19: CorruptionLevel: one validation mechanism, the level file read by the library --------

def test_level_from_file_is_its_base_with_the_files_fields(tmp_path):
    import dataclasses
    import json

    from bevclassic.synth.corrupt import LEVELS, CorruptionLevel

    f = tmp_path / "wet.json"
    f.write_text(json.dumps({"base": "hard", "marking_drop": 0.5, "occlusion_sectors": [0, 3]}))
    lv = CorruptionLevel.from_file(f)  # before: only the CLI could read a level file
    assert lv == dataclasses.replace(LEVELS["hard"], name="wet", marking_drop=0.5, occlusion_sectors=(0, 3))
    assert isinstance(lv.occlusion_sectors, tuple) and isinstance(lv.occlusion_sectors[0], int)


@pytest.mark.parametrize("override, fragment", [
    ({"marking_drop": 1.5}, "wet.json.marking_drop: 1.5 is out of range"),
    ({"small_area_drop": "lots"}, "wet.json.small_area_drop: expected a number"),
    ({"occlusion_start_m": [9.0, 2.0]}, "occlusion_start_m: [low, high] needs low <= high"),
    ({"range_m": -1}, "wet.json.range_m: -1.0 is out of range"),
    ({"marking_drp": 0.1}, "wet.json: unknown key 'marking_drp'; did you mean 'marking_drop'?"),
    ({"base": "wet"}, "wet.json: key 'base' must be one of"),
])
def test_level_file_errors_name_the_file_and_the_field(tmp_path, override, fragment):
    import json

    from bevclassic.errors import ConfigError
    from bevclassic.synth.corrupt import CorruptionLevel

    f = tmp_path / "wet.json"
    f.write_text(json.dumps({"base": "noisy", **override}))
    with pytest.raises(ConfigError) as e:
        CorruptionLevel.from_file(f)
    assert fragment in str(e.value) and str(tmp_path) in str(e.value)


def test_level_fields_are_config_options_checked_by_check_options():
    import math

    from bevclassic.config import option_range
    from bevclassic.errors import ConfigError
    from bevclassic.synth.corrupt import LEVELS, MAX_KERNEL_PX, CorruptionLevel

    f = {x.name: x for x in __import__("dataclasses").fields(CorruptionLevel)}
    assert 1.0 in option_range(f["marking_drop"]) and 1.01 not in option_range(f["marking_drop"])
    assert MAX_KERNEL_PX in option_range(f["morph_px"]) and MAX_KERNEL_PX + 1 not in option_range(f["morph_px"])
    assert math.inf in option_range(f["range_m"]) and 0.0 not in option_range(f["range_m"])  # inf: unlimited
    assert LEVELS["clean"].range_m == math.inf
    with pytest.raises(ConfigError, match=r"level 'x'\.smear_px: 101 is out of range"):
        CorruptionLevel("x", smear_px=101)
    with pytest.raises(ConfigError, match=r"level 'x'\.ego_footprint: expected bool, got str 'no'"):
        CorruptionLevel("x", ego_footprint="no")


def test_downsample_is_the_block_mean_and_refuses_a_ragged_shape():
    from bevclassic.raster import downsample

    a = np.arange(2 * 6 * 8, dtype=np.float32).reshape(2, 6, 8)
    want = a.reshape(2, 3, 2, 4, 2).mean(axis=(2, 4))
    assert np.allclose(downsample(a, 2), want) and downsample(a, 1) is not None
    assert np.allclose(downsample(a, (3, 4)), a.reshape(2, 2, 3, 2, 4).mean(axis=(2, 4)))
    with pytest.raises(ValueError, match="does not divide by 3"):
        downsample(a, 3)


def test_lookup_of_one_point_is_a_scalar():
    f = MapFrame((0.0, 0.0, 3.0, 2.0), 1.0)
    g = np.array([[True, False, True], [False, True, False]])
    got = [bool(f.lookup(g, np.array(p), False)) for p in ([0.5, 1.5], [1.5, 1.5], [-1.0, 0.0], [1.5, 0.5], [3.0, 0.5])]
    assert got == [True, False, False, True, False]
    assert f.lookup(g, np.array([0.5, 1.5]), False).shape == ()


def test_level_pairs_from_python_lists_become_tuples_and_bad_types_are_named():
    import dataclasses

    from bevclassic.errors import ConfigError
    from bevclassic.synth.corrupt import LEVELS, CorruptionLevel

    lv = dataclasses.replace(LEVELS["noisy"], name="l", spurious_radius_m=[1, 2])
    assert lv.spurious_radius_m == (1, 2) and isinstance(hash(lv), int)
    for kw, msg in ((dict(morph_px=True), "morph_px: expected int, got bool True"),
                    (dict(occlusion_sectors=(0.5, 2)), "occlusion_sectors: expected a [low, high] pair of whole"),
                    (dict(spurious_radius_m=(1.0, 2.0, 3.0)), "spurious_radius_m: expected a [low, high] pair"),
                    (dict(name=None), "level.name: expected str, got NoneType None")):
        with pytest.raises(ConfigError, match=__import__("re").escape(msg)):
            CorruptionLevel(**{"name": "x", **kw})
