"""GeoJSON vector maps: any layer named by a feature property.

Accepted: a ``FeatureCollection``, a single ``Feature``, or a bare geometry
(``Polygon``/``MultiPolygon`` with holes, ``LineString``/``MultiLineString``, a
``GeometryCollection`` of them, read member by member).
The class of a feature is ``properties[class_property]`` (default ``"layer"``),
mapped through ``class_map`` (default: identity plus nuScenes/OSM-style aliases
such as ``lane_divider`` -> ``divider``). Features of other classes are skipped and
counted in :attr:`VectorMap.notes`. A bare geometry (like the nuScenes drivable-area
files) takes ``default_class``, or the class named in the file name
(``onenorth_drivable_area.json`` -> ``drivable_area``).

Coordinates: GeoJSON's default is WGS84 longitude/latitude (RFC 7946), but many map
files (the nuScenes ones) hold metres in a local frame. Which one a file holds is decided
by ``wgs84`` (True / False), else by a ``crs`` member (a geographic CRS such as
``urn:ogc:def:crs:OGC:1.3:CRS84`` or ``EPSG:4326`` -> degrees; Web Mercator
``EPSG:3857`` -> unprojected to degrees first, its "metres" are not ground metres;
any other projected CRS, e.g. a UTM zone -> metres as given, or scaled to metres when
its unit is another, as the US survey foot of State Plane zones; a geocentric or
vertical CRS is refused), else by the coordinate
ranges (:func:`bevclassic.geodesy.looks_like_lonlat`: all within +-180/+-90 and
spanning at most 5 units). Degrees are projected with :mod:`bevclassic.geodesy` (UTM of
the map centre minus a whole-km offset; frame ``geojson:<stem>:utm32N-(...)``) and the
decision is listed in :attr:`VectorMap.notes`. Lines may carry ``width_m`` and
``dashed`` properties; a line of an area class without a line width of its own (``drivable_area``, ``walkway``,
``carpark_area``: a road centreline) must carry ``width_m``.

Positions in degrees are (longitude, latitude), as RFC 7946 says (EPSG:4326 itself orders them
latitude first, and some files follow it). A position whose first value is outside +-180 or whose
second is outside +-90 is an error naming the file and the position's key (``features[3].geometry.
coordinates[0][2]``), with a hint where the swapped pair would fit. Where every pair is valid both
ways (both values within +-90, as anywhere between 90 W and 90 E at latitudes under 90), nothing in the
file tells the orders apart: a file written (lat, lon) there is read as a mirrored map (across the
line lat = lon), in another place, and is not detected.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from .._checks import is_finite_number
from ..errors import InputError
from ..raster import CLASSES
from ._json import load_json
from .model import AREA_CLASSES, LINE_WIDTH_M, VectorMap, make_area, make_line

__all__ = ["read_geojson", "DEFAULT_CLASS_MAP"]

DEFAULT_CLASS_MAP = {c: c for c in CLASSES} | {
    "road_divider": "divider", "lane_divider": "divider", "crosswalk": "ped_crossing",
    "sidewalk": "walkway", "parking": "carpark_area", "road": "drivable_area",
}

_GEOMETRIES = ("Polygon", "MultiPolygon", "LineString", "MultiLineString")


def _class_from_name(path: Path) -> str | None:
    hits = [c for c in CLASSES if c in path.stem]
    return hits[0] if len(hits) == 1 else None


def read_geojson(path: str | Path, *, class_property: str = "layer", default_class: str | None = None,
                 class_map: Mapping[str, str] | None = None, dash_m: tuple[float, float] = (3.0, 6.0),
                 wgs84: bool | None = None) -> VectorMap:
    """Read a GeoJSON file into a :class:`VectorMap`.

    Parameters
    ----------
    path : GeoJSON file, coordinates in metres.
    class_property : the feature property that names the layer.
    default_class : class for features without that property (and for a bare geometry);
        default: inferred from the file name when it names exactly one class.
    class_map : property value -> class (default :data:`DEFAULT_CLASS_MAP`).
    dash_m : (on, off) metres for lines with ``"dashed": true``.
    wgs84 : True: coordinates are (longitude, latitude) degrees; False: metres;
        None (default): decided by the ``crs`` member or the coordinate ranges.
    """
    path = Path(path)
    src = str(path)
    cmap = dict(DEFAULT_CLASS_MAP if class_map is None else class_map)
    if default_class is None:
        default_class = _class_from_name(path)
    if default_class is not None and default_class not in CLASSES:
        raise InputError(f"default class {default_class!r} is not one of {list(CLASSES)}", file=path)
    d = load_json(path)
    if not isinstance(d, Mapping) or "type" not in d:
        raise InputError("not a GeoJSON object (no 'type')", file=path, key="type")
    if d["type"] == "FeatureCollection":
        feats = d.get("features")
        if not isinstance(feats, list):
            raise InputError("must be a list", file=path, key="features")
        if not feats:
            raise InputError("the FeatureCollection is empty", file=path, key="features")
        items = [(f"features[{i}]", f, f"features[{i}].geometry") for i, f in enumerate(feats)]
    elif d["type"] == "Feature":
        items = [("feature", d, "geometry")]
    elif d["type"] in _GEOMETRIES or d["type"] == "GeometryCollection":
        items = [("geometry", {"type": "Feature", "geometry": d, "properties": {}}, "")]  # a bare one: top level
    else:
        raise InputError(f"unsupported GeoJSON type {d['type']!r}", file=path, key="type")

    items = _collections_opened(items, path)
    skipped: dict[str, int] = {}
    drawn = []
    for key, feat, gkey in items:  # gkey: where the feature's geometry is in the file ("" for a bare one)
        if isinstance(feat, Mapping) and "geometry" in feat and feat["geometry"] is None:
            # RFC 7946 3.2: an unlocated feature (QGIS writes one for a row without a shape); it refused the file
            skipped["null geometry (unlocated)"] = skipped.get("null geometry (unlocated)", 0) + 1
            continue
        if not isinstance(feat, Mapping) or not isinstance(feat.get("geometry"), Mapping):
            raise InputError("a Feature needs a geometry object", file=path, key=_at(gkey, "") or "geometry")
        props = feat.get("properties") or {}
        if not isinstance(props, Mapping):
            raise InputError(f"must be an object (or null), got {type(props).__name__}", file=path,
                             key=f"{key}.properties")
        raw = props.get(class_property)
        if isinstance(raw, (list, dict)):
            raise InputError(f"must be a class name, got {raw!r:.60}", file=path,
                             key=f"{key}.properties.{class_property}")
        cls = cmap.get(raw) if raw is not None else default_class
        if cls is None:
            if raw is None:
                # "pass default_class" named an API argument the CLI (map info / render, dataset from-map) lacks
                has = f"; it has {', '.join(repr(str(k)) for k in list(props)[:4])}" if props else ""
                raise InputError(f"no {class_property!r} property naming the feature's class ({', '.join(CLASSES)}, "
                                 f"or an alias such as crosswalk or sidewalk){has}; a file whose name holds one "
                                 f"class (e.g. {path.stem}_drivable_area.json) gives that class to every feature "
                                 "without it (read_geojson's default_class)", file=path, key=f"{key}.properties")
            skipped[str(raw)] = skipped.get(str(raw), 0) + 1
            continue
        gtype = feat["geometry"].get("type")
        if gtype not in _GEOMETRIES:
            skipped[f"{gtype} geometry"] = skipped.get(f"{gtype} geometry", 0) + 1
            continue
        drawn.append((key, feat, gkey, cls, props))
    # only what is drawn decides degrees or metres and the projection: a skipped layer (buildings of the
    # next town, a POI at 0, 0) moved the UTM zone, or read a lon/lat map as metres (0 m x 0 m)
    project, how = _projector(d, drawn, path, wgs84)
    repairs: list[str] = []
    features = []
    for key, feat, gkey, cls, props in drawn:
        fid = _feature_id(feat, key)
        geom = feat["geometry"]
        gtype = geom.get("type")
        coords = geom.get("coordinates")
        if not isinstance(coords, list) or not coords:
            raise InputError("empty geometry", file=path, key=_at(gkey, "coordinates"))
        if project is not None:
            coords = project(coords, _at(gkey, "coordinates"))
        if gtype in ("Polygon", "MultiPolygon"):
            polys = [coords] if gtype == "Polygon" else coords
            for j, rings in enumerate(polys):
                pid = fid if gtype == "Polygon" else f"{fid}[{j}]"
                if not isinstance(rings, list) or not rings:
                    raise InputError("polygon without rings", file=path, key=_at(gkey, f"coordinates[{j}]"))
                f = make_area(rings[0], rings[1:], id=pid, cls=cls, source=src, repairs=repairs)
                if f is not None:
                    features.append(f)
        else:
            parts = [coords] if gtype == "LineString" else coords
            dashed = props.get("dashed")
            # bool("false") is True: a GIS export's text "false" drew a solid line dashed
            if dashed not in (None, True, False, 0, 1):
                raise InputError(f"must be true or false, got {dashed!r:.40}", file=path,
                                 key=f"{key}.properties.dashed")
            dashed = bool(dashed)
            width = props.get("width_m")
            if width is not None and (isinstance(width, (bool, list, dict)) or not _is_number(width)):
                raise InputError(f"must be a number of metres, got {width!r:.40}", file=path,
                                 key=f"{key}.properties.width_m")
            if width is None and cls in AREA_CLASSES and cls not in LINE_WIDTH_M:
                # an area class has no line width of its own: a road centreline was drawn 0.15 m wide, silently
                raise InputError(f"a {cls} {gtype} needs width_m, its width in metres (e.g. 7 for a two-lane road), "
                                 f"or the area as a Polygon", file=path, key=f"{key}.properties.width_m")
            for j, pts in enumerate(parts):
                features.append(make_line(pts, id=fid if gtype == "LineString" else f"{fid}[{j}]", cls=cls,
                                          width_m=width, dash_m=dash_m if dashed else None,
                                          source=src))
    notes = (how,) + tuple(f"skipped {n} feature(s) of {k!r}" for k, n in sorted(skipped.items()))
    proj = getattr(project, "projection", None)
    frame = f"geojson:{path.stem}" + (f":{project.name}" if project is not None else "")
    return VectorMap(tuple(features), frame=frame, source=src, repairs=tuple(repairs), notes=notes,
                     projection=proj)


def _is_number(v) -> bool:
    """A number, or a string of one (GIS exports write numeric fields as text: "3.5")."""
    try:
        float(v)
    except (TypeError, ValueError):
        return False
    return True


def _feature_id(feat: Mapping, key: str) -> str:
    """A feature's id: its own, else its properties' ``id``, else where it is in the file (``key``)."""
    props = feat.get("properties") or {}
    return str(feat.get("id", props.get("id", key) if isinstance(props, Mapping) else key))


def _at(gkey: str, sub: str) -> str:
    """The key of ``sub`` inside the geometry at ``gkey`` ("" for the file's top level)."""
    return f"{gkey}.{sub}" if gkey and sub else gkey or sub


def _collections_opened(items, path: Path) -> list:
    """Each member of a feature's GeometryCollection as a feature of its own (same properties, id
    ``ID[j]``; its geometry's key ``...geometries[j]``), nested collections too: they were skipped whole
    ("skipped 1 feature(s) of 'GeometryCollection geometry'"), and QGIS and shapely's make_valid write them."""
    out = []
    stack = list(reversed(items))
    while stack:
        key, feat, gkey = stack.pop()
        g = feat.get("geometry") if isinstance(feat, Mapping) else None
        if not isinstance(g, Mapping) or g.get("type") != "GeometryCollection":
            out.append((key, feat, gkey))
            continue
        members = g.get("geometries")
        if not isinstance(members, list):
            raise InputError("must be a list of geometries", file=path, key=_at(gkey, "geometries"))
        fid = _feature_id(feat, key)
        stack.extend(reversed([(key, {"type": "Feature", "id": f"{fid}[{j}]", "properties": feat.get("properties"),
                                      "geometry": m}, _at(gkey, f"geometries[{j}]"))
                               for j, m in enumerate(members)]))
    return out


def _positions(items):
    """(key, [x, y]) of each position of the features' geometries, in file order, those of numbers only (a bad
    one is named when projected, or by the polygon and line checks of :mod:`.model` in a file of metres)."""
    def walk(c, key):
        if c and not isinstance(c[0], list):
            if len(c) >= 2 and all(is_finite_number(v) for v in c[:2]):
                yield key, c[:2]
        else:
            for i, x in enumerate(c):
                if isinstance(x, list):
                    yield from walk(x, f"{key}[{i}]")
    for _, feat, gkey, *_ in items:
        g = feat.get("geometry") if isinstance(feat, Mapping) else None
        if isinstance(g, Mapping) and isinstance(g.get("coordinates"), list):
            yield from walk(g["coordinates"], _at(gkey, "coordinates"))


def _all_points(items):
    """The [x, y] positions of :func:`_positions` as one (N, 2) float array (no list per position: a city's
    millions of positions took ~100 bytes each as lists)."""
    import numpy as np

    return np.fromiter((v for _, p in _positions(items) for v in p), float).reshape(-1, 2)


def _not_lonlat(items, path) -> InputError | None:
    """The error of the first position that is no (longitude, latitude) pair, naming its feature and key."""
    for key, (x, y) in _positions(items):
        if abs(x) <= 180 and abs(y) <= 90:
            continue
        what, v, lim = ("longitude", x, 180) if abs(x) > 180 else ("latitude", y, 90)
        hint = ("; written (latitude, longitude)? GeoJSON positions are (longitude, latitude)"
                if abs(x) <= 90 and abs(y) <= 180 else "")
        return InputError(f"position [{x:g}, {y:g}] is not (longitude, latitude) degrees: its {what} {v:g} is "
                          f"outside +-{lim}{hint}", file=path, key=key)
    return None


def _crs_name(d) -> str | None:
    crs = d.get("crs")
    if crs is None:
        return None
    if isinstance(crs, Mapping):
        props = crs.get("properties")  # any JSON value: only a mapping names the crs
        name = props.get("name") if isinstance(props, Mapping) else None
    else:
        name = crs
    if not isinstance(name, str) or not name:
        return "?"
    return name


def _projector(d, items, path, wgs84):
    """(function mapping nested [lon, lat] lists to [x, y] metres with ``.name`` and
    ``.projection``, or None for metres as given; one line saying what was decided)."""
    import numpy as np

    from ..geodesy import looks_like_lonlat, projection_for

    raw = _all_points(items)
    a = raw
    crs_name, pre = _crs_name(d), None
    if wgs84 is None and crs_name is not None:
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            crs = CRS.from_user_input(crs_name.replace("urn:ogc:def:crs:OGC:1.3:CRS84", "OGC:CRS84"))
        except CRSError:
            raise InputError(f"unknown coordinate reference system {crs_name!r}", file=path, key="crs") from None
        if crs.is_geographic:
            wgs84, how = True, f"crs {crs_name}: coordinates read as longitude/latitude degrees"
        elif crs.to_epsg() in (3857, 900913):
            from pyproj import Transformer

            pre = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
            wgs84, how = True, f"crs {crs_name} (Web Mercator): unprojected to degrees, then projected"
            if len(a):
                lon, lat = pre.transform(a[:, 0], a[:, 1])
                a = np.c_[lon, lat]
        elif not crs.is_projected:  # geocentric X/Y/Z, a vertical datum: no map plane to read x, y in
            kind = "geocentric" if crs.is_geocentric else "vertical" if crs.is_vertical else "not projected"
            raise InputError(f"coordinate reference system {crs_name!r} ({crs.name}) is {kind}: its x, y are "
                             f"no map plane; reproject the file to a projected CRS (e.g. a UTM zone) or to "
                             f"longitude/latitude", file=path, key="crs")
        else:
            unit = crs.axis_info[0]
            f = unit.unit_conversion_factor
            if abs(f - 1.0) > 1e-12:  # a State Plane zone in US survey feet
                return _nested(lambda rows, i0: rows * f, f"x{f:.10g}", None, path), (
                    f"crs {crs_name}: coordinates in {unit.unit_name} scaled to metres "
                    f"(x {unit.unit_conversion_factor:.10g})")
            wgs84, how = False, f"crs {crs_name}: coordinates read as metres as given"
    elif wgs84 is None:
        wgs84 = looks_like_lonlat(a)
        how = ("coordinates read as longitude/latitude degrees (all within +-180/+-90, spanning <= 5)" if wgs84
               # "or wgs84=True" named an argument of the API that the map commands lack: the member's spelling
               else 'coordinates read as metres (a file in degrees needs a crs member, e.g. "crs": {"type": '
                    '"name", "properties": {"name": "EPSG:4326"}}; from Python, read_geojson(..., wgs84=True))')
    else:
        how = "coordinates read as " + ("longitude/latitude degrees (wgs84=True)" if wgs84 else "metres (wgs84=False)")
    if not wgs84:
        return None, how
    if not len(a):
        raise InputError("no coordinates to project", file=path)
    if not np.isfinite(a).all() or np.abs(a[:, 0]).max() > 180 or np.abs(a[:, 1]).max() > 90:
        # the position and its feature, and a (lat, lon) order where the swap fits (Web Mercator's inverse is
        # always in range: a problem there is the file's metres, said without a position)
        problem = _not_lonlat(items, path) if pre is None else None
        raise problem or InputError("coordinates are not longitude/latitude degrees (outside +-180 / +-90)",
                                    file=path)
    proj = projection_for(a[:, 1], a[:, 0])
    # one vectorized pyproj call for every point of the file; each ring takes its rows in file order (a table
    # keyed by every position, and a new list of each, took ~27 times a lon/lat file's size in memory)
    xy = proj.forward(a[:, 1], a[:, 0])

    def rows_of(rows, i0):
        if not np.array_equal(rows, raw[i0:i0 + len(rows)]):  # the file order of _positions, or a defect
            raise RuntimeError(f"positions out of step with the projected ones at {i0}")
        return xy[i0:i0 + len(rows)]

    return _nested(rows_of, proj.name, proj, path), how


def _nested(rows_of, name: str, projection, path):
    """A projector of GeoJSON's nested coordinate lists: ``project(coordinates, key)`` maps each list of
    positions (a ring, a line) to an (N, 2) array ``rows_of(its [x, y] rows, index of its first position among
    the file's)``, called once per drawn feature in file order, with its ``name`` and ``projection`` (None: no
    geodetic projection) for the map's frame; a position that is not [x, y] numbers is refused naming its key."""
    import numpy as np

    done = [0]  # positions projected so far

    def positions(c, key_of):
        """The rows of the positions ``c``, each checked; ``key_of(i)`` says where the i-th is in the file."""
        for i, p in enumerate(c):
            if not isinstance(p, list) or len(p) < 2 or not all(is_finite_number(v) for v in p[:2]):
                raise InputError(f"a position must be [x, y] finite numbers, got {p!r:.60}", file=path,
                                 key=key_of(i))
        rows = np.array([p[:2] for p in c], float).reshape(-1, 2)
        out = rows_of(rows, done[0])
        done[0] += len(rows)
        return out

    def project(c, key):
        if not isinstance(c, list):  # a string recursed on its own characters: RecursionError
            raise InputError(f"expected a list of positions, got {c!r:.40}", file=path, key=key)
        if c and not isinstance(c[0], list):  # one position where a list of them belongs: named by its own key
            return positions([c], lambda i: key)[0]
        if c and c[0] and not isinstance(c[0][0], list):
            return positions(c, lambda i: f"{key}[{i}]")
        return [project(x, f"{key}[{i}]") for i, x in enumerate(c)]
    project.name = name
    project.projection = projection
    return project


def write_geojson(vmap: VectorMap, path: str | Path) -> Path:
    """Write ``vmap`` as a GeoJSON FeatureCollection that :func:`read_geojson` reads back
    (class in ``properties.layer``, lines with ``width_m`` and ``dashed``)."""
    import json

    from shapely.geometry import mapping

    from .._io import atomic_write_text
    from .model import AreaFeature

    feats = []
    for f in vmap.features:
        props = {"layer": f.cls, "id": f.id}
        if not isinstance(f, AreaFeature):
            props["width_m"] = f.width_m
            if f.dash_m is not None:
                props["dashed"] = True
        geom = mapping(f.geometry)
        feats.append({"type": "Feature", "properties": props,
                      "geometry": json.loads(json.dumps(geom, default=list))})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"type": "FeatureCollection", "name": vmap.frame, "features": feats},
                                       separators=(",", ":")) + "\n")
    return path
