"""Dataset format version 1: reader, writer and validator (predictions: :mod:`bevclassic.predictions`).

The format (``docs/dataset-format.md`` of the project, restated in README.md)::

    <dataset>/dataset.json      header: format, version, classes, grid_cells
    <dataset>/samples.jsonl     one sample per line
    <dataset>/maps/<name>.png   base map bitmask + maps/<name>.json georeference
    <dataset>/queries/<id>.png  optional BEV query bitmasks
    <dataset>/sensors/...       optional raw sensor files

Every error names the file, the 1-based line and the key. Unknown keys are kept
(``Sample.extra``) and otherwise ignored, for forward compatibility.

Toolkit extension (ignored by other readers, as the format allows): a sample may
carry ``query_valid``, a single-channel PNG whose non-zero pixels mark where the
query was observed; without it every query pixel counts as observed.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from ._io import (WRITE_LOCK, atomic_write_text, check_not_empty, entries_besides_locks, listing, load_json,
                  named_os_error, not_a_file)
# the JSON-lines reader and the predictions format, kept importable from here (README, scripts, plugins do)
from ._io import MAX_LINE_BYTES, read_jsonl  # noqa: F401
from .errors import DatasetError, InputError
from .geometry import EgoFrame, MapFrame, Pose2D
from .grid import GridSpecError, SearchGrid, grid_for, grid_spec, window_in
from .predictions import DIGEST_KEY, Hypothesis, Prediction, PredictionWriter, read_predictions  # noqa: F401
from .raster import (CLASSES, BEVRaster, MapRaster, bitmask_header_problem, check_raster_size, png_ihdr,
                     read_bitmask_png, write_bitmask_png, write_image)

__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "DatasetHeader", "HistoryFrame", "Sample", "Dataset",
    "DatasetWriter", "Prediction", "Hypothesis", "read_predictions", "PredictionWriter", "validate_dataset",
    "read_jsonl", "UnknownSampleError", "png_header", "sample_paths", "DIGEST_KEY",
]

FORMAT_NAME = "bevclassic-dataset"
FORMAT_VERSION = 1
from .lidar.io import LIDAR_FORMATS  # noqa: E402 - one list, owned by the readers


# --- small parsing helpers -----------------------------------------------------------
def _num(v, *, file, line, key, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DatasetError(f"must be a finite number, got {v!r}", file=file, line=line, key=key)
    if positive and v <= 0:
        raise DatasetError(f"must be positive, got {v!r}", file=file, line=line, key=key)
    return float(v)


def _bounds(v, *, file, line, key) -> tuple[float, float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 4:
        raise DatasetError(f"must be [x_min, y_min, x_max, y_max], got {v!r}", file=file, line=line, key=key)
    b = tuple(_num(x, file=file, line=line, key=f"{key}[{i}]") for i, x in enumerate(v))
    if not (b[2] > b[0] and b[3] > b[1]):
        raise DatasetError(f"needs x_max > x_min and y_max > y_min, got {list(b)}", file=file,
                           line=line, key=key)
    return b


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
    from .geometry import intrinsics_problem, rigid_transform_problem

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
            from .lidar.io import guess_format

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


#: the largest first map whose class bits :meth:`Dataset.preflight` decodes (transient, ~7 B/px)
PREFLIGHT_MAP_PX = 16_000_000
def png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, without decoding it."""
    if path.exists() and not path.is_file():  # opening a FIFO named like a query waited forever (validate hung)
        raise DatasetError("not a regular file (a folder, a FIFO or a device), not a PNG", file=path)
    ihdr = png_ihdr(path)
    if ihdr is None:
        size = path.stat().st_size
        raise DatasetError(f"not a PNG file ({size} bytes read)" if size < 26 else "not a PNG file", file=path)
    return ihdr


def _header_allows_outside(path: Path) -> bool:
    flag = load_json(path, what="dataset header", error=DatasetError).get("allow_outside_paths", False)
    if not isinstance(flag, bool):
        raise DatasetError(f"must be true or false, got {flag!r}", file=path, key="allow_outside_paths")
    return flag


def sample_paths(s: "Sample") -> list[tuple[str, str]]:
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


#: ids searched for the closest one to an unknown id (difflib: ~1.5 s over 100,000 ids, once per error)
_ID_HINT_MAX = 100_000


class UnknownSampleError(DatasetError, KeyError):
    """``dataset[sample_id]`` for an id that samples.jsonl does not hold (a KeyError too)."""

    __str__ = DatasetError.__str__  # the message, not KeyError's quoted repr of it


# --- reader ----------------------------------------------------------------------------
def _check_sample(sample) -> None:
    """A :class:`Sample` where one goes: an id there was "'str' object has no attribute 'query'"."""
    if not isinstance(sample, Sample):
        hint = f" (ds[{sample!r:.60}] is that sample)" if isinstance(sample, str) else ""
        raise TypeError(f"expected a Sample{hint}, got {type(sample).__name__} {sample!r:.60}")


