"""The map-index cache folder stays bounded: least recently used index files go beyond
$BEVCLASSIC_INDEX_CACHE_MAX_GB, while the file just saved, one being built, a user's file and
an explicitly named index stay."""
from __future__ import annotations

import os
from pathlib import Path
import time

import numpy as np
import pytest

from bevclassic import mapindex as MI
from bevclassic.cli import main
from bevclassic.dataset import Dataset, DatasetWriter, Sample
from bevclassic.errors import InputError
from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.raster import render_query
from bevclassic.retrieval.pyramid import PyramidRetriever

from test_retrieval import toy_town


@pytest.fixture(scope="module")
def town():
    return toy_town(seed=5, size_m=200.0)


@pytest.fixture(scope="module")
def index(town):
    return PyramidRetriever().prepare_map(town)


def _fill(folder, index, n, *, t0=1.0e9):
    """``n`` real index files under cache names, the i-th last used at ``t0 + 100 i``."""
    files = []
    for i in range(n):
        key = f"{i:x}" * 64
        path = MI.save_index(MI.cache_file(folder, f"maps/town{i}.png", key), index, key[:64])
        os.utime(path, (t0 + 100 * i, t0 + 100 * i))
        files.append(path)
    return files


def _dataset(root, town):
    with DatasetWriter(root, classes=town.classes, grid_cells=4) as w:
        rel = w.add_map("town", town)
        pose = Pose2D(101.0, 98.0, 0.7)
        qrel, _ = w.write_query("q0", render_query(town, pose, EgoFrame((120, 120), 0.5)))
        w.add_sample(Sample(id="q0", map=rel, window=(40.0, 40.0, 160.0, 160.0), pose=pose, query=qrel))
    return Dataset(root)


def test_prune_removes_the_least_recently_used_and_keeps_the_saved_and_foreign_files(tmp_path, index):
    folder = tmp_path / "cache"
    files = _fill(folder, index, 4)
    size = files[0].stat().st_size
    assert all(f.stat().st_size == size for f in files)
    # a user's files in the folder, older than every index: an .npz whose name looks like ours but
    # is not an index, a real index saved under a name of the user's choosing, a text file
    foreign = [folder / "notes-0123456789abcdef0123.npz", folder / "mine.npz", folder / "readme.txt"]
    np.savez(foreign[0], a=np.zeros(size // 8))
    MI.save_index(foreign[1], index, "k" * 64)
    foreign[2].write_text("mine")
    for f in foreign:
        os.utime(f, (1.0, 1.0))
    # the oldest index is the one just saved (kept); the cap holds 2.5 files: the two oldest others go
    removed = MI.prune_cache(folder, keep=(files[0],), max_bytes=2.5 * size)
    assert removed == [files[1], files[2]]
    assert [f.exists() for f in files] == [True, False, False, True]
    assert all(f.exists() for f in foreign)
    assert not list(folder.glob("*.lock"))  # the removed files' locks went with them
    assert [e[0] for e in MI.cache_entries(folder)] == [files[0], files[3]]  # LRU order, ours only
    # under the cap: nothing more goes
    assert MI.prune_cache(folder, max_bytes=2.5 * size) == []
    # inf: no cap
    assert MI.prune_cache(folder, max_bytes=float("inf")) == []
    assert files[0].exists() and files[3].exists()


def test_a_file_being_built_is_not_removed(tmp_path, index):
    folder = tmp_path / "cache"
    files = _fill(folder, index, 3)
    with MI.index_lock(files[0]):  # another builder holds the oldest file's lock
        removed = MI.prune_cache(folder, max_bytes=0)
    assert removed == [files[1], files[2]]
    assert files[0].exists()


def test_stale_locks_and_crashed_saves_go_but_not_a_users_files(tmp_path, index):
    folder = tmp_path / "cache"
    (keep,) = _fill(folder, index, 1, t0=time.time())
    orphan = folder / "gone-0123456789abcdef0123.npz.lock"  # its index was removed by hand
    orphan.touch()
    users_lock = folder / "gone-0123456789abcdef0124.npz.lock"
    users_lock.write_text("pid 12")  # a lock we never write (ours are empty): left alone
    other_lock = folder / "run.lock"
    other_lock.touch()
    head = keep.read_bytes()[:4096]  # how a crashed save's temp file starts
    crashed = folder / f"{keep.name}.a1b2c3.tmp"
    crashed.write_bytes(head)
    old = time.time() - 2 * MI._STALE_TEMP_S
    os.utime(crashed, (old, old))
    writing = folder / f"{keep.name}.d4e5f6.tmp"  # a save still writing (recently touched)
    writing.write_bytes(head)
    users_tmp = folder / f"{keep.name}.g7h8i9.tmp"  # the name, not our bytes
    users_tmp.write_text("draft")
    os.utime(users_tmp, (old, old))
    removed = MI.prune_cache(folder, max_bytes=1e12)
    assert removed == [crashed]
    assert not orphan.exists() and not crashed.exists()
    assert users_lock.exists() and other_lock.exists() and writing.exists() and users_tmp.exists()
    assert keep.exists()


def test_cap_from_the_environment(monkeypatch):
    monkeypatch.delenv(MI.CACHE_MAX_ENV, raising=False)
    assert MI.cache_max_bytes() == MI.DEFAULT_CACHE_MAX_GB * 1e9
    for value, want in (("", MI.DEFAULT_CACHE_MAX_GB * 1e9), ("0", 0.0), ("1.5", 1.5e9), ("inf", float("inf"))):
        monkeypatch.setenv(MI.CACHE_MAX_ENV, value)
        assert MI.cache_max_bytes() == want
    for bad in ("abc", "-1", "nan", "5GB"):
        monkeypatch.setenv(MI.CACHE_MAX_ENV, bad)
        with pytest.raises(InputError, match=f"key '{MI.CACHE_MAX_ENV}'.*number of GB >= 0.*{bad!r}"):
            MI.cache_max_bytes()


def test_store_prunes_after_saving_and_a_loaded_file_survives(tmp_path, town, monkeypatch):
    ds = _dataset(tmp_path / "ds", town)
    folder = tmp_path / "cache"
    configs = [PyramidRetriever(PyramidRetriever.Config(final_search_m=m)) for m in (2.0, 3.0, 4.0)]
    paths = []
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "inf")
    for r in configs[:2]:
        store = MI.MapIndexStore(folder)
        store.get(ds, "maps/town.png", r)
        assert store.last == "built"
        paths.append(MI.cache_file(folder, "maps/town.png", store.key))
    now = time.time()
    os.utime(paths[0], (now - 1000, now - 1000))  # A used long ago, B more recently
    os.utime(paths[1], (now - 500, now - 500))
    size = max(p.stat().st_size for p in paths)
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "abc")  # said before anything is built or loaded
    with pytest.raises(InputError, match=MI.CACHE_MAX_ENV):
        MI.MapIndexStore(folder).get(ds, "maps/town.png", configs[2])
    assert len(list(folder.glob("*.npz"))) == 2
    monkeypatch.setenv(MI.CACHE_MAX_ENV, str(2.5 * size / 1e9))
    store = MI.MapIndexStore(folder)
    store.get(ds, "maps/town.png", configs[0])  # A is loaded: used now
    assert store.last == "loaded" and paths[0].stat().st_mtime > now - 10
    store.get(ds, "maps/town.png", configs[2])  # C is built and saved: above the cap, B goes
    assert store.last == "built"
    paths.append(MI.cache_file(folder, "maps/town.png", store.key))
    assert [p.exists() for p in paths] == [True, False, True]
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "0")  # 0: only the index just saved stays
    store.get(ds, "maps/town.png", configs[1])
    assert store.last == "built" and [p.exists() for p in paths] == [False, True, False]


