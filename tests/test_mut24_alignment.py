"""Kill tests for the alignment mutants of the mut24 audit (/work/wt/mut24_findings.md): the fine search's
block, canvases and rotated queries, the feature aligner and RANSAC, against values known by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import MapFrame
from bevclassic.grid import SearchGrid
from bevclassic.raster import MapRaster
from bevclassic.stages import Candidate


def test_the_search_block_is_clipped_to_the_window_on_every_side():
    """ALS02: a grid a little larger than the map crop (the crop snaps outwards, the grid need not): the block
    of the top-right cell stops at the window's top and right edges, not the grid's."""
    from bevclassic.alignment._search import search_region

    window = MapRaster(np.zeros((1, 196, 196), bool), ("a",), MapFrame((2.0, 2.0, 100.0, 100.0), 0.5))
    grid = SearchGrid((0.0, 0.0, 101.0, 101.0), 4)
    assert search_region(window, grid, Candidate((0, 3), 1.0)).block == (50.5, 50.5, 100.0, 100.0)
    assert search_region(window, grid, Candidate((3, 0), 1.0)).block == (2.0, 2.0, 50.5, 50.5)


def test_heading_seeds_a_full_turn_apart_are_one_seed():
    """ALS04: a candidate's alternative heading 359.9 deg is its pose's 0.0 (within 1 deg, across the wrap):
    searched once. 90 deg is a seed of its own."""
    from bevclassic.alignment._search import seed_headings
    from bevclassic.geometry import Pose2D

    c = Candidate((0, 0), 1.0, pose=Pose2D(0.0, 0.0, 0.0),
                  headings=((math.radians(359.9), 0.9), (math.radians(90.0), 0.8), (0.001, 0.7)))
    assert seed_headings(c) == pytest.approx([0.0, math.radians(90.0)])


def test_a_coarse_query_pixel_averages_the_class_over_its_observed_part():
    """ALS05: 0.5 m -> 1 m, a coarse pixel half observed, the observed half road: its class evidence is 1 (the
    mean over what was seen) and its validity 0.5; unknown pixels do not dilute it to 0.5."""
    from bevclassic.alignment._search import query_at
    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import BEVRaster

    lay = np.zeros((1, 4, 4), np.float32)
    lay[0, :, :3] = 1.0
    valid = np.zeros((4, 4), bool)
    valid[:, :3] = True
    layers, vv, frame = query_at(BEVRaster(lay, ("a",), EgoFrame((4, 4), 0.5), valid), ("a",), 1.0)
    assert frame.shape == (2, 2)
    np.testing.assert_allclose(vv, [[1.0, 0.5], [1.0, 0.5]])
    np.testing.assert_allclose(layers[0], np.ones((2, 2)))


@pytest.mark.parametrize("resolution", [0.5, 1.0, 2.0])
def test_a_search_canvas_past_the_window_holds_each_class_mean(resolution):
    """ALS07, ALS08: the canvas part outside the window is unknown and holds each class's mean over the known
    part (a quarter of the window is road: 0.25), so it neither rewards nor punishes a placement; at the
    window's own resolution (the fast path) and at others."""
    from bevclassic.alignment._search import class_canvas

    lay = np.zeros((1, 40, 40), bool)
    lay[0, :, :10] = True
    window = MapRaster(lay, ("a",), MapFrame((0.0, 0.0, 20.0, 20.0), 0.5))
    layers, known, frame = class_canvas(window, ("a",), (-6.0, 0.0, 20.0, 20.0), resolution)
    assert frame.bounds[0] <= -6.0 and not known.all() and known.any()
    np.testing.assert_allclose(layers[0][~known], 0.25, atol=1e-6)
    assert layers[0][known].mean() == pytest.approx(0.25, abs=1e-6)


def test_the_valid_radius_reaches_the_far_corner_of_the_farthest_observed_pixel():
    """ALS09: one observed pixel, the top-left of a 10 x 10 px query at 1 m (ego at the centre): its far corner
    is 5 m and 5 m away, so the radius is 5 sqrt 2 (the near corner would give 4 sqrt 2)."""
    from bevclassic.alignment._search import valid_radius_m
    from bevclassic.geometry import EgoFrame

    v = np.zeros((10, 10), bool)
    v[0, 0] = True
    assert valid_radius_m(v, EgoFrame((10, 10), 1.0)) == pytest.approx(5 * math.sqrt(2))
    v[0, 0], v[5, 7] = False, True
    assert valid_radius_m(v, EgoFrame((10, 10), 1.0)) == pytest.approx(math.hypot(3, 1))


