"""Format v1's reader: :class:`Dataset` opens a dataset folder lazily (rasters load on demand)."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from .._io import SMALL_JSON_BYTES, WRITE_LOCK, check_not_empty, file_signature, load_json, not_a_file, read_jsonl
from ..errors import DatasetError, InputError, did_you_mean
from ..geometry import EgoFrame, MapFrame, Pose2D
from ..grid import GridSpecError, SearchGrid, grid_for, grid_spec, window_in
from ..raster import (CLASSES, BEVRaster, MapRaster, bitmask_header_problem, check_raster_size, decode_bitmask,
                      png_ihdr, read_bitmask_bits, read_bitmask_png)
from .model import (_DEFAULT_HEADER, FORMAT_NAME, FORMAT_VERSION, PARTIAL_SAMPLES, DatasetHeader, Sample,
                    read_georeference, sample_paths)

__all__ = ["Dataset", "UnknownSampleError", "png_header", "unread_classes_problem", "PREFLIGHT_MAP_PX"]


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


#: why a dataset.json is no bigger than a few hundred bytes
_HEADER_TOO_BIG = ("a dataset header holds format, version, classes and the grid; the samples go in samples.jsonl, "
                   "one a line")


def _header_allows_outside(path: Path) -> bool:
    flag = load_json(path, what="dataset header", error=DatasetError, max_bytes=SMALL_JSON_BYTES,
                     too_big=_HEADER_TOO_BIG).get("allow_outside_paths", False)
    if not isinstance(flag, bool):
        raise DatasetError(f"must be true or false, got {flag!r}", file=path, key="allow_outside_paths")
    return flag


#: ids searched for the closest one to an unknown id (difflib: ~1.5 s over 100,000 ids, once per error)
_ID_HINT_MAX = 100_000


class UnknownSampleError(DatasetError, KeyError):
    """``dataset[sample_id]`` for an id that samples.jsonl does not hold (a KeyError too)."""

    __str__ = DatasetError.__str__  # the message, not KeyError's quoted repr of it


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
        self._map_cache: tuple[str, tuple, MapRaster] | None = None
        # the bitmask of the map whose windows were read last (one byte a pixel; the decoded map takes one a class)
        self._bits_cache: tuple[str, tuple, np.ndarray] | None = None
        self._frames: dict[str, tuple[tuple, MapFrame]] = {}

    def _read_header(self) -> DatasetHeader:
        path = self.root / "dataset.json"
        if not path.exists() and (self.root / "config.json").is_file() and (self.root / "predictions.jsonl").exists():
            # `eval RUN --out ...` (the run folder where its dataset goes) said only "dataset header not found"
            from ..evaluation import read_run_config

            run = (read_run_config(self.root) or {}).get("dataset")
            run = run if isinstance(run, str) else None
            raise DatasetError("not found: this folder is an eval run folder (config.json, predictions.jsonl), not "
                               "a dataset" + (f"; its dataset is {run}" if run else ""), file=path)
        d = load_json(path, what="dataset header (every dataset needs one)", error=DatasetError,
                      max_bytes=SMALL_JSON_BYTES, too_big=_HEADER_TOO_BIG)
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
            ids = list(self._by_id) if len(self._by_id) <= _ID_HINT_MAX else []
            hint = did_you_mean(sample_id, ids, cutoff=0.8)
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

    def map_signature(self, map_rel: str) -> tuple:
        """The stat signatures (:func:`~bevclassic._io.file_signature`) of a map's raster and sidecar: what this
        Dataset read of a map (its frame, bits, decoded layers) is read again once they change, so a folder
        regenerated in place is not served its old map (and no index is built from the old pixels under the new
        files' key)."""
        png = os.path.join(self._root_str, map_rel)
        return file_signature(png), file_signature(os.path.splitext(png)[0] + ".json")

    def map_frame(self, map_rel: str, *, sample: Sample | None = None) -> MapFrame:
        """The georeference of a base map, from its sidecar JSON (the PNG is not read)."""
        stamp = self.map_signature(map_rel)
        got = self._frames.get(map_rel)
        if got is not None and got[0] == stamp:
            return got[1]
        line = sample.line if sample else None
        png = self.resolve(map_rel, key="map", line=line)
        sidecar = self.resolve(str(Path(map_rel).with_suffix(".json")), key="map", line=line)
        src = dict(file=self.root / "samples.jsonl", line=line, key="map")
        if not png.is_file():
            raise DatasetError(f"{not_a_file(png, 'map raster')}: {png}", **src)
        if not sidecar.is_file():
            raise DatasetError(f"{not_a_file(sidecar, 'georeference sidecar')}: {sidecar}", **src)
        frame = read_georeference(sidecar)
        self._frames[map_rel] = (stamp, frame)
        return frame

    def _cached(self, cache, map_rel: str):
        """What ``cache`` (``(map_rel, stamp, value)``) holds of this map as its files are now, else None."""
        if cache is not None and cache[0] == map_rel and cache[1] == self.map_signature(map_rel):
            return cache[2]
        return None

    def load_map(self, map_rel: str, *, sample: Sample | None = None) -> MapRaster:
        got = self._cached(self._map_cache, map_rel)
        if got is not None:
            return got
        stamp = self.map_signature(map_rel)
        m = MapRaster(decode_bitmask(self._map_bits(map_rel, sample), len(self.classes)), self.classes,
                      self.map_frame(map_rel, sample=sample))
        self._map_cache, self._bits_cache = (map_rel, stamp, m), None  # the decoded map serves the windows now
        return m

    def _map_bits(self, map_rel: str, sample: Sample | None) -> np.ndarray:
        """The map's (H, W) uint8 bitmask, read once while its windows are read."""
        got = self._cached(self._bits_cache, map_rel)
        if got is not None:
            return got
        stamp = self.map_signature(map_rel)
        frame = self.map_frame(map_rel, sample=sample)
        png = self.resolve(map_rel, key="map", line=sample.line if sample else None)
        self._check_map_header(map_rel, frame)  # before decoding: a wrong-size map is not allocated
        self._bits_cache = None  # the last map's goes before the next is read
        self._bits_cache = (map_rel, stamp, read_bitmask_bits(png, len(self.classes)))
        return self._bits_cache[2]

    def window_bounds(self, sample: Sample) -> tuple[float, float, float, float]:
        return self._window_bounds(sample, None)

    def _window_bounds(self, sample: Sample, frame: MapFrame | None) -> tuple[float, float, float, float]:
        _check_sample(sample)
        try:
            return window_in(sample.window, frame if frame is not None else self.map_frame(sample.map, sample=sample))
        except GridSpecError as e:
            raise self._grid_error(sample, e) from None

    def grid(self, sample: Sample) -> SearchGrid:
        """The sample's search grid: its window (default: the whole map) cut into
        ``grid_cells x grid_cells`` cells, or into cells of ``cell_m`` when the header has it."""
        _check_sample(sample)
        frame = self.map_frame(sample.map, sample=sample)  # read once: each read checks the map's files
        bounds = self._window_bounds(sample, frame)  # inside its map: the window's own error first
        cells = None if self.header.cell_m is not None else self.header.grid_cells
        try:
            return grid_for(bounds, frame, grid_cells=cells, cell_m=self.header.cell_m)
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
        decoded = self._cached(self._map_cache, sample.map)
        if decoded is not None:  # decoded already (an index built)
            return decoded.crop(grid.window), grid
        # the window's pixels decoded alone: a narrow window of a city map took the whole map's stack (a byte a
        # pixel and class: 860 MB for a 6 km square at 0.5 m/px), its bitmask is a sixth of that
        rows, cols, frame = self.map_frame(sample.map, sample=sample).crop_slices(grid.window)
        layers = decode_bitmask(self._map_bits(sample.map, sample)[rows, cols], len(self.classes))
        return MapRaster(layers, self.classes, frame), grid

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


def _writing_now(root: Path) -> str | None:
    """Who holds ``root``'s :data:`WRITE_LOCK` (a :class:`DatasetWriter` running now), or None."""
    from .._io import _describe, lock_holder

    try:
        holder = lock_holder(root / WRITE_LOCK)  # read-only: a reader writes nothing into what it reads
    except (OSError, InputError):  # unreadable, or a link / FIFO there: no DatasetWriter's lock
        return None
    return None if holder is None else _describe(holder)
