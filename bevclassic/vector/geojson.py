"""GeoJSON vector maps: any layer named by a feature property.

Accepted: a ``FeatureCollection``, a single ``Feature``, or a bare geometry
(``Polygon``/``MultiPolygon`` with holes, ``LineString``/``MultiLineString``).
The class of a feature is ``properties[class_property]`` (default ``"layer"``),
mapped through ``class_map`` (default: identity plus nuScenes/OSM-style aliases
such as ``lane_divider`` -> ``divider``). Features of other classes are skipped and
counted in :attr:`VectorMap.notes`. A bare geometry (like the nuScenes drivable-area
files) takes ``default_class``, or the class named in the file name
(``onenorth_drivable_area.json`` -> ``drivable_area``).

Coordinates are used as they are: they must already be metres in a local frame
(x east, y north), as in the nuScenes files. Standard WGS84 GeoJSON (longitude,
latitude) is read with ``wgs84=True``: coordinates are projected to the local tangent
plane about the centre of their bounding box, as for Lanelet2
(:class:`~bevclassic.vector.lanelet2.LocalTangentPlane`). Lines may carry ``width_m``
and ``dashed`` properties.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from ..errors import InputError
from ..raster import CLASSES
from ._json import load_json
from .model import VectorMap, make_area, make_line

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
                 wgs84: bool = False) -> VectorMap:
    """Read a GeoJSON file into a :class:`VectorMap`.

    Parameters
    ----------
    path : GeoJSON file, coordinates in metres.
    class_property : the feature property that names the layer.
    default_class : class for features without that property (and for a bare geometry);
        default: inferred from the file name when it names exactly one class.
    class_map : property value -> class (default :data:`DEFAULT_CLASS_MAP`).
    dash_m : (on, off) metres for lines with ``"dashed": true``.
    wgs84 : coordinates are (longitude, latitude) degrees; project them to a local
        tangent plane (frame ``geojson:<stem>:enu(lat0,lon0)``).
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
        items = [(f"features[{i}]", f) for i, f in enumerate(feats)]
    elif d["type"] == "Feature":
        items = [("feature", d)]
    elif d["type"] in _GEOMETRIES:
        items = [("geometry", {"type": "Feature", "geometry": d, "properties": {}})]
    else:
        raise InputError(f"unsupported GeoJSON type {d['type']!r}", file=path, key="type")

    project = _wgs84_projector(items, path) if wgs84 else None
    repairs: list[str] = []
    features = []
    skipped: dict[str, int] = {}
    for key, feat in items:
        if not isinstance(feat, Mapping) or not isinstance(feat.get("geometry"), Mapping):
            raise InputError("a Feature needs a geometry object", file=path, key=f"{key}.geometry")
        props = feat.get("properties") or {}
        fid = str(feat.get("id", props.get("id", key)))
        raw = props.get(class_property)
        cls = cmap.get(raw) if raw is not None else default_class
        if cls is None:
            if raw is None:
                raise InputError(f"no {class_property!r} property and no default class "
                                 "(pass default_class)", file=path, key=f"{key}.properties")
            skipped[str(raw)] = skipped.get(str(raw), 0) + 1
            continue
        geom = feat["geometry"]
        gtype = geom.get("type")
        coords = geom.get("coordinates")
        if gtype not in _GEOMETRIES:
            skipped[f"{gtype} geometry"] = skipped.get(f"{gtype} geometry", 0) + 1
            continue
        if not isinstance(coords, list) or not coords:
            raise InputError("empty geometry", file=path, key=f"{key}.geometry.coordinates")
        if project is not None:
            coords = project(coords)
        if gtype in ("Polygon", "MultiPolygon"):
            polys = [coords] if gtype == "Polygon" else coords
            for j, rings in enumerate(polys):
                pid = fid if gtype == "Polygon" else f"{fid}[{j}]"
                if not isinstance(rings, list) or not rings:
                    raise InputError("polygon without rings", file=path, key=f"{key}.geometry.coordinates[{j}]")
                f = make_area(rings[0], rings[1:], id=pid, cls=cls, source=src, repairs=repairs)
                if f is not None:
                    features.append(f)
        else:
            parts = [coords] if gtype == "LineString" else coords
            dashed = bool(props.get("dashed", False))
            for j, pts in enumerate(parts):
                features.append(make_line(pts, id=fid if gtype == "LineString" else f"{fid}[{j}]", cls=cls,
                                          width_m=props.get("width_m"), dash_m=dash_m if dashed else None,
                                          source=src))
    notes = tuple(f"skipped {n} feature(s) of {k!r}" for k, n in sorted(skipped.items()))
    frame = f"geojson:{path.stem}" + (f":{project.name.split(':', 1)[1]}" if project is not None else "")
    return VectorMap(tuple(features), frame=frame, source=src, repairs=tuple(repairs), notes=notes)


def _wgs84_projector(items, path):
    """A function mapping nested [lon, lat] lists to [east, north] metres (with ``.name``)."""
    import numpy as np

    from .lanelet2 import LocalTangentPlane

    pts = []

    def collect(c):
        if c and isinstance(c[0], (int, float)):
            pts.append(c[:2])
        else:
            for x in c:
                collect(x)
    for _, feat in items:
        g = feat.get("geometry") if isinstance(feat, Mapping) else None
        if isinstance(g, Mapping) and isinstance(g.get("coordinates"), list):
            collect(g["coordinates"])
    if not pts:
        raise InputError("no coordinates to project", file=path)
    a = np.asarray(pts, float)
    if np.abs(a[:, 0]).max() > 180 or np.abs(a[:, 1]).max() > 90:
        raise InputError("wgs84=True but coordinates are not longitude/latitude degrees", file=path)
    tp = LocalTangentPlane((a[:, 1].min() + a[:, 1].max()) / 2, (a[:, 0].min() + a[:, 0].max()) / 2)

    def project(c):
        if c and isinstance(c[0], (int, float)):
            return tp.forward(np.array([c[1]]), np.array([c[0]]))[0].tolist()
        return [project(x) for x in c]
    project.name = tp.name
    return project


def write_geojson(vmap: VectorMap, path: str | Path) -> Path:
    """Write ``vmap`` as a GeoJSON FeatureCollection that :func:`read_geojson` reads back
    (class in ``properties.layer``, lines with ``width_m`` and ``dashed``)."""
    import json

    from shapely.geometry import mapping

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
    path.write_text(json.dumps({"type": "FeatureCollection", "name": vmap.frame, "features": feats},
                               separators=(",", ":")) + "\n")
    return path
