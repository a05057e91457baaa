"""File handling written once: JSON reading with located errors, atomic rewrites,
output-path checks for the commands, and file locks: the one that keeps one writer per folder, and
the primitive the map-index cache's locks are taken with."""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import socket
import stat
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

from .errors import BevError, DatasetError, InputError

__all__ = ["load_json", "json_loads", "file_signature", "DuplicateKeyError", "duplicate_key_message", "read_jsonl",
           "MAX_LINE_BYTES", "SMALL_JSON_BYTES", "not_a_file", "atomic_writer", "atomic_write_bytes",
           "atomic_write_text", "named_os_error", "is_empty_path", "check_not_empty", "empty_path_message",
           "check_out_dir", "check_out_file", "FolderLock", "FolderLockedError", "LOCK_FILE", "LOCK_NAMES",
           "lock_holder", "open_lock", "take_lock", "is_lock_name", "render_lock_name"]


def _json_int(text: str) -> int | float:
    v = int(text)
    try:
        float(v)
    except OverflowError:  # past float range: the finite-number checks then name the key
        return -math.inf if v < 0 else math.inf
    return v


class DuplicateKeyError(json.JSONDecodeError):
    """A JSON object names one key twice. JSON readers differ on which value counts (Python's keeps the last,
    others the first or refuse), so a user's file with ``"resolution_m"`` twice is refused, not read one way.
    A JSONDecodeError, so that whoever reports malformed JSON reports this with its line and column."""

    def __init__(self, key: str, doc: str, pos: int):
        self.duplicate_key = key
        super().__init__(f"key {key!r} given twice in one object", doc, pos)


class _Duplicate(Exception):
    pass


def _unique_pairs(pairs: list) -> dict:
    d = dict(pairs)
    if len(d) != len(pairs):
        raise _Duplicate
    return d


def _locate_duplicate(text: str) -> DuplicateKeyError:
    """The error for the first object (in document order of its end) of ``text`` naming a key twice, at that
    key's second occurrence. Only for a text known to hold one: it parses again with the pure-Python scanner,
    which tells where each object starts."""
    from json import decoder, scanner

    plain = json.JSONDecoder(parse_int=_json_int)

    def parse_object(s_and_end, strict, scan_once, object_hook, object_pairs_hook, memo=None):
        pairs, end = decoder.JSONObject(s_and_end, strict, scan_once, None, list, memo)
        if len(set(k for k, _ in pairs)) == len(pairs):
            return dict(pairs), end
        s, pos = s_and_end  # pos: just after the object's "{"; walk its members to the repeated key
        ws = decoder.WHITESPACE.match
        seen = set()
        while True:
            pos = ws(s, pos).end()
            key, after = decoder.scanstring(s, pos + 1, strict)
            if key in seen:
                raise DuplicateKeyError(key, s, pos)
            seen.add(key)
            pos = ws(s, ws(s, after).end() + 1).end()  # past the ":"
            _, pos = plain.raw_decode(s, pos)
            pos = ws(s, pos).end() + 1  # past the ","

    dec = json.JSONDecoder(parse_int=_json_int)
    dec.parse_object = parse_object
    dec.scan_once = scanner.py_make_scanner(dec)
    try:
        dec.decode(text)
    except DuplicateKeyError as e:
        return e
    raise AssertionError("no repeated key found where the fast parse saw one")  # pragma: no cover


def duplicate_key_message(e: DuplicateKeyError) -> str:
    """What a reader says of ``e``, after the file, line and key."""
    return f"given twice in one object (the second at column {e.colno}): readers differ on which value counts"


def json_loads(text: str) -> Any:
    """``json.loads`` of a user's file: an integer literal past float range (``1000...0``, 400
    digits) reads as +-inf, where math.isfinite on it raised OverflowError, a traceback; an object naming a key
    twice raises :class:`DuplicateKeyError` (a JSONDecodeError) at that key's line and column. The check costs
    about a fifth of the parse (eval/results/probe26_notes.md); only a text that has a repeated key is parsed
    again, to find it."""
    try:
        return json.loads(text, parse_int=_json_int, object_pairs_hook=_unique_pairs)
    except _Duplicate:
        raise _locate_duplicate(text) from None


