"""Camera IPM geometry, shadows, marking segmentation and the simulated-camera round trip."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.camera.ipm import (IPMConfig, fine_frame, ground_homography, ipm_mosaic, shadow_mask,
                                   warp_camera)
from bevclassic.camera.rig import Camera, cameras_from_sensors, nuscenes_rig
from bevclassic.camera.segment import SegmentConfig, classify_markings, segment_markings, segment_mosaic
from bevclassic.camera.simulate import nuscenes_rig as sim_rig
from bevclassic.errors import ConfigError, InputError
from bevclassic.geometry import EgoFrame
from bevclassic.registry import create
from conftest import real_data

FRAME = EgoFrame.square(100.0, 0.5)


def _ground_points(cam: Camera, dists=(8.0, 15.0, 25.0), offsets_deg=(-15.0, 0.0, 12.0)) -> np.ndarray:
    """Ego ground points in front of ``cam`` along bearings around its optical axis."""
    c = cam.position
    pts = []
    for d in dists:
        for o in offsets_deg:
            a = cam.yaw + math.radians(o)
            pts.append([c[0] + d * math.cos(a), c[1] + d * math.sin(a), 0.0])
    return np.array(pts)


def _check_rig(cams):
    for cam in cams:
        H = ground_homography(cam, FRAME)
        pts = _ground_points(cam)
        uv_img, depth = cam.project(pts)
        assert np.all(depth > 0)
        inside = cam.in_image(uv_img, depth)
        assert inside.sum() >= 6, cam.name
        # image pixel -> BEV pixel through the inverse homography lands in the point's cell
        p = np.column_stack([uv_img, np.ones(len(pts))]) @ np.linalg.inv(H).T
        uv_bev = p[:, :2] / p[:, 2:]
        rc = np.stack([np.floor(uv_bev[:, 1]), np.floor(uv_bev[:, 0])], -1).astype(int)
        np.testing.assert_array_equal(rc[inside], FRAME.rowcol(pts[inside, :2]), err_msg=cam.name)


def _check_warp(cam: Camera):
    """A bright dot in the image appears at the ground point's cell of the warped BEV."""
    fine = fine_frame(FRAME, 4)
    pt = _ground_points(cam, dists=(12.0,), offsets_deg=(5.0,))[0]
    uv, _ = cam.project(pt[None])
    w, h = cam.size
    img = np.zeros((h, w, 3), np.uint8)
    u, v = np.round(uv[0]).astype(int)
    # a short horizontal bar: wide enough to cover several BEV pixels across the ray,
    # three rows tall so perspective does not bias its centroid along the ray
    img[v - 1:v + 2, u - 15:u + 16] = 255
    view = warp_camera(img, cam, fine, config=IPMConfig(max_range_m=40.0))
    lum = view.rgb.mean(-1)
    assert lum.max() > 0.5, cam.name
    # centroid of the dot's footprint (it stretches along the viewing ray with distance)
    rr, cc = np.nonzero(lum > 0.25)
    wts = lum[rr, cc]
    centre = np.array([np.average(cc + 0.5, weights=wts), np.average(rr + 0.5, weights=wts)])
    expect = fine.to_pixel(pt[:2])
    assert np.linalg.norm(centre - expect) * fine.resolution < 0.2, (cam.name, centre, expect)


def test_ipm_geometry_synthetic_rig():
    cams = sim_rig(scale=0.4)
    assert len(cams) == 6
    _check_rig(cams)
    for cam in cams:
        _check_warp(cam)


def test_ipm_geometry_real_nuscenes_calibration():
    calib = real_data("nuscenes-onenorth-0061", "sample", "calib_pose.json")
    rig = nuscenes_rig(calib)
    cams = list(rig["cameras"].values())
    _check_rig(cams)
    _check_warp(rig["cameras"]["CAM_FRONT"])
    # the front camera looks forward, the back one backward (a swapped axis would flip these)
    assert abs(rig["cameras"]["CAM_FRONT"].yaw) < math.radians(5)
    assert abs(abs(rig["cameras"]["CAM_BACK"].yaw) - math.pi) < math.radians(5)


