"""Lidar sweep(s) -> BEV semantic raster with per-cell statistics.

Pipeline of :func:`lidar_bev`:

1. Ground surface (:mod:`.ground`): coarse RANSAC plane, then a robust smooth height
   surface on 2 m cells; every point gets its height above it (obstacles: 0.3-2.5 m).
   The *level* of ground returns is measured against a strongly smoothed copy
   (8 m), which removes slopes and crests but keeps curb steps.
2. Per-cell statistics on the ego canvas: point count, min/max height above ground,
   mean intensity, ground-return count, paint score.
3. Curbs (:mod:`.curbs`): height steps of a curb's size between neighbouring returns of the same laser
   ring (a ring crossing a curb jumps radially, so the two sides are metres apart in
   the grid but neighbours along the ring), joined into curb lines across rings, plus
   in-cell / neighbour-cell steps.
4. A polar march per sensor origin (:mod:`.march`): along every
   azimuth the ground level is tracked outwards from the vehicle's own lane; between
   two returns on the same surface every cell is that surface (the fill between
   sparse rings), a rise of a curb's height leaves the road for raised ground
   (walkway near the curb), a clear drop comes back to road, an obstacle ends the ray.
   Only what the march can vouch for is *valid*: road, raised ground near its curb,
   the feet of obstacles; shadows, long ambiguous gaps and ground after unexplained
   level jumps stay unknown, so the matcher ignores them.
5. Surface material (:mod:`.material`, ``material.enabled``): the march's own
   road and walkway returns calibrate what asphalt and walkway look like in per-laser
   normalized intensity; where they differ clearly, ground cells the march left unknown
   become road / walkway / other ground by material, and walkway that looks like other
   ground is dropped. A sweep whose sidewalk looks like its asphalt keeps the geometry alone.
6. Painted markings (:mod:`.markings`) from ground-return intensity normalized per
   laser and range: dividers (long thin lines), crossings (stripes), stop lines
   (transverse bars), as expected paint per cell (``MarkingConfig.evidence``).

Each step has its own options, nested in :class:`LidarBEVConfig` (``ground``, ``curbs``,
``march``, ``material``, ``markings``); this module assembles the steps into the raster.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import option
from ..geometry import QUERY_M, EgoFrame
from ..raster import CLASSES, BEVRaster
from ._cells import at_points
from .curbs import CurbConfig, curb_cells, link_curbs, ring_curb_points
from .ground import GroundConfig, GroundModel, estimate_ground, fit_surface
from .io import PointCloud
from .march import MarchConfig, polar_labels, road_level_surface, to_cartesian
from .markings import MarkingConfig, Markings, detect_markings, normalize_intensity
from .material import MaterialConfig, MaterialLabels, material_labels

__all__ = ["LidarBEVConfig", "LidarBEV", "CellStats", "lidar_bev", "polar_labels", "MaterialLabels",
           "CurbConfig", "MarchConfig", "MaterialConfig"]


@dataclass
class LidarBEVConfig:
    """Options of :func:`lidar_bev`, one nested config per step. Defaults suit 32-128 beam
    automotive lidars."""

    ground: GroundConfig = field(default_factory=GroundConfig)
    curbs: CurbConfig = field(default_factory=CurbConfig)
    march: MarchConfig = field(default_factory=MarchConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    markings: MarkingConfig = field(default_factory=MarkingConfig)
    #: |height above ground| of a ground return, metres
    ground_tol_m: float = 0.12
    #: cells with returns both low (obstacle band) and above it are walls: valid, not road
    walls_valid: bool = False
    wall_max_m: float = 8.0
    #: radius (pixels) of the closing that fills small gaps of the road and validity masks
    close_px: int = option(2, ge=0, le=256)  # a closing disc: 10^6 asked for 58 TiB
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
    notes : tuple of str
        Why a cloud gave less than its points suggest (a sweep whose ground could not be found: unobserved).
    """

    raster: BEVRaster
    stats: CellStats
    ground: GroundModel
    obstacle: np.ndarray
    curb: np.ndarray
    markings: Markings
    n_points: int
    notes: tuple[str, ...] = ()


def _cell_stats(frame: EgoFrame, cloud: PointCloud, hgt: np.ndarray, ground: GroundModel,
                is_ground: np.ndarray, paint_score: np.ndarray) -> CellStats:
    H, W = frame.shape
    n = H * W
    flat, inside = frame.flat_index(cloud.xyz[:, :2])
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
    frame = frame or EgoFrame.square(QUERY_M, 0.5)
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
    notes: tuple[str, ...] = ()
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
        notes += out.notes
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
    return LidarBEV(raster, base.stats, base.ground, base.obstacle, base.curb, base.markings, len(cloud),
                    tuple(dict.fromkeys(notes)))


