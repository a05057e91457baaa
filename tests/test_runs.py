"""Run folders: errors retried on resume, one writer per folder, refused output paths,
the segmenter preflight, and workers that die with their parent."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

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
    from bevclassic import _io, evaluation as E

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
    monkeypatch.undo()
    (out / ".predictions.jsonl.x1.tmp").write_bytes(b"half a rewrite (SIGKILL before the replace)")
    again = E.evaluate(planted, out, TEST_CONFIG, plots=False)
    assert again.retried == 1 and not list(out.glob(".*.tmp"))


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
    from bevclassic._io import FolderLock, FolderLockedError

    with FolderLock(tmp_path) as lock:
        assert lock.took_over is None
        with pytest.raises(FolderLockedError) as e:
            FolderLock(tmp_path)
        assert e.value.holder["pid"] == os.getpid()
    with FolderLock(tmp_path) as again:  # a clean release leaves nothing stale
        assert again.took_over is None


# --- 4. output folders and files ----------------------------------------------------------------
def test_eval_refuses_a_folder_that_is_not_a_run_folder(planted, tmp_path, capsys):
    out = tmp_path / "someones"
    out.mkdir()
    (out / "report.md").write_text("my own report\n")
    assert main(["eval", str(planted), "--out", str(out), "--quiet", *PLANTED_SET]) == 1
    err = capsys.readouterr().err
    assert "not a bevclassic run folder" in err and "report.md" in err
    assert (out / "report.md").read_text() == "my own report\n" and sorted(os.listdir(out)) == ["report.md"]
    # an empty folder and a run folder of ours are fine
    (out / "report.md").unlink()
    assert main(["eval", str(planted), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]) == 0
    assert main(["eval", str(planted), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]) == 0
    assert "0 localized now, 8 resumed, 0 retried" in capsys.readouterr().out


@pytest.mark.parametrize("argv, kind", [
    (["eval", "{ds}", "--out", "{out}"], "dir"),
    (["synth", "--samples", "1", "--out", "{out}"], "dir"),
    (["bev", "{ds}", "--id", "s000", "--out", "{out}"], "dir"),
    (["localize", "{ds}", "--id", "s000", "--out", "{out}"], "dir"),
    (["demo", "--out", "{out}"], "dir"),
    (["map", "render", "{ds}/nomap.geojson", "--out", "{out}"], "file"),
    (["train-retriever", "{ds}", "--out", "{out}"], "file"),
])
def test_unusable_out_is_one_message_not_a_traceback(argv, kind, planted, tmp_path, capsys):
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("x")
    a_dir = tmp_path / "a_dir"
    a_dir.mkdir()
    cases = [(a_file / "sub", "is a file, not a folder")]  # a parent that is a file
    cases.append((a_file, "must be a folder, but this is a file") if kind == "dir"
                 else (a_dir, "must be a file path, but this is a folder"))
    for out, message in cases:
        args = [s.format(ds=planted, out=out) for s in argv]
        assert main(args) == 1, args
        err = capsys.readouterr().err
        assert message in err and str(out) in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
    assert a_file.read_text() == "x" and not os.listdir(a_dir)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_is_refused(planted, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(["eval", str(planted), "--out", str(ro / "run"), *PLANTED_SET]) == 1
        assert "cannot be written" in capsys.readouterr().err
    finally:
        ro.chmod(0o755)


def test_closed_stdout_pipe_is_no_traceback():
    """`bevclassic presets --json | head`: the reader is gone before the writer writes."""
    p = subprocess.Popen([sys.executable, "-m", "bevclassic", "presets", "--json"], env=_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    p.stderr.close()
    assert p.wait(60) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err and "Exception ignored" not in err


# --- 3. pool workers die with the parent -----------------------------------------------------
def _children(pid: int) -> set[int]:
    """Live descendants of ``pid`` (zombies count as gone)."""
    parents: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            state, ppid = stat.rsplit(")", 1)[1].split()[:2]
            if state != "Z":
                parents[int(d)] = int(ppid)
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - out
        out |= frontier
    return out


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for p in pids:
        try:
            if Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                alive.add(p)
        except OSError:
            pass
    return alive


@pytest.fixture(scope="module")
def town14(tmp_path_factory):
    from bevclassic.synth import write_dataset

    root = tmp_path_factory.mktemp("town14") / "ds"
    write_dataset(root, seed=4, samples=14, level="clean", town_size_m=600.0, query_m=60.0)
    return root


def _workers_initialized(pid: int) -> bool:
    """Both pool workers ran their initializer (it imports OpenCV after tying the worker to
    its parent): cv2's library is mapped in two children."""
    n = 0
    for c in _children(pid):
        try:
            n += "cv2" in Path(f"/proc/{c}/maps").read_text()
        except OSError:
            pass
    return n >= 2


