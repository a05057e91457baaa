"""Lidar sweep(s) -> BEV semantic raster with per-cell statistics.

Pipeline of :func:`lidar_bev`:

1. Ground surface (:mod:`.ground`): coarse RANSAC plane, then a robust smooth height
   surface on 2 m cells; every point gets its height above it (obstacles: 0.3-2.5 m).
   The *level* of ground returns is measured against a strongly smoothed copy
   (8 m), which removes slopes and crests but keeps curb steps.
2. Per-cell statistics on the ego canvas: point count, min/max height above ground,
   mean intensity, ground-return count, paint score.
3. Curbs: height steps of a curb's size between neighbouring returns of the same laser
   ring (a ring crossing a curb jumps radially, so the two sides are metres apart in
   the grid but neighbours along the ring), joined into curb lines across rings, plus
   in-cell / neighbour-cell steps.
4. A polar march per sensor origin (:func:`polar_labels`, :func:`_march`): along every
   azimuth the ground level is tracked outwards from the vehicle's own lane; between
   two returns on the same surface every cell is that surface (the fill between
   sparse rings), a rise of a curb's height leaves the road for raised ground
   (walkway near the curb), a clear drop comes back to road, an obstacle ends the ray.
   Only what the march can vouch for is *valid*: road, raised ground near its curb,
   the feet of obstacles; shadows, long ambiguous gaps and ground after unexplained
   level jumps stay unknown, so the matcher ignores them.
5. Surface material (:func:`material_labels`, ``material_labels=True``): the march's own
   road and walkway returns calibrate what asphalt and walkway look like in per-laser
   normalized intensity; where they differ clearly, ground cells the march left unknown
   become road / walkway / other ground by material, and walkway that looks like other
   ground is dropped. A sweep whose sidewalk looks like its asphalt keeps the geometry alone.
6. Painted markings (:mod:`.markings`) from ground-return intensity normalized per
   laser and range: dividers (long thin lines), crossings (stripes), stop lines
   (transverse bars), as expected paint per cell (``MarkingConfig.evidence``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry import EgoFrame
from ..raster import CLASSES, BEVRaster
from .ground import GroundConfig, GroundModel, cell_percentile, estimate_ground, fit_surface, smoothed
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
    #: half-width of the vehicle's lane whose returns give the starting road level, metres
    lane_half_width_m: float = 1.0
    #: marches: the second and later ones measure levels against a surface fitted to the
    #: road returns of the previous one
    level_passes: int = 1
    #: smoothing of that road surface, metres
    road_surface_sigma_m: float = 3.0
    #: smoothing of the ground surface that the road level is measured against, metres
    level_smooth_m: float = 8.0
    #: that reference: "smooth" (Gaussian of the ground surface) or "low" (the Gaussian plus
    #: the lowest residual to it within ``level_smooth_m``: follows slopes and crossfall like
    #: the Gaussian, but next to raised ground it stays at road level, so a curb step into
    #: raised ground is not halved)
    level_reference: str = "smooth"
    #: polar bins without ground returns borrow the level of returns this many azimuth bins
    #: away at the same range (rings are sampled more sparsely than the bins)
    azimuth_fill_bins: int = 0
    #: with a curb detection between two returns, this fraction of a curb step is enough
    curb_hint_factor: float = 0.5
    #: ... but never less than this (real returns are noisy at the 2-3 cm level), metres
    curb_hint_min_m: float = 0.06
    #: re-entering the road from raised ground needs a drop of this many curb steps ...
    #: (1.0 lets a far road return after a gap, whose threshold has grown by the drift, come
    #: back down at ~0.12 m: measured +1 of 24 tuning poses at R@2m but drivable IoU 0.79 ->
    #: 0.74 from false re-entries, so it stays an option)
    reentry_factor: float = 1.5
    #: ... landing within this of the vehicle's road level, metres (inf = no check)
    reentry_tol_m: float = 0.1
    #: how fast the running surface level follows accepted returns (0..1)
    level_rate: float = 0.15
    #: a level change along a ray larger than this (plus drift) is a curb: road <-> raised, metres
    curb_step_m: float = 0.08
    #: the road level may drift this much per metre of gap between accepted ground bins
    level_drift_per_m: float = 0.004
    #: ... but never more than this in total, metres
    level_drift_max_m: float = 0.04
    #: a return this high above the ground is an obstacle ...
    obstacle_min_m: float = 0.3
    #: ... unless it is above this (overhanging trees, signs: rays pass under them)
    obstacle_max_m: float = 2.5
    #: obstacle returns needed in one polar bin to stop the road there
    obstacle_min_points: int = 2
    #: a height step in this range inside a cell or between neighbour cells is a curb, metres
    curb_min_m: float = 0.07
    curb_max_m: float = 0.4
    #: curb detections of neighbouring rings closer than this are joined into a curb line, metres
    curb_link_m: float = 6.0
    #: walkway is searched this far behind a curb, metres
    walkway_max_width_m: float = 6.0
    #: raised ground is observed (valid, not road) this far behind its curb, metres
    raised_known_m: float = 10.0
    #: ground the march could not label (after an unexplained level jump) counts as observed
    unlabelled_known: bool = False
    #: raised ground more than this above the road level is not walkway (a wall foot, a ramp), metres
    walkway_max_rise_m: float = 0.45
    #: where the surface changes in a gap between rings, it changes at most this far from a return
    max_fill_m: float = 1.0
    #: two returns on the same surface farther apart than this (along a ray) do not vouch
    #: for the cells between them, metres
    max_gap_m: float = 12.0
    #: cells with returns both low (obstacle band) and above it are walls: valid, not road
    walls_valid: bool = False
    wall_max_m: float = 8.0
    #: radius (pixels) of the closing that fills small gaps of the road and validity masks
    close_px: int = 2
    #: sensor origin(s) in the ego frame when the cloud does not carry them, metres
    default_origin_xy: tuple[float, float] = (0.0, 0.0)
    #: accumulated sweeps: "per_sweep" builds each sweep's BEV in its own ego frame (its own
    #: ground, curbs, lane level and ring order) and averages the class evidence of the sweeps
    #: that observed each cell; "merged" runs one front end on the merged cloud
    accumulation: str = "per_sweep"
    #: per_sweep: a sweep's evidence at range r weighs 1 / (1 + r / this), metres
    fusion_range_m: float = 15.0
    #: per_sweep: "mean" (the weighted mean of the sweeps that observed a cell) or "nearest"
    #: (the sweep that observed it from the shortest range decides it)
    fusion: str = "mean"
    #: label ground cells by their surface material too (:func:`material_labels`): the sweep's
    #: own geometric road and walkway returns calibrate what asphalt and walkway look like in
    #: per-laser normalized intensity; where the two differ clearly, ground cells the march left
    #: unknown are labelled road / walkway / other ground by intensity (road also needs road
    #: height), and raised cells the march called walkway but that look like other ground are
    #: other ground. Off when the sweep's road and walkway do not differ (the gate below)
    material_labels: bool = True
    #: the gate: walkway returns at least this much brighter than road returns (median of the
    #: log of the per-laser normalized intensity; 0.4 = x1.5)
    material_min_sep: float = 0.4
    #: a cell is road (walkway) material when its mean log intensity lies within this fraction
    #: of the separation of the road (walkway) median
    material_band: float = 0.3
    #: road material also needs the cell's level at most this above the road returns' level
    #: (cells lower than the road are not excluded), metres
    material_road_tol_m: float = 0.06
    #: cells with fewer ground returns than this are not labelled by material
    material_min_returns: int = 1
    #: walkway material is calibrated on the geometry's walkway returns this close to the road
    #: (other ground on raised returns farther than ``walkway_max_width_m``), metres
    material_calib_m: float = 2.0
    #: the log intensity of a ground return is averaged with its neighbours along the ring (this
    #: many returns in all; an even number uses one more): one return's speckle is ~25 %
    material_smooth_returns: int = 5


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


def _level_reference(ground: GroundModel, cfg: "LidarBEVConfig") -> GroundModel:
    """The surface the road level is measured against (see ``LidarBEVConfig.level_reference``)."""
    if cfg.level_reference == "smooth":
        return smoothed(ground, cfg.level_smooth_m)
    if cfg.level_reference != "low":
        raise ValueError(f"level_reference must be 'smooth' or 'low', got {cfg.level_reference!r}")
    from scipy.ndimage import gaussian_filter, minimum_filter

    size = 2 * int(round(cfg.level_smooth_m / ground.cell_m)) + 1
    smooth = smoothed(ground, cfg.level_smooth_m).height.astype(np.float64)
    # the lowest residual to the smooth surface nearby: on a plane, a crown or a crossfall the
    # residuals are ~0 and the reference is the smooth surface; next to raised ground (which
    # pulls the smooth surface up) it drops back to the road. Only cells with their own
    # ground returns: interpolated cells are guesses
    res = np.where(ground.support, ground.height.astype(np.float64) - smooth, np.inf)
    low = minimum_filter(res, size=size, mode="nearest")
    low = np.where(np.isfinite(low), low, 0.0)
    h = smooth + gaussian_filter(low, 1.0, mode="nearest")
    return GroundModel(h.astype(np.float32), ground.support, ground.cell_m, ground.origin_m, ground.plane)


@dataclass(frozen=True, eq=False)
class MaterialLabels:
    """Ground cells labelled by surface material (:func:`material_labels`), every mask (H, W) bool.

    Attributes
    ----------
    road, walkway : cells whose ground returns look like the sweep's asphalt / walkway
    other : raised ground of neither material (verges, lots, yards); disjoint from the two
    separation : float, walkway minus road median of the log normalized intensity
    """

    road: np.ndarray
    walkway: np.ndarray
    other: np.ndarray
    separation: float


def _at_points(cell_mask: np.ndarray, flat: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(N,) bool: ``cell_mask`` (any shape, flat cell order) at each selected point's cell,
    False at the points not in ``sel`` (e.g. off the canvas)."""
    out = np.zeros(len(flat), bool)
    out[sel] = cell_mask.reshape(-1)[flat[sel]]
    return out


