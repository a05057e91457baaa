"""OpenStreetMap extracts (``.osm`` XML, ``.osm.bz2``, ``.osm.gz``, ``.osm.pbf``) read with
pyosmium and drawn as the paper's classes.

OSM maps roads as centrelines, so areas are built from tags at their physical size.
Every number below is a documented default that a tag overrides.

Roads -> ``drivable_area``
--------------------------
Ways with ``highway`` in :data:`ROAD_WIDTH_M` (vehicle classes; ``track``,
``construction``, ``proposed``, ``raceway``, ... are skipped and counted) become their
centreline buffered to the carriageway width (round joins and ends, so junctions close):

1. ``width`` in metres (``"7"``, ``"7.5 m"``) or feet (``"24'"``, ``"10'6\""``, ``"12 ft"``); values
   outside 1..40 m are ignored, noted;
2. else ``lanes`` x :data:`LANE_WIDTH_M` (3.5 m on motorway/trunk, 3.25 m elsewhere);
3. else the class default of :data:`ROAD_WIDTH_M` (two-way carriageway); a one-way way
   of a class that is two-way by default gets 60 % of it, at least 3.5 m.

``oneway=yes|true|1|-1`` (and the implied one-way of ``motorway``, ``*_link`` of motorway
and ``junction=roundabout``) decides the side of stop lines, whether a centre divider is
inferred, and the driving direction of :attr:`VectorMap.lanes` (the centre of the right
lane both ways on a two-way road, traffic on the right unless ``driving_side="left"``).

Below the surface
-----------------
The map is the ground surface a vehicle's sensors see from the street, so highway ways and areas in a
tunnel (``tunnel=yes|culvert|flooded``), ``location=underground`` or indoors (any ``indoor`` but ``no``: Simple
Indoor Tagging's corridors, areas and rooms) are skipped and counted: drawn, they put road and walkway under the
buildings and squares above them. ``tunnel=building_passage`` (a passage
through a building at street level) and ``covered=yes`` are kept, and so is ``layer`` alone (it orders
crossing ways, a road under a bridge is still on the surface).

Walkways -> ``walkway``
-----------------------
``highway=footway|pedestrian|path`` ways (``footway=sidewalk`` included) and
``highway=cycleway`` with ``foot=designated|yes`` (shared foot/cycle paths) at ``width``,
else :data:`WALK_WIDTH_M`; closed ``highway=pedestrian|footway`` ways and multipolygons
with ``area=yes`` as areas; ``sidewalk=both|left|right|yes`` (and ``sidewalk:left``,
``sidewalk:right``, ``sidewalk:both`` = ``yes``) on a road as a 2 m band (or
``sidewalk:width``) along the carriageway edge on that side (``separate`` / ``no``: none
drawn, the sidewalk is its own way or absent). ``highway=steps`` is skipped.

Crossings -> ``ped_crossing``
-----------------------------
``footway=crossing`` (and ``path``/``cycleway=crossing``) ways as a 3 m band
(:data:`CROSSING_DEPTH_M`, the depth of a zebra) along the way, clipped to the
carriageway; ``highway=crossing`` nodes and nodes with a ``crossing`` tag on a road as a
3 m-deep band across that road at the node, its full width. ``crossing=unmarked|no|
informal`` has no paint and is skipped.

Stop lines -> ``stop_line``
---------------------------
``highway=stop`` nodes on a road: a 0.5 m line across the approach half of the
carriageway (the whole width on a one-way road). The approach direction is the node's
``direction=forward|backward`` (relative to the way), else the way's direction on a
one-way road, else towards the nearer end of the way (where the junction is). With
``signal_stop_lines=True`` (default) ``highway=traffic_signals`` nodes on a road (not on
its junction nodes) get the same line, *inferred*: a signal-controlled approach has a
painted stop line, but OSM records the signal, not the paint.

Parking -> ``carpark_area``
---------------------------
``amenity=parking`` areas (closed ways or multipolygons) whose ``parking`` is absent or
``surface`` (``underground``, ``multi-storey``, ``rooftop``, ... are not on the ground
surface and are skipped), and ``parking=surface`` areas.

Centre divider -> ``divider`` (inferred)
----------------------------------------
OSM does not map paint. A two-way road with ``lanes >= 2`` (tagged, or the class's
marked-lane default in :data:`ROAD_WIDTH_M`: only primary to tertiary and trunk; residential
and smaller streets are usually unmarked and get one only when tagged) gets a dashed
0.12 m centre line (3 m on, 6 m off) along its centreline.

Projection: :mod:`bevclassic.geodesy` (UTM of the map centre minus a whole-km offset);
frame ``osm:utm35N-(385000,6671000)``.

Deleted elements: what an editor deleted (``visible='false'``, and JOSM's ``action='delete'``
of a deletion not yet uploaded, which an ``.osm`` XML, plain or compressed, still holds whole) is skipped and
counted.

Memory: pyosmium streams the file; node locations live in its C++ location index
(``node_index``, default ``flex_mem``: sparse for extracts, dense for planet-size
files; ``dense_file_array,PATH`` keeps them on disk), never as Python objects; Python
holds only the coordinates of the ways and areas that are drawn, as numpy arrays. An XML whose ways come
before their nodes (Overpass' ``out; >; out skel``) is read with one more pass, of its nodes alone, into the
same index first: libosmium locates a way's nodes only from those read before it.

A node id given twice is refused (libosmium takes one of the locations: a road moved without a word), whatever the
order of the file. A file whose node ids ascend gives none twice: an XML's are read by the scan that finds its
deletions, a ``.pbf`` says so in its header (``Sort.Type_then_ID``). Any other file is read once more first, its
node ids alone (8 bytes a node, sorted in place, freed before the location index is made).
"""
from __future__ import annotations

