"""Run folders: errors retried on resume, one writer per folder, refused output paths,
the segmenter preflight, and workers that die with their parent."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bevclassic._io import FolderLock, FolderLockedError
from bevclassic.cli import main
from bevclassic.dataset import read_predictions
from test_pipeline import TEST_CONFIG, make_planted_dataset

REPO = Path(__file__).resolve().parents[1]
PLANTED_SET = ["--set", "retriever.name=test-planted", "--set", "aligner.name=test-planted"]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))


@pytest.fixture
def planted(tmp_path):
    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=8, seed=3)
    return ds


def _ids(path: Path) -> list[str]:
    return [json.loads(t)["id"] for t in path.read_text().splitlines()]


# --- 1. resume re-tries errors -------------------------------------------------------------
def test_resume_retries_errors_not_declines(planted, tmp_path, capsys):
    out = tmp_path / "run"
    query = planted / "queries" / "s001.png"
    saved = query.read_bytes()
    query.unlink()  # the sample fails with an error (its query file is missing)
    assert main(["eval", str(planted), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]) == 0
    assert "8 localized now, 0 resumed, 0 retried" in capsys.readouterr().out
    preds = read_predictions(out / "predictions.jsonl")
    assert not preds["s001"].ok
    assert preds["s001"].extra["reason"].startswith("error:")
    assert not preds["s006"].ok and not preds["s006"].extra["reason"].startswith("error:")  # a decline
    kept = {line for line in (out / "predictions.jsonl").read_text().splitlines()
            if json.loads(line)["id"] != "s001"}

    query.write_bytes(saved)  # file restored: the re-run re-tries s001 only
    assert main(["eval", str(planted), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]) == 0
    printed = capsys.readouterr()
    assert "1 localized now, 7 resumed, 1 retried" in printed.out
    assert "re-trying 1 sample(s)" in printed.err
    ids = _ids(out / "predictions.jsonl")
    assert sorted(ids) == sorted(set(ids)) and len(ids) == 8  # one line per id
    assert read_predictions(out / "predictions.jsonl")["s001"].ok
    assert kept <= set((out / "predictions.jsonl").read_text().splitlines())  # others byte for byte


def test_retry_rewrite_is_atomic(planted, tmp_path, monkeypatch):
    """A kill during the rewrite leaves the old file (every finished line), no temp file."""
    from bevclassic import _io, evaluate as E

    out = tmp_path / "run"
    (planted / "queries" / "s002.png").unlink()
    E.evaluate(planted, out, TEST_CONFIG, plots=False)
    before = (out / "predictions.jsonl").read_bytes()

    def killed(*a, **k):
        raise KeyboardInterrupt("killed between the temp file and the replace")

    monkeypatch.setattr(_io.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        E.evaluate(planted, out, TEST_CONFIG, plots=False)
    assert (out / "predictions.jsonl").read_bytes() == before
    assert not [p for p in out.iterdir() if p.suffix == ".tmp"]


# --- 2. one writer per run folder ------------------------------------------------------------
def test_second_run_into_a_locked_folder_refuses_naming_the_first(planted, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; from bevclassic._io import FolderLock; "
                               f"l = FolderLock({str(out)!r}); print('locked', flush=True); time.sleep(60)"],
                              env=_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(["eval", str(planted), "--out", str(out), "--quiet", *PLANTED_SET]) == 1
        err = capsys.readouterr().err
        assert f"pid {holder.pid}" in err and "in use by another run" in err and "FolderLock" in err
        assert not (out / "predictions.jsonl").exists()  # refused before writing anything
    finally:
        holder.kill()
        holder.wait(10)
        holder.stdout.close()
    # its process is gone: the lock is stale, taken over, and said so
    assert main(["eval", str(planted), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]) == 0
    err = capsys.readouterr().err
    assert f"took over the stale lock of pid {holder.pid}" in err
    assert len(_ids(out / "predictions.jsonl")) == 8


def test_lock_is_exclusive_in_one_process_and_released(tmp_path):
    with FolderLock(tmp_path) as lock:
        assert lock.took_over is None
        with pytest.raises(FolderLockedError) as e:
            FolderLock(tmp_path)
        assert e.value.holder["pid"] == os.getpid()
    with FolderLock(tmp_path) as again:  # a clean release leaves nothing stale
        assert again.took_over is None
