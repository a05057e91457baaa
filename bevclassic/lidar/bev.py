"""Lidar sweep(s) -> BEV semantic raster with per-cell statistics.

Pipeline of :func:`lidar_bev`:

1. Ground surface (:mod:`.ground`), height of every point above it.
2. Per-cell statistics on the ego canvas: point count, min/max height above ground,
   mean intensity, ground-return count.
3. Barriers: obstacle cells (returns 0.3-2.5 m above the ground) and curb cells (a
   height step of a curb's size inside a cell or between neighbouring cells).
4. A polar sweep per sensor origin (:func:`polar_labels`): along every azimuth the road
   runs from the vehicle to the last ground return before the first barrier, so the
   cells between two sparse rings along the same azimuth are road when nothing stands
   between them; behind a curb, flat ground a curb's height above the road is walkway;
   cells a ray reached or crossed at low height are *valid* (observed), obstacle
   shadows are not.
5. Painted markings (:mod:`.markings`) from ground-return intensity normalized per
   laser and range: dividers, crossings, stop lines.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry import EgoFrame
from ..raster import CLASSES, BEVRaster
from .ground import GroundConfig, GroundModel, cell_percentile, estimate_ground
from .io import PointCloud
from .markings import MarkingConfig, Markings, detect_markings, normalize_intensity

__all__ = ["LidarBEVConfig", "LidarBEV", "CellStats", "lidar_bev", "polar_labels"]


@dataclass
class LidarBEVConfig:
    """Options of :func:`lidar_bev`. Defaults suit 32-128 beam automotive lidars."""

    ground: GroundConfig = field(default_factory=GroundConfig)
    markings: MarkingConfig = field(default_factory=MarkingConfig)
    #: azimuth bins of the polar sweep (1024 = 0.35 deg)
    n_azimuth: int = 1024
    range_step_m: float = 0.5
    max_range_m: float = 80.0
    #: returns closer than this to the sensor are the vehicle itself, metres
    min_range_m: float = 2.5
    #: |height above ground| of a ground return, metres
    ground_tol_m: float = 0.12
    #: a return this high above the ground is an obstacle ...
    obstacle_min_m: float = 0.3
    #: ... unless it is above this (overhanging trees, signs: rays pass under them)
    obstacle_max_m: float = 2.5
    #: obstacle returns needed in one polar bin to stop the road there
    obstacle_min_points: int = 2
    #: a height step in this range inside a cell or between neighbour cells is a curb, metres
    curb_min_m: float = 0.07
    curb_max_m: float = 0.4
    #: walkway is searched this far behind a curb, metres
    walkway_max_width_m: float = 6.0
    #: walkway ground lies this much above the road level behind the curb, metres
    walkway_min_rise_m: float = 0.04
    walkway_max_rise_m: float = 0.45
    #: azimuth median window (bins) that bridges rays cut short by a single spurious barrier
    azimuth_median: int = 5
    #: radius (pixels) of the closing that fills small gaps of the road and validity masks
    close_px: int = 2
    #: sensor origin(s) in the ego frame when the cloud does not carry them, metres
    default_origin_xy: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, eq=False)
class CellStats:
    """Per-cell statistics on the BEV canvas, every array (H, W).

    Attributes
    ----------
    count : int32, returns in the cell
    ground_count : int32, ground returns in the cell
    min_height, max_height : float32, height above the ground surface (NaN where empty), metres
    mean_intensity : float32, raw mean intensity (NaN where empty)
    ground_height : float32, ground surface z (ego frame) at the cell centre, metres
    paint_score : float32, max normalized ground intensity (NaN where no ground return)
    """

    count: np.ndarray
    ground_count: np.ndarray
    min_height: np.ndarray
    max_height: np.ndarray
    mean_intensity: np.ndarray
    ground_height: np.ndarray
    paint_score: np.ndarray


@dataclass(frozen=True, eq=False)
class LidarBEV:
    """The lidar front end's output.

    Attributes
    ----------
    raster : BEVRaster
        Class evidence in the six :data:`~bevclassic.raster.CLASSES` plus ``valid``.
    stats : CellStats
    ground : GroundModel
    obstacle, curb : (H, W) bool
        Barrier cells.
    markings : Markings
        Paint cells and the detected line segments.
    n_points : int
    """

    raster: BEVRaster
    stats: CellStats
    ground: GroundModel
    obstacle: np.ndarray
    curb: np.ndarray
    markings: Markings
    n_points: int


def _cell_index(frame: EgoFrame, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rc = frame.rowcol(xy)
    h, w = frame.shape
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    return rc[:, 0] * w + rc[:, 1], inside


def _cell_stats(frame: EgoFrame, cloud: PointCloud, hgt: np.ndarray, ground: GroundModel,
                is_ground: np.ndarray, paint_score: np.ndarray) -> CellStats:
    H, W = frame.shape
    n = H * W
    flat, inside = _cell_index(frame, cloud.xyz[:, :2])
    f, hh = flat[inside], hgt[inside]
    count = np.bincount(f, minlength=n)
    mn = np.full(n, np.inf)
    mx = np.full(n, -np.inf)
    np.minimum.at(mn, f, hh)
    np.maximum.at(mx, f, hh)
    empty = count == 0
    mn[empty] = np.nan
    mx[empty] = np.nan
    if cloud.intensity is not None:
        isum = np.bincount(f, weights=cloud.intensity[inside], minlength=n)
        mean_i = np.where(empty, np.nan, isum / np.maximum(count, 1))
    else:
        mean_i = np.full(n, np.nan)
    g = inside & is_ground
    gcount = np.bincount(flat[g], minlength=n)
    ps = np.full(n, -np.inf)
    np.maximum.at(ps, flat[g], paint_score[g])
    ps[gcount == 0] = np.nan
    centres = frame.pixel_centers_ego().reshape(-1, 2)
    gh = ground.height_at(centres)
    shp = (H, W)
    return CellStats(count.reshape(shp).astype(np.int32), gcount.reshape(shp).astype(np.int32),
                     mn.reshape(shp).astype(np.float32), mx.reshape(shp).astype(np.float32),
                     mean_i.reshape(shp).astype(np.float32), gh.reshape(shp).astype(np.float32),
                     ps.reshape(shp).astype(np.float32))


def _curb_cells(frame: EgoFrame, xyz: np.ndarray, hgt: np.ndarray, cfg: LidarBEVConfig) -> np.ndarray:
    """Cells holding a height step of a curb's size (inside the cell or towards a neighbour)."""
    H, W = frame.shape
    n = H * W
    flat, inside = _cell_index(frame, xyz[:, :2])
    low = inside & (hgt > -0.4) & (hgt < cfg.curb_max_m + 0.1)
    # heights above the ground surface, so slopes and crests do not look like steps
    f, z = flat[low], hgt[low].astype(np.float64)
    p10, cnt = cell_percentile(f, z, n, 10.0)
    p90, _ = cell_percentile(f, z, n, 90.0)
    med, _ = cell_percentile(f, z, n, 50.0)
    spread = p90 - p10
    enough = cnt >= 4
    with np.errstate(invalid="ignore"):
        inner = enough & (spread >= cfg.curb_min_m) & (spread <= cfg.curb_max_m)
    inner = inner.reshape(H, W)
    med = np.where(cnt >= 3, med, np.nan).reshape(H, W)
    step = np.zeros((H, W), bool)
    for dr, dc in ((0, 1), (1, 0)):
        a = med[: H - dr, : W - dc]
        b = med[dr:, dc:]
        with np.errstate(invalid="ignore"):
            d = np.abs(a - b)
            s = (d >= cfg.curb_min_m * 1.3) & (d <= cfg.curb_max_m)
        # mark the upper side: the curb face belongs to the raised part
        up_a = s & (a > b)
        up_b = s & (b >= a)
        step[: H - dr, : W - dc] |= up_a
        step[dr:, dc:] |= up_b
    return inner | step


