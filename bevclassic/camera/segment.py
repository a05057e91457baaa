"""Classical segmentation of an IPM mosaic: painted markings and the road surface.

Works on the fine canvas of :class:`~bevclassic.camera.ipm.IPMResult` (0.125 m/px
by default) and reduces to the query canvas at the end.

* Markings: a white top-hat of CIE-Lab lightness (bright *and* narrower than the
  structuring element) with a threshold set from the robust spread of the
  top-hat response over the observed ground (so it adapts to exposure and to
  night-time noise), kept where the colour is achromatic (white paint) or where
  Lab b* stands out (yellow paint).
* Marking classes from connected components (minimum-area rectangles, metres):
  groups of parallel stripes side by side -> ``ped_crossing`` (the group's hull);
  wide long bars across the ego heading -> ``stop_line``; other elongated
  components -> ``divider``.
* Road surface: a colour model (median and robust spread of Lab) learnt on a seed
  (the lidar ground where given, else the ground just ahead of and behind the
  car), kept where the texture is homogeneous and connected to the seed.
* Walkway: wide, homogeneous, nearly achromatic ground clearly lighter than the
  road found above (concrete or paving beside dark asphalt; grass and soil are
  chromatic), next to the road. A weak cue: it fails where sidewalks are as dark
  as the road, and in the dark (the fusion gives it no weight at night).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import option
from ..geometry import EgoFrame
from ..raster import BEVRaster
from .ipm import IPMResult, block_reduce, ego_box_mask

__all__ = ["SegmentConfig", "CameraSegmentation", "segment_markings", "classify_markings",
           "segment_road", "segment_walkway", "segment_mosaic", "CAMERA_CLASSES"]

#: classes the camera can produce evidence for
CAMERA_CLASSES = ("drivable_area", "ped_crossing", "walkway", "stop_line", "divider")


@dataclass(frozen=True)
class SegmentConfig:
    """Options of the camera BEV segmentation (lengths in metres, Lab units 0-100).

    Attributes
    ----------
    smooth_sigma_m : Gaussian pre-smoothing of the mosaic (noise, JPEG blocks).
    tophat_width_m : structuring element of the top-hat; wider than any marking.
    tophat_k : threshold = median + k * robust sigma of the top-hat over the ground.
    tophat_min : ... but at least this many L units.
    white_max_chroma : white paint has Lab chroma below this.
    yellow_min_b, yellow_tophat_min : yellow paint: b* above this and b* top-hat above that.
    min_marking_area_m2 : smaller components are noise.
    stripe_* : crosswalk stripe size limits; ``crossing_min_stripes`` per group.
    crossing_patch_min_width_m, crossing_patch_fill : a paint component at least this wide
        whose area fills this share of its rectangle is a crossing whose stripes merged.
    stop_min_length_m, stop_min_width_m, stop_max_angle_deg : stop line: a bar across
        the ego heading (angle measured from the ego y axis).
    divider_min_length_m : elongated components at least this long are dividers.
    road_seed_box_m : (x_min, x_max, half_width) seed boxes ahead and behind (mirrored)
        used when no lidar seed is given.
    road_k : colour tolerance in robust sigmas (L, a, b).
    road_floor : minimum tolerance (L, a, b units).
    road_mode_halfwidth : seed pixels farther than this (L units) from the seed's
        dominant lightness are dropped before the colour model is fitted.
    road_min_area_m2 : road-coloured regions not touching the seed are kept from this area.
    road_texture_max : local std of L (1 m window) above this is not road.
    road_close_m : closing of the road mask (fills markings and small gaps).
    marking_road_margin_m, marking_on_road_fraction : a marking component is kept when
        this fraction of it lies within this margin of the road surface.
    marking_full_fraction : a query pixel is fully a marking when this fraction of its
        fine pixels are painted.
    radial_reject_m, radial_min_length_m : an elongated marking at least this long whose
        axis passes this close to a camera's foot point is an IPM ray (pole, glare), not paint;
    radial_keep_along_deg : ... unless it runs this close to the ego heading.
    walkway : find walkways at all.
    walkway_min_dl : a walkway is at least this much lighter (L units) than the road's median.
    walkway_max_chroma : ... with Lab chroma below this (grass and soil are more colourful);
    walkway_chroma_fraction, walkway_min_chroma : ... and below this fraction of the 90th
        percentile chroma of the observed off-road ground, but never below the minimum
        (haze greys grass too: 30 -> 13 in the simulated rain).
    walkway_max_gap_m : ... and within this of the road (a sidewalk borders the carriageway).
    walkway_min_area_m2 : smaller components are dropped (paint, smeared poles).
    """

    # metres that become a kernel on the mosaic: bounded (smooth_sigma_m=1e9 grew to 21 GB in a Gaussian; the
    # others raised "Can't parse 'ksize'" TypeErrors); the BEV is 100 m across
    smooth_sigma_m: float = option(0.06, ge=0, le=10)
    tophat_width_m: float = option(1.2, ge=0, le=50)
    tophat_k: float = 5.0
    tophat_min: float = 6.0
    white_max_chroma: float = 22.0
    yellow_min_b: float = 18.0
    yellow_tophat_min: float = 8.0
    min_marking_area_m2: float = 0.12
    stripe_min_length_m: float = 1.5
    stripe_max_length_m: float = 8.0
    stripe_min_width_m: float = 0.25
    stripe_max_width_m: float = 1.2
    crossing_min_stripes: int = 3
    crossing_link_m: float = option(1.5, ge=0, le=50)
    crossing_patch_min_width_m: float = 1.5
    crossing_patch_fill: float = 0.45
    stop_min_length_m: float = 2.0
    stop_max_length_m: float = 9.0
    stop_min_width_m: float = 0.25
    stop_max_angle_deg: float = 20.0
    divider_min_length_m: float = 1.0
    divider_min_elongation: float = 3.0
    road_seed_box_m: tuple[float, float, float] = (4.0, 10.0, 1.2)
    road_k: tuple[float, float, float] = (3.5, 4.0, 4.0)
    road_floor: tuple[float, float, float] = (8.0, 4.0, 4.0)
    road_texture_max: float = 12.0
    road_mode_halfwidth: float = 8.0
    road_min_area_m2: float = 40.0
    road_close_m: float = option(1.0, ge=0, le=50)
    marking_full_fraction: float = 0.25
    marking_road_margin_m: float = option(1.0, ge=0, le=50)
    marking_on_road_fraction: float = 0.6
    radial_reject_m: float = 0.8
    radial_min_length_m: float = 3.0
    radial_keep_along_deg: float = 10.0
    walkway: bool = True
    walkway_min_dl: float = 10.0
    walkway_max_chroma: float = 12.0
    walkway_chroma_fraction: float = 0.4
    walkway_min_chroma: float = 4.0
    walkway_max_gap_m: float = option(3.0, ge=0, le=50)
    walkway_min_area_m2: float = 4.0


@dataclass(frozen=True, eq=False)
class CameraSegmentation:
    """Per-class masks on the fine canvas and their reduction to the query canvas.

    Attributes
    ----------
    frame : EgoFrame, the fine canvas.
    masks : dict class -> (H, W) bool on ``frame``.
    marking : (H, W) bool, all paint found.
    valid : (H, W) bool, observed ground.
    tophat : (H, W) float32, the lightness top-hat (for pictures).
    threshold : float, the top-hat threshold used.
    """

    frame: EgoFrame
    masks: dict
    marking: np.ndarray
    valid: np.ndarray
    tophat: np.ndarray
    threshold: float

    def to_bev(self, query_frame: EgoFrame, *, classes=CAMERA_CLASSES,
               marking_full_fraction: float = 0.25) -> BEVRaster:
        """Reduce to the query canvas: road by majority, markings by painted fraction.

        A query pixel is valid when at least half of its fine pixels were observed.
        """
        f = int(round(query_frame.resolution / self.frame.resolution))
        vfrac = block_reduce(self.valid.astype(np.float32), f)
        valid = vfrac >= 0.5
        layers = np.zeros((len(classes),) + query_frame.shape, np.float32)
        denom = np.maximum(vfrac, 1e-6)
        for i, c in enumerate(classes):
            if c not in self.masks:
                continue
            frac = block_reduce((self.masks[c] & self.valid).astype(np.float32), f) / denom
            if c in ("drivable_area", "ped_crossing", "walkway"):
                layers[i] = frac
            else:
                layers[i] = np.clip(frac / marking_full_fraction, 0.0, 1.0)
        layers[:, ~valid] = 0.0
        return BEVRaster(layers, tuple(classes), query_frame, valid)


def _lab(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(rgb, np.float32), cv2.COLOR_RGB2Lab)


def _smoothed_lab(rgb: np.ndarray, res: float) -> np.ndarray:
    """Lab of a mosaic, smoothed over ~0.25 m: the road and walkway colour models."""
    import cv2

    return cv2.GaussianBlur(_lab(rgb), (0, 0), max(0.3, 0.25 / res))


def _texture(L: np.ndarray, res: float) -> np.ndarray:
    """Standard deviation of ``L`` over ~1 m windows."""
    import cv2

    win = max(3, int(round(1.0 / res)) | 1)
    mean = cv2.blur(L, (win, win))
    return np.sqrt(np.maximum(cv2.blur(L * L, (win, win)) - mean * mean, 0))


def _disk(d_px: int) -> np.ndarray:
    import cv2

    d = max(1, int(d_px)) | 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def _fill_invalid(ch: np.ndarray, valid: np.ndarray, value: float) -> np.ndarray:
    out = ch.copy()
    out[~valid] = value
    return out


def segment_markings(rgb: np.ndarray, valid: np.ndarray, resolution: float, *,
                     config: SegmentConfig = SegmentConfig()) -> tuple[np.ndarray, np.ndarray, float]:
    """Painted markings of a BEV mosaic.

    Parameters
    ----------
    rgb : (H, W, 3) float32 in [0, 1]
    valid : (H, W) bool, observed ground
    resolution : metres per pixel of ``rgb``

    Returns
    -------
    marking : (H, W) bool
    tophat : (H, W) float32, lightness top-hat (L units)
    threshold : float, the adaptive top-hat threshold used
    """
    import cv2

    lab = _lab(rgb)
    sig = config.smooth_sigma_m / resolution
    if sig > 0.3:
        lab = cv2.GaussianBlur(lab, (0, 0), sig)
    L, a, b = lab[..., 0], lab[..., 1], lab[..., 2]
    if not np.any(valid):
        z = np.zeros(valid.shape, bool)
        return z, np.zeros(valid.shape, np.float32), float("inf")
    k = _disk(round(config.tophat_width_m / resolution))
    # unobserved pixels get the ground's median so the valid border is not a "bright line"
    Lf = _fill_invalid(L, valid, float(np.median(L[valid])))
    tophat = Lf - cv2.morphologyEx(Lf, cv2.MORPH_OPEN, k)
    inner = cv2.erode(valid.astype(np.uint8), _disk(3)).astype(bool)
    vals = tophat[inner] if np.any(inner) else tophat[valid]
    med = float(np.median(vals))
    sigma = 1.4826 * float(np.median(np.abs(vals - med)))
    thr = max(config.tophat_min, med + config.tophat_k * sigma)
    chroma = np.hypot(a, b)
    white = (tophat > thr) & (chroma < config.white_max_chroma)
    bf = _fill_invalid(b, valid, float(np.median(b[valid])))
    b_top = bf - cv2.morphologyEx(bf, cv2.MORPH_OPEN, k)
    yellow = (b > config.yellow_min_b) & (b_top > config.yellow_tophat_min) & (tophat > 0.5 * thr)
    marking = (white | yellow) & inner
    # drop specks
    n, lab_img, stats, _ = cv2.connectedComponentsWithStats(marking.astype(np.uint8), connectivity=8)
    min_px = config.min_marking_area_m2 / resolution ** 2
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_px
    return keep[lab_img], tophat.astype(np.float32), float(thr)


def classify_markings(marking: np.ndarray, frame: EgoFrame, *, camera_xy: np.ndarray | None = None,
                      config: SegmentConfig = SegmentConfig()) -> dict:
    """Split a marking mask into ``divider``, ``ped_crossing`` and ``stop_line`` masks.

    Parameters
    ----------
    marking : (H, W) bool on ``frame``
    frame : EgoFrame (forward-up; the ego heading is the canvas' up direction)
    camera_xy : (K, 2) float, optional
        Ego (x, y) of the cameras that made the mosaic. The IPM stretches anything
        vertical (a pole, a glare blob on a wet lens, a bright wall edge) into a ray
        from the point under its camera; an elongated component whose axis passes
        within ``config.radial_reject_m`` of one of those points is dropped (the
        ego's own lane lines run >= 1.2 m beside every camera), unless it runs within
        ``config.radial_keep_along_deg`` of the ego heading (the line the car straddles).

    Returns
    -------
    dict class -> (H, W) bool
    """
    import cv2

    res = frame.resolution
    h, w = marking.shape
    out = {c: np.zeros((h, w), bool) for c in ("divider", "ped_crossing", "stop_line")}
    n, lab_img, stats, cents = cv2.connectedComponentsWithStats(marking.astype(np.uint8), connectivity=8)
    if n <= 1:
        return out
    length = np.zeros(n)
    width = np.zeros(n)
    angle = np.zeros(n)  # direction of the long side, radians from the canvas' column axis
    ys, xs = np.nonzero(lab_img)
    ids = lab_img[ys, xs]
    order = np.argsort(ids, kind="stable")
    ys, xs, ids = ys[order], xs[order], ids[order]
    starts = np.searchsorted(ids, np.arange(n + 1))
    for i in range(1, n):
        pts = np.column_stack([xs[starts[i]:starts[i + 1]], ys[starts[i]:starts[i + 1]]]).astype(np.float32)
        (cx, cy), (rw, rh), ang = cv2.minAreaRect(pts)
        rw, rh = rw + 1.0, rh + 1.0  # pixel centres -> pixel extents
        if rw >= rh:
            length[i], width[i], angle[i] = rw * res, rh * res, math.radians(ang)
        else:
            length[i], width[i], angle[i] = rh * res, rw * res, math.radians(ang + 90.0)
    # the ego heading is canvas "up" (-v); the long side's angle from the ego y axis
    # (canvas u axis) is small for bars across the road
    across = np.abs(((np.degrees(angle) + 90.0) % 180.0) - 90.0) <= config.stop_max_angle_deg
    stripe = ((length >= config.stripe_min_length_m) & (length <= config.stripe_max_length_m)
              & (width >= config.stripe_min_width_m) & (width <= config.stripe_max_width_m))
    stripe[0] = False
    crossing = np.zeros(n, bool)
    if np.any(stripe):
        smask = stripe[lab_img].astype(np.uint8)
        link = cv2.dilate(smask, _disk(round(config.crossing_link_m / res)))
        ng, glab = cv2.connectedComponents(link, connectivity=8)
        gid = glab[np.round(cents[:, 1]).astype(int).clip(0, h - 1), np.round(cents[:, 0]).astype(int).clip(0, w - 1)]
        for g in range(1, ng):
            members = np.flatnonzero(stripe & (gid == g))
            if len(members) < config.crossing_min_stripes:
                continue
            # crosswalk stripes stand side by side: centroids spread across the stripe axis
            th = float(np.median(angle[members]))
            axis = np.array([math.cos(th), math.sin(th)])
            normal = np.array([-axis[1], axis[0]])
            c = cents[members]
            spread_n = np.ptp(c @ normal) * res
            spread_a = np.ptp(c @ axis) * res
            if spread_n >= 1.5 and spread_n > spread_a:
                crossing[members] = True
                region = np.isin(lab_img, members).astype(np.uint8)
                pts = cv2.findNonZero(region)
                hull = cv2.convexHull(pts)
                canvas = np.zeros((h, w), np.uint8)
                cv2.fillConvexPoly(canvas, hull, 1)
                out["ped_crossing"] |= canvas.astype(bool)
    # zebra stripes blurred together by the IPM (far away, low resolution): a wide paint patch
    area = stats[:, cv2.CC_STAT_AREA] * res * res
    patch = (~crossing & (width >= config.crossing_patch_min_width_m)
             & (area >= config.crossing_patch_fill * length * width))
    patch[0] = False
    if np.any(patch):
        crossing |= patch
        out["ped_crossing"] |= patch[lab_img]
    radial = np.zeros(n, bool)
    if camera_xy is not None and len(camera_xy) and config.radial_reject_m > 0:
        feet = frame.to_cv(np.asarray(camera_xy, float)[:, :2])  # pixel-index coordinates
        d = np.stack([np.cos(angle), np.sin(angle)], -1)  # (n, 2) long axis in (u, v)
        rel = feet[None, :, :] - cents[:, None, :]  # (n, K, 2)
        off = np.abs(d[:, None, 0] * rel[..., 1] - d[:, None, 1] * rel[..., 0]) * res
        # lines along the ego heading stay: a vehicle may straddle the lane line it follows
        along = np.abs((np.degrees(angle) % 180.0) - 90.0) <= config.radial_keep_along_deg
        radial = (off.min(axis=1) <= config.radial_reject_m) & (length >= config.radial_min_length_m) & ~along
        radial[0] = False
    stop = (~crossing & ~radial & across & (length >= config.stop_min_length_m)
            & (length <= config.stop_max_length_m) & (width >= config.stop_min_width_m))
    stop[0] = False
    divider = (~crossing & ~stop & ~radial & ((length >= config.divider_min_length_m)
                                    & (length >= config.divider_min_elongation * width)))
    divider[0] = False
    out["stop_line"] = stop[lab_img]
    out["divider"] = divider[lab_img] & ~out["ped_crossing"]
    return out


def segment_road(rgb: np.ndarray, valid: np.ndarray, frame: EgoFrame, *, marking: np.ndarray | None = None,
                 seed: np.ndarray | None = None, config: SegmentConfig = SegmentConfig(),
                 lab: np.ndarray | None = None) -> np.ndarray:
    """Road surface: colour-homogeneous ground connected to a seed.

    Parameters
    ----------
    rgb : (H, W, 3) float32 in [0, 1] on ``frame``
    valid : (H, W) bool
    frame : EgoFrame
    marking : (H, W) bool, optional; paint on the road counts as road.
    seed : (H, W) bool, optional
        Known road (e.g. the lidar's flat ground). Default: boxes just ahead of and
        behind the ego vehicle (``config.road_seed_box_m``).
    lab : (H, W, 3) float32, optional; ``rgb`` as smoothed Lab if already computed.

    Returns
    -------
    (H, W) bool
    """
    import cv2

    res = frame.resolution
    marking = np.zeros(valid.shape, bool) if marking is None else marking
    if seed is None:
        x0, x1, hw = config.road_seed_box_m
        seeds = [ego_box_mask(frame, (x0, -hw, x1, hw)), ego_box_mask(frame, (-x1, -hw, -x0, hw))]
    else:
        seeds = [seed]
    lab = _smoothed_lab(rgb, res) if lab is None else lab
    # one colour model per seed region: the road ahead may be sunlit and the one behind in shade
    close = np.zeros(valid.shape, bool)
    seed = np.zeros(valid.shape, bool)
    for s in seeds:
        s = s & valid & ~marking
        if s.sum() < 50:
            continue
        # keep the dominant lightness mode: a seed box can straddle a sidewalk or paint
        Ls = lab[..., 0][s]
        hist, edges = np.histogram(Ls, bins=50, range=(0, 100))
        hist = np.convolve(hist, np.ones(3), "same")
        mode = 0.5 * (edges[np.argmax(hist)] + edges[np.argmax(hist) + 1])
        s = s & (np.abs(lab[..., 0] - mode) <= config.road_mode_halfwidth)
        if s.sum() < 50:
            continue
        seed |= s
        med = np.array([np.median(lab[..., i][s]) for i in range(3)])
        mad = np.array([1.4826 * np.median(np.abs(lab[..., i][s] - med[i])) for i in range(3)])
        tol = np.maximum(np.array(config.road_k) * mad, np.array(config.road_floor))
        close |= np.all(np.abs(lab - med) <= tol, axis=-1)
    if not np.any(seed):
        return np.zeros(valid.shape, bool)
    std = _texture(lab[..., 0], res)
    # paint on the road is road (it is bright, so the colour model rejects it)
    cand = ((close & (std <= config.road_texture_max)) | marking) & valid
    cand = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, _disk(round(0.5 / res)))
    cand = cv2.morphologyEx(cand, cv2.MORPH_CLOSE, _disk(round(config.road_close_m / res)))
    n, lab_img = cv2.connectedComponents(cand, connectivity=8)
    hit = np.unique(lab_img[seed & (cand > 0)])
    hit = hit[hit > 0]
    # the ground next to the car is unseen, so a side road may touch the seed only
    # through that hole: large road-coloured regions count too
    area = np.bincount(lab_img.ravel(), minlength=n)
    big = np.flatnonzero(area >= config.road_min_area_m2 / res ** 2)
    road = np.isin(lab_img, np.union1d(hit, big[big > 0])) & valid
    return road


def segment_walkway(rgb: np.ndarray, valid: np.ndarray, frame: EgoFrame, *, road: np.ndarray,
                    marking: np.ndarray | None = None, config: SegmentConfig = SegmentConfig(),
                    lab: np.ndarray | None = None) -> np.ndarray:
    """Walkway: homogeneous, nearly achromatic ground clearly lighter than the road, beside it.

    Parameters
    ----------
    rgb : (H, W, 3) float32 in [0, 1] on ``frame``
    valid : (H, W) bool
    frame : EgoFrame
    road : (H, W) bool, the road surface (:func:`segment_road`); empty -> no walkway.
    marking : (H, W) bool, optional; paint is never walkway.
    lab : (H, W, 3) float32, optional; ``rgb`` as smoothed Lab if already computed.

    Returns
    -------
    (H, W) bool
    """
    import cv2

    res = frame.resolution
    if road.sum() < 50:
        return np.zeros(valid.shape, bool)
    lab = _smoothed_lab(rgb, res) if lab is None else lab
    L = lab[..., 0]
    road_l = float(np.median(L[road & valid]))
    chroma = np.hypot(lab[..., 1], lab[..., 2])
    std = _texture(L, res)
    # haze (rain, fog) scales every colour towards grey: the chroma limit follows the most
    # colourful tenth of the off-road ground (grass), within [walkway_min_chroma, max]
    off = valid & ~road
    ref = float(np.percentile(chroma[off], 90)) if off.sum() >= 50 else config.walkway_max_chroma
    max_chroma = float(np.clip(config.walkway_chroma_fraction * ref, config.walkway_min_chroma,
                               config.walkway_max_chroma))
    cand = (off & (L >= road_l + config.walkway_min_dl) & (chroma <= max_chroma)
            & (std <= config.road_texture_max))
    if marking is not None:
        cand &= ~marking
    cand = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, _disk(round(0.5 / res)))
    near = cv2.dilate(road.astype(np.uint8), _disk(round(config.walkway_max_gap_m / res))) > 0
    n, lab_img = cv2.connectedComponents(cand, connectivity=8)
    if n <= 1:
        return np.zeros(valid.shape, bool)
    area = np.bincount(lab_img.ravel(), minlength=n)
    touches = np.bincount(lab_img[near].ravel(), minlength=n) > 0
    keep = (area >= config.walkway_min_area_m2 / res ** 2) & touches
    keep[0] = False
    return keep[lab_img]


def segment_mosaic(ipm: IPMResult, *, seed: np.ndarray | None = None,
                   config: SegmentConfig = SegmentConfig()) -> CameraSegmentation:
    """Markings (three classes) and road surface of an IPM mosaic, on its fine canvas.

    Parameters
    ----------
    ipm : IPMResult
    seed : (H, W) bool on the query canvas or the fine canvas, optional
        Known road for the colour model (lidar ground); see :func:`segment_road`.
    """
    fine = ipm.frame
    if seed is not None and seed.shape == ipm.query_frame.shape and seed.shape != fine.shape:
        f = fine.shape[0] // ipm.query_frame.shape[0]
        seed = np.repeat(np.repeat(seed, f, 0), f, 1)
    import cv2

    marking, tophat, thr = segment_markings(ipm.rgb, ipm.valid, fine.resolution, config=config)
    lab = _smoothed_lab(ipm.rgb, fine.resolution)  # shared by the road and the walkway
    road = segment_road(ipm.rgb, ipm.valid, fine, marking=marking, seed=seed, config=config, lab=lab)
    # paint lies on the road: drop components mostly off it (curb paint, smeared poles)
    near = cv2.dilate(road.astype(np.uint8), _disk(round(config.marking_road_margin_m / fine.resolution))) > 0
    n, lab_img = cv2.connectedComponents(marking.astype(np.uint8), connectivity=8)
    if n > 1:
        tot = np.bincount(lab_img.ravel(), minlength=n)
        on = np.bincount(lab_img[near].ravel(), minlength=n)
        keep = on >= config.marking_on_road_fraction * np.maximum(tot, 1)
        keep[0] = False
        marking = keep[lab_img]
    camera_xy = np.array([v.camera.position[:2] for v in ipm.views]) if ipm.views else None
    masks = classify_markings(marking, fine, camera_xy=camera_xy, config=config)
    masks["drivable_area"] = road
    if config.walkway:
        masks["walkway"] = segment_walkway(ipm.rgb, ipm.valid, fine, road=road, marking=marking, config=config,
                                           lab=lab)
    return CameraSegmentation(fine, masks, marking, ipm.valid, tophat, thr)