import contextlib
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .._io import byte_windows
from ..errors import InputError
from ..geodesy import Projection, projection_for
from ._osm_xml import check_unique_tags, given_twice, line_of, xml_lines, xml_opener
from .model import LINE_WIDTH_M, VectorMap, make_area, make_area_from_geometry, make_line

if TYPE_CHECKING:  # shapely loads in the functions that use it, not with the package
    from shapely.geometry import LineString

__all__ = ["read_osm", "ROAD_WIDTH_M", "LANE_WIDTH_M", "WALK_WIDTH_M", "CROSSING_DEPTH_M", "OSM_SUFFIXES"]

#: file endings read by this reader
OSM_SUFFIXES = (".osm", ".osm.bz2", ".osm.gz", ".osm.pbf", ".pbf")

#: highway class -> (two-way carriageway width m, marked lanes of a two-way road).
#: Carriageway widths of urban European roads (3.0-3.5 m lanes); motorways and links are
#: mapped one carriageway per way in OSM, so theirs is one direction.
ROAD_WIDTH_M = {
    "motorway": (7.5, 2), "trunk": (7.0, 2), "primary": (7.0, 2), "secondary": (6.5, 2), "tertiary": (6.0, 2),
    "motorway_link": (4.0, 1), "trunk_link": (4.0, 1), "primary_link": (4.0, 1), "secondary_link": (4.0, 1),
    "tertiary_link": (4.0, 1), "unclassified": (5.5, 1), "residential": (5.5, 1), "living_street": (4.5, 1),
    "service": (3.5, 1), "road": (5.5, 1), "busway": (3.5, 1),
}
#: lane width when a road gives ``lanes`` but no ``width``
LANE_WIDTH_M = {"motorway": 3.5, "trunk": 3.5, "motorway_link": 3.5, "trunk_link": 3.5}
_LANE_DEFAULT = 3.25
_IMPLIED_ONEWAY = ("motorway", "motorway_link")
#: walkway class -> width m when the way gives none
WALK_WIDTH_M = {"footway": 2.0, "pedestrian": 4.0, "path": 1.5, "cycleway": 2.5, "sidewalk": 2.0}
#: depth of a zebra crossing along the road (stripe length), m
CROSSING_DEPTH_M = 3.0
_NO_PAINT = ("unmarked", "no", "informal")
_OFF_SURFACE_PARKING = ("underground", "multi-storey", "rooftop", "garage_boxes", "carports", "sheds")
_TUNNEL = ("yes", "culvert", "flooded")
_DIVIDER = (0.12, (3.0, 6.0))
_WIDTH_RE = re.compile(r"^\s*(\d+(?:[.,]\d+)?)\s*(m|meters?|metres?)?\s*$")
#: feet and inches, as the OSM wiki writes them (``10'``, ``10'6"``), or ``12 ft``: US maps tag widths so
_FEET_RE = re.compile(r"""^\s*(\d+(?:\.\d+)?)\s*(?:'|ft|feet|foot)\s*(?:(\d+(?:\.\d+)?)\s*(?:"|in))?\s*$""")
_FOOT_M = 0.3048
_DELETE_TAG = re.compile(rb"<(node|way|relation)\s[^>]*?\baction\s*=\s*[\"']delete[\"'][^>]*>")
_ID_ATTR = re.compile(rb"\sid\s*=\s*[\"'](-?\d+)[\"']")
_NODE_ID = re.compile(rb"<node\s[^>]*?\bid\s*=\s*[\"'](-?\d+)[\"']")
#: a negative element id: JOSM's new elements, not yet uploaded (``<node id='-1' action='modify'``)
_NEGATIVE_ID = re.compile(rb"<(node|way|relation)\s[^>]*?\bid\s*=\s*[\"'](-\d+)[\"']")
_NEGATIVE_ID_ATTR = re.compile(rb"\bid\s*=\s*[\"']-")


#: a node coordinate written with an exponent (lat='1e999'), which libosmium parses itself: one that overflows
#: it reads as 0.0, a valid location (the node moved to the equator or the prime meridian, without a word)
_EXPONENT_COORD = re.compile(rb"\b(lat|lon)\s*=\s*[\"']([-+.\d]*[eE][-+]?\d*)[\"']")


