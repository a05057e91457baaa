"""One retrieval index per map: built once, saved, memory-mapped, served to every window.

A retriever that can index a whole map has ``prepare_map(map_raster) -> index`` and
``view(index, grid) -> window index`` (a slice of the map-level arrays, not a rebuild);
the others are prepared per window as before. An index file is an uncompressed ``.npz``
whose metadata holds a *key*: the SHA-256 of the map raster, its georeference sidecar,
the class list, the retriever's name and full configuration and :data:`INDEX_VERSION`.
A file whose key, version or arrays do not match is never used: the cache rebuilds it,
an explicitly named file raises :class:`~bevclassic.errors.InputError`. Arrays are read
with ``mmap`` (each array of the zip is stored uncompressed at a known offset), so
several worker processes that load the same file share its pages.

Cache folder: ``$BEVCLASSIC_INDEX_CACHE`` if set, else ``<dataset>/.cache/index``; when
it cannot be written, the index is built in memory for this process only. The folder is
bounded: after each save, :func:`prune_cache` removes its least recently used index files
(modification time; a load touches the file) beyond ``$BEVCLASSIC_INDEX_CACHE_MAX_GB``
(:func:`cache_max_bytes`). Only the cache's own files go (``<map>-<20 hex>.npz`` holding an
index); an index saved under a name of the user's choosing is never pruned.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ._io import atomic_writer, file_signature as _signature, open_lock, take_lock
from .errors import InputError
from .limits import Limit
from .raster import MapRaster

__all__ = ["INDEX_VERSION", "supports_map_index", "index_key", "save_index", "load_index", "build_index",
           "cache_dir", "MapIndexStore", "prune_cache", "cache_entries", "cache_max_bytes", "CACHE_MAX_ENV",
           "DEFAULT_CACHE_MAX_GB", "touch", "index_lock", "read_index", "build_and_save", "index_about",
           "other_indexes"]

#: bump whenever the arrays an index holds, or how they are computed, change
INDEX_VERSION = 4
_FORMAT = "bevclassic-map-index"


def supports_map_index(retriever) -> bool:
    """Whether ``retriever`` indexes whole maps (:class:`~bevclassic.stages.MapIndexedRetriever`)."""
    from .stages import MapIndexedRetriever

    return isinstance(retriever, MapIndexedRetriever)


def retriever_identity(retriever) -> dict:
    """Name and configuration of a retriever (defaults included), for the key: its
    ``index_config()`` where it says which options its index depends on, else all of them."""
    cfg = getattr(retriever, "config", None)
    if hasattr(retriever, "index_config"):
        conf = retriever.index_config()
    else:
        conf = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else repr(cfg)
    out = {"class": f"{type(retriever).__module__}.{type(retriever).__qualname__}", "config": conf}
    # the key's JSON sorts mapping keys, but an index keeps the order of its channels (its layers' order):
    # the same channels in another order are another index, not one refused at the first sample
    orders = {k: [str(x) for x in v] for k, v in conf.items() if isinstance(v, dict)} if isinstance(conf, dict) else {}
    if orders:
        out["orders"] = orders
    return out


#: (raster, sidecar) path -> (their stat signatures, the hash state after their bytes), so that a
#: run asking for the key of the same map per sample reads and hashes it once (a 25 km^2 town's
#: 3 MB PNG: 2.5 ms a sample); a few maps at a time, the oldest dropped
_FILE_HASHES: dict[tuple[str, str], tuple[tuple, Any]] = {}
_FILE_HASHES_MAX = 16
#: a file modified less than this long before it was hashed is not memoised (git's "racy clean"
#: rule): where the file system's clock ticks coarsely (ext4 on older kernels, NFS: ~4 ms to 1 s),
#: a same-size rewrite within one tick keeps every stat field, and the memo would serve the old key
_RACY_S = 2.0


def _files_hash(png: Path, sidecar: Path):
    """The SHA-256 state after the raster's and the sidecar's bytes (or ``<none>``), each followed
    by a NUL; reused while neither file's :func:`_signature` changes."""
    key = (str(png.resolve()), str(sidecar.resolve()))
    sig = (_signature(png), _signature(sidecar))
    got = _FILE_HASHES.get(key)
    if got is not None and got[0] == sig:
        return got[1].copy()
    import time

    h = hashlib.sha256()
    for part in (png, sidecar):
        h.update(part.read_bytes() if part.is_file() else b"<none>")
        h.update(b"\0")
    settled = time.time_ns() - int(_RACY_S * 1e9)
    settled_sig = all(x is None or x[1] < settled and x[2] < settled for x in sig)
    if (_signature(png), _signature(sidecar)) == sig and settled_sig:
        # not rewritten while it was read, and older than a clock tick of any file system
        _FILE_HASHES.pop(key, None)
        _FILE_HASHES[key] = (sig, h.copy())
        while len(_FILE_HASHES) > _FILE_HASHES_MAX:
            _FILE_HASHES.pop(next(iter(_FILE_HASHES)))
    return h


