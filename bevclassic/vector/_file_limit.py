"""The size limit of a map file that is parsed whole (the JSON maps) or whose records are all kept (Lanelet2's XML).

Parsed whole, such a file takes about ten times its size in memory (Python objects for every
coordinate; measured: a 43 MB polygon JSON grew the process by 375 MB); Lanelet2's XML is streamed, but
its nodes, ways and relations are kept as records, about six times its size (a 38 MB file, 400
lanelets of two 500-node bounds, peaked at 254 MB, 34 MB of it the interpreter's; 680 MB in the old
reader, which built the whole ElementTree). A file of gigabytes would exhaust the machine before any
error could be said. OpenStreetMap files are streamed by libosmium and not limited here.
"""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import InputError
from ..limits import Limit
from ..raster import positive_finite

__all__ = ["MAX_MAP_FILE_ENV", "DEFAULT_MAX_MAP_FILE_MB", "check_map_file_size"]

#: environment variable holding the limit in MiB
MAX_MAP_FILE_ENV = "BEVCLASSIC_MAX_MAP_FILE_MB"
#: 512 MiB: about 5 GB parsed, what an 8-16 GB laptop can give; the real maps the project reads are
#: far smaller (an Argoverse 2 log map and the nuScenes drivable areas are under 1 MB, a nuScenes map
#: expansion file a few hundred MB at most)
DEFAULT_MAX_MAP_FILE_MB = 512.0


_LIMIT = Limit(MAX_MAP_FILE_ENV, DEFAULT_MAX_MAP_FILE_MB,
               lambda v, where: positive_finite(v, what="the map-file size limit (MiB)", key=where))


def check_map_file_size(path: str | Path) -> None:
    """Refuse, naming the file, a map file larger than the limit, before it is read."""
    try:
        size = os.path.getsize(path)
    except OSError:  # missing or unreadable: the reader names it
        return
    limit = _LIMIT.get()
    if size > limit * 2**20:
        raise InputError(f"a map file of {size / 2**20:.0f} MiB, over the {limit:g} MiB limit for a file parsed "
                         f"whole (~10x its size in memory); raise it with the environment variable "
                         f"{MAX_MAP_FILE_ENV}=MiB", file=path)