def _scan_xml(path: Path, xml: Path) -> tuple[dict[str, set[int]], bool, bool | None]:
    """(the ids of the elements an editor marked deleted, whether a node comes after a way, whether the node ids
    ascend) of an ``.osm`` XML, plain or compressed. JOSM saves a deletion not yet uploaded as ``action='delete'``,
    the element still in the file with its nodes and tags; libosmium does not read that attribute. Overpass'
    ``out; >; out skel`` writes the ways before their nodes (:func:`_node_after_way`). A file whose node ids ascend
    gives none twice (:func:`_check_node_ids_once` reads the others). Streams the file ``xml`` (``path`` or its
    decompressed copy, :func:`_readable_xml`); a ``.pbf`` holds no such marks (None: its order is not scanned).
    The same pass refuses a coordinate written with an exponent that is out of range (:data:`_EXPONENT_COORD`),
    naming ``path`` and the line (a ``.pbf`` stores whole numbers)."""
    out: dict[str, set[int]] = {"node": set(), "way": set(), "relation": set()}
    opener = xml_opener(xml)
    if opener is None:
        return out, False, None
    seen_way = late_node = False
    order = _IdOrder()
    try:
        # a tag cut by a window's edge is found whole in the next (the windows overlap by 4 KiB); one
        # found twice is one id
        for text in byte_windows(xml, overlap=4096, opener=opener):
            for m in (_DELETE_TAG.finditer(text) if b"delete" in text else ()):  # the test alone: ~10x faster
                i = _ID_ATTR.search(m.group(0))
                if i:
                    out[m.group(1).decode()].add(int(i.group(1)))
            for m in (_EXPONENT_COORD.finditer(text) if _digit_then_e(text) else ()):
                _check_exponent(path, xml, m.group(1).decode(), m.group(2).decode())
            # (the literal tests first: the regex over every window cost half as much again as the whole scan)
            if (b"id='-" in text or b'id="-' in text or b"id =" in text) and _NEGATIVE_ID_ATTR.search(text):
                neg = _NEGATIVE_ID.search(text)
                if neg:
                    _refuse_negative_id(path, xml, neg.group(1).decode(), neg.group(2).decode())
            if not late_node:
                seen_way, late_node = _node_after_way(text, seen_way)
            order.window(text, 4096)
    except (OSError, EOFError, ValueError) as e:
        if opener is open or isinstance(e, InputError):
            raise
        # a compressed file cut short or not compressed at all: libosmium's own message names it (zlib
        # even reads plain XML behind a .gz name, which Python's gzip refuses)
        return out, late_node, False
    return out, late_node, order.ascending


def _refuse_negative_id(path: Path, xml: Path, element: str, eid: str) -> None:
    """A negative id is an element an editor made and never uploaded (JOSM saves them so). libosmium stores the
    locations of positive node ids only: such a road was dropped (its nodes "outside the extract"), or the file
    refused with "Way IDs out of order"; an InputError naming the file, the line and the element instead."""
    raise InputError(f"{element} {eid}: a negative id (an element an editor such as JOSM made and has not "
                     f"uploaded) cannot be read: upload the edits, or give the new elements positive ids "
                     f"(e.g. osmium renumber)", file=path, line=line_of(xml, element, eid), key=f"{element} {eid}")


class _IdOrder:
    """Whether the node ids of the successive windows of :func:`byte_windows` ascend (each window begins with the
    last ``overlap`` bytes of the one before: a node found again there is the one read before). Each window's ids
    are read by one regex and one numpy conversion, ~0.3 s per million nodes; none once one does not ascend."""

    def __init__(self):
        self.ascending = True
        self.top = None            # the last id read
        self.end = 0               # the file offset of the last window's end
        self.length = 0            # the last window's length
        self.last_start = -1       # the file offset of the last id's node tag

    def window(self, text: bytes, overlap: int) -> None:
        offset = self.end - min(overlap, self.length)
        self.end, self.length = offset + len(text), len(text)
        if not self.ascending:
            return
        start = max(self.last_start - offset + 1, 0)  # the node tags before it were read in the window before
        found = _NODE_ID.findall(text, start)
        if not found:
            return
        ids = np.array(found).astype(np.int64)
        self.ascending = bool((ids[1:] > ids[:-1]).all() and (self.top is None or ids[0] > self.top))
        last = len(text)
        while True:  # the last whole node tag (one cut by the window's edge is read whole in the next)
            last = text.rfind(b"<node", start, last)
            if _NODE_ID.match(text, last):
                break
        self.top, self.last_start = int(ids[-1]), offset + last


def _sorted_pbf(osmium, pbf: Path) -> bool:
    """Whether a ``.pbf`` says it is sorted by type, then id (``Sort.Type_then_ID``, which osmium's writers set
    for a sorted extract: Geofabrik's), and holds one version of each object (a history file holds many)."""
    try:
        reader = osmium.io.Reader(_osmium_file(osmium, pbf), osmium.osm.NOTHING)
    except RuntimeError:  # libosmium's message comes from the elements' pass
        return False
    try:
        header = reader.header()
        return header.get("sorting", "") == "Type_then_ID" and not header.has_multiple_object_versions
    finally:
        reader.close()


def _node_after_way(text: bytes, seen_way: bool) -> tuple[bool, bool]:
    """(``seen_way``, whether a node comes after a way) after ``text``, the next window of :func:`byte_windows`
    (overlapping the one before, so only a node after a way *in this window*, or any node once a way was seen in
    an earlier window and none in this one, is out of order)."""
    w = text.find(b"<way")
    if w < 0 and not seen_way:
        return False, False
    return True, text.find(b"<node", max(w, 0)) >= 0


@contextlib.contextmanager
def _readable_xml(path: Path):
    """The file to read ``path`` from: a ``.osm.bz2`` decompressed once into a temporary ``.osm`` (in the
    system's temporary folder, removed after; disk for the XML, memory for a block), else ``path`` itself.
    libosmium reads a file twice (the areas' pass, then the elements') and the deletion scan once more: a bz2
    decompressed three times took 40 % of the CPU of reading a 38 MB XML (gzip is ~20x faster to decompress, and
    is read as it is). A file the Python decompressor refuses (cut short, not bz2), or a copy that does not fit,
    is read as it is: libosmium's message then names what is wrong with it."""
    if not path.name.lower().endswith(".osm.bz2"):
        yield path
        return
    import bz2
    import shutil
    import tempfile

    try:
        tmp = tempfile.TemporaryDirectory(prefix="bevclassic-osm-")
    except OSError:  # no writable temporary folder: read as it is
        yield path
        return
    with tmp as folder:
        copy = Path(folder) / (path.name[:-len(".bz2")] or "map.osm")
        try:
            with bz2.open(path, "rb") as f, open(copy, "wb") as out:
                shutil.copyfileobj(f, out, 1 << 22)
        except (OSError, EOFError, ValueError):
            copy.unlink(missing_ok=True)  # a partial copy (a full disk) goes now, not after the whole read
            copy = path
        yield copy


