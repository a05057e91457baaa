"""Vector map -> base-map raster (:class:`~bevclassic.raster.MapRaster`) at any window
and resolution.

* Areas are filled with ``cv2.fillPoly`` in fixed point (``shift`` fractional bits), so
  vertices keep sub-pixel positions. ``fillPoly`` also sets every pixel its outline
  touches, which grows a polygon by half a pixel on every side; each polygon is therefore
  first shrunk by half a pixel (``buffer(-res/2)``), so a pixel ends up set when its
  centre lies inside the true polygon (holes likewise). A polygon thinner than one pixel
  would vanish when shrunk and is filled unshrunk instead: nothing in the map is lost.
  One polygon's rings are filled together (even-odd), so holes stay empty.
* Lines are drawn at their physical width: a line wider than one pixel is buffered
  into a polygon (flat caps) and filled; every line is also traced one pixel wide, so no
  marking is ever thinner than one pixel or broken into dots. Dashes are cut along the
  whole line before clipping, so a dash pattern does not depend on the window.
* Only features meeting the window are drawn, each clipped to it first (an STR-tree
  lookup), so a small window of a large city costs little.

All metre -> pixel conversions go through :class:`~bevclassic.geometry.MapFrame`; the
drawing (fixed point, the OpenCV half-pixel shift) is :mod:`bevclassic.raster`'s
``fill_polygons`` / ``draw_polylines``, which the synthetic town draws with too.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..errors import InputError
from ..geometry import EgoFrame, MapFrame, Pose2D
from ..raster import (CLASSES, DRAW_SHIFT, BEVRaster, MapRaster, check_raster_size, draw_polylines, fill_polygons,
                      positive_finite, render_query)
from .model import AreaFeature, LineFeature, VectorMap

if TYPE_CHECKING:  # shapely loads in the functions that use it, not with the package
    from shapely.geometry import LineString, MultiLineString

__all__ = ["rasterize", "map_frame_for", "map_frame_holding", "window_frame", "check_resolution", "render_vector_query",
           "dashed"]

# drawing happens on a canvas padded by this many pixels, then cropped: OpenCV clips
# lines to the image after rounding, which would nibble at lines ending on the border
_PAD = 3


def map_frame_for(bounds: Sequence[float], resolution: float, *, margin_m: float = 0.0,
                  min_size_m: float = 0.0) -> MapFrame:
    """A north-up frame covering ``bounds`` (+ margin), snapped outwards to whole pixels of
    ``resolution`` on the global grid (multiples of the resolution), at least
    ``min_size_m`` wide and high (grown about the centre)."""
    x0, y0, x1, y1 = (float(v) for v in bounds)
    x0, y0, x1, y1 = x0 - margin_m, y0 - margin_m, x1 + margin_m, y1 + margin_m
    for lo, hi, axis in ((x0, x1, 0), (y0, y1, 1)):
        if hi - lo < min_size_m:
            c = (lo + hi) / 2
            lo, hi = c - min_size_m / 2, c + min_size_m / 2
        if axis == 0:
            x0, x1 = lo, hi
        else:
            y0, y1 = lo, hi
    r = resolution
    snap = list(MapFrame.snap_bounds((x0, y0, x1, y1), r))
    if snap[2] <= snap[0]:
        snap[2] = snap[0] + r
    if snap[3] <= snap[1]:
        snap[3] = snap[1] + r
    # nanometre bounds: a saved map reads 10.3, not 10.300000000000001
    return MapFrame(tuple(round(v, 9) for v in snap), r)


def map_frame_holding(vmap: VectorMap, frame: MapFrame) -> MapFrame:
    """``frame`` (made from ``vmap``'s own bounds), grown by a pixel east or south where a line of the map runs
    along that edge.

    A pixel holds its west and north edges, not its east and south ones (so that a window's raster is the crop
    of a larger one, and adjacent windows share no line), so a line lying on a frame's east or south edge is
    drawn in the next frame's pixels. The frame of a whole map has no next frame: such a line (a stop line or
    kerb on the map's extent) was drawn nowhere, where one on the west or north edge was. A line that crosses or
    ends on the edge keeps its pixels inside and does not grow the frame: only one with more than half a pixel of
    its length on the edge does."""
    import shapely

    x0, y0, x1, y1 = frame.bounds
    r = frame.resolution
    near = r / (1 << DRAW_SHIFT)  # the drawing's fixed point: a vertex closer than this to the edge is drawn on it
    beyond = max(r, 1.0) * 1e6
    east = shapely.box(x1 - near, y0 - beyond, x1 + beyond, y1 + beyond)
    south = shapely.box(x0 - beyond, y0 - beyond, x1 + beyond, y0 + near)

    def along(strip) -> bool:
        return any(isinstance(f, LineFeature) and f.geometry.intersection(strip).length > r / 2
                   for f in vmap.query(strip.bounds))

    grow_x, grow_y = along(east), along(south)
    if not (grow_x or grow_y):
        return frame
    return MapFrame((x0, round(y0 - r, 9) if grow_y else y0, round(x1 + r, 9) if grow_x else x1, y1), r)


def check_resolution(resolution, *, key: str = "--res") -> float:
    """``resolution`` as a positive finite float, else an :class:`InputError` naming ``key``."""
    return positive_finite(resolution, what="resolution (metres per pixel)", key=key)


def window_frame(window: Sequence[float], resolution: float, *, map_bounds: Sequence[float] | None = None,
                 key: str = "--window") -> MapFrame:
    """The canvas of a user's render window: checked, then snapped by :func:`map_frame_for`.

    Raises
    ------
    InputError
        A resolution that is not positive and finite; a window that is not 4 finite numbers,
        is inverted (x1 <= x0 or y1 <= y0, which includes zero size), or (with
        ``map_bounds``) lies wholly outside the map.
    """
    from ..geometry import four_numbers

    res = check_resolution(resolution)
    try:  # the one parser of four numbers: text ("1289" read as 1, 2, 8, 9) and bools are refused
        w = four_numbers(window, "window")
    except (TypeError, ValueError) as e:
        raise InputError(str(e), key=key) from None  # "window must be 4 finite numbers (x_min, ...), got ..."
    x0, y0, x1, y1 = w
    if not (x1 > x0 and y1 > y0):
        raise InputError(f"window [{x0:g}, {y0:g}, {x1:g}, {y1:g}] is inverted or empty: "
                         "need x1 > x0 and y1 > y0", key=key)
    if map_bounds is not None:
        mx0, my0, mx1, my1 = (float(v) for v in map_bounds)
        if x1 <= mx0 or x0 >= mx1 or y1 <= my0 or y0 >= my1:
            raise InputError(f"window [{x0:g}, {y0:g}, {x1:g}, {y1:g}] lies wholly outside the map "
                             f"(bounds [{mx0:.1f}, {my0:.1f}, {mx1:.1f}, {my1:.1f}])", key=key)
    return map_frame_for(w, res)


#: a dashed line with more dashes than this is cut only where a canvas needs it (a vertex typed a few
#: digits long made a 10,000 km divider: 1.1 million dashes, 30 s and 590 MB for one 400 m window)
_DASHES_WHOLE_MAX = 20_000


def dashed(line: LineString, dash_m: tuple[float, float], *, within: Sequence[float] | None = None) -> MultiLineString:
    """Cut ``line`` into dashes of ``dash_m = (on, off)`` metres starting at its first point; with
    ``within`` (x0, y0, x1, y1) only the dashes of the segments that meet that box (the same dashes,
    the pattern still counted from the first point)."""
    from shapely.geometry import LineString, MultiLineString
    from shapely.ops import substring

    on, off = dash_m
    length = line.length
    if within is None:
        spans = [(0.0, length)]
    else:
        xy = np.asarray(line.coords, float)[:, :2]
        at = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
        lo, hi = np.minimum(xy[:-1], xy[1:]), np.maximum(xy[:-1], xy[1:])
        x0, y0, x1, y1 = within
        meets = (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
        spans = []
        for i in np.flatnonzero(meets):  # the part of each segment inside the box (Liang-Barsky)
            t = _inside(xy[i], xy[i + 1], within)
            if t is not None:
                spans.append((at[i] + t[0] * (at[i + 1] - at[i]), at[i] + t[1] * (at[i + 1] - at[i])))
    parts = []
    period = on + off
    done = -math.inf  # the dashes start at k * period, each cut once though two segments meet it
    for a, b in sorted(spans):
        s = max(math.floor(a / period) * period, done)  # the dash that covers a, whole
        while s < b:
            done = s + period
            e = min(s + on, length)
            if e > s:
                seg = substring(line, s, e)
                if isinstance(seg, LineString) and seg.length > 0:
                    parts.append(seg)
            s += period
    if within is not None:
        return MultiLineString(parts)
    return MultiLineString(parts) if parts else MultiLineString([line])


def _inside(p: np.ndarray, q: np.ndarray, box: Sequence[float]) -> tuple[float, float] | None:
    """The parameters (t0, t1) in [0, 1] of the part of segment p -> q inside ``box``, or None."""
    t0, t1 = 0.0, 1.0
    d = q - p
    for dv, lo_, hi_, pv in ((d[0], box[0], box[2], p[0]), (d[1], box[1], box[3], p[1])):
        if dv == 0:
            if not lo_ <= pv <= hi_:
                return None
            continue
        a, b = (lo_ - pv) / dv, (hi_ - pv) / dv
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return (t0, t1) if t0 <= t1 else None


def _fill_exact(mask: np.ndarray, frame: MapFrame, geom) -> None:
    """Fill so that exactly the pixels whose centres are inside ``geom`` are set."""
    half = frame.resolution / 2
    for poly in getattr(geom, "geoms", [geom]):
        if poly.is_empty or poly.geom_type not in ("Polygon", "MultiPolygon"):
            continue
        inner = poly.buffer(-half, join_style="mitre", mitre_limit=10.0)
        _fill(mask, frame, poly if inner.is_empty else inner)


def _fill(mask: np.ndarray, frame: MapFrame, geom) -> None:
    for poly in getattr(geom, "geoms", [geom]):
        if poly.geom_type == "Polygon" and not poly.is_empty:
            rings = [poly.exterior.coords] + [h.coords for h in poly.interiors]
            fill_polygons(mask, frame, rings, 1, pad=_PAD)
        elif poly.geom_type in ("MultiPolygon", "GeometryCollection"):
            _fill(mask, frame, poly)


def _trace(mask: np.ndarray, frame: MapFrame, geom) -> None:
    lines = [g.coords for g in getattr(geom, "geoms", [geom]) if g.geom_type == "LineString" and not g.is_empty]
    draw_polylines(mask, frame, lines, 1, pad=_PAD)


def _line_geometry(vmap: VectorMap, f: LineFeature, clip: Sequence[float]):
    if f.dash_m is None:
        return f.geometry
    if f.geometry.length > _DASHES_WHOLE_MAX * (f.dash_m[0] + f.dash_m[1]):
        return dashed(f.geometry, f.dash_m, within=clip)  # not cached: memory stays at a window's dashes
    cache = vmap.__dict__.setdefault("_dashes", {})  # lazy cache on the immutable map
    g = cache.get(f.id)
    if g is None:
        g = cache[f.id] = dashed(f.geometry, f.dash_m)
    return g


def rasterize(vmap: VectorMap, frame: MapFrame, *, classes: Sequence[str] = CLASSES) -> MapRaster:
    """Draw ``vmap`` on the canvas ``frame``.

    Parameters
    ----------
    vmap : the vector map (world metres).
    frame : north-up canvas (bounds + resolution); see :func:`map_frame_for`.
    classes : layer order of the result (classes absent from the map stay empty).

    Returns
    -------
    MapRaster with layers (len(classes), H, W) bool.
    """
    import shapely

    h, w = frame.shape
    res = frame.resolution
    # uint8 canvas, bool copy and the stacked result per class
    check_raster_size((h + 2 * _PAD, w + 2 * _PAD), len(classes), 3.0,
                      what=f"map raster of {list(frame.bounds)} at {res} m/px", file=vmap.source or None)
    masks = {c: np.zeros((h + 2 * _PAD, w + 2 * _PAD), np.uint8) for c in classes}
    x0, y0, x1, y1 = frame.bounds
    pad = 2 * res
    clip = (x0 - pad, y0 - pad, x1 + pad, y1 + pad)
    for f in vmap.query(clip):
        if f.cls not in masks:
            continue
        mask = masks[f.cls]
        if isinstance(f, AreaFeature):
            g = shapely.clip_by_rect(f.geometry, *clip)
            if not g.is_empty:
                _fill_exact(mask, frame, g)
            continue
        # clip with room for the half width so buffered ends are not cut square at the edge
        room = (clip[0] - f.width_m, clip[1] - f.width_m, clip[2] + f.width_m, clip[3] + f.width_m)
        g = shapely.clip_by_rect(_line_geometry(vmap, f, room), *room)
        if g.is_empty:
            continue
        if f.width_m > res:
            # fillPoly adds half a pixel per side: buffer by (width - 1 px) / 2
            _fill(mask, frame, g.buffer((f.width_m - res) / 2, cap_style="flat", join_style="mitre",
                                        mitre_limit=2.0))
        _trace(mask, frame, g)
    layers = (np.stack([masks[c][_PAD:_PAD + h, _PAD:_PAD + w].astype(bool) for c in classes]) if classes
              else np.zeros((0, h, w), bool))
    return MapRaster(layers, tuple(classes), frame)


def render_vector_query(vmap: VectorMap, pose: Pose2D, frame: EgoFrame, *,
                        classes: Sequence[str] = CLASSES) -> BEVRaster:
    """The ground-truth BEV query at ``pose``, drawn from the vector map.

    Only the query's footprint (plus one pixel) is rasterized, north-up at the query's
    resolution, and resampled into the ego frame with nearest neighbour; pixels outside
    the map's bounds are marked invalid (unknown), not "no road".
    """
    fh, fw = frame.extent_m
    half = 0.5 * math.hypot(fh, fw) + 2 * frame.resolution
    local = map_frame_for((pose.x - half, pose.y - half, pose.x + half, pose.y + half), frame.resolution)
    q = render_query(rasterize(vmap, local, classes=classes), pose, frame)
    # outside the vector map's extent nothing is known
    mb = vmap.bounds
    ego_xy = frame.pixel_centers_ego().reshape(-1, 2)
    world = pose.transform(ego_xy).reshape(frame.shape + (2,))
    inside = ((world[..., 0] >= mb[0]) & (world[..., 0] <= mb[2]) &
              (world[..., 1] >= mb[1]) & (world[..., 1] <= mb[3]))
    return BEVRaster(q.layers, q.classes, frame, q.valid & inside)