#: a ground this far above the sensor's origin is no ground (a lidar on a car sees the road below it; in an ego
#: frame the origin is at or above the road): a sweep without ground returns (walls, trees) got a plane through
#: their lowest points, 2.2 m above the car, and 62 m2 of drivable area
_GROUND_ABOVE_SENSOR_M = 1.0


def _single_bev(cloud: PointCloud, frame: EgoFrame, cfg: LidarBEVConfig, classes) -> LidarBEV:
    import cv2

    xyz = cloud.xyz
    origins = cloud.origins if cloud.origins is not None else np.array([[*cfg.default_origin_xy, 0.0]])
    sweep = cloud.sweep if cloud.sweep is not None else np.zeros(len(xyz), np.int16)
    ground = estimate_ground(xyz, config=cfg.ground, origin_xy=tuple(origins[0, :2]))
    ground_above_sensor = float(ground.height_at(origins[:1, :2])[0]) - origins[0, 2]
    no_ground = ground_above_sensor > _GROUND_ABOVE_SENSOR_M
    hgt = ground.height_above(xyz)
    is_ground = np.abs(hgt) < cfg.ground_tol_m
    # heights above a strongly smoothed ground: slopes gone, curb steps kept
    level_ref = road_level_surface(ground, cfg.march)
    hroad = level_ref.height_above(xyz)

    curb = curb_cells(frame, xyz, hgt, cfg.curbs)
    flat, inside = frame.flat_index(xyz[:, :2])
    curb_pt = at_points(curb, flat, inside)
    ring_curb, rises_ccw, ring_key = ring_curb_points(cloud, hgt, cfg.curbs, tuple(origins[0, :2]))
    curb_pt |= ring_curb
    rc = np.flatnonzero(ring_curb)
    curb |= link_curbs(frame, xyz[rc, :2], rises_ccw[rc], ring_key[rc], max_link_m=cfg.curbs.link_m)

    H, W = frame.shape

    def sweep_passes(level_h):
        road = np.zeros((H, W), bool)
        walk = np.zeros((H, W), bool)
        valid = np.zeros((H, W), bool)
        for s in range(len(origins)):
            m = sweep == s
            if not np.any(m):
                continue
            pol = polar_labels(xyz[m], hgt[m], level_h[m], curb_pt[m], origins[s, :2], cfg=cfg.march,
                               curb_cells=curb, frame=frame)
            cart = to_cartesian(frame, pol, origins[s, :2], cfg.march)
            road |= cart["road"]
            walk |= cart["walkway"]
            valid |= cart["valid"]
        return road, walk, valid

    road, walk, valid = sweep_passes(hroad)
    for _ in range(cfg.march.level_passes - 1):
        # refit the level reference to the road returns found so far: the road becomes
        # ~0 everywhere, raised ground a curb's height up, and the next pass is sharper
        on_road = at_points(road, flat, inside) & (np.abs(hgt) < cfg.march.obstacle_min_m)
        if on_road.sum() < 50:
            break
        ref = fit_surface(xyz[on_road], like=level_ref, sigma_m=cfg.march.road_surface_sigma_m)
        hroad = ref.height_above(xyz)
        road, walk, valid = sweep_passes(hroad)

    obst_pts = inside & (hgt > cfg.march.obstacle_min_m) & (hgt < cfg.march.obstacle_max_m)
    obst_n = np.bincount(flat[obst_pts], minlength=H * W)
    obstacle = (obst_n >= 1).reshape(H, W)
    if cfg.close_px > 0:
        k = _disk(cfg.close_px)
        valid = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        road_c = cv2.morphologyEx(road.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        road = (road_c & valid & ~obstacle) | road
        walk = cv2.morphologyEx(walk.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool) & valid
    walk &= ~road
    if cfg.material.enabled:
        mat = material_labels(cloud, hroad, is_ground, flat, inside, road, walk, cfg.material,
                              resolution=frame.resolution, origin_xy=tuple(origins[0, :2]),
                              walkway_max_width_m=cfg.march.walkway_max_width_m)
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
        tall_pts = inside & (hgt >= cfg.march.obstacle_max_m) & (hgt < cfg.wall_max_m)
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
    notes: tuple[str, ...] = ()
    if no_ground:  # nothing of the classes is observed where the ground is unknown
        layers[:] = 0
        valid = np.zeros_like(valid)
        notes = (f"no ground found: the lowest returns lie {ground_above_sensor:.1f} m above the sensor (a cloud "
                 f"without ground returns, or its z axis pointing down?), so nothing is observed",)
    raster = BEVRaster(layers, tuple(classes), frame, valid)
    return LidarBEV(raster, stats, ground, obstacle, curb, marks, len(xyz), notes)