def test_cli_prunes_the_cache_folder_never_a_named_file(tmp_path, town, index, monkeypatch, capsys):
    ds = _dataset(tmp_path / "ds", town)
    cache = tmp_path / "cache"
    old = _fill(cache, index, 2)
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "0")
    # one map to a file of the user's choosing, beside cache files: nothing is pruned
    named = cache / "town-mine.npz"
    assert main(["index", str(ds.path("maps/town.png")), "--out", str(named)]) == 0
    assert named.exists() and all(p.exists() for p in old)
    # a dataset into the cache folder: the index built is kept, older ones go, the named file stays
    assert main(["index", str(ds.root), "--out", str(cache)]) == 0
    err = capsys.readouterr().err
    assert all(f"pruned {p.name}" in err for p in old) and not any(p.exists() for p in old)
    built = [e[0] for e in MI.cache_entries(cache)]
    assert len(built) == 1 and built[0].name.startswith("town-") and named.exists()
    # --prune builds nothing, prunes to the cap and lists what is left
    again = _fill(cache, index, 1, t0=time.time() - 100)
    cap = built[0].stat().st_size + again[0].stat().st_size / 2
    monkeypatch.setenv(MI.CACHE_MAX_ENV, str(cap / 1e9))
    assert main(["index", str(cache), "--prune"]) == 0
    out = capsys.readouterr().out
    assert f"removed {again[0].name}" in out and built[0].name in out and "1 index file(s)" in out
    assert built[0].exists() and not again[0].exists() and named.exists()
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "-3")
    assert main(["index", str(ds.root), "--out", str(cache)]) == 1
    assert MI.CACHE_MAX_ENV in capsys.readouterr().err


def test_a_builder_waiting_on_a_removed_lock_file_locks_the_new_one(tmp_path):
    """prune_cache removes a lock file while holding it: a builder that was waiting on that file
    must not build under a lock nobody else can see."""
    import threading

    path = tmp_path / "town-0123456789abcdef0123.npz"
    got = {}
    pruner = MI.index_lock(path, wait=False).__enter__()
    assert pruner.held

    def build():
        with MI.index_lock(path) as lock:
            got["ino"] = os.fstat(lock.fh.fileno()).st_ino
            got["path_ino"] = os.stat(lock.path).st_ino

    t = threading.Thread(target=build)
    t.start()
    time.sleep(0.2)  # the builder waits on the lock file the pruner holds
    assert "ino" not in got
    pruner.remove()
    pruner.__exit__(None, None, None)
    t.join(5)
    assert got["ino"] == got["path_ino"]