def _digit_then_e(text: bytes) -> bool:
    """Whether ``text`` holds a digit followed by ``e`` or ``E`` (a number with an exponent): the regex alone
    took 0.9 s per 100 MB of nodes beside libosmium's 4 s, this test 0.1 s."""
    a = np.frombuffer(text, np.uint8)
    return bool((((a[:-1] - 48) < 10) & ((a[1:] | 32) == ord("e"))).any())


def _check_exponent(path: Path, xml: Path, field: str, text: str) -> None:
    try:
        v = float(text)
    except ValueError:  # '1e': libosmium's own "wrong format for coordinate" names it
        return
    if math.isfinite(v) and abs(v) <= (90 if field == "lat" else 180):
        return
    pat = re.compile(rf"\b{field}\s*=\s*[\"']{re.escape(text)}[\"']")
    line, eid = None, None
    for number, row in enumerate(xml_lines(xml), 1):  # the error path only
        hit = pat.search(row)
        if hit:
            line = number
            tag = _ELEMENT_OPEN.search(row[:hit.start()])
            found = _ID_VALUE.search(row[tag.start():]) if tag else None
            eid = found.group(1) if found else None
            break
    name = "latitude" if field == "lat" else "longitude"
    raise InputError(f"node {name} out of range, got {text!r} (libosmium reads it as 0.0, a valid location)",
                     file=path, line=line, key=f"node {eid}.{field}" if eid else field)


def _note(notes: dict[str, int], what: str, n: int = 1) -> None:
    """Count ``n`` more of ``what`` among the map's notes (what was ignored or repaired)."""
    notes[what] = notes.get(what, 0) + n


def _width(tags, key, notes, where) -> float | None:
    v = tags.get(key)
    if v is None:
        return None
    m, ft = _WIDTH_RE.match(v), _FEET_RE.match(v)
    if m:
        w = float(m.group(1).replace(",", "."))
    elif ft:  # was "ignored width="24'" (not 1..40 m)": every road of a US map at its class's width
        w = (float(ft.group(1)) + float(ft.group(2) or 0) / 12) * _FOOT_M
    else:
        _note(notes, f"ignored {key}={v!r} (not a length: metres, or feet as 10'6\")")
        return None
    if not 1.0 <= w <= 40.0:
        _note(notes, f"ignored {key}={v!r} (not 1..40 m)")
        return None
    return w


def _lanes(tags, notes) -> int | None:
    v = tags.get("lanes")
    if v is None:
        return None
    try:
        n = int(v)
    except ValueError:
        n = None
    if n is None or not 1 <= n <= 12:  # the class's width is used instead: said, as for width
        _note(notes, f"ignored lanes={v!r} (not 1..12)")
        return None
    return n


def _oneway(tags, hw) -> int:
    """+1 one-way along the way, -1 against it, 0 two-way."""
    v = tags.get("oneway")
    if v in ("yes", "true", "1"):
        return 1
    if v == "-1" or v == "reverse":
        return -1
    if v in ("no", "false", "0"):
        return 0
    return 1 if (hw in _IMPLIED_ONEWAY or tags.get("junction") in ("roundabout", "circular")) else 0


class _Road:
    __slots__ = ("id", "hw", "lonlat", "refs", "width", "oneway", "lanes", "sidewalk", "sidewalk_w", "xy")

    def __init__(self, id, hw, lonlat, refs, width, oneway, lanes, sidewalk, sidewalk_w):
        self.id, self.hw, self.lonlat, self.refs = id, hw, lonlat, refs
        self.width, self.oneway, self.lanes = width, oneway, lanes
        self.sidewalk, self.sidewalk_w = sidewalk, sidewalk_w
        self.xy = None


def _sidewalk_sides(tags) -> tuple[bool, bool]:
    """(left, right) sidewalks drawn from the road's tags."""
    v = tags.get("sidewalk") or tags.get("sidewalk:both")
    left = right = False
    if v in ("both", "yes"):
        left = right = True
    elif v == "left":
        left = True
    elif v == "right":
        right = True
    left = left or tags.get("sidewalk:left") == "yes" or tags.get("sidewalk:both") == "yes"
    right = right or tags.get("sidewalk:right") == "yes" or tags.get("sidewalk:both") == "yes"
    return left, right


