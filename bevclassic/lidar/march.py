"""The polar march: road, walkway and what is known, along every azimuth from a sensor.

Along every azimuth the ground level is tracked outwards from the vehicle's own lane
(:func:`polar_labels`, :func:`_march`): between two returns on the same surface every
cell is that surface (the fill between sparse rings), a rise of a curb's height leaves
the road for raised ground (walkway near the curb), a clear drop comes back to road, an
obstacle ends the ray. Only what the march can vouch for is *valid*: road, raised ground
near its curb, the feet of obstacles; shadows, long ambiguous gaps and ground after
unexplained level jumps stay unknown, so the matcher ignores them.

The road level is measured against a strongly smoothed copy of the ground surface
(:func:`road_level_surface`), which removes slopes and crests but keeps curb steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import option
from ..geometry import EgoFrame
from .ground import GroundModel, smoothed

__all__ = ["MarchConfig", "polar_labels", "road_level_surface", "to_cartesian"]


@dataclass
class MarchConfig:
    """Options of the polar march (``LidarBEVConfig.march``)."""

    #: azimuth bins of the polar sweep (1024 = 0.35 deg)
    n_azimuth: int = 1024
    range_step_m: float = 0.5
    max_range_m: float = option(80.0, gt=0)
    #: returns closer than this to the sensor are the vehicle itself, metres
    min_range_m: float = 2.5
    #: half-width of the vehicle's lane whose returns give the starting road level, metres
    lane_half_width_m: float = 1.0
    #: marches: the second and later ones measure levels against a surface fitted to the
    #: road returns of the previous one
    level_passes: int = option(1, ge=1, le=20)  # each pass a whole march: 10^6 ran on for minutes
    #: smoothing of that road surface, metres
    road_surface_sigma_m: float = 3.0
    #: smoothing of the ground surface that the road level is measured against, metres (bounded: 1e9 asked
    #: for a 30 GiB kernel; the ground grid spans ``ground.extent_m``)
    level_smooth_m: float = option(8.0, ge=0, le=1000)
    #: that reference: "smooth" (Gaussian of the ground surface) or "low" (the Gaussian plus
    #: the lowest residual to it within ``level_smooth_m``: follows slopes and crossfall like
    #: the Gaussian, but next to raised ground it stays at road level, so a curb step into
    #: raised ground is not halved)
    level_reference: str = "smooth"
    #: polar bins without ground returns borrow the level of returns this many azimuth bins
    #: away at the same range (rings are sampled more sparsely than the bins)
    azimuth_fill_bins: int = option(0, ge=0, le=512)  # half of n_azimuth's default; 10^9 rolled for minutes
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


def road_level_surface(ground: GroundModel, cfg: MarchConfig) -> GroundModel:
    """The surface the road level is measured against (see ``MarchConfig.level_reference``)."""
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


_NONE, _ROAD, _RAISED = 0, 1, 2


def _march(level: np.ndarray, has_ground: np.ndarray, obst: np.ndarray, curb: np.ndarray, init: float,
           cfg: MarchConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def polar_labels(xyz: np.ndarray, hgt: np.ndarray, hroad: np.ndarray, is_curb_point: np.ndarray,
                 origin_xy, *, cfg: MarchConfig, curb_cells: np.ndarray | None = None,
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
        curbc = curbc + frame.lookup(np.asarray(curb_cells, bool), np.stack([bx, by], -1), False)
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


def to_cartesian(frame: EgoFrame, polar: dict[str, np.ndarray], origin_xy, cfg: MarchConfig):
    """The polar labels of :func:`polar_labels` on the cells of ``frame`` (False beyond ``max_range_m``)."""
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
