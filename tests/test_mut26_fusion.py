"""fuse_lidar_camera's wiring with a stub camera stage and a recorded fuse_evidence (mut26's audit): what the
camera is given (occupancy, road seed), what the fusion is given (canvas, caps, quality), the shadow raster."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.camera.ipm import CameraView, IPMResult, fine_frame
from bevclassic.fusion import lidar_camera as lc
from bevclassic.fusion.lidar_camera import FusionConfig, fuse_lidar_camera
from bevclassic.geometry import EgoFrame
from bevclassic.raster import CLASSES, BEVRaster
from bevclassic.segmentation.camera import CameraOutput

FRAME = EgoFrame((10, 10), 1.0)  # +-5 m, cells 1 m
A, B = (2.5, 2.5), (-2.5, -2.5)  # one raised return at A, two at B


def _points():
    xy = FRAME.pixel_centers_ego().reshape(-1, 2)
    ground = np.column_stack([xy, np.zeros(len(xy))])
    raised = [[A[0], A[1], 1.0], [B[0], B[1], 1.0], [B[0], B[1], 1.2]]
    return np.concatenate([ground, ground, raised])


def _lidar(frame=FRAME):
    layers = np.zeros((len(CLASSES),) + frame.shape, np.float32)
    layers[CLASSES.index("drivable_area"), :, : frame.shape[1] // 2] = 1.0  # the left half (ego +y) is road
    return BEVRaster(layers, CLASSES, frame, np.ones(frame.shape, bool))


def _cell(xy):
    return tuple(int(v) for v in FRAME.rowcol(np.array([xy]))[0])


def _ipm():
    fine = fine_frame(FRAME, 2)
    valid = np.ones(fine.shape, bool)
    view = CameraView(None, np.zeros(fine.shape + (3,), np.float32), valid, valid.astype(np.float32),
                      np.full(fine.shape, 5.0, np.float32))
    return IPMResult(fine, FRAME, np.full(fine.shape + (3,), 0.05, np.float32), valid, np.zeros(fine.shape, np.int8),
                     [view], np.ones(1))


class _Stage:
    """A camera stage that records its arguments; with an occupancy it leaves B's cell unobserved."""

    def __init__(self):
        self.calls = []

    def __call__(self, *, obstacle_height, obstacle_bottom, seed):
        self.calls.append(dict(obstacle_height=obstacle_height, obstacle_bottom=obstacle_bottom, seed=seed))
        valid = np.ones(FRAME.shape, bool)
        if obstacle_height is not None:
            valid &= ~(obstacle_height > 0)
        layers = np.zeros((len(CLASSES),) + FRAME.shape, np.float32)
        layers[0] = 0.7
        return CameraOutput(BEVRaster(layers, CLASSES, FRAME, valid), _ipm(), None,
                            [np.full((20, 20, 3), 90, np.uint8)])


@pytest.fixture
def recorded(monkeypatch):
    seen = {}

    def fake(rasters, tables, **kw):
        seen.update(rasters=rasters, tables=tables, **kw)
        return next(iter(rasters.values()))

    monkeypatch.setattr(lc, "fuse_evidence", fake)
    return seen


def test_camera_gets_the_lidar_occupancy_and_road_seed(recorded):
    stage = _Stage()
    out = fuse_lidar_camera(FRAME, context={"night": True}, lidar=_lidar(), points=_points(), camera=stage,
                            camera_range_m=35.0, config=FusionConfig(camera_quality=False))
    assert out.context == "night" and len(stage.calls) == 1
    call = stage.calls[0]
    h = call["obstacle_height"]
    assert h[_cell(B)] == pytest.approx(1.2) and h[_cell(A)] == 0.0  # one raised return is a stray echo
    assert np.count_nonzero(h) == 1
    seed = call["seed"]
    ground = out.occupancy.ground
    np.testing.assert_array_equal(seed[:, :5], ground[:, :5])
    assert not seed[:, 5:].any() and seed[:, :5].sum() >= 40
    # the camera's road is capped where the lidar observed the ground
    np.testing.assert_array_equal(recorded["capped"], np.ones(FRAME.shape, bool))
    assert recorded["caps"]["camera"] == {"drivable_area": 1.0}
    assert recorded["quality"] is None and out.camera_quality is None


def test_one_return_counts_with_occupancy_min_returns_1(recorded):
    stage = _Stage()
    fuse_lidar_camera(FRAME, context=None, lidar=_lidar(), points=_points(), camera=stage,
                      config=FusionConfig(camera_quality=False, occupancy_min_returns=1))
    assert stage.calls[0]["obstacle_height"][_cell(A)] == pytest.approx(1.0)


def test_no_occupancy_mask_and_no_cap(recorded):
    stage = _Stage()
    fuse_lidar_camera(FRAME, context=None, lidar=_lidar(), points=_points(), camera=stage,
                      config=FusionConfig(camera_quality=False, occupancy_mask=False, camera_road_cap=None))
    assert stage.calls[0]["obstacle_height"] is None and stage.calls[0]["obstacle_bottom"] is None
    assert stage.calls[0]["seed"] is not None
    assert recorded["capped"] is None


def test_camera_shadow_is_the_ground_the_mask_removed(recorded):
    stage = _Stage()
    out = fuse_lidar_camera(FRAME, context={"rain": True}, lidar=_lidar(), points=_points(), camera=stage,
                            camera_range_m=35.0, config=FusionConfig(camera_shadow=True))
    assert len(stage.calls) == 2 and stage.calls[1]["obstacle_height"] is None
    want = np.zeros(FRAME.shape, bool)
    want[_cell(B)] = True
    np.testing.assert_array_equal(out.camera_shadow.valid, want)
    assert out.camera_shadow.layers[0][_cell(B)] == pytest.approx(0.7) and out.camera_shadow.layers[0].sum() == \
        pytest.approx(0.7)
    assert set(recorded["quality"]) == {"camera", "camera_shadow"}
    assert out.camera_quality is not None and out.camera_quality.quality.shape == FRAME.shape


def test_lidar_on_another_canvas_is_resampled(recorded):
    fine = EgoFrame((20, 20), 0.5)
    out = fuse_lidar_camera(FRAME, context=None, lidar=_lidar(fine), points=_points())
    assert out.lidar.frame == FRAME and recorded["rasters"]["lidar"].frame == FRAME
    with pytest.raises(ValueError, match="needs the lidar.s points"):
        fuse_lidar_camera(FRAME, context=None, lidar=_lidar())