def index_key(map_png: str | Path, classes, retriever) -> str:
    """SHA-256 of the map's raster and sidecar bytes, classes, retriever config and version."""
    png = Path(map_png)
    h = _files_hash(png, png.with_suffix(".json"))
    h.update(json.dumps({"classes": list(classes), "retriever": retriever_identity(retriever),
                         "version": INDEX_VERSION}, sort_keys=True, default=str).encode())
    return h.hexdigest()


def index_about(map_png: str | Path, retriever) -> dict:
    """What an index is of, recorded in its metadata beside the key (which is a hash and says nothing):
    the map's bytes (``map_sha256``, raster and sidecar) and the retriever's name and configuration. Lets
    :func:`other_indexes` say that the cache holds this map's index for another configuration."""
    png = Path(map_png)
    return {"map_sha256": _files_hash(png, png.with_suffix(".json")).hexdigest(),
            "retriever": json.loads(json.dumps(retriever_identity(retriever), sort_keys=True, default=str))}


def _differences(theirs, ours, prefix: str = "") -> list[str]:
    """The options in which two retriever identities differ, as ``name: theirs (this run: ours)``."""
    if isinstance(theirs, dict) and isinstance(ours, dict):
        out = []
        for k in sorted(set(theirs) | set(ours), key=str):
            out += _differences(theirs.get(k, "-"), ours.get(k, "-"), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [] if theirs == ours else [f"{prefix or 'retriever'} {json.dumps(theirs)} (this run: {json.dumps(ours)})"]


def other_indexes(folder: str | Path, map_rel: str, map_png: str | Path, retriever, key: str) -> list[str]:
    """How the cache's other indexes of this very map (same bytes; cache files only, their metadata read)
    differ from the one ``key`` names, one line each; empty when the cache holds the wanted one, or none of
    this map. An index written before its metadata recorded what it is of (``about``) is not counted."""
    folder = Path(folder)
    if cache_file(folder, map_rel, key).is_file():
        return []
    about = index_about(map_png, retriever)
    out = []
    for path, _, _ in cache_entries(folder):
        if not path.name.startswith(Path(map_rel).stem + "-"):
            continue
        try:
            with zipfile.ZipFile(path) as z:
                meta = _read_meta(z)
        except (zipfile.BadZipFile, OSError, ValueError, KeyError, EOFError):
            continue
        theirs = meta.get("about") if isinstance(meta, dict) else None
        if not isinstance(theirs, dict) or theirs.get("map_sha256") != about["map_sha256"]:
            continue
        diff = _differences(theirs.get("retriever"), about["retriever"])
        if meta.get("version") != INDEX_VERSION:
            diff.append(f"index version {meta.get('version')} (this code: {INDEX_VERSION})")
        out.append(f"{path.name}: " + ("; ".join(diff) if diff else "other classes"))
    return out


def build_index(retriever, map_raster: MapRaster):
    return retriever.prepare_map(map_raster)


def save_index(path: str | Path, index, key: str, *, about: dict | None = None) -> Path:
    """Write ``index`` (its ``meta()`` and ``arrays()``) with ``key`` and what it is of (``about``:
    :func:`index_about`); atomic (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.ascontiguousarray(v) for k, v in index.arrays().items()}
    meta = {"format": _FORMAT, "version": INDEX_VERSION, "key": key, "index": index.meta(),
            "arrays": {k: [list(v.shape), v.dtype.str] for k, v in arrays.items()}}
    if about is not None:
        meta["about"] = about
    # no fsync: the cache rebuilds a torn or corrupt file (MapIndexStore), and `index --out` is re-run
    with atomic_writer(path, sync=False, hint=" (nothing written)") as fh:
        np.savez(fh, __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    return path


def _read_meta(z: zipfile.ZipFile):
    """The metadata :func:`save_index` wrote into the open index ``z`` (JSON in its ``__meta__`` member);
    KeyError, ValueError or EOFError when the file is not one, or torn."""
    return json.loads(np.load(z.open("__meta__.npy")).tobytes().decode())


def is_index_file(path: str | Path) -> bool:
    """True when ``path`` starts as :func:`save_index` writes (a zip whose first member is
    ``__meta__.npy``), even if stale or torn: such a file may be replaced, any other is not ours."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError:
        return False
    return head[:4] == b"PK\x03\x04" and b"__meta__.npy" in head


def load_index(path: str | Path, index_cls, *, key: str | None = None, mmap: bool = True, verify: bool = False):
    """Read an index written by :func:`save_index`.

    Raises InputError naming the file when it is not an index, was written by another
    version, holds arrays other than its metadata promises, (with ``key``) was built
    for another map or configuration, or (with ``verify``) holds a member whose bytes fail its CRC.
    ``verify`` reads the whole file (0.04 s for a 60 MB index): a memory-mapped array is otherwise read only
    where a search touches it, so bytes changed on disk would go into poses unseen.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("map index file not found", file=path)
    try:
        with zipfile.ZipFile(path) as z:
            meta = _read_meta(z)
            infos = {i.filename[:-4]: i for i in z.infolist() if i.filename.endswith(".npy")}
            if meta.get("format") != _FORMAT:
                raise InputError("not a bevclassic map index", file=path, key="format")
            if meta.get("version") != INDEX_VERSION:
                raise InputError(f"map index version {meta.get('version')} (this code reads {INDEX_VERSION}): "
                                 "stale, rebuild it with `bevclassic index`", file=path, key="version")
            if key is not None and meta.get("key") != key:
                raise InputError("map index was built for another map file or retriever configuration: "
                                 "stale, rebuild it with `bevclassic index`", file=path, key="key")
            bad = z.testzip() if verify else None
            if bad is not None:
                raise InputError(f"corrupt map index: member {bad} fails its CRC check (changed on disk since "
                                 "it was written)", file=path, key=bad[:-4] if bad.endswith(".npy") else bad)
            arrays = {}
            for name, (shape, dtype) in meta["arrays"].items():
                info = infos.get(name)
                if info is None:
                    raise InputError(f"map index lacks array {name!r}", file=path, key=name)
                arrays[name] = _read_member(path, z, info, mmap=mmap)
                if list(arrays[name].shape) != list(shape) or arrays[name].dtype.str != dtype:
                    raise InputError(f"array {name!r} is {arrays[name].shape} {arrays[name].dtype}, its "
                                     f"metadata says {tuple(shape)} {dtype}: corrupt", file=path, key=name)
    except InputError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, KeyError, json.JSONDecodeError, EOFError) as e:
        raise InputError(f"corrupt map index ({type(e).__name__}: {e})", file=path) from None
    if meta["index"].get("method") != index_cls.method:
        raise InputError(f"map index was built by retriever '{meta['index'].get('method')}', "
                         f"not '{index_cls.method}'", file=path, key="method")
    try:
        return index_cls.from_arrays(meta["index"], arrays), meta
    except KeyError as e:
        raise InputError(f"map index lacks {e}: corrupt or stale, rebuild it", file=path) from None


def _read_member(path: Path, z: zipfile.ZipFile, info: zipfile.ZipInfo, *, mmap: bool) -> np.ndarray:
    """One ``.npy`` member: memory-mapped when stored uncompressed, else read."""
    if not mmap or info.compress_type != zipfile.ZIP_STORED:
        with z.open(info) as fh:
            return np.load(fh, allow_pickle=False)
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)
        if local[:4] != b"PK\x03\x04":
            raise ValueError(f"bad local header of {info.filename}")
        name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
        start = info.header_offset + 30 + name_len + extra_len
        fh.seek(start)
        version = np.lib.format.read_magic(fh)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(fh)
        offset = fh.tell()
    if offset - start + int(np.prod(shape)) * dtype.itemsize > info.file_size:
        raise ValueError(f"{info.filename} is shorter than its header says")
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", shape=tuple(shape), order="F" if fortran else "C",
                     offset=offset)


def cache_dir(dataset_root: str | Path) -> Path:
    """``$BEVCLASSIC_INDEX_CACHE`` (``~`` expanded), else ``<dataset>/.cache/index`` (also for a variable of
    only spaces, as the limits read theirs). A quoted ``"~/cache"`` made a folder named ``~`` in the working
    folder, and ``" "`` one named by a space."""
    env = os.environ.get("BEVCLASSIC_INDEX_CACHE", "").strip()
    return Path(env).expanduser() if env else Path(dataset_root) / ".cache" / "index"


def cache_file(folder: str | Path, map_rel: str, key: str) -> Path:
    return Path(folder) / f"{Path(map_rel).stem}-{key[:20]}.npz"


# --- a bounded cache folder -------------------------------------------------------------------
#: environment variable holding the cache folder's size cap in GB (10^9 bytes)
CACHE_MAX_ENV = "BEVCLASSIC_INDEX_CACHE_MAX_GB"
#: default cap: some 15 indexes of 25 km^2 cities (1.3 GB each) or a thousand 500 m crops (17 MB);
#: without a cap every change of configuration or INDEX_VERSION left its files behind for good
DEFAULT_CACHE_MAX_GB = 20.0
#: the names cache_file gives, its temp files (save_index's mkstemp) and its locks (index_lock)
_CACHE_NAME = re.compile(r".+-[0-9a-f]{20}\.npz")
_TEMP_NAME = re.compile(r"(.+-[0-9a-f]{20}\.npz)\.[^.]+\.tmp")
_LOCK_NAME = re.compile(r"(.+-[0-9a-f]{20}\.npz)\.lock")
#: a temp file untouched this long, whose index nobody holds the lock of, is a crashed save's (a
#: save writes its temp file without pause, and `bevclassic index --out FILE` saves without a lock)
_STALE_TEMP_S = 3600.0


def _cache_gb(value, where: str) -> float:
    try:
        gb = float(value)
    except (TypeError, ValueError):
        gb = float("nan")
    if not gb >= 0:  # NaN too
        raise InputError(f"the map index cache cap must be a number of GB >= 0 (0: keep only the index in use) "
                         f"or 'inf' (no cap), got {value!r}", key=where)
    return gb


_CACHE_LIMIT = Limit(CACHE_MAX_ENV, DEFAULT_CACHE_MAX_GB, _cache_gb)


def cache_max_bytes() -> float:
    """The cache cap in bytes: ``$BEVCLASSIC_INDEX_CACHE_MAX_GB`` (GB, 10^9 bytes), else
    :data:`DEFAULT_CACHE_MAX_GB`. ``inf`` is no cap (nothing is pruned); ``0`` keeps only the
    files in use (the one just saved, those being built). Anything but a number >= 0 raises
    :class:`InputError` naming the variable."""
    return _CACHE_LIMIT.get() * 1e9


def _cached_index(path: Path) -> bool:
    """Whether ``path`` is an index file of the cache: a name :func:`cache_file` gives, the head
    :func:`save_index` writes, and (when its metadata can be read) this module's format marker.
    A torn file with that name and head is ours too (the cache replaces such files anyway)."""
    if not _CACHE_NAME.fullmatch(path.name) or not path.is_file() or not is_index_file(path):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            meta = _read_meta(z)
    except (zipfile.BadZipFile, OSError, ValueError, KeyError, EOFError):
        return True
    return isinstance(meta, dict) and meta.get("format") == _FORMAT


def cache_entries(folder: str | Path) -> list[tuple[Path, int, float]]:
    """The index files of a cache folder (:func:`_cached_index`) as (path, bytes, mtime), least
    recently used first; a user's file in the folder is not listed."""
    out = []
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return []
    for name in names:
        p = Path(folder) / name
        try:
            if _cached_index(p):
                st = p.stat()
                out.append((p, st.st_size, st.st_mtime))
        except OSError:  # removed meanwhile
            continue
    return sorted(out, key=lambda e: (e[2], e[0].name))


def _open_lock(path: Path):
    """The lock file at ``path`` as a file object (:func:`bevclassic._io.open_lock`: created if missing,
    never a FIFO or anything but a regular file, which raises InputError). Write-only, created 0o666
    less the umask (as ``open(path, "a")`` gave: other users of a shared cache take the lock too), and
    through a link: the file is never written."""
    return os.fdopen(open_lock(path, what="an index file's lock", mode=0o666, read=False, through_links=True), "a")


def prune_cache(folder: str | Path, *, keep=(), max_bytes: float | None = None) -> list[Path]:
    """Remove the least recently used index files of ``folder`` until the rest hold at most
    ``max_bytes`` (default :func:`cache_max_bytes`); return the removed ones.

    Never removed: the files of ``keep`` (the one just saved), one whose build lock another
    process holds (it is being built or saved), anything that is not the cache's own
    (:func:`_cached_index`): a user's file in the folder neither goes nor counts. Also removed:
    the lock files of removed indexes, free lock files whose index is gone, and temp files of a
    crashed save (free lock, untouched for an hour). Removing a file another process has
    memory-mapped is safe on POSIX: the name goes, the pages stay valid until it unmaps them (a
    process that had only begun to load it gets an error and rebuilds, as for a stale file).
    Only ``folder`` itself is looked at, never an index named explicitly elsewhere.
    """
    import time

    folder = Path(folder)
    cap = cache_max_bytes() if max_bytes is None else float(max_bytes)
    keep = {Path(k).resolve() for k in keep}
    removed: list[Path] = []
    entries = cache_entries(folder)
    total = sum(size for _, size, _ in entries)
    for path, size, mtime in entries:  # least recently used first
        if total <= cap:
            break
        if path.resolve() in keep:
            continue
        with index_lock(path, wait=False) as lock:
            if not lock.held:
                continue
            try:
                st = path.stat()
            except FileNotFoundError:
                total -= size
                continue
            if st.st_mtime != mtime:  # loaded (touched) or rebuilt since it was listed: used
                continue
            try:
                path.unlink(missing_ok=True)
            except OSError:  # another user's file in a sticky folder, an open file on Windows: kept
                continue
            try:
                lock.remove()
            except OSError:
                pass
        removed.append(path)
        total -= size
    now = time.time()
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        p = folder / name
        lock_of, temp_of = _LOCK_NAME.fullmatch(name), _TEMP_NAME.fullmatch(name)
        try:
            if lock_of and not (folder / lock_of.group(1)).exists() and p.stat().st_size == 0:
                with index_lock(folder / lock_of.group(1), wait=False) as lock:
                    if lock.held and not (folder / lock_of.group(1)).exists():
                        lock.remove()
            elif temp_of and now - p.stat().st_mtime > _STALE_TEMP_S and (
                    p.stat().st_size == 0 or is_index_file(p)):
                with index_lock(folder / temp_of.group(1), wait=False) as lock:
                    if lock.held:
                        p.unlink(missing_ok=True)
                        removed.append(p)
                    if not (folder / temp_of.group(1)).exists():
                        lock.remove()
        except OSError:  # removed meanwhile, or unreadable: left alone
            continue
    return removed


def touch(path: str | Path) -> None:
    """Mark a cached index as used (its mtime is the LRU order of :func:`prune_cache`); nothing
    where the cache cannot be written."""
    try:
        os.utime(path)
    except OSError:
        pass


#: an index of a map that serves one sample of a dataset with several maps is kept in memory only
#: when it holds at most this much (a 500 m crop's: 17 MB; a 25 km^2 city's: 1.3 GB, which is saved)
UNSAVED_MAX_BYTES = 256 * 2 ** 20


def samples_per_map(samples) -> dict[str, int]:
    """How many of ``samples`` use each map (relative path)."""
    counts: dict[str, int] = {}
    for s in samples:
        counts[s.map] = counts.get(s.map, 0) + 1
    return counts


def one_sample_map(counts: Mapping[str, int], map_rel: str) -> bool:
    """Whether ``map_rel`` is a crop of one sample in a dataset of several maps (``counts``:
    :func:`samples_per_map`), whose small index :class:`MapIndexStore` keeps in memory, not saved;
    an unknown map (no sample list) is not."""
    return counts.get(map_rel, 2) <= 1 and len(counts) > 1


class MapIndexStore:
    """The map-level index of the most recent map (one at a time: memory stays at one map).

    ``get(dataset, map_rel, retriever)`` loads it from the cache folder, or builds it and
    saves it there (unless the dataset has a map per sample and the index is small: built in
    memory, rebuilt by a later run).
    A cached file that is stale or corrupt is rebuilt and replaced. A load touches the file
    (used: pruned last), a save prunes the folder to :func:`cache_max_bytes` (:func:`prune_cache`).
    ``last`` records what happened on the most recent call: ``"memory"``, ``"loaded"``,
    ``"built"`` (saved) or ``"built-unsaved"``; ``build_s`` the seconds spent.
    """

    def __init__(self, folder: str | Path | None = None):
        self.folder = None if folder is None else Path(folder)
        self.key: str | None = None
        self.index: Any = None
        self.last = ""
        self.build_s = 0.0
        self._counts: tuple[Any, dict[str, int]] | None = None  # (dataset, samples per map)

    def _uses(self, dataset) -> dict[str, int]:
        """:func:`samples_per_map` of ``dataset`` (counted once per dataset)."""
        if self._counts is None or self._counts[0] is not dataset:
            self._counts = (dataset, samples_per_map(getattr(dataset, "samples", ())))
        return self._counts[1]

    def get(self, dataset, map_rel: str, retriever, *, sample=None):
        import time

        t0 = time.perf_counter()
        key = index_key(dataset.path(map_rel), dataset.classes, retriever)
        if key == self.key:
            self.last, self.build_s = "memory", 0.0
            return self.index
        self.key = self.index = None  # one map at a time
        cap = cache_max_bytes()  # a bad $BEVCLASSIC_INDEX_CACHE_MAX_GB is said before a build, not after
        folder = self.folder or cache_dir(dataset.root)
        path = cache_file(folder, map_rel, key)
        index = None
        if path.is_file():
            try:
                # its bytes checked whole once (0.04 s for 60 MB, ~1 s for a 25 km2 city's): memory-mapped, a
                # member changed on disk would otherwise go into poses unseen
                index, self.last = read_index(path, retriever, key, verify=True), "loaded"
            except InputError:
                index = None  # stale or corrupt: rebuilt and replaced below
        built = None
        if index is None and one_sample_map(self._uses(dataset), map_rel):
            # a crop per sample (the nuScenes builder's default): each map is indexed once per run and
            # saved, the cache grew by one index per sample (17 MB per 500 m crop: ~100 GB for nuScenes
            # val's 6,019 samples), the disk without bound; a small index is rebuilt instead (~0.2 s).
            # A large map keeps its file also for one sample (a city's index takes minutes to build),
            # as does a dataset of one map
            built = build_index(retriever, dataset.load_map(map_rel, sample=sample))
            if built.nbytes <= UNSAVED_MAX_BYTES:
                index, self.last = built, "built-unsaved"
        if index is None:
            index, self.last = build_and_save(path, retriever, key, lambda: dataset.load_map(map_rel, sample=sample),
                                              built=built, unsaved_ok=True, verify=True,
                                              about=index_about(dataset.path(map_rel), retriever))
            if self.last == "built":
                prune_cache(folder, keep=(path,), max_bytes=cap)
        self.key, self.index = key, index
        self.build_s = time.perf_counter() - t0
        return index


def read_index(path: str | Path, retriever, key: str, *, cached: bool = True, verify: bool = False):
    """The valid index of ``retriever`` at ``path`` (:func:`load_index` with ``key`` and ``verify``: InputError
    when it is missing, stale, corrupt or not an index). A file of the cache (``cached``) is read under its
    shared lock, so that a pruner in another process does not remove it midway (once read, its arrays are
    mapped and its removal harmless), and touched (used: the last file :func:`prune_cache` removes); a file
    the user named is neither locked nor touched."""
    with index_lock(path, exclusive=False) if cached else contextlib.nullcontext():
        index, _ = load_index(path, _index_class(retriever), key=key, verify=verify)
        if cached:
            touch(path)
    return index


def build_and_save(path: str | Path, retriever, key: str, load_map, *, cached: bool = True, force: bool = False,
                   built=None, unsaved_ok: bool = False, about: dict | None = None, verify: bool = False):
    """Build the index of ``retriever`` for the map ``load_map()`` gives (or take ``built``), save it at
    ``path`` and return it read back (memory-mapped: processes that load one file share its pages) with
    what happened: ``(index, "built")``.

    A file of the cache (``cached``) is built under its exclusive lock (which a loader and a pruner
    elsewhere respect) and, unless ``force``, first loaded if valid: another process may have built it
    while this one waited (``(index, "loaded")``, touched; ``verify``: its bytes checked whole, as
    :func:`load_index` does). A file the user named is built without a lock.
    A save that fails raises its OSError, or with ``unsaved_ok`` gives ``(index, "built-unsaved")``."""
    with index_lock(Path(path)) if cached else contextlib.nullcontext():
        if cached and not force:
            try:
                index, _ = load_index(path, _index_class(retriever), key=key, verify=verify)
            except InputError:
                pass  # missing, stale or corrupt: built and replaced
            else:
                touch(path)
                return index, "loaded"
        index = built if built is not None else build_index(retriever, load_map())
        try:
            save_index(path, index, key, about=about)
        except OSError:
            if not unsaved_ok:
                raise
            return index, "built-unsaved"
        return load_index(path, _index_class(retriever), key=key)[0], "built"


class index_lock:
    """The lock beside index file ``path`` (``path.lock``): exclusive while one process builds and
    saves the index, shared while one loads it, so that :func:`prune_cache` (exclusive, without
    waiting) removes neither. ``wait=False`` takes it only if free (``held`` says whether it
    was). Held only on the file at that path: :func:`prune_cache` removes lock files while it
    holds them, so a lock taken on a file no longer there is dropped (and with ``wait`` taken
    again on the new one). Where the folder cannot be written or ``fcntl`` is missing there is no
    lock: where the folder cannot be written ``held`` is False (a build goes ahead unlocked, a pruner
    leaves the file alone), where ``fcntl`` is missing True (nothing can be locked)."""

    def __init__(self, path: Path, *, exclusive: bool = True, wait: bool = True):
        self.path = Path(str(path) + ".lock")
        self.exclusive, self.wait = exclusive, wait
        self.fh = None
        self.held = False

    def __enter__(self):
        try:
            import fcntl  # noqa: F401
        except ImportError:  # no file locks here (Windows): the caller goes ahead as if it held it
            self.held = True
            return self
        try:
            if self.wait and self.exclusive:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            while True:
                self.fh = _open_lock(self.path)
                if not take_lock(self.fh, exclusive=self.exclusive, wait=self.wait):
                    break  # without wait: another process holds it
                try:
                    if os.fstat(self.fh.fileno()).st_ino == os.stat(self.path).st_ino:
                        self.held = True
                        return self
                except FileNotFoundError:
                    pass
                if not self.wait:
                    break
                self.fh.close()
        except (OSError, InputError):  # the folder cannot be written, or a FIFO / folder named like the lock
            pass
        if self.fh is not None:
            self.fh.close()
        self.fh = None
        return self

    def remove(self) -> None:
        """Remove the lock file while holding it (a process waiting on it then takes the new one)."""
        if self.held:
            self.path.unlink(missing_ok=True)

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()  # closing releases the lock
        self.fh = None
        self.held = False


def _index_class(retriever):
    cls = getattr(retriever, "map_index_class", None)
    if cls is None:
        raise TypeError(f"{type(retriever).__name__} has no map_index_class")
    return cls