def test_a_rotated_query_canvas_holds_the_observed_radius_rounded_up():
    """ALS10: the canvas holding the query at any heading has a half side of the radius rounded up to whole
    pixels (10.3 m at 1 m/px: 11 px), else the observed corners are cut off when turned."""
    from bevclassic.alignment._search import rotated_canvas_frame
    from bevclassic.geometry import EgoFrame

    f = rotated_canvas_frame(EgoFrame((100, 100), 1.0), 10.3)
    assert f.bounds == (-11.0, -11.0, 11.0, 11.0) and f.shape == (22, 22)


def test_a_transform_is_read_as_the_pose_and_its_distortion():
    """ALS12-ALS15: the query's forward axis is up its image, so the identity reads as heading 90 deg and a
    rigid turn by 30 deg as 120 deg, with unit scales and no shear; a scale of 0.8
    is declined as scaling, a mirror as mirroring (not as a shear or a scale)."""
    from bevclassic.alignment._search import pose_from_transform
    from bevclassic.geometry import EgoFrame

    qf, mf = EgoFrame((100, 100), 1.0), MapFrame((0.0, 0.0, 200.0, 200.0), 1.0)
    a = math.radians(30.0)
    # query pixel (u, v) -> map pixel: turned by 30 deg (counter-clockwise in the world, clockwise on the
    # image, whose v axis points south), query centre (50, 50) -> map pixel (120, 80) = world (120, 120)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])

    def tf(m):
        t = np.eye(3)
        t[:2, :2] = m
        t[:2, 2] = np.array([120.0, 80.0]) - m @ np.array([50.0, 50.0])
        return t

    ok = pose_from_transform(tf(rot), qf, mf)
    assert (ok.pose.x, ok.pose.y, ok.pose.yaw) == pytest.approx((120.0, 120.0, math.pi / 2 + a))
    assert pose_from_transform(tf(np.eye(2)), qf, mf).pose.yaw == pytest.approx(math.pi / 2)
    assert (ok.scale_forward, ok.scale_left, ok.skew_deg) == pytest.approx((1.0, 1.0, 0.0), abs=1e-9)
    assert ok.reason_not_rigid(max_scale_error=0.15, max_skew_deg=6.0) == ""
    small = pose_from_transform(tf(0.8 * rot), qf, mf)
    assert "scales the query's forward axis by 0.800" in small.reason_not_rigid(max_scale_error=0.15, max_skew_deg=6)
    mirror = pose_from_transform(tf(rot @ np.diag([1.0, -1.0])), qf, mf)
    assert mirror.reason_not_rigid(max_scale_error=0.15, max_skew_deg=6.0) == "transform mirrors the query"


def test_a_search_canvas_off_the_fast_path_fills_the_unknown_with_the_class_mean():
    """ALS07: at 1.5 m on a 0.5 m window (no whole canvas pixels: the general path) the canvas columns wholly
    west of the window hold the class's mean over the known canvas pixels."""
    from bevclassic.alignment._search import class_canvas

    lay = np.zeros((1, 40, 40), bool)
    lay[0, :, :10] = True
    window = MapRaster(lay, ("a",), MapFrame((0.0, 0.0, 20.0, 20.0), 0.5))
    layers, known, frame = class_canvas(window, ("a",), (-6.0, 0.0, 20.0, 20.0), 1.5)
    assert frame.bounds == (-6.0, 0.0, 21.0, 21.0) and not known[1:, :4].any()
    mean = layers[0][known].mean()
    assert 0.2 < mean < 0.3
    np.testing.assert_allclose(layers[0][1:, :4], mean, rtol=1e-5)


def test_a_turned_query_is_observed_where_most_of_a_canvas_pixel_is():
    """ALS11: the rotated validity (a coarse level's valid fraction, ``query_at``) counts as observed above 0.5:
    a query whose east half was seen at 0.4 keeps only its west half, 200 of its 400 m^2, at heading 0 and
    turned by 45 deg alike."""
    from bevclassic.alignment._search import rotate_queries, rotated_canvas_frame
    from bevclassic.geometry import EgoFrame

    qf = EgoFrame((20, 20), 1.0)
    valid = np.ones((20, 20), np.float32)
    valid[:, 10:] = 0.4
    _, masks = rotate_queries(np.ones((1, 20, 20), np.float32), valid, qf, [0.0, math.radians(45.0)],
                              rotated_canvas_frame(qf))
    assert masks[0].sum() == 200.0 and abs(masks[1].sum() - 200.0) < 20.0