class Dataset:
    """A dataset in format v1, opened lazily: rasters load on demand.

    Parameters
    ----------
    root : path to the dataset folder.
    allow_outside : accept sample paths that are absolute or resolve (through ``..`` or a
        symlink) outside the dataset folder. Format v1 says every path is relative to the
        dataset folder, so by default such a path is an error naming its line and key,
        unless dataset.json says ``"allow_outside_paths": true`` (toolkit extension: the
        builders write it when they symlink sensor files instead of copying them).

    Notes
    -----
    Opening parses dataset.json and every samples.jsonl line (cheap); maps and queries
    load on demand. Only the most recently used map is kept in memory, so a run over
    thousands of samples sharing one city map holds one map per process.
    """

    def __init__(self, root: str | Path, *, allow_outside: bool = False):
        check_not_empty(root, "dataset")
        self.root = Path(root)
        if self.root.is_file():  # Dataset("d/dataset.json"), or a samples.jsonl path
            raise DatasetError(f"is a file; a dataset is its folder ({self.root.parent})", file=self.root)
        if not self.root.is_dir():
            raise DatasetError("dataset folder not found", file=self.root)
        self._root_str = str(self.root)
        self._real_root = os.path.realpath(self.root)
        self._real_root_sep = self._real_root.rstrip(os.sep) + os.sep
        self._real_dirs: dict[str, str] = {}
        self._inside: set[str] = set()  # paths found inside the folder
        self.header = self._read_header()
        self.allow_outside = allow_outside or _header_allows_outside(self.root / "dataset.json")
        self.samples: list[Sample] = []
        seen: dict[str, int] = {}
        path = self.root / "samples.jsonl"
        if not path.exists() and (self.root / PARTIAL_SAMPLES).exists():
            holder = _writing_now(self.root)
            if holder is not None:  # "did not finish: run it again with --overwrite" put a second writer on it
                raise DatasetError(f"file not found; {PARTIAL_SAMPLES} is there: the dataset is being written now "
                                   f"({holder}); wait for that command to finish", file=path)
            raise DatasetError(f"file not found; {PARTIAL_SAMPLES} is there: the command that wrote this dataset "
                               "did not finish (interrupted?); run it again (with --overwrite)", file=path)
        for line, obj in read_jsonl(path):
            s = Sample.from_dict(obj, file=path, line=line)
            if s.id in seen:
                raise DatasetError(f"duplicate id {s.id!r}: also on line {seen[s.id]}", file=path,
                                   line=line, key="id")
            seen[s.id] = line
            if not self.allow_outside:  # segmenters read sensor files by these paths too
                for key, rel in sample_paths(s):
                    if rel not in self._inside:
                        self._check_inside(rel, key, line)
            self.samples.append(s)
        self._by_id = {s.id: s for s in self.samples}
        self._map_cache: tuple[str, MapRaster] | None = None
        self._frames: dict[str, MapFrame] = {}

    def _read_header(self) -> DatasetHeader:
        path = self.root / "dataset.json"
        if not path.exists() and (self.root / "config.json").is_file() and (self.root / "predictions.jsonl").exists():
            # `eval RUN --out ...` (the run folder where its dataset goes) said only "dataset header not found"
            from .evaluation import read_run_config

            run = (read_run_config(self.root) or {}).get("dataset")
            run = run if isinstance(run, str) else None
            raise DatasetError("not found: this folder is an eval run folder (config.json, predictions.jsonl), not "
                               "a dataset" + (f"; its dataset is {run}" if run else ""), file=path)
        d = load_json(path, what="dataset header (every dataset needs one)", error=DatasetError)
        if not isinstance(d, Mapping):
            raise DatasetError("must be a JSON object", file=path)
        if d.get("format") != FORMAT_NAME:
            raise DatasetError(f"must be {FORMAT_NAME!r}, got {d.get('format')!r}", file=path, key="format")
        if isinstance(d.get("version"), bool) or d.get("version") != FORMAT_VERSION:  # true == 1 in Python
            raise DatasetError(f"unsupported format version {d.get('version')!r} (this reader knows "
                               f"version {FORMAT_VERSION})", file=path, key="version")
        classes = d.get("classes")
        if (not isinstance(classes, list) or not classes or len(classes) > 8
                or not all(isinstance(c, str) and c for c in classes) or len(set(classes)) != len(classes)):
            raise DatasetError(f"must be a list of 1-8 distinct class names, got {classes!r}", file=path,
                               key="classes")
        if d.get("grid_cells") is None and d.get("cell_m") is None:
            # a default would score top-1x1 / top-3x3 on a grid the dataset's author never chose
            raise DatasetError("missing required key (or cell_m, cells of a fixed edge in metres): the search "
                               "window is cut into grid_cells x grid_cells cells (the paper: 10)", file=path,
                               key="grid_cells")
        try:  # the format's grid_cells is one number (a square grid)
            cells, cell_m = grid_spec(d.get("grid_cells"), d.get("cell_m"), pairs=False)
        except GridSpecError as e:
            raise DatasetError(e.problem, file=path, key=e.field) from None
        return DatasetHeader(tuple(classes), 10 if cells is None else cells, FORMAT_VERSION, cell_m)

    # -- access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.samples)

    def __iter__(self) -> Iterator[Sample]:
        return iter(self.samples)

    def __getitem__(self, sample_id: str) -> Sample:
        try:
            return self._by_id[sample_id]
        except KeyError:
            pass
        if isinstance(sample_id, int) and not isinstance(sample_id, bool):  # ds[0]: a test author's first guess
            hint = f"; ids are strings (the sample at index {sample_id} is dataset.samples[{sample_id}])"
        else:  # a typo of a field engineer: as the config keys' "did you mean"
            import difflib

            ids = list(self._by_id) if len(self._by_id) <= _ID_HINT_MAX else []
            close = difflib.get_close_matches(str(sample_id), ids, n=1, cutoff=0.8)
            hint = f"; did you mean {close[0]!r}?" if close else ""
        raise UnknownSampleError(f"no sample with id {sample_id!r}{hint}", file=self.root / "samples.jsonl", key="id")

    @property
    def classes(self) -> tuple[str, ...]:
        return self.header.classes

    def resolve(self, rel: str, *, key: str, line: int | None = None) -> Path:
        """The file that the dataset path ``rel`` (of ``key`` on samples.jsonl ``line``) names.

        Format v1: every path is relative to the dataset folder. An absolute path, or one
        that leads out of the folder through ``..`` or a symlink, is a DatasetError unless
        the dataset was opened with ``allow_outside=True``.
        """
        if not self.allow_outside and rel not in self._inside:
            self._check_inside(rel, key, line)
        return self.root / rel

    def _check_inside(self, rel: str, key: str, line: int | None) -> None:
        # strings, not pathlib: this runs for every path of every sample when a dataset opens
        where = dict(file=self.root / "samples.jsonl", line=line, key=key)
        hint = "(allow it with --allow-outside-paths / Dataset(..., allow_outside=True))"
        if os.path.isabs(rel):
            raise DatasetError(f"absolute path {rel!r}: format v1 paths are relative to the dataset "
                               f"folder {hint}", **where)
        path = os.path.join(self._root_str, rel)
        parent, name = os.path.split(path)
        real_parent = self._real_dirs.get(parent)
        if real_parent is None:  # one realpath per folder, one lstat per file
            real_parent = self._real_dirs.setdefault(parent, os.path.realpath(parent))
        real = os.path.realpath(path) if os.path.islink(path) else os.path.normpath(os.path.join(real_parent, name))
        if real != self._real_root and not real.startswith(self._real_root_sep):
            raise DatasetError(f"path {rel!r} leads outside the dataset folder (to {real}) {hint}", **where)
        self._inside.add(rel)

    def path(self, rel: str) -> Path:
        return self.root / rel

    def map_frame(self, map_rel: str, *, sample: Sample | None = None) -> MapFrame:
        """The georeference of a base map, from its sidecar JSON (the PNG is not read)."""
        if map_rel in self._frames:
            return self._frames[map_rel]
        line = sample.line if sample else None
        png = self.resolve(map_rel, key="map", line=line)
        sidecar = self.resolve(str(Path(map_rel).with_suffix(".json")), key="map", line=line)
        src = dict(file=self.root / "samples.jsonl", line=line, key="map")
        if not png.is_file():
            raise DatasetError(f"{not_a_file(png, 'map raster')}: {png}", **src)
        if not sidecar.is_file():
            raise DatasetError(f"{not_a_file(sidecar, 'georeference sidecar')}: {sidecar}", **src)
        d = load_json(sidecar, what="georeference sidecar", error=DatasetError)
        if not isinstance(d, Mapping):
            raise DatasetError("must be a JSON object", file=sidecar)
        for k in ("resolution_m", "bounds"):
            if k not in d:
                raise DatasetError("missing required key", file=sidecar, key=k)
        res = _num(d["resolution_m"], file=sidecar, line=None, key="resolution_m", positive=True)
        b = _bounds(d["bounds"], file=sidecar, line=None, key="bounds")
        try:
            frame = MapFrame(b, res)
        except ValueError as e:
            raise DatasetError(str(e), file=sidecar, key="bounds") from None
        self._frames[map_rel] = frame
        return frame

    def load_map(self, map_rel: str, *, sample: Sample | None = None) -> MapRaster:
        if self._map_cache is not None and self._map_cache[0] == map_rel:
            return self._map_cache[1]
        frame = self.map_frame(map_rel, sample=sample)
        png = self.resolve(map_rel, key="map", line=sample.line if sample else None)
        self._check_map_header(map_rel, frame)  # before decoding: a wrong-size map is not allocated
        layers = read_bitmask_png(png, len(self.classes))
        m = MapRaster(layers, self.classes, frame)
        self._map_cache = (map_rel, m)
        return m

    def window_bounds(self, sample: Sample) -> tuple[float, float, float, float]:
        _check_sample(sample)
        try:
            return window_in(sample.window, self.map_frame(sample.map, sample=sample))
        except GridSpecError as e:
            raise self._grid_error(sample, e) from None

    def grid(self, sample: Sample) -> SearchGrid:
        """The sample's search grid: its window (default: the whole map) cut into
        ``grid_cells x grid_cells`` cells, or into cells of ``cell_m`` when the header has it."""
        bounds = self.window_bounds(sample)  # inside its map: the window's own error first
        cells = None if self.header.cell_m is not None else self.header.grid_cells
        try:
            return grid_for(bounds, self.map_frame(sample.map, sample=sample), grid_cells=cells,
                            cell_m=self.header.cell_m)
        except GridSpecError as e:  # a window's edges then, no whole multiple of cell_m
            raise self._grid_error(sample, e, hint=" (dataset.json cell_m)") from None

    def _grid_error(self, sample: Sample, e: GridSpecError, *, hint: str = "") -> DatasetError:
        """:func:`~bevclassic.grid.grid_for`'s error where the dataset says it: a cell size in dataset.json,
        a window on its samples.jsonl line (``hint`` after it; a sample without one searches its map's
        bounds: the sidecar's)."""
        if e.field != "window":  # cells finer than the map's pixels
            where = (f" (window of samples.jsonl:{sample.line}, {sample.map})" if e.field == "grid_cells"
                     else f" ({sample.map})")
            return DatasetError(e.problem + where, file=self.root / "dataset.json", key=e.field)
        if sample.window is not None:
            return DatasetError(e.problem + hint, file=self.root / "samples.jsonl", line=sample.line, key="window")
        return DatasetError(e.problem + hint, file=self.path(sample.map).with_suffix(".json"), key="bounds")

    def grid_record(self, ids: Sequence[str] | None = None) -> dict:
        """What top-1x1 / top-3x3 are measured on, as metrics.json's ``grid`` records it: ``{"grid_cells": n}``
        or ``{"cell_m": x}``, and ``cell_edge_m``, ``[shortest, longest]`` cell edge over the samples
        ``ids`` (default all; a grid_cells cell is as large as its window allows: the paper's are 50 m).
        ``cell_edge_m`` is None when no sample's window can be read (a map missing)."""
        if self.header.cell_m is not None:
            return {"cell_m": self.header.cell_m, "cell_edge_m": [self.header.cell_m] * 2}
        n = self.header.grid_cells
        lo, hi = math.inf, 0.0
        for s in (self.samples if ids is None else (self._by_id[i] for i in ids if i in self._by_id)):
            try:
                b = self.window_bounds(s)
            except InputError:  # named where the sample is localized; here it only has no cell size
                continue
            edges = SearchGrid(b, n).cell_size
            lo, hi = min(lo, *edges), max(hi, *edges)
        return {"grid_cells": n, "cell_edge_m": [lo, hi] if hi > 0 else None}

    def load_window(self, sample: Sample) -> tuple[MapRaster, SearchGrid]:
        """The map crop covering the sample's search window, and the window's grid."""
        grid = self.grid(sample)
        return self.load_map(sample.map, sample=sample).crop(grid.window), grid

    def _load_query_png(self, rel: str, valid_rel: str | None, res: float, sample: Sample, key: str) -> BEVRaster:
        samples_path = self.root / "samples.jsonl"
        layers = read_bitmask_png(self.resolve(rel, key=key, line=sample.line), len(self.classes), key=key,
                                  file_for_errors=samples_path, line=sample.line)
        frame = EgoFrame(layers.shape[1:], res)
        valid = None
        if valid_rel is not None:
            import cv2

            vp = self.resolve(valid_rel, key=key + "_valid", line=sample.line)
            ihdr = png_ihdr(vp) if vp.is_file() else None
            if ihdr is not None:
                w, h = ihdr[:2]  # the size before decoding (a 30000 x 30000 mask: 900 MB)
                if (h, w) != frame.shape:
                    raise DatasetError(f"validity mask shape {(h, w)} != query shape {frame.shape}",
                                       file=samples_path, line=sample.line, key=key + "_valid")
            img = cv2.imread(str(vp), cv2.IMREAD_UNCHANGED) if vp.is_file() else None
            if img is None:
                raise DatasetError(f"validity mask not found or unreadable: {vp}", file=samples_path,
                                   line=sample.line, key=key + "_valid")
            if img.shape != frame.shape:
                raise DatasetError(f"validity mask shape {img.shape} != query shape {frame.shape}",
                                   file=samples_path, line=sample.line, key=key + "_valid")
            valid = img > 0
        return BEVRaster(layers.astype(np.float32), self.classes, frame, valid)

    def load_query(self, sample: Sample) -> BEVRaster:
        _check_sample(sample)
        if sample.query is None:
            raise DatasetError("sample has no 'query' raster (build one from its sensors)",
                               file=self.root / "samples.jsonl", line=sample.line, key="query")
        return self._load_query_png(sample.query, sample.query_valid, sample.query_resolution_m, sample, "query")

    def load_history(self, sample: Sample, *, last: int | None = None) -> list[tuple[BEVRaster, Pose2D]]:
        """Earlier frames, oldest first, each with its pose relative to the current ego frame
        (only the ``last`` most recent ones when given: the others are not decoded)."""
        return [(bev, rel) for _, bev, rel in self.iter_history(sample, last=last)]

    def iter_history(self, sample: Sample, *, last: int | None = None) -> Iterator[tuple[int, BEVRaster, Pose2D]]:
        """(index in ``history``, raster, rel_pose) of each earlier frame, oldest first, decoded one at a time
        (validate held all of a sample's frames at once: 1.1 GB for 1000 of them)."""
        _check_sample(sample)
        first = 0 if last is None else max(len(sample.history) - last, 0)
        shape = self._png_shape(sample.query, sample, "query") if sample.query is not None else None
        for j, h in enumerate(sample.history):
            if j >= first:
                key = f"history[{j}].query"
                # a frame of another size is a raster of the wrong shape (validate's error): eval fused it
                hshape = self._png_shape(h.query, sample, key) if shape is not None else None
                if hshape is not None and hshape != shape:
                    raise DatasetError(f"history raster shape {hshape} != query shape {shape}",
                                       file=self.root / "samples.jsonl", line=sample.line, key=key)
                yield j, self._load_query_png(h.query, h.query_valid, sample.query_resolution_m, sample,
                                              key), h.rel_pose

    def _png_shape(self, rel: str, sample: Sample, key: str) -> tuple[int, int] | None:
        """(H, W) of a raster from its PNG header, None when it has none (its decoder names the problem)."""
        path = self.resolve(rel, key=key, line=sample.line)
        ihdr = png_ihdr(path) if path.is_file() else None
        return (int(ihdr[1]), int(ihdr[0])) if ihdr is not None else None

    def digest(self, sample: Sample) -> str:
        """A fingerprint of what a prediction of ``sample`` is made from: its samples.jsonl
        line (not its line number), dataset.json's grid and classes, and the size and modification
        time of every file it names (and of the map's sidecar). Stats only, no file is read: a run resumes a prediction
        only while this is unchanged (a dataset rewritten in place keeps its ids)."""
        _check_sample(sample)
        import hashlib

        h = hashlib.sha1(json.dumps(sample.to_dict(), sort_keys=True, separators=(",", ":"), default=str).encode())
        header = self.header.to_dict()
        # the grid its cell is cut by and the classes its rasters decode to: grid_cells 10 -> 20 scored the
        # old cells on the new grid (top-1x1 100 % -> 0 %), 10 -> 5 failed every resume. Hashed only when not
        # the default header, so that the lines written before keep their digests (no run re-localized)
        if header != _DEFAULT_HEADER:
            h.update(json.dumps(header, sort_keys=True, separators=(",", ":")).encode())
        rels = [rel for _, rel in sample_paths(sample)] + [os.path.splitext(sample.map)[0] + ".json"]
        for rel in rels:
            try:
                st = os.stat(os.path.join(self._root_str, rel))
                h.update(f"\0{rel}\0{st.st_size}\0{st.st_mtime_ns}".encode())
            except OSError:
                h.update(f"\0{rel}\0-".encode())
        return h.hexdigest()[:16]

    def sensor_path(self, rel: str, *, key: str = "sensors", sample: Sample | None = None) -> Path:
        return self.resolve(rel, key=key, line=sample.line if sample else None)

    # -- dataset-wide checks ----------------------------------------------------------------
    def _check_map_header(self, map_rel: str, frame: MapFrame) -> None:
        """The map PNG is 8-bit single-channel, as large as its sidecar says and within the raster-size
        limit (header only)."""
        png = self.root / map_rel
        if not png.is_file():
            raise DatasetError(f"{not_a_file(png, 'map raster')}: {png}", file=png)
        w, h, depth, color = png_header(png)
        problem = bitmask_header_problem(depth, color)
        if problem:
            raise DatasetError(problem, file=png)
        if (h, w) != frame.shape:
            raise DatasetError(f"raster is {w} x {h} px but its sidecar bounds at {frame.resolution} m/px "
                               f"need {frame.shape[1]} x {frame.shape[0]} ({png.with_suffix('.json').name})",
                               file=png)
        # every sample decodes the whole map: a map above the raster limit is a dataset-wide error
        check_raster_size((h, w), len(self.classes) + 1, 1.0, what=f"bitmask {png}", file=png)

    def check_map(self, map_rel: str, *, sample: Sample | None = None, decode: bool = False) -> MapFrame:
        """Sidecar and PNG header of one map (and, with ``decode``, its pixels' class bits)."""
        frame = self.map_frame(map_rel, sample=sample)
        self._check_map_header(map_rel, frame)
        if decode:
            self.load_map(map_rel, sample=sample)
        return frame

    def check_query_shape(self, sample: Sample, resolutions_m: Sequence[float] = ()) -> None:
        """The query PNG (header only) can be block-averaged to each of ``resolutions_m``
        (what the retriever does); a missing file is left to the loader."""
        if sample.query is None or not resolutions_m:
            return
        png = Path(os.path.join(self._root_str, sample.query))
        where = dict(file=self.root / "samples.jsonl", line=sample.line, key="query")
        try:
            w, h, depth, color = png_header(png)
        except OSError:  # missing or unreadable: the loader says so for this sample
            return
        except DatasetError as e:
            raise DatasetError(e.reason, **where) from None
        res = sample.query_resolution_m
        for r in sorted(resolutions_m, reverse=True):  # the coarsest is the strictest
            f = r / res
            if f < 1 - 1e-6:  # block-averaging cannot make pixels finer (and round(f) = 0 divided by zero)
                raise DatasetError(f"the localizer's retriever works at {r:g} m pixels, finer than the query's "
                                   f"{res:g} m pixels ({png.name}); pick a retriever resolution that is a "
                                   f"whole multiple of {res:g} m", **where)
            if abs(f - round(f)) > 1e-6:  # no whole number of query pixels makes one of its pixels
                raise DatasetError(f"query {png.name} is {w} x {h} px at {res:g} m/px; the localizer's retriever "
                                   f"works at {r:g} m pixels, not a whole number of query pixels: each retriever "
                                   f"resolution (divided by its supersample) must be a whole multiple of {res:g} m "
                                   f"(e.g. {res * max(1, round(f)):g} m)", **where)
            if h % round(f) or w % round(f):
                raise DatasetError(f"query {png.name} is {w} x {h} px at {res:g} m/px ({w * res:g} m x "
                                   f"{h * res:g} m); the localizer's retriever block-averages it to "
                                   f"{r:g} m pixels, so each edge must be a whole multiple of {r:g} m "
                                   f"(e.g. 200 x 200 px at 0.5 m/px)", **where)

    def preflight(self, samples: Sequence[Sample] | None = None, *,
                  query_resolutions_m: Sequence[float] = ()) -> None:
        """Stop before localizing anything on an error that every sample would hit.

        Checks: at least one sample; every map's sidecar and PNG header (size, 8-bit
        single channel, the raster limit); every sample's grid (window inside the map, cells
        no finer than a map pixel, whole multiples of ``cell_m``); the class bits of the
        first map (when at most ``PREFLIGHT_MAP_PX``) and of the first query (fewer classes
        declared than the rasters use); every query's size against ``query_resolutions_m`` (PNG headers
        only). Cheap: no query is decoded but the first, and no map is kept in memory.
        ``samples`` (default: all) are the ones about to be localized.
        """
        path = self.root / "samples.jsonl"
        if not self.samples:
            raise DatasetError("no samples: the file holds no sample line", file=path)
        samples = self.samples if samples is None else samples
        first_map = True
        for s in samples:
            if s.map not in self._frames:
                frame = self.check_map(s.map, sample=s)
                if first_map and frame.shape[0] * frame.shape[1] <= PREFLIGHT_MAP_PX:
                    read_bitmask_png(self.root / s.map, len(self.classes))  # decoded, checked, dropped
                first_map = False
            # the window inside its map, cut into cells the header allows: scoring needs every sample's
            # grid, so one bad window would fail the run after localizing everything
            self.grid(s)
        first = next((s for s in samples if s.query is not None and (self.root / s.query).is_file()), None)
        if first is not None:
            self.load_query(first)
        for s in samples:
            self.check_query_shape(s, query_resolutions_m)


