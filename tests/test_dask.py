"""eval on a real Dask cluster (scheduler + two worker processes on 127.0.0.1): the same
predictions as one process, and no sample lost when a worker dies mid-run."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed", reason="the dist extra (dask[distributed]) is not installed")
pytestmark = pytest.mark.slow  # starts a scheduler and two worker processes

from bevclassic.dataset import read_predictions  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask_cli() -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "dask"]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A scheduler and two single-thread workers (no nanny: a killed worker stays dead)."""
    logs = tmp_path_factory.mktemp("dask")
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: dict[str, subprocess.Popen] = {}
    files = []

    def start(name, args):
        f = open(logs / f"{name}.log", "wb")
        files.append(f)
        procs[name] = subprocess.Popen(_dask_cli() + args, env=env, stdout=f, stderr=subprocess.STDOUT)

    try:
        start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"])
        for name in ("w1", "w2"):
            start(name, ["worker", address, "--name", name, "--nworkers", "1", "--nthreads", "1",
                         "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                         "--worker-port", str(_free_port())])
        from distributed import Client

        with Client(address, timeout="60s", set_as_default=False) as c:
            c.wait_for_workers(2, timeout=90)
        yield {"address": address, "procs": procs, "logs": logs}
    finally:
        for p in procs.values():  # killed, not shut down gracefully: nothing of theirs to keep
            if p.poll() is None:
                p.kill()
        for p in procs.values():
            p.wait(30)
        for f in files:
            f.close()


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    """A 6-sample synthetic town and its one-process run (the reference)."""
    from bevclassic.evaluation import evaluate
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    root = tmp_path_factory.mktemp("town")
    write_dataset(root / "ds", seed=8, samples=6, level="clean", town_size_m=600.0, query_m=60.0)
    _, cfg = resolve("fast")
    evaluate(root / "ds", root / "one", cfg, plots=False)
    return root / "ds", cfg, read_predictions(root / "one" / "predictions.jsonl")


def _same(preds, ref):
    assert sorted(preds) == sorted(ref)
    for sid, want in ref.items():
        got = preds[sid]
        assert (got.ok, got.cell) == (want.ok, want.cell), sid
        if want.pose is not None:
            assert [got.pose.x, got.pose.y, got.pose.yaw] == pytest.approx(
                [want.pose.x, want.pose.y, want.pose.yaw], abs=1e-6), sid


def test_dask_run_equals_one_process_run(cluster, town, tmp_path, capsys):
    from bevclassic.cli import main

    ds, _, ref = town
    out = tmp_path / "run"
    assert main(["eval", str(ds), "--out", str(out), "--scheduler", cluster["address"], "--quiet",
                 "--no-plots", "--workers", "3"]) == 0
    # the cluster's workers ran it: the local pool size is said to do nothing, even with --quiet
    assert "--workers 3 is ignored with --scheduler" in capsys.readouterr().err
    preds = read_predictions(out / "predictions.jsonl")
    assert len((out / "predictions.jsonl").read_text().splitlines()) == 6  # one line per sample
    _same(preds, ref)
    assert all(p.ok for p in ref.values())  # a clean town: a real outcome, not plumbing only


def test_a_worker_dying_mid_run_loses_no_sample(cluster, town, tmp_path):
    from distributed import Client

    from bevclassic.evaluation import evaluate

    ds, cfg, ref = town
    out = tmp_path / "run"
    result: dict = {}

    def run():
        try:
            result["run"] = evaluate(ds, out, cfg, plots=False, scheduler=cluster["address"])
        except BaseException as e:  # noqa: BLE001 - re-raised in the test thread
            result["error"] = e

    t = threading.Thread(target=run)
    t.start()
    killed_busy = False
    with Client(cluster["address"], timeout="30s", set_as_default=False) as watch:
        addr = {w["name"]: a for a, w in watch.scheduler_info()["workers"].items()}["w1"]
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and t.is_alive():
            pred = out / "predictions.jsonl"
            lines = pred.read_bytes().count(b"\n") if pred.exists() else 0
            if lines >= 1 and watch.processing().get(addr):
                os.kill(cluster["procs"]["w1"].pid, signal.SIGKILL)  # w1 dies holding a task
                killed_busy = True
                break
            time.sleep(0.02)
    t.join(180)
    assert not t.is_alive(), "eval did not finish after the worker died"
    if "error" in result:
        raise result["error"]
    assert killed_busy, "w1 was never seen busy after the first sample (nothing was tested)"
    assert cluster["procs"]["w1"].wait(10) == -signal.SIGKILL
    ids = [line.split('"id":"')[1].split('"')[0] for line in (out / "predictions.jsonl").read_text().splitlines()]
    assert sorted(ids) == sorted(ref)  # every sample once: the dead worker's task re-ran on w2
    _same(read_predictions(out / "predictions.jsonl"), ref)
