"""Context-aware fusion: the weight table, validity, and fused IoU on a simulated sample."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.errors import ConfigError
from bevclassic.geometry import EgoFrame
from bevclassic.raster import CLASSES, BEVRaster, render_query
from bevclassic.registry import create
from bevclassic.segmentation.fusion import ClassWeights, SensorWeights, context_name, fuse_evidence
from bevclassic.stages import SensorInput

FRAME = EgoFrame((4, 4), 0.5)


def _raster(value: float, valid_cols) -> BEVRaster:
    layers = np.full((len(CLASSES), 4, 4), value, np.float32)
    valid = np.zeros((4, 4), bool)
    valid[:, valid_cols] = True
    return BEVRaster(layers, CLASSES, FRAME, valid)


def test_fuse_evidence_is_the_weighted_mean_over_observing_sensors():
    lidar = _raster(1.0, slice(0, 3))   # observes columns 0-2
    camera = _raster(0.0, slice(2, 4))  # observes columns 2-3
    w = SensorWeights(lidar=ClassWeights(divider=3.0), camera=ClassWeights(divider=1.0, walkway=0.0))
    out = fuse_evidence({"lidar": lidar, "camera": camera}, w)
    d = out.layer("divider")
    np.testing.assert_allclose(d[:, 0], 1.0)      # lidar only
    np.testing.assert_allclose(d[:, 2], 0.75)     # 3 * 1 + 1 * 0 over 3 + 1
    np.testing.assert_allclose(d[:, 3], 0.0)      # camera only
    np.testing.assert_allclose(out.layer("walkway")[:, 3], 0.0)  # camera has no walkway say
    assert out.valid.all()
    # a sensor with zero weight for every class observes nothing
    off = SensorWeights(lidar=ClassWeights(), camera=ClassWeights(*([0.0] * 6)))
    assert not fuse_evidence({"camera": camera}, off).valid.any()


def test_context_tables_and_overrides():
    assert [context_name(c) for c in ({}, {"night": True}, {"rain": True}, {"night": True, "rain": True})] == \
        ["day", "night", "rain", "night_rain"]
    seg = create("segmenter", "fusion", {"night": {"camera": {"divider": 0.9}}})
    assert seg.config.night.camera.divider == 0.9
    # the documented defaults: the camera is trusted less at night and for paint in rain,
    # lidar paint most at night (the camera is nearly blind), lidar geometry always
    d = create("segmenter", "fusion").config
    assert d.night.camera.divider < d.day.camera.divider
    assert d.night.camera.drivable_area < d.day.camera.drivable_area
    assert d.rain.camera.divider < d.day.camera.divider
    assert d.rain.lidar.divider <= d.day.lidar.divider < d.night.lidar.divider
    assert d.rain.lidar.drivable_area == d.day.lidar.drivable_area == d.night.lidar.drivable_area == 1.0
    # every camera road weight but night_rain's reaches min_support: the fused validity is the union
    assert min(getattr(d, c).camera.drivable_area for c in ("day", "night", "rain")) >= d.min_support
    with pytest.raises(ConfigError, match="dividr"):
        create("segmenter", "fusion", {"night": {"camera": {"dividr": 0.9}}})
    with pytest.raises(ConfigError, match="divider"):
        create("segmenter", "fusion", {"day": {"lidar": {"divider": -1.0}}})


@pytest.fixture(scope="module")
def simulated_sample(tmp_path_factory):
    from bevclassic.camera.simulate import nuscenes_rig, simulate_cameras, write_camera_files
    from bevclassic.lidar import simulate_sweep
    from bevclassic.synth import make_town, sample_drive_pose

    root = tmp_path_factory.mktemp("fusion")
    town = make_town(3, size_m=300.0)
    pose = sample_drive_pose(town, np.random.default_rng(2))
    rng = np.random.default_rng(0)
    cloud = simulate_sweep(town, pose, rng=rng)
    np.save(root / "lidar.npy", np.column_stack([cloud.xyz, cloud.intensity]).astype(np.float32))
    cams = write_camera_files(root, "s", simulate_cameras(town, pose, rng=rng, rig=nuscenes_rig(scale=0.3)))
    inputs = SensorInput(sensors={"lidar": "lidar.npy", "lidar_format": "npy", "cameras": cams},
                         context={"night": False, "rain": False}, root=root)
    return inputs, render_query(town.map, pose, EgoFrame.square(100.0, 0.5))


def _iou(b: BEVRaster, gt: BEVRaster, cls: str, region) -> float:
    p = (b.layer(cls) >= 0.5) & b.valid
    g = gt.layer(cls) >= 0.5
    return float((p & g & region).sum() / max(1, ((p | g) & region).sum()))


def test_fused_iou_on_simulated_sample(simulated_sample):
    inputs, gt = simulated_sample
    out = create("segmenter", "fusion").run(inputs)
    assert out.context == "day"
    region = out.bev.valid & gt.valid
    lidar = _iou(out.lidar, gt, "drivable_area", region)
    camera = _iou(out.camera.bev, gt, "drivable_area", region)
    fused = _iou(out.bev, gt, "drivable_area", region)
    # measured on this sample (2026-12-13 18:45): lidar 0.92, camera 0.81, fused 0.92
    assert fused > 0.7, (lidar, camera, fused)
    assert fused >= max(lidar, camera) - 0.06, (lidar, camera, fused)
    # walkway: lidar 0.47, camera (light ground beside the road) 0.65, fused 0.55
    walk = [_iou(b, gt, "walkway", region) for b in (out.lidar, out.camera.bev, out.bev)]
    assert walk[1] > 0.5, walk
    assert walk[2] >= walk[0] - 0.02, walk
    # the fused raster observes at least what each sensor observed
    assert np.all(out.bev.valid[out.lidar.valid]) and np.all(out.bev.valid[out.camera.bev.valid])
    # the lidar masked the IPM: fewer camera pixels than without occupancy
    nomask = create("segmenter", "fusion", {"occupancy_mask": False}).run(inputs)
    assert out.camera.ipm.valid.sum() < nomask.camera.ipm.valid.sum()


def test_camera_panels_for_bev_command(simulated_sample, tmp_path):
    from bevclassic.camera import bev_panels, camera_panels

    inputs, _ = simulated_sample
    out = create("segmenter", "fusion").run(inputs)
    pics = camera_panels(out.camera, lidar=out.lidar, fused=out.bev, size=200)
    names = [c["name"] for c in inputs.sensors["cameras"]]
    assert set(f"ipm_{n}" for n in names) <= set(pics)
    for key in ("ipm_blend", "tophat", "camera_bev", "lidar_bev", "fused_bev", "side_by_side"):
        assert pics[key].dtype == np.uint8 and pics[key].shape[2] == 3, key
    assert pics["side_by_side"].shape[1] == 4 * (200 + 4)  # blend | camera | lidar | fused
    files = bev_panels(inputs, tmp_path, args=None)
    assert {p.name for p in files} == {f"camera_{k}.png" for k in pics}
    assert all(p.is_file() for p in files)


def test_min_support_keeps_a_distrusted_sensor_from_deciding_alone():
    lidar = _raster(1.0, slice(0, 2))
    camera = _raster(0.0, slice(1, 4))
    w = SensorWeights(lidar=ClassWeights(), camera=ClassWeights(*([0.2] * 6)))
    out = fuse_evidence({"lidar": lidar, "camera": camera}, w, min_support=0.3)
    assert out.valid[:, :2].all() and not out.valid[:, 2:].any()
    np.testing.assert_allclose(out.layer("divider")[:, 1], 1.0 / 1.2)