def read_osm(path: str | Path, *, projection: str | Projection = "auto", driving_side: str = "right",
             signal_stop_lines: bool = True, node_index: str = "flex_mem") -> VectorMap:
    """Read an OpenStreetMap extract into a :class:`VectorMap` (tags -> classes: module docstring).

    Parameters
    ----------
    path : ``.osm``, ``.osm.bz2``, ``.osm.gz`` or ``.osm.pbf`` file.
    projection : a :class:`~bevclassic.geodesy.Projection` or the ``kind`` for
        :func:`~bevclassic.geodesy.projection_for` ("auto", "utm", "tmerc").
    driving_side : "right" or "left": the side of stop lines and lanes on two-way roads.
    signal_stop_lines : also infer stop lines at ``highway=traffic_signals`` nodes.
    node_index : pyosmium location index (``flex_mem``, ``sparse_mem_array``,
        ``dense_file_array,/tmp/nodes.idx``, ...).
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputError("map file not found", file=path)
    if driving_side not in ("right", "left"):
        raise ValueError(f"driving_side must be 'right' or 'left', got {driving_side!r}")
    notes: dict[str, int] = {}

    def note(what: str, n: int = 1):
        _note(notes, what, n)

    with _readable_xml(path) as xml:
        osm = _collect(path, xml, note, notes, signal_stop_lines=signal_stop_lines, node_index=node_index)
    proj, walk_xy, crossing_xy = _project(osm, projection, path)
    repairs: list = []
    right = -1.0 if driving_side == "right" else 1.0        # shapely offset: + = left
    features, lanes_out = _road_features(osm.roads, right, src, repairs)
    features += _walk_features(osm.walks, walk_xy, src, repairs)
    features += _area_features(osm.areas, proj, src, repairs)
    features += _crossing_features(osm.crossings, crossing_xy, features, note, src, repairs)
    features += _node_features(osm.roads, osm.special, note, src, repairs, right)
    notes_t = tuple(f"skipped {n} {k}" if not k.startswith("ignored") else f"{k}: {n}x"
                    for k, n in sorted(notes.items()))
    # said on every map: the file cannot tell, and a left-hand country read as right-hand puts every stop line
    # of a two-way road, and its lanes, on the wrong half
    notes_t += (f"traffic taken as {driving_side}-hand: stop lines and the lanes of two-way roads on the "
                f"{driving_side}",)
    return VectorMap(tuple(features), frame=f"osm:{proj.name}", source=src, repairs=tuple(repairs), notes=notes_t,
                     lanes=tuple(lanes_out), projection=proj)


class _Collected:
    """What :func:`_collect` keeps of a file, in lon/lat: the roads, walkways, crossing ways, areas and the
    nodes that become crossings or stop lines."""

    def __init__(self):
        self.roads: list[_Road] = []
        self.walks: list[tuple[str, np.ndarray, float]] = []        # (id, lonlat, width)
        self.crossings: list[tuple[str, np.ndarray]] = []           # footway=crossing ways
        self.areas: list[tuple[str, str, object]] = []              # (id, class, shapely lon/lat geometry)
        self.special: dict[int, tuple[tuple[str, ...], dict]] = {}  # node id -> (kinds, tags)


def _check_node_ids_once(osmium, path: Path, xml: Path) -> None:
    """Refuse a node id given twice in ``xml`` (the file of ``path``), whose ids do not ascend (JOSM's negative
    ids, a hand-made file): libosmium keeps one of the locations, and a road moved by kilometres without a word.
    One more pass of the nodes alone, holding their ids (8 bytes a node, sorted in place), never a set of them. A
    copy deleted in the editor (``action='delete'``, ``visible='false'``) counts: libosmium takes its location as
    it takes any other. InputError naming the smallest such id, and both its lines in an XML file."""
    import array

    ids = array.array("q")

    class _Ids:
        def node(self, n):
            ids.append(n.id)

    osmium.apply(osmium.io.Reader(_osmium_file(osmium, xml), osmium.osm.NODE), _Ids())
    a = np.frombuffer(ids, np.int64)  # the array's own memory
    a.sort()
    twice = a[1:][a[1:] == a[:-1]]
    if len(twice):
        raise given_twice(path, xml, "node", str(int(twice[0])), map_kind="an OpenStreetMap file")


def _collect(path: Path, xml: Path, note, notes: dict[str, int], *, signal_stop_lines: bool,
             node_index: str) -> _Collected:
    """One pass of pyosmium over the file ``xml`` (``path`` or its decompressed copy): each element sorted by
    its tags into :class:`_Collected`, what is skipped counted in ``notes`` (through ``note``). A value libosmium
    refuses is an InputError naming ``path``, and in an XML file the line and the element."""
    import osmium
    import shapely

    osm = _Collected()
    roads, walks, crossings_w, areas, special = osm.roads, osm.walks, osm.crossings, osm.areas, osm.special
    wkb = osmium.geom.WKBFactory()
    keys = ("highway", "amenity", "parking", "footway", "crossing", "sidewalk", "area")
    gone, nodes_late, ascending = _scan_xml(path, xml)
    try:
        if not (ascending or (ascending is None and _sorted_pbf(osmium, xml))):
            # before the location index is made: the ids' pass holds less than the index, and frees it
            _check_node_ids_once(osmium, path, xml)
        locations = osmium.index.create_map(node_index)
        if nodes_late:
            # libosmium locates a way's nodes only from the nodes read before it: a first pass of the nodes
            # alone fills the location index the elements' pass then reads (the memory of one index, as ever)
            osmium.apply(osmium.io.Reader(_osmium_file(osmium, xml), osmium.osm.NODE),
                         osmium.NodeLocationsForWays(locations))
        fp = (osmium.FileProcessor(_osmium_file(osmium, xml)).with_locations(locations)
              .with_areas(osmium.filter.KeyFilter("amenity", "parking", "highway"))
              .with_filter(osmium.filter.KeyFilter(*keys)))
        for o in fp:
            tags = o.tags
            kind = "node" if o.is_node() else "way" if o.is_way() else None
            if kind is None and o.is_area():
                kind = "way" if o.from_way() else "relation"
            oid = o.orig_id() if o.is_area() else o.id
            if o.deleted or (kind is not None and oid in gone[kind]):  # visible='false', JOSM's action='delete'
                note("elements deleted in the editor (action=delete / visible=false)")
                continue
            if len(tags) > 1 and kind is not None:
                check_unique_tags([(t.k, t.v) for t in tags], kind, oid, path, xml)
            if o.is_node():
                hw = tags.get("highway")
                kinds = []
                if hw == "crossing" or "crossing" in tags:
                    if tags.get("crossing") in _NO_PAINT:
                        note("unmarked crossing nodes")
                    else:
                        kinds.append("crossing")
                # a signal-controlled crossing (highway=traffic_signals + crossing=*) is both
                if hw == "stop" or (hw == "traffic_signals" and signal_stop_lines):
                    kinds.append("stop" if hw == "stop" else "signals")
                if kinds:
                    special[o.id] = (tuple(kinds), dict(tags))
                continue
            if o.is_area():
                cls = _area_class(tags)
                if cls is not None and _below_surface(tags):
                    note(f"{cls} areas below the surface (tunnel, underground, indoor)")
                    continue
                if cls is not None:
                    try:
                        g = shapely.from_wkb(bytes.fromhex(wkb.create_multipolygon(o)))
                    except RuntimeError:
                        note("areas that pyosmium could not assemble")
                        continue
                    kind = "way" if o.from_way() else "relation"
                    areas.append((f"{kind} {o.orig_id()}", cls, g))
                continue
            if not o.is_way():
                continue
            hw = tags.get("highway")
            if hw is None:
                continue
            if _below_surface(tags):
                note(f"highway={hw} ways below the surface (tunnel, underground, indoor)")
                continue
            if tags.get("area") == "yes":
                if hw not in ("pedestrian", "footway"):
                    note(f"highway={hw} areas")
                continue                                     # walkway areas come from the area pass
            pts = [(n.lon, n.lat, n.ref) for n in o.nodes if n.location.valid()]
            if len(pts) < len(o.nodes):
                _check_node_ranges(o.nodes, path, xml)
            if len(pts) < len(o.nodes):
                note("way nodes without a location (outside the extract)", len(o.nodes) - len(pts))
            if len(pts) < 2:
                continue
            arr = np.array(pts, float)
            lonlat = arr[:, :2]
            wid = f"way {o.id}"
            foot = tags.get("footway") or tags.get("path") or tags.get("cycleway")
            if foot == "crossing" and hw in ("footway", "path", "cycleway"):
                if tags.get("crossing") in _NO_PAINT:
                    note("unmarked crossing ways")
                else:
                    crossings_w.append((wid, lonlat))
            elif hw in ROAD_WIDTH_M:
                lanes = _lanes(tags, notes)
                oneway = _oneway(tags, hw)
                width = _width(tags, "width", notes, wid)
                if width is None and lanes is not None:
                    width = lanes * LANE_WIDTH_M.get(hw, _LANE_DEFAULT)
                if width is None:
                    width = ROAD_WIDTH_M[hw][0]
                    if oneway and hw not in _IMPLIED_ONEWAY and not hw.endswith("_link"):
                        width = max(3.5, 0.6 * width)
                if lanes is None:
                    lanes = ROAD_WIDTH_M[hw][1]
                roads.append(_Road(wid, hw, lonlat, np.array([p[2] for p in pts], np.int64), width, oneway, lanes,
                                   _sidewalk_sides(tags),
                                   _width(tags, "sidewalk:width", notes, wid) or WALK_WIDTH_M["sidewalk"]))
            elif hw in ("footway", "pedestrian", "path") or (
                    hw == "cycleway" and tags.get("foot") in ("designated", "yes")):
                w = _width(tags, "width", notes, wid) or WALK_WIDTH_M[hw]
                walks.append((wid, lonlat, w))
            else:
                note(f"highway={hw} ways")
    except InputError:
        raise
    except (RuntimeError, ValueError, osmium.InvalidLocationError) as e:
        # libosmium names the value, not where it is ("illegal id: 'x2'", "can not parse timestamp: 'yesterday'"
        # were ValueError tracebacks): an XML file, plain or compressed, is searched for it
        line, key = _locate_xml_value(xml, str(e))
        raise InputError(f"cannot read OSM data ({e})", file=path, line=line, key=key) from None
    return osm


def _project(osm: _Collected, projection, path: Path):
    """One projection for everything drawn (``projection``, or the one :func:`~bevclassic.geodesy.projection_for`
    picks for all the collected points): sets each road's ``xy``; returns (projection, the walkways' xy, the
    crossing ways' xy), in their order. The way vertices go through one pyproj call."""
    import shapely

    parts = [r.lonlat for r in osm.roads] + [w[1] for w in osm.walks] + [c[1] for c in osm.crossings]
    parts += [shapely.get_coordinates(g) for _, _, g in osm.areas]
    parts += [np.array([[0.0, 0.0]])[:0]]
    allpts = np.concatenate(parts)
    if not len(allpts):
        raise InputError("no roads, walkways or parking areas in the file (is it an OSM extract?)", file=path)
    proj = projection if isinstance(projection, Projection) else \
        projection_for(allpts[:, 1], allpts[:, 0], kind=projection)
    xy_all = proj.forward(allpts[:, 1], allpts[:, 0])
    ends = np.cumsum([len(q) for q in parts])
    n_ways = len(osm.roads) + len(osm.walks) + len(osm.crossings)
    way_xy = iter(np.split(xy_all[:ends[n_ways - 1]] if n_ways else xy_all[:0], ends[:n_ways - 1]))
    for r in osm.roads:
        r.xy = next(way_xy)
    walk_xy = [next(way_xy) for _ in osm.walks]
    return proj, walk_xy, [next(way_xy) for _ in osm.crossings]


