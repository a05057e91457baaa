"""Format v1's data model: dataset.json's header (:class:`DatasetHeader`) and a samples.jsonl line
(:class:`Sample`), each parsed and checked with errors naming the file, the line and the key."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .._checks import finite_number
from .._io import SMALL_JSON_BYTES, load_json
from ..errors import DatasetError, InputError
from ..geometry import MapFrame, Pose2D
from ..lidar.io import LIDAR_FORMATS  # one list, owned by the readers
from ..raster import CLASSES

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "DatasetHeader", "HistoryFrame", "Sample", "check_camera_records",
           "sample_paths", "PARTIAL_SAMPLES", "read_georeference"]

FORMAT_NAME = "bevclassic-dataset"
FORMAT_VERSION = 1


# --- small parsing helpers -----------------------------------------------------------
def _num(v, *, file, line, key, positive=False) -> float:
    return finite_number(v, positive=positive, file=file, line=line, key=key, error=DatasetError)


def _bounds(v, *, file, line, key) -> tuple[float, float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 4:
        raise DatasetError(f"must be [x_min, y_min, x_max, y_max], got {v!r}", file=file, line=line, key=key)
    b = tuple(_num(x, file=file, line=line, key=f"{key}[{i}]") for i, x in enumerate(v))
    if not (b[2] > b[0] and b[3] > b[1]):
        raise DatasetError(f"needs x_max > x_min and y_max > y_min, got {list(b)}", file=file,
                           line=line, key=key)
    return b


def read_georeference(sidecar):
    """The :class:`~bevclassic.geometry.MapFrame` a base map's sidecar JSON gives (``resolution_m``, ``bounds``),
    every problem a :class:`~bevclassic.errors.DatasetError` naming the sidecar and the key."""
    d = load_json(sidecar, what="georeference sidecar", error=DatasetError, max_bytes=SMALL_JSON_BYTES)
    if not isinstance(d, Mapping):  # a list was an AttributeError traceback
        raise DatasetError("must be a JSON object", file=sidecar)
    for k in ("resolution_m", "bounds"):
        if k not in d:
            raise DatasetError("missing required key", file=sidecar, key=k)
    res = _num(d["resolution_m"], file=sidecar, line=None, key="resolution_m", positive=True)
    b = _bounds(d["bounds"], file=sidecar, line=None, key="bounds")
    try:
        return MapFrame(b, res)
    except ValueError as e:  # bounds no whole number of pixels
        raise DatasetError(str(e), file=sidecar, key="bounds") from None


def _matrix(v, n, *, file, line, key) -> np.ndarray:
    try:
        raw = np.asarray(v)
        # JSON numbers only: numeric strings ("1266") and booleans would convert silently
        if raw.dtype.kind not in "iuf":
            raise TypeError
        m = raw.astype(float)
    except (TypeError, ValueError):
        raise DatasetError(f"must be a {n}x{n} matrix of numbers", file=file, line=line, key=key) from None
    if m.shape != (n, n) or not np.all(np.isfinite(m)):
        raise DatasetError(f"must be a finite {n}x{n} matrix, got shape {m.shape}", file=file,
                           line=line, key=key)
    from ..geometry import intrinsics_problem, rigid_transform_problem

    # the format's 4x4 matrices map a sensor frame into the ego frame, its 3x3 ones are intrinsics
    problem = rigid_transform_problem(m) if n == 4 else intrinsics_problem(m)
    if problem:
        raise DatasetError(problem, file=file, line=line, key=key)
    return m


# --- data model ------------------------------------------------------------------------
@dataclass(frozen=True)
class DatasetHeader:
    """``dataset.json``: the classes and how each window is cut into cells: ``grid_cells x
    grid_cells`` equal cells, or (``cell_m`` set) cells of a fixed edge in metres."""

    classes: tuple[str, ...] = CLASSES
    grid_cells: int = 10
    version: int = FORMAT_VERSION
    cell_m: float | None = None

    def to_dict(self) -> dict:
        d = {"format": FORMAT_NAME, "version": self.version, "classes": list(self.classes)}
        if self.cell_m is not None:
            d["cell_m"] = self.cell_m
        else:
            d["grid_cells"] = self.grid_cells
        return d


_DEFAULT_HEADER = DatasetHeader().to_dict()


@dataclass(frozen=True)
class HistoryFrame:
    query: str
    rel_pose: Pose2D
    query_valid: str | None = None


@dataclass(frozen=True)
class Sample:
    """One line of samples.jsonl. Paths are relative to the dataset folder."""

    id: str
    map: str
    window: tuple[float, float, float, float] | None = None
    pose: Pose2D | None = None
    query: str | None = None
    query_resolution_m: float = 0.5
    history: tuple[HistoryFrame, ...] = ()
    context: dict = field(default_factory=dict)
    sensors: dict | None = None
    query_valid: str | None = None
    extra: dict = field(default_factory=dict)
    line: int | None = None

    @property
    def night(self) -> bool:
        return bool(self.context.get("night", False))

    @property
    def rain(self) -> bool:
        return bool(self.context.get("rain", False))

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"id": self.id, "map": self.map}
        if self.window is not None:
            d["window"] = list(self.window)
        if self.pose is not None:
            d["pose"] = self.pose.to_dict()
        if self.query is not None:
            d["query"] = self.query
            d["query_resolution_m"] = self.query_resolution_m
        if self.query_valid is not None:
            d["query_valid"] = self.query_valid
        if self.history:
            d["history"] = [dict({"query": h.query, "rel_pose": h.rel_pose.to_dict()},
                                 **({"query_valid": h.query_valid} if h.query_valid else {}))
                            for h in self.history]
        if self.context:
            d["context"] = dict(self.context)
        if self.sensors is not None:
            d["sensors"] = self.sensors
        for k, v in self.extra.items():
            d.setdefault(k, v)
        return d

    @classmethod
    def from_dict(cls, d: Any, *, file=None, line=None) -> "Sample":
        where = dict(file=file, line=line)
        if not isinstance(d, Mapping):
            raise DatasetError(f"each line must be a JSON object, got {type(d).__name__}", **where)
        for key in ("id", "map"):
            if key not in d:
                raise DatasetError("missing required key", key=key, **where)
            if not isinstance(d[key], str) or not d[key]:
                raise DatasetError(f"must be a non-empty string, got {d[key]!r}", key=key, **where)
        sens = d.get("sensors")
        if d.get("query") is None and (not isinstance(sens, Mapping) or not (sens.get("lidar") or sens.get("cameras"))):
            raise DatasetError("a sample must carry 'query' or 'sensors' with a lidar or cameras (or both)",
                               key="query", **where)
        window = _bounds(d["window"], key="window", **where) if d.get("window") is not None else None
        pose = Pose2D.from_dict(d["pose"], key="pose", **where) if d.get("pose") is not None else None
        query = d.get("query")
        if query is not None and (not isinstance(query, str) or not query):
            raise DatasetError(f"must be a path string, got {query!r}", key="query", **where)
        res = _num(d.get("query_resolution_m", 0.5), key="query_resolution_m", positive=True, **where)
        qv = d.get("query_valid")
        if qv is not None and not isinstance(qv, str):
            raise DatasetError(f"must be a path string, got {qv!r}", key="query_valid", **where)
        history = []
        hist = d.get("history", [])
        if hist is None:
            hist = []
        if not isinstance(hist, list):
            raise DatasetError("must be a list of {query, rel_pose}", key="history", **where)
        for j, h in enumerate(hist):
            k = f"history[{j}]"
            if not isinstance(h, Mapping):
                raise DatasetError("must be an object with query and rel_pose", key=k, **where)
            if not isinstance(h.get("query"), str):
                raise DatasetError("missing or non-string query", key=f"{k}.query", **where)
            if "rel_pose" not in h:
                raise DatasetError("missing required key", key=f"{k}.rel_pose", **where)
            if not h["query"]:
                raise DatasetError("must be a non-empty path string", key=f"{k}.query", **where)
            if h.get("query_valid") is not None and not isinstance(h["query_valid"], str):
                raise DatasetError(f"must be a path string, got {h['query_valid']!r}", key=f"{k}.query_valid",
                                   **where)
            history.append(HistoryFrame(h["query"], Pose2D.from_dict(h["rel_pose"], key=f"{k}.rel_pose", **where),
                                        h.get("query_valid")))
        context = d.get("context", {}) or {}
        if not isinstance(context, Mapping):
            raise DatasetError("must be an object", key="context", **where)
        for ck in ("night", "rain"):
            if ck in context and not isinstance(context[ck], bool):
                raise DatasetError(f"must be true or false, got {context[ck]!r}", key=f"context.{ck}", **where)
        sensors = d.get("sensors")
        if sensors is not None:
            _check_sensors(sensors, **where)
        known = {"id", "map", "window", "pose", "query", "query_resolution_m", "history", "context",
                 "sensors", "query_valid"}
        extra = {k: v for k, v in d.items() if k not in known}
        return cls(d["id"], d["map"], window, pose, query, res, tuple(history), dict(context),
                   dict(sensors) if sensors is not None else None, qv, extra, line)


def _check_sensors(s, *, file, line):
    if not isinstance(s, Mapping):
        raise DatasetError("must be an object", file=file, line=line, key="sensors")
    if "lidar" in s:
        if not isinstance(s["lidar"], str):
            raise DatasetError("must be a path string", file=file, line=line, key="sensors.lidar")
        fmt = s.get("lidar_format")
        if fmt not in LIDAR_FORMATS:
            raise DatasetError(f"must be one of {list(LIDAR_FORMATS)}, got {fmt!r}", file=file, line=line,
                               key="sensors.lidar_format")
        if "T_ego_lidar" in s:
            _matrix(s["T_ego_lidar"], 4, file=file, line=line, key="sensors.T_ego_lidar")
    hist = s.get("lidar_history") or []
    if not isinstance(hist, list):
        raise DatasetError("must be a list of {lidar, lidar_format, T_ego_lidar, rel_pose}", file=file,
                           line=line, key="sensors.lidar_history")
    for j, rec in enumerate(hist):
        k = f"sensors.lidar_history[{j}]"
        if not isinstance(rec, Mapping) or not isinstance(rec.get("lidar"), str) or not rec["lidar"]:
            raise DatasetError("must be an object with a 'lidar' path string", file=file, line=line, key=k)
        # checked here as for the current sweep: validate said "valid" and eval failed each sample
        if rec.get("lidar_format") is not None and rec["lidar_format"] not in LIDAR_FORMATS:
            raise DatasetError(f"must be one of {list(LIDAR_FORMATS)}, got {rec['lidar_format']!r}", file=file,
                               line=line, key=f"{k}.lidar_format")
        if rec.get("lidar_format") is None:  # the reader guesses it from the file name: so does the check
            from ..lidar.io import guess_format

            try:
                guess_format(rec["lidar"])
            except InputError:
                raise DatasetError(f"missing, and {rec['lidar']!r} does not tell it by its name: give one of "
                                   f"{list(LIDAR_FORMATS)}", file=file, line=line, key=f"{k}.lidar_format") from None
        if "T_ego_lidar" in rec:
            _matrix(rec["T_ego_lidar"], 4, file=file, line=line, key=f"{k}.T_ego_lidar")
        if "rel_pose" in rec:  # absent: placed by ICP; null is refused by the segmenter, so here too
            Pose2D.from_dict(rec["rel_pose"], key=f"{k}.rel_pose", file=file, line=line)
    check_camera_records(s.get("cameras", []), file=file, line=line)


def check_camera_records(cams, *, file=None, line: int | None = None) -> list:
    """A sample's ``sensors.cameras``, checked: a list of objects with ``name``, ``image`` (a path string),
    ``K`` (3x3 intrinsics) and ``T_ego_cam`` (a 4x4 rigid transform); DatasetError naming ``file``, ``line``
    and the key otherwise. The one check of a camera record: the reader's, and the camera rig's
    (:func:`~bevclassic.camera.rig.cameras_from_sensors`)."""
    if not isinstance(cams, list):
        raise DatasetError("must be a list", file=file, line=line, key="sensors.cameras")
    for j, c in enumerate(cams):
        k = f"sensors.cameras[{j}]"
        if not isinstance(c, Mapping):
            raise DatasetError("must be an object", file=file, line=line, key=k)
        for req in ("name", "image", "K", "T_ego_cam"):
            if req not in c:
                raise DatasetError("missing required key", file=file, line=line, key=f"{k}.{req}")
        if not isinstance(c["image"], str) or not c["image"]:
            raise DatasetError(f"must be a path string, got {c['image']!r}", file=file, line=line, key=f"{k}.image")
        _matrix(c["K"], 3, file=file, line=line, key=f"{k}.K")
        _matrix(c["T_ego_cam"], 4, file=file, line=line, key=f"{k}.T_ego_cam")
    return cams


def sample_paths(s: Sample) -> list[tuple[str, str]]:
    """(key, path) of every file a sample names, as keyed in error messages."""
    out = [("map", s.map)]
    if s.query is not None:
        out.append(("query", s.query))
    if s.query_valid is not None:
        out.append(("query_valid", s.query_valid))
    for j, h in enumerate(s.history):
        out.append((f"history[{j}].query", h.query))
        if h.query_valid is not None:
            out.append((f"history[{j}].query_valid", h.query_valid))
    if s.sensors:
        out.extend(_sensor_files(s.sensors))
    return out


def _sensor_files(sensors: Mapping) -> list[tuple[str, str]]:
    out = []
    if isinstance(sensors.get("lidar"), str):
        out.append(("sensors.lidar", sensors["lidar"]))
    for j, c in enumerate(sensors.get("cameras", []) or []):
        out.append((f"sensors.cameras[{j}].image", c["image"]))
    for j, rel in enumerate(sensors.get("lidar_history", []) or []):
        if isinstance(rel, Mapping) and isinstance(rel.get("lidar"), str):
            out.append((f"sensors.lidar_history[{j}].lidar", rel["lidar"]))
    return out


#: samples.jsonl while a DatasetWriter writes it: renamed when the writer closes without an error,
#: so that a build killed halfway leaves no dataset that validates with part of its samples
PARTIAL_SAMPLES = "samples.jsonl.part"
