"""Format v1's writer: :class:`DatasetWriter` writes a dataset one sample line at a time."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .._io import WRITE_LOCK, atomic_write_text, entries_besides_locks, listing, named_os_error
from ..grid import SearchGrid, grid_spec
from ..raster import CLASSES, BEVRaster, MapRaster, write_bitmask_png, write_image
from .model import PARTIAL_SAMPLES, DatasetHeader, Sample, sample_paths

__all__ = ["DatasetWriter", "inner_file_name"]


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


def _sample_files(s: Sample) -> list[str]:
    """The relative paths of the files a sample names (:func:`~bevclassic.dataset.model.sample_paths`), and its
    map's sidecar."""
    paths = [rel for _, rel in sample_paths(s)]
    if s.map.endswith(".png"):
        paths.append(s.map[:-4] + ".json")
    return paths


def _named_files(root: Path) -> set[str]:
    """The files the dataset in ``root`` names (its samples.jsonl, or the unfinished one): none when it cannot be
    read, so nothing is removed on a guess."""
    from .._io import read_jsonl
    from ..errors import InputError

    out: set[str] = set()
    for name in ("samples.jsonl", PARTIAL_SAMPLES):
        if (root / name).is_file():
            try:
                for line, d in read_jsonl(root / name):
                    out.update(_sample_files(Sample.from_dict(d, file=root / name, line=line)))
            except (InputError, OSError):
                return set()
    return out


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
        from .._io import FolderLock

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
            # the files the dataset being replaced named: those this build does not name again go at close
            # (`synth --out d --overwrite` with fewer samples kept the old ones' query PNGs, a copy carried them)
            self._replaced = _named_files(self.root) if overwrite else set()
            # an old samples.jsonl goes first: beside maps and queries being rewritten it would be read
            # as a finished dataset if this build stops halfway
            (self.root / "samples.jsonl").unlink(missing_ok=True)
            atomic_write_text(self.root / "dataset.json", json.dumps(head, indent=2) + "\n")
            self._f = open(self.root / PARTIAL_SAMPLES, "w", encoding="utf-8")
        except BaseException:
            self._release()
            raise
        self._ids: set[str] = set()
        self._named: set[str] = set()  # the files this build's samples name
        self._map_bounds: dict[str, tuple[float, float, float, float]] = {}  # of the maps written here

    @staticmethod
    def check_target(root: str | Path, *, overwrite: bool = False) -> None:
        """Refuse a folder holding a dataset (unless ``overwrite``) and a non-empty folder holding
        none, also with ``overwrite`` (which replaces a dataset, not someone's folder): maps/,
        queries/ and the builders' pictures would land among (and over) its files."""
        root = Path(root)
        if not root.is_dir():
            return
        from .._io import FolderLock, FolderLockedError, lock_holder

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
        self._named.update(_sample_files(parsed))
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
                self._remove_replaced()
            finally:
                self._release()

    def _remove_replaced(self) -> None:
        """Remove the files the replaced dataset named and this one does not: regular files inside the folder
        only (a link into the source data stays, as does anything the old samples did not name)."""
        root = os.path.realpath(self.root)
        for rel in sorted(self._replaced - self._named):
            path = os.path.join(self.root, rel)
            real = os.path.realpath(path)
            if os.path.isabs(rel) or os.path.islink(path) or not real.startswith(root + os.sep):
                continue
            if os.path.isfile(path):
                os.unlink(path)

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
