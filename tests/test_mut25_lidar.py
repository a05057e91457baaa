"""Kill tests for the mut25 audit of lidar/icp.py: which starting guesses each sweep gets and what is kept of
a registration (with the registration stubbed), and the registration itself on a simulated sweep moved by a
known pose."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import Pose2D
from bevclassic.lidar import icp
from bevclassic.lidar.icp import IcpConfig, Registration


def _stub(monkeypatch, answers):
    """``register_sweep`` answering in turn from ``answers``; returns the guesses it was given."""
    asked = []
    monkeypatch.setattr(icp, "accumulate", lambda placed: None)

    def reg(cloud, target, guesses, config):
        asked.append([(round(g.x, 6), round(g.y, 6)) for g in guesses])
        return answers[len(asked) - 1]
    monkeypatch.setattr(icp, "register_sweep", reg)
    return asked


def test_the_first_unplaced_sweep_starts_behind_and_the_next_at_constant_velocity(monkeypatch):
    asked = _stub(monkeypatch, [Registration(Pose2D(-4.0, 0.0, 0.0), 0.9, 0.1),
                                Registration(Pose2D(-8.1, 0.0, 0.0), 0.9, 0.1)])
    placed, regs = icp.place_sweeps([("now", None), ("before", None), ("earlier", None)])
    assert asked == [[(0.0, 0.0), (-3.0, 0.0), (-6.0, 0.0), (-9.0, 0.0)], [(-8.0, 0.0)]]
    assert [p.x for _, p in placed] == [0.0, -4.0, -8.1] and regs[0] is None


def test_refine_registers_a_given_pose_and_keeps_it_where_that_fails(monkeypatch):
    asked = _stub(monkeypatch, [Registration(Pose2D(-4.2, 0.0, 0.0), 0.9, 0.1), Registration(None, reason="no")])
    given = Pose2D(-4.0, 0.0, 0.0)
    placed, regs = icp.place_sweeps([("now", None), ("a", given), ("b", Pose2D(-8.0, 0.0, 0.0))], refine=True)
    assert asked == [[(-4.0, 0.0)], [(-8.0, 0.0)]]
    assert [p.x for _, p in placed] == [0.0, -4.2, -8.0] and not regs[2].ok
    _stub(monkeypatch, [])
    placed, regs = icp.place_sweeps([("now", None), ("a", given)])
    assert [p.x for _, p in placed] == [0.0, -4.0] and regs == [None, None]
    _stub(monkeypatch, [Registration(None, reason="no")])
    placed, regs = icp.place_sweeps([("now", None), ("lost", None)])
    assert [c for c, _ in placed] == ["now"] and not regs[1].ok


def test_icp_options_are_checked():
    with pytest.raises(ValueError, match="min_fitness"):
        IcpConfig(min_fitness=1.5)
    with pytest.raises(ValueError, match="normal_max_nn"):
        IcpConfig(normal_max_nn=2)


# --- registration on a simulated sweep ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def sweep():
    pytest.importorskip("open3d")
    from bevclassic.lidar.simulate import simulate_sweep
    from bevclassic.synth import make_town
    from bevclassic.synth.poses import sample_drive_pose

    town = make_town(3, size_m=400.0)
    rng = np.random.default_rng(5)
    return simulate_sweep(town, sample_drive_pose(town, rng), rng=rng)


def _seen_from(cloud, pose):
    """``cloud`` (in the target frame) as a sensor whose ego frame is at ``pose`` in it sees it."""
    return cloud.transformed(np.linalg.inv(icp._matrix(pose)))


def test_a_sweep_moved_by_a_known_pose_is_registered_to_it(sweep):
    truth = Pose2D(-1.0, 0.5, math.radians(5.0))
    r = icp.register_sweep(_seen_from(sweep, truth), sweep)
    assert r.ok and r.pose.distance(truth) < 0.1
    assert math.degrees(r.pose.yaw) == pytest.approx(5.0, abs=0.3)


def test_the_step_is_measured_from_the_starting_guess_the_best_of_several(sweep):
    truth = Pose2D(-10.0, 0.0, 0.0)
    src = _seen_from(sweep, truth)
    r = icp.register_sweep(src, sweep, [Pose2D(60.0, 40.0, 0.0), Pose2D(-9.5, 0.0, 0.0)], IcpConfig(max_step_m=5.0))
    assert r.ok and r.pose.distance(truth) < 0.1


def test_too_few_points_or_too_little_overlap_is_no_registration(sweep):
    from bevclassic.lidar.io import PointCloud

    few = PointCloud(sweep.xyz[:20])
    r = icp.register_sweep(few, sweep)
    assert not r.ok and r.reason.startswith("too few points")
    # every point copied 30 m up, where the target has nothing: about half the source finds no correspondence
    src = _seen_from(sweep, Pose2D(-1.0, 0.5, 0.0))
    lifted = PointCloud(np.vstack([src.xyz, src.xyz + np.float32([0.0, 0.0, 30.0])]), origins=src.origins)
    r = icp.register_sweep(lifted, sweep, config=IcpConfig(min_fitness=0.8))
    assert not r.ok and "min_fitness" in r.reason and 0.3 < r.fitness < 0.7


def test_only_the_points_within_range_of_their_sensor_are_used(sweep):
    near = icp._near(sweep, 10.0)
    d = np.linalg.norm(sweep.xyz[:, :2] - sweep.origins[0, :2], axis=1)
    assert len(near) == int((d <= 10.0).sum()) < len(sweep.xyz)


# --- the ground surface -----------------------------------------------------------------------------------
def _ground():
    """2 x 2 cells of 1 m from ego -1 m: rows ego x -0.5, 0.5; columns ego y -0.5, 0.5."""
    from bevclassic.lidar.ground import GroundModel

    return GroundModel(np.array([[0.0, 1.0], [2.0, 3.0]], np.float32), np.ones((2, 2), bool), 1.0, -1.0,
                       np.array([0.0, 0.0, 1.0, 0.0]))


def test_ground_height_is_bilinear_between_cell_centres_rows_along_ego_x():
    g = _ground()
    pts = np.array([[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.0, 0.0], [0.5, 0.0], [5.0, -5.0]])
    np.testing.assert_allclose(g.height_at(pts), [0.0, 2.0, 1.0, 1.5, 2.5, 2.0], atol=1e-5)
    np.testing.assert_allclose(g.height_above(np.array([[0.0, 0.0, 3.0]])), [1.5], atol=1e-5)


def test_ground_cell_centres_in_ego_metres():
    from bevclassic.lidar.ground import _cell_centres_ego

    x, y = _cell_centres_ego(_ground().frame)
    assert x.tolist() == [[-0.5, -0.5], [0.5, 0.5]] and y.tolist() == [[-0.5, 0.5], [-0.5, 0.5]]


def test_cell_percentiles_by_nearest_rank():
    from bevclassic.lidar.ground import cell_percentile

    cell, vals = np.array([0, 0, 0, 1]), np.array([3.0, 1.0, 2.0, 5.0])
    pct, count = cell_percentile(cell, vals, 3, 50.0)
    assert pct[:2].tolist() == [2.0, 5.0] and math.isnan(pct[2]) and count.tolist() == [3, 1, 0]
    assert cell_percentile(cell, vals, 3, 100.0)[0][:2].tolist() == [3.0, 5.0]
    assert cell_percentile(cell, vals, 3, 0.0)[0][:2].tolist() == [1.0, 5.0]


def test_the_ground_plane_is_never_a_wall():
    from bevclassic.lidar.ground import fit_plane_ransac

    rng = np.random.default_rng(2)
    g = rng.uniform(-20, 20, (500, 2))
    ground = np.c_[g, 0.1 * g[:, 0] + 2.0]
    w = rng.uniform(-20, 20, (1500, 2))
    wall = np.c_[np.full(1500, 5.0), w[:, 0], w[:, 1] + 10.0]  # three times the ground's points
    plane = fit_plane_ransac(np.vstack([ground, wall]), distance=0.1, iterations=200, rng=rng)
    # (the few wall points within 0.1 m of the ground line count as its inliers too)
    np.testing.assert_allclose(plane, np.array([-0.1, 0.0, 1.0, -2.0]) / math.hypot(0.1, 1.0), atol=1e-3)
    flat = fit_plane_ransac(wall, distance=0.1, iterations=50, rng=rng)  # no near-level plane at all
    np.testing.assert_allclose(flat, [0.0, 0.0, 1.0, -np.median(wall[:, 2])])


# --- point clouds and their reading -----------------------------------------------------------------------
def test_a_transformed_cloud_moves_its_points_origin_and_sweep_poses():
    from bevclassic.lidar.io import PointCloud

    T = icp._matrix(Pose2D(10.0, 0.0, math.pi / 2))
    c = PointCloud(np.array([[1.0, 0.0, 2.0]], np.float32), origins=[[1.0, 0.0, 0.0]], sweep_poses=np.eye(4)[None])
    m = c.transformed(T)
    np.testing.assert_allclose(m.xyz, [[10.0, 1.0, 2.0]], atol=1e-5)
    np.testing.assert_allclose(m.origins, [[10.0, 1.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(m.sweep_poses[0], T, atol=1e-12)
    both = PointCloud.concatenate([PointCloud(c.xyz, n_dropped=2), PointCloud(c.xyz, n_dropped=3)])
    assert len(both) == 2 and both.n_dropped == 5


def test_a_reader_s_columns_are_cleaned_by_their_rules():
    from bevclassic.errors import InputError
    from bevclassic.lidar.io import _clean

    xyz = np.array([[1.0, 2.0, 0.0], [3.0, 1.0, 0.0], [np.nan, 0.0, 0.0], [2.0, 2.0, 0.5]])
    c = _clean("f.bin", xyz, np.array([1.0, 2.0, 3.0, 65535.0]), np.array([0.0, 1.0, 2.0, 3.0]), 3)
    assert len(c) == 3 and c.n_dropped == 1 and c.ring.tolist() == [0, 1, 3]
    with pytest.raises(InputError, match="outside 0..65535"):
        _clean("f.bin", xyz, np.array([1.0, 2.0, 3.0, 65536.0]), None, 1)
    with pytest.raises(InputError, match="at least 4 are needed"):
        _clean("f.bin", xyz, None, None, 4)
    # a column of NaN is no intensity: the points stand
    assert _clean("f.bin", xyz[[0, 1, 3]], np.full(3, np.nan), None, 3).intensity is None
    # one point of four beyond 500 m is no other unit
    far = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0], [600.0, 0.0, 0.0]])
    assert len(_clean("f.bin", far, None, None, 1)) == 4
    # laser indices that are fractions or past int16 are no rings
    assert _clean("f.bin", far, None, np.array([0.0, 1.5, 2.0, 3.0]), 1).ring is None
    assert _clean("f.bin", far, None, np.array([0, 1, 2, 40000]), 1).ring is None


# --- the lidar BEV's cell statistics ------------------------------------------------------------------------
def test_cell_statistics_by_hand():
    from bevclassic.geometry import EgoFrame
    from bevclassic.lidar.bev import _cell_stats, _disk
    from bevclassic.lidar.io import PointCloud

    frame = EgoFrame((2, 2), 1.0)  # row 0 ahead (x 0..1), column 0 to the left (y 0..1)
    xyz = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, -0.5, 0.0], [10.0, 10.0, 0.0]], np.float32)
    cloud = PointCloud(xyz, intensity=np.array([10.0, 20.0, 30.0, 99.0]))
    hgt = np.array([0.1, 1.0, 0.05, 0.0])
    ground = np.array([True, False, True, True])
    paint = np.array([0.3, 0.9, 0.7, 0.5])
    s = _cell_stats(frame, cloud, hgt, _ground(), ground, paint)
    nan = float("nan")
    assert s.count.tolist() == [[2, 0], [0, 1]] and s.ground_count.tolist() == [[1, 0], [0, 1]]
    np.testing.assert_allclose(s.min_height, [[0.1, nan], [nan, 0.05]], rtol=1e-6)
    np.testing.assert_allclose(s.max_height, [[1.0, nan], [nan, 0.05]], rtol=1e-6)
    np.testing.assert_allclose(s.mean_intensity, [[15.0, nan], [nan, 30.0]], rtol=1e-6)
    np.testing.assert_allclose(s.paint_score, [[0.3, nan], [nan, 0.7]], rtol=1e-6)  # ground returns only
    assert _disk(1).sum() == 9 and _disk(2).sum() == 21


def test_an_unknown_fusion_is_refused():
    from bevclassic.lidar.bev import LidarBEVConfig, lidar_bev
    from bevclassic.lidar.io import PointCloud

    with pytest.raises(ValueError, match="fusion must be"):
        lidar_bev(PointCloud(np.zeros((3, 3), np.float32)), config=LidarBEVConfig(fusion="max"))


# --- canvases -----------------------------------------------------------------------------------------------
def test_ego_pixels_and_warps_by_hand():
    from bevclassic.geometry import EgoFrame, warp_layers

    f = EgoFrame((4, 6), 1.0)
    # 1 m ahead and 2 m to the left of the centre: 1 pixel up and 2 left of (3, 2)
    np.testing.assert_allclose(f.to_pixel([1.0, 2.0]), [1.0, 1.0])
    shift = np.array([[1.0, 0.0, 10.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # everything 10 px right: off canvas
    out = warp_layers(np.ones((2, 3), np.float32), shift, (2, 3), fill=0.25)
    assert out.tolist() == [[0.25] * 3] * 2
    b = warp_layers(np.ones((2, 3), bool), np.eye(3), (2, 3), interpolation="linear")
    assert b.dtype == np.float32


def test_one_ransac_hypothesis_finds_the_ground_whichever_way_its_points_turn():
    from bevclassic.lidar.ground import fit_plane_ransac

    g = np.random.default_rng(4).uniform(-20, 20, (300, 2))
    ground = np.c_[g, 0.1 * g[:, 0] + 2.0]
    want = np.array([-0.1, 0.0, 1.0, -2.0]) / math.hypot(0.1, 1.0)
    for seed in range(12):  # about half of the single triples drawn turn clockwise (a downward normal)
        plane = fit_plane_ransac(ground, distance=0.1, iterations=1, rng=np.random.default_rng(seed))
        np.testing.assert_allclose(plane, want, atol=1e-6)
