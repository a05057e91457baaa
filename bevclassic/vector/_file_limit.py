"""The size limit of a map file that is parsed whole (the JSON maps) or whose records are all kept (Lanelet2's XML).

Parsed whole, such a file takes about ten times its size in memory (Python objects for every
coordinate; measured: a 43 MB polygon JSON grew the process by 375 MB); Lanelet2's XML is streamed, but
its nodes, ways and relations are kept as records, about six times its size (a 38 MB file, 400
lanelets of two 500-node bounds, peaked at 254 MB, 34 MB of it the interpreter's; 680 MB in the old
reader, which built the whole ElementTree). A file of gigabytes would exhaust the machine before any
error could be said. OpenStreetMap files are streamed by libosmium and not limited here.

The JSON maps are not streamed: each reader needs every node or feature of the file at once (a
polygon names nodes anywhere in the nuScenes file; a map model holds every feature), so a streaming
parser (ijson, a new dependency) would lower the peak by the parsed dict alone, not by the coordinates
kept, and its pure-Python fallback is several times slower than ``json``. The limit is therefore
checked from the file's size before a byte is read.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from ..errors import InputError
from ..limits import Limit, positive_number

__all__ = ["MAX_MAP_FILE_ENV", "DEFAULT_MAX_MAP_FILE_MB", "check_map_file_size"]

#: environment variable holding the limit in MiB
MAX_MAP_FILE_ENV = "BEVCLASSIC_MAX_MAP_FILE_MB"
#: 512 MiB: about 5 GB parsed, what an 8-16 GB laptop can give; the real maps the project reads are
#: far smaller (an Argoverse 2 log map and the nuScenes drivable areas are under 1 MB, a nuScenes map
#: expansion file a few hundred MB at most)
DEFAULT_MAX_MAP_FILE_MB = 512.0


_LIMIT = Limit(MAX_MAP_FILE_ENV, DEFAULT_MAX_MAP_FILE_MB,
               lambda v, where: positive_number(v, where, "the map-file size limit (MiB)"))


def check_map_file_size(path: str | Path, *, kept: str = "parsed whole (~10x its size in memory)") -> None:
    """Refuse, naming the file, its size, the limit and how to raise it, a map file larger than the limit,
    before it is read. ``kept``: how the reader holds the file (what the limit is for)."""
    try:
        size = os.path.getsize(path)
    except OSError:  # missing or unreadable: the reader names it
        return
    limit = _LIMIT.get()
    if size > limit * 2**20:
        # "a map file of 0 MiB, over the 0.1 MiB limit": sizes of under a few MiB were rounded to nothing
        mib = size / 2**20
        raise InputError(f"a map file of {mib:.3g} MiB, over the {limit:g} MiB limit for a map file {kept}; "
                         f"raise it with the environment variable {MAX_MAP_FILE_ENV}=MiB (at least "
                         f"{math.ceil(mib * 1000) / 1000:g} for this file)", file=path)
