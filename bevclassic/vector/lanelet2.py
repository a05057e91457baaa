"""Lanelet2 maps (OSM XML, WGS84 lat/lon) projected to a local metric frame.

Projection
----------
Every node's (lat, lon) goes through :mod:`bevclassic.geodesy`: by default the UTM zone
of the map centre (what Lanelet2's ``UtmProjector`` uses) minus a whole-kilometre offset,
so positions equal Lanelet2's UTM positions up to that offset. The frame is named
``lanelet2:utm32N-(456000,5428000)`` (for Karlsruhe) in :attr:`VectorMap.frame` and the
projection is kept in :attr:`VectorMap.projection` (map sidecars record it).

Tagging -> classes (Lanelet2 tagging specification)
---------------------------------------------------
* lanelet ``subtype=road|highway|play_street``, and a lanelet without ``subtype`` (the specification's
  default, a lane for vehicles) -> ``drivable_area`` polygon (left bound + reversed
  right bound; the right bound is re-oriented to run like the left one, as Lanelet2
  does); its centerline goes to :attr:`VectorMap.lanes` (both directions unless
  ``one_way=yes``);
* lanelet ``subtype=bus_lane|emergency_lane`` -> ``drivable_area`` (lanes of the carriageway), no centerline
  in :attr:`VectorMap.lanes` (not a lane a car is driven along);
* lanelet ``subtype=crosswalk``, and any lanelet bounded by ``zebra_marking`` lines
  -> ``ped_crossing`` polygon; ``zebra_marking`` linestrings -> ``ped_crossing`` lines;
* lanelet ``subtype=walkway|shared_walkway`` and multipolygon ``subtype=walkway`` -> ``walkway``;
* multipolygon ``subtype=parking`` -> ``carpark_area`` (outer/inner ways are joined into
  rings);
* linestring ``type=stop_line`` -> ``stop_line`` line (0.5 m, the German Haltlinie);
* linestring ``type=line_thin`` (0.12 m) / ``line_thick`` (0.25 m) -> ``divider``,
  dashed when ``subtype=dashed`` (3 m on, 6 m off, the German urban pattern).

Every other relation (bicycle lanes, buildings, vegetation, traffic islands, regulatory elements) is skipped
and counted in ``notes``, by type and subtype. Other linestrings (curbstones, road borders, virtual lines)
bound lanelets and are not drawn by themselves; they are not counted.

A node, way or relation id given twice is an error naming both lines: the last of them was taken, and a node
given twice moved a road by kilometres, silently (Lanelet2's own loader keeps the last node or way and the first
relation, also without a word).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..geodesy import Projection, projection_for
from ._lines import centerline, orient_pair
from ._osm_xml import check_unique_tags, given_twice, line_of
from .model import VectorMap, make_area, make_line

if TYPE_CHECKING:  # shapely loads in the functions that use it, not with the package
    from shapely.geometry import Polygon

__all__ = ["read_lanelet2"]

_DIVIDER_WIDTH = {"line_thin": 0.12, "line_thick": 0.25}
#: lanelet subtypes of the carriageway (Lanelet2's LaneletAndAreaTagging.md), None the default "lane": those a
#: vehicle is driven along give a centerline to :attr:`VectorMap.lanes`, bus and emergency lanes only area
_VEHICLE_LANES = (None, "road", "highway", "play_street")
_RESERVED_LANES = ("bus_lane", "emergency_lane")
_DASH = (3.0, 6.0)


def read_lanelet2(path: str | Path, *, projection: str | Projection = "auto") -> VectorMap:
    """Read a Lanelet2 OSM file into a :class:`VectorMap` in a metric frame.

    Parameters
    ----------
    path : ``.osm`` file.
    projection : a :class:`~bevclassic.geodesy.Projection`, or the ``kind`` for
        :func:`~bevclassic.geodesy.projection_for` ("auto", "utm", "tmerc").
    """
    from shapely.geometry import LineString

    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputError("map file not found", file=path)
    from ._file_limit import check_map_file_size

    check_map_file_size(path, kept="whose nodes, ways and relations are all kept (~6x its size in memory)")
    nodes, ways, relations, deleted = _read_elements(path)
    ids, lats, lons = nodes
    if not ids:
        raise InputError("no nodes in the file", file=path, key="node")
    lats_a, lons_a = np.array(lats), np.array(lons)
    if not (np.isfinite(lats_a).all() and np.isfinite(lons_a).all()
            and np.abs(lats_a).max() <= 90 and np.abs(lons_a).max() <= 180):
        bad = int(np.flatnonzero(~(np.abs(lats_a) <= 90) | ~(np.abs(lons_a) <= 180))[0])
        field, v = ("lat", lats[bad]) if not abs(lats[bad]) <= 90 else ("lon", lons[bad])
        raise InputError(f"node {'latitude' if field == 'lat' else 'longitude'} out of range, got {v}", file=path,
                         line=line_of(path, "node", ids[bad]), key=f"node {ids[bad]}.{field}")
    if not isinstance(projection, Projection):
        # the zone from the nodes of what may be drawn: one stray node (JOSM's 0, 0; a node no way uses)
        # moved the map into another UTM zone, off Lanelet2's frame, its lengths scaled
        used = _mapped_nodes(relations, ways)
        at = np.fromiter((i in used for i in ids), bool, len(ids))
        at = at if at.any() else np.ones(len(ids), bool)
        proj = projection_for(lats_a[at], lons_a[at], kind=projection)
    else:
        proj = projection
    xy = proj.forward(lats_a, lons_a)
    node_xy = dict(zip(ids, xy))

    def way_xy(wid: str, where: str) -> np.ndarray:
        if wid not in ways:
            raise InputError(f"way {wid} does not exist", file=path, key=where)
        refs = ways[wid][1]
        missing = [r for r in refs if r not in node_xy]
        if missing:
            raise InputError(f"node {missing[0]} does not exist", file=path, line=line_of(path, "way", wid),
                             key=f"way {wid}")
        return np.array([node_xy[r] for r in refs], float).reshape(-1, 2)

    repairs: list[str] = []
    features = []
    lanes = []
    skipped: dict[str, int] = {}

    def skip(what: str):
        skipped[what] = skipped.get(what, 0) + 1

    for rel_id, (tags, members) in relations.items():
        rtype, sub = tags.get("type"), tags.get("subtype")
        rid = f"relation {rel_id}"
        if rtype == "lanelet":
            roles = {role: ref for role, ref, _ in members if role in ("left", "right")}
            if set(roles) != {"left", "right"}:
                raise InputError("a lanelet needs a left and a right bound", file=path, key=rid)
            left = way_xy(roles["left"], f"{rid}.left")
            right = way_xy(roles["right"], f"{rid}.right")
            if len(left) < 2 or len(right) < 2:
                raise InputError("lanelet bound with fewer than 2 nodes", file=path, key=rid)
            right, _ = orient_pair(left, right)
            ring = np.r_[left, right[::-1]]
            bound_types = {ways[roles[s]][0].get("type") for s in ("left", "right")}
            classes = []
            if sub in _VEHICLE_LANES:
                classes.append("drivable_area")
                # a crossing drawn as a lanelet of no subtype between zebra lines runs across the carriageway:
                # its area is road, but no vehicle drives along it (from-map puts and heads vehicles on lanes)
                if not (sub is None and "zebra_marking" in bound_types):
                    c = centerline(left, right)
                    lanes.append(c)
                    if tags.get("one_way", "yes") != "yes":
                        lanes.append(LineString(np.asarray(c.coords)[::-1]))
            elif sub in _RESERVED_LANES:
                classes.append("drivable_area")
            elif sub in ("walkway", "shared_walkway"):
                classes.append("walkway")
            elif sub != "crosswalk":
                skip(f"lanelet subtype={sub}")
            if sub == "crosswalk" or "zebra_marking" in bound_types:
                classes.append("ped_crossing")
            for cls in classes:
                f = make_area(ring, id=rid, cls=cls, source=src, repairs=repairs)
                if f is not None:
                    features.append(f)
        elif rtype == "multipolygon":
            cls = {"walkway": "walkway", "parking": "carpark_area"}.get(sub)
            if cls is None:
                skip(f"multipolygon subtype={sub}")
                continue
            outer = [way_xy(ref, f"{rid}.outer") for role, ref, t in members if role == "outer"]
            inner = [way_xy(ref, f"{rid}.inner") for role, ref, t in members if role == "inner"]
            if not outer:
                raise InputError("a multipolygon needs outer ways", file=path, key=rid)
            for k, poly in enumerate(_assemble(outer, inner, rid=rid, src=src, repairs=repairs)):
                f = make_area(poly.exterior.coords, [h.coords for h in poly.interiors],
                              id=f"{rid}[{k}]" if k else rid, cls=cls, source=src, repairs=repairs)
                if f is not None:
                    features.append(f)
        else:
            skip(f"relation type={rtype}")

    for wid, (tags, refs) in ways.items():
        wtype = tags.get("type")
        key = f"way {wid}"
        if wtype == "stop_line":
            features.append(make_line(way_xy(wid, key), id=key, cls="stop_line", width_m=0.5, source=src))
        elif wtype in _DIVIDER_WIDTH:
            dashed = tags.get("subtype") == "dashed"
            features.append(make_line(way_xy(wid, key), id=key, cls="divider", width_m=_DIVIDER_WIDTH[wtype],
                                      dash_m=_DASH if dashed else None, source=src))
        elif wtype == "zebra_marking":
            features.append(make_line(way_xy(wid, key), id=key, cls="ped_crossing", width_m=0.5, source=src))
        elif wtype is None and "highway" in tags:  # an OpenStreetMap way: a plain extract read as Lanelet2
            skip("ways tagged highway= (OpenStreetMap roads: read them with --format osm)")
    if deleted:
        skipped["elements deleted in the editor (action=delete / visible=false)"] = deleted
    notes = tuple(f"skipped {n} {k}" for k, n in sorted(skipped.items()))
    return VectorMap(tuple(features), frame=f"lanelet2:{proj.name}", projection=proj, source=src,
                     repairs=tuple(repairs), notes=notes, lanes=tuple(lanes))


#: what :func:`_read_elements` keeps of the file, in file order: (ids, lats, lons) of the nodes as text and floats
#: (flat lists: the least memory), each way's (tags, node refs) by id, each relation's (tags, [(role, ref, type)])
#: by id
_Nodes = tuple[list[str], list[float], list[float]]
_Ways = dict[str, tuple[dict, list[str]]]
_Relations = dict[str, tuple[dict, list[tuple[str, str, str]]]]


def _read_elements(path: Path) -> tuple[_Nodes, _Ways, _Relations, int]:
    """The nodes, ways and relations of an OSM XML file, streamed (``iterparse``), and the count of elements
    an editor deleted (left out).

    Each element is read into plain records when it ends and then dropped: the whole ElementTree took about
    10 times the file's size (a 44 MB map peaked at 705 MB), these records a fraction of it.
    """
    ids, lats, lons = [], [], []
    ways: _Ways = {}
    relations: _Relations = {}
    # the ids read of each element: the ways and relations are kept by id, a set tells the nodes' at once
    held = {"node": set(), "way": ways, "relation": relations}
    deleted = 0
    root = None
    try:
        for event, el in ET.iterparse(path, events=("start", "end")):
            if event == "start":
                root = el if root is None else root
                continue
            if el.tag not in ("node", "way", "relation"):
                continue
            if _deleted(el):
                deleted += 1
            elif el.get("id") is None and el.tag != "node":  # (a node's fields are checked below, with the line)
                # counted as id None, the second such element read as a repeat of the first
                raise InputError(f"a {el.tag} needs an id (the {el.tag}s of a Lanelet2 map are referred to by it)",
                                 file=path, key=el.tag)
            elif el.get("id") in held[el.tag]:
                raise given_twice(path, path, el.tag, el.get("id"), map_kind="a Lanelet2 map")
            elif el.tag == "node":
                nid = el.get("id")
                for field in ("id", "lat", "lon"):
                    v = el.get(field)
                    if v is None:
                        raise InputError(f"node needs id, lat and lon; {field} missing", file=path,
                                         line=line_of(path, "node", nid),
                                         key=f"node {nid}.{field}" if nid else "node")
                    if field != "id" and not _is_float(v):  # "49,0034" (a decimal comma), "" or "abc"
                        raise InputError(f"{field} must be a number of degrees, got {v!r:.40}", file=path,
                                         line=line_of(path, "node", nid), key=f"node {nid}.{field}")
                held["node"].add(nid)
                ids.append(nid)
                lats.append(float(el.get("lat")))
                lons.append(float(el.get("lon")))
            elif el.tag == "way":
                ways[el.get("id")] = (_tags(el, path), [nd.get("ref") for nd in el.findall("nd")])
            else:
                relations[el.get("id")] = (_tags(el, path),
                                           [(m.get("role"), m.get("ref"), m.get("type")) for m in el.findall("member")])
            el.clear()
            if root is not None:
                root.clear()  # the finished elements the root still lists
    except ET.ParseError as e:
        raise InputError(f"malformed OSM XML ({e})", file=path, line=e.position[0]) from None
    return (ids, lats, lons), ways, relations, deleted


def _tags(el, path: Path) -> dict:
    """An element's tags; one key given twice (``subtype`` ``dashed`` and ``solid``) is refused naming the second
    tag's line, as the OpenStreetMap reader does: a dict kept the last value without a word."""
    pairs = [(t.get("k"), t.get("v")) for t in el.findall("tag")]
    tags = dict(pairs)
    if len(tags) < len(pairs):
        check_unique_tags(pairs, el.tag, el.get("id"), path, path)
    return tags