def test_feature_confidence_by_hand():
    """FEA05, FEA06: (1 - exp(-(inliers - min + 1) / 8)) x min(1, inlier ratio / 0.4), 0 below min_inliers."""
    from bevclassic.alignment.features import feature_confidence

    assert feature_confidence(6, 20, 6) == pytest.approx((1 - math.exp(-1 / 8)) * 0.75)
    assert feature_confidence(20, 30, 6) == pytest.approx(1 - math.exp(-15 / 8))
    assert feature_confidence(5, 6, 6) == 0.0 and feature_confidence(3, 6, 6) == 0.0
    assert feature_confidence(6, 0, 6) == 0.0


def test_opencv_keypoints_become_continuous_full_resolution_pixels():
    """FEA01, FEA02: OpenCV puts integers on pixel centres, the library on corners: (0, 0) is (0.5, 0.5); a
    keypoint on the image shrunk by 0.5 is twice as far out on the full-resolution raster."""
    from bevclassic.alignment.features import _to_continuous

    pts = np.array([[0.0, 0.0], [3.0, 1.0]])
    np.testing.assert_allclose(_to_continuous(pts, 1.0), [[0.5, 0.5], [3.5, 1.5]])
    np.testing.assert_allclose(_to_continuous(pts, 0.5), [[1.0, 1.0], [7.0, 3.0]])


def test_correlation_confidence_and_heading_distance_by_hand():
    """COR02: confidence = clip((1 - max(second, 0) / best) / 0.3, 0, 1), and headings 350 and 10 deg are 20 deg
    apart (not 340)."""
    from bevclassic.alignment.correlation import _circ_diff_deg, correlation_confidence

    assert correlation_confidence(0.8, 0.68) == pytest.approx(0.5)
    assert correlation_confidence(0.8, -0.4) == 1.0 and correlation_confidence(0.8, 0.9) == 0.0
    assert correlation_confidence(0.0, 0.1) == 0.0
    assert correlation_confidence(0.5, -0.05) == correlation_confidence(0.5, 0.0) == 1.0
    np.testing.assert_allclose(_circ_diff_deg(np.array([350.0, 10.0, 180.0, 90.0]), 10.0), [20.0, 0.0, 170.0, 80.0])


def test_level_zero_hypotheses_are_apart_by_the_exclusion_in_metres_and_degrees():
    """COR03: after a pick, every cell within ``exclusion_m`` at a heading within ``exclusion_deg`` is out; a
    second peak 3 m from the first (exclusion 4 m) at the same heading is never picked, one 5 m off is."""
    from bevclassic.alignment.correlation import _pick_peaks

    xs = np.arange(11.0)
    xy = np.stack(np.meshgrid(xs, xs), -1)  # (row, col) -> (x = col, y = row) metres
    vol = np.zeros((2, 11, 11))
    vol[0, 5, 5], vol[0, 5, 8], vol[0, 5, 10] = 1.0, 0.9, 0.8
    vol[1, 5, 5] = 0.95  # the same place turned 180 deg
    picks = _pick_peaks(vol, np.array([0.0, 180.0]), xy, 3, 4.0, 20.0)
    assert [(k, r, c) for k, r, c, _ in picks] == [(0, 5, 5), (1, 5, 5), (0, 5, 10)]


def test_the_ratio_test_drops_an_ambiguous_match_and_keeps_a_clear_one():
    """FEA03, FEA04: Lowe's test keeps a query descriptor's best map match only when it is below ``ratio`` x
    the second best: query 0 sits between two map descriptors 1 and 1.1 away (ratio 0.91 > 0.8: dropped),
    query 1 is 0.5 from one and 9 from the next (kept). With the mutual check, a map descriptor's own best
    query must be the same one."""
    from bevclassic.alignment.features import SiftAligner

    dm = np.array([[0, 0, 0, 0], [2.1, 0, 0, 0], [10, 10, 0, 0], [30, 30, 30, 30]], np.float32)
    dq = np.array([[1, 0, 0, 0], [10, 10.5, 0, 0], [30, 30, 30, 31]], np.float32)
    plain = SiftAligner(SiftAligner.Config(mutual=False))
    assert plain.match(dq, dm).tolist() == [[1, 2], [2, 3]]
    # query 3 is map 3's best too, but map 3's nearest query is 2: the mutual check keeps only (2, 3) of the two
    dq2 = np.vstack([dq, [[30, 30, 30, 33]]]).astype(np.float32)
    assert plain.match(dq2, dm).tolist() == [[1, 2], [2, 3], [3, 3]]
    assert SiftAligner(SiftAligner.Config()).match(dq2, dm).tolist() == [[1, 2], [2, 3]]


