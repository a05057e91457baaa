"""Shared helpers of the JSON-based readers."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from .._checks import is_finite_number
from .._io import load_json as _load_json
from ..errors import InputError


def load_json(path: str | Path) -> Any:
    """Parse a map JSON file; a missing file or malformed JSON names the file and line, and one over
    the size limit (:mod:`._file_limit`) is refused before it is read."""
    from ._file_limit import check_map_file_size

    check_map_file_size(path)
    return _load_json(path, what="map file")


def require_key(d: Any, key: str, *, file, where: str) -> Any:
    if not isinstance(d, Mapping):
        raise InputError(f"expected a JSON object, got {type(d).__name__}", file=file, key=where)
    if key not in d:
        raise InputError("missing required key", file=file, key=f"{where}.{key}" if where else key)
    return d[key]


def xy_list(points: Any, *, file, key: str) -> list[tuple[float, float]]:
    """``[{"x":..,"y":..}, ...]`` or ``[[x, y(, z)], ...]`` -> list of (x, y)."""
    if not isinstance(points, list):
        raise InputError(f"expected a list of points, got {type(points).__name__}", file=file, key=key)
    out = []
    for i, p in enumerate(points):
        if isinstance(p, Mapping):
            if "x" not in p or "y" not in p:
                raise InputError("point needs x and y", file=file, key=f"{key}[{i}]")
            xy = (p["x"], p["y"])
        elif isinstance(p, (list, tuple)) and len(p) >= 2:
            xy = (p[0], p[1])
        else:
            raise InputError(f"bad point {p!r}", file=file, key=f"{key}[{i}]")
        # "5294.97" or true would be converted silently, and a NaN of a lane no one draws would reach
        # its centre line (the poses a dataset builder drives along)
        if not all(map(is_finite_number, xy)):
            raise InputError(f"coordinates must be finite numbers, got {list(xy)!r}", file=file, key=f"{key}[{i}]")
        out.append((float(xy[0]), float(xy[1])))
    return out
