"""Inverse perspective mapping: surround camera images -> one ego BEV colour mosaic.

Every ground point of the ego canvas (:class:`~bevclassic.geometry.EgoFrame`,
forward-up) is projected into each camera through the flat-ground homography
``image <- K [r1 r2 r3*z0 + t] <- ego (x, y) <- BEV pixel``; the images are sampled
there (``cv2.remap``) and the cameras blended. What a flat-ground model cannot
see correctly is masked instead of smeared: points behind a camera or too close
to its horizon, beyond a useful range, under the ego vehicle, on cells a lidar
says are occupied, and in the *shadow* of those cells (ground hidden behind a
parked car along the camera ray).

The mosaic is sampled on a finer canvas than the query (``fine_factor`` x the
query resolution, 0.125 m by default) so thin painted lines survive until the
segmentation; :func:`fine_frame` gives that canvas, and every fine pixel lies
inside exactly one query pixel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from ..config import option
from ..geometry import EgoFrame
from .rig import Camera

__all__ = ["IPMConfig", "CameraView", "IPMResult", "ground_homography", "fine_frame", "warp_camera",
           "shadow_mask", "ipm_mosaic", "block_reduce", "ego_box_mask"]

#: most steps of the shadow cast along a camera ray (35 m in 1 cm steps)
MAX_SHADOW_STEPS = 3500


@dataclass(frozen=True)
class IPMConfig:
    """Options of the multi-camera IPM.

    Attributes
    ----------
    max_range_m : ground distance from a camera beyond which its pixels are dropped
        (one image row spans ~0.5 m of road at 30 m for a 1.5 m high, f=1266 camera).
    min_depth_m : points closer than this along the optical axis are dropped.
    min_depression_deg : rays flatter than this below the horizontal are dropped
        (a 1 deg pitch error moves such ground points by many metres).
    border_px : image border ignored (vignetting, rolling-shutter smear).
    feather_px : blending weight ramps up over this many pixels from the border.
    ground_z_m : height of the ground plane in the ego frame.
    fine_factor : the mosaic is sampled at ``query resolution / fine_factor``.
    blend : "weighted" (by viewing distance and angle) or "nearest" (best camera only).
    range_weight_power, axis_weight_power : weight = cos(off-axis)^a / max(d, 1 m)^r.
    gain_compensation : equalise camera exposures from their overlaps (log-gain least squares);
        off by default: in real overlaps the flat-ground smear of buildings dominates the
        statistics and the gains came out wrong by up to 2x on the nuScenes keyframe.
    occluder_height_m : height assumed for a cell marked occupied when no heights are given.
    ego_box_m : (x_min, y_min, x_max, y_max) footprint of the ego vehicle, always masked.
    ego_height_m : body height of the ego vehicle for the self-occlusion shadow.
    shadow_step_m : sampling step along camera rays when casting shadows.
    occupied_dilate_px : grow occupied cells by this many query pixels (a sparse lidar
        leaves gaps between the returns of one car or wall).
    min_luminance : image regions darker than this (mean RGB in [0, 1], smoothed over a
        few pixels) are not observed: at night only lit ground carries information.
    """

    max_range_m: float = option(35.0, gt=0)
    min_depth_m: float = 0.5
    min_depression_deg: float = 2.0
    border_px: float = 2.0
    feather_px: float = 40.0
    ground_z_m: float = 0.0
    fine_factor: int = 4
    blend: Literal["weighted", "nearest"] = "weighted"
    range_weight_power: float = 2.0
    axis_weight_power: float = 2.0
    gain_compensation: bool = False
    occluder_height_m: float = 2.0
    ego_box_m: tuple[float, float, float, float] = (-1.0, -1.0, 3.6, 1.0)
    ego_height_m: float = 0.9
    shadow_step_m: float = option(0.5, gt=0)
    occupied_dilate_px: int = option(1, ge=0, le=256)  # a dilation kernel: 10^6 asked for 3.6 TiB
    min_luminance: float = option(0.05, ge=0, le=1)  # a mean RGB in [0, 1]: 2 darkened every pixel

    def __post_init__(self):
        if self.max_range_m <= 0 or self.fine_factor < 1 or self.shadow_step_m <= 0:
            raise ValueError("max_range_m and shadow_step_m must be positive and fine_factor >= 1")
        # the shadow cast steps along every ray max_range_m / shadow_step_m times, in Python
        # (1e-6: 3.5e7 steps per camera, past a minute per sample)
        if self.max_range_m / self.shadow_step_m > MAX_SHADOW_STEPS:
            raise ValueError(f"max_range_m / shadow_step_m = {self.max_range_m / self.shadow_step_m:.0f} steps along "
                             f"each camera ray, more than {MAX_SHADOW_STEPS}; use a longer shadow_step_m")


@dataclass(frozen=True, eq=False)
class CameraView:
    """One camera warped onto the (fine) ego canvas.

    Attributes
    ----------
    camera : Camera
    rgb : (H, W, 3) float32 in [0, 1]; 0 where not valid.
    valid : (H, W) bool, ground seen by this camera (after all masks).
    weight : (H, W) float32 blending weight (0 where not valid).
    distance : (H, W) float32 ground distance from the camera, metres.
    """

    camera: Camera
    rgb: np.ndarray
    valid: np.ndarray
    weight: np.ndarray
    distance: np.ndarray


@dataclass(frozen=True, eq=False)
class IPMResult:
    """The blended surround mosaic.

    Attributes
    ----------
    frame : EgoFrame, the fine canvas of ``rgb``.
    query_frame : EgoFrame, the canvas the caller asked for (``frame`` subdivides it).
    rgb : (H, W, 3) float32 in [0, 1], exposure-compensated blend.
    valid : (H, W) bool, seen by at least one camera.
    source : (H, W) int8, index of the camera with the largest weight, -1 = none.
    views : list of CameraView, in the order of the input cameras.
    gains : (n_cameras,) float, the exposure gains applied.
    masked : (H, W) bool on ``frame``, ground removed as occupied / shadowed / ego body.
    """

    frame: EgoFrame
    query_frame: EgoFrame
    rgb: np.ndarray
    valid: np.ndarray
    source: np.ndarray
    views: list
    gains: np.ndarray
    masked: np.ndarray = field(default=None)


def fine_frame(frame: EgoFrame, factor: int) -> EgoFrame:
    """The ego canvas ``factor`` times finer, covering exactly the same area."""
    return EgoFrame((frame.shape[0] * factor, frame.shape[1] * factor), frame.resolution / factor)


def block_reduce(a: np.ndarray, factor: int, how: str = "mean") -> np.ndarray:
    """(H*f, W*f[, C]) -> (H, W[, C]) by block mean or max (a fine canvas -> its query canvas)."""
    if factor == 1:
        return a.astype(np.float32) if how == "mean" else a
    h, w = a.shape[0] // factor, a.shape[1] // factor
    b = a.reshape(h, factor, w, factor, *a.shape[2:])
    return b.mean(axis=(1, 3), dtype=np.float32) if how == "mean" else b.max(axis=(1, 3))


def ground_homography(camera: Camera, frame: EgoFrame, *, ground_z: float = 0.0) -> np.ndarray:
    """3 x 3 homography from continuous BEV pixels of ``frame`` to image pixels.

    ``(u_img, v_img, 1) ~ H @ (u, v, 1)`` where ``(u, v)`` are the canvas' continuous
    pixel coordinates (pixel centres at ``+0.5``) and the image coordinates follow
    the OpenCV pixel-centre convention of ``camera.K``. The ground is the plane
    ``z = ground_z`` of the ego frame.
    """
    T = camera.T_cam_ego
    R, t = T[:3, :3], T[:3, 3]
    image_from_ego_ground = camera.K @ np.column_stack([R[:, 0], R[:, 1], R[:, 2] * ground_z + t])
    return image_from_ego_ground @ np.linalg.inv(frame.pixel_from_ego())


def ego_box_mask(frame: EgoFrame, box: Sequence[float]) -> np.ndarray:
    """(H, W) bool, pixel centres inside the ego-frame box (x_min, y_min, x_max, y_max)."""
    xy = frame.pixel_centers_ego()
    x0, y0, x1, y1 = box
    return (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)


def _geometry(camera: Camera, frame: EgoFrame, config: IPMConfig):
    """Image coordinates, depth, ground distance and basic validity of every canvas pixel."""
    h, w = frame.shape
    vv, uu = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    H = ground_homography(camera, frame, ground_z=config.ground_z_m)
    p = np.stack([uu, vv, np.ones_like(uu)], -1) @ H.T
    ego = frame.pixel_centers_ego()
    pts = np.concatenate([ego, np.full(ego.shape[:2] + (1,), config.ground_z_m)], -1)
    _, depth = camera.project(pts)
    z = np.where(np.abs(p[..., 2]) > 1e-12, p[..., 2], 1e-12)
    uv = p[..., :2] / z[..., None]
    c = camera.position
    dist = np.hypot(ego[..., 0] - c[0], ego[..., 1] - c[1])
    depression = np.degrees(np.arctan2(c[2] - config.ground_z_m, dist))
    ok = (camera.in_image(uv, depth, border_px=config.border_px) & (depth > config.min_depth_m)
          & (dist <= config.max_range_m) & (depression >= config.min_depression_deg))
    return uv, depth, dist, ok, pts


@dataclass(frozen=True, eq=False)
class _ViewGeometry:
    """What :func:`warp_camera` needs that depends only on calibration, canvas and config."""

    mx: np.ndarray  # (H, W) float32 image column of each canvas pixel, -10 where not ok
    my: np.ndarray  # (H, W) float32 image row
    ok: np.ndarray  # (H, W) bool, visible ground before any extra mask
    weight: np.ndarray  # (H, W) float32 blending weight where ok, 0 elsewhere
    dist: np.ndarray  # (H, W) float32 ground distance from the camera


# A rig is usually fixed for a whole dataset (nuScenes: per vehicle; the simulator: always),
# so the per-pixel projection of a camera is computed once and reused for every sample.
_GEOMETRY_CACHE: "dict[tuple, _ViewGeometry]" = {}
_GEOMETRY_CACHE_SIZE = 12


def _geometry_key(camera: Camera, frame: EgoFrame, config: IPMConfig) -> tuple:
    return (camera.K.tobytes(), camera.T_ego_cam.tobytes(), camera.size, frame.shape, frame.resolution,
            config.ground_z_m, config.border_px, config.min_depth_m, config.max_range_m,
            config.min_depression_deg, config.feather_px, config.axis_weight_power,
            config.range_weight_power)


def _view_geometry(camera: Camera, frame: EgoFrame, config: IPMConfig) -> _ViewGeometry:
    """Cached :class:`_ViewGeometry` of one camera on one canvas."""
    key = _geometry_key(camera, frame, config)
    hit = _GEOMETRY_CACHE.get(key)
    if hit is not None:
        return hit
    uv, depth, dist, ok, pts = _geometry(camera, frame, config)
    # weight: prefer close ground seen near the optical axis, fade out at the image border
    ray = pts - camera.position
    cos_axis = np.clip((ray @ camera.axis) / np.maximum(np.linalg.norm(ray, axis=-1), 1e-9), 0, 1)
    wimg, himg = camera.size
    border = np.minimum.reduce([uv[..., 0] + 0.5, wimg - 0.5 - uv[..., 0], uv[..., 1] + 0.5,
                                himg - 0.5 - uv[..., 1]])
    feather = np.clip(border / max(config.feather_px, 1e-6), 0.0, 1.0)
    weight = (cos_axis ** config.axis_weight_power / np.maximum(dist, 1.0) ** config.range_weight_power
              * np.maximum(feather, 1e-3))
    geo = _ViewGeometry(mx=np.where(ok, uv[..., 0], -10).astype(np.float32),
                        my=np.where(ok, uv[..., 1], -10).astype(np.float32), ok=ok,
                        weight=np.where(ok, weight, 0.0).astype(np.float32), dist=dist.astype(np.float32))
    for a in (geo.mx, geo.my, geo.ok, geo.weight, geo.dist):
        a.setflags(write=False)
    if len(_GEOMETRY_CACHE) >= _GEOMETRY_CACHE_SIZE:
        _GEOMETRY_CACHE.pop(next(iter(_GEOMETRY_CACHE)))
    _GEOMETRY_CACHE[key] = geo
    return geo


def warp_camera(image: np.ndarray, camera: Camera, frame: EgoFrame, *,
                config: IPMConfig = IPMConfig(), mask: np.ndarray | None = None) -> CameraView:
    """Warp one image onto the ground of an ego canvas.

    The per-pixel projection depends only on the calibration, the canvas and the
    config and is cached (a rig is fixed over a dataset); only the sampling of the
    image and the masks are per call.

    Parameters
    ----------
    image : (h, w, 3) uint8 RGB (or float in [0, 1]); its size must match ``camera.size``.
    camera : Camera
    frame : EgoFrame
        Target canvas (typically :func:`fine_frame` of the query canvas).
    config : IPMConfig
    mask : (H, W) bool on ``frame``, optional
        Extra pixels to drop (occupied, shadowed, ego body).

    Returns
    -------
    CameraView
    """
    import cv2

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"camera {camera.name}: image must be (h, w, 3), got {img.shape}")
    if (img.shape[1], img.shape[0]) != camera.size:
        raise ValueError(f"camera {camera.name}: image is {img.shape[1]}x{img.shape[0]} but the "
                         f"calibration says {camera.size[0]}x{camera.size[1]}")
    src = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    geo = _view_geometry(camera, frame, config)
    ok = geo.ok.copy()
    if mask is not None:
        ok &= ~mask
    mx = np.where(ok, geo.mx, np.float32(-10))
    my = np.where(ok, geo.my, np.float32(-10))
    rgb = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if config.min_luminance > 0:
        lum = cv2.GaussianBlur(np.ascontiguousarray(src.mean(axis=-1)), (0, 0), 3.0)
        ok &= cv2.remap(lum, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=0) >= config.min_luminance
    rgb[~ok] = 0.0
    weight = np.where(ok, geo.weight, np.float32(0))
    return CameraView(camera, rgb, ok, weight, geo.dist)


def shadow_mask(camera: Camera, frame: EgoFrame, heights: np.ndarray, *,
                bottoms: np.ndarray | None = None, config: IPMConfig = IPMConfig()) -> np.ndarray:
    """Ground hidden from ``camera`` behind raised cells (parked cars, poles, the ego body).

    A ground pixel is in shadow when the straight ray from the camera centre to it
    crosses a raised cell between that cell's bottom and top on the way.

    Parameters
    ----------
    camera : Camera
    frame : EgoFrame of ``heights``
    heights : (H, W) float, metres above the ground plane (0 = free ground).
    bottoms : (H, W) float, optional
        Lowest point of each raised cell (default 0: solid down to the ground).

    Returns
    -------
    (H, W) bool
    """
    h, w = frame.shape
    heights = np.asarray(heights, np.float32)
    if heights.shape != (h, w):
        raise ValueError(f"heights shape {heights.shape} != frame shape {(h, w)}")
    bottoms = None if bottoms is None else np.asarray(bottoms, np.float32)  # compared as float32, as heights
    c = camera.position
    hc = c[2] - config.ground_z_m
    ego = frame.pixel_centers_ego()
    d = np.hypot(ego[..., 0] - c[0], ego[..., 1] - c[1])
    todo = (d <= config.max_range_m) & (d > frame.resolution)
    shadow = np.zeros((h, w), bool)
    if not np.any(heights > 0) or not np.any(todo):
        return shadow
    px = ego[todo]
    dd = d[todo]
    occluded = np.zeros(len(px), bool)
    n = int(math.ceil(config.max_range_m / config.shadow_step_m))
    for k in range(1, n + 1):
        s = k * config.shadow_step_m  # distance from the camera along the ground
        live = (s < dd - frame.resolution) & ~occluded
        if not np.any(live):
            continue
        t = s / dd[live]
        q = np.column_stack([c[0] + t * (px[live, 0] - c[0]), c[1] + t * (px[live, 1] - c[1])])
        top = frame.lookup(heights, q, 0.0)
        low = frame.lookup(bottoms, q, 0.0) if bottoms is not None else np.zeros(len(q), np.float32)
        ray_h = hc * (1.0 - t)
        hit = (top > ray_h) & (low <= ray_h)
        idx = np.flatnonzero(live)
        occluded[idx[hit]] = True
    shadow[todo] = occluded
    return shadow


def _gains(views: list[CameraView]) -> np.ndarray:
    """Per-camera exposure gains from median-luminance ratios in pairwise overlaps."""
    n = len(views)
    lum = [v.rgb.mean(axis=-1) for v in views]
    rows, rhs, wts = [], [], []
    for i in range(n):
        for j in range(i + 1, n):
            both = views[i].valid & views[j].valid
            cnt = int(both.sum())
            if cnt < 200:
                continue
            a, b = float(np.median(lum[i][both])), float(np.median(lum[j][both]))
            if a <= 1e-3 or b <= 1e-3:
                continue
            r = np.zeros(n)
            r[i], r[j] = 1.0, -1.0
            rows.append(r)
            rhs.append(math.log(b / a))  # g_i - g_j = log(b/a) makes both equal after scaling
            wts.append(math.sqrt(cnt))
    if not rows:
        return np.ones(n)
    A = np.array(rows) * np.array(wts)[:, None]
    y = np.array(rhs) * np.array(wts)
    # a weak prior keeps the mean gain at 1 and the problem well posed
    lam = 0.1 * max(wts)
    A = np.vstack([A, lam * np.eye(n)])
    y = np.concatenate([y, np.zeros(n)])
    g, *_ = np.linalg.lstsq(A, y, rcond=None)
    return np.exp(np.clip(g, -1.0, 1.0))


def ipm_mosaic(images: Sequence[np.ndarray], cameras: Sequence[Camera], frame: EgoFrame, *,
               config: IPMConfig = IPMConfig(), occupied: np.ndarray | None = None,
               obstacle_height: np.ndarray | None = None,
               obstacle_bottom: np.ndarray | None = None) -> IPMResult:
    """Warp and blend surround images into one ego BEV mosaic.

    Parameters
    ----------
    images : sequence of (h, w, 3) uint8 RGB, one per camera
    cameras : sequence of Camera
    frame : EgoFrame
        The query canvas (e.g. 200 x 200 at 0.5 m/px); the mosaic is sampled on
        ``fine_frame(frame, config.fine_factor)``.
    occupied : (H, W) bool on ``frame``, optional
        Cells where something stands on the ground (from a lidar): masked, and they
        cast shadows of height ``config.occluder_height_m``.
    obstacle_height : (H, W) float on ``frame``, optional
        Height above ground of each cell's tallest return; > 0 cells act as
        ``occupied`` with their own height (overrides ``occluder_height_m``).
    obstacle_bottom : (H, W) float on ``frame``, optional
        Lowest return of each raised cell; rays passing under it (tree crowns,
        awnings) are not shadowed.

    Returns
    -------
    IPMResult
    """
    if len(images) != len(cameras):
        raise ValueError(f"{len(images)} images for {len(cameras)} cameras")
    f = config.fine_factor
    fine = fine_frame(frame, f)
    heights = np.zeros(frame.shape, np.float32)
    bottoms = np.zeros(frame.shape, np.float32)
    if obstacle_bottom is not None:
        bottoms[:] = np.asarray(obstacle_bottom, np.float32)
    occ = np.zeros(frame.shape, bool)
    if occupied is not None:
        occupied = np.asarray(occupied, bool)
        if occupied.shape != frame.shape:
            raise ValueError(f"occupied mask shape {occupied.shape} != frame shape {frame.shape}")
        occ |= occupied
        heights[occupied] = config.occluder_height_m
    if obstacle_height is not None:
        oh = np.asarray(obstacle_height, np.float32)
        if oh.shape != frame.shape:
            raise ValueError(f"obstacle_height shape {oh.shape} != frame shape {frame.shape}")
        raised = oh > 0
        occ |= raised
        heights[raised] = oh[raised]
    if config.occupied_dilate_px > 0 and np.any(occ):
        import cv2

        k = np.ones((2 * config.occupied_dilate_px + 1,) * 2, np.uint8)
        grown = cv2.dilate(occ.astype(np.uint8), k).astype(bool)
        heights = np.maximum(heights, cv2.dilate(heights, k))
        # a grown cell takes the lowest bottom of its neighbourhood (solid down to it)
        bfill = np.where(occ, bottoms, np.float32(1e3))
        bottoms = np.where(grown & ~occ, cv2.erode(bfill, k), bottoms)
        bottoms[bottoms >= 1e3] = 0.0
        occ = grown
    body = ego_box_mask(frame, config.ego_box_m)
    heights[body] = np.maximum(heights[body], config.ego_height_m)
    bottoms[body] = 0.0
    masked_coarse = occ | body
    views = []
    for img, cam in zip(images, cameras):
        sh = shadow_mask(cam, frame, heights, bottoms=bottoms, config=config)
        m = np.repeat(np.repeat(masked_coarse | sh, f, 0), f, 1)
        views.append(warp_camera(img, cam, fine, config=config, mask=m))
    gains = _gains(views) if config.gain_compensation and len(views) > 1 else np.ones(len(views))
    wstack = np.stack([v.weight for v in views]) if views else np.zeros((0,) + fine.shape, np.float32)
    total = wstack.sum(0) if views else np.zeros(fine.shape, np.float32)
    valid = total > 0
    source = np.where(valid, np.argmax(wstack, 0), -1).astype(np.int8) if views else \
        np.full(fine.shape, -1, np.int8)
    rgb = np.zeros(fine.shape + (3,), np.float32)
    if config.blend == "nearest":
        for i, v in enumerate(views):
            sel = source == i
            rgb[sel] = v.rgb[sel] * gains[i]
    else:
        for i, v in enumerate(views):
            rgb += v.rgb * (v.weight * gains[i])[..., None]
        rgb[valid] /= total[valid][:, None]
    masked = np.repeat(np.repeat(masked_coarse, f, 0), f, 1)
    return IPMResult(fine, frame, np.clip(rgb, 0, 1), valid, source, views, gains, masked)