def _road_features(roads: list[_Road], right: float, src: str, repairs: list) -> tuple[list, list]:
    """(features, lane centrelines) of the roads: each carriageway, its sidewalks and, on a two-way road of
    two lanes or more, its centre divider."""
    from shapely.geometry import LineString

    features, lanes_out = [], []
    for r in roads:
        line = LineString(r.xy)
        if line.length <= 0:
            continue
        poly = line.buffer(r.width / 2, cap_style="round", join_style="round")
        f = _area(poly, id=r.id, cls="drivable_area", src=src, repairs=repairs)
        if f is not None:
            features.append(f)
        for side, on in zip((1.0, -1.0), r.sidewalk):
            if on:
                band = line.offset_curve(side * (r.width / 2 + r.sidewalk_w / 2), join_style="mitre")
                g = band.buffer(r.sidewalk_w / 2, cap_style="flat")
                f = _area(g, id=f"{r.id}.sidewalk:{'left' if side > 0 else 'right'}", cls="walkway", src=src,
                          repairs=repairs)
                if f is not None:
                    features.append(f)
        if not r.oneway and r.lanes >= 2:
            features.append(make_line(r.xy, id=f"{r.id}.centre", cls="divider", width_m=_DIVIDER[0],
                                      dash_m=_DIVIDER[1], source=src))
        lanes_out.extend(_lane_lines(line, r, right))
    return features, lanes_out