def not_a_file(path: str | Path, what: str = "file") -> str:
    """Why ``path``, which is no file, cannot be read as ``what``: "<what> not found", "is a folder, not a
    <what>" (a folder where dataset.json, samples.jsonl or a map goes was said to be "not found"), or, for a
    FIFO or a device there, that it is not a regular file."""
    path = Path(path)
    if path.is_dir():
        return f"is a folder, not a {what}"
    if path.exists():
        return f"is not a regular file (a FIFO or a device), not a {what}"
    return f"{what} not found"


#: the largest small JSON file (a dataset header, a map's sidecar, a settings or calibration file) read: a
#: dataset.json holding a million samples was read and parsed whole (66 MB: 362 MB RSS), its samples ignored
SMALL_JSON_BYTES = 16 * 2 ** 20


def _json_problem(e: json.JSONDecodeError) -> str:
    """What the JSON decoder found, without the place: some of its messages end in "at" ("Unterminated string
    starting at", "Invalid control character at"), which ours then said twice ("... at at column 274")."""
    return e.msg.removesuffix(" at")


def load_json(path: str | Path, *, what: str = "file", error: type[InputError] = InputError,
              max_bytes: int | None = None, too_big: str = "") -> Any:
    """Parse a JSON file; a missing file, malformed JSON or non-UTF-8 bytes raise ``error``
    naming the file (and the line for malformed JSON). ``what`` names the file in the
    not-found message ("map file", "nuScenes table" ...). A file above ``max_bytes`` is refused unread,
    ``too_big`` saying what belongs elsewhere."""
    path = Path(path)
    if not path.is_file():
        raise error(not_a_file(path, what), file=path)
    size = path.stat().st_size
    if max_bytes is not None and size > max_bytes:
        def amount(n: int) -> str:
            return f"{n / 2 ** 20:.1f} MiB" if n >= 2 ** 20 else f"{n} bytes"

        raise error(f"{amount(size)}, above the {amount(max_bytes)} such a file holds"
                    + (f" ({too_big})" if too_big else ""), file=path)
    try:
        # utf-8-sig: a byte-order mark (some Windows editors write one) is not an error
        return json_loads(path.read_text(encoding="utf-8-sig"))
    except DuplicateKeyError as e:
        raise error(duplicate_key_message(e), file=path, line=e.lineno, key=e.duplicate_key) from None
    except json.JSONDecodeError as e:
        raise error(f"malformed JSON ({_json_problem(e)} at line {e.lineno} column {e.colno})",
                    file=path, line=e.lineno) from None
    except UnicodeDecodeError as e:
        raise error(f"not a UTF-8 text file ({e.reason})", file=path) from None
    except RecursionError:
        raise error("JSON nested too deeply", file=path) from None


#: the longest line read_jsonl reads: a wrong file without newlines is not read into memory whole
MAX_LINE_BYTES = 64 * 2 ** 20


def raw_lines(path: str | Path) -> Iterator[tuple[int, bytes]]:
    """(line number, bytes) of each line of a file, read up to ``MAX_LINE_BYTES + 1`` bytes at a time: a longer
    line comes as pieces of that size (the first one longer than the cap), so memory stays bounded however long a
    line is. The one line loop of the JSON-lines readers and scans."""
    with open(path, "rb") as f:  # bytes, so that a non-UTF-8 byte is named by its own line
        yield from enumerate(iter(lambda: f.readline(MAX_LINE_BYTES + 1), b""), 1)