def _mapped_nodes(relations: _Relations, ways: _Ways) -> set[str]:
    """Ids of the nodes of the ways a lanelet or a multipolygon uses, and of the typed linestrings
    (stop lines, dividers, zebras) that are drawn."""
    wids = {wid for wid, (tags, _) in ways.items()
            if tags.get("type") in ("stop_line", "zebra_marking", *_DIVIDER_WIDTH)}
    for tags, members in relations.values():
        if tags.get("type") in ("lanelet", "multipolygon"):
            # a member with no type attribute counts as a way; one with type="" (or node, relation) does not
            wids.update(ref for _, ref, kind in members if kind is None or kind == "way")
    return {r for wid in wids if wid in ways for r in ways[wid][1]}


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def _deleted(element) -> bool:
    """An element an editor deleted: JOSM saves a deletion not yet uploaded as ``action='delete'``
    (the map still holds it, with its nodes and tags), OSM history as ``visible='false'``."""
    return element.get("action") == "delete" or element.get("visible") == "false"


def _assemble(outer: list[np.ndarray], inner: list[np.ndarray], *, rid: str, src: str,
              repairs: list[str]) -> list[Polygon]:
    """Join the outer and inner ways of an OSM multipolygon into polygons with holes."""
    import shapely
    from shapely.geometry import LineString, Polygon
    from shapely.ops import linemerge, polygonize

    def rings(parts: list[np.ndarray], role: str) -> list[Polygon]:
        lines = [LineString(p) for p in parts if len(p) >= 2]
        merged = linemerge(lines) if len(lines) > 1 else (lines[0] if lines else LineString())
        polys = list(polygonize(merged))
        if not polys and lines:
            # the ways do not close: close the merged chain and record it
            chain = np.asarray(merged.coords) if merged.geom_type == "LineString" else \
                np.concatenate([np.asarray(g.coords) for g in merged.geoms])
            repairs.append(f"{rid}: {role} ways do not form a closed ring; closed the chain")
            polys = [Polygon(chain)] if len(chain) >= 3 else []
        return polys
    outers = rings(outer, "outer")
    if not outers:
        raise InputError("outer ways enclose no area", file=src, key=rid)
    holes = rings(inner, "inner") if inner else []
    out = []
    for p in outers:
        hs = [h for h in holes if p.contains(h.representative_point())]
        out.append(Polygon(p.exterior.coords, [h.exterior.coords for h in hs]) if hs else p)
    if len(outers) > 1:
        # polygonize also yields the faces between touching outers; keep each once
        u = shapely.union_all(out)
        out = list(u.geoms) if hasattr(u, "geoms") else [u]
    return [p for p in out if isinstance(p, Polygon) and not p.is_empty]