def test_masks_behind_camera_and_beyond_range():
    cam = sim_rig(scale=0.2)[0]  # CAM_FRONT
    img = np.full((cam.size[1], cam.size[0], 3), 128, np.uint8)
    view = warp_camera(img, cam, FRAME, config=IPMConfig(max_range_m=20.0))
    xy = FRAME.pixel_centers_ego()
    assert not np.any(view.valid & (xy[..., 0] < cam.position[0]))  # behind the camera
    assert not np.any(view.valid & (np.hypot(xy[..., 0] - cam.position[0], xy[..., 1]) > 20.0))
    assert view.valid[FRAME.rowcol(np.array([[10.0, 0.0]]))[0][0], 100]


def test_shadow_of_an_obstacle():
    cam = sim_rig(scale=0.2)[0]
    heights = np.zeros(FRAME.shape, np.float32)
    rc = FRAME.rowcol(np.array([[10.0, 0.0]]))[0]
    heights[rc[0] - 2:rc[0] + 1, rc[1] - 2:rc[1] + 3] = 1.5  # a car 10 m ahead
    sh = shadow_mask(cam, FRAME, heights)
    at = lambda x, y: sh[tuple(FRAME.rowcol(np.array([[x, y]]))[0])]  # noqa: E731
    assert at(15.0, 0.0) and at(25.0, 0.0)      # behind the car: hidden
    assert not at(7.0, 0.0)                     # in front of it: seen
    assert not at(15.0, 6.0)                    # beside the shadow: seen
    # a tree crown (bottom 2 m above ground) hides no ground
    bottoms = np.where(heights > 0, 2.0, 0.0).astype(np.float32)
    heights2 = np.where(heights > 0, 4.0, 0.0).astype(np.float32)
    assert not shadow_mask(cam, FRAME, heights2, bottoms=bottoms).any()


def _road_scene(gain: float = 1.0, noise: float = 0.02, seed: int = 0):
    """A fine BEV canvas of asphalt with a solid divider, a stop bar and a zebra crossing."""
    fine = fine_frame(FRAME, 4)
    rng = np.random.default_rng(seed)
    h, w = fine.shape
    rgb = np.full((h, w, 3), 0.32, np.float32) + rng.normal(0, noise, (h, w, 1)).astype(np.float32)
    xy = fine.pixel_centers_ego()
    x, y = xy[..., 0], xy[..., 1]
    truth = {}
    truth["divider"] = (np.abs(y - 1.8) <= 0.08) & (x > -25) & (x < 25)
    truth["stop_line"] = (np.abs(x - 18.0) <= 0.25) & (y > -3.5) & (y < 1.5)
    stripes = np.zeros_like(truth["divider"])
    for k in range(6):
        yc = -6.0 + 1.2 * k
        stripes |= (np.abs(y - yc) <= 0.25) & (x > -16) & (x < -13)
    truth["ped_crossing"] = stripes
    paint = truth["divider"] | truth["stop_line"] | stripes
    rgb[paint] = 0.85
    valid = np.hypot(x, y) < 30.0
    return fine, np.clip(rgb * gain, 0, 1), valid, truth


@pytest.mark.parametrize("gain", [1.0, 0.45])  # 0.45: an under-exposed image
def test_marking_segmentation_on_synthetic_bev(gain):
    fine, rgb, valid, truth = _road_scene(gain=gain)
    marking, tophat, thr = segment_markings(rgb, valid, fine.resolution)
    paint = truth["divider"] | truth["stop_line"] | truth["ped_crossing"]
    recall = (marking & paint).sum() / paint.sum()
    precision = (marking & paint).sum() / max(1, marking.sum())
    assert recall > 0.8 and precision > 0.9, (recall, precision, thr)
    masks = classify_markings(marking, fine)
    for c in ("divider", "stop_line"):
        got = masks[c] & truth[c]
        assert got.sum() / truth[c].sum() > 0.8, c
        assert (masks[c] & ~truth[c]).sum() / max(1, masks[c].sum()) < 0.1, c
    # the crossing is the stripes' hull: it covers the stripes and the gaps between them
    assert (masks["ped_crossing"] & truth["ped_crossing"]).sum() / truth["ped_crossing"].sum() > 0.9
    assert not np.any(masks["divider"] & truth["ped_crossing"])


