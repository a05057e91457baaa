"""Argoverse 2 map JSON (``log_map_archive_*.json``), read directly (no av2 package).

* ``drivable_areas[*].area_boundary`` (3D points) -> ``drivable_area`` polygon;
* ``lane_segments[*].left/right_lane_boundary`` whose ``*_lane_mark_type`` is not
  ``NONE`` -> ``divider`` line (``DASHED_*`` drawn dashed, ``DOUBLE_*`` drawn wider);
  the centerline of every ``VEHICLE`` lane is kept in :attr:`VectorMap.lanes`;
* ``pedestrian_crossings[*].edge1/edge2`` -> ``ped_crossing`` polygon between the edges.

Coordinates are the city frame of the log, metres; ``z`` is dropped. The map has no
walkway, stop line or car-park layer. An empty ``drivable_areas`` table is an error
(there is no map); empty ``lane_segments`` / ``pedestrian_crossings`` tables are legal
(a log on a road without crossings) and are listed in ``notes``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ._json import load_json, require_key, xy_list
from ._lines import centerline, orient_pair
from .model import VectorMap, make_area, make_line

__all__ = ["read_av2_map"]


def read_av2_map(path: str | Path, *, line_width_m: float = 0.15, double_width_m: float = 0.4,
                 dash_m: tuple[float, float] = (3.0, 9.0)) -> VectorMap:
    """Read an Argoverse 2 map JSON into a :class:`VectorMap`.

    Parameters
    ----------
    path : ``log_map_archive_*.json``.
    line_width_m, double_width_m : painted width of single and double lane lines.
    dash_m : (on, off) metres of dashed lane lines (US: 10 ft dashes, 30 ft gaps).
    """
    path = Path(path)
    src = str(path)
    d = load_json(path)
    if not isinstance(d, dict):
        raise InputError("an Argoverse 2 map must be a JSON object", file=path)
    repairs: list[str] = []
    features = []
    lanes = []

    notes: list[str] = []

    def table(name: str, *, may_be_empty: bool = False) -> dict:
        t = require_key(d, name, file=path, where="")
        if isinstance(t, list):  # some exports store tables as lists
            t = {str(r.get("id", i)) if isinstance(r, dict) else str(i): r for i, r in enumerate(t)}
        if not isinstance(t, dict):
            raise InputError("must be an object of id -> record", file=path, key=name)
        if not t and not may_be_empty:
            raise InputError("layer is present but empty", file=path, key=name)
        if not t:
            notes.append(f"{name} is empty")
        return t

    for rid, rec in table("drivable_areas").items():
        key = f"drivable_areas.{rid}"
        pts = xy_list(require_key(rec, "area_boundary", file=path, where=key), file=path,
                      key=f"{key}.area_boundary")
        f = make_area(pts, id=key, cls="drivable_area", source=src, repairs=repairs)
        if f is not None:
            features.append(f)

    if "lane_segments" in d:
        for rid, rec in table("lane_segments", may_be_empty=True).items():
            key = f"lane_segments.{rid}"
            bounds = {}
            for side in ("left", "right"):
                pts = xy_list(require_key(rec, f"{side}_lane_boundary", file=path, where=key),
                              file=path, key=f"{key}.{side}_lane_boundary")
                bounds[side] = np.asarray(pts, float)
                mark = str(rec.get(f"{side}_lane_mark_type", "NONE")).upper()
                if mark in ("NONE", "UNKNOWN"):
                    continue
                width = double_width_m if mark.startswith("DOUBLE") else line_width_m
                dashed = mark.startswith("DASHED") or mark.startswith("DOUBLE_DASH")
                features.append(make_line(pts, id=f"{key}.{side}", cls="divider", width_m=width,
                                          dash_m=dash_m if dashed else None, source=src))
            if str(rec.get("lane_type", "VEHICLE")).upper() == "VEHICLE" and min(map(len, bounds.values())) >= 2:
                right, _ = orient_pair(bounds["left"], bounds["right"])
                lanes.append(centerline(bounds["left"], right))

    if "pedestrian_crossings" in d:
        for rid, rec in table("pedestrian_crossings", may_be_empty=True).items():
            key = f"pedestrian_crossings.{rid}"
            e1 = np.asarray(xy_list(require_key(rec, "edge1", file=path, where=key), file=path,
                                    key=f"{key}.edge1"), float)
            e2 = np.asarray(xy_list(require_key(rec, "edge2", file=path, where=key), file=path,
                                    key=f"{key}.edge2"), float)
            if len(e1) < 2 or len(e2) < 2:
                raise InputError("a crossing edge needs at least 2 points", file=path, key=key)
            e2, _ = orient_pair(e1, e2)
            f = make_area(np.r_[e1, e2[::-1]], id=key, cls="ped_crossing", source=src, repairs=repairs)
            if f is not None:
                features.append(f)
    return VectorMap(tuple(features), frame=f"av2:{path.stem}", source=src, repairs=tuple(repairs),
                     lanes=tuple(lanes), notes=tuple(notes))