def read_jsonl(path: str | Path, *, error: type[InputError] = DatasetError) -> Iterator[tuple[int, Any]]:
    """Yield (line number, parsed object) for each non-blank line of a JSON-lines file (samples.jsonl,
    predictions.jsonl); a missing file, a line too long, non-UTF-8 bytes or bad JSON raise ``error`` naming the
    file and the line."""
    path = Path(path)
    if not path.is_file():
        raise error(not_a_file(path), file=path)
    for i, raw in raw_lines(path):
        if len(raw) > MAX_LINE_BYTES:
            raise error(f"line longer than {MAX_LINE_BYTES} bytes: not a JSON-lines file?", file=path, line=i)
        if i == 1 and raw.startswith(b"\xef\xbb\xbf"):  # a byte-order mark some editors write
            raw = raw[3:]
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise error(f"not UTF-8 text ({e.reason} at byte {e.start + 1})", file=path, line=i) from None
        if not text.strip():
            continue
        try:
            yield i, json_loads(text.rstrip("\r\n"))  # the newline would move errors to "column 1"
        except DuplicateKeyError as e:
            raise error(duplicate_key_message(e), file=path, line=i, key=e.duplicate_key) from None
        except json.JSONDecodeError as e:
            raise error(f"malformed JSON ({_json_problem(e)} at column {e.colno})", file=path, line=i) from None
        except RecursionError:
            raise error("JSON nested too deeply", file=path, line=i) from None


