"""The one vector-map model: typed area and line features, each with a class.

Every reader (nuScenes, GeoJSON, Argoverse 2, Lanelet2) turns its file into a
:class:`VectorMap`, and :func:`bevclassic.vector.rasterize.rasterize` turns any
``VectorMap`` into a base-map :class:`~bevclassic.raster.MapRaster`.

* :class:`AreaFeature`: a polygon with holes (a shapely ``Polygon`` or ``MultiPolygon``),
  always valid: a self-intersecting ring is repaired with ``shapely.make_valid`` and
  the repair is recorded in :attr:`VectorMap.repairs` (never silently dropped).
* :class:`LineFeature`: a polyline with a physical width in metres (painted markings,
  stop lines) and an optional dash pattern.

Coordinates are metres in a local metric world frame (x east, y north), named by
:attr:`VectorMap.frame` (e.g. ``"nuscenes:singapore-onenorth"``, ``"av2:PIT city"``,
``"lanelet2:utm32N-(456000,5428000)"``); maps read from latitude/longitude also carry
their :class:`~bevclassic.geodesy.Projection` (:attr:`VectorMap.projection`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence, Union

import numpy as np

from ..errors import InputError
from ..raster import CLASSES

if TYPE_CHECKING:  # shapely loads in the functions that use it, not with the package
    import shapely
    from shapely.geometry import LineString, MultiPolygon, Polygon

__all__ = [
    "AreaFeature", "LineFeature", "Feature", "VectorMap", "make_area", "make_area_from_geometry", "make_line",
    "LINE_WIDTH_M", "LINE_MAX_WIDTH_M", "AREA_CLASSES", "LINE_CLASSES",
]

#: Classes that are areas in every source (filled polygons).
AREA_CLASSES = ("drivable_area", "ped_crossing", "walkway", "carpark_area")
#: Classes that usually come as painted lines (a source may also give them as polygons,
#: e.g. nuScenes stop lines are polygons).
LINE_CLASSES = ("stop_line", "divider")
#: Default painted width in metres when a source gives none: German/US lane lines are
#: 0.12-0.15 m (thin) / 0.25-0.30 m (thick), a stop line is 0.3-0.5 m.
LINE_WIDTH_M = {"divider": 0.15, "stop_line": 0.5, "ped_crossing": 0.5}
#: the widest line read (a GeoJSON ``width_m``), m: wider than any carriageway drawn as one line (OSM's
#: ``width`` is read up to 40 m). A width in centimetres (350) or millimetres is no road; and a band
#: past ~1e7 m overflowed the rasterizer's fixed-point polygons (half its pixels drawn, without a word)
LINE_MAX_WIDTH_M = 100.0


@dataclass(frozen=True, eq=False)
class AreaFeature:
    """A filled area of one class.

    Attributes
    ----------
    id : str
        The element id in its source file (token, OSM relation id, ...).
    cls : str
        One of :data:`bevclassic.raster.CLASSES`.
    geometry : shapely Polygon or MultiPolygon
        Valid, non-empty, world metres.
    """

    id: str
    cls: str
    geometry: Union[Polygon, MultiPolygon]


@dataclass(frozen=True, eq=False)
class LineFeature:
    """A painted line of one class with its physical width.

    Attributes
    ----------
    id : str
    cls : str
    geometry : shapely LineString
        At least two distinct points, world metres.
    width_m : float
        Physical width; the rasterizer never draws it thinner than one pixel.
    dash_m : (on, off) metres or None
        Dash pattern for dashed markings (None = solid).
    """

    id: str
    cls: str
    geometry: LineString
    width_m: float
    dash_m: tuple[float, float] | None = None


Feature = Union[AreaFeature, LineFeature]


@dataclass(frozen=True, eq=False)
class VectorMap:
    """A vector map: typed features in one local metric frame.

    Attributes
    ----------
    features : tuple of AreaFeature / LineFeature
    frame : str
        Name of the world frame the coordinates are in.
    source : str
        The file the map was read from (for messages).
    bounds : (x_min, y_min, x_max, y_max)
        Tight bounding box of all features, metres (computed).
    repairs : tuple of str
        One line per geometry the reader had to repair (self-intersections fixed with
        ``make_valid``, duplicate closing points, reversed bounds), naming the element id.
    notes : tuple of str
        Informational lines (skipped element types and their counts).
    lanes : tuple of LineString
        Optional lane centerlines in driving direction (used to sample realistic poses);
        never rasterized.
    projection : bevclassic.geodesy.Projection or None
        How the frame was made from WGS84 latitude/longitude (None for maps that come in
        metres); recorded in map sidecars so positions can be turned back into lat/lon.
    """

    features: tuple[Feature, ...]
    frame: str = "local"
    source: str = ""
    repairs: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    lanes: tuple[LineString, ...] = ()
    projection: object = None
    bounds: tuple[float, float, float, float] = field(init=False)

    def __post_init__(self):
        feats = tuple(self.features)
        if not feats:  # what the reader skipped says why (a class 'Drivable_Area', a building layer)
            skipped = [n for n in self.notes if "skipped" in n]
            raise InputError("the map has no features of any class in "
                             f"{list(CLASSES)} (empty map" + "".join(f"; {n}" for n in skipped) + ")",
                             file=self.source or None)
        for f in feats:
            if f.cls not in CLASSES:
                raise InputError(f"unknown class {f.cls!r} (known: {list(CLASSES)})",
                                 file=self.source or None, key=f.id)
        object.__setattr__(self, "features", feats)
        object.__setattr__(self, "repairs", tuple(self.repairs))
        object.__setattr__(self, "notes", tuple(self.notes))
        object.__setattr__(self, "lanes", tuple(self.lanes))
        b = np.array([f.geometry.bounds for f in feats], float)
        object.__setattr__(self, "bounds", (float(b[:, 0].min()), float(b[:, 1].min()),
                                            float(b[:, 2].max()), float(b[:, 3].max())))

    # -- queries ----------------------------------------------------------------------
    def query(self, bounds) -> list[Feature]:
        """Features whose bounding box meets ``bounds`` (x_min, y_min, x_max, y_max)."""
        import shapely

        tree = self.__dict__.get("_tree")
        if tree is None:
            tree = shapely.STRtree([f.geometry for f in self.features])
            object.__setattr__(self, "_tree", tree)  # a lazy cache, not a change of value
        idx = tree.query(shapely.box(*bounds))
        return [self.features[i] for i in np.sort(idx)]

    def classes_present(self) -> tuple[str, ...]:
        """Classes with at least one feature, in :data:`CLASSES` order."""
        have = {f.cls for f in self.features}
        return tuple(c for c in CLASSES if c in have)

    def count(self) -> dict[str, int]:
        """Number of features per class (every class of :data:`CLASSES`)."""
        out = {c: 0 for c in CLASSES}
        for f in self.features:
            out[f.cls] += 1
        return out

    def of_class(self, cls: str) -> list[Feature]:
        return [f for f in self.features if f.cls == cls]

    def area(self, cls: str) -> shapely.Geometry:
        """Union of the areas of ``cls`` (lines buffered by half their width)."""
        import shapely
        from shapely.geometry import Polygon

        geoms = [f.geometry if isinstance(f, AreaFeature) else
                 f.geometry.buffer(f.width_m / 2, cap_style="flat") for f in self.of_class(cls)]
        return shapely.union_all(geoms) if geoms else Polygon()

    def summary(self) -> str:
        x0, y0, x1, y1 = self.bounds
        counts = ", ".join(f"{c} {n}" for c, n in self.count().items() if n)
        return (f"{Path(self.source).name or 'map'} [{self.frame}]: {x1 - x0:.0f} m x {y1 - y0:.0f} m, "
                f"{counts}; {len(self.repairs)} repair(s)")


# --- constructors that validate and repair -------------------------------------------------
def _coords(points, *, source, key, what) -> np.ndarray:
    # JSON lists: float() would turn "12.5" and true into numbers without a word
    if isinstance(points, list) and any(isinstance(v, (bool, str)) for p in points if isinstance(p, list)
                                        for v in p):
        raise InputError(f"{what} coordinates are not numbers (a string or true/false among them)",
                         file=source, key=key)
    try:
        a = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} coordinates are not numbers", file=source, key=key) from None
    if a.ndim != 2 or a.shape[1] < 2:
        raise InputError(f"{what} must be a list of (x, y) points, got shape {a.shape}",
                         file=source, key=key)
    a = a[:, :2]
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what} has NaN or infinite coordinates", file=source, key=key)
    return a


def _ring(points, *, source, key, what) -> np.ndarray:
    a = _coords(points, source=source, key=key, what=what)
    if len(a) and np.array_equal(a[0], a[-1]):
        a = a[:-1]
    # consecutive duplicates carry no shape; they only confuse validity checks
    keep = np.ones(len(a), bool)
    keep[1:] = np.any(np.diff(a, axis=0) != 0, axis=1)
    a = a[keep]
    if len(np.unique(a, axis=0)) < 3:
        raise InputError(f"{what} has fewer than 3 distinct points ({len(a)})", file=source, key=key)
    return a


def make_area(exterior: Sequence, holes: Iterable[Sequence] = (), *, id: str, cls: str,
              source: str | Path | None = None, repairs: list[str] | None = None,
              ) -> AreaFeature | None:
    """Build a valid :class:`AreaFeature` from an exterior ring and hole rings.

    Parameters
    ----------
    exterior : (N, 2+) sequence of points, world metres (closed or open).
    holes : iterable of (M, 2+) sequences.
    id, cls : element id (for messages) and class.
    source : the file, for messages.
    repairs : list to append a repair note to (required to allow repairs at all).

    Returns
    -------
    AreaFeature, or None when the ring encloses zero area (a degenerate sliver, which is
    recorded in ``repairs``).

    Raises
    ------
    InputError
        Fewer than 3 distinct points, NaN coordinates, or a self-intersection when no
        ``repairs`` list is given; the message names the file and the element id.
    """
    import shapely
    from shapely.geometry import Polygon

    src = str(source) if source is not None else None
    ext = _ring(exterior, source=src, key=id, what="polygon exterior")
    hole_rings = []
    for j, h in enumerate(holes):
        hole_rings.append(_ring(h, source=src, key=f"{id}.holes[{j}]", what="polygon hole"))
    poly = Polygon(ext, hole_rings)
    if not poly.is_valid:
        reason = shapely.is_valid_reason(poly)
        if repairs is None:
            raise InputError(f"invalid polygon ({reason})", file=src, key=id)
        fixed = _polygonal(shapely.make_valid(poly))
        if fixed.is_empty:
            repairs.append(f"{id}: {reason}; make_valid left no area, element dropped")
            return None
        repairs.append(f"{id}: {reason}; repaired with make_valid "
                       f"(area {poly.area if math.isfinite(poly.area) else 0:.1f} -> {fixed.area:.1f} m^2)")
        poly = fixed
    if poly.area <= 0:
        if repairs is None:
            raise InputError("polygon encloses zero area", file=src, key=id)
        repairs.append(f"{id}: zero-area polygon dropped")
        return None
    return AreaFeature(str(id), cls, poly)


def make_area_from_geometry(geom, *, id: str, cls: str, source: str | Path | None = None,
                            repairs: list[str] | None = None) -> AreaFeature | None:
    """An :class:`AreaFeature` from a shapely (Multi)Polygon that a reader built itself (e.g.
    a buffered centreline): kept as it is when valid, else repaired like :func:`make_area`;
    None when it has no area (recorded in ``repairs``)."""
    import shapely

    src = str(source) if source is not None else None
    g = _polygonal(geom)
    if not g.is_empty and not g.is_valid:
        if repairs is None:
            raise InputError(f"invalid polygon ({shapely.is_valid_reason(g)})", file=src, key=id)
        repairs.append(f"{id}: {shapely.is_valid_reason(g)}; repaired with make_valid")
        g = _polygonal(shapely.make_valid(g))
    if g.is_empty or g.area <= 0:
        if repairs is not None:
            repairs.append(f"{id}: zero-area polygon dropped")
        return None
    b = np.asarray(g.bounds, float)
    if not np.all(np.isfinite(b)):
        raise InputError("polygon has NaN or infinite coordinates", file=src, key=id)
    return AreaFeature(str(id), cls, g)


def _polygonal(g) -> Polygon | MultiPolygon:
    """The polygonal part of a geometry (make_valid may return collections with lines)."""
    from shapely.geometry import MultiPolygon, Polygon

    if isinstance(g, (Polygon, MultiPolygon)):
        return g
    parts = [p for p in getattr(g, "geoms", []) if isinstance(p, (Polygon, MultiPolygon))]
    polys = []
    for p in parts:
        polys.extend(p.geoms if isinstance(p, MultiPolygon) else [p])
    return MultiPolygon(polys) if polys else Polygon()


def make_line(points: Sequence, *, id: str, cls: str, width_m: float | None = None,
              dash_m: tuple[float, float] | None = None, source: str | Path | None = None) -> LineFeature:
    """Build a :class:`LineFeature`; the width defaults to :data:`LINE_WIDTH_M` of the class.

    Raises
    ------
    InputError
        Fewer than 2 distinct points, NaN coordinates, or a width not in (0, LINE_MAX_WIDTH_M].
    """
    from shapely.geometry import LineString

    src = str(source) if source is not None else None
    a = _coords(points, source=src, key=id, what="polyline")
    if len(np.unique(a, axis=0)) < 2:
        raise InputError("polyline has fewer than 2 distinct points", file=src, key=id)
    try:  # true is no width (it drew 1 m); a list or "3,5" raised a bare TypeError / ValueError
        w = LINE_WIDTH_M.get(cls, 0.15) if width_m is None else float(width_m)
        if isinstance(width_m, bool):
            raise TypeError
    except (TypeError, ValueError):
        raise InputError(f"line width must be a number of metres, got {width_m!r:.40}", file=src, key=id) from None
    if not (math.isfinite(w) and w > 0):
        raise InputError(f"line width must be positive, got {width_m!r}", file=src, key=id)
    if w > LINE_MAX_WIDTH_M:
        raise InputError(f"line width {w:g} m is more than {LINE_MAX_WIDTH_M:g} m, wider than any road: a width "
                         f"in centimetres or millimetres? (widths are metres)", file=src, key=id)
    return LineFeature(str(id), cls, LineString(a), w, tuple(dash_m) if dash_m else None)
