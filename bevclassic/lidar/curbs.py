"""Curbs: height steps of a curb's size, in the cells and along the laser rings.

A ring crossing a curb jumps radially (the raised surface is hit earlier), so the two
sides of a curb often land in cells metres apart while they are neighbours along the
ring: :func:`ring_curb_points` finds the steps along each ring, :func:`link_curbs` joins
the detections of neighbouring rings into curb lines, and :func:`curb_cells` adds the
steps inside a cell and between neighbouring cells. Heights are above the ground
surface (:mod:`.ground`), so slopes and crests do not look like steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import EgoFrame
from .ground import cell_percentile
from .io import PointCloud

__all__ = ["CurbConfig", "curb_cells", "ring_curb_points", "link_curbs"]


@dataclass
class CurbConfig:
    """Options of the curb detectors (``LidarBEVConfig.curbs``)."""

    #: a height step in this range inside a cell or between neighbour cells is a curb, metres
    min_m: float = 0.07
    max_m: float = 0.4
    #: curb detections of neighbouring rings closer than this are joined into a curb line, metres
    link_m: float = 6.0


def curb_cells(frame: EgoFrame, xyz: np.ndarray, hgt: np.ndarray, cfg: CurbConfig) -> np.ndarray:
    """Cells holding a height step of a curb's size (inside the cell or towards a neighbour)."""
    H, W = frame.shape
    n = H * W
    flat, inside = frame.flat_index(xyz[:, :2])
    low = inside & (hgt > -0.4) & (hgt < cfg.max_m + 0.1)
    # heights above the ground surface, so slopes and crests do not look like steps
    f, z = flat[low], hgt[low].astype(np.float64)
    p10, cnt = cell_percentile(f, z, n, 10.0)
    p90, _ = cell_percentile(f, z, n, 90.0)
    med, _ = cell_percentile(f, z, n, 50.0)
    spread = p90 - p10
    enough = cnt >= 4
    with np.errstate(invalid="ignore"):
        inner = enough & (spread >= cfg.min_m) & (spread <= cfg.max_m)
    inner = inner.reshape(H, W)
    med = np.where(cnt >= 3, med, np.nan).reshape(H, W)
    step = np.zeros((H, W), bool)
    for dr, dc in ((0, 1), (1, 0)):
        a = med[: H - dr, : W - dc]
        b = med[dr:, dc:]
        with np.errstate(invalid="ignore"):
            d = np.abs(a - b)
            s = (d >= cfg.min_m * 1.3) & (d <= cfg.max_m)
        # mark the upper side: the curb face belongs to the raised part
        up_a = s & (a > b)
        up_b = s & (b >= a)
        step[: H - dr, : W - dc] |= up_a
        step[dr:, dc:] |= up_b
    return inner | step


def ring_curb_points(cloud: PointCloud, hgt: np.ndarray, cfg: CurbConfig,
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
    low = (hgt > -0.3) & (hgt < cfg.max_m + 0.15)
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
    step = same & flat & (np.abs(d) >= cfg.min_m) & (np.abs(d) <= cfg.max_m)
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
    uv = frame.to_cv(xy)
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