def unread_classes_problem(classes: Sequence[str]) -> str | None:
    """What declared ``classes`` that are none of :data:`~bevclassic.raster.CLASSES` mean (None when all are): the
    built-in retrievers pick layers by those names and ignore any other. The format allows any names, so a dataset
    of another tool's ("road", "crosswalk") was valid and every sample declined "query has no structure"."""
    other = [c for c in classes if c not in CLASSES]
    if not other:
        return None
    names = ", ".join(repr(c) for c in other)
    known = ", ".join(CLASSES)
    one = len(other) == 1
    rename = ("rename it in dataset.json if it is one of those under another name" if one else
              "rename them in dataset.json if they are those under other names")
    if len(other) == len(classes):
        return (f"none of the classes {names} is one bevclassic's retrievers read ({known}): the presets but "
                f"`learned` (whose model reads the classes it was trained on) decline every sample ('query has no "
                f"structure'); {rename}")
    return (f"{names} {'is' if one else 'are'} not among the classes bevclassic's retrievers read ({known}): they "
            f"ignore {'its layer' if one else 'those layers'}; {rename}")


def validate_dataset(root: str | Path, *, deep: bool = True, allow_outside: bool = False,
                     query_resolutions_m: Sequence[float] = ()) -> tuple[Dataset | None, list[str], dict]:
    """Check a dataset against format v1.

    Returns ``(dataset or None, errors, summary)``. With ``deep`` every referenced file
    is opened and every raster's shape checked (each query's size also against
    ``query_resolutions_m``, the retriever's resolutions, see
    :func:`bevclassic.registry.query_resolutions`); errors are collected, not stopped at.
    ``summary["warnings"]`` lists what the format allows but is likely a mistake (a true
    pose outside the sample's search window), each naming file, line and key.
    An error of a map is reported once, with the number of samples that use the map (so is a grid the map's
    bounds cannot be cut into, with the number of samples that search the whole map).
    """
    errors: list[str] = []
    warnings: list[str] = []
    try:
        ds = Dataset(root, allow_outside=allow_outside)
    except (DatasetError, InputError) as e:
        return None, [str(e)], {}
    samples_path = ds.root / "samples.jsonl"
    if not ds.samples:
        errors.append(str(DatasetError("no samples: the file holds no sample line", file=samples_path)))
    unread = unread_classes_problem(ds.classes)
    if unread:
        warnings.append(str(DatasetError(unread, file=ds.root / "dataset.json", key="classes")))
    maps: dict[str, MapFrame] = {}
    bad_maps: dict[str, list] = {}  # map -> [error, samples using it]
    bad_bounds: dict[str, list] = {}  # map -> [its bounds' grid error, samples without a window on it]
    present = {k: 0 for k in ("window", "pose", "query", "history", "context", "sensors", "query_valid")}
    for s in ds.samples:
        for k in present:
            if getattr(s, k):
                present[k] += 1
        if s.map in bad_maps:
            bad_maps[s.map][1] += 1
            continue
        try:
            if s.map not in maps:
                try:
                    maps[s.map] = ds.check_map(s.map, sample=s, decode=deep)
                except (DatasetError, InputError) as e:
                    bad_maps[s.map] = [e, 1]
                    continue
            try:
                grid = ds.grid(s)  # the window inside the map, and cut into cells the header allows
            except DatasetError as e:
                if s.window is not None:
                    raise
                # a map's own bounds that the header cannot cut fail every sample without a window alike:
                # one error for the map (20,000 samples gave 20,000 copies of it)
                bad_bounds.setdefault(s.map, [e, 0])[1] += 1
                grid = None
            if grid is not None and s.pose is not None and not grid.contains((s.pose.x, s.pose.y)):
                # the format does not forbid it (only a window outside its map is an error), so a
                # warning: the localizer searches the window only, the sample can only score a miss
                what = "window" if s.window is not None else "map's bounds (the sample has no window)"
                warnings.append(str(DatasetError(
                    f"the true position ({s.pose.x:g}, {s.pose.y:g}) lies outside the sample's {what} "
                    f"{list(grid.window)}: the localizer searches only there, so this sample scores a miss",
                    file=samples_path, line=s.line, key="pose")))
            for j, rec in enumerate((s.sensors or {}).get("lidar_history") or []):
                far = _sweep_out_of_reach(rec)
                if far:
                    warnings.append(str(DatasetError(far, file=samples_path, line=s.line,
                                                     key=f"sensors.lidar_history[{j}].rel_pose")))
            for key, yaw in _yaws(s):
                if abs(yaw) > 2 * math.pi + 1e-9:  # legal, but a heading in degrees (90) reads as 14 turns + 1.7 rad
                    warnings.append(str(DatasetError(
                        f"yaw {yaw:g} is more than 2 pi: degrees? (yaw is in radians, counter-clockwise from +x)",
                        file=samples_path, line=s.line, key=key)))
            if deep and s.query is not None:
                ds.check_query_shape(s, query_resolutions_m)
                q = ds.load_query(s)
                if s.history:
                    for j, hq, rel in ds.iter_history(s):  # a frame of another shape: iter_history's error
                        if not hq.valid.any():  # a drop-out: nothing to place, whatever its rel_pose
                            warnings.append(str(DatasetError(
                                "observed nothing (its validity mask is all 0): fused, it adds nothing, and "
                                "it is not counted among the frames used", file=samples_path, line=s.line,
                                key=f"history[{j}].query_valid")))
                            continue
                        far = _history_out_of_reach(q, hq, rel)
                        if far:
                            warnings.append(str(DatasetError(far, file=samples_path, line=s.line,
                                                             key=f"history[{j}].rel_pose")))
            if deep and s.sensors:
                for key, rel in _sensor_files(s.sensors):
                    if not ds.resolve(rel, key=key, line=s.line).is_file():
                        raise DatasetError(f"sensor file not found: {ds.root / rel}", file=samples_path,
                                           line=s.line, key=key)
                if s.sensors.get("cameras"):  # from the image headers: K against the size, an EXIF turn
                    from .camera.rig import cameras_from_sensors, mounting_problem

                    cams = cameras_from_sensors(s.sensors, ds.root, file_for_errors=samples_path, line=s.line,
                                                load_images=False)
                    for j, (cam, _) in enumerate(cams):
                        odd = mounting_problem(cam.T_ego_cam)
                        if odd:
                            warnings.append(str(DatasetError(f"camera {cam.name}: {odd}", file=samples_path,
                                                             line=s.line, key=f"sensors.cameras[{j}].T_ego_cam")))
        except (DatasetError, InputError) as e:
            errors.append(str(e))
    for m, (e, n) in bad_maps.items():
        errors.append(f"{e} (map {m!r}, used by {n} sample{'s' if n != 1 else ''})")
    for m, (e, n) in bad_bounds.items():
        have, search = ("s have", "search") if n != 1 else (" has", "searches")
        errors.append(f"{e} (map {m!r}: {n} sample{have} no window and {search} it whole)")
    summary = {"root": str(ds.root), "samples": len(ds), "maps": len(maps) + len(bad_maps),
               "classes": list(ds.classes),
               # a header with cell_m cuts each window into cells of that edge: no grid_cells then
               "grid_cells": ds.header.grid_cells if ds.header.cell_m is None else None,
               "cell_m": ds.header.cell_m, "optional_fields": present,
               "contexts": {"night": sum(s.night for s in ds), "rain": sum(s.rain for s in ds)},
               "warnings": warnings}
    return ds, errors, summary