def _walk_features(walks, walk_xy, src: str, repairs: list) -> list:
    """The walkway ways as walkway areas of their width."""
    from shapely.geometry import LineString

    features = []
    for (wid, _, w), xy in zip(walks, walk_xy):
        line = LineString(xy)
        if line.length > 0:
            f = _area(line.buffer(w / 2, cap_style="round", join_style="round"), id=wid, cls="walkway", src=src,
                      repairs=repairs)
            if f is not None:
                features.append(f)
    return features


def _area_features(areas, proj: Projection, src: str, repairs: list) -> list:
    """The tagged areas (car parks, pedestrian areas), projected."""
    import shapely

    def fwd(lonlat):
        return proj.forward(lonlat[:, 1], lonlat[:, 0])

    features = []
    for aid, cls, g in areas:
        f = _area(shapely.transform(g, fwd), id=aid, cls=cls, src=src, repairs=repairs)
        if f is not None:
            features.append(f)
    return features


def _crossing_features(crossings, crossing_xy, drawn: list, note, src: str, repairs: list) -> list:
    """The crossing ways as bands across the carriageways among ``drawn`` that they meet."""
    import shapely
    from shapely.geometry import LineString, Polygon

    road_polys = [f.geometry for f in drawn if f.cls == "drivable_area"]
    tree = shapely.STRtree(road_polys) if road_polys else None

    def carriageway_near(g):
        if tree is None:
            return Polygon()
        idx = tree.query(g)
        return shapely.union_all([road_polys[i] for i in idx]) if len(idx) else Polygon()

    features = []
    for (wid, _), xy in zip(crossings, crossing_xy):
        line = LineString(xy)
        if line.length <= 0:
            continue
        band = line.buffer(CROSSING_DEPTH_M / 2, cap_style="flat")
        g = band.intersection(carriageway_near(band))
        f = _area(g, id=wid, cls="ped_crossing", src=src, repairs=repairs) if not g.is_empty else None
        if f is None:
            note("crossing ways that meet no road")
        else:
            features.append(f)
    return features


def _osmium_file(osmium, path: Path):
    """The file with its format named from its ending whatever its case: libosmium reads the ending as
    written ("Could not detect file format for filename 'ROADS.OSM'", a name copied from a FAT drive)."""
    name = path.name.lower()
    fmt = next((f for end, f in ((".osm.pbf", "pbf"), (".pbf", "pbf"), (".osm.bz2", "osm.bz2"),
                                 (".osm.gz", "osm.gz"), (".osm", "osm")) if name.endswith(end)), None)
    return osmium.io.File(str(path), fmt) if fmt is not None else str(path)


_UNDEFINED = 2147483647  # libosmium's coordinate of a node the file does not hold


def _check_node_ranges(nodes, path: Path, xml: Path) -> None:
    """Refuse a way node whose latitude or longitude the file gives out of range (lat='95'): libosmium
    reads it as a node without a location, and it was counted as "outside the extract", the way drawn
    without it."""
    for n in nodes:
        loc = n.location
        if loc.valid() or loc.x == _UNDEFINED or loc.y == _UNDEFINED:
            continue
        lat, lon = loc.lat_without_check(), loc.lon_without_check()
        field, v = ("lat", lat) if not -90 <= lat <= 90 else ("lon", lon)
        raise InputError(f"node {'latitude' if field == 'lat' else 'longitude'} out of range, got {v:g}",
                         file=path, line=line_of(xml, "node", str(n.ref)), key=f"node {n.ref}.{field}")


_QUOTED = re.compile(r"'([^']*)'\s*$")
#: libosmium's refusal of a file's version quotes no value: "Can not read file with version 0.5"
_VERSION = re.compile(r"with version (\S+)\s*$")
_ELEMENT_OPEN = re.compile(r"<(node|way|relation|nd|member|tag)\b[^<>]*$")
_ID_VALUE = re.compile(r"\bid\s*=\s*[\"'](-?\d+)[\"']")