# --- atomic rewrite -----------------------------------------------------------------------
def file_signature(path: str | Path) -> tuple | None:
    """What changes when a file's bytes may have: size, modification and change times (ns), inode and device
    (``ctime`` cannot be set back by a copy that keeps the times); None when absent. The one stat key of the
    caches of a file's content (a map's index key, a dataset's decoded map, a Localizer's kept window)."""
    try:
        st = os.stat(path)  # (a str costs half what a Path does: a dataset checks its map's files per sample)
    except FileNotFoundError:
        return None
    return (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # not every platform opens folders; the replace itself is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask, read without changing it where the system says it (Linux), else by
    setting and restoring it."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def named_os_error(e: OSError, path: str | Path, hint: str = "") -> OSError:
    """``e`` naming ``path`` (a write into an open file, or a temp file, raises without the file: a full
    disk or a file-size limit said only "No space left on device" / "File too large"), ``hint`` after
    the reason."""
    return OSError(e.errno, f"{e.strerror or e}{hint}", str(path))


@contextlib.contextmanager
def atomic_writer(path: str | Path, *, sync: bool = True, hint: str = " (the file there, if any, is unchanged)"):
    """A binary handle whose bytes replace ``path`` when the ``with`` block ends without an error, so that a
    reader (or a crash) sees the old file or the new one, never a mix: a temp file of a unique name in the same
    folder, fsync, ``os.replace``, fsync the folder. The file keeps the mode of the one it replaces (else what
    ``open`` would give a new one). On an error the temp file goes and the earlier file is kept; an OSError
    (of the block's writes too: a full disk) names ``path``, ``hint`` after the reason. ``sync=False`` leaves
    out the two fsyncs (the rename alone keeps a reader from a torn file; a dataset's thousands of PNGs took
    6 ms more each)."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise named_os_error(e, path, hint) from None
    try:
        # mkstemp makes the file private (0600): metrics.json, config.json and a rewritten
        # predictions.jsonl of a shared run folder were unreadable by the team. The replaced
        # file's own mode, else what open() would give a new file (0666 less the umask), like the
        # run's other files
        try:
            mode = path.stat().st_mode & 0o777
        except OSError:
            mode = 0o666 & ~_umask()
        os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as f:
            yield f
            if sync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise named_os_error(e, path, hint) from None
        raise
    if sync:
        _fsync_dir(path.parent)


def atomic_write_bytes(path: str | Path, data: bytes, *, sync: bool = True) -> None:
    """Replace ``path`` with ``data`` atomically (:func:`atomic_writer`): an error names ``path`` (the earlier
    file is kept)."""
    with atomic_writer(path, sync=sync) as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str, *, sync: bool = True) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), sync=sync)


# --- output paths ---------------------------------------------------------------------------
def _probe_writable(folder: Path, *, option: str, target: Path) -> None:
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".bevclassic-probe-")
    except OSError as e:
        why = e.strerror or type(e).__name__
        raise InputError(f"{option} cannot be written: {why} in {folder}", file=target) from None
    os.close(fd)
    os.unlink(tmp)


def byte_windows(path: str | Path, *, chunk: int = 1 << 22, overlap: int = 4096, opener=open):
    """The bytes of the file ``path`` as successive windows of about ``chunk`` bytes, each starting
    with the last ``overlap`` bytes of the one before: a pattern up to ``overlap`` bytes long that a
    window's edge cuts is found whole in the next, while memory stays bounded by the window. ``opener``
    (``gzip.open``, ``bz2.open``) gives the bytes of a compressed file as it streams them."""
    tail = b""
    with opener(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                return
            window = tail + block
            yield window
            tail = window[-overlap:]


def nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def dangling_link(path: Path) -> str:
    """Why ``path`` cannot be created because it, or a folder on the way to it, is a symlink to
    nothing ("" when none is): ``mkdir`` then fails with a bare "File exists"."""
    p = Path(path).absolute()
    for a in (p, *p.parents):
        if a.is_symlink() and not a.exists():
            return f"{a} is a symlink to {os.readlink(a)}, which does not exist (create it, or remove the link)"
    return ""


def empty_path_message(what: str) -> str:
    return f"{what}: an empty path (an unset variable in a script?)"


def is_empty_path(path) -> bool:
    """A path given as an empty (or blank) string: ``Path("")`` is the working folder."""
    return isinstance(path, str) and not path.strip()


def check_not_empty(path: str | Path, what: str) -> None:
    """Refuse a path given as an empty (or blank) string: ``Path("")`` is the working folder, so a script's
    unset variable wrote a run there, or read it as a dataset."""
    if is_empty_path(path):
        raise InputError(empty_path_message(what))


def check_out_dir(path: str | Path, *, option: str = "--out") -> Path:
    """Check, before any work, that ``path`` can be a writable output folder: an existing
    folder we can create files in, or a path whose nearest existing parent is one.
    Raises :class:`InputError` naming the path (nothing is created)."""
    check_not_empty(path, option)
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} must be a folder, but this is a file", file=path)
    _check_creatable(path, option=option, target=path)
    return path


def _check_creatable(where: Path, *, option: str, target: Path) -> None:
    """That the folder ``where`` exists and can be written in, or can be created in a writable one:
    no dangling symlink on the way, its nearest existing parent a folder. Raises :class:`InputError`
    naming ``target`` (the output path ``option`` gave)."""
    dangling = dangling_link(where)
    if dangling:  # mkdir would say only "File exists: PATH", after the work before it
        raise InputError(f"{option} cannot be created: {dangling}", file=target)
    base = nearest_existing(where)
    if not base.is_dir():
        raise InputError(f"{option} cannot be created: {base} is a file, not a folder", file=target)
    _probe_writable(base, option=option, target=target)


def listing(names: Sequence[str], most: int = 5) -> str:
    """The first ``most`` of ``names`` for a message ("a, b, c ..."): what a refused folder holds."""
    return ", ".join(names[:most]) + (" ..." if len(names) > most else "")


#: the lock of a command's own output folder (localize's bundle, bev's), by marker: held while it writes
OWN_FOLDER_LOCKS = {"bundle.json": ".localize.lock", "bev.json": ".bev.lock"}


def entries_besides_locks(folder: Path) -> list[str]:
    """The names in ``folder`` besides the commands' lock files (:func:`is_lock_name`): an empty lock is
    left by every run of a locking command, even one stopped before it wrote anything."""
    return sorted(p.name for p in folder.iterdir() if not is_lock_name(p.name))


#: :func:`render_lock_name` of any ``NAME.png`` (the suffix in any case, as map render takes it)
_RENDER_LOCK = re.compile(r"\..+\.png\.lock", re.IGNORECASE)


def render_lock_name(png_name: str) -> str:
    """The lock beside a ``map render`` output ``NAME.png`` (one per output file: two renders into one folder
    are two outputs)."""
    return f".{png_name}.lock"


def is_lock_name(name: str) -> bool:
    """Whether ``name`` is one of the commands' lock files: :data:`LOCK_NAMES`, or a render's
    (:func:`render_lock_name`)."""
    return name in LOCK_NAMES or _RENDER_LOCK.fullmatch(name) is not None


def check_own_folder(path: str | Path, marker: str, what: str) -> None:
    """Refuse an existing, non-empty folder without ``marker`` (the file a command writes
    last): the command's files would overwrite someone's (composite.png, bev.png, ...) or
    mix into another command's folder. Raises :class:`InputError` naming the folder."""
    path = Path(path)
    if not path.is_dir() or (path / marker).is_file():
        return
    entries = entries_besides_locks(path)
    if entries:
        # a folder or FIFO of the marker's name was "no bundle.json; it holds bundle.json"
        no = f"{marker} is not a file" if (path / marker).exists() else f"no {marker}"
        raise InputError(f"folder is not empty and is not a {what} ({no}; it holds {listing(entries)}); "
                         "use a new or empty folder", file=path)


def check_own_file(path: str | Path, looks_ours, what: str, *, option: str = "--out") -> None:
    """Refuse to replace an existing, non-empty file that ``looks_ours(path)`` does not recognise
    as one this command wrote (``what``: "a table eval-compare wrote"): an ``--out`` that names a
    run's predictions.jsonl or a dataset's samples.jsonl must not be written over. An empty file
    is replaced (nothing is lost). Raises :class:`InputError` naming the file."""
    path = Path(path)
    try:
        ours = not path.is_file() or path.stat().st_size == 0 or looks_ours(path)
    except (OSError, ValueError, RecursionError):  # unreadable, not text, nested past the parser's depth
        ours = False
    if not ours:
        raise InputError(f"exists and is not {what}: not overwritten; pick another {option}", file=path)


def listed_files(folder: str | Path, marker: str) -> set[str]:
    """The file names that ``folder/marker`` (the JSON record a command wrote there last) lists
    under ``"files"`` (a list or the values of a mapping): the files its earlier run wrote. Plain
    names only; nothing when the record is missing or unreadable."""
    try:
        files = json.loads((Path(folder) / marker).read_text(encoding="utf-8")).get("files")
    except (OSError, ValueError, AttributeError, RecursionError):
        return set()
    names = files.values() if isinstance(files, dict) else files if isinstance(files, list) else ()
    return {v for v in names if isinstance(v, str) and v and v != marker and "/" not in v and "\\" not in v
            and not v.startswith(".")}


def mark_incomplete(folder: str | Path, marker: str, files, **record) -> None:
    """Replace ``folder/marker`` by ``{**record, "complete": false, "files": [...]}`` before a command
    rewrites its files there (and again, with what it wrote, when it stops halfway): a ``localize`` /
    ``bev`` stopped mid-way left the earlier run's marker (another sample's pose, error, ACCEPT) beside
    this run's pictures, and a first run stopped so left a folder the next run refused as not its own.
    ``files`` (what the earlier run listed and this one may write) are removed as stale by the next run."""
    names = sorted({f for f in files if isinstance(f, str)})
    atomic_write_text(Path(folder) / marker, json.dumps({**record, "complete": False, "files": names},
                                                        indent=2) + "\n")


@contextlib.contextmanager
def writing_own_folder(folder: str | Path, marker: str, earlier: set[str], likely, files, **record):
    """Around the writes of a command's files into its own folder: ``marker`` says "incomplete"
    (:func:`mark_incomplete`) until the block writes the finished one; when the block raises (Ctrl-C,
    SIGTERM, a full disk) it lists also what was written (``files``: the caller's list, or mapping of
    names, filled as it goes), so that the next run removes them if it does not write them again."""
    mark_incomplete(folder, marker, set(earlier) | set(likely), **record)
    try:
        yield
    except BaseException:
        written = files.values() if isinstance(files, dict) else files
        try:
            mark_incomplete(folder, marker, set(earlier) | set(likely) | set(written), **record)
        except OSError:  # a full disk: the first marker stays, the original error is the one to see
            pass
        raise


@contextlib.contextmanager
def own_folder_lock(folder: Path, marker: str, what: str):
    """Hold the command's lock on its own output ``folder`` (created; :data:`OWN_FOLDER_LOCKS` by
    ``marker``) and yield the earlier run's files (:func:`listed_files`): the folder is checked again
    (:func:`check_own_folder`) and the list read only under the lock, so that a second run is refused
    before its work and never removes what the first writes. The caller checks the folder once before
    (no lock file is made in someone else's folder)."""
    folder.mkdir(parents=True, exist_ok=True)
    with FolderLock(folder, name=OWN_FOLDER_LOCKS[marker]):
        check_own_folder(folder, marker, what)
        yield listed_files(folder, marker)


def remove_stale(folder: str | Path, earlier: set[str], now) -> None:
    """Remove the files an earlier run of a command listed (:func:`listed_files`) that this run did
    not write: a picture of another sample must not pass for this one's."""
    for name in set(earlier) - set(now):
        (Path(folder) / name).unlink(missing_ok=True)


def first_spellings(paths: Sequence[str | Path]) -> list[int]:
    """For each of ``paths``, the index of the first one naming the same file or folder (by realpath):
    one folder given twice under another spelling (r and r/, ./r, its absolute path, a link to it)."""
    first: dict[str, int] = {}
    return [first.setdefault(os.path.realpath(p), i) for i, p in enumerate(paths)]


def check_out_file(path: str | Path, *, option: str = "--out") -> Path:
    """Check, before any work, that ``path`` can be written as a file: not a folder, and its
    folder (or the nearest existing parent of it) writable. Raises :class:`InputError`."""
    check_not_empty(path, option)
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{option} must be a file path, but this is a folder", file=path)
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"{option} cannot be written: permission denied", file=path)
    _check_creatable(path.parent, option=option, target=path)
    return path