@pytest.mark.parametrize("var", [MI.CACHE_MAX_ENV, "BEVCLASSIC_MAX_POINTS"])
def test_eval_says_a_bad_limit_once_before_it_starts(tmp_path, town, monkeypatch, capsys, var):
    """Raised inside each sample's localization, a bad value was every sample's error."""
    ds = _dataset(tmp_path / "ds", town)
    monkeypatch.setenv(var, "-3")
    assert main(["eval", str(ds.root), "--out", str(tmp_path / "run"), "-q"]) == 2
    err = capsys.readouterr().err
    assert f"bevclassic eval: error: key '{var}'" in err and "'-3'" in err, err
    assert not (tmp_path / "run" / "predictions.jsonl").exists()


def test_a_file_being_loaded_is_not_removed(tmp_path, index):
    """MapIndexStore reads a cached file under the shared lock: a pruner elsewhere skips it (the
    load reopens and maps the file by name; removed midway, it was rebuilt: minutes for a city)."""
    folder = tmp_path / "cache"
    files = _fill(folder, index, 3)
    with MI.index_lock(files[0], exclusive=False) as reader:
        assert reader.held
        assert MI.prune_cache(folder, max_bytes=0) == [files[1], files[2]]
    assert files[0].exists()
    assert MI.prune_cache(folder, max_bytes=0) == [files[0]]  # once read, it may go


def test_the_store_loads_a_cached_index_under_the_shared_lock(tmp_path, town, monkeypatch):
    ds = _dataset(tmp_path / "ds", town)
    folder = tmp_path / "cache"
    r = PyramidRetriever()
    MI.MapIndexStore(folder).get(ds, "maps/town.png", r)  # built and saved
    (path,) = [e[0] for e in MI.cache_entries(folder)]
    loaded = MI.load_index
    pruned = []

    def load_while_another_process_prunes(*a, **k):
        pruned.extend(MI.prune_cache(folder, max_bytes=0))  # a pruner elsewhere, mid-load
        return loaded(*a, **k)

    monkeypatch.setattr(MI, "load_index", load_while_another_process_prunes)
    store = MI.MapIndexStore(folder)
    store.get(ds, "maps/town.png", r)
    assert store.last == "loaded" and pruned == [] and path.exists()


def test_a_lock_taken_on_a_lock_file_removed_meanwhile_is_not_held(tmp_path, monkeypatch):
    """Between opening a lock file and locking it, another pruner may remove that file (and a
    builder create a new one): a lock on the old file locks nothing anyone else sees."""
    path = tmp_path / "town-0123456789abcdef0123.npz"
    lock_file = tmp_path / (path.name + ".lock")
    lock_file.touch()
    opened = MI._open_lock
    calls = []

    def open_then_replaced(p):
        fh = opened(p)
        if not calls:  # the first open only: the file is replaced right after it
            lock_file.unlink()
            lock_file.touch()
        calls.append(p)
        return fh

    monkeypatch.setattr(MI, "_open_lock", open_then_replaced)
    with MI.index_lock(path, wait=False) as pruner:
        assert not pruner.held and pruner.fh is None
    calls.clear()
    with MI.index_lock(path) as builder:  # waiting: it takes the file now at the path
        assert builder.held and len(calls) == 2
        assert os.fstat(builder.fh.fileno()).st_ino == os.stat(lock_file).st_ino
        with MI.index_lock(path, wait=False) as other:
            assert not other.held  # and it excludes the others


def test_a_file_used_after_the_pruner_listed_it_is_kept(tmp_path, index, monkeypatch):
    folder = tmp_path / "cache"
    files = _fill(folder, index, 2)
    listed = MI.cache_entries(folder)
    MI.touch(files[0])  # loaded by another process after the listing
    monkeypatch.setattr(MI, "cache_entries", lambda f: listed)
    assert MI.prune_cache(folder, max_bytes=0) == [files[1]]
    assert files[0].exists()


def test_cli_index_loads_what_another_process_built_while_it_waited(tmp_path, town, monkeypatch, capsys):
    ds = _dataset(tmp_path / "ds", town)
    cache = tmp_path / "cache"
    real_lock = MI.index_lock
    built = []

    class other_process_builds_first(real_lock):
        def __enter__(self):
            out = Path(str(self.path)[:-len(".lock")])
            r = PyramidRetriever()
            key = MI.index_key(ds.path("maps/town.png"), ds.classes, r)
            MI.save_index(out, r.prepare_map(town), key)
            return super().__enter__()

    monkeypatch.setattr(MI, "index_lock", other_process_builds_first)
    monkeypatch.setattr(MI, "build_index", lambda *a, **k: built.append(1) or pytest.fail("built twice"))
    assert main(["index", str(ds.root), "--out", str(cache)]) == 0
    assert "built meanwhile by another process" in capsys.readouterr().out and not built
