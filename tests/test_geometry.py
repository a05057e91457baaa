"""Axis conventions, checked by round trips: a silent axis swap is this field's classic bug."""
import math

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, MapFrame, Pose2D, angle_diff, wrap_angle
from bevclassic.grid import SearchGrid
from bevclassic.raster import MapRaster, project_query_to_map, render_query


def test_pose_compose_inverse_matrix():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = Pose2D(*rng.uniform(-100, 100, 2), rng.uniform(-math.pi, math.pi))
        b = Pose2D(*rng.uniform(-100, 100, 2), rng.uniform(-math.pi, math.pi))
        np.testing.assert_allclose((a @ b).matrix(), a.matrix() @ b.matrix(), atol=1e-9)
        ident = a @ a.inverse()
        assert abs(ident.x) < 1e-9 and abs(ident.y) < 1e-9 and abs(ident.yaw) < 1e-12
        pts = rng.uniform(-10, 10, (5, 2))
        np.testing.assert_allclose(a.inverse().transform(a.transform(pts)), pts, atol=1e-9)
        q = Pose2D.from_matrix(a.matrix())
        assert (q.x, q.y, q.yaw) == pytest.approx((a.x, a.y, a.yaw))


def test_pose_yaw_is_ccw_from_east():
    p = Pose2D(10.0, 20.0, math.pi / 2)  # facing north
    fwd = p.transform(np.array([[1.0, 0.0]]))[0]
    left = p.transform(np.array([[0.0, 1.0]]))[0]
    np.testing.assert_allclose(fwd, [10.0, 21.0], atol=1e-12)   # forward = north
    np.testing.assert_allclose(left, [9.0, 20.0], atol=1e-12)   # left = west


def test_pose_rejects_nan():
    with pytest.raises(ValueError, match="yaw"):
        Pose2D(0.0, 0.0, float("nan"))


def test_angles():
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)
    assert angle_diff(0.1, 2 * math.pi - 0.1) == pytest.approx(0.2)


def test_map_frame_round_trip_and_edges():
    f = MapFrame((100.0, 200.0, 150.0, 230.0), 0.5)
    assert f.shape == (60, 100)
    rng = np.random.default_rng(1)
    xy = rng.uniform([100, 200], [150, 230], (100, 2))
    np.testing.assert_allclose(f.to_world(f.to_pixel(xy)), xy, atol=1e-9)
    # north-west corner is pixel (0, 0); south-east corner pixel (H-1, W-1)
    assert tuple(f.rowcol(np.array([100.1, 229.9]))) == (0, 0)
    assert tuple(f.rowcol(np.array([149.9, 200.1]))) == (59, 99)
    # pixel (r, c) covers y in (y_max - (r+1) res, y_max - r res]
    np.testing.assert_allclose(f.pixel_center(0, 0), [100.25, 229.75])
    with pytest.raises(ValueError, match="whole number"):
        MapFrame((0, 0, 10.25, 10), 0.5)


def test_ego_frame_forward_up_left_is_column_zero():
    f = EgoFrame.square(100.0, 0.5)
    assert f.shape == (200, 200)
    np.testing.assert_allclose(f.to_pixel([0.0, 0.0]), [100.0, 100.0])
    r, c = f.rowcol(np.array([10.0, 0.2]))   # ahead, slightly left
    assert r < 100 and c == 99
    r, c = f.rowcol(np.array([-0.2, 30.0]))  # to the left
    assert r == 100 and c < 50
    xy = np.random.default_rng(2).uniform(-50, 50, (100, 2))
    np.testing.assert_allclose(f.to_ego(f.to_pixel(xy)), xy, atol=1e-9)


def _marker_map():
    frame = MapFrame((0.0, 0.0, 200.0, 200.0), 0.5)
    layers = np.zeros((2,) + frame.shape, bool)
    rng = np.random.default_rng(3)
    for _ in range(40):
        r, c = rng.integers(20, 380, 2)
        layers[rng.integers(0, 2), r:r + rng.integers(2, 12), c:c + rng.integers(2, 12)] = True
    return MapRaster(layers, ("a", "b"), frame)