# --- file locks: one writer per folder, and the index cache's locks (mapindex.index_lock) ----------
LOCK_FILE = "run.lock"
#: a dataset's, while a :class:`~bevclassic.dataset.DatasetWriter` writes it; a demo's --out, while it runs
WRITE_LOCK, DEMO_LOCK = ".write.lock", ".demo.lock"
#: every lock file a command holds on its folder while it runs (an empty file after), and whose it is:
#: the one list the emptiness checks ignore (a folder holding only a stopped run's lock is empty)
LOCK_NAMES = {LOCK_FILE: "a run folder's lock", WRITE_LOCK: "a dataset's write lock",
              DEMO_LOCK: "a demo folder's lock", OWN_FOLDER_LOCKS["bundle.json"]: "a localize bundle's lock",
              OWN_FOLDER_LOCKS["bev.json"]: "a bev folder's lock"}


class FolderLockedError(BevError):
    """Another live process holds the folder's lock; ``holder`` is what it wrote there."""

    def __init__(self, message: str, holder: dict):
        super().__init__(message)
        self.holder = holder


def _describe(holder: dict) -> str:
    if not holder:
        return "a process that did not record itself"
    started = holder.get("started")
    when = (time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(started))
            if isinstance(started, (int, float)) else "?")
    return (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, started {when}: "
            f"{holder.get('command', '?')}")


