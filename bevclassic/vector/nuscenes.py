"""nuScenes map expansion JSON (v1.3), read directly (no nuscenes-devkit needed).

The file (``maps/expansion/<location>.json``) is a small relational database:
``node`` (token, x, y), ``line`` (token, node_tokens), ``polygon`` (token,
exterior_node_tokens, holes[].node_tokens), and layer tables that point at them:

=================  ==============================  =============
layer              geometry                        class
=================  ==============================  =============
drivable_area      polygon_tokens (several)        drivable_area
ped_crossing       polygon_token                   ped_crossing
walkway            polygon_token                   walkway
stop_line          polygon_token                   stop_line
carpark_area       polygon_token                   carpark_area
road_divider       line_token                      divider
lane_divider       line_token                      divider
=================  ==============================  =============

Coordinates are the nuScenes map frame in metres (x east, y north). A layer
table that is present but empty, a token that points nowhere, or malformed JSON
raises :class:`~bevclassic.errors.InputError` naming the file and the element.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from .._checks import is_finite_number
from ..errors import InputError
from ._json import load_json, require_key
from .model import VectorMap, make_area, make_line

__all__ = ["read_nuscenes_map", "NUSCENES_LAYERS"]

#: layer -> (class, kind) where kind is "polygons" (several polygon_tokens),
#: "polygon" (one polygon_token) or "line" (line_token)
NUSCENES_LAYERS = {
    "drivable_area": ("drivable_area", "polygons"),
    "ped_crossing": ("ped_crossing", "polygon"),
    "walkway": ("walkway", "polygon"),
    "stop_line": ("stop_line", "polygon"),
    "carpark_area": ("carpark_area", "polygon"),
    "road_divider": ("divider", "line"),
    "lane_divider": ("divider", "line"),
}


def read_nuscenes_map(path: str | Path, *, layers: tuple[str, ...] = tuple(NUSCENES_LAYERS),
                      divider_width_m: float = 0.15) -> VectorMap:
    """Read a nuScenes map expansion JSON into a :class:`VectorMap`.

    Parameters
    ----------
    path : the ``<location>.json`` file.
    layers : layer tables to read (default: all of :data:`NUSCENES_LAYERS`).
    divider_width_m : painted width of road/lane dividers.
    """
    path = Path(path)
    src = str(path)
    d = load_json(path)
    if not isinstance(d, dict):
        raise InputError("a nuScenes map expansion file must be a JSON object", file=path)
    nodes = {}
    for i, n in enumerate(require_key(d, "node", file=path, where="")):
        try:
            xy = (n["x"], n["y"])
            nodes[n["token"]] = (float(xy[0]), float(xy[1]))
        except (KeyError, TypeError, ValueError):
            raise InputError("node needs token, x, y", file=path, key=f"node[{i}]") from None
        if not all(map(is_finite_number, xy)):  # "12.5" / true were converted silently
            raise InputError(f"node coordinates must be finite numbers, got {list(xy)!r}", file=path,
                             key=f"node[{i}]")
    lines = {ln.get("token"): ln for ln in d.get("line", []) if isinstance(ln, dict)}
    polygons = {p.get("token"): p for p in d.get("polygon", []) if isinstance(p, dict)}

    def pts(tokens: Any, key: str) -> list[tuple[float, float]]:
        if not isinstance(tokens, list):
            raise InputError("expected a list of node tokens", file=path, key=key)
        out = []
        for t in tokens:
            if t not in nodes:
                raise InputError(f"node {t!r} does not exist", file=path, key=key)
            out.append(nodes[t])
        return out

    repairs: list[str] = []
    features = []
    present = []
    for layer in layers:
        if layer not in NUSCENES_LAYERS:
            raise InputError(f"unknown layer (known: {list(NUSCENES_LAYERS)})", file=path, key=layer)
        if layer not in d:
            continue
        cls, kind = NUSCENES_LAYERS[layer]
        records = d[layer]
        if not isinstance(records, list):
            raise InputError("layer must be a list of records", file=path, key=layer)
        if not records:
            raise InputError("layer is present but empty", file=path, key=layer)
        present.append(layer)
        for i, rec in enumerate(records):
            rid = f"{layer}[{i}]" + (f"({rec.get('token')})" if isinstance(rec, dict) else "")
            if kind == "line":
                tok = require_key(rec, "line_token", file=path, where=rid)
                if tok not in lines:
                    raise InputError(f"line {tok!r} does not exist", file=path, key=f"{rid}.line_token")
                features.append(make_line(pts(lines[tok].get("node_tokens"), f"line({tok}).node_tokens"),
                                          id=rid, cls=cls, width_m=divider_width_m, source=src))
                continue
            toks = (require_key(rec, "polygon_tokens", file=path, where=rid) if kind == "polygons"
                    else [require_key(rec, "polygon_token", file=path, where=rid)])
            for tok in toks:
                if tok not in polygons:
                    raise InputError(f"polygon {tok!r} does not exist", file=path, key=f"{rid}.polygon_token")
                poly = polygons[tok]
                pkey = f"polygon({tok})"
                ext = pts(require_key(poly, "exterior_node_tokens", file=path, where=pkey),
                          f"{pkey}.exterior_node_tokens")
                holes = [pts(h.get("node_tokens") if isinstance(h, dict) else None,
                             f"{pkey}.holes[{j}].node_tokens") for j, h in enumerate(poly.get("holes", []))]
                f = make_area(ext, holes, id=f"{rid}/{pkey}", cls=cls, source=src, repairs=repairs)
                if f is not None:
                    features.append(f)
    if not present:
        raise InputError(f"none of the layers {list(layers)} is in the file", file=path)
    return VectorMap(tuple(features), frame=f"nuscenes:{path.stem}", source=src, repairs=tuple(repairs),
                     notes=(f"layers read: {', '.join(present)}",))