def _history_out_of_reach(query: BEVRaster, earlier: BEVRaster, rel_pose: Pose2D) -> str | None:
    """Why a history frame cannot overlap the current query (None when it can), by the localizer's own
    rule (:func:`~bevclassic.segmentation.query.reaches_canvas`: it fuses and counts only such frames). A
    rel_pose written as the earlier frame's world pose (hundreds of metres) puts the frame off the query."""
    from .segmentation.query import reaches_canvas

    if reaches_canvas(query, earlier, rel_pose):
        return None
    d = math.hypot(rel_pose.x, rel_pose.y)
    return (f"puts this earlier frame {d:.4g} m from the current one, where nothing it observed reaches the "
            f"current query's canvas: it adds nothing and is not counted among the frames used. rel_pose is the "
            f"earlier ego pose in the current ego frame (odometry, a few metres a frame), not a world pose")


#: farther than this from the current ego frame, an earlier sweep's points fall off a lidar BEV of the usual size
#: (100 m across by default; a spinning lidar's returns reach about 100 m): its rel_pose is rather a world pose
SWEEP_REACH_M = 250.0


def _sweep_out_of_reach(rec) -> str | None:
    """Why a ``sensors.lidar_history`` entry's rel_pose puts its sweep off any lidar BEV (None when it does not,
    or when it has no usable rel_pose: the reader names that)."""
    rel = rec.get("rel_pose") if isinstance(rec, Mapping) else None
    if not isinstance(rel, Mapping):
        return None
    x, y = rel.get("x"), rel.get("y")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (x, y)):
        return None
    d = math.hypot(x, y)
    if d <= SWEEP_REACH_M:
        return None
    return (f"puts this earlier sweep {d:.4g} m from the current ego frame (over {SWEEP_REACH_M:g} m; odometry "
            f"between sweeps is metres): accumulated, its points fall off a lidar BEV of the usual size. rel_pose is "
            f"the earlier ego pose in the current ego frame, not a world pose")


