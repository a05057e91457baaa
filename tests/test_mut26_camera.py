"""Camera IPM, rig, lidar occupancy and per-pixel quality against values known by hand (mut26's audit).

Every camera here is built from its own axes (OpenCV: x right, y down, z forward) so the expected
projections, distances, shadows and weights follow from the geometry, not from the code under test.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.camera import ipm as ipm_mod
from bevclassic.camera.ipm import (CameraView, IPMConfig, IPMResult, block_reduce, ego_box_mask, fine_frame,
                                   ground_homography, ipm_mosaic, shadow_mask, warp_camera)
from bevclassic.camera.occupancy import ground_occupancy
from bevclassic.camera.quality import QualityConfig, camera_quality, noise_sigma
from bevclassic.camera.rig import Camera, _image_header, mounting_problem, principal_point_problem
from bevclassic.geometry import EgoFrame

F, W, H = 100.0, 160, 90


def _T(position, yaw_deg=0.0, pitch_deg=0.0):
    """Camera -> ego for a camera at ``position`` looking along ``yaw`` (left +), pitched down by ``pitch``."""
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    z = np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), -math.sin(p)])  # optical axis
    x = np.array([math.sin(y), -math.cos(y), 0.0])  # image right
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, position
    return T


def _cam(position=(0.0, 0.0, 1.5), yaw=0.0, pitch=10.0, size=(W, H), cx=None, cy=None):
    K = np.array([[F, 0, size[0] / 2 if cx is None else cx], [0, F, size[1] / 2 if cy is None else cy], [0, 0, 1]])
    return Camera("c", K, _T(position, yaw, pitch), size)


def _grey(v=128, size=(W, H)):
    return np.full((size[1], size[0], 3), v, np.uint8)


# ---------------------------------------------------------------- rig


def test_camera_axis_yaw_and_projection_by_hand():
    cam = _cam((1.0, 2.0, 1.5), yaw=90.0, pitch=0.0)  # looking left along ego +y
    np.testing.assert_allclose(cam.axis, [0.0, 1.0, 0.0], atol=1e-12)
    assert cam.yaw == pytest.approx(math.pi / 2)
    cam30 = _cam(yaw=30.0, pitch=0.0)
    assert cam30.yaw == pytest.approx(math.radians(30.0))
    # 10 m along the axis: the principal point; 1 m to the camera's right (ego +x when looking left): u + f / 10
    pts = np.array([[1.0, 12.0, 1.5], [2.0, 12.0, 1.5], [1.0, 12.0, 0.5]])
    uv, depth = cam.project(pts)
    np.testing.assert_allclose(depth, [10.0, 10.0, 10.0])
    np.testing.assert_allclose(uv, [[80.0, 45.0], [90.0, 45.0], [80.0, 55.0]])


def test_in_image_edges_of_a_non_square_image():
    cam = _cam(size=(100, 50), cx=50, cy=25)
    uv = np.array([[99.5, 0.0], [99.6, 0.0], [0.0, 49.5], [0.0, 49.6], [-0.5, -0.5], [-0.6, 0.0], [60.0, 60.0]])
    np.testing.assert_array_equal(cam.in_image(uv, np.ones(len(uv))), [1, 0, 1, 0, 1, 0, 0])
    np.testing.assert_array_equal(cam.in_image(uv[:1], np.ones(1), border_px=1.0), [0])


def test_scaled_camera_maps_pixel_centres():
    cam = _cam(pitch=5.0)
    half = cam.scaled(0.5)
    assert half.size == (80, 45)
    pts = np.array([[8.0, 1.0, 0.0], [15.0, -2.0, 0.0]])
    uv, _ = cam.project(pts)
    uv2, _ = half.project(pts)
    np.testing.assert_allclose(uv2 + 0.5, 0.5 * (uv + 0.5))


def test_principal_point_checks():
    with pytest.raises(ValueError, match="middle"):
        _cam(size=(1000, 500), cx=200.0, cy=250.0)  # 0.2 of the width
    with pytest.raises(ValueError, match="outside"):
        _cam(size=(1000, 500), cx=500.0, cy=600.0)  # below the image, though < width
    assert principal_point_problem(_cam(size=(1000, 500), cx=600.0, cy=250.0)) is None  # exactly 10 %
    msg = principal_point_problem(_cam(size=(1000, 500), cx=700.0, cy=250.0))
    assert "200 px right" in msg
    assert "200 px left" in principal_point_problem(_cam(size=(1000, 500), cx=300.0, cy=250.0))


def test_mounting_problems_at_their_thresholds():
    assert mounting_problem(_T((0, 0, 1.5), 0.0, 5.0)) is None
    up = _T((0, 0, 1.5), 0.0, 5.0)
    up[:3, 1] *= -1  # image down axis pointing up (z component ~0.996)
    up[:3, 0] *= -1
    assert "points up" in mounting_problem(up)
    tilted = _T((0, 0, 1.5), 0.0, 0.0)
    c, s = math.cos(math.radians(135.0)), math.sin(math.radians(135.0))  # roll the camera by 135 deg
    tilted[:3, :3] = tilted[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert 0.5 < tilted[2, 1] < 0.95
    assert "points up" in mounting_problem(tilted)
    sky = _T((0, 0, 1.5), 0.0, -72.0)  # axis 72 deg above the horizon: z component 0.951
    assert "above the horizon" in mounting_problem(sky)
    assert "below the ground" in mounting_problem(_T((0, 0, 0.0), 0.0, 5.0))


def _jpeg_with_orientation(w, h, orientation):
    tiff = (b"II*\x00" + (8).to_bytes(4, "little") + (1).to_bytes(2, "little")
            + (0x0112).to_bytes(2, "little") + (3).to_bytes(2, "little") + (1).to_bytes(4, "little")
            + orientation.to_bytes(2, "little") + b"\x00\x00" + b"\x00" * 4)
    app1 = b"Exif\x00\x00" + tiff
    sof = b"\x08" + h.to_bytes(2, "big") + w.to_bytes(2, "big") + b"\x03" + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01"
    return (b"\xff\xd8" + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1
            + b"\xff\xc0" + (len(sof) + 2).to_bytes(2, "big") + sof + b"\xff\xd9")


def test_jpeg_header_size_and_exif_orientation(tmp_path):
    p = tmp_path / "a.jpg"
    p.write_bytes(_jpeg_with_orientation(640, 360, 6))
    assert _image_header(p) == ((640, 360), 6)
    p.write_bytes(_jpeg_with_orientation(640, 360, 1))
    assert _image_header(p) == ((640, 360), 1)


# ---------------------------------------------------------------- IPM geometry


def test_fine_frame_and_block_reduce():
    f = fine_frame(EgoFrame((10, 6), 0.5), 4)
    assert f.shape == (40, 24) and f.resolution == pytest.approx(0.125)
    a = np.arange(16, dtype=float).reshape(4, 4)
    np.testing.assert_array_equal(block_reduce(a, 2, "max"), [[5, 7], [13, 15]])
    np.testing.assert_allclose(block_reduce(a, 2), [[2.5, 4.5], [10.5, 12.5]])


def test_ground_homography_on_a_raised_plane():
    frame = EgoFrame((80, 60), 0.5)
    cam = _cam((0.5, -0.3, 1.6), yaw=30.0, pitch=12.0)
    pts = np.array([[6.0, 4.0], [12.0, 6.5], [9.0, 2.0], [15.0, 10.0]])
    for gz in (0.0, 0.4):
        Hm = ground_homography(cam, frame, ground_z=gz)
        uv_bev = frame.to_pixel(pts)
        p = np.column_stack([uv_bev, np.ones(len(pts))]) @ Hm.T
        uv_img, _ = cam.project(np.column_stack([pts, np.full(len(pts), gz)]))
        np.testing.assert_allclose(p[:, :2] / p[:, 2:], uv_img, atol=1e-6)


def test_ego_box_mask_of_an_asymmetric_box():
    frame = EgoFrame((20, 20), 0.5)
    m = ego_box_mask(frame, (-1.0, -0.5, 3.0, 2.0))
    xy = frame.pixel_centers_ego()
    assert m.sum() == 8 * 5  # x centres -0.75..2.75, y centres -0.25..1.75
    assert xy[m][:, 1].min() == pytest.approx(-0.25) and xy[m][:, 0].min() == pytest.approx(-0.75)


def _ground_xy(frame):
    return frame.pixel_centers_ego()


def test_warp_validity_depression_range_and_depth():
    frame = EgoFrame((120, 120), 0.5)
    cam = _cam(pitch=8.0)
    xy = _ground_xy(frame)
    # ground 1 m up: the camera is 0.5 m above it, and 2 deg of depression reach 0.5 / tan(2 deg) = 14.3 m
    v = warp_camera(_grey(), cam, frame, config=IPMConfig(ground_z_m=1.0, max_range_m=30.0, min_depth_m=0.1))
    d = np.hypot(xy[..., 0], xy[..., 1])
    assert v.valid.any() and d[v.valid].max() <= 0.5 / math.tan(math.radians(2.0))
    assert d[v.valid].max() > 13.0
    # ground 0: the range cuts at 12 m (the depression alone would reach 43 m)
    v = warp_camera(_grey(), cam, frame, config=IPMConfig(max_range_m=12.0, min_depth_m=0.1))
    assert 11.5 < d[v.valid].max() <= 12.0
    # depth along the optical axis above 6 m only
    v = warp_camera(_grey(), cam, frame, config=IPMConfig(max_range_m=29.0, min_depth_m=6.0))
    _, depth = cam.project(np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], -1))
    assert depth[v.valid].min() > 6.0 and depth[v.valid].min() < 6.5
    # same canvas, another depression limit: not the cached geometry of the first (10 deg: 1.5 / tan = 8.5 m)
    a = warp_camera(_grey(), cam, frame, config=IPMConfig(max_range_m=29.0, min_depression_deg=2.0))
    b = warp_camera(_grey(), cam, frame, config=IPMConfig(max_range_m=29.0, min_depression_deg=10.0))
    assert d[a.valid].max() > 20.0 and d[b.valid].max() <= 1.5 / math.tan(math.radians(10.0))


def test_warp_weights_by_hand_and_mask():
    frame = EgoFrame((120, 120), 0.5)
    cam = _cam(pitch=8.0)
    cfg = IPMConfig(max_range_m=29.0, feather_px=10.0)
    v = warp_camera(_grey(), cam, frame, config=cfg)
    xy = _ground_xy(frame)
    pts = np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], -1)
    ray = pts - cam.position
    cos = np.clip(ray @ cam.axis / np.linalg.norm(ray, axis=-1), 0, 1)
    d = np.hypot(xy[..., 0], xy[..., 1])
    full = cos ** 2 / np.maximum(d, 1.0) ** 2
    uv, _ = cam.project(pts)
    inner = v.valid & (uv[..., 0] > 15) & (uv[..., 0] < W - 15) & (uv[..., 1] > 15) & (uv[..., 1] < H - 15)
    assert inner.sum() > 50
    np.testing.assert_allclose(v.weight[inner], full[inner], rtol=1e-5)
    assert np.all(v.weight[v.valid] <= full[v.valid] * (1 + 1e-5))
    near_edge = v.valid & (uv[..., 0] < 3)
    assert near_edge.any() and np.all(v.weight[near_edge] < 0.5 * full[near_edge])
    np.testing.assert_allclose(v.distance, d, atol=1e-5)
    mask = xy[..., 1] > 0
    vm = warp_camera(_grey(), cam, frame, config=cfg, mask=mask)
    np.testing.assert_array_equal(vm.valid, v.valid & ~mask)
    assert np.all(vm.rgb[mask] == 0)


def test_luminance_at_the_threshold_is_observed():
    frame = EgoFrame((120, 120), 0.5)
    cam = _cam(pitch=8.0)
    base = warp_camera(_grey(128), cam, frame, config=IPMConfig(max_range_m=29.0, min_luminance=0.0))
    lum = float(np.float32(128) / np.float32(255))  # the grey image's luminance, blurred or not
    at = warp_camera(_grey(128), cam, frame, config=IPMConfig(max_range_m=29.0, min_luminance=lum))
    assert base.valid.sum() > 100
    np.testing.assert_array_equal(at.valid, base.valid)
    above = warp_camera(_grey(128), cam, frame, config=IPMConfig(max_range_m=29.0, min_luminance=lum + 1e-6))
    assert not above.valid.any()


def test_geometry_cache_stays_bounded():
    frame = EgoFrame((8, 8), 0.5)
    cam = _cam()
    for k in range(ipm_mod._GEOMETRY_CACHE_SIZE + 3):
        warp_camera(_grey(), cam, frame, config=IPMConfig(feather_px=1.0 + k))
    assert len(ipm_mod._GEOMETRY_CACHE) <= ipm_mod._GEOMETRY_CACHE_SIZE


def test_shadow_step_limit():
    IPMConfig(max_range_m=35.0, shadow_step_m=0.01)  # 3500 steps: allowed
    with pytest.raises(ValueError, match="steps"):
        IPMConfig(max_range_m=35.0, shadow_step_m=0.005)


# ---------------------------------------------------------------- shadows


def _column(frame, x):
    """(row, col) of the pixel centred at ego (x, 0.25)."""
    r, c = frame.rowcol(np.array([[x, 0.25]]))[0]
    return int(r), int(c)


def test_shadow_behind_a_low_wall_by_hand():
    frame = EgoFrame((80, 80), 0.5)  # +-20 m
    cam = _cam()  # at (0, 0, 1.5)
    xy = frame.pixel_centers_ego()
    wall = (xy[..., 0] > 10) & (xy[..., 0] < 11) & (np.abs(xy[..., 1]) < 2)
    heights = np.where(wall, 0.5, 0.0)
    sh = shadow_mask(cam, frame, heights, config=IPMConfig(shadow_step_m=0.1))
    # ground at distance D is hidden when 1.5 (1 - s / D) < 0.5 somewhere in the wall (s < 11): D < 16.5
    assert sh[_column(frame, 14.25)] and sh[_column(frame, 16.25)]
    assert not sh[_column(frame, 17.25)] and not sh[_column(frame, 9.75)]
    assert not sh[_column(frame, 10.25)]  # the wall's first row is seen
    # an awning 0.4-1.0 m: rays lower than 0.4 m pass under it (D < 11 / 0.733 = 15)
    sh = shadow_mask(cam, frame, np.where(wall, 1.0, 0.0), bottoms=np.where(wall, 0.4, 0.0),
                     config=IPMConfig(shadow_step_m=0.1))
    assert not sh[_column(frame, 12.25)] and sh[_column(frame, 18.25)]


def test_shadow_top_exactly_at_the_ray_is_not_hit():
    frame = EgoFrame((80, 80), 0.5)
    cam = _cam((-0.25, 0.25, 1.5))
    xy = frame.pixel_centers_ego()
    cell = (np.abs(xy[..., 0] - 9.75) < 0.1) & (np.abs(xy[..., 1] - 0.25) < 0.1)
    # the ray to the ground 20 m away is at 1.5 (1 - 10 / 20) = 0.75 m where it crosses the cell (step s = 10)
    sh = shadow_mask(cam, frame, np.where(cell, 0.75, 0.0), config=IPMConfig(shadow_step_m=0.5))
    assert not sh[_column(frame, 19.75)]
    sh = shadow_mask(cam, frame, np.where(cell, 0.76, 0.0), config=IPMConfig(shadow_step_m=0.5))
    assert sh[_column(frame, 19.75)]


# ---------------------------------------------------------------- mosaic


def _mosaic(**kw):
    frame = EgoFrame((80, 80), 0.5)
    cfg = kw.pop("config", IPMConfig(fine_factor=1, max_range_m=25.0, occupied_dilate_px=0))
    return frame, ipm_mosaic([_grey()], [_cam(pitch=5.0)], frame, config=cfg, **kw)


def test_mosaic_occluder_height_and_ego_body():
    frame = EgoFrame((80, 80), 0.5)
    xy = frame.pixel_centers_ego()
    wall = (xy[..., 0] > 10) & (xy[..., 0] < 11) & (np.abs(xy[..., 1]) < 2)
    cfg = IPMConfig(fine_factor=1, max_range_m=25.0, occupied_dilate_px=0, occluder_height_m=0.5,
                    ego_height_m=0.9)
    _, res = _mosaic(occupied=wall, config=cfg)
    # a 0.5 m occluder hides D < 16.5 behind it; 0.9 m would hide up to 27.5
    assert not res.valid[_column(frame, 14.25)] and res.valid[_column(frame, 18.25)]
    assert res.masked[wall].all() and not res.valid[wall].any()
    # the ego body (0.9 m up to x = 3.6) hides D < 3.5 * 2.5 = 8.75; a 1.4 m return inside it hides far more
    cfg0 = IPMConfig(fine_factor=1, max_range_m=25.0, occupied_dilate_px=0)
    _, res = _mosaic(config=cfg0)
    assert res.valid[_column(frame, 12.25)] and not res.valid[_column(frame, 7.75)]
    tall = (np.abs(xy[..., 0] - 3.25) < 0.1) & (np.abs(xy[..., 1] - 0.25) < 0.1)
    _, res = _mosaic(obstacle_height=np.where(tall, 1.4, 0.0), config=cfg0)
    assert not res.valid[_column(frame, 12.25)]


def test_mosaic_grown_cells_take_the_lowest_bottom():
    frame = EgoFrame((80, 80), 0.5)
    xy = frame.pixel_centers_ego()
    row = np.abs(xy[..., 0] - 10.25) < 0.1
    a, b = row & (np.abs(xy[..., 1] - 0.75) < 0.1), row & (np.abs(xy[..., 1] + 0.25) < 0.1)
    cfg = IPMConfig(fine_factor=1, max_range_m=25.0, occupied_dilate_px=1)
    _, res = _mosaic(obstacle_height=np.where(a | b, 1.0, 0.0), obstacle_bottom=np.where(b, 0.8, 0.0), config=cfg)
    # between them (y 0.25) the grown cell is solid down to a's bottom 0: the ray to 14.25 m (0.34-0.5 m up) is hit
    assert not res.valid[_column(frame, 14.25)]
    # two cells two apart, grown by one: a 3 x 5 block, besides the ego body
    assert res.masked.sum() == 3 * 5 + ego_box_mask(frame, cfg.ego_box_m).sum()
    _, res = _mosaic(obstacle_height=np.where(a | b, 1.0, 0.0), obstacle_bottom=np.where(a | b, 0.8, 0.0),
                     config=cfg)
    assert res.valid[_column(frame, 14.25)]


def test_mosaic_applies_gains_in_both_blends(monkeypatch):
    frame = EgoFrame((40, 40), 0.5)
    monkeypatch.setattr(ipm_mod, "_gains", lambda views: np.array([2.0, 0.5]))
    cam = _cam(pitch=5.0)
    for blend, want in (("weighted", 0.5 * (2.0 + 0.5) * 0.4), ("nearest", 2.0 * 0.4)):
        cfg = IPMConfig(fine_factor=1, max_range_m=25.0, gain_compensation=True, blend=blend, min_luminance=0.0)
        res = ipm_mosaic([_grey(102), _grey(102)], [cam, cam], frame, config=cfg)
        inner = res.valid & (res.views[0].weight > 0)
        assert inner.sum() > 100
        np.testing.assert_allclose(res.rgb[inner], want, atol=1e-3)


def _view(lum, valid):
    rgb = np.repeat(np.where(valid, lum, 0.0)[..., None], 3, -1).astype(np.float32)
    return CameraView(None, rgb, valid, valid.astype(np.float32), np.zeros(valid.shape, np.float32))


def test_gains_equalise_overlaps():
    v = np.zeros((30, 30), bool)
    v[:, :20] = True
    w = np.zeros((30, 30), bool)
    w[:, 10:] = True  # 300 pixels in common
    g = ipm_mod._gains([_view(0.4, v), _view(0.2, w)])
    assert g[0] * 0.4 == pytest.approx(g[1] * 0.2, rel=0.01)
    g = ipm_mod._gains([_view(0.9, v), _view(0.05, w)])  # a ratio 18: each log gain clipped at 1
    np.testing.assert_allclose(g, [math.exp(-1.0), math.exp(1.0)])
    w2 = np.zeros((30, 30), bool)
    w2[:, 15:] = True  # 150 in common: too few
    np.testing.assert_array_equal(ipm_mod._gains([_view(0.4, v), _view(0.2, w2)]), [1.0, 1.0])


# ---------------------------------------------------------------- occupancy


def _occ(pts, **kw):
    frame = EgoFrame((20, 20), 1.0)  # +-10 m, cells 1 m
    return frame, ground_occupancy(np.array(pts, float), frame, ego_box_m=kw.pop("ego_box_m", None), **kw)


def _cell(frame, x, y):
    return tuple(int(v) for v in frame.rowcol(np.array([[x, y]]))[0])


def test_occupancy_thresholds_by_construction():
    pts = [[5.5, 5.5, 4.0], [5.5, 5.5, 4.0],  # two at max_height: occupied
           [-5.5, 5.5, 0.35],  # one return at min_obstacle: a stray echo
           [5.5, -5.5, 0.5], [5.5, -5.5, 0.6],  # exactly two raised returns
           [-5.5, -5.5, 0.0], [-5.5, -5.5, 0.2], [-5.5, -5.5, 1.0], [-5.5, -5.5, 1.2],
           [2.5, 2.5, -0.5],  # a hole: not flat ground
           [2.5, -2.5, 0.2], [2.5, -2.5, 0.3],  # lifted but below min_obstacle: height 0, bottom 0
           [-2.5, -2.5, np.nan], [0.5, 0.5, 0.05]]
    frame, o = _occ(pts)
    assert o.occupied[_cell(frame, 5.5, 5.5)] and o.obstacle_height[_cell(frame, 5.5, 5.5)] == pytest.approx(4.0)
    assert not o.occupied[_cell(frame, -5.5, 5.5)]
    assert o.occupied[_cell(frame, 5.5, -5.5)]
    c = _cell(frame, -5.5, -5.5)
    assert o.obstacle_height[c] == pytest.approx(1.2) and o.obstacle_bottom[c] == pytest.approx(1.0)
    assert o.observed[_cell(frame, 2.5, 2.5)] and not o.ground[_cell(frame, 2.5, 2.5)]
    c = _cell(frame, 2.5, -2.5)
    assert not o.occupied[c] and o.obstacle_bottom[c] == 0.0
    assert not o.observed[_cell(frame, -2.5, -2.5)]
    assert o.ground[_cell(frame, 0.5, 0.5)]
    assert o.occupied.sum() == 3


def test_occupancy_ego_box_and_ground_height():
    pts = [[0.5, 1.5, 1.0], [0.5, 1.5, 1.0], [0.5, 0.5, 1.0], [0.5, 0.5, 1.0]]
    frame, o = _occ(pts, ego_box_m=(-1.2, -1.1, 3.8, 1.1))
    assert o.occupied[_cell(frame, 0.5, 1.5)] and not o.observed[_cell(frame, 0.5, 0.5)]
    frame, o = _occ([[3.5, 3.5, 1.05], [4.5, 4.5, 1.6], [4.5, 4.5, 1.7]], ground_z_m=1.0)
    assert o.ground[_cell(frame, 3.5, 3.5)] and o.occupied[_cell(frame, 4.5, 4.5)]
    assert o.obstacle_height[_cell(frame, 4.5, 4.5)] == pytest.approx(0.7)


# ---------------------------------------------------------------- quality


def test_noise_sigma_of_gaussian_noise_and_a_ramp():
    rng = np.random.default_rng(3)
    g = 0.5 + rng.normal(0, 0.05, (200, 200))
    assert noise_sigma(g) == pytest.approx(0.05, rel=0.05)
    # linear down the rows: no response on the middle row; the reflected border rows respond (2e-3 x'' = 4e-3)
    img = (np.arange(3)[:, None] * (np.arange(20)[None, :] ** 2) * 1e-3).astype(np.float32)
    assert noise_sigma(img) < 1e-6


def _ipm(rgb_value, views_dist, gains):
    """A 2 x 2 query (fine 4 x 4) every fine pixel seen by each view at its distance, camera 0 the source."""
    q = EgoFrame((2, 2), 1.0)
    fine = fine_frame(q, 2)
    valid = np.ones(fine.shape, bool)
    views = [CameraView(None, np.zeros(fine.shape + (3,), np.float32), valid, valid.astype(np.float32),
                        np.full(fine.shape, d, np.float32)) for d in views_dist]
    rgb = np.full(fine.shape + (3,), rgb_value, np.float32)
    return IPMResult(fine, q, rgb, valid, np.zeros(fine.shape, np.int8), views, np.asarray(gains, float))


def test_camera_quality_by_hand():
    flat = [np.full((20, 20, 3), 100, np.uint8)] * 2  # no noise: the 0.002 floor
    # brightness 0.01 over noise 0.002 = snr 5 -> (5 - 3) / (8 - 3) = 0.4; nearest camera at 10 m: range weight 1
    cq = camera_quality(_ipm(0.01, (10.0, 30.0), [1.0, 1.0]), flat, max_range_m=35.0)
    np.testing.assert_allclose(cq.snr, 5.0, rtol=1e-5)
    np.testing.assert_allclose(cq.distance, 10.0)
    np.testing.assert_allclose(cq.quality, 0.4, rtol=1e-5)
    np.testing.assert_allclose(cq.noise, [0.002, 0.002])
    # a gain of 2 doubles the noise in the mosaic too
    cq = camera_quality(_ipm(0.02, (10.0, 10.0), [2.0, 1.0]), flat, max_range_m=35.0)
    np.testing.assert_allclose(cq.quality, 0.4, rtol=1e-5)
    # 27.5 m: 1 - 0.5 * 7.5 / 15 = 0.75; beyond the range: far_weight 0.5 (snr 10: full)
    cq = camera_quality(_ipm(0.02, (27.5,), [1.0]), flat[:1], max_range_m=35.0)
    np.testing.assert_allclose(cq.quality, 0.75, rtol=1e-5)
    cq = camera_quality(_ipm(0.02, (100.0,), [1.0]), flat[:1], max_range_m=35.0)
    np.testing.assert_allclose(cq.quality, 0.5, rtol=1e-5)
    with pytest.raises(ValueError):
        QualityConfig(min_snr=5.0, full_snr=5.0)