def material_labels(cloud: PointCloud, hroad: np.ndarray, is_ground: np.ndarray, flat: np.ndarray,
                    inside: np.ndarray, road: np.ndarray, walk: np.ndarray, cfg: "LidarBEVConfig", *,
                    resolution: float, origin_xy: tuple[float, float]) -> MaterialLabels | None:
    """Surface material of ground cells from intensity, calibrated on the sweep's own labels.

    Intensity is normalized per laser by the median of that laser's returns on the road the
    geometry found (gain and the slow range fall-off cancel); ``x = log(I / median)``,
    averaged along the ring (``material_smooth_returns``). The road returns give a median
    ``mu_r`` ~ 0, the walkway returns within ``material_calib_m`` of the road their own
    median ``mu_w``, raised returns farther than ``walkway_max_width_m`` from the road the
    median ``mu_o`` of other ground. When ``mu_w - mu_r >= material_min_sep`` the materials
    are told apart per cell by the mean ``x`` of its ground returns (paint, ``x`` >= log 3, is
    left out).

    Parameters
    ----------
    cloud : PointCloud (one sweep, ego frame)
    hroad : (N,) float, height above the road-level reference, metres
    is_ground : (N,) bool
    flat, inside : (N,) int / bool, canvas cell of every point and whether it is on the canvas
    road, walk : (H, W) bool, the geometry's road and walkway
    cfg : LidarBEVConfig
    resolution : float, metres per canvas pixel
    origin_xy : (2,) float, the sensor's position (ego frame), the centre of the ring order

    Returns
    -------
    MaterialLabels, or None when the gate fails (no intensity or ring, too few labelled
    returns, or road and walkway alike).
    """
    if cloud.intensity is None or cloud.ring is None:
        return None
    H, W = road.shape
    n = H * W
    g = inside & is_ground & (cloud.intensity > 0)
    if g.sum() < 200:
        return None
    ring = cloud.ring.astype(np.int64)
    ring = ring - ring.min()
    nr = int(ring.max()) + 1
    on_road = _at_points(road, flat, g)
    on_walk = _at_points(walk, flat, g)
    inten = cloud.intensity.astype(np.float64)
    sel = np.flatnonzero(on_road)
    med, cnt = cell_percentile(ring[sel], inten[sel], nr, 50.0)
    ok_ring = (cnt >= 15) & (med > 0)
    norm = np.where(ok_ring[ring], med[ring], np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.log(inten / norm)
    use = g & np.isfinite(x) & (x < np.log(3.0))
    x = _ring_smooth(cloud, x, use, cfg.material_smooth_returns, origin_xy)
    import cv2

    # walkway calibration: raised returns right behind the road's edge (a sidewalk is 2-4 m
    # wide; farther back the march's walkway may be a verge)
    road_dist_m = cv2.distanceTransform((~road).astype(np.uint8), cv2.DIST_L2, 3) * resolution
    near_edge = _at_points(road_dist_m <= cfg.material_calib_m, flat, g)
    r_x = x[use & on_road]
    w_x = x[use & on_walk & near_edge]
    if len(r_x) < 100 or len(w_x) < 30:
        return None
    mu_r, mu_w = float(np.median(r_x)), float(np.median(w_x))
    sep = mu_w - mu_r
    if sep < cfg.material_min_sep:
        return None
    lvl_r = float(np.median(hroad[use & on_road]))
    # the other ground (verges, lots, yards): raised returns far from the road
    far = _at_points(road_dist_m > cfg.walkway_max_width_m, flat, g)
    o_x = x[use & far & (hroad - lvl_r > cfg.material_road_tol_m)]
    mu_o = float(np.median(o_x)) if len(o_x) >= 30 else np.nan
    f = flat[use]
    cnt_c = np.bincount(f, minlength=n)
    mean_x = np.bincount(f, weights=x[use], minlength=n) / np.maximum(cnt_c, 1)
    mean_h = np.bincount(f, weights=hroad[use], minlength=n) / np.maximum(cnt_c, 1)
    enough = cnt_c >= max(1, cfg.material_min_returns)
    raised = mean_h - lvl_r > cfg.material_road_tol_m
    band = cfg.material_band * sep
    is_r = enough & (np.abs(mean_x - mu_r) <= band) & ~raised
    # raised ground: walkway or other by the nearer median (other only when it differs from
    # the walkway's by half the gate's separation; else raised ground of walkway material is
    # walkway)
    if np.isfinite(mu_o) and abs(mu_w - mu_o) >= 0.5 * cfg.material_min_sep:
        mid = 0.5 * (mu_w + mu_o)
        w_side = (mean_x > mid) if mu_w > mu_o else (mean_x < mid)
        is_w = enough & raised & w_side & (np.abs(mean_x - mu_w) <= band)
        other = enough & raised & ~w_side & (np.abs(mean_x - mu_o) <= band)
    else:
        is_w = enough & raised & (np.abs(mean_x - mu_w) <= band)
        other = np.zeros(n, bool)
    return MaterialLabels(is_r.reshape(H, W), is_w.reshape(H, W), other.reshape(H, W), sep)


def _ring_smooth(cloud: PointCloud, x: np.ndarray, use: np.ndarray, k: int, origin_xy) -> np.ndarray:
    """Running mean of ``x`` over ``k`` consecutive ``use`` returns of the same ring, ordered by
    azimuth around the sensor at ``origin_xy`` (an even ``k`` averages ``k + 1``); a return
    whose window would run past either end of its ring or span more than 2 deg of azimuth
    keeps its own value, as do the entries not in ``use``."""
    if k <= 1:
        return x
    out = x.copy()
    idx = np.flatnonzero(use)
    if len(idx) < 2 * k:
        return out
    az = np.arctan2(cloud.xyz[idx, 1] - origin_xy[1], cloud.xyz[idx, 0] - origin_xy[0])
    ring = cloud.ring[idx].astype(np.int64)
    order = np.lexsort((az, ring))
    v, rg, a = x[idx][order], ring[order], az[order]
    h = k // 2
    cs = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(h, len(v) - h)
    mean = (cs[i + h + 1] - cs[i - h]) / (2 * h + 1)
    ok = (rg[i - h] == rg[i + h]) & (a[i + h] - a[i - h] < np.radians(2.0))
    sm = v.copy()
    sm[i[ok]] = mean[ok]
    out[idx[order]] = sm
    return out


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


def ring_curb_points(cloud: PointCloud, hgt: np.ndarray, cfg: LidarBEVConfig,
                     origin_xy=(0.0, 0.0)) -> np.ndarray:
    """Curb returns found along each laser ring: a height step of a curb's size between
    neighbouring returns of the same ring.

    A ring crossing a curb jumps radially (the raised surface is hit earlier), so the
    two sides often land in cells metres apart; along the ring they are neighbours.
    Each side is the mean of ``k`` consecutive returns that must be flat themselves.

    Returns
    -------
    upper : (N,) bool, True on the upper side of each step
    rises_ccw : (N,) bool, the ground rises counter-clockwise (towards larger azimuth)
        at that step: the sign that tells a left curb from a right one
    ring_key : (N,) int64, sweep * 100000 + ring of every point
    """
    n = len(cloud)
    out = np.zeros(n, bool)
    sign = np.zeros(n, bool)
    xyz = cloud.xyz
    dx = xyz[:, 0] - origin_xy[0]
    dy = xyz[:, 1] - origin_xy[1]
    az = np.arctan2(dy, dx)
    if cloud.ring is not None:
        ring = cloud.ring.astype(np.int64)
    else:
        # no laser index: rings are bands of the elevation angle seen from the sensor
        elev = np.degrees(np.arctan2(xyz[:, 2] - np.median(xyz[:, 2]) - 1.5, np.hypot(dx, dy)))
        ring = np.floor((elev - elev.min()) / 0.4).astype(np.int64)
    sweep = cloud.sweep.astype(np.int64) if cloud.sweep is not None else np.zeros(n, np.int64)
    ring_key = sweep * 100000 + ring
    low = (hgt > -0.3) & (hgt < cfg.curb_max_m + 0.15)
    idx = np.flatnonzero(low)
    if len(idx) < 10:
        return out, sign, ring_key
    order = idx[np.lexsort((az[idx], ring[idx], sweep[idx]))]
    h = hgt[order].astype(np.float64)
    key = sweep[order] * 100000 + ring[order]
    a = az[order]
    k = 2
    m = len(order)
    if m < 2 * k + 2:
        return out, sign, ring_key
    # left group: i-k+1..i, right group: i+1..i+k, all in the same ring and close in azimuth
    cs = np.concatenate([[0.0], np.cumsum(h)])
    i = np.arange(k - 1, m - k)
    left = (cs[i + 1] - cs[i + 1 - k]) / k
    right = (cs[i + 1 + k] - cs[i + 1]) / k
    same = key[i + 1 - k] == key[i + k]
    gap = np.abs(np.angle(np.exp(1j * (a[i + k] - a[i + 1 - k]))))
    same &= gap < np.radians(3.0)
    from numpy.lib.stride_tricks import sliding_window_view

    win = sliding_window_view(h, k)  # win[j] = h[j:j+k]
    spread_l = np.ptp(win[i + 1 - k], axis=1)
    spread_r = np.ptp(win[i + 1], axis=1)
    flat = (spread_l < 0.05) & (spread_r < 0.05)
    d = right - left
    step = same & flat & (np.abs(d) >= cfg.curb_min_m) & (np.abs(d) <= cfg.curb_max_m)
    up_right = step & (d > 0)
    up_left = step & (d < 0)
    out[order[i[up_right] + 1]] = True
    sign[order[i[up_right] + 1]] = True
    out[order[i[up_left]]] = True
    return out, sign, ring_key


def link_curbs(frame: EgoFrame, xy: np.ndarray, rises_ccw: np.ndarray, ring_key: np.ndarray, *,
               max_link_m: float, thickness: int = 2) -> np.ndarray:
    """Join curb detections of neighbouring rings into curb lines on the BEV canvas.

    One ring gives one detection per curb crossing, so rays between rings would slip
    through a curb made of dots. Each detection is linked to its nearest detections on
    *other* rings that rise the same way (a left curb never links to a right curb
    across the road) and lie within ``max_link_m``.

    Returns (H, W) bool.
    """
    import cv2
    from scipy.spatial import cKDTree

    H, W = frame.shape
    out = np.zeros((H, W), np.uint8)
    uv = frame.to_pixel(xy) - 0.5  # OpenCV pixel centres
    for side in (False, True):
        sel = np.flatnonzero(rises_ccw == side)
        if len(sel) < 2:
            continue
        tree = cKDTree(xy[sel])
        dist, nb = tree.query(xy[sel], k=min(6, len(sel)), distance_upper_bound=max_link_m)
        for col in range(1, dist.shape[1]):
            ok = np.isfinite(dist[:, col])
            a = np.flatnonzero(ok)
            b = nb[ok, col]
            other_ring = ring_key[sel[a]] != ring_key[sel[b]]
            a, b = a[other_ring], b[other_ring]
            # at most the two nearest other-ring links per detection
            for ia, ib in zip(a, b):
                p = uv[sel[ia]]
                q = uv[sel[ib]]
                cv2.line(out, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))),
                         1, thickness)
    return out.astype(bool)


