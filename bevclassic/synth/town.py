"""Procedural synthetic towns rasterized in the paper's six classes.

A town is generated in two steps:

1. **Road network** (vector). ``style="organic"``: junction nodes are dart-thrown with
   a spatially varying spacing (dense centre blocks of ~70 m, sparse outskirts of
   ~170 m), connected by a Delaunay triangulation that is pruned (over-long edges,
   edges meeting at angles below 32 deg, degree above 5, ~15 % random removals), so
   junctions have 3-5 arms at irregular angles, with a few bends (degree 2) and dead
   ends. Two or three *arterials* are traced through the graph as the straightest
   walks and drawn as smooth splines, so long straight-ish multi-lane roads exist.
   Every other road is a cubic Hermite curve whose end tangents deviate up to
   +-24 deg from the chord (half of the streets; the others within +-5 deg); curves that would cross another road
   without a junction are straightened. ~12 % of junctions of degree >= 3 off the
   arterials become roundabouts. ``style="grid"``: a regular Manhattan lattice
   (100 m blocks, straight roads, every 4th road an avenue): the known hard,
   self-similar case.
2. **Raster** at ``resolution`` (default 0.5 m/px), drawn with OpenCV at 1/16 px
   sub-pixel precision:

   ============== =================================================================
   drivable_area  roads (widths 3.5 m one-lane ... 14 m four-lane), junction boxes
                  with rounded kerbs (closing, radius 4-6 m), roundabout rings,
                  carparks and their 6 m access driveways (carparks are drivable
                  surface, as in nuScenes)
   ped_crossing   zebra crossings at ~55 % of junction arms and mid-block on ~35 %
                  of streets longer than 120 m: one-pixel stripes every 1.1 m running
                  along the road, 3-4 m deep, spanning the road
   walkway        sidewalks 2-4 m wide on both sides (none on ~15 % of minor roads)
   stop_line      0.5 m transverse bars across the incoming half of the road at
                  junction approaches (all minor approaches of a junction with an
                  arterial, ~50 % elsewhere), behind the crossing; both sides of a
                  mid-block crossing
   carpark_area   rotated rectangles of 25-60 m x 20-45 m beside roads, behind the
                  sidewalk, connected by a driveway
   divider        lane dividers: solid centre lines (double on arterials), dashed
                  lane lines (3 m dash / 6 m gap), dashed centre lines on ~50 % of
                  two-lane roads; none on one-lane roads and inside junctions
   ============== =================================================================

Besides the classes, a :class:`Town` carries what the sensor simulators need:
``ground_height`` (road 0 m, sidewalks and kerbs +0.15 m, other ground +0.12 m,
on top of a smooth terrain of +-0.5 m), ``obstacle_height`` (buildings 5-20 m:
a front row set back 1-6 m behind the sidewalk, a second row and larger halls in
the block interiors, with a density that varies smoothly over the town so parks and
open lots remain; parked cars 1.4-1.9 m along ~50 % of minor kerbs and in ~60 % of
carpark stalls; poles 5-9 m every 25-40 m along sidewalks) and ``paint`` (every painted marking, including
carpark stall lines, which are paint but no class).

Everything is a pure function of the seed: the same seed gives byte-identical
rasters. A 1000 m town at 0.5 m/px takes about 0.6-0.9 s of one CPU core. Very small
towns (< 300 m) may lack a carpark or a stop line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .._checks import is_finite_number
from ..geometry import MapFrame, Pose2D
from ..raster import CLASSES, MapRaster, draw_polylines, fill_disc, fill_polygons

__all__ = ["Town", "Road", "make_town", "STYLES"]

STYLES = ("organic", "grid")

_LANE_W = 3.5


@dataclass(frozen=True, eq=False)
class Road:
    """One road between two nodes of the network.

    Attributes
    ----------
    points : ndarray, (N, 2) float64
        Centreline, world metres, sampled about every metre from node ``start`` to
        node ``end``.
    s : ndarray, (N,) float64
        Arclength of each point from the start, metres.
    width : float
        Carriageway width, metres.
    lanes : int
        Number of lanes (1 = one-lane road, driven in either direction).
    sidewalk : float
        Sidewalk width on each side, metres (0 = none).
    kind : str
        "arterial", "collector", "local" or "lane".
    start, end : int
        Node ids.
    trim : (float, float)
        Length at each end that lies inside the junction (no markings there).
    """

    points: np.ndarray
    s: np.ndarray
    width: float
    lanes: int
    sidewalk: float
    kind: str
    start: int
    end: int
    trim: tuple[float, float] = (0.0, 0.0)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def point_at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (2,) and unit tangent (2,) at arclength ``s`` (clamped to the road)."""
        s = min(max(float(s), 0.0), self.length)
        i = int(np.clip(np.searchsorted(self.s, s) - 1, 0, len(self.s) - 2))
        seg = self.points[i + 1] - self.points[i]
        ds = self.s[i + 1] - self.s[i]
        t = (s - self.s[i]) / ds if ds > 0 else 0.0
        return self.points[i] + t * seg, seg / max(np.hypot(*seg), 1e-9)

    def lane_offset(self, lane: int) -> float:
        """Lateral offset (metres, + = left of the travel direction) of the centre of
        lane ``lane`` (0 = nearest the centre line) for right-hand traffic."""
        if self.lanes <= 1:
            return 0.0
        per_dir = max(1, self.lanes // 2)
        lane_w = self.width / (2 * per_dir)
        return -lane_w * (min(lane, per_dir - 1) + 0.5)


@dataclass(frozen=True, eq=False)
class Town:
    """A synthetic town: base map, heights and paint, plus its road network.

    Attributes
    ----------
    map : MapRaster
        The six :data:`~bevclassic.raster.CLASSES`, (6, H, W) bool, north-up.
    ground_height : ndarray, (H, W) float32
        Ground elevation, metres.
    obstacle_height : ndarray, (H, W) float32
        Height above ground of buildings, parked vehicles and poles, metres; 0 = none.
    paint : ndarray, (H, W) bool
        Painted road markings (high lidar intensity).
    frame : MapFrame
        The canvas (same as ``map.frame``).
    roads : tuple of Road
    nodes : ndarray, (K, 2) float64
        Junction / bend positions, world metres (some lie outside the map).
    roundabouts : dict
        node id -> (outer radius, island radius), metres.
    seed : int
    style : str
    """

    map: MapRaster
    ground_height: np.ndarray
    obstacle_height: np.ndarray
    paint: np.ndarray
    frame: MapFrame
    roads: tuple[Road, ...]
    nodes: np.ndarray
    roundabouts: dict = field(default_factory=dict)
    seed: int = 0
    style: str = "organic"

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self.frame.bounds

    def node_roads(self, node: int) -> list[int]:
        """Ids of the roads that touch ``node``."""
        return [i for i, r in enumerate(self.roads) if r.start == node or r.end == node]

    def render(self, pose: Pose2D, frame=None):
        """The ground-truth BEV query at ``pose``: exactly
        :func:`~bevclassic.raster.render_query` on the whole map, but it only resamples the
        map crop under the query (a 1 km map would otherwise be converted whole per call).

        Returns
        -------
        BEVRaster on ``frame`` (default 100 m x 100 m at the map resolution).
        """
        from ..geometry import QUERY_M, EgoFrame
        from ..raster import render_query

        frame = frame or EgoFrame.square(QUERY_M, self.frame.resolution)
        reach = 0.5 * math.hypot(*frame.extent_m) + 2 * self.frame.resolution
        x0, y0, x1, y1 = self.frame.bounds
        b = (max(x0, pose.x - reach), max(y0, pose.y - reach), min(x1, pose.x + reach), min(y1, pose.y + reach))
        if b[2] - b[0] < self.frame.resolution or b[3] - b[1] < self.frame.resolution:
            return render_query(self.map, pose, frame)
        return render_query(self.map.crop(b), pose, frame)

    def centreline_index(self):
        """(xy (M, 2), road id (M,), arclength (M,)) of every centreline sample."""
        cached = self.__dict__.get("_centre_index")
        if cached is None:
            xy = np.concatenate([r.points for r in self.roads])
            rid = np.concatenate([np.full(len(r.points), i) for i, r in enumerate(self.roads)])
            s = np.concatenate([r.s for r in self.roads])
            from scipy.spatial import cKDTree

            cached = (xy, rid, s, cKDTree(xy))
            object.__setattr__(self, "_centre_index", cached)
        return cached


# ---------------------------------------------------------------------------------------
# road network
# ---------------------------------------------------------------------------------------
@dataclass
class _Edge:
    a: int
    b: int
    kind: str = "local"
    width: float = 7.0
    lanes: int = 2
    sidewalk: float = 3.0
    ta: np.ndarray | None = None  # tangent leaving a
    tb: np.ndarray | None = None  # tangent arriving at b
    points: np.ndarray | None = None
    centre_style: str = "solid"   # solid | dashed | double


def _smooth_noise(rng, shape, scale_px, octaves=2):
    """Smooth random field in [0, 1], (H, W) float32 (bilinearly upsampled noise)."""
    import cv2

    h, w = shape
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        s = max(2, int(round(max(h, w) / (scale_px / 2 ** o))) + 2)
        small = rng.random((s, s)).astype(np.float32)
        out += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def _dart_nodes(rng, lo, hi, spacing_fn, n_try):
    pts = []
    cand = rng.uniform(lo, hi, size=(n_try, 2))
    for p in cand:
        d_min = spacing_fn(p)
        if pts:
            d = np.hypot(*(np.asarray(pts) - p).T)
            if d.min() < d_min:
                continue
        pts.append(p)
    return np.asarray(pts)


def _organic_graph(rng, size_m):
    from scipy.spatial import Delaunay

    margin = 140.0
    lo, hi = -margin, size_m + margin
    centre = rng.uniform(0.3, 0.7, 2) * size_m
    radius = size_m * rng.uniform(0.45, 0.7)
    wobble = rng.uniform(0, 2 * np.pi, 3)

    def spacing(p):
        r = np.hypot(*(p - centre)) / radius
        ang = math.atan2(p[1] - centre[1], p[0] - centre[0])
        r *= 1.0 + 0.25 * math.sin(2 * ang + wobble[0]) + 0.15 * math.sin(3 * ang + wobble[1])
        return 70.0 + 100.0 * min(1.0, r ** 1.5)

    n_try = int(12 * ((hi - lo) / 60.0) ** 2)
    nodes = _dart_nodes(rng, lo, hi, spacing, n_try)
    tri = Delaunay(nodes)
    edges = set()
    for s in tri.simplices:
        for i in range(3):
            a, b = int(s[i]), int(s[(i + 1) % 3])
            edges.add((min(a, b), max(a, b)))
    sp = np.array([spacing(p) for p in nodes])
    length = {e: float(np.hypot(*(nodes[e[0]] - nodes[e[1]]))) for e in edges}
    edges = {e for e in edges if length[e] < 1.9 * 0.5 * (sp[e[0]] + sp[e[1]])}

    def adj(es):
        out = {i: set() for i in range(len(nodes))}
        for a, b in es:
            out[a].add(b)
            out[b].add(a)
        return out

    def angle(a, b, c):  # angle at a between a->b and a->c
        u, v = nodes[b] - nodes[a], nodes[c] - nodes[a]
        return math.acos(np.clip(np.dot(u, v) / (np.hypot(*u) * np.hypot(*v)), -1, 1))

    # drop the longer of two edges meeting at an acute angle
    for e in sorted(edges, key=lambda e: -length[e]):
        if e not in edges:
            continue
        nb = adj(edges)
        a, b = e
        bad = any(angle(a, b, c) < math.radians(32) for c in nb[a] - {b}) or \
            any(angle(b, a, c) < math.radians(32) for c in nb[b] - {a})
        if bad and len(nb[a]) > 1 and len(nb[b]) > 1:
            edges.discard(e)
    # degree <= 5, then random thinning (keeping degree >= 2 mostly, some dead ends)
    for n, ns in adj(edges).items():
        extra = sorted(ns, key=lambda m: -length[(min(n, m), max(n, m))])
        for m in extra[: max(0, len(ns) - 5)]:
            edges.discard((min(n, m), max(n, m)))
    order = sorted(edges)
    rng.shuffle(order)
    for e in order[: int(0.15 * len(order))]:
        nb = adj(edges)
        a, b = e
        floor = 1 if rng.random() < 0.15 else 2
        if len(nb[a]) > floor and len(nb[b]) > floor:
            edges.discard(e)
            if not _connected(len(nodes), edges, a, b):
                edges.add(e)
    return nodes, edges


def _connected(n, edges, a, b):
    nb = {i: [] for i in range(n)}
    for x, y in edges:
        nb[x].append(y)
        nb[y].append(x)
    seen, stack = {a}, [a]
    while stack:
        u = stack.pop()
        if u == b:
            return True
        for v in nb[u]:
            if v not in seen:
                seen.add(v)
                stack.append(v)
    return False


def _largest_component(n, edges):
    nb = {i: [] for i in range(n)}
    for x, y in edges:
        nb[x].append(y)
        nb[y].append(x)
    best, seen = set(), set()
    for s in range(n):
        if s in seen or not nb[s]:
            continue
        comp, stack = {s}, [s]
        while stack:
            u = stack.pop()
            for v in nb[u]:
                if v not in comp:
                    comp.add(v)
                    stack.append(v)
        seen |= comp
        if len(comp) > len(best):
            best = comp
    return {e for e in edges if e[0] in best}


def _grid_graph(rng, size_m, block_m=100.0):
    margin = 120.0
    off = rng.uniform(0, block_m, 2)
    xs = np.arange(-margin + off[0], size_m + margin, block_m)
    ys = np.arange(-margin + off[1], size_m + margin, block_m)
    nodes = np.array([(x, y) for y in ys for x in xs])
    nx = len(xs)
    edges = set()
    for j in range(len(ys)):
        for i in range(nx):
            k = j * nx + i
            if i + 1 < nx:
                edges.add((k, k + 1))
            if j + 1 < len(ys):
                edges.add((k, k + nx))
    return nodes, edges, xs, ys


def _hermite(p0, p1, t0, t1, step=1.0):
    L = float(np.hypot(*(p1 - p0)))
    n = max(2, int(math.ceil(L * 1.15 / step)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    h00 = 2 * t ** 3 - 3 * t ** 2 + 1
    h10 = t ** 3 - 2 * t ** 2 + t
    h01 = -2 * t ** 3 + 3 * t ** 2
    h11 = t ** 3 - t ** 2
    return h00 * p0 + h10 * (L * t0) + h01 * p1 + h11 * (L * t1)


def _rot(v, a):
    c, s = math.cos(a), math.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _unit(v):
    return v / max(float(np.hypot(*v)), 1e-9)


def _trace_arterials(rng, nodes, edges, size_m, count):
    nb = {i: set() for i in range(len(nodes))}
    for a, b in edges:
        nb[a].add(b)
        nb[b].add(a)
    paths = []
    used = set()
    inside = [i for i in range(len(nodes)) if 0 <= nodes[i][0] <= size_m and 0 <= nodes[i][1] <= size_m]
    for _ in range(count * 4):
        if len(paths) >= count or not inside:
            break
        # start near the middle, walk both ways along the straightest continuation
        s = int(rng.choice(inside))
        if not nb[s]:
            continue
        first = int(rng.choice(sorted(nb[s])))
        path = [s, first]
        for direction in (0, 1):
            seq = path if direction == 0 else path[::-1]
            while len(seq) < 40:
                cur, prev = seq[-1], seq[-2]
                d = _unit(nodes[cur] - nodes[prev])
                best, best_cos = None, math.cos(math.radians(30))
                for c in nb[cur]:
                    if c in seq:
                        continue
                    cs = float(np.dot(d, _unit(nodes[c] - nodes[cur])))
                    if cs > best_cos:
                        best, best_cos = c, cs
                if best is None:
                    break
                seq.append(best)
            path = seq if direction == 0 else seq[::-1]
        pe = {(min(a, b), max(a, b)) for a, b in zip(path, path[1:])}
        if len(path) >= 5 and not (pe & used):
            paths.append(path)
            used |= pe
    return paths


def _build_edges(rng, nodes, edges, size_m, style, grid_axes=None):
    """Assign kind/width/lanes/sidewalk/tangents and the centreline of every edge."""
    E = {}
    arterial_paths = []
    if style == "grid":
        xs, ys = grid_axes
        nx = len(xs)
        for (a, b) in edges:
            horizontal = abs(nodes[a][1] - nodes[b][1]) < 1e-6
            idx = (a // nx) if horizontal else (a % nx)
            avenue = idx % 4 == 1
            e = _Edge(a, b)
            if avenue:
                e.kind, e.width, e.lanes, e.sidewalk, e.centre_style = "arterial", 14.0, 4, 4.0, "double"
            else:
                e.kind, e.width, e.lanes, e.sidewalk, e.centre_style = "local", 7.0, 2, 3.0, "dashed"
            d = _unit(nodes[b] - nodes[a])
            e.ta, e.tb = d, d
            E[(a, b)] = e
    else:
        arterial_paths = _trace_arterials(rng, nodes, edges, size_m, count=int(rng.integers(2, 4)))
        art_edges = {}
        for path in arterial_paths:
            width = float(rng.choice([10.5, 12.0, 14.0]))
            # 10.5 m: two wide lanes with kerbside strips; 12-14 m: four lanes of 3-3.5 m
            lanes = 2 if width < 12 else 4
            for i, (a, b) in enumerate(zip(path, path[1:])):
                prev = nodes[path[i - 1]] if i > 0 else nodes[a] - (nodes[b] - nodes[a])
                nxt = nodes[path[i + 2]] if i + 2 < len(path) else nodes[b] + (nodes[b] - nodes[a])
                art_edges[(a, b)] = (width, lanes, _unit(nodes[b] - prev), _unit(nxt - nodes[a]))
        for (a, b) in edges:
            e = _Edge(a, b)
            key = (a, b) if (a, b) in art_edges else (b, a) if (b, a) in art_edges else None
            if key is not None:
                width, lanes, t0, t1 = art_edges[key]
                if key != (a, b):
                    t0, t1 = -t1, -t0
                e.kind, e.width, e.lanes, e.centre_style = "arterial", width, lanes, "double"
                e.sidewalk = float(rng.uniform(3.0, 4.0))
                e.ta, e.tb = t0, t1
            else:
                u = rng.random()
                if u < 0.25:
                    e.kind, e.width, e.lanes = "collector", float(rng.choice([8.0, 9.0])), 2
                elif u < 0.85:
                    e.kind, e.width, e.lanes = "local", float(rng.choice([5.5, 6.0, 6.5, 7.0])), 2
                else:
                    e.kind, e.width, e.lanes = "lane", float(rng.choice([3.5, 4.0, 4.5])), 1
                e.sidewalk = 0.0 if rng.random() < 0.15 else float(rng.uniform(2.0, 3.5))
                e.centre_style = "dashed" if rng.random() < 0.5 else "solid"
                d = _unit(nodes[b] - nodes[a])
                bend = rng.random() < 0.5
                dev = math.radians(24) if bend else math.radians(5)
                e.ta = _rot(d, rng.uniform(-dev, dev))
                e.tb = _rot(d, rng.uniform(-dev, dev))
            E[(a, b)] = e
    for e in E.values():
        e.points = _hermite(nodes[e.a], nodes[e.b], e.ta, e.tb)
    if style != "grid":
        # straighten curved minor roads that cross another road without a junction
        from shapely.geometry import LineString
        from shapely.strtree import STRtree

        keys = list(E)
        for _ in range(3):
            lines = [LineString(E[k].points[2:-2]) for k in keys]
            tree = STRtree(lines)
            changed = False
            for i, k in enumerate(keys):
                for j in tree.query(lines[i]):
                    j = int(j)
                    if j <= i:
                        continue
                    k2 = keys[j]
                    if set(k) & set(k2):
                        continue
                    if lines[i].intersects(lines[j]):
                        for kk in (k, k2):
                            e = E[kk]
                            if e.kind != "arterial":
                                d = _unit(nodes[e.b] - nodes[e.a])
                                e.ta, e.tb = d, d
                                e.points = _hermite(nodes[e.a], nodes[e.b], d, d)
                                changed = True
            if not changed:
                break
    return E, arterial_paths


# ---------------------------------------------------------------------------------------
# rasterization helpers
# ---------------------------------------------------------------------------------------
class _Canvas:
    def __init__(self, frame: MapFrame):
        self.frame = frame
        self.shape = frame.shape
        self.res = frame.resolution

    # the town's widths in metres on raster's drawing functions (the vector rasterizer's too)
    def px(self, metres: float) -> int:
        return max(1, int(round(metres / self.res)))

    def polyline(self, img, xy, width_m, value=1):
        draw_polylines(img, self.frame, [xy], value, thickness=self.px(width_m))

    def lines(self, img, polys, value=1, width_m=None):
        draw_polylines(img, self.frame, polys, value, thickness=1 if width_m is None else self.px(width_m))

    def polygon(self, img, xy, value=1):
        fill_polygons(img, self.frame, [xy], value)

    def polygons(self, img, polys, value=1):
        fill_polygons(img, self.frame, polys, value)

    def disc(self, img, xy, radius_m, value=1):
        fill_disc(img, self.frame, xy, radius_m, value)


def _rect(centre, tangent, length, depth):
    """Corners (4, 2) of a rectangle centred at ``centre``, ``length`` along ``tangent``."""
    t = _unit(np.asarray(tangent, float))
    n = np.array([-t[1], t[0]])
    hl, hd = length / 2, depth / 2
    c = np.asarray(centre, float)
    return np.array([c - t * hl - n * hd, c + t * hl - n * hd, c + t * hl + n * hd, c - t * hl + n * hd])


def _resample(points, step=1.0):
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil(s[-1] / step)) + 1)
    si = np.linspace(0, s[-1], n)
    return np.stack([np.interp(si, s, points[:, 0]), np.interp(si, s, points[:, 1])], -1), si


def _offset(points, d):
    """Polyline offset by ``d`` metres to the left (+) of its direction."""
    t = np.gradient(points, axis=0)
    t /= np.maximum(np.hypot(*t.T), 1e-9)[:, None]
    n = np.stack([-t[:, 1], t[:, 0]], -1)
    return points + d * n


def _sub(points, s, s0, s1):
    """Part of a polyline between arclengths s0 < s1 (interpolated ends)."""
    if s1 - s0 <= 1e-6:
        return None
    inner = (s > s0) & (s < s1)
    x0 = [np.interp(s0, s, points[:, 0]), np.interp(s0, s, points[:, 1])]
    x1 = [np.interp(s1, s, points[:, 0]), np.interp(s1, s, points[:, 1])]
    return np.vstack([x0, points[inner], x1])


def _dashes(points, s, s0, s1, dash, gap, phase=0.0):
    out = []
    a = s0 + phase
    while a < s1:
        b = min(a + dash, s1)
        p = _sub(points, s, a, b)
        if p is not None and b - a > 0.4:
            out.append(p)
        a += dash + gap
    return out


def _zebra(road: Road, s0: float, s1: float) -> list[np.ndarray]:
    """Zebra stripes (2-point polylines) across ``road`` between arclengths s0 < s1:
    one-pixel stripes (0.5 m at the default 0.5 m/px) every 1.1 m, running along the road."""
    c, t = road.point_at(0.5 * (s0 + s1))
    nrm = np.array([-t[1], t[0]])
    depth = s1 - s0
    half = road.width / 2 - 0.3
    out = []
    off = -half + 0.25
    while off <= half - 0.25:
        p = c + nrm * off
        out.append(np.array([p - t * depth / 2, p + t * depth / 2]))
        off += 1.1
    return out


def _stop_bar(road: Road, s: float, approach_sign: int) -> np.ndarray:
    """A stop line at arclength ``s`` across the half of the road used by traffic
    moving in direction ``approach_sign`` along it (right-hand traffic); the whole
    width on one-lane roads."""
    c, t = road.point_at(s)
    nrm = np.array([-t[1], t[0]])
    approach = approach_sign * t
    right = np.array([approach[1], -approach[0]])
    if road.lanes <= 1:
        return np.array([c - nrm * (road.width / 2 - 0.2), c + nrm * (road.width / 2 - 0.2)])
    return np.array([c + right * 0.2, c + right * (road.width / 2 - 0.3)])


def _dividers(road: Road, centre_style: str, a0: float, a1: float, rng) -> list[np.ndarray]:
    """Centre line (solid, double solid or dashed 3 m / 6 m) and dashed lane lines."""
    cl, out = road.points, []
    if centre_style == "double":
        for d in (-0.25, 0.25):
            p = _sub(_offset(cl, d), road.s, a0, a1)
            if p is not None:
                out.append(p)
    elif centre_style == "solid":
        p = _sub(cl, road.s, a0, a1)
        if p is not None:
            out.append(p)
    else:
        out += _dashes(cl, road.s, a0, a1, 3.0, 6.0, phase=float(rng.uniform(0, 3)))
    per_dir = max(1, road.lanes // 2)
    lane_w = road.width / (2 * per_dir)
    for j in range(1, per_dir):
        for sgn in (-1, 1):
            out += _dashes(_offset(cl, sgn * j * lane_w), road.s, a0, a1, 3.0, 6.0,
                           phase=float(rng.uniform(0, 3)))
    return out


# ---------------------------------------------------------------------------------------
# the generator
# ---------------------------------------------------------------------------------------
@dataclass
class _Network:
    """The road graph that reaches the map: junction nodes, edges by (a, b), edges per node."""

    nodes: np.ndarray
    edges: dict
    incident: dict

    def leaving_dir(self, k, n):
        e = self.edges[k]
        return _unit(e.ta) if n == e.a else _unit(-e.tb)


@dataclass
class _Layers:
    """The town's rasters while they are drawn (uint8 masks, float32 heights)."""

    drivable: np.ndarray
    side_ext: np.ndarray  # carriageway plus sidewalks
    cross: np.ndarray
    stop: np.ndarray
    divider: np.ndarray
    carpark: np.ndarray
    paint_extra: np.ndarray  # paint that is no class (edge lines, stall lines)
    obstacle: np.ndarray
    lowered_kerb: np.ndarray
    island: np.ndarray

    @classmethod
    def empty(cls, shape):
        masks = {f: np.zeros(shape, np.uint8) for f in cls.__dataclass_fields__ if f != "obstacle"}
        return cls(obstacle=np.zeros(shape, np.float32), **masks)


#: bytes a town pixel takes at the builder's peak (see make_town)
_TOWN_PEAK_BYTES = 32


def make_town(seed: int, *, size_m: float = 1000.0, resolution: float = 0.5, style: str = "organic") -> Town:
    """Generate a synthetic town (see the module docstring for what it contains).

    Parameters
    ----------
    seed : int
        Non-negative; the same seed gives byte-identical output.
    size_m : float
        Edge length of the square town, metres; bounds are ``(0, 0, size_m, size_m)``.
    resolution : float
        Metres per pixel of every raster.
    style : {"organic", "grid"}
        Irregular town or a regular Manhattan grid.

    Returns
    -------
    Town
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    if not (is_finite_number(size_m) and 100.0 <= size_m <= 20000.0):  # numpy's float32 too; True is no size
        raise ValueError(f"size_m must be between 100 and 20000 metres, got {size_m!r}")
    size_m = float(size_m)  # an int 1000 and a float32 draw the same town as 1000.0
    # one random stream for every step, drawn in this order: a step that draws more or
    # fewer numbers changes every later step of the same seed
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x70E1, STYLES.index(style)]))
    frame = MapFrame((0.0, 0.0, float(size_m), float(size_m)), resolution)
    from ..raster import check_raster_size, max_raster_mb

    # ~10 uint8 masks, the float32 obstacle, ground and terrain, and the 6-class map at the peak: counted as that
    # many one-byte layers, and said so ("x 1 layer(s), about 47.68 GiB" of a 20 km town explained nothing)
    largest_m = resolution * math.sqrt(max_raster_mb() * 2 ** 20 / _TOWN_PEAK_BYTES)
    check_raster_size(frame.shape, _TOWN_PEAK_BYTES, 1.0,
                      what=f"{size_m:g} m synthetic town at {resolution:g} m/px (its builder holds "
                           f"{_TOWN_PEAK_BYTES} bytes a pixel at its peak, counted as that many one-byte layers: "
                           f"masks, height fields, the class map; a town of at most about {largest_m:.0f} m fits "
                           f"the limit)")
    cvs = _Canvas(frame)
    net = _road_network(rng, size_m, style)
    roundabouts = _roundabouts(rng, net, style)
    roads, road_of = _roads(net, _junction_clearance(net, roundabouts))
    lay = _Layers.empty(frame.shape)
    _streets(cvs, rng, lay, roads, net, roundabouts)
    _markings(cvs, rng, lay, roads, road_of, net, roundabouts)
    park_cars, blocked = _carparks(cvs, rng, lay, roads, size_m)
    walkway = (lay.side_ext > 0) & (lay.drivable == 0) & (lay.island == 0)
    walkway[lay.lowered_kerb > 0] = False
    # every roundabout island edge is kerbed (raised), its interior is grass (no class)
    _buildings(cvs, rng, lay, roads, blocked, size_m)
    _cars_and_poles(cvs, rng, lay, roads, park_cars)
    ground = _ground_height(rng, lay, walkway)
    return _town(lay, walkway, ground, frame, roads, net, roundabouts, seed, style)


def _road_network(rng, size_m, style) -> _Network:
    """The road graph of the style, keeping only the roads that come near the map."""
    if style == "grid":
        nodes, edges, xs, ys = _grid_graph(rng, size_m)
        E, _ = _build_edges(rng, nodes, edges, size_m, style, (xs, ys))
    else:
        nodes, edges = _organic_graph(rng, size_m)
        edges = _largest_component(len(nodes), edges)
        E, _ = _build_edges(rng, nodes, edges, size_m, style)

    keep = {}
    for k, e in E.items():
        p = e.points
        if (p[:, 0].max() > -30 and p[:, 0].min() < size_m + 30 and p[:, 1].max() > -30
                and p[:, 1].min() < size_m + 30):
            keep[k] = e
    E = keep
    incident: dict[int, list[tuple[int, int]]] = {}
    for k in E:
        incident.setdefault(k[0], []).append(k)
        incident.setdefault(k[1], []).append(k)
    return _Network(nodes, E, incident)


def _roundabouts(rng, net: _Network, style) -> dict:
    """Roundabouts at some junctions away from arterials: node -> (outer, island radius)."""
    E, nodes = net.edges, net.nodes
    roundabouts = {}
    if style == "organic":
        for n, ks in net.incident.items():
            if 3 <= len(ks) <= 5 and all(E[k].kind != "arterial" for k in ks) and rng.random() < 0.12:
                if all(np.hypot(*(nodes[n] - nodes[m])) > 150 for m in roundabouts):
                    outer = float(rng.uniform(13.0, 19.0))
                    roundabouts[n] = (outer, outer - float(rng.uniform(6.0, 7.5)))
    return roundabouts


def _junction_clearance(net: _Network, roundabouts) -> dict:
    """Per (edge, node): how far the junction box reaches along the edge, metres."""
    E = net.edges
    clear: dict[tuple[tuple[int, int], int], float] = {}
    for n, ks in net.incident.items():
        for k in ks:
            if len(ks) <= 2 and n not in roundabouts:
                clear[(k, n)] = 0.0
                continue
            d = net.leaving_dir(k, n)
            r = max(E[o].width for o in ks) / 2 + 2.0
            for o in ks:
                if o == k:
                    continue
                th = math.acos(np.clip(np.dot(d, net.leaving_dir(o, n)), -1, 1))
                th = max(th, math.radians(25))
                r = max(r, (E[o].width / 2) / math.sin(th) + (E[k].width / 2) / math.tan(th) + 4.0
                        if th < math.pi / 2 else r)
            if n in roundabouts:
                r = max(r, roundabouts[n][0] + 1.0)
            clear[(k, n)] = min(r, 35.0)
    return clear


def _roads(net: _Network, clear) -> tuple[list, dict]:
    """The edges as :class:`Road` (resampled every metre), in edge order, and edge -> road index."""
    E = net.edges
    roads = []
    for k in sorted(E):
        e = E[k]
        pts, s = _resample(e.points, 1.0)
        trim = (clear.get((k, e.a), 0.0), clear.get((k, e.b), 0.0))
        roads.append(Road(pts, s, e.width, e.lanes, e.sidewalk, e.kind, e.a, e.b, trim))
    return roads, {k: i for i, k in enumerate(sorted(E))}


def _streets(cvs, rng, lay: _Layers, roads, net: _Network, roundabouts) -> None:
    """Carriageways and sidewalks, junction kerbs rounded, roundabout rings around islands."""
    import cv2

    frame, resolution = cvs.frame, cvs.res
    H, W = frame.shape
    drivable, side_ext, island = lay.drivable, lay.side_ext, lay.island
    for r in roads:
        cvs.polyline(drivable, r.points, r.width)
        if r.sidewalk > 0:
            cvs.polyline(side_ext, r.points, r.width + 2 * r.sidewalk)
        else:
            cvs.polyline(side_ext, r.points, r.width)

    # junction kerbs: round the corners by a closing around every junction
    for n, ks in net.incident.items():
        if len(ks) < 3 and n not in roundabouts:
            continue
        c = frame.to_pixel(net.nodes[n])
        rad = int(round(40.0 / resolution))
        c0, r0 = int(c[0]) - rad, int(c[1]) - rad
        cs, rs = slice(max(0, c0), min(W, c0 + 2 * rad)), slice(max(0, r0), min(H, r0 + 2 * rad))
        if cs.stop <= cs.start or rs.stop <= rs.start:
            continue
        kr = int(round(rng.uniform(4.0, 6.0) / resolution))
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * kr + 1, 2 * kr + 1))
        for img in (drivable, side_ext):
            roi = img[rs, cs]
            pad = cv2.copyMakeBorder(roi, kr, kr, kr, kr, cv2.BORDER_REPLICATE)
            closed = cv2.morphologyEx(pad, cv2.MORPH_CLOSE, ker)[kr:-kr, kr:-kr]
            yy, xx = np.mgrid[rs, cs]
            near = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < (35.0 / resolution) ** 2
            roi[near] = np.maximum(roi[near], closed[near])

    # roundabouts: ring of drivable around a raised island
    for n, (outer, inner) in roundabouts.items():
        cvs.disc(drivable, net.nodes[n], outer)
        cvs.disc(side_ext, net.nodes[n], outer + 3.0)
        cvs.disc(island, net.nodes[n], inner)
    drivable[island > 0] = 0


def _markings(cvs, rng, lay: _Layers, roads, road_of, net: _Network, roundabouts) -> None:
    """Zebras and stop lines at junction mouths and mid-block, dividers, arterial edge lines."""
    E, incident = net.edges, net.incident
    cross_polys, stop_polys, div_polys = [], [], []
    for k, ri in road_of.items():
        r = roads[ri]
        e = E[k]
        s0, s1 = r.trim[0], r.length - r.trim[1]
        ends = []  # (node, arclength of the junction mouth, +1 if the road leaves the node)
        for n, at, sign in ((e.a, s0, +1), (e.b, s1, -1)):
            if len(incident.get(n, [])) >= 3 or n in roundabouts:
                ends.append((n, at, sign))
        # zebra crossings and stop lines at junction mouths
        mk0, mk1 = s0, s1
        for n, at, sign in ends:
            has_art = any(E[o].kind == "arterial" for o in incident[n] if o != k)
            depth = float(rng.uniform(3.0, 4.0))
            crossing = (rng.random() < 0.55) and r.sidewalk > 0 and r.length > 40
            x0 = at + sign * 1.0
            if crossing:
                cross_polys += _zebra(r, *sorted((x0, x0 + sign * depth)))
                x0 += sign * (depth + 1.0)
            wants_stop = n not in roundabouts and (
                (has_art and r.kind != "arterial") or rng.random() < 0.5)
            if wants_stop and r.length > 30:
                stop_polys.append(_stop_bar(r, x0, -sign))
                x0 += sign * 0.5
            if sign > 0:
                mk0 = max(mk0, x0 + 0.5)
            else:
                mk1 = min(mk1, x0 - 0.5)
        # a mid-block zebra on some long streets, with stop lines on both approaches
        spans = [(mk0, mk1)]
        if r.sidewalk > 0 and mk1 - mk0 > 120.0 and rng.random() < 0.35:
            depth = float(rng.uniform(3.0, 4.0))
            m0 = float(rng.uniform(mk0 + 40.0, mk1 - 40.0 - depth))
            cross_polys += _zebra(r, m0, m0 + depth)
            for at, sign in ((m0 - 1.5, +1), (m0 + depth + 1.5, -1)):
                stop_polys.append(_stop_bar(r, at, sign))
            spans = [(mk0, m0 - 2.5), (m0 + depth + 2.5, mk1)]
        # dividers
        for a0, a1 in spans:
            if r.lanes >= 2 and a1 - a0 > 4.0:
                div_polys += _dividers(r, e.centre_style, a0, a1, rng)
            if r.kind == "arterial":  # edge lines are paint, not dividers
                for sgn in (-1, 1):
                    p = _sub(_offset(r.points, sgn * (r.width / 2 - 0.4)), r.s, a0, a1)
                    if p is not None:
                        cvs.lines(lay.paint_extra, [p])

    cvs.lines(lay.cross, cross_polys)
    cvs.lines(lay.stop, stop_polys, width_m=0.5)
    cvs.lines(lay.divider, div_polys)


def _carparks(cvs, rng, lay: _Layers, roads, size_m) -> tuple[list, np.ndarray]:
    """Carparks beside minor roads, behind the sidewalk, with a driveway and stall rows.

    Returns the cars parked in the stalls ``[(centre, tangent, length, width, height)]`` and
    the mask of ground already taken (streets, sidewalks, carparks).
    """
    import cv2

    drivable, carpark = lay.drivable, lay.carpark
    blocked = cv2.dilate(lay.side_ext, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n_cp = max(1, int(round(rng.uniform(0.8, 1.4) * (size_m / 1000.0) ** 2 * 14)))
    minor = [i for i, r in enumerate(roads) if r.kind in ("local", "collector") and r.length > 80]
    park_cars = []
    tries = 0
    while n_cp > 0 and minor and tries < 200:
        tries += 1
        r = roads[int(rng.choice(minor))]
        s_at = float(rng.uniform(r.trim[0] + 20, max(r.trim[0] + 21, r.length - r.trim[1] - 20)))
        c, t = r.point_at(s_at)
        side = 1 if rng.random() < 0.5 else -1
        nrm = np.array([-t[1], t[0]]) * side
        length, depth = float(rng.uniform(25, 60)), float(rng.uniform(20, 45))
        gap = r.width / 2 + r.sidewalk + float(rng.uniform(1.0, 4.0))
        centre = c + nrm * (gap + depth / 2)
        poly = _rect(centre, t, length, depth)
        if not _free(cvs, blocked, poly):
            continue
        if np.any(poly < 0) or np.any(poly > size_m):
            continue
        n_cp -= 1
        cvs.polygon(carpark, poly)
        cvs.polygon(blocked, _rect(centre, t, length + 4, depth + 4))
        # driveway from the carriageway into the carpark
        drive = np.array([c, c + nrm * (gap + 2.0)])
        cvs.polyline(drivable, drive, 6.0)
        cvs.polyline(lay.lowered_kerb, drive, 6.0)
        # stall rows along the carpark's far and near edges: paint lines + parked cars
        for row_sign in (-1, 1):
            row_c = centre + nrm * row_sign * (depth / 2 - 2.6)
            n_st = int((length - 4) // 2.6)
            for j in range(n_st + 1):
                x = -length / 2 + 2 + j * 2.6
                base = row_c + t * x
                paint_line = np.array([base - nrm * row_sign * 2.5, base + nrm * row_sign * 2.5])
                cvs.lines(lay.paint_extra, [paint_line])
                if j < n_st and rng.random() < 0.6:
                    park_cars.append((base + t * 1.3, nrm, 4.5, 1.85, float(rng.uniform(1.4, 1.9))))
    drivable[carpark > 0] = 1
    return park_cars, blocked


def _buildings(cvs, rng, lay: _Layers, roads, blocked, size_m) -> None:
    """Buildings set back behind the sidewalks (a second row in dense parts), then larger
    ones in the block interiors where room is left; heights into ``lay.obstacle``."""
    import cv2

    frame, resolution = cvs.frame, cvs.res
    density = _smooth_noise(rng, (64, 64), 24, octaves=2)
    building_polys, building_h = [], []
    for r in roads:
        if r.length < 15:
            continue
        for side in (-1, 1):
            s_at = r.trim[0] + float(rng.uniform(0, 8))
            while s_at < r.length - r.trim[1] - 5:
                frontage = float(rng.uniform(10, 32))
                c, t = r.point_at(s_at + frontage / 2)
                if not (0 <= c[0] <= size_m and 0 <= c[1] <= size_m):
                    s_at += frontage
                    continue
                dv = density[min(63, int(c[1] / size_m * 64)), min(63, int(c[0] / size_m * 64))]
                nrm = np.array([-t[1], t[0]]) * side
                depth = float(rng.uniform(10, 28))
                setback = float(rng.uniform(1.0, 6.0))
                gap = r.width / 2 + max(r.sidewalk, 1.5) + setback
                if rng.random() < 0.25 + 0.7 * dv:
                    poly = _rect(c + nrm * (gap + depth / 2), t, frontage, depth)
                    if _free(cvs, blocked, poly):
                        cvs.polygon(blocked, _rect(c + nrm * (gap + depth / 2), t, frontage + 2, depth + 2))
                        building_polys.append(poly)
                        building_h.append(float(rng.uniform(5, 9) if rng.random() < 0.6 else rng.uniform(9, 20)))
                        # a second row behind the first in dense parts
                        if rng.random() < dv:
                            d2 = float(rng.uniform(10, 24))
                            c2 = c + nrm * (gap + depth + float(rng.uniform(2.0, 6.0)) + d2 / 2)
                            poly2 = _rect(c2, t, float(rng.uniform(10, frontage + 4)), d2)
                            if _free(cvs, blocked, poly2):
                                cvs.polygon(blocked, _rect(c2, t, frontage + 2, d2 + 2))
                                building_polys.append(poly2)
                                building_h.append(float(rng.uniform(5, 14)))
                s_at += frontage + float(rng.uniform(0.5, 8.0))
    # block interiors: larger buildings (halls, courtyard blocks) where room is left
    free_dist = cv2.distanceTransform((blocked == 0).astype(np.uint8), cv2.DIST_L2, 3) * resolution
    cand = np.argwhere(free_dist > 9.0)
    if len(cand):
        _, _, _, tree = _centre_tree(roads)
        tangents = _centre_tangents(roads)
        pick = cand[rng.choice(len(cand), size=min(len(cand), int(3 * (size_m / 100.0) ** 2)), replace=False)]
        for rr, cc in pick:
            xy = frame.pixel_center(rr, cc)
            dv = density[min(63, int(xy[1] / size_m * 64)), min(63, int(xy[0] / size_m * 64))]
            if rng.random() > 0.2 + 0.8 * dv:
                continue
            room = float(free_dist[rr, cc])
            _, j = tree.query(xy)
            t = tangents[j]
            length = float(rng.uniform(12, min(60.0, 2 * room)))
            depth = float(rng.uniform(12, min(40.0, 2 * room)))
            poly = _rect(xy, t, length, depth)
            if _free(cvs, blocked, poly):
                cvs.polygon(blocked, _rect(xy, t, length + 4, depth + 4))
                building_polys.append(poly)
                building_h.append(float(rng.uniform(6, 20)))
    for poly, h in zip(building_polys, building_h):
        _max_poly(cvs, lay.obstacle, poly, h)


def _cars_and_poles(cvs, rng, lay: _Layers, roads, park_cars) -> None:
    """Cars parked along ~50 % of minor kerbs (and the carparks' ``park_cars``), poles along
    sidewalks; heights into ``lay.obstacle``."""
    obstacle = lay.obstacle
    park_cars = list(park_cars)
    for r in roads:
        if r.kind in ("local", "collector") and r.width >= 6.0:
            for side in (-1, 1):
                if rng.random() < 0.5:
                    continue
                s_at = r.trim[0] + 8
                while s_at < r.length - r.trim[1] - 8:
                    if rng.random() < 0.55:
                        c, t = r.point_at(s_at)
                        nrm = np.array([-t[1], t[0]]) * side
                        park_cars.append((c + nrm * (r.width / 2 - 1.1), t, 4.5, 1.8,
                                          float(rng.uniform(1.4, 1.9))))
                    s_at += float(rng.uniform(6.0, 8.0))
        if r.sidewalk > 0:
            for side in (-1, 1):
                s_at = r.trim[0] + float(rng.uniform(3, 20))
                while s_at < r.length - r.trim[1] - 3:
                    c, t = r.point_at(s_at)
                    nrm = np.array([-t[1], t[0]]) * side
                    cvs.disc(obstacle, c + nrm * (r.width / 2 + r.sidewalk - 0.5), 0.25,
                             float(rng.uniform(5.0, 9.0)))
                    s_at += float(rng.uniform(25, 40))
    for centre, t, length, width, h in park_cars:
        _max_poly(cvs, obstacle, _rect(centre, t, length, width), h)


def _ground_height(rng, lay: _Layers, walkway) -> np.ndarray:
    """Ground elevation: road 0, kerbed ground +0.15, other ground +0.12, on a smooth terrain."""
    import cv2

    H, W = lay.drivable.shape
    terrain = (_smooth_noise(rng, (H // 8 + 1, W // 8 + 1), 60, octaves=2) - 0.5) * 1.0
    terrain = cv2.resize(terrain, (W, H), interpolation=cv2.INTER_LINEAR)
    ground = np.full((H, W), 0.12, np.float32)
    ground[lay.drivable > 0] = 0.0
    ground[walkway] = 0.15
    ground[lay.island > 0] = 0.15
    ground[lay.lowered_kerb > 0] = 0.02
    ground += terrain.astype(np.float32)
    return ground


def _town(lay: _Layers, walkway, ground, frame, roads, net: _Network, roundabouts, seed, style) -> Town:
    """The class layers (markings only on the carriageway) and the paint, as a :class:`Town`."""
    drivable = lay.drivable
    H, W = frame.shape
    layers = np.zeros((len(CLASSES), H, W), bool)
    layers[CLASSES.index("drivable_area")] = drivable > 0
    layers[CLASSES.index("ped_crossing")] = (lay.cross > 0) & (drivable > 0)
    layers[CLASSES.index("walkway")] = walkway
    layers[CLASSES.index("stop_line")] = (lay.stop > 0) & (drivable > 0)
    layers[CLASSES.index("carpark_area")] = lay.carpark > 0
    layers[CLASSES.index("divider")] = (lay.divider > 0) & (drivable > 0)
    paint = (layers[CLASSES.index("ped_crossing")] | layers[CLASSES.index("stop_line")]
             | layers[CLASSES.index("divider")] | ((lay.paint_extra > 0) & (drivable > 0)))
    return Town(MapRaster(layers, CLASSES, frame), ground, lay.obstacle, paint, frame, tuple(roads),
                np.asarray(net.nodes, float), roundabouts, int(seed), style)


def _centre_tree(roads):
    from scipy.spatial import cKDTree

    xy = np.concatenate([r.points for r in roads])
    return xy, None, None, cKDTree(xy)


def _centre_tangents(roads):
    out = []
    for r in roads:
        t = np.gradient(r.points, axis=0)
        out.append(t / np.maximum(np.hypot(*t.T), 1e-9)[:, None])
    return np.concatenate(out)


def _roi(cvs, poly, pad=1):
    uv = cvs.frame.to_pixel(poly)
    H, W = cvs.shape
    c0 = max(0, int(math.floor(uv[:, 0].min())) - pad)
    c1 = min(W, int(math.ceil(uv[:, 0].max())) + pad)
    r0 = max(0, int(math.floor(uv[:, 1].min())) - pad)
    r1 = min(H, int(math.ceil(uv[:, 1].max())) + pad)
    return r0, r1, c0, c1


def _poly_mask(cvs, poly, r0, r1, c0, c1):
    m = np.zeros((r1 - r0, c1 - c0), np.uint8)
    fill_polygons(m, cvs.frame, [poly], 1, corner=(c0, r0))
    return m.astype(bool)


def _free(cvs, blocked, poly) -> bool:
    r0, r1, c0, c1 = _roi(cvs, poly)
    if r1 <= r0 or c1 <= c0:
        return False
    m = _poly_mask(cvs, poly, r0, r1, c0, c1)
    return not np.any(blocked[r0:r1, c0:c1][m])


def _max_poly(cvs, img, poly, h):
    r0, r1, c0, c1 = _roi(cvs, poly)
    if r1 <= r0 or c1 <= c0:
        return
    m = _poly_mask(cvs, poly, r0, r1, c0, c1)
    sub = img[r0:r1, c0:c1]
    sub[m] = np.maximum(sub[m], h)
