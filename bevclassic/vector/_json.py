"""Shared helpers of the JSON-based readers."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from .._io import load_json as _load_json
from ..errors import InputError


def load_json(path: str | Path) -> Any:
    """Parse a map JSON file; a missing file or malformed JSON names the file and line."""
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
            out.append((p["x"], p["y"]))
        elif isinstance(p, (list, tuple)) and len(p) >= 2:
            out.append((p[0], p[1]))
        else:
            raise InputError(f"bad point {p!r}", file=file, key=f"{key}[{i}]")
    return out
