"""Pieces every dataset builder shares: where the base map goes, poses on the road.

Memory rule: a builder holds the vector map plus at most one rendered window. A map
whose full raster is small (:data:`SHARED_MAX_PX`, e.g. a 3.4 km x 1 km city at
0.5 m/px is 14 Mpx) is rendered once and shared by all samples; a larger one is
rendered per sample as a crop of the search window (the paper's nuScenes protocol
crops a 500 m window per sample), so a 6,019-sample run never holds the whole city.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._io import atomic_write_text
from ..dataset import DatasetWriter
from ..errors import InputError
from ..geometry import EgoFrame, MapFrame, Pose2D, wrap_angle
from ..raster import BEVRaster, MapRaster, render_query
from ..vector.model import VectorMap
from ..vector.rasterize import map_frame_for, map_frame_holding, rasterize, render_vector_query

__all__ = ["SHARED_MAX_PX", "MapStore", "store_frame", "BuildSummary", "RoadSampler", "sample_road_pose",
           "road_heading", "poses_back_along", "check_inside", "check_drivable_area", "link_sensor"]

#: Largest map (pixels per layer) that is written once and shared by all samples.
SHARED_MAX_PX = 36_000_000


@dataclass
class BuildSummary:
    """What a builder wrote."""

    root: Path
    samples: int
    maps: int
    map_mode: str
    notes: list[str] = field(default_factory=list)


def store_frame(vmap: VectorMap, resolution: float, *, window_m: float = 500.0, margin_m: float = 0.0,
                cell_m: float | None = None) -> MapFrame:
    """The frame of :class:`MapStore`'s map of ``vmap`` (its arguments): the map's bounds snapped outwards to
    pixels, grown to at least ``window_m`` and, with ``cell_m``, to whole cells. Known before anything is
    written (a builder's :class:`RoadSampler` keeps its poses inside it)."""
    # a line along the map's east or south edge is drawn in a pixel grown for it, as `map render` draws it
    frame = map_frame_holding(vmap, map_frame_for(vmap.bounds, resolution, margin_m=margin_m, min_size_m=window_m))
    if cell_m is None:
        return frame
    # cell_m is a whole number of pixels (checked by the caller), so the cell grid is on the pixel grid
    bounds = MapFrame.snap_bounds(frame.bounds, cell_m)
    return MapFrame(tuple(round(v, 9) for v in bounds), resolution)


class MapStore:
    """The base map(s) of one vector map inside a dataset being written.

    Parameters
    ----------
    writer : DatasetWriter
    vmap : VectorMap
    name : str
        Base name of the map file(s) under ``maps/``.
    resolution : float
        Metres per pixel.
    window_m : float
        Search-window edge; the map canvas is grown to at least this size (an empty
        margin is "nothing there", which is what the map says about it).
    mode : {"auto", "shared", "per-sample"}
    cell_m : float, optional
        The shared map's edges are grown (outwards, on the world's grid of ``cell_m``) to whole
        multiples of ``cell_m``: a whole-map dataset's cells (format key ``cell_m``) must tile it.
    """

    def __init__(self, writer: DatasetWriter, vmap: VectorMap, *, name: str, resolution: float = 0.5,
                 window_m: float = 500.0, mode: str = "auto", margin_m: float = 0.0, cell_m: float | None = None):
        if mode not in ("auto", "shared", "per-sample"):
            raise ValueError(f"mode must be auto, shared or per-sample, got {mode!r}")
        self.writer, self.vmap, self.name, self.resolution = writer, vmap, name, resolution
        if cell_m is not None:
            if mode == "per-sample":
                raise ValueError("cells over the whole map (cell_m) need one shared map, not map_mode per-sample")
            mode = "shared"
        self.frame = store_frame(vmap, resolution, window_m=window_m, margin_m=margin_m, cell_m=cell_m)
        h, w = self.frame.shape
        self.mode = mode if mode != "auto" else ("shared" if h * w <= SHARED_MAX_PX else "per-sample")
        self._shared: MapRaster | None = None
        self._shared_rel: str | None = None
        self.n_maps = 0

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self.frame.bounds

    def shared_raster(self) -> MapRaster:
        if self._shared is None:
            self._shared = rasterize(self.vmap, self.frame)
        return self._shared

    def map_for(self, sample_id: str, window) -> tuple[str, MapRaster]:
        """Relative map path for a sample with this window, and the window's raster."""
        if self.mode == "shared":
            raster = self.shared_raster()
            if self._shared_rel is None:
                self._shared_rel = self._add_map(self.name, raster)
                self.n_maps += 1
            return self._shared_rel, raster.crop(window)
        crop = rasterize(self.vmap, MapFrame(tuple(window), self.resolution))
        self.n_maps += 1
        name = sample_id if sample_id.startswith(self.name) else f"{self.name}_{sample_id}"
        return self._add_map(name, crop), crop

    def _add_map(self, name: str, raster: MapRaster) -> str:
        """writer.add_map, plus the map's frame (and projection from lat/lon) in its sidecar:
        extra keys that format-v1 readers ignore."""
        rel = self.writer.add_map(name, raster)
        side_path = (self.writer.root / rel).with_suffix(".json")
        side = json.loads(side_path.read_text())
        side["frame"] = self.vmap.frame
        if self.vmap.projection is not None:
            side["projection"] = self.vmap.projection.to_json()
        atomic_write_text(side_path, json.dumps(side) + "\n", sync=False)
        return rel

    def query(self, pose: Pose2D, frame: EgoFrame) -> BEVRaster:
        """Ground-truth BEV query at ``pose`` (unknown outside the vector map's extent)."""
        if self.mode == "shared":
            # warp only the part under the query: render_query converts its whole input
            fh, fw = frame.extent_m
            half = 0.5 * math.hypot(fh, fw) + 2 * self.resolution
            x0, y0, x1, y1 = self.bounds
            box = (max(x0, pose.x - half), max(y0, pose.y - half), min(x1, pose.x + half), min(y1, pose.y + half))
            if box[2] - box[0] < self.resolution or box[3] - box[1] < self.resolution:
                return render_vector_query(self.vmap, pose, frame)
            q = render_query(self.shared_raster().crop(box), pose, frame)
            return _unknown_outside(q, pose, self.vmap.bounds)
        return render_vector_query(self.vmap, pose, frame)


def _unknown_outside(q: BEVRaster, pose: Pose2D, bounds) -> BEVRaster:
    world = pose.transform(q.frame.pixel_centers_ego().reshape(-1, 2)).reshape(q.shape + (2,))
    inside = ((world[..., 0] >= bounds[0]) & (world[..., 0] <= bounds[2]) &
              (world[..., 1] >= bounds[1]) & (world[..., 1] <= bounds[3]))
    return BEVRaster(q.layers, q.classes, q.frame, q.valid & inside)


def check_inside(pose: Pose2D, bounds, what: str, *, file, key: str, hint: str) -> None:
    """Refuse a truth ``pose`` outside the map's ``bounds`` (x0, y0, x1, y1) before its window is drawn (where it
    was a ValueError traceback), naming ``file`` and ``key``: ``what`` says whose pose it is, ``hint`` the likely
    cause besides another unit."""
    x0, y0, x1, y1 = bounds
    off = math.hypot(max(x0 - pose.x, 0.0, pose.x - x1), max(y0 - pose.y, 0.0, pose.y - y1))
    if off > 0:
        raise InputError(f"{what} ({pose.x:.1f}, {pose.y:.1f}) lies {off:.3g} m outside the map's extent "
                         f"[{x0:.1f}, {y0:.1f}, {x1:.1f}, {y1:.1f}]: poses in millimetres, or {hint}",
                         file=file, key=key)


def link_sensor(src: Path, dst: Path, copy: bool, *, what: str = "sensor file") -> None:
    """Put the sensor file ``src`` at ``dst`` inside the dataset: a copy (``copy``) or a symbolic link to its
    absolute path, replacing what was there; a missing ``src`` is an error naming it (``what`` it is)."""
    if not src.is_file():
        raise InputError(f"{what} not found", file=src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    if copy:
        shutil.copyfile(src, dst)
    else:
        os.symlink(os.path.abspath(src), dst)


# --- poses on the road ---------------------------------------------------------------------
def road_heading(drivable: np.ndarray, frame: MapFrame, xy, *, radius_m: float = 30.0,
                 reach_m: float = 60.0, step_deg: float = 5.0) -> float:
    """Direction (radians, in [0, pi)) of the road through ``xy``.

    The principal axis of the drivable pixels within ``radius_m`` when they are clearly
    elongated (eigenvalue ratio > 4: a road, also near its end); otherwise (junctions,
    squares) the longest drivable chord through ``xy``, from rays cast both ways at every
    ``step_deg`` up to ``reach_m``.
    """
    r0, c0 = frame.rowcol(np.asarray(xy, float))
    k = int(round(radius_m / frame.resolution))
    H, W = frame.shape
    rs, cs = slice(max(0, r0 - k), min(H, r0 + k + 1)), slice(max(0, c0 - k), min(W, c0 + k + 1))
    rr, cc = np.nonzero(drivable[rs, cs])
    dy = -(rr + rs.start - r0).astype(float)  # rows grow southwards
    dx = (cc + cs.start - c0).astype(float)
    disc = dx * dx + dy * dy <= k * k
    if disc.sum() >= 10:
        cov = np.cov(np.stack([dx[disc], dy[disc]]))
        evals, evecs = np.linalg.eigh(cov)
        if evals[1] > 4.0 * max(evals[0], 1e-9):
            v = evecs[:, 1]
            return float(math.atan2(v[1], v[0]) % math.pi)
    return _longest_chord(drivable, frame, xy, reach_m=reach_m, step_deg=step_deg)


def _longest_chord(drivable, frame, xy, *, reach_m, step_deg) -> float:
    res = frame.resolution
    angles = np.radians(np.arange(0.0, 180.0, step_deg))
    t = np.arange(-reach_m, reach_m + res, res / 2)
    pts = np.asarray(xy, float)[None, None] + t[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None]
    rc = frame.rowcol(pts)
    H, W = frame.shape
    ok = (rc[..., 0] >= 0) & (rc[..., 0] < H) & (rc[..., 1] >= 0) & (rc[..., 1] < W)
    on = np.zeros(ok.shape, bool)
    on[ok] = drivable[rc[..., 0][ok], rc[..., 1][ok]]
    mid = len(t) // 2
    # free run from the centre outwards in both directions
    fwd = np.argmin(np.c_[on[:, mid:], np.zeros(len(angles), bool)], axis=1)
    back = np.argmin(np.c_[on[:, :mid + 1][:, ::-1], np.zeros(len(angles), bool)], axis=1)
    score = fwd + back
    # on a straight road several rays reach the limit: take the middle of the longest run
    # of (circularly) adjacent best angles, not the first of them
    best = score >= score.max()
    n = len(angles)
    if best.all():
        return float(angles[int(np.argmax(score))])
    start = int(np.argmin(best))          # a non-best angle: runs cannot wrap past it
    order = (np.arange(n) + start) % n
    runs, cur = [], []
    for i in order:
        if best[i]:
            cur.append(i)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    run = max(runs, key=len)
    mid = run[len(run) // 2] if len(run) % 2 else None
    if mid is not None:
        return float(angles[mid])
    a, b = angles[run[len(run) // 2 - 1]], angles[run[len(run) // 2]]
    if b < a:
        b += math.pi
    return float(((a + b) / 2) % math.pi)


def check_drivable_area(vmap: VectorMap, resolution: float) -> list[float]:
    """The area (m2) of each ``drivable_area`` feature of ``vmap``, in the map's order, after refusing a map without
    a drivable area to put a vehicle on, naming the map file and ``drivable_area``: none at all, only lines
    (GeoJSON road centrelines: the draw's probabilities were 0 / 0, a numpy traceback), or less than one pixel of
    it (a lon/lat map read as metres: its queries observed nothing, written without a word)."""
    feats = vmap.of_class("drivable_area")
    src = vmap.source or None
    if not feats:
        raise InputError("the map has no drivable area to put a vehicle on", file=src, key="drivable_area")
    areas = [f.geometry.area for f in feats]
    total = float(sum(areas))
    if total == 0:
        raise InputError(f"the map's drivable area holds only lines ({feats[0].id}, ...): no area to put a vehicle "
                         f"on", file=src, key="drivable_area")
    if total < resolution ** 2:
        raise InputError(f"the map's drivable area is {total:.3g} m2, less than one {resolution:g} m pixel: "
                         f"coordinates in another unit (longitude/latitude degrees read as metres?)", file=src,
                         key="drivable_area")
    return areas


class RoadSampler:
    """Poses on the drivable area of a vector map, without rasterizing the whole map.

    Points are drawn from the ``drivable_area`` polygons (polygon chosen with
    probability proportional to its area, then uniformly inside it); the road direction
    at a point comes from a small raster patch around it (:func:`road_heading`).

    Parameters
    ----------
    vmap : VectorMap with at least one drivable_area feature.
    bounds : (x_min, y_min, x_max, y_max); poses stay inside (default: the map bounds).
    resolution : metres per pixel of the heading patches.
    """

    def __init__(self, vmap: VectorMap, *, bounds=None, resolution: float = 0.5):
        import shapely

        self.vmap = vmap
        a = np.array(check_drivable_area(vmap, resolution))
        self.areas = [f.geometry for f in vmap.of_class("drivable_area")]
        self.p = a / a.sum()
        self.tree = shapely.STRtree(self.areas)
        self.bounds = tuple(bounds) if bounds is not None else vmap.bounds
        self.resolution = resolution

    def on_road(self, xy) -> bool:
        import shapely

        x0, y0, x1, y1 = self.bounds
        if not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
            return False
        return len(self.tree.query(shapely.Point(float(xy[0]), float(xy[1])), predicate="intersects")) > 0

    def random_point(self, rng: np.random.Generator) -> np.ndarray:
        import shapely

        for _ in range(1000):
            g = self.areas[int(rng.choice(len(self.areas), p=self.p))]
            bx0, by0, bx1, by1 = g.bounds
            xy = np.array([rng.uniform(bx0, bx1), rng.uniform(by0, by1)])
            if shapely.contains_xy(g, xy[0], xy[1]):
                return xy
        raise InputError("could not draw a point inside the drivable area", file=self.vmap.source or None,
                         key="drivable_area")

    def heading(self, xy, *, reach_m: float = 60.0) -> float:
        """Road axis (radians in [0, pi)) at ``xy`` from a local raster patch."""
        r = reach_m + 2.0
        frame = map_frame_for((xy[0] - r, xy[1] - r, xy[0] + r, xy[1] + r), self.resolution)
        layer = rasterize(self.vmap, frame, classes=("drivable_area",)).layers[0]
        return road_heading(layer, frame, xy, reach_m=reach_m)


def sample_road_pose(sampler: RoadSampler, rng: np.random.Generator, *, heading_noise_deg: float = 2.0,
                     lateral_noise_m: float = 0.3, max_tries: int = 500) -> Pose2D:
    """A pose of a vehicle on the map's drivable area, heading along the road.

    With lane centerlines (Lanelet2, Argoverse 2: ``VectorMap.lanes``) a lane is drawn
    with probability proportional to its length, a point uniformly along it, and the
    heading is the lane tangent (driving direction); otherwise a drivable point is drawn
    uniformly and the heading follows :meth:`RoadSampler.heading` with a random travel
    direction. Gaussian lane-keeping noise is added to both; the pose always lies on
    the drivable area and inside ``sampler.bounds``.
    """
    lanes = [ln for ln in sampler.vmap.lanes if ln.length > 1.0]
    lengths = np.array([ln.length for ln in lanes])
    for _ in range(max_tries):
        if lanes:
            ln = lanes[int(rng.choice(len(lanes), p=lengths / lengths.sum()))]
            s = rng.uniform(0, ln.length)
            p = np.asarray(ln.interpolate(s).coords[0])
            d = (np.asarray(ln.interpolate(min(ln.length, s + 0.5)).coords[0])
                 - np.asarray(ln.interpolate(max(0.0, s - 0.5)).coords[0]))
            yaw = math.atan2(d[1], d[0])
            xy = p + np.array([-math.sin(yaw), math.cos(yaw)]) * rng.normal(0, lateral_noise_m)
        else:
            xy = sampler.random_point(rng)
            yaw = sampler.heading(xy) + (math.pi if rng.random() < 0.5 else 0.0)
        if sampler.on_road(xy):
            return Pose2D(float(xy[0]), float(xy[1]),
                          wrap_angle(yaw + math.radians(rng.normal(0, heading_noise_deg))))
    raise InputError(f"no pose on the drivable area after {max_tries} tries",
                     file=sampler.vmap.source or None, key="drivable_area")


def poses_back_along(pose: Pose2D, n: int, step_m: float, sampler: RoadSampler) -> list[Pose2D]:
    """``n`` earlier poses, oldest first, ``step_m`` apart behind ``pose``, bending with the road.

    Each step goes back along the current heading, re-aimed at the road axis there
    (:meth:`RoadSampler.heading`), like a vehicle that followed the road.
    """
    out = []
    cur = pose
    for _ in range(n):
        back = cur.yaw + math.pi
        xy = cur.xy + step_m * np.array([math.cos(back), math.sin(back)])
        axis = sampler.heading(xy, reach_m=15.0)
        # of the two directions along the road axis, keep the one closest to our heading
        yaw = min((axis, axis + math.pi), key=lambda a: abs(wrap_angle(a - cur.yaw)))
        cur = Pose2D(float(xy[0]), float(xy[1]), wrap_angle(yaw))
        out.append(cur)
    return out[::-1]