_NONE, _ROAD, _RAISED = 0, 1, 2


def _march(level: np.ndarray, has_ground: np.ndarray, obst: np.ndarray, curb: np.ndarray, init: float,
           cfg: "LidarBEVConfig") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """March outwards along every azimuth, tracking the ground level between sparse rings.

    Each ray starts on the road at the level of the vehicle's lane. At every polar bin
    with ground returns the bin's level is compared with the running level of the
    current surface (the tolerance grows with the gap since the last return, up to a
    cap): a rise of a curb's height leaves the road for raised ground (walkway within
    ``walkway_max_width_m`` of the curb), a drop of a curb's height comes back down to
    road. Between two returns on the same surface every bin is that surface (the fill
    between rings), up to ``max_gap_m``. Where the surface changes inside a gap, the boundary is the curb line
    crossing the gap when one was seen; otherwise each side is extended by at most
    ``max_fill_m`` and the middle stays unknown. An obstacle ends the ray: the ground
    under and behind it is unknown.
    Curb detections alone never change the surface: a false curb on flat road is harmless.

    Returns
    -------
    road, walkway, known : (n_azimuth, n_range) bool
    """
    na, nr = level.shape
    step = cfg.range_step_m
    road = np.zeros((na, nr), bool)
    walk = np.zeros((na, nr), bool)
    known = np.zeros((na, nr), bool)
    events = has_ground | obst | curb
    max_fill = max(1, int(round(cfg.max_fill_m / step)))
    walk_bins = int(round(cfg.walkway_max_width_m / step))
    known_bins = int(round(cfg.raised_known_m / step))
    max_gap = max(1, int(round(cfg.max_gap_m / step)))
    drift, max_rise = cfg.level_drift_per_m, cfg.walkway_max_rise_m
    drift_max = cfg.level_drift_max_m
    step0 = cfg.curb_step_m
    # the surface level follows slowly, so a curb sampled as a ramp of small steps (near
    # range, a return every half metre) still adds up to a step
    rate = cfg.level_rate
    for a in range(na):
        bins = np.flatnonzero(events[a]).tolist()
        if not bins:
            continue
        lv_row = level[a]
        g_row, o_row, c_row = has_ground[a], obst[a], curb[a]
        rrow, wrow, krow = road[a], walk[a], known[a]
        state, lvl, last, curb_at, raised_from = _ROAD, init, -1, -1, 0

        def fill(lo, hi, st):
            if hi < lo:
                return
            if st == _ROAD:
                rrow[lo:hi + 1] = True
                krow[lo:hi + 1] = True
            elif st == _RAISED:
                top = min(hi, raised_from + walk_bins)
                if top >= lo:
                    wrow[lo:top + 1] = True
                # raised ground far behind its curb may be anything (a verge, a lot, another
                # street on a slope): known only near the curb
                top = min(hi, raised_from + known_bins)
                if top >= lo:
                    krow[lo:top + 1] = True
            elif cfg.unlabelled_known:
                krow[lo:hi + 1] = True

        for i in bins:
            if o_row[i]:
                # the surface runs on to the obstacle's foot when the gap is short; what is
                # under and behind the obstacle is unknown (the ray ends here)
                fill(last + 1, min(i - 1, last + max_fill), state)
                break
            if not g_row[i]:
                if c_row[i]:
                    curb_at = i
                continue
            lv = float(lv_row[i])
            # a step smaller than a curb's continues the current surface (and updates its level)
            thr = step0 + min(drift * (i - last) * step, drift_max)
            if curb_at > last:
                # a curb return between the two bins: a smaller step is enough
                thr = max(thr * cfg.curb_hint_factor, cfg.curb_hint_min_m)
            d = lv - lvl
            if d > max_rise or d < -max_rise:
                new = _NONE
            elif state == _ROAD:
                new = _RAISED if d > thr else (_ROAD if d >= -thr else _NONE)
            else:  # raised or unlabelled ground: a drop of a curb's height comes down to road
                # coming back down needs a clear drop that lands near the vehicle's road level
                back = d < -thr * cfg.reentry_factor and abs(lv - init) <= cfg.reentry_tol_m
                new = _ROAD if back else state
            if new == state and (i - last) <= max_gap:
                fill(last + 1, i, state)
                lvl = (1 - rate) * lvl + rate * lv
            elif new == state:
                # too long a gap to vouch for: extend both ends, leave the middle unknown
                fill(last + 1, last + max_fill, state)
                fill(i - max_fill, i, state)
                lvl = (1 - rate) * lvl + rate * lv
            else:
                if curb_at > last:
                    b_old, b_new = curb_at, curb_at + 1
                else:
                    half = min((i - last) // 2, max_fill)
                    b_old, b_new = last + half, i - half
                fill(last + 1, b_old, state)
                if new == _RAISED:
                    raised_from = b_new
                state, lvl = new, lv
                fill(b_new, i, state)
            last, curb_at = i, -1
    return road, walk, known


def polar_labels(

xyz: np.ndarray, hgt: np.ndarray, hroad: np.ndarray, is_curb_point: np.ndarray,
                 origin_xy, *, cfg: LidarBEVConfig, curb_cells: np.ndarray | None = None,
                 frame: EgoFrame | None = None) -> dict[str, np.ndarray]:
    """Road, walkway and validity along every azimuth from one sensor origin.

    Parameters
    ----------
    xyz : (N, 3) ego-frame points of one sweep
    hgt : (N,) height above the ground surface (obstacles)
    hroad : (N,) height above the road-level surface (road vs raised ground)
    is_curb_point : (N,) bool, a curb return
    origin_xy : (2,) sensor position in the ego frame
    curb_cells, frame : optional (H, W) bool curb raster on ``frame``; polar bins whose
        centre falls on a curb cell are barriers too (curb lines between rings)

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
    a_bin, r_bin, h, hr = a_bin[keep], r_bin[keep], hgt[keep], hroad[keep]
    curb_pt = is_curb_point[keep]
    flat = a_bin * nr + r_bin
    n = na * nr
    is_obst = (h > cfg.obstacle_min_m) & (h < cfg.obstacle_max_m)

    def count(mask):
        return np.bincount(flat[mask], minlength=n).reshape(na, nr)

    obstc = count(is_obst)
    curbc = count(curb_pt & ~is_obst)
    if curb_cells is not None:
        ac = (np.arange(na) + 0.5) / na * 2 * np.pi - np.pi
        rcen = (np.arange(nr) + 0.5) * cfg.range_step_m
        bx = origin_xy[0] + np.cos(ac)[:, None] * rcen[None, :]
        by = origin_xy[1] + np.sin(ac)[:, None] * rcen[None, :]
        rcb = frame.rowcol(np.stack([bx, by], -1))
        H, W = frame.shape
        okb = (rcb[..., 0] >= 0) & (rcb[..., 0] < H) & (rcb[..., 1] >= 0) & (rcb[..., 1] < W)
        on = np.zeros((na, nr), bool)
        on[okb] = curb_cells[rcb[..., 0][okb], rcb[..., 1][okb]]
        curbc = curbc + on
    # mean road-relative level of the ground-ish returns of every bin
    gsel = (hr > -0.3) & (hr < cfg.walkway_max_rise_m) & ~is_obst
    gcnt = count(gsel)
    gsum = np.bincount(flat[gsel], weights=hr[gsel], minlength=n).reshape(na, nr)
    if cfg.azimuth_fill_bins > 0:
        # empty bins take the returns of their azimuth neighbours (circular), own bins keep theirs
        k = cfg.azimuth_fill_bins
        nsum = sum(np.roll(gsum, d, 0) for d in range(-k, k + 1))
        ncnt = sum(np.roll(gcnt, d, 0) for d in range(-k, k + 1))
        empty = gcnt == 0
        gsum = np.where(empty, nsum, gsum)
        gcnt = np.where(empty, ncnt, gcnt)
    level = np.where(gcnt > 0, gsum / np.maximum(gcnt, 1), np.nan)

    idx = np.arange(nr)[None, :]
    obst = obstc >= cfg.obstacle_min_points
    curb = curbc > 0

    # the road level starts at the vehicle's own lane: returns just ahead of and behind it
    lane = ((np.abs(dy) < cfg.lane_half_width_m) & (np.abs(dx) < cfg.min_range_m + 8.0) & keep
            & (np.abs(hgt) < 0.25))
    init = float(np.median(hroad[lane])) if lane.sum() >= 5 else 0.0
    road, walkway, known = _march(level, gcnt > 0, obst, curb, init, cfg)

    # validity: what the march could label (fills between returns, obstacles) and the
    # vehicle's own footprint; long gaps where the surface changed stay unknown
    foot = idx * cfg.range_step_m < cfg.min_range_m
    valid = known | foot
    road |= foot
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
    cfg = config or LidarBEVConfig()
    frame = frame or EgoFrame.square(100.0, 0.5)
    if cfg.fusion not in ("mean", "nearest"):
        raise ValueError(f"fusion must be 'mean' or 'nearest', got {cfg.fusion!r}")
    if cfg.accumulation not in ("per_sweep", "merged"):
        raise ValueError(f"accumulation must be 'per_sweep' or 'merged', got {cfg.accumulation!r}")
    n_sweeps = 0 if cloud.sweep is None else len(np.unique(cloud.sweep))
    moved = cloud.sweep_poses is not None and (n_sweeps > 1 or not np.allclose(cloud.sweep_poses[0], np.eye(4)))
    if cfg.accumulation == "per_sweep" and moved:
        return _per_sweep_bev(cloud, frame, cfg, classes)
    return _single_bev(cloud, frame, cfg, classes)


def _per_sweep_bev(cloud: PointCloud, frame: EgoFrame, cfg: LidarBEVConfig, classes) -> LidarBEV:
    """Each sweep's BEV in its own ego frame, warped into the current one; per cell the class
    evidence is the mean over the sweeps that observed it weighted by ``1 / (1 + range /
    fusion_range_m)`` (``fusion="mean"``) or that of the sweep observing it from the shortest
    range (``fusion="nearest"``), valid where any sweep observed it.

    Statistics, ground, barriers and marking segments are those of the current sweep (the
    one whose pose is closest to the current ego frame)."""
    from ..geometry import Pose2D, pixel_transform, warp_layers

    P = frame.pixel_from_ego()
    poses = cloud.sweep_poses
    current = int(np.argmin([np.linalg.norm(m[:2, 3]) + abs(np.arctan2(m[1, 0], m[0, 0])) for m in poses]))
    c = frame.pixel_centers_ego()
    acc = cnt = None
    base = None
    for s in range(len(poses)):
        sel = cloud.sweep == s
        if not np.any(sel):
            continue
        inv = np.linalg.inv(poses[s])
        xyz = cloud.xyz[sel].astype(np.float64) @ inv[:3, :3].T + inv[:3, 3]
        org = cloud.origins[s] @ inv[:3, :3].T + inv[:3, 3] if cloud.origins is not None else np.zeros(3)
        own = PointCloud(xyz.astype(np.float32), None if cloud.intensity is None else cloud.intensity[sel],
                         None if cloud.ring is None else cloud.ring[sel], 0, None, org[None])
        out = _single_bev(own, frame, cfg, classes)
        M = pixel_transform(P, Pose2D.from_matrix(poses[s]), P)
        # near returns are denser and their labels more reliable: weight by range
        w = out.raster.valid / (1.0 + np.hypot(c[..., 0] - org[0], c[..., 1] - org[1]) / cfg.fusion_range_m)
        val = warp_layers(w.astype(np.float32), M, frame.shape, interpolation="nearest")
        if cfg.fusion == "nearest":
            # the largest weight is the shortest range: that sweep decides the cell alone
            lay = warp_layers(out.raster.layers, M, frame.shape, interpolation="nearest")
            if acc is None:
                acc, cnt = lay * (val > 0), val
            else:
                acc = np.where((val > cnt)[None], lay, acc)
                cnt = np.maximum(cnt, val)
        else:
            lay = warp_layers(out.raster.layers * w, M, frame.shape, interpolation="nearest")
            acc, cnt = (lay, val) if acc is None else (acc + lay, cnt + val)
        if s == current or base is None:
            base = out
    if cfg.fusion == "nearest":
        # acc holds the deciding sweep's evidence itself: divide by 1 where observed
        cnt = np.where(cnt > 0, 1.0, 0.0).astype(np.float32)
    raster = BEVRaster((acc / np.maximum(cnt, 1e-6)).astype(np.float32), tuple(classes), frame, cnt > 0)
    return LidarBEV(raster, base.stats, base.ground, base.obstacle, base.curb, base.markings, len(cloud))


def _single_bev(cloud: PointCloud, frame: EgoFrame, cfg: LidarBEVConfig, classes) -> LidarBEV:
    import cv2

    xyz = cloud.xyz
    origins = cloud.origins if cloud.origins is not None else np.array([[*cfg.default_origin_xy, 0.0]])
    sweep = cloud.sweep if cloud.sweep is not None else np.zeros(len(xyz), np.int16)
    ground = estimate_ground(xyz, config=cfg.ground, origin_xy=tuple(origins[0, :2]))
    hgt = ground.height_above(xyz)
    is_ground = np.abs(hgt) < cfg.ground_tol_m
    # heights above a strongly smoothed ground: slopes gone, curb steps kept
    level_ref = _level_reference(ground, cfg)
    hroad = level_ref.height_above(xyz)

    curb = _curb_cells(frame, xyz, hgt, cfg)
    flat, inside = _cell_index(frame, xyz[:, :2])
    curb_pt = _at_points(curb, flat, inside)
    ring_curb, rises_ccw, ring_key = ring_curb_points(cloud, hgt, cfg, tuple(origins[0, :2]))
    curb_pt |= ring_curb
    rc = np.flatnonzero(ring_curb)
    curb |= link_curbs(frame, xyz[rc, :2], rises_ccw[rc], ring_key[rc], max_link_m=cfg.curb_link_m)

    H, W = frame.shape

    def sweep_passes(level_h):
        road = np.zeros((H, W), bool)
        walk = np.zeros((H, W), bool)
        valid = np.zeros((H, W), bool)
        for s in range(len(origins)):
            m = sweep == s
            if not np.any(m):
                continue
            pol = polar_labels(xyz[m], hgt[m], level_h[m], curb_pt[m], origins[s, :2], cfg=cfg,
                               curb_cells=curb, frame=frame)
            cart = _to_cartesian(frame, pol, origins[s, :2], cfg)
            road |= cart["road"]
            walk |= cart["walkway"]
            valid |= cart["valid"]
        return road, walk, valid

    road, walk, valid = sweep_passes(hroad)
    for _ in range(cfg.level_passes - 1):
        # refit the level reference to the road returns found so far: the road becomes
        # ~0 everywhere, raised ground a curb's height up, and the next pass is sharper
        on_road = _at_points(road, flat, inside) & (np.abs(hgt) < cfg.obstacle_min_m)
        if on_road.sum() < 50:
            break
        ref = fit_surface(xyz[on_road], like=level_ref, sigma_m=cfg.road_surface_sigma_m)
        hroad = ref.height_above(xyz)
        road, walk, valid = sweep_passes(hroad)

    obst_pts = inside & (hgt > cfg.obstacle_min_m) & (hgt < cfg.obstacle_max_m)
    obst_n = np.bincount(flat[obst_pts], minlength=H * W)
    obstacle = (obst_n >= 1).reshape(H, W)
    if cfg.close_px > 0:
        k = _disk(cfg.close_px)
        valid = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        road_c = cv2.morphologyEx(road.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        road = (road_c & valid & ~obstacle) | road
        walk = cv2.morphologyEx(walk.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool) & valid
    walk &= ~road
    if cfg.material_labels:
        mat = material_labels(cloud, hroad, is_ground, flat, inside, road, walk, cfg,
                              resolution=frame.resolution, origin_xy=tuple(origins[0, :2]))
        if mat is not None:
            # material only adds what the march left unknown, except that the march's walkway
            # of other-ground material stops being walkway (it stays observed)
            new = ~valid & (mat.road | mat.walkway | mat.other)
            road = road | (new & mat.road)
            walk = (walk & ~mat.other) | (new & mat.walkway)
            valid = valid | new
    if cfg.walls_valid:
        # tall vertical structure (walls, building fronts, poles): certainly not drivable,
        # and it outlines the street for the matcher
        tall_pts = inside & (hgt >= cfg.obstacle_max_m) & (hgt < cfg.wall_max_m)
        tall_n = np.bincount(flat[tall_pts], minlength=H * W)
        wall = ((obst_n >= 2) & (tall_n >= 2)).reshape(H, W) & ~road
        valid = valid | wall

    paint_score = normalize_intensity(cloud, hgt, is_ground, cfg=cfg.markings)
    stats = _cell_stats(frame, cloud, hgt, ground, is_ground, paint_score)
    marks = detect_markings(stats, road, frame=frame, config=cfg.markings, boundary=curb | (valid & ~road))

    layers = np.zeros((len(classes), H, W), np.float32)
    evidence = {"drivable_area": road, "walkway": walk, "divider": marks.layer("divider"),
                "ped_crossing": marks.layer("ped_crossing"), "stop_line": marks.layer("stop_line")}
    for i, c in enumerate(classes):
        if c in evidence:
            layers[i] = evidence[c]
    raster = BEVRaster(layers, tuple(classes), frame, valid)
    return LidarBEV(raster, stats, ground, obstacle, curb, marks, len(xyz))