def polar_labels(xyz: np.ndarray, hgt: np.ndarray, is_curb_point: np.ndarray, origin_xy, *,
                 cfg: LidarBEVConfig) -> dict[str, np.ndarray]:
    """Road, walkway and validity along every azimuth from one sensor origin.

    Parameters
    ----------
    xyz : (N, 3) ego-frame points of one sweep
    hgt : (N,) height above the ground surface
    is_curb_point : (N,) bool, the point lies in a curb cell
    origin_xy : (2,) sensor position in the ego frame

    Returns
    -------
    dict of (n_azimuth, n_range) bool arrays ``road``, ``walkway``, ``valid``
    """
    na = cfg.n_azimuth
    nr = int(np.ceil(cfg.max_range_m / cfg.range_step_m))
    dx = xyz[:, 0] - origin_xy[0]
    dy = xyz[:, 1] - origin_xy[1]
    r = np.hypot(dx, dy)
    keep = (r >= cfg.min_range_m) & (r < cfg.max_range_m)
    a_bin = (np.floor((np.arctan2(dy, dx) + np.pi) / (2 * np.pi) * na).astype(int)) % na
    r_bin = np.floor(r / cfg.range_step_m).astype(int)
    a_bin, r_bin, h = a_bin[keep], r_bin[keep], hgt[keep]
    curb_pt = is_curb_point[keep]
    flat = a_bin * nr + r_bin
    n = na * nr
    is_ground = np.abs(h) < cfg.ground_tol_m
    is_obst = (h > cfg.obstacle_min_m) & (h < cfg.obstacle_max_m)
    is_low = h < cfg.obstacle_max_m
    groundc = np.bincount(flat[is_ground], minlength=n).reshape(na, nr)
    obstc = np.bincount(flat[is_obst], minlength=n).reshape(na, nr)
    lowc = np.bincount(flat[is_low], minlength=n).reshape(na, nr)
    curbc = np.bincount(flat[curb_pt & ~is_obst], minlength=n).reshape(na, nr)
    # ground-level returns (road and raised walkway) and their mean height per bin
    flatg = (h > -0.3) & (h < cfg.walkway_max_rise_m + 0.15)
    lvl_cnt = np.bincount(flat[flatg], minlength=n).reshape(na, nr)
    lvl_sum = np.bincount(flat[flatg], weights=h[flatg], minlength=n).reshape(na, nr)
    level = np.where(lvl_cnt > 0, lvl_sum / np.maximum(lvl_cnt, 1), np.nan)

    idx = np.arange(nr)[None, :]
    obst = obstc >= cfg.obstacle_min_points
    barrier = obst | (curbc > 0)
    first_barrier = np.where(barrier.any(1), barrier.argmax(1), nr)
    before = idx < first_barrier[:, None]
    g_before = (groundc > 0) & before
    last_ground = np.where(g_before.any(1), nr - 1 - g_before[:, ::-1].argmax(1), -1)
    road_len = last_ground + 1
    if cfg.azimuth_median > 1:
        from scipy.ndimage import median_filter

        med = median_filter(road_len, size=cfg.azimuth_median, mode="wrap")
        # a ray cut short by one spurious barrier takes its neighbours' length
        road_len = np.maximum(road_len, np.minimum(med, np.where(obst.any(1), obst.argmax(1), nr)))
    road = idx < road_len[:, None]

    # walkway: ground a curb's height above the road level, behind a curb (not an obstacle)
    curb_first = (curbc > 0)[np.arange(na), np.minimum(first_barrier, nr - 1)] & (first_barrier < nr)
    window = int(round(5.0 / cfg.range_step_m))
    road_bins = (groundc > 0) & road
    lo = np.maximum(road_len - window, 0)
    in_win = road_bins & (idx >= lo[:, None])
    with np.errstate(invalid="ignore"):
        lvl_road = np.nansum(np.where(in_win, level, 0.0), 1) / np.maximum(in_win.sum(1), 1)
    rise = level - lvl_road[:, None]
    after = (idx >= first_barrier[:, None]) & (idx < (first_barrier + int(cfg.walkway_max_width_m
                                                                          / cfg.range_step_m))[:, None])
    after_obst = np.cumsum(obst & (idx > first_barrier[:, None]), 1) > 0
    with np.errstate(invalid="ignore"):
        walk_pts = (curb_first[:, None] & after & ~after_obst & (lvl_cnt > 0)
                    & (rise >= cfg.walkway_min_rise_m) & (rise <= cfg.walkway_max_rise_m))
    last_walk = np.where(walk_pts.any(1), nr - 1 - walk_pts[:, ::-1].argmax(1), -1)
    walkway = (idx >= first_barrier[:, None]) & (idx <= last_walk[:, None]) & ~road

    # validity: observed up to the farthest low return, except the shadows behind obstacles
    last_low = np.where((lowc > 0).any(1), nr - 1 - (lowc > 0)[:, ::-1].argmax(1), -1)
    event = np.where(groundc > 0, 1, 0) + np.where(obst, 2, 0)
    # forward-fill the last event along range: shadow = last event was an obstacle, no ground since
    pos = np.where(event > 0, idx, -1)
    pos = np.maximum.accumulate(pos, axis=1)
    last_event = np.take_along_axis(np.c_[event, np.zeros((na, 1), int)],
                                    np.where(pos >= 0, pos, nr), axis=1)
    shadow = (last_event >= 2) & (event == 0)
    valid = ((idx <= last_low[:, None]) & ~shadow) | road | walkway | (lowc > 0)
    return {"road": road, "walkway": walkway, "valid": valid}


