"""Pick a vector-map reader by format name: the one table new map sources plug into.

A reader is a function ``read(path, **options) -> VectorMap``. To add a map source,
write ``bevclassic/vector/<source>.py`` with such a function (build features with
:func:`~bevclassic.vector.model.make_area` / :func:`~bevclassic.vector.model.make_line`
so validity and repairs are handled once) and add it to :data:`READERS`.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

from .._io import byte_windows
from ..errors import InputError
from .model import VectorMap

__all__ = ["READERS", "read_vector_map", "guess_format"]


def _nuscenes(path, **kw):
    from .nuscenes import read_nuscenes_map
    return read_nuscenes_map(path, **kw)


def _geojson(path, **kw):
    from .geojson import read_geojson
    return read_geojson(path, **kw)


def _av2(path, **kw):
    from .av2 import read_av2_map
    return read_av2_map(path, **kw)


def _lanelet2(path, **kw):
    from .lanelet2 import read_lanelet2
    return read_lanelet2(path, **kw)


def _osm(path, **kw):
    from .osm import read_osm
    return read_osm(path, **kw)


#: format name -> reader(path, **options) -> VectorMap
READERS: dict[str, Callable[..., VectorMap]] = {
    "nuscenes": _nuscenes, "geojson": _geojson, "av2": _av2, "lanelet2": _lanelet2, "osm": _osm,
}

_LANELET_TAG = re.compile(rb"""k\s*=\s*["']type["']\s+v\s*=\s*["']lanelet["']""")


def _is_lanelet2_xml(path: Path) -> bool:
    """True when a plain OSM XML holds a ``type=lanelet`` relation: Lanelet2 maps are OSM
    XML too, so the content decides. Streams the file (relations come last) and stops at
    the first hit."""
    return any(_LANELET_TAG.search(window) for window in byte_windows(path, overlap=64))


def guess_format(path: str | Path) -> str:
    """Format from the file name/content: ``.osm`` holding ``type=lanelet`` relations ->
    lanelet2, other ``.osm`` / ``.osm.bz2`` / ``.osm.gz`` / ``.osm.pbf`` -> osm,
    ``log_map_archive_*`` -> av2, a JSON with a top-level ``type`` -> geojson, another ``.json``
    -> nuscenes; any other file raises :class:`InputError` (name the format)."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith(".osm"):
        return "lanelet2" if path.is_file() and _is_lanelet2_xml(path) else "osm"
    from .osm import OSM_SUFFIXES

    if name.endswith(OSM_SUFFIXES):
        return "osm"
    if path.name.startswith("log_map_archive_"):
        return "av2"
    if path.suffix.lower() in (".geojson",):
        return "geojson"
    if path.is_file():
        with open(path, "rb") as f:
            head = f.read(4096).decode("utf-8", "replace")
        if '"type"' in head[:200] or '"FeatureCollection"' in head or '"MultiPolygon"' in head[:200]:
            return "geojson"
        if '"drivable_areas"' in head or '"lane_segments"' in head or '"pedestrian_crossings"' in head:
            return "av2"
        if path.suffix.lower() != ".json":  # a shapefile, a raster, notes: not a JSON file at all
            what = " (a raster: a vector map is drawn into one by `map render`)" if head.startswith(
                ("\x89PNG", "\ufffdPNG")) or path.suffix.lower() in (".png", ".jpg", ".tif", ".tiff") else ""
            raise InputError(f"cannot tell the map format from the file{what}: nuScenes, Argoverse 2 and "
                             f"GeoJSON maps are .json (or .geojson), OpenStreetMap and Lanelet2 maps .osm, "
                             f".osm.pbf, ...; name the format (--format {'|'.join(READERS)})", file=path)
    return "nuscenes"


def read_vector_map(path: str | Path, fmt: str | None = None, **options) -> VectorMap:
    """Read a vector map with the reader of ``fmt`` (guessed from the file when None)."""
    fmt = fmt or guess_format(path)
    if fmt not in READERS:
        raise InputError(f"unknown map format {fmt!r} (known: {sorted(READERS)})", file=path)
    return READERS[fmt](path, **options)
