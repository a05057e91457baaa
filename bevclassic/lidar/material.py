"""Surface material: ground cells labelled road / walkway / other by their intensity.

The march's own road and walkway returns calibrate what asphalt and walkway look like
in per-laser normalized intensity (:func:`material_labels`); where the two differ
clearly, ground cells the march left unknown become road / walkway / other ground by
material, and walkway that looks like other ground is dropped. A sweep whose sidewalk
looks like its asphalt keeps the geometry alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._cells import at_points
from .ground import cell_percentile
from .io import PointCloud

__all__ = ["MaterialConfig", "MaterialLabels", "material_labels"]


@dataclass
class MaterialConfig:
    """Options of :func:`material_labels` (``LidarBEVConfig.material``)."""

    #: label ground cells by their surface material too (:func:`material_labels`): the sweep's
    #: own geometric road and walkway returns calibrate what asphalt and walkway look like in
    #: per-laser normalized intensity; where the two differ clearly, ground cells the march left
    #: unknown are labelled road / walkway / other ground by intensity (road also needs road
    #: height), and raised cells the march called walkway but that look like other ground are
    #: other ground. Off when the sweep's road and walkway do not differ (the gate below)
    enabled: bool = True
    #: the gate: walkway returns at least this much brighter than road returns (median of the
    #: log of the per-laser normalized intensity; 0.4 = x1.5)
    min_sep: float = 0.4
    #: a cell is road (walkway) material when its mean log intensity lies within this fraction
    #: of the separation of the road (walkway) median
    band: float = 0.3
    #: road material also needs the cell's level at most this above the road returns' level
    #: (cells lower than the road are not excluded), metres
    road_tol_m: float = 0.06
    #: cells with fewer ground returns than this are not labelled by material
    min_returns: int = 1
    #: walkway material is calibrated on the geometry's walkway returns this close to the road
    #: (other ground on raised returns farther than ``walkway_max_width_m``), metres
    calib_m: float = 2.0
    #: the log intensity of a ground return is averaged with its neighbours along the ring (this
    #: many returns in all; an even number uses one more): one return's speckle is ~25 %
    smooth_returns: int = 5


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


def material_labels(cloud: PointCloud, hroad: np.ndarray, is_ground: np.ndarray, flat: np.ndarray,
                    inside: np.ndarray, road: np.ndarray, walk: np.ndarray, cfg: MaterialConfig, *,
                    resolution: float, origin_xy: tuple[float, float],
                    walkway_max_width_m: float) -> MaterialLabels | None:
    """Surface material of ground cells from intensity, calibrated on the sweep's own labels.

    Intensity is normalized per laser by the median of that laser's returns on the road the
    geometry found (gain and the slow range fall-off cancel); ``x = log(I / median)``,
    averaged along the ring (``smooth_returns``). The road returns give a median
    ``mu_r`` ~ 0, the walkway returns within ``calib_m`` of the road their own
    median ``mu_w``, raised returns farther than ``walkway_max_width_m`` (the march's) from
    the road the median ``mu_o`` of other ground. When ``mu_w - mu_r >= min_sep`` the materials
    are told apart per cell by the mean ``x`` of its ground returns (paint, ``x`` >= log 3, is
    left out).

    Parameters
    ----------
    cloud : PointCloud (one sweep, ego frame)
    hroad : (N,) float, height above the road-level reference, metres
    is_ground : (N,) bool
    flat, inside : (N,) int / bool, canvas cell of every point and whether it is on the canvas
    road, walk : (H, W) bool, the geometry's road and walkway
    cfg : MaterialConfig
    resolution : float, metres per canvas pixel
    origin_xy : (2,) float, the sensor's position (ego frame), the centre of the ring order
    walkway_max_width_m : the march's walkway width: raised returns farther from the road
        calibrate the other ground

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
    on_road = at_points(road, flat, g)
    on_walk = at_points(walk, flat, g)
    inten = cloud.intensity.astype(np.float64)
    sel = np.flatnonzero(on_road)
    med, cnt = cell_percentile(ring[sel], inten[sel], nr, 50.0)
    ok_ring = (cnt >= 15) & (med > 0)
    norm = np.where(ok_ring[ring], med[ring], np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.log(inten / norm)
    use = g & np.isfinite(x) & (x < np.log(3.0))
    x = _ring_smooth(cloud, x, use, cfg.smooth_returns, origin_xy)
    import cv2

    # walkway calibration: raised returns right behind the road's edge (a sidewalk is 2-4 m
    # wide; farther back the march's walkway may be a verge)
    road_dist_m = cv2.distanceTransform((~road).astype(np.uint8), cv2.DIST_L2, 3) * resolution
    near_edge = at_points(road_dist_m <= cfg.calib_m, flat, g)
    r_x = x[use & on_road]
    w_x = x[use & on_walk & near_edge]
    if len(r_x) < 100 or len(w_x) < 30:
        return None
    mu_r, mu_w = float(np.median(r_x)), float(np.median(w_x))
    sep = mu_w - mu_r
    if sep < cfg.min_sep:
        return None
    lvl_r = float(np.median(hroad[use & on_road]))
    # the other ground (verges, lots, yards): raised returns far from the road
    far = at_points(road_dist_m > walkway_max_width_m, flat, g)
    o_x = x[use & far & (hroad - lvl_r > cfg.road_tol_m)]
    mu_o = float(np.median(o_x)) if len(o_x) >= 30 else np.nan
    f = flat[use]
    cnt_c = np.bincount(f, minlength=n)
    mean_x = np.bincount(f, weights=x[use], minlength=n) / np.maximum(cnt_c, 1)
    mean_h = np.bincount(f, weights=hroad[use], minlength=n) / np.maximum(cnt_c, 1)
    enough = cnt_c >= max(1, cfg.min_returns)
    raised = mean_h - lvl_r > cfg.road_tol_m
    band = cfg.band * sep
    is_r = enough & (np.abs(mean_x - mu_r) <= band) & ~raised
    # raised ground: walkway or other by the nearer median (other only when it differs from
    # the walkway's by half the gate's separation; else raised ground of walkway material is
    # walkway)
    if np.isfinite(mu_o) and abs(mu_w - mu_o) >= 0.5 * cfg.min_sep:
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