def _to_cartesian(frame: EgoFrame, polar: dict[str, np.ndarray], origin_xy, cfg: LidarBEVConfig):
    na = cfg.n_azimuth
    nr = int(np.ceil(cfg.max_range_m / cfg.range_step_m))
    c = frame.pixel_centers_ego()
    dx = c[..., 0] - origin_xy[0]
    dy = c[..., 1] - origin_xy[1]
    r = np.hypot(dx, dy)
    a_bin = (np.floor((np.arctan2(dy, dx) + np.pi) / (2 * np.pi) * na).astype(int)) % na
    r_bin = np.minimum(np.floor(r / cfg.range_step_m).astype(int), nr - 1)
    out = {k: v[a_bin, r_bin] for k, v in polar.items()}
    far = r >= cfg.max_range_m
    for k in out:
        out[k] = out[k] & ~far
    return out


def _disk(radius: int) -> np.ndarray:
    y, x = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    return (x * x + y * y <= radius * radius + radius).astype(np.uint8)


def lidar_bev(cloud: PointCloud, *, frame: EgoFrame | None = None, config: LidarBEVConfig | None = None,
              classes=CLASSES) -> LidarBEV:
    """Build the BEV raster of a lidar sweep (or of several accumulated sweeps).

    Parameters
    ----------
    cloud : PointCloud
        Points in the ego frame (x forward, y left, z up). An accumulated cloud
        (:func:`~bevclassic.lidar.accumulate.accumulate`) carries each sweep's sensor
        origin and sweep index; each sweep is then ray-cast from its own origin.
    frame : EgoFrame
        Output canvas; default 100 m x 100 m at 0.5 m/px.
    config : LidarBEVConfig
    classes : sequence of str
        Output class order (classes the lidar has no evidence for stay empty).

    Returns
    -------
    LidarBEV
    """
    import cv2

    cfg = config or LidarBEVConfig()
    frame = frame or EgoFrame.square(100.0, 0.5)
    xyz = cloud.xyz
    origins = cloud.origins if cloud.origins is not None else np.array([[*cfg.default_origin_xy, 0.0]])
    sweep = cloud.sweep if cloud.sweep is not None else np.zeros(len(xyz), np.int16)
    ground = estimate_ground(xyz, config=cfg.ground, origin_xy=tuple(origins[0, :2]))
    hgt = ground.height_above(xyz)
    is_ground = np.abs(hgt) < cfg.ground_tol_m

    curb = _curb_cells(frame, xyz, hgt, cfg)
    flat, inside = _cell_index(frame, xyz[:, :2])
    curb_pt = np.zeros(len(xyz), bool)
    curb_pt[inside] = curb.reshape(-1)[flat[inside]]

    H, W = frame.shape
    road = np.zeros((H, W), bool)
    walk = np.zeros((H, W), bool)
    valid = np.zeros((H, W), bool)
    for s in range(len(origins)):
        m = sweep == s
        if not np.any(m):
            continue
        pol = polar_labels(xyz[m], hgt[m], curb_pt[m], origins[s, :2], cfg=cfg)
        cart = _to_cartesian(frame, pol, origins[s, :2], cfg)
        road |= cart["road"]
        walk |= cart["walkway"]
        valid |= cart["valid"]

    obst_pts = inside & (hgt > cfg.obstacle_min_m) & (hgt < cfg.obstacle_max_m)
    obstacle = (np.bincount(flat[obst_pts], minlength=H * W) >= 1).reshape(H, W)
    if cfg.close_px > 0:
        k = _disk(cfg.close_px)
        valid = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        road_c = cv2.morphologyEx(road.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        road = (road_c & valid & ~obstacle) | road
        walk = cv2.morphologyEx(walk.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool) & valid
    walk &= ~road

    paint_score = normalize_intensity(cloud, hgt, is_ground, cfg=cfg.markings)
    stats = _cell_stats(frame, cloud, hgt, ground, is_ground, paint_score)
    marks = detect_markings(stats, road, frame=frame, config=cfg.markings)

    layers = np.zeros((len(classes), H, W), np.float32)
    evidence = {"drivable_area": road, "walkway": walk, "divider": marks.divider,
                "ped_crossing": marks.ped_crossing, "stop_line": marks.stop_line}
    for i, c in enumerate(classes):
        if c in evidence:
            layers[i] = evidence[c]
    raster = BEVRaster(layers, tuple(classes), frame, valid)
    return LidarBEV(raster, stats, ground, obstacle, curb, marks, len(xyz))