def _yaws(s: "Sample") -> list[tuple[str, float]]:
    """(key, yaw) of every heading a sample gives: its pose, its history's and its lidar history's rel_pose."""
    out = [("pose.yaw", s.pose.yaw)] if s.pose is not None else []
    out += [(f"history[{j}].rel_pose.yaw", h.rel_pose.yaw) for j, h in enumerate(s.history)]
    for j, rec in enumerate((s.sensors or {}).get("lidar_history") or []):
        rel = rec.get("rel_pose") if isinstance(rec, Mapping) else None
        if isinstance(rel, Mapping) and isinstance(rel.get("yaw"), (int, float)) and not isinstance(rel["yaw"], bool):
            out.append((f"sensors.lidar_history[{j}].rel_pose.yaw", float(rel["yaw"])))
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


# --- writer ----------------------------------------------------------------------------
def inner_file_name(name: str, what: str) -> str:
    """``name`` if it names a file inside a writer's folder: one name or a relative path of names
    (``log1/000123``, a subfolder as before). An absolute path or a '..', '.' or empty part would land
    outside maps/ or queries/ (or the dataset: ``--name ../../x``), over someone's files, in a dataset
    its reader refuses; a '\\' is a separator on one system and a character on another."""
    parts = name.split("/") if isinstance(name, str) else [""]
    if any(p in ("", ".", "..") for p in parts) or "\\" in name or "\0" in name:
        raise ValueError(f"{what} {name!r} must name a file inside the dataset's folder "
                         f"(names joined by '/', none of them '..' or '.', not absolute, no '\\')")
    return name


