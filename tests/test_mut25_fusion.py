"""Kill tests for the mut25 audit of fusion/evidence.py and lidar/accumulate.py: the evidence tables' checks,
the likelihood ratios from confusion counts by hand, and the fused log-odds of two pixels by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.fusion.evidence import (ClassEvidence, check_thresholds, context_name, fuse_evidence,
                                        likelihood_ratios)
from bevclassic.geometry import EgoFrame
from bevclassic.raster import BEVRaster

CLS = ("drivable_area", "walkway")
FRAME = EgoFrame((1, 2), 1.0)


def _raster(drivable, walkway, valid=(True, True)):
    return BEVRaster(np.array([[drivable], [walkway]], np.float32), CLS, FRAME, np.array([valid], bool))


def _sig(z):
    return 1.0 / (1.0 + math.exp(-z))


def test_a_table_entry_needs_a_non_negative_llr_plus_a_non_positive_llr_minus_within_30():
    with pytest.raises(ValueError, match="LLR- <= 0"):
        ClassEvidence(drivable_area=(1.0, 0.5))
    assert ClassEvidence(drivable_area=(30.0, -30.0)).get("drivable_area") == (30.0, -30.0)
    with pytest.raises(ValueError, match="within"):
        ClassEvidence(drivable_area=(30.5, -1.0))
    assert ClassEvidence(walkway=(2.0, -1.0)).scaled(0.5).get("walkway") == (1.0, -0.5)


def test_context_names():
    assert [context_name(c) for c in ({"night": True, "rain": True}, {"night": True}, {"rain": True}, None)] == \
        ["night_rain", "night", "rain", "day"]


def test_likelihood_ratios_by_hand():
    # tp 50 fn 0 fp 0 tn 100, Laplace-smoothed: TPR 51/52, FPR 1/102
    assert likelihood_ratios((50, 0, 0, 100)) == (round(math.log(51 / 52 * 102), 2),
                                                   round(math.log((1 / 52) / (101 / 102)), 2)) == (4.61, -3.94)
    assert likelihood_ratios((49, 0, 0, 100)) == (0.0, 0.0)    # under 50 true pixels: not measured
    assert likelihood_ratios((10, 45, 5, 100)) == (0.0, 0.0)   # said "present" only 15 times
    # a reading worse than chance (TPR 11/62, FPR 51/62) carries nothing either way: both clipped to 0
    assert likelihood_ratios((10, 50, 50, 10)) == (0.0, 0.0)


def test_thresholds_must_be_positive_and_a_cap_may_be_zero():
    with pytest.raises(ValueError, match="min_evidence"):
        check_thresholds(0.0, None, "")
    check_thresholds(0.5, 0.0, "cap")


def test_fused_log_odds_by_hand():
    tables = {"lidar": ClassEvidence(drivable_area=(2.0, -1.0))}
    out = fuse_evidence({"lidar": _raster([1.0, 0.0], [1.0, 1.0])}, tables, classes=CLS, min_evidence=1.0)
    # l = 2 where the lidar says road, -1 where it says not: both decided (|l| >= 1)
    assert out.valid.tolist() == [[True, True]]
    np.testing.assert_allclose(out.layer("drivable_area")[0], [_sig(2.0), _sig(-1.0)], rtol=1e-6)
    # the lidar's walkway carries no table entry: no evidence, 0
    assert out.layer("walkway").tolist() == [[0.0, 0.0]]


def test_quality_scales_a_reading_and_a_zero_quality_pixel_is_unobserved():
    tables = {"lidar": ClassEvidence(drivable_area=(2.0, -1.0)), "camera": ClassEvidence(walkway=(3.0, -1.0))}
    rasters = {"lidar": _raster([1.0, 0.0], [0.0, 0.0]), "camera": _raster([0.0, 0.0], [0.0, 1.0])}
    out = fuse_evidence(rasters, tables, classes=CLS, min_evidence=1.0, quality={"lidar": np.array([[3.0, 0.0]])})
    # quality clipped to 1 at the first pixel; at the second the lidar saw nothing, the camera's walkway decides
    np.testing.assert_allclose(out.layer("drivable_area")[0], [_sig(2.0), 0.0], rtol=1e-6)
    np.testing.assert_allclose(out.layer("walkway")[0], [_sig(-1.0), _sig(3.0)], rtol=1e-6)
    half = fuse_evidence({"lidar": _raster([1.0, 0.0], [0.0, 0.0])}, tables, classes=CLS, min_evidence=0.25,
                         quality={"lidar": np.array([[1.0, 0.5]])})
    np.testing.assert_allclose(half.layer("drivable_area")[0], [_sig(2.0), _sig(-0.5)], rtol=1e-6)


def test_a_cap_bounds_a_reading_either_way_on_the_capped_pixels():
    tables = {"lidar": ClassEvidence(drivable_area=(2.0, -1.0))}
    out = fuse_evidence({"lidar": _raster([1.0, 0.0], [0.0, 0.0])}, tables, classes=CLS, min_evidence=0.5,
                        capped=np.array([[True, True]]), caps={"lidar": {"drivable_area": 0.5}})
    np.testing.assert_allclose(out.layer("drivable_area")[0], [_sig(0.5), _sig(-0.5)], rtol=1e-6)


def test_quality_and_capped_of_another_shape_are_refused():
    tables = {"lidar": ClassEvidence(drivable_area=(2.0, -1.0))}
    r = {"lidar": _raster([1.0, 0.0], [0.0, 0.0])}
    with pytest.raises(ValueError, match="capped has shape"):
        fuse_evidence(r, tables, classes=CLS, capped=np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="quality of 'lidar' has shape"):
        fuse_evidence(r, tables, classes=CLS, quality={"lidar": np.ones((2, 2))})


# --- accumulation -----------------------------------------------------------------------------------------
def test_an_earlier_sweep_is_moved_by_its_relative_pose_and_keeps_its_index():
    from bevclassic.geometry import Pose2D
    from bevclassic.lidar.accumulate import accumulate, relative_matrix
    from bevclassic.lidar.io import PointCloud

    m = relative_matrix(Pose2D(10.0, 5.0, math.pi / 2))
    np.testing.assert_allclose(m @ [1.0, 0.0, 0.0, 1.0], [10.0, 6.0, 0.0, 1.0], atol=1e-12)
    with pytest.raises(ValueError, match="NaN or inf"):
        relative_matrix(np.full((4, 4), np.nan))
    now = PointCloud(np.array([[1.0, 0.0, 0.0]], np.float32))
    before = PointCloud(np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], np.float32))
    merged = accumulate([(now, Pose2D(0.0, 0.0, 0.0)), (before, Pose2D(-3.0, 0.0, 0.0))])
    np.testing.assert_allclose(merged.xyz, [[1, 0, 0], [-2, 0, 0], [-1, 0, 0]], atol=1e-6)
    assert merged.sweep.tolist() == [0, 1, 1]
    np.testing.assert_allclose(merged.origins, [[0, 0, 0], [-3, 0, 0]], atol=1e-6)


def test_a_sweep_without_a_relative_pose_is_placed_by_icp(monkeypatch):
    from bevclassic.geometry import Pose2D
    from bevclassic.lidar import icp
    from bevclassic.lidar.accumulate import accumulate
    from bevclassic.lidar.io import PointCloud

    def placed(items):
        return [(c, rel if rel is not None else Pose2D(-2.0, 0.0, 0.0)) for c, rel in items], []
    monkeypatch.setattr(icp, "place_sweeps", placed)
    cloud = PointCloud(np.array([[1.0, 0.0, 0.0]], np.float32))
    merged = accumulate([(cloud, Pose2D(0.0, 0.0, 0.0)), (cloud, None)])
    np.testing.assert_allclose(merged.xyz, [[1, 0, 0], [-1, 0, 0]], atol=1e-6)