def test_a_placement_with_no_overlap_or_no_contrast_scores_by_its_rule():
    """NC12, NC14: ``ncc_at`` is -1 when the query covers no known canvas pixel (the worst score, so such a
    placement never wins) and 0 when the map under it is constant (no evidence either way); the query on its
    own map is 1."""
    from bevclassic.geometry import EgoFrame, Pose2D
    from bevclassic.ncc import ncc_at
    from bevclassic.raster import render_query

    lay = np.zeros((1, 80, 80), bool)
    lay[0, 35:45, :] = True
    m = MapRaster(lay, ("a",), MapFrame((0.0, 0.0, 40.0, 40.0), 0.5))
    pose = Pose2D(20.0, 20.0, 0.0)
    q = render_query(m, pose, EgoFrame((20, 20), 0.5))
    layers = m.layers.astype(np.float32)
    assert ncc_at(q, layers, m.frame, pose, ("a",)) == pytest.approx(1.0)
    assert ncc_at(q, layers, m.frame, Pose2D(500.0, 500.0, 0.0), ("a",)) == -1.0
    assert ncc_at(q, np.ones_like(layers), m.frame, pose, ("a",)) == 0.0


def test_rigid_ransac_recovers_a_turn_at_utm_coordinates_and_refuses_what_it_cannot_fix():
    """RAN02, RAN03, RAN05: 20 points in a 100 m square at UTM-size coordinates (500 km, 5000 km), turned by 30 deg and
    moved, plus 5 outliers: the rigid fit is the true transform to a millimetre (float32 of the raw
    coordinates is 0.5 m coarse) and exactly the 20 are inliers; inliers all within the threshold of one
    another fix no rotation (None); a homography needs 4 points."""
    from bevclassic.alignment.ransac import ransac_fit

    rng = np.random.default_rng(3)
    src = rng.uniform(0, 100, (25, 2)) + [500_000.0, 5_000_000.0]
    a = math.radians(30.0)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    t = np.array([12.5, -7.25])
    dst = src @ rot.T + t
    dst[20:] += rng.uniform(20, 40, (5, 2))
    m, inl = ransac_fit(src, dst, model="rigid", threshold=0.5, iterations=2000)
    assert inl.tolist() == [True] * 20 + [False] * 5
    np.testing.assert_allclose(m[:2, :2], rot, atol=1e-7)
    np.testing.assert_allclose(src[:20] @ m[:2, :2].T + m[:2, 2], dst[:20], atol=1e-3)
    tight = src[:1] + rng.uniform(0, 0.2, (10, 2))
    assert ransac_fit(tight, tight @ rot.T + t, model="rigid", threshold=0.5, iterations=200)[0] is None
    t3, inl3 = ransac_fit(src[:3], dst[:3], model="homography", threshold=1.0, iterations=100)
    assert t3 is None and inl3.tolist() == [False] * 3


def test_a_feature_match_outside_the_candidate_s_block_is_declined():
    """FEA07: the aligner searches the candidate's 3 x 3 block; ORB finds the junction 4 m past the block of the
    cell two columns west (its map canvas reaches 60 m beyond), and declines it naming the block, with
    confidence 0; at the true cell the same match is the answer."""
    from bevclassic import registry
    from bevclassic.raster import render_query

    from conftest import junction_window

    p, win, grid = junction_window()
    row, col = grid.cell_of(p.xy)
    q = render_query(win, p)
    orb = registry.create("aligner", "orb")
    there = orb.align(q, win, grid, Candidate((row, col), 1.0))
    assert there.ok and math.hypot(there.pose.x - p.x, there.pose.y - p.y) < 1.0
    off = orb.align(q, win, grid, Candidate((row, col - 2), 1.0))
    assert not off.ok and off.confidence == 0.0 and "lies outside the block" in off.reason
    assert math.hypot(off.pose.x - p.x, off.pose.y - p.y) < 1.0


def test_joint_ncc_scores_are_clipped_to_minus_one_one():
    """NC03: the joint NCC is clipped to [-1, 1] (FFT round-off puts an exact match a hair above 1, which
    would outrank a true 1.0); a placement whose map variance is below the floor, or an empty mask, scores 0."""
    from bevclassic.ncc import normalise

    num = np.array([[2.0, -3.0, 0.5, 1.0]])
    out = normalise(num, np.array([1.0]), np.array([[1.0, 1.0, 1.0, 1e-9]]), np.array([10.0]), combine="joint",
                    min_var=1e-6)
    np.testing.assert_allclose(out, [[1.0, -1.0, 0.5, 0.0]])
    empty = normalise(num, np.array([1.0]), np.ones((1, 4)), np.array([0.0]), combine="joint", min_var=1e-6)
    np.testing.assert_array_equal(empty, np.zeros((1, 4)))


