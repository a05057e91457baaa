"""Guarantees of the two locks (a run folder's run.lock, an index file's .lock) and of the load-or-build
of a map index (MapIndexStore.get, `bevclassic index`) that no test held before they were folded into
one lock primitive and one load-or-build path: written against the code before the fold, unchanged after."""
from __future__ import annotations

import json
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bevclassic import mapindex as MI
from bevclassic._io import FolderLock, FolderLockedError
from bevclassic.cli import main
from bevclassic.dataset import DatasetWriter, Sample
from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.raster import render_query
from bevclassic.retrieval.pyramid import PyramidRetriever

from test_index_cache import _dataset
from test_retrieval import toy_town

fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")


def _env():
    return {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}


def _python(code: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """``code`` run in another interpreter: a lock that hangs there fails the test, not the suite."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=_env())


def _holder(code: str) -> subprocess.Popen:
    """Another process that runs ``code`` (which takes a lock and prints one line), then sleeps."""
    p = subprocess.Popen([sys.executable, "-c", code + "\nimport time; time.sleep(60)"], env=_env(),
                         stdout=subprocess.PIPE, text=True)
    return p


def _stop(p: subprocess.Popen, sig=signal.SIGKILL) -> None:
    p.send_signal(sig)
    p.wait(10)
    p.stdout.close()


# --- a run folder's lock ---------------------------------------------------------------------------
@fifo
def test_a_fifo_at_a_run_lock_is_refused_at_once(tmp_path):
    os.mkfifo(tmp_path / "run.lock")
    r = _python("from bevclassic._io import FolderLock\n"
                "from bevclassic.errors import InputError\n"
                f"try:\n    FolderLock({str(tmp_path)!r})\n"
                "except InputError as e:\n    print(e)\n")
    assert r.returncode == 0, r.stderr
    assert "run.lock: is not a regular file (a FIFO or a device); a run folder's lock is a plain file: remove it" \
        in r.stdout, r.stdout
    assert stat.S_ISFIFO(os.lstat(tmp_path / "run.lock").st_mode)  # left alone


def test_a_folder_at_a_run_lock_raises_an_os_error_naming_it(tmp_path):
    (tmp_path / "run.lock").mkdir()
    with pytest.raises(OSError) as e:
        FolderLock(tmp_path)
    assert e.value.filename == str(tmp_path / "run.lock")


def test_a_run_lock_held_by_another_process_names_it_and_is_taken_over_once_it_is_killed(tmp_path):
    holder = _holder(f"from bevclassic._io import FolderLock; l = FolderLock({str(tmp_path)!r}); print('locked', flush=True)")
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(FolderLockedError) as e:
            FolderLock(tmp_path)
        assert e.value.holder["pid"] == holder.pid and e.value.holder["host"] == socket.gethostname()
        msg = str(e.value)
        assert msg.startswith(f"{tmp_path} is in use by another run (pid {holder.pid} on {socket.gethostname()}, "
                              "started "), msg
        assert msg.endswith("; wait for it to finish or use another folder") and "FolderLock" in msg
    finally:
        _stop(holder)  # SIGKILL: the holder is left in the file, the kernel drops the flock
    with FolderLock(tmp_path) as lock:
        assert lock.took_over["pid"] == holder.pid
        assert lock.took_over_text.startswith(f"took over the stale lock of pid {holder.pid} on ")
        mine = json.loads((tmp_path / "run.lock").read_text())
        assert set(mine) == {"pid", "host", "started", "command"}
        assert mine["pid"] == os.getpid() and mine["host"] == socket.gethostname()
        assert abs(mine["started"] - time.time()) < 60 and isinstance(mine["command"], str) and mine["command"]
    assert (tmp_path / "run.lock").read_text() == ""  # emptied, not removed
    with FolderLock(tmp_path) as again:
        assert again.took_over is None and again.took_over_text is None


def test_a_run_lock_of_unreadable_json_is_taken_over_as_anonymous(tmp_path):
    (tmp_path / "run.lock").write_bytes(b"\xff\xfe not json")
    with FolderLock(tmp_path) as lock:
        assert lock.took_over is None  # nothing recorded: nothing to say
    (tmp_path / "run.lock").write_text("[1, 2]")
    with FolderLock(tmp_path) as lock:
        assert lock.took_over is None


def test_lock_files_are_created_with_the_modes_they_always_had(tmp_path):
    """run.lock: 0644 less the umask (written by its holder only); an index's lock: 0666 less the umask
    (other users of a shared cache take it too)."""
    old = os.umask(0o002)
    try:
        with FolderLock(tmp_path):
            pass
        with MI.index_lock(tmp_path / "a-0123456789abcdef0123.npz") as lock:
            assert lock.held
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "run.lock").st_mode) == 0o644
    assert stat.S_IMODE(os.stat(tmp_path / "a-0123456789abcdef0123.npz.lock").st_mode) == 0o664


# --- an index file's lock ----------------------------------------------------------------------------
@fifo
def test_a_fifo_at_an_index_lock_is_not_held_and_nothing_waits(tmp_path):
    path = tmp_path / "a-0123456789abcdef0123.npz"
    os.mkfifo(str(path) + ".lock")
    r = _python("from pathlib import Path; from bevclassic import mapindex as MI\n"
                f"p = Path({str(path)!r})\n"
                "for kw in ({}, {'exclusive': False}, {'wait': False}, {'exclusive': False, 'wait': False}):\n"
                "    with MI.index_lock(p, **kw) as l:\n"
                "        print(l.held, l.fh)\n")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:4] == ["False None"] * 4, r.stdout
    assert stat.S_ISFIFO(os.lstat(str(path) + ".lock").st_mode)


def test_index_locks_between_processes_shared_and_exclusive_and_a_killed_holders_is_free(tmp_path):
    path = tmp_path / "a-0123456789abcdef0123.npz"
    take = ("from pathlib import Path; from bevclassic import mapindex as MI; "
            f"l = MI.index_lock(Path({str(path)!r}), exclusive={{}}).__enter__(); print(l.held, flush=True)")
    builder = _holder(take.format(True))
    try:
        assert builder.stdout.readline().strip() == "True"
        for exclusive in (True, False):
            with MI.index_lock(path, exclusive=exclusive, wait=False) as lock:
                assert not lock.held and lock.fh is None
    finally:
        _stop(builder)
    reader = _holder(take.format(False))
    try:
        assert reader.stdout.readline().strip() == "True"
        with MI.index_lock(path, exclusive=False, wait=False) as lock:
            assert lock.held  # readers share it
        with MI.index_lock(path, wait=False) as lock:
            assert not lock.held  # a pruner leaves a file being read alone
    finally:
        _stop(reader)
    with MI.index_lock(path, wait=False) as lock:  # its holder was killed: the kernel dropped it
        assert lock.held
    assert (tmp_path / (path.name + ".lock")).read_text() == ""  # an index lock is never written


def test_an_index_lock_follows_a_link_as_it_always_did(tmp_path):
    """Unlike run.lock (written and emptied, so never through a link), an index's lock file is never
    written: a link there is followed and its target locked (no test held this; kept as it was)."""
    target = tmp_path / "elsewhere.lock"
    target.write_text("")
    path = tmp_path / "a-0123456789abcdef0123.npz"
    Path(str(path) + ".lock").symlink_to(target)
    with MI.index_lock(path, wait=False) as lock:
        assert lock.held and os.fstat(lock.fh.fileno()).st_ino == os.stat(target).st_ino


# --- load or build -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def town():
    return toy_town(seed=5, size_m=200.0)


def test_the_store_serves_a_built_index_memory_mapped_and_keeps_it_when_the_save_fails(tmp_path, town, monkeypatch):
    ds = _dataset(tmp_path / "ds", town)
    r = PyramidRetriever()
    store = MI.MapIndexStore(tmp_path / "cache")
    index = store.get(ds, "maps/town.png", r)
    assert store.last == "built" and isinstance(index.fine.channels, np.memmap)  # read back: pages shared

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(MI, "save_index", full_disk)
    other = MI.MapIndexStore(tmp_path / "cache2")
    got = other.get(ds, "maps/town.png", r)
    assert other.last == "built-unsaved" and not isinstance(got.fine.channels, np.memmap)
    np.testing.assert_array_equal(got.fine.channels, index.fine.channels)
    assert not list((tmp_path / "cache2").glob("*.npz"))


def test_cli_index_says_up_to_date_rebuilds_when_forced_or_stale_and_touches_only_cache_files(
        tmp_path, town, monkeypatch, capsys):
    ds = _dataset(tmp_path / "ds", town)
    cache = tmp_path / "cache"
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "inf")
    assert main(["index", str(ds.root), "--out", str(cache)]) == 0
    out = capsys.readouterr().out
    (built,) = [e[0] for e in MI.cache_entries(cache)]
    assert out.startswith("maps/town.png: built in ") and out.rstrip().endswith(f"MB  {built}"), out
    # up to date: loaded, said, and touched (used: pruned last)
    os.utime(built, (1.0e9, 1.0e9))
    assert main(["index", str(ds.root), "--out", str(cache)]) == 0
    assert capsys.readouterr().out == f"maps/town.png: up to date  {built}\n"
    assert built.stat().st_mtime > time.time() - 60
    # --force: rebuilt although valid
    assert main(["index", str(ds.root), "--out", str(cache), "--force"]) == 0
    c = capsys.readouterr()
    assert c.out.startswith("maps/town.png: built in ") and "rebuilding" not in c.err
    # stale (torn): said, rebuilt, replaced by a good one
    built.write_bytes(built.read_bytes()[:2000])
    assert main(["index", str(ds.root), "--out", str(cache)]) == 0
    c = capsys.readouterr()
    assert c.err.startswith(f"maps/town.png: rebuilding ({built}: corrupt map index ("), c.err
    assert c.out.startswith("maps/town.png: built in ")
    assert main(["index", str(ds.root), "--out", str(cache)]) == 0
    assert "up to date" in capsys.readouterr().out
    # a single map's named file: up to date without touching it (a file of the user's, not the cache's)
    named = tmp_path / "mine.npz"
    assert main(["index", str(ds.path("maps/town.png")), "--out", str(named)]) == 0
    assert capsys.readouterr().out.startswith("town.png: built in ")
    os.utime(named, (1.0e9, 1.0e9))
    assert main(["index", str(ds.path("maps/town.png")), "--out", str(named)]) == 0
    assert capsys.readouterr().out == f"town.png: up to date  {named}\n"
    assert named.stat().st_mtime == 1.0e9
    assert not list(tmp_path.glob("*.lock"))  # no lock file beside a named file
    assert main(["index", str(ds.path("maps/town.png")), "--out", str(named), "--force"]) == 0
    assert capsys.readouterr().out.startswith("town.png: built in ")


@pytest.mark.parametrize("single", [False, True])
def test_cli_index_says_a_failed_save_and_exits_1(tmp_path, town, monkeypatch, capsys, single):
    ds = _dataset(tmp_path / "ds", town)

    def full_disk(path, *a, **k):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(MI, "save_index", full_disk)
    target = [str(ds.path("maps/town.png")), "--out", str(tmp_path / "t.npz")] if single else [
        str(ds.root), "--out", str(tmp_path / "cache")]
    assert main(["index", *target]) == 1
    c = capsys.readouterr()
    assert "bevclassic index: error: No space left on device: " in c.err and "Traceback" not in c.err, c.err
    assert "built in" not in c.out


def test_cli_index_keeps_every_map_of_the_run_when_it_prunes(tmp_path, town, monkeypatch, capsys):
    """The store keeps only the file it saved; the command keeps all the files of its run (cap 0: the
    first map's index is not pruned by the second's save)."""
    root = tmp_path / "ds"
    with DatasetWriter(root, classes=town.classes, grid_cells=4) as w:
        for i, name in enumerate(("a", "b")):
            rel = w.add_map(name, town)
            pose = Pose2D(101.0, 98.0, 0.7)
            qrel, _ = w.write_query(f"q{i}", render_query(town, pose, EgoFrame((120, 120), 0.5)))
            w.add_sample(Sample(id=f"q{i}", map=rel, window=(40.0, 40.0, 160.0, 160.0), pose=pose, query=qrel))
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "0")
    cache = tmp_path / "cache"
    assert main(["index", str(root), "--out", str(cache)]) == 0
    c = capsys.readouterr()
    assert "pruned" not in c.err
    assert sorted(e[0].name.split("-")[0] for e in MI.cache_entries(cache)) == ["a", "b"]