def _start_pool_eval(ds: Path, out: Path, *, first_line: bool):
    """An `eval --workers 2` subprocess, returned once its workers are up (and, with
    ``first_line``, a sample is written) with the pids of its workers and resource tracker."""
    p = subprocess.Popen([sys.executable, "-m", "bevclassic", "eval", str(ds), "--out", str(out),
                          "--workers", "2", "--quiet", "--no-plots"], env=_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    pred = out / "predictions.jsonl"
    deadline = time.monotonic() + 90
    while not (_workers_initialized(p.pid) if not first_line
               else pred.is_file() and pred.read_bytes().count(b"\n") >= 1):
        assert p.poll() is None, p.stderr.read().decode()
        assert time.monotonic() < deadline, "workers not up / no sample written in 90 s"
        time.sleep(0.05)
    kids = _children(p.pid)
    assert len(kids) >= 3  # two workers and the resource tracker
    return p, kids


def _wait_gone(pids: set[int], seconds: float) -> set[int]:
    deadline = time.monotonic() + seconds
    while _alive(pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return _alive(pids)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.slow
def test_sigterm_stops_workers_and_keeps_predictions_valid(town14, tmp_path):
    import signal

    p, kids = _start_pool_eval(town14, tmp_path / "run", first_line=True)
    p.send_signal(signal.SIGTERM)
    try:
        assert p.wait(15) == 143
    finally:
        p.kill()
    err = p.stderr.read().decode()
    p.stderr.close()
    assert "terminated (SIGTERM)" in err and "Traceback" not in err
    assert not _wait_gone(kids, 10), "workers or resource tracker outlived the parent"
    raw = (tmp_path / "run" / "predictions.jsonl").read_bytes()
    assert raw.endswith(b"\n")
    preds = read_predictions(tmp_path / "run" / "predictions.jsonl")  # every line whole
    assert 1 <= len(preds) == raw.count(b"\n") < 14


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.slow
def test_workers_exit_after_sigkill_of_the_parent(town14, tmp_path):
    p, kids = _start_pool_eval(town14, tmp_path / "run", first_line=False)
    p.kill()
    p.wait(15)
    p.stderr.close()
    assert not _wait_gone(kids, 10), "workers outlived a SIGKILLed parent"


# --- 5. preflight: the segmenter against what the samples carry ---------------------------------
@pytest.mark.parametrize("preset", ["fusion", "lidar"])
def test_sensor_preset_on_a_dataset_without_sensors_stops_before_work(preset, planted, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["eval", str(planted), "--out", str(out), "--preset", preset, *PLANTED_SET]) == 1
    err = capsys.readouterr().err
    assert f"segmenter '{preset}' needs sensors.lidar" in err and "8 of 8 sample(s) lack" in err
    assert "samples.jsonl:1" in err and "segmenter.name=auto" in err
    assert not out.exists()  # nothing localized, nothing written


# --- 6. the auto segmenter ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """3 samples: the first two carry only a query raster, the third only a lidar sweep."""
    from bevclassic.synth import write_dataset

    root = tmp_path_factory.mktemp("mixed") / "ds"
    write_dataset(root, seed=5, samples=3, level="clean", town_size_m=600.0, query_m=60.0, sensors=("lidar",))
    lines = [json.loads(t) for t in (root / "samples.jsonl").read_text().splitlines()]
    for i, d in enumerate(lines):
        if i < 2:
            d.pop("sensors")
        else:
            d.pop("query"), d.pop("query_valid", None), d.pop("history", None)
    (root / "samples.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    return root, [d["id"] for d in lines]


@pytest.mark.slow
def test_auto_picks_per_sample_and_eval_says_which(mixed, tmp_path, capsys):
    from bevclassic.dataset import Dataset

    root, ids = mixed
    out = tmp_path / "run"
    # the query segmenter cannot run on the lidar-only sample: refused up front
    assert main(["eval", str(root), "--out", str(out), "--quiet", "--set", "segmenter.name=query"]) == 1
    assert "1 of 3 sample(s) lack" in capsys.readouterr().err
    assert main(["eval", str(root), "--out", str(out), "--quiet", "--no-plots",
                 "--set", "segmenter.name=auto"]) == 0
    printed = capsys.readouterr().out
    assert "segmenter auto: query for 2 samples, lidar for 1" in printed
    preds = read_predictions(out / "predictions.jsonl")
    ds = Dataset(root)
    assert [preds[i].extra["segmenter"] for i in ids] == ["query", "query", "lidar"]
    for i in ids[:2]:  # query samples: the clean town's rasters localize near the truth
        p, truth = preds[i], ds[i].pose
        assert p.ok and math.hypot(p.pose.x - truth.x, p.pose.y - truth.y) < 2.0
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    lidar = Localizer(resolve("fast", {"segmenter": {"name": "lidar"}})[1])
    for i in ids[2:]:  # lidar samples: exactly what the lidar segmenter gives
        want = lidar.localize_sample(ds, ds[i])
        assert preds[i].ok == want.ok and preds[i].cell == want.cell
        if want.ok:
            assert [preds[i].pose.x, preds[i].pose.y, preds[i].pose.yaw] == pytest.approx(
                [want.pose.x, want.pose.y, want.pose.yaw], abs=1e-6)


def test_auto_choice_order_and_failure():
    from bevclassic.errors import InputError
    from bevclassic.registry import create
    from bevclassic.segmentation.auto import choose
    from bevclassic.stages import SensorInput

    lidar, cams = {"lidar": "a.bin"}, {"cameras": [{"name": "front"}]}
    assert choose(True, dict(lidar, **cams)) == "query"
    assert choose(False, dict(lidar, **cams)) == "fusion"
    assert choose(False, lidar) == "lidar"
    assert choose(False, cams) == "camera"
    assert choose(False, {}) is None and choose(False, None) is None
    seg = create("segmenter", "auto", {})
    with pytest.raises(InputError, match="'auto' segmenter needs a 'query' raster, sensors.lidar"):
        seg.segment(SensorInput(sensors={}, context={}))
    with pytest.raises(Exception, match="unknown key"):  # sub-stage options checked at once
        create("segmenter", "auto", {"lidar": {"bogus": 1}})


def test_scheduler_without_dask_names_the_extra(planted, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails as if not installed
    out = tmp_path / "run"
    assert main(["eval", str(planted), "--out", str(out), "--scheduler", "tcp://127.0.0.1:9", *PLANTED_SET]) == 1
    err = capsys.readouterr().err
    assert "pip install 'bevclassic[dist]'" in err and "Traceback" not in err
    assert not out.exists()