def _writing_now(root: Path) -> str | None:
    """Who holds ``root``'s :data:`WRITE_LOCK` (a :class:`DatasetWriter` running now), or None."""
    from ._io import _describe, lock_holder

    try:
        holder = lock_holder(root / WRITE_LOCK)  # read-only: a reader writes nothing into what it reads
    except (OSError, InputError):  # unreadable, or a link / FIFO there: no DatasetWriter's lock
        return None
    return None if holder is None else _describe(holder)


#: samples.jsonl while a DatasetWriter writes it: renamed when the writer closes without an error,
#: so that a build killed halfway leaves no dataset that validates with part of its samples
PARTIAL_SAMPLES = "samples.jsonl.part"


class DatasetWriter:
    """Write a dataset in format v1, one sample line at a time (flushed as it goes, into
    ``samples.jsonl.part``, which becomes ``samples.jsonl`` when the writer closes; left as it
    is when the ``with`` block raises, e.g. on Ctrl-C).

    Examples
    --------
    >>> w = DatasetWriter(out, classes=CLASSES, grid_cells=10)      # doctest: +SKIP
    >>> rel = w.add_map("town", map_raster)                         # doctest: +SKIP
    >>> q, valid = w.write_query("s0", bev)                         # doctest: +SKIP
    >>> w.add_sample(Sample("s0", rel, pose=pose, query=q, query_valid=valid))  # doctest: +SKIP
    >>> w.close()                                                   # doctest: +SKIP

    ``cell_m`` (metres) writes the format's cells of a fixed edge in place of ``grid_cells``
    (windows of any size, a whole city map).
    """

    def __init__(self, root: str | Path, *, classes: Sequence[str] = CLASSES, grid_cells: int | None = None,
                 cell_m: float | None = None, overwrite: bool = False, allow_outside_paths: bool = False):
        from ._io import FolderLock

        self.root = Path(root)
        # as the reader checks them (one validator): grid_cells=0 wrote a dataset.json that Dataset refuses,
        # 2.7 was cut to 2, the pair dropped grid_cells without a word; a whole float (10.0) is read as 10,
        # so it is written as 10. The error names the argument (GridSpecError, a ValueError).
        cells, cell_m = grid_spec(grid_cells, cell_m, pairs=False)
        self.header = DatasetHeader(tuple(classes), 10 if cells is None else cells, cell_m=cell_m)
        # before the lock file is made (never in someone's folder), and a running build named (read-only)
        self.check_target(self.root, overwrite=overwrite)
        self.root.mkdir(parents=True, exist_ok=True)
        # one writer per dataset folder, held until close: `synth --out d --overwrite` beside a running
        # `synth --out d` truncated the first's samples.jsonl.part under it, both said "wrote N samples",
        # and d held the second's samples beside the first's map
        self._lock: FolderLock | None = FolderLock(self.root, name=WRITE_LOCK)
        try:
            self._check_contents(self.root, overwrite)  # again, now that no other writer can start
            head = self.header.to_dict()
            if allow_outside_paths:  # e.g. sensor files symlinked into the source data, not copied
                head["allow_outside_paths"] = True
            # an old samples.jsonl goes first: beside maps and queries being rewritten it would be read
            # as a finished dataset if this build stops halfway
            (self.root / "samples.jsonl").unlink(missing_ok=True)
            atomic_write_text(self.root / "dataset.json", json.dumps(head, indent=2) + "\n")
            self._f = open(self.root / PARTIAL_SAMPLES, "w", encoding="utf-8")
        except BaseException:
            self._release()
            raise
        self._ids: set[str] = set()
        self._map_bounds: dict[str, tuple[float, float, float, float]] = {}  # of the maps written here

    @staticmethod
    def check_target(root: str | Path, *, overwrite: bool = False) -> None:
        """Refuse a folder holding a dataset (unless ``overwrite``) and a non-empty folder holding
        none, also with ``overwrite`` (which replaces a dataset, not someone's folder): maps/,
        queries/ and the builders' pictures would land among (and over) its files."""
        root = Path(root)
        if not root.is_dir():
            return
        from ._io import FolderLock, FolderLockedError, lock_holder

        # a build running now: said before this one does any work, not "did not finish: --overwrite"
        # (the advice that put a second writer onto the first); a link, FIFO or folder named like the
        # lock, before the town or map is built (the writer refuses it)
        holder = lock_holder(root / WRITE_LOCK)
        if holder is not None:
            raise FolderLockedError(FolderLock.busy_message(root, holder), holder)
        DatasetWriter._check_contents(root, overwrite)

    @staticmethod
    def _check_contents(root: Path, overwrite: bool) -> None:
        if overwrite and any((root / n).exists() for n in ("samples.jsonl", PARTIAL_SAMPLES, "dataset.json")):
            return
        if (root / "samples.jsonl").exists():
            raise FileExistsError(f"{root} already holds a dataset; replace it with --overwrite (overwrite=True)")
        if (root / PARTIAL_SAMPLES).exists():
            raise FileExistsError(f"{root} holds a dataset whose writing did not finish ({PARTIAL_SAMPLES}); "
                                  "replace it with --overwrite (overwrite=True)")
        entries = entries_besides_locks(root)
        if entries:
            raise FileExistsError(f"{root} is not empty and holds no dataset (it holds {listing(entries)}); "
                                  "use a new or empty folder" + (" (--overwrite replaces a dataset only)"
                                                                 if overwrite else ""))

    def add_map(self, name: str, raster: MapRaster) -> str:
        """Write maps/<name>.png + sidecar; returns the relative path to use in samples."""
        inner_file_name(name, "map name")
        if tuple(raster.classes) != self.header.classes:
            raster = raster.with_classes(self.header.classes)
        rel = f"maps/{name}.png"
        write_bitmask_png(self.root / rel, raster.layers)
        side = {"resolution_m": raster.resolution, "bounds": list(raster.bounds)}
        # as its PNG, without fsync: a dataset of a map per sample writes thousands
        atomic_write_text((self.root / rel).with_suffix(".json"), json.dumps(side) + "\n", sync=False)
        self._map_bounds[rel] = tuple(float(v) for v in raster.bounds)
        return rel

    def write_query(self, name: str, query: BEVRaster, *, write_valid: bool | None = None) -> tuple[str, str | None]:
        """Write queries/<name>.png (+ queries/<name>_valid.png when some pixels are unknown)."""
        inner_file_name(name, "query name")
        if tuple(query.classes) != self.header.classes:
            query = query.with_classes(self.header.classes)
        rel = f"queries/{name}.png"
        write_bitmask_png(self.root / rel, (query.layers >= 0.5) & query.valid[None])
        vrel = None
        if write_valid or (write_valid is None and not query.valid.all()):
            vrel = f"queries/{name}_valid.png"
            # was cv2.imwrite unchecked: on a full disk a torn or missing mask, and the dataset written on
            write_image(self.root / vrel, query.valid.astype(np.uint8) * 255)
        return rel, vrel

    def add_sample(self, sample: Sample | Mapping) -> None:
        d = sample.to_dict() if isinstance(sample, Sample) else dict(sample)
        parsed = Sample.from_dict(d, file=self.root / "samples.jsonl", line=len(self._ids) + 1)  # fail early
        if d["id"] in self._ids:
            raise ValueError(f"duplicate sample id {d['id']!r}")
        if self.header.cell_m is not None:
            # cells of a fixed edge need windows of whole multiples of it (the reader refused the dataset)
            window = parsed.window if parsed.window is not None else self._map_bounds.get(parsed.map)
            if window is not None:
                try:
                    SearchGrid.of_cell_size(window, self.header.cell_m)
                except ValueError as e:
                    raise ValueError(f"sample {d['id']!r}: {e}") from None
        self._ids.add(d["id"])
        try:
            self._f.write(json.dumps(d, separators=(",", ":")) + "\n")
            self._f.flush()
        except OSError as e:  # a full disk said only "No space left on device"
            raise named_os_error(e, self.root / PARTIAL_SAMPLES, " (the dataset is unfinished: run it again)") from None

    def close(self) -> None:
        """Finish the dataset: ``samples.jsonl`` appears (complete) only now."""
        if not self._f.closed:
            try:
                self._f.close()
                os.replace(self.root / PARTIAL_SAMPLES, self.root / "samples.jsonl")
            finally:
                self._release()

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __del__(self) -> None:
        # never closed (user code raised between DatasetWriter(...) and close()): unfinished, it stays
        # samples.jsonl.part; the folder's lock goes now, not when the process exits
        f = getattr(self, "_f", None)
        try:
            if f is not None and not f.closed:
                f.close()
        finally:
            self._lock = None  # FolderLock.__del__ releases it (only in the process that took it, not a fork)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        elif not self._f.closed:  # unfinished: stays samples.jsonl.part, which no reader takes
            self._f.close()
            self._release()
