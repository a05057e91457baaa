"""Painted road markings from lidar intensity.

Raw intensity depends on the laser (each beam has its own gain) and on range, so a
fixed threshold finds almost nothing. Ground returns are normalized per laser and
range bin with robust statistics (median and MAD): paint is what is much brighter
than the asphalt seen by the *same* laser at the *same* range. Paint cells then
become classes by shape:

* ``ped_crossing``: dense paint over an area at least a few metres wide (stripes);
* ``stop_line``: a short solid bar transverse to the vehicle's heading;
* ``divider``: the remaining long thin lines (probabilistic Hough with gaps, for dashes).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import option
from ..geometry import EgoFrame
from .ground import cell_percentile
from .io import PointCloud

__all__ = ["MarkingConfig", "Markings", "normalize_intensity", "detect_markings"]


@dataclass
class MarkingConfig:
    """Options of the marking detector."""

    #: range bins of the per-laser normalisation, metres
    range_bin_m: float = option(5.0, gt=0)  # 0: "negative dimensions are not allowed" traceback
    #: a ground return this many robust sigmas above its laser/range median is paint
    paint_sigma: float = 6.0
    #: ... and at least this many times the median intensity
    paint_ratio: float = 3.0
    #: paint is searched this far (pixels) around the road found by the geometry, which
    #: misses some road (markings are on the road, not on sidewalks far from it)
    road_margin_px: int = option(2, ge=0, le=256)  # a dilation kernel: 10^6 asked for 3.6 TiB
    #: dense-paint window (pixels) and density for crossings
    crossing_window_px: int = option(7, ge=1, le=256)  # a box filter: 10^6 ran 113 s, 2.1 GB
    crossing_density: float = 0.3
    crossing_min_px: int = 25
    #: a crossing holds at least this many separate paint blobs, and paint covers at most
    #: this fraction of it (stripes and gaps; a solid patch is an arrow or a stop bar)
    crossing_min_stripes: int = 2
    crossing_max_fill: float = 0.75
    #: ... and its paint is this wide in its narrowest direction, metres (a crossing is
    #: 3-4 m deep and spans the road; a double centre line is ~1 m wide however long)
    crossing_min_width_m: float = 2.5
    #: Hough segments: votes, minimum length (px), largest gap bridged (px; 12 m: the ring
    #: spacing of a 32-beam lidar at ~30 m, checked by ``divider_fill``)
    hough_votes: int = 6
    divider_min_px: int = 8
    divider_gap_px: int = 24
    #: paint lines this close to the road's edge (a curb or observed non-road) are edge
    #: lines, which the map classes do not count as dividers (nuScenes, the synthetic
    #: towns), metres; 0 keeps them
    edge_line_m: float = 1.2
    #: a divider segment: of the cells along it (+-1 px) that have ground returns, at least
    #: this fraction is paint (a dashed line: 1/3; a line through scattered bright returns is
    #: mostly asphalt);
    #: this lets the Hough gap bridge sparse rings without inventing lines
    divider_fill: float = 0.25
    #: stop lines: within this angle of the ego's lateral axis, degrees, and this long, px
    stop_max_angle_deg: float = 20.0
    stop_min_px: int = 5
    stop_max_px: int = 24
    #: fraction of a stop-line segment's pixels that must be paint (solid, not dashed)
    stop_fill: float = 0.7
    #: class evidence of the marking layers: "lines" (1 on every pixel of an accepted divider
    #: segment or crossing region) or "expected": 1 on the paint returns of an accepted segment
    #: or region, 0 on the cells along it whose ground returns are asphalt, and, on the cells
    #: along it that no ground return reached, the fraction of its observed cells that are paint
    #: (a dashed line ~1/3, a solid line ~1, zebra stripes ~1/2): the 0.5 m map lines are thin
    #: and a ring samples a line in a few cells, so drawing the whole segment claims paint in
    #: the gaps of dashes and stripes that nobody saw
    evidence: str = "expected"


@dataclass(frozen=True, eq=False)
class Markings:
    """Marking evidence on the BEV canvas: (H, W) bool layers and the line segments.

    ``segments``: (K, 4) int array of x0, y0, x1, y1 in pixel columns/rows (OpenCV).
    ``evidence``: float32 (H, W) class evidence in [0, 1] per marking class (see
    ``MarkingConfig.evidence``); the bool layers are ``evidence >= 0.5`` with ``"expected"``.
    """

    paint: np.ndarray
    divider: np.ndarray
    ped_crossing: np.ndarray
    stop_line: np.ndarray
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), int))
    evidence: dict = field(default_factory=dict)

    def layer(self, name: str) -> np.ndarray:
        """Float evidence of ``name`` (``divider``, ``ped_crossing``, ``stop_line``)."""
        if name in self.evidence:
            return self.evidence[name]
        return getattr(self, name).astype(np.float32)


def normalize_intensity(cloud: PointCloud, hgt: np.ndarray, is_ground: np.ndarray, *,
                        cfg: MarkingConfig) -> np.ndarray:
    """Per-point paint score: (intensity - laser/range median) / robust sigma; 0 off the ground.

    Returns
    -------
    (N,) float32; NaN-free. Only ground returns get a non-zero score.
    """
    n = len(cloud)
    score = np.zeros(n, np.float32)
    if cloud.intensity is None or not np.any(is_ground):
        return score
    inten = cloud.intensity.astype(np.float64)
    r = np.hypot(cloud.xyz[:, 0], cloud.xyz[:, 1])
    rb = np.minimum((r / cfg.range_bin_m).astype(int), 63)
    ring = cloud.ring.astype(int) if cloud.ring is not None else np.zeros(n, int)
    ring = ring - ring.min()
    group = ring * 64 + rb
    ng = int(group.max()) + 1
    g = np.flatnonzero(is_ground)
    med, cnt = cell_percentile(group[g], inten[g], ng, 50.0)
    dev = np.abs(inten[g] - med[group[g]])
    mad, _ = cell_percentile(group[g], dev, ng, 50.0)
    # groups with few returns borrow the laser-wide statistics
    ring_med, _ = cell_percentile(ring[g], inten[g], int(ring.max()) + 1, 50.0)
    few = cnt < 20
    ring_of_group = np.arange(ng) // 64
    med = np.where(few, ring_med[np.minimum(ring_of_group, len(ring_med) - 1)], med)
    m = med[group[g]]
    sigma = 1.4826 * np.nan_to_num(mad[group[g]], nan=1.0) + 0.05 * np.nan_to_num(m, nan=1.0) + 1e-3 * inten.max()
    # all-zero intensities (a sensor that gives none): 0 / 0, a RuntimeWarning printed; NaN scores 0 below
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (inten[g] - m) / sigma
    bright = inten[g] >= cfg.paint_ratio * np.nan_to_num(m, nan=np.inf)
    score[g] = np.where(np.isfinite(z) & bright, z, np.minimum(np.nan_to_num(z), 0.0))
    return score


def _line_fill(x0, y0, x1, y1, paint3: np.ndarray, seen3: np.ndarray) -> float:
    """Fraction of the observed cells along a segment (+-1 px) that are paint."""
    n = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
    cols = np.linspace(x0, x1, n).round().astype(int)
    rows = np.linspace(y0, y1, n).round().astype(int)
    seen = seen3[rows, cols]
    return float(paint3[rows, cols][seen].mean()) if seen.any() else 0.0


def detect_markings(stats, road: np.ndarray, *, frame: EgoFrame, config: MarkingConfig | None = None,
                    boundary: np.ndarray | None = None) -> Markings:
    """Paint cells -> divider / crossing / stop-line layers (all (H, W) bool) and, with
    ``config.evidence == "expected"``, their float32 class evidence (``Markings.evidence``).

    ``boundary``: optional (H, W) bool, cells known to be the road's edge or beyond it
    (curbs, observed non-road); dividers within ``edge_line_m`` of it are edge lines.
    """
    import cv2

    cfg = config or MarkingConfig()
    if cfg.evidence not in ("lines", "expected"):
        raise ValueError(f"markings evidence must be 'lines' or 'expected', got {cfg.evidence!r}")
    H, W = frame.shape
    with np.errstate(invalid="ignore"):
        paint_pts = np.nan_to_num(stats.paint_score, nan=0.0) >= cfg.paint_sigma
    k = 2 * cfg.road_margin_px + 1
    near_road = cv2.dilate(road.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    paint = paint_pts & near_road
    empty = np.zeros((H, W), bool)
    if paint.sum() < 3:
        return Markings(paint, empty, empty.copy(), empty.copy())

    k = cfg.crossing_window_px
    density = cv2.boxFilter(paint.astype(np.float32), -1, (k, k), normalize=True)
    ground_seen = cv2.boxFilter((stats.ground_count > 0).astype(np.float32), -1, (k, k), normalize=True)
    dense = (density >= cfg.crossing_density * np.maximum(ground_seen, 0.3)) & (density > 0.12)
    n_lab, lab, st, _ = cv2.connectedComponentsWithStats(dense.astype(np.uint8), connectivity=8)
    crossing = np.zeros((H, W), bool)
    _, paint_lab = cv2.connectedComponents(paint.astype(np.uint8), connectivity=8)
    for i in range(1, n_lab):
        w, h, area = st[i, cv2.CC_STAT_WIDTH], st[i, cv2.CC_STAT_HEIGHT], st[i, cv2.CC_STAT_AREA]
        if area < cfg.crossing_min_px or min(w, h) < 5:
            continue
        region = lab == i
        painted = region & paint
        # stripes: several separate paint blobs with gaps between them, not one solid patch
        pieces = len(np.unique(paint_lab[painted]))
        fill = painted.sum() / area
        if pieces < cfg.crossing_min_stripes or fill > cfg.crossing_max_fill:
            continue
        pr, pc = np.nonzero(painted)
        (_, _), (rw, rh), _ = cv2.minAreaRect(np.c_[pc, pr].astype(np.float32))
        if min(rw, rh) + 1 >= cfg.crossing_min_width_m / frame.resolution:
            crossing |= region
    crossing &= near_road

    rest = (paint & ~crossing).astype(np.uint8) * 255
    segs = cv2.HoughLinesP(rest, 1, np.pi / 180, cfg.hough_votes, minLineLength=cfg.stop_min_px,
                           maxLineGap=cfg.divider_gap_px)
    segs = np.zeros((0, 4), int) if segs is None else segs.reshape(-1, 4)
    divider = np.zeros((H, W), np.uint8)
    stop = np.zeros((H, W), np.uint8)
    k3 = np.ones((3, 3), np.uint8)
    paint3 = cv2.dilate(paint.astype(np.uint8), k3).astype(bool)
    seen3 = cv2.dilate((stats.ground_count > 0).astype(np.uint8), k3).astype(bool)
    kept = []
    # expected evidence: per pixel the largest observed fill of the divider segments through it
    div_fill = np.zeros((H, W), np.float32)
    for x0, y0, x1, y1 in segs:
        length = float(np.hypot(x1 - x0, y1 - y0))
        # image columns run along ego -y, rows along ego -x: lateral = along columns
        ang_lat = np.degrees(np.arctan2(abs(y1 - y0), abs(x1 - x0)))
        if cfg.stop_min_px <= length <= cfg.stop_max_px and ang_lat <= cfg.stop_max_angle_deg:
            line = np.zeros((H, W), np.uint8)
            cv2.line(line, (int(x0), int(y0)), (int(x1), int(y1)), 1, 1)
            fill = (paint & (line > 0)).sum() / max(1, (line > 0).sum())
            if fill >= cfg.stop_fill:
                cv2.line(stop, (int(x0), int(y0)), (int(x1), int(y1)), 1, 1)
                kept.append((x0, y0, x1, y1))
                continue
        if length >= cfg.divider_min_px:
            fill = _line_fill(x0, y0, x1, y1, paint3, seen3)
            if fill >= cfg.divider_fill:
                line = np.zeros((H, W), np.uint8)
                cv2.line(line, (int(x0), int(y0)), (int(x1), int(y1)), 1, 1)
                divider |= line
                np.maximum(div_fill, line.astype(np.float32) * min(fill, 1.0), out=div_fill)
                kept.append((x0, y0, x1, y1))
    divider_b = divider.astype(bool) & near_road & ~crossing
    if boundary is not None and cfg.edge_line_m > 0 and boundary.any():
        dist = cv2.distanceTransform((~boundary).astype(np.uint8), cv2.DIST_L2, 3) * frame.resolution
        divider_b &= dist > cfg.edge_line_m
    stop_b = stop.astype(bool) & near_road & ~crossing
    segs_kept = np.asarray(kept, int).reshape(-1, 4)
    if cfg.evidence == "lines":
        return Markings(paint, divider_b, crossing, stop_b, segs_kept)
    seen = stats.ground_count > 0
    # dividers: the segment's pixels and their +-1 px neighbours (the Hough line is a pixel
    # off the paint now and then); paint there is 1, asphalt 0, unseen cells the segment's fill
    on_line = cv2.dilate(divider_b.astype(np.uint8), k3).astype(bool)
    fill3 = cv2.dilate(div_fill * divider_b, k3)
    div_ev = np.where(divider_b & ~seen, fill3, 0.0).astype(np.float32)
    div_ev[on_line & paint & ~crossing] = 1.0
    div_ev[divider_b & seen & ~paint] = 0.0
    # crossings: stripes of paint with asphalt between; unseen cells get the region's fill
    cross_ev = np.zeros((H, W), np.float32)
    if crossing.any():
        n_c, lab_c = cv2.connectedComponents(crossing.astype(np.uint8), connectivity=8)
        for i in range(1, n_c):
            reg = lab_c == i
            obs = reg & seen
            f = float(paint[obs].mean()) if obs.any() else 0.5
            cross_ev[reg & ~seen] = f
        cross_ev[crossing & paint] = 1.0
    ev = {"divider": div_ev, "ped_crossing": cross_ev, "stop_line": stop_b.astype(np.float32)}
    return Markings(paint, div_ev >= 0.5, cross_ev >= 0.5, stop_b, segs_kept, ev)