def test_flat_noise_has_no_markings():
    fine, rgb, valid, _ = _road_scene(noise=0.04)
    flat = np.full_like(rgb, 0.32) + np.random.default_rng(1).normal(0, 0.04, rgb.shape[:2] + (1,))
    marking, _, _ = segment_markings(np.clip(flat, 0, 1).astype(np.float32), valid, fine.resolution)
    assert marking.sum() / valid.sum() < 0.002


def test_simulated_cameras_round_trip(tmp_path):
    from bevclassic.camera.simulate import simulate_cameras, write_camera_files
    from bevclassic.synth import make_town, sample_drive_pose

    town = make_town(4, size_m=300.0)
    pose = sample_drive_pose(town, np.random.default_rng(0))
    shots = simulate_cameras(town, pose, rng=np.random.default_rng(0),
                             rig=[c.scaled(0.5) for c in sim_rig(scale=0.4)])
    entries = write_camera_files(tmp_path, "s0", shots)
    assert [e["name"] for e in entries] == [s.name for s in shots]
    pairs = cameras_from_sensors({"cameras": entries}, tmp_path)
    for (cam, img), shot in zip(pairs, shots):
        np.testing.assert_allclose(cam.K, shot.K)
        np.testing.assert_allclose(cam.T_ego_cam, shot.T_ego_cam)
        assert img.shape == shot.image.shape
    # the IPM of the simulated road is road-coloured where the map says road
    ipm = ipm_mosaic([i for _, i in pairs], [c for c, _ in pairs], FRAME, config=IPMConfig(fine_factor=2))
    seg = segment_mosaic(ipm, config=SegmentConfig())
    bev = seg.to_bev(FRAME)
    from bevclassic.raster import render_query

    gt = render_query(town.map, pose, FRAME)
    p, g, v = bev.layer("drivable_area") >= 0.5, gt.layer("drivable_area") > 0.5, bev.valid
    assert (p & g & v).sum() / ((p | g) & v).sum() > 0.35


def test_camera_segmenter_errors(tmp_path):
    seg = create("segmenter", "camera", {"ipm": {"max_range_m": 30.0}})
    assert seg.config.ipm.max_range_m == 30.0
    with pytest.raises(ConfigError, match="max_rang"):
        create("segmenter", "camera", {"ipm": {"max_rang_m": 30.0}})
    from bevclassic.stages import SensorInput

    with pytest.raises(InputError, match="sensors.cameras"):
        seg.segment(SensorInput(sensors={}, context={}))
    bad = {"cameras": [{"name": "CAM_FRONT", "image": "missing.jpg", "K": np.eye(3).tolist(),
                        "T_ego_cam": np.eye(4).tolist()}]}
    with pytest.raises(InputError, match=r"sensors.cameras\[0\].image"):
        seg.segment(SensorInput(sensors=bad, context={}, root=tmp_path))
    bad["cameras"][0].pop("K")
    with pytest.raises(InputError, match=r"sensors.cameras\[0\].K"):
        seg.segment(SensorInput(sensors=bad, context={}, root=tmp_path))