def _command_line() -> str:
    try:  # the full command (sys.argv of `python -c` is just "-c")
        with open("/proc/self/cmdline", "rb") as f:
            parts = [a.decode("utf-8", "replace") for a in f.read().split(b"\0") if a]
        if parts:
            return " ".join(parts)[:2000]
    except OSError:
        pass
    return " ".join([sys.executable] + sys.argv)[:2000]


def open_lock(path: str | Path, *, what: str, mode: int = 0o644, read: bool = True,
              through_links: bool = False) -> int:
    """A file descriptor on the lock file ``path``, created (``mode`` less the umask) if missing, for
    :func:`take_lock`. Opened without blocking and only as a regular file: a FIFO named like a lock made
    ``open`` wait for a reader forever (``index --prune`` hung). ``read``: opened for reading too (a lock
    that records its holder), else write-only. Never through a symbolic link unless ``through_links``
    (a lock file that is written and emptied, linked to a user's file, emptied that file).

    Raises :class:`InputError` naming the file for a link or for anything but a regular file there
    (``what`` says whose lock it is: "a run folder's lock"), OSError when it cannot be opened."""
    path = Path(path)
    flags = ((os.O_RDWR if read else os.O_WRONLY | os.O_APPEND) | os.O_CREAT | getattr(os, "O_NONBLOCK", 0)
             | (0 if through_links else getattr(os, "O_NOFOLLOW", 0)))
    try:
        fd = os.open(path, flags, mode)
    except OSError:
        if not through_links and path.is_symlink():
            raise _not_plain(path, what, "link") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise _not_plain(path, what, "irregular")
    return fd