def test_a_feature_fit_with_fewer_than_min_inliers_is_declined(monkeypatch):
    """FEA08: RANSAC's transform is only an answer with at least ``min_inliers`` (6) inliers: the junction's true
    fit, with all but 4 of its inliers dropped, is declined saying so (its confidence is 0 either way)."""
    from bevclassic import registry
    from bevclassic.alignment import features
    from bevclassic.raster import render_query

    from conftest import junction_window

    real = features.ransac_fit

    def four(src, dst, **kw):
        t, inl = real(src, dst, **kw)
        keep = np.flatnonzero(inl)[:4]
        inl = np.zeros_like(inl)
        inl[keep] = True
        return t, inl

    monkeypatch.setattr(features, "ransac_fit", four)
    p, win, grid = junction_window()
    a = registry.create("aligner", "orb").align(render_query(win, p), win, grid, Candidate(grid.cell_of(p.xy), 1.0))
    assert not a.ok and a.inliers == 4 and a.confidence == 0.0
    assert "4 RANSAC inliers (< min_inliers 6)" in a.reason


def test_map_keypoints_are_detected_only_on_the_known_map(monkeypatch):
    """FEA10: the map canvas around a corner cell's block reaches 60 m past the window, where the map is
    unknown (filled with class means); the detector's mask there is 0, so the border between known and unknown
    gives no keypoints to match."""
    from bevclassic import registry
    from bevclassic.alignment import features
    from bevclassic.raster import render_query

    from conftest import junction_window

    masks = []
    real = features.FeatureAligner.detect

    def spy(self, image, mask):
        masks.append(np.asarray(mask).copy())
        return real(self, image, mask)

    monkeypatch.setattr(features.FeatureAligner, "detect", spy)
    p, win, grid = junction_window()
    registry.create("aligner", "orb").align(render_query(win, p), win, grid, Candidate((0, 0), 1.0))
    _, map_mask = masks
    # 0.5 m px: the 60 m margin west and north of cell (0, 0) is ~120 px of unknown map
    assert map_mask[:100, :].max() == 0 and map_mask[:, :100].max() == 0 and map_mask.max() > 0


def test_the_centre_variance_is_the_exact_one_at_the_centre_placement():
    """NC11: ``joint_ncc_centre_var`` takes the map variance at the search window's centre (row oh // 2, column
    ow // 2): there its score equals the exact joint NCC's, also on a canvas that is not square (31 x 51
    placements), where a row taken from the column index reads another patch."""
    from bevclassic.ncc import MapSpectrum, joint_ncc, joint_ncc_centre_var

    rng = np.random.default_rng(5)
    layers = (rng.random((2, 40, 60)) > 0.6).astype(np.float32)
    templates = (rng.random((1, 2, 10, 10)) > 0.5).astype(np.float32)
    masks = np.ones((1, 10, 10), np.float32)
    spec = MapSpectrum(layers, (10, 10))
    oh, ow = spec.out_shape
    assert (oh, ow) == (31, 51)
    exact = joint_ncc(spec, templates, masks)
    centre = joint_ncc_centre_var(spec, templates, masks, (oh // 2, ow // 2))
    assert centre[0, oh // 2, ow // 2] == pytest.approx(float(exact[0, oh // 2, ow // 2]), abs=1e-5)


def test_a_placement_is_scored_over_the_whole_query():
    """NC13: ``placement_ncc`` draws the window round the pose wide enough for the query at any heading (half
    its diagonal): a 40 m query on a 32 m wide road sees both road edges and scores 1 at its own pose; a canvas
    of a quarter diagonal (14 m) would hold only road, a constant map, and score 0."""
    from bevclassic.geometry import EgoFrame, Pose2D
    from bevclassic.ncc import placement_ncc
    from bevclassic.raster import render_query

    lay = np.zeros((1, 200, 200), bool)
    lay[0, 68:132, :] = True  # y 34..66: a road 32 m wide along x
    m = MapRaster(lay, ("a",), MapFrame((0.0, 0.0, 100.0, 100.0), 0.5))
    pose = Pose2D(50.0, 50.0, 0.0)
    q = render_query(m, pose, EgoFrame((80, 80), 0.5))
    assert placement_ncc(q, m, pose) == pytest.approx(1.0)