def test_render_query_at_known_pose_sees_the_right_thing():
    frame = MapFrame((0.0, 0.0, 200.0, 200.0), 0.5)
    layers = np.zeros((1,) + frame.shape, bool)
    # a blob 20 m north of (100, 100)
    r, c = frame.rowcol(np.array([100.0, 120.0]))
    layers[0, r - 2:r + 3, c - 2:c + 3] = True
    m = MapRaster(layers, ("a",), frame)
    ego = EgoFrame.square(100.0, 0.5)
    # facing north: the blob is 20 m ahead -> up from centre
    q = render_query(m, Pose2D(100.0, 100.0, math.pi / 2), ego)
    rr, cc = np.argwhere(q.layers[0] > 0.5).mean(0)
    assert rr == pytest.approx(100 - 40 - 0.5, abs=1.0) and cc == pytest.approx(99.5, abs=1.0)
    # facing east: the blob is 20 m to the left -> column < centre
    q = render_query(m, Pose2D(100.0, 100.0, 0.0), ego)
    rr, cc = np.argwhere(q.layers[0] > 0.5).mean(0)
    assert rr == pytest.approx(99.5, abs=1.0) and cc == pytest.approx(100 - 40 - 0.5, abs=1.0)


@pytest.mark.parametrize("seed", range(12))
def test_render_then_project_back_lands_on_the_same_map_pixels(seed):
    rng = np.random.default_rng(seed)
    m = _marker_map()
    pose = Pose2D(rng.uniform(80, 120), rng.uniform(80, 120), rng.uniform(-math.pi, math.pi))
    ego = EgoFrame.square(60.0, 0.5)
    q = render_query(m, pose, ego, interpolation="linear")
    back, valid = project_query_to_map(q, pose, m.frame, interpolation="linear")
    inner = valid.copy()
    inner[:, :] &= np.hypot(*np.meshgrid(np.arange(400) - 2 * pose.x, np.arange(400) - 2 * (200 - pose.y))) < 50
    diff = np.abs(back[:, inner] - m.layers[:, inner].astype(float))
    assert diff.mean() < 0.02
    assert (diff > 0.5).mean() < 0.01


def test_grid_cells_rows_from_north():
    g = SearchGrid((0.0, 0.0, 500.0, 500.0), 10)
    assert g.cell_of((1.0, 499.0)) == (0, 0)
    assert g.cell_of((499.0, 1.0)) == (9, 9)
    assert g.cell_of((500.0, 0.0)) == (9, 9)
    np.testing.assert_allclose(g.cell_center(0, 0), [25.0, 475.0])
    assert g.block_bounds(0, 0) == (0.0, 400.0, 100.0, 500.0)
    assert g.block_bounds(5, 5) == (200.0, 150.0, 350.0, 300.0)  # rows 4-6 count from north
    assert len(g.neighbours(9, 0)) == 4
    for rc in g.all_cells():
        assert g.cell_of(g.cell_center(*rc)) == rc
    with pytest.raises(ValueError, match="outside"):
        g.cell_of((600.0, 10.0))


def test_render_query_at_the_map_corner_marks_outside_pixels_unknown():
    m = _marker_map()
    ego = EgoFrame.square(100.0, 0.5)
    q = render_query(m, Pose2D(0.0, 0.0, 0.0), ego)   # south-west corner, facing east
    # only the forward-left quadrant (rows above centre, columns left of centre) lies on the map
    assert q.valid[:100, :100].mean() > 0.98 and not q.valid[100:, :].any() and not q.valid[:, 100:].any()
    far = render_query(m, Pose2D(-500.0, -500.0, 1.0), ego)
    assert not far.valid.any() and not far.layers.any()


def test_grid_cells_of_matches_cell_of_and_clips():
    g = SearchGrid((100.0, 200.0, 600.0, 700.0), 10)
    rng = np.random.default_rng(5)
    xy = rng.uniform([100, 200], [600, 700], (500, 2))
    vec = g.cells_of(xy)
    assert all(tuple(v) == g.cell_of(p) for v, p in zip(vec, xy))
    assert tuple(g.cells_of(np.array([99.0, 701.0]), clip=True)) == (0, 0)
    assert tuple(g.cells_of(np.array([150.0 - 1e-12, 650.0])) ) == (1, 1)  # float noise at a boundary
    with pytest.raises(ValueError, match="outside"):
        g.cells_of(np.array([[99.0, 300.0]]))