def test_occupancy_ignores_single_floating_returns():
    from bevclassic.camera.occupancy import ground_occupancy

    at = lambda occ, x, y: occ[tuple(FRAME.rowcol(np.array([[x, y]]))[0])]  # noqa: E731
    ground = np.array([[x, y, 0.0] for x in (6.1, 10.1, 20.1) for y in (0.1, 3.1)])
    drop = np.array([[6.1, 0.1, 0.9]])                     # one raindrop echo over the road
    car = np.array([[10.1, 3.1, 0.6], [10.2, 3.2, 1.4]])  # two returns from a car's side
    occ = ground_occupancy(np.vstack([ground, drop, car]), FRAME)
    assert not at(occ.occupied, 6.1, 0.1) and at(occ.ground, 6.1, 0.1)  # still flat road below it
    assert at(occ.occupied, 10.1, 3.1)
    assert at(occ.obstacle_height, 10.1, 3.1) == pytest.approx(1.4)
    assert at(occ.obstacle_bottom, 10.1, 3.1) == pytest.approx(0.6)
    assert at(occ.ground, 20.1, 0.1)
    # with min_obstacle_returns=1 the single echo occupies its cell (the old behaviour)
    assert at(ground_occupancy(np.vstack([ground, drop]), FRAME, min_obstacle_returns=1).occupied, 6.1, 0.1)


def test_walkway_is_light_achromatic_ground_beside_the_road():
    from bevclassic.camera.segment import segment_walkway

    fine = fine_frame(FRAME, 2)
    rng = np.random.default_rng(0)
    xy = fine.pixel_centers_ego()
    y = xy[..., 1]
    h, w = fine.shape
    rgb = np.empty((h, w, 3), np.float32)
    rgb[:] = (0.30, 0.40, 0.20)                              # grass beyond y = +-10 m
    road = np.abs(y) <= 5.0
    walk = (np.abs(y) > 5.0) & (np.abs(y) <= 8.0)
    rgb[road] = (0.33, 0.33, 0.34)                           # asphalt
    rgb[walk] = (0.62, 0.60, 0.56)                           # concrete sidewalk
    far = (y > 14.0) & (y <= 17.0)                           # a light plaza far from the road
    rgb[far] = (0.62, 0.60, 0.56)
    rgb = np.clip(rgb + rng.normal(0, 0.01, rgb.shape), 0, 1).astype(np.float32)
    valid = np.hypot(xy[..., 0], y) < 30.0
    found = segment_walkway(rgb, valid, fine, road=road & valid)
    truth = walk & valid
    assert (found & truth).sum() / truth.sum() > 0.85
    assert not np.any(found & road)
    grass = (np.abs(y) > 8.5) & ~far & valid
    assert (found & grass).sum() < 0.01 * grass.sum()
    assert not np.any(found & far)  # not beside the road: not a sidewalk


def test_ipm_rays_from_a_camera_are_not_dividers():
    fine = fine_frame(FRAME, 4)
    xy = fine.pixel_centers_ego()
    x, y = xy[..., 0], xy[..., 1]
    cam = np.array([[1.5, -0.5]])  # foot point of a camera
    bearing = math.radians(-50.0)
    along = (x - cam[0, 0]) * math.cos(bearing) + (y - cam[0, 1]) * math.sin(bearing)
    across = -(x - cam[0, 0]) * math.sin(bearing) + (y - cam[0, 1]) * math.cos(bearing)
    ray = (np.abs(across) <= 0.08) & (along > 6.0) & (along < 14.0)     # a glare streak
    lane = (np.abs(y - 1.8) <= 0.08) & (x > 4.0) & (x < 16.0)            # the lane line beside the car
    masks = classify_markings(ray | lane, fine, camera_xy=cam)
    assert (masks["divider"] & lane).sum() > 0.9 * lane.sum()
    assert not np.any(masks["divider"] & ray)
    # without the camera positions both are dividers
    assert (classify_markings(ray | lane, fine)["divider"] & ray).sum() > 0.9 * ray.sum()
    # ... but a line along the heading through a camera's foot (the line the car straddles) stays
    centre = (np.abs(y - cam[0, 1]) <= 0.08) & (x > 4.0) & (x < 16.0)
    assert (classify_markings(centre, fine, camera_xy=cam)["divider"] & centre).sum() > 0.9 * centre.sum()