def _locate_xml_value(path: Path, message: str) -> tuple[int | None, str | None]:
    """(line, "element id.attribute") of the first attribute of an ``.osm`` XML (plain or compressed) whose
    value ends with the value libosmium's ``message`` quotes last (``wrong format for coordinate: 'abc'``;
    ``characters after coordinate: '.5'`` of lat='60.1.5'), or of the ``<osm version>`` it refuses, else
    (None, None)."""
    version = _VERSION.search(message)
    m = _QUOTED.search(message) or version
    if m is None or not m.group(1):
        return None, None
    if version:  # the <osm> element's, not the XML declaration's
        pat = re.compile(r"<osm\b[^<>]*?\b(version)\s*=\s*[\"']" + re.escape(m.group(1)) + r"[\"']")
    else:
        pat = re.compile(r"(\w+)\s*=\s*[\"'][^\"'<>]*" + re.escape(m.group(1)) + r"[\"']")
    for i, text in enumerate(xml_lines(path), 1):
        hit = pat.search(text)
        if hit and version:
            return i, "osm.version"
        if hit:
            tag = _ELEMENT_OPEN.search(text[:hit.start()])
            elem = tag.group(1) if tag else None
            eid = _ID_VALUE.search(text[tag.start():]) if tag else None
            where = f"{elem} {eid.group(1)}" if elem in ("node", "way", "relation") and eid else elem
            return i, f"{where}.{hit.group(1)}" if where else hit.group(1)
    return None, None


def _below_surface(tags) -> bool:
    """Whether a way or area lies below the ground surface (see "Below the surface" above)."""
    return (tags.get("tunnel") in _TUNNEL or tags.get("location") == "underground"
            or tags.get("indoor") not in (None, "no"))  # Simple Indoor Tagging: yes, corridor, area, room, ...


def _area_class(tags) -> str | None:
    parking = tags.get("parking")
    if tags.get("amenity") == "parking":
        return "carpark_area" if parking in (None, "surface") else None
    if parking == "surface":
        return "carpark_area"
    if tags.get("highway") in ("pedestrian", "footway") and tags.get("area") == "yes":
        return "walkway"
    return None


def _area(g, *, id, cls, src, repairs):
    return make_area_from_geometry(g, id=id, cls=cls, source=src, repairs=repairs)


def _lane_lines(line: LineString, r: _Road, right: float) -> list[LineString]:
    """Lane centrelines in driving direction: the way (reversed for oneway=-1), or the centre
    of the right-hand lane in each direction of a two-way road."""
    from shapely.geometry import LineString

    if r.oneway:
        return [LineString(np.asarray(line.coords)[::-1])] if r.oneway < 0 else [line]
    out = []
    for sign in (1.0, -1.0):
        off = line.offset_curve(right * sign * r.width / 4)
        if off.geom_type != "LineString" or off.length <= 0:
            off = line
        c = np.asarray(off.coords)
        out.append(LineString(c if sign > 0 else c[::-1]))
    return out


def _node_features(roads, special, note, src, repairs, right):
    """Crossing bands and stop lines at the special nodes that lie on roads."""
    if not special:
        return []
    ids = np.fromiter(special, np.int64, len(special))
    where: dict[int, list[tuple[_Road, int]]] = {}
    if roads:
        refs = np.concatenate([r.refs for r in roads])
        road_of = np.repeat(np.arange(len(roads)), [len(r.refs) for r in roads])
        start = np.r_[0, np.cumsum([len(r.refs) for r in roads])[:-1]]
        for j in np.flatnonzero(np.isin(refs, ids)):
            r = roads[road_of[j]]
            where.setdefault(int(refs[j]), []).append((r, int(j - start[road_of[j]])))
    out = []
    for nid, (kinds, tags) in special.items():
        on = where.get(nid)
        if not on:
            for kind in kinds:
                note(f"{kind} nodes on no road")
            continue
        # the way that runs through the node (not one that ends there), else any
        interior = [(r, k) for r, k in on if 0 < k < len(r.refs) - 1]
        r, k = (interior or on)[0]
        xy = r.xy
        p = xy[k]
        d = xy[min(k + 1, len(xy) - 1)] - xy[max(k - 1, 0)]
        n = float(np.hypot(*d))
        if n == 0:
            continue
        t = d / n
        left = np.array([-t[1], t[0]])
        nid_s = f"node {nid}"
        if "crossing" in kinds:
            half = r.width / 2 + 0.25
            a, b = CROSSING_DEPTH_M / 2 * t, half * left
            ring = [p - a - b, p + a - b, p + a + b, p - a + b]
            f = make_area(ring, id=nid_s, cls="ped_crossing", source=src, repairs=repairs)
            if f is not None:
                out.append(f)
        kind = next((q for q in kinds if q != "crossing"), None)
        if kind is None:
            continue
        # road arms meeting at the node: 2 for a way running through it, 1 for a way ending there
        if 2 * len(interior) + (len(on) - len(interior)) >= 3:
            note(f"{kind} nodes on a junction (no approach side)")
            continue
        # approach direction along the way: +1 = vehicles move with the way's node order
        dirn = {"forward": 1, "backward": -1}.get(tags.get("direction") or tags.get("traffic_signals:direction")
                                                  or tags.get("stop:direction") or "")
        if dirn is None:
            dirn = r.oneway or (1 if (len(xy) - 1 - k) <= k else -1)
        move = t * dirn
        side = np.array([-move[1], move[0]]) * right         # left of travel x -1: the right-hand side
        half = r.width / 2
        ends = [p - half * side, p + half * side] if r.oneway else [p, p + half * side]
        out.append(make_line(ends, id=f"{nid_s}.stop", cls="stop_line", width_m=LINE_WIDTH_M["stop_line"], source=src))
    return out