def _not_plain(path: Path, what: str, kind: str) -> InputError:
    """The refusal of a lock path that holds no plain file (``kind``: "link", "folder" or "irregular")."""
    if kind == "link":
        return InputError(f"is a symbolic link (to {os.readlink(path)}); {what} is a plain file: remove the link",
                          file=path)
    there = "a folder" if kind == "folder" else "not a regular file (a FIFO or a device)"
    return InputError(f"is {there}; {what} is a plain file: remove it", file=path)


def take_lock(fd, *, exclusive: bool = True, wait: bool = False) -> bool:
    """``flock`` the open lock file ``fd`` (a descriptor or a file object): True once taken, False when
    another open file holds it (only without ``wait``). The kernel drops a flock when the process holding
    it dies, however it dies: a lock that can be taken belongs to no live process."""
    import fcntl

    try:
        fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        return False
    return True


def lock_holder(path: str | Path) -> dict | None:
    """What the holder of the :class:`FolderLock` file ``path`` recorded (``{}`` if nothing), or None when
    no process holds it (or there is no such file). Read-only: opened for reading and probed with a
    shared lock taken without waiting, so that a reader never writes into the folder it reads (nor needs
    the right to) and a writer starting meanwhile is not refused in the reader's name.

    Raises :class:`InputError` naming the file for a link, a folder or anything but a regular file there."""
    path = Path(path)
    what = LOCK_NAMES.get(path.name, "a folder's lock")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        return None
    except OSError:
        if path.is_symlink():
            raise _not_plain(path, what, "link") from None
        raise
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise _not_plain(path, what, "folder" if stat.S_ISDIR(mode) else "irregular")
        if take_lock(fd, exclusive=False):
            return None
        return _read_holder(fd)
    finally:
        os.close(fd)  # closing drops the shared lock


def _read_holder(fd: int) -> dict:
    try:
        raw = os.pread(fd, 65536, 0)
        d = json.loads(raw.decode("utf-8")) if raw.strip() else {}
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


class FolderLock:
    """An exclusive ``fcntl.flock`` on ``FOLDER/NAME`` (one of :data:`LOCK_NAMES`: a run folder's
    ``run.lock``, a dataset's ``.write.lock`` ...), held while the object is open.

    The lock file records the holder (pid, host, start time, command). The kernel drops a
    flock when its process dies, however it dies, so a lock file whose lock can be taken
    belongs to a process that is gone: it is taken over and :attr:`took_over` says whose
    it was (of a process on another host only that its lock was free: whether flock reaches
    across hosts depends on the file system). The file is emptied, not deleted, on release (deleting would let two late
    arrivals lock two different files).

    Use as a context manager or call :meth:`release` (an object collected unreleased releases it:
    an unclosed :class:`~bevclassic.dataset.DatasetWriter` kept its folder locked until the process
    exited). Raises :class:`FolderLockedError` at once (no waiting) when a live process holds it.
    """

    def __init__(self, folder: str | Path, *, name: str = LOCK_FILE):
        import fcntl  # noqa: F401  (before the file is made: where there is no flock there is no lock)

        self.path = Path(folder) / name
        self.took_over: dict | None = None
        self._fd: int | None = None
        self._pid = os.getpid()
        self._fd = open_lock(self.path, what=LOCK_NAMES.get(name, "a folder's lock"))
        try:
            taken = take_lock(self._fd)
        except BaseException:
            os.close(self._fd)
            self._fd = None
            raise
        if not taken:
            holder = self._read()
            os.close(self._fd)
            self._fd = None
            raise FolderLockedError(self.busy_message(self.path.parent, holder), holder)
        old = self._read()
        if old:
            self.took_over = old
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": round(time.time(), 3),
              "command": _command_line()}
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, (json.dumps(me) + "\n").encode("utf-8"), 0)
        os.fsync(self._fd)

    @staticmethod
    def busy_message(folder: Path, holder: dict) -> str:
        return f"{folder} is in use by another run ({_describe(holder)}); wait for it to finish or use another folder"

    def _read(self) -> dict:
        return _read_holder(self._fd)

    @property
    def took_over_text(self) -> str | None:
        """One line about the stale lock taken over, or None."""
        if self.took_over is None:
            return None
        host = self.took_over.get("host")
        if host is not None and host != socket.gethostname():
            # flock across hosts works only where the file system shares locks (NFSv4 does, some
            # others do not): a free lock proves nothing about a process on another machine
            return (f"took over the lock of {_describe(self.took_over)}: it was free, but a process on "
                    f"another host cannot be checked from here; if that run is still going, stop one of them")
        return f"took over the stale lock of {_describe(self.took_over)} (that process is gone)"

    def check(self) -> None:
        """Raise :class:`FolderLockedError` when the lock file is no longer the one this lock holds: removed
        or replaced while the run went on (``rm run.lock``, as other tools' stale locks are cleared). A second
        run then locked a new file, both wrote into the folder, and every later read of its predictions failed
        on the ids written twice."""
        if self._fd is None:
            return
        mine = os.fstat(self._fd)
        try:
            there = os.stat(self.path)
        except FileNotFoundError:
            there = None
        if there is not None and (there.st_ino, there.st_dev) == (mine.st_ino, mine.st_dev):
            return
        holder = lock_holder(self.path) if there is not None else None
        now = f"; {_describe(holder)} holds the new one" if holder else ""
        raise FolderLockedError(f"{self.path} was removed or replaced while this run held it{now}: stopped so that "
                                f"two runs do not write into one folder (finished work is kept; a lock file needs no "
                                f"removing: the next run takes over the lock of a command that stopped)",
                                holder or {})

    def release(self) -> None:
        if self._fd is None:
            return
        import fcntl

        try:
            os.ftruncate(self._fd, 0)
        except OSError:
            pass
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __del__(self) -> None:
        if self._fd is None:
            return
        try:
            if os.getpid() == self._pid:
                self.release()
            else:  # a forked child's copy: unlocking (or emptying) the shared file would free its parent's lock
                os.close(self._fd)
        except Exception:  # at interpreter exit (modules gone): closing the descriptor drops the flock anyway
            pass

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
