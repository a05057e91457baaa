"""Session 22's probe (eval/results/probe22_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file and key, the right number, memory that
stays small)."""
from __future__ import annotations

import json
import random
import tracemalloc
from pathlib import Path

import pytest


def _bevclassic_lines(n: int, seed: int = 0) -> list[dict]:
    """Prediction lines as eval writes them: the format's keys, a 10 x 10 ``cell_scores`` and stage timings."""
    rng = random.Random(seed)
    lines = []
    for i in range(n):
        lines.append({"id": f"s{i:05d}", "cell": [rng.randrange(10), rng.randrange(10)],
                      "pose": {"x": rng.uniform(0, 500), "y": rng.uniform(0, 500), "yaw": rng.uniform(-3, 3)},
                      "score": round(rng.random(), 5), "ok": True, "time_s": round(rng.random(), 4),
                      "p_2m": round(rng.random(), 4), "confidence": round(rng.random(), 5), "frames": 1,
                      "cpu_s": round(rng.random(), 5),
                      "stage_s": {k: round(rng.random(), 5) for k in ("segment", "fuse", "prepare", "retrieve",
                                                                       "align", "integrity", "total")},
                      "cell_scores": [[round(rng.uniform(-0.3, 0.9), 4) for _ in range(10)] for _ in range(10)],
                      "sample_digest": f"{rng.getrandbits(64):016x}"})
    return lines


def _bytes_per_line(make, n: int) -> float:
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        kept = make()
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert kept
    return (after - before) / n


# --- scale: a resumed run and a re-score held every line's cell_scores -----------------------------------
def test_a_resumed_writer_and_a_rescore_keep_only_the_format_keys_of_each_line(tmp_path):
    from bevclassic.dataset import PredictionWriter, read_predictions

    n = 1500
    path = tmp_path / "predictions.jsonl"
    lines = _bevclassic_lines(n)
    path.write_text("".join(json.dumps(x, separators=(",", ":")) + "\n" for x in lines))
    # PredictionWriter.done held each line whole, a second copy of the run beside eval's own: about 7 KB a
    # line (0.7 GB per 100,000 samples); the writer needs only which ids are done
    def resumed():
        with PredictionWriter(path) as w:
            return w.done

    per_line = _bytes_per_line(resumed, n)
    assert per_line < 2500, per_line
    w = PredictionWriter(path)
    assert set(w.done) == {x["id"] for x in lines} and w.done["s00007"].extra == {}
    assert w.done["s00007"].pose.x == lines[7]["pose"]["x"] and w.done["s00007"].p_2m == lines[7]["p_2m"]
    w.close()
    light = read_predictions(path, extra=False)["s00003"]
    assert light.cell == tuple(lines[3]["cell"]) and light.extra == {}
    assert read_predictions(path)["s00003"].extra["cell_scores"] == lines[3]["cell_scores"]  # the default keeps all


# --- validate: one error of a map's bounds, not one per sample -------------------------------------------
def test_validate_names_a_map_whose_bounds_cell_m_cannot_cut_once(tmp_path):
    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=22, samples=4)
    head = json.loads((d / "dataset.json").read_text())
    head.pop("grid_cells")
    head["cell_m"] = 300.0  # the 1000 m town is no whole number of 300 m cells
    (d / "dataset.json").write_text(json.dumps(head))
    samples = [json.loads(x) for x in (d / "samples.jsonl").read_text().splitlines()]
    for s in samples[1:]:
        s.pop("window")  # these search the whole map
    samples[0]["window"] = [0.0, 0.0, 300.0, 600.0]
    (d / "samples.jsonl").write_text("".join(json.dumps(s) + "\n" for s in samples))
    _, errors, _ = validate_dataset(d, deep=False)
    # the same error was listed once per sample without a window (20,000 copies for 20,000 samples)
    assert len(errors) == 1, errors
    assert "town.json, key 'bounds'" in errors[0] and "not a whole multiple of cell_m 300 m" in errors[0]
    assert "3 samples have no window and search it whole" in errors[0]


# --- eval --scheduler: a cluster that lost every worker, or its scheduler ------------------------------
def _dask_cluster(tmp: Path, workers: int = 1):
    """A scheduler and ``workers`` single-thread workers (no nanny) on 127.0.0.1: (address, processes, logs)."""
    import os
    import socket
    import subprocess
    import sys

    from distributed import Client

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    exe = Path(sys.executable).with_name("dask")
    cli = [str(exe)] if exe.exists() else [sys.executable, "-m", "dask"]
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs, logs = {}, []

    def start(name, args):
        logs.append(open(tmp / f"{name}.log", "wb"))
        procs[name] = subprocess.Popen(cli + args, env=env, stdout=logs[-1], stderr=subprocess.STDOUT)

    start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"])
    for i in range(workers):
        start(f"w{i}", ["worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"])
    with Client(address, timeout="60s", set_as_default=False) as c:
        c.wait_for_workers(workers, timeout=90)
    return address, procs, logs


def _stop(procs, logs):
    for p in procs.values():
        if p.poll() is None:
            p.kill()
    for p in procs.values():
        p.wait(30)
    for f in logs:
        f.close()


@pytest.mark.slow
@pytest.mark.parametrize("kill", ["worker", "scheduler"])
def test_a_dask_run_whose_workers_or_scheduler_are_gone_stops_saying_so(tmp_path, kill):
    pytest.importorskip("distributed", reason="the dist extra (dask[distributed]) is not installed")
    import threading

    from bevclassic.dataset import PredictionWriter
    from bevclassic.dist import run_on_dask
    from bevclassic.errors import BevError
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    ds = tmp_path / "ds"
    write_dataset(ds, seed=22, samples=8, level="clean", town_size_m=600.0, query_m=60.0)
    ids = [json.loads(x)["id"] for x in (ds / "samples.jsonl").read_text().splitlines()]
    address, procs, logs = _dask_cluster(tmp_path)
    victim = procs["w0" if kill == "worker" else "scheduler"]
    outcome: dict = {}

    def first_line(_pred):
        if victim.poll() is None:
            victim.kill()  # mid-run: the other tasks are queued or running

    def run():
        try:
            with PredictionWriter(tmp_path / "predictions.jsonl") as w:
                run_on_dask(address, str(ds), resolve("fast")[1], ids, w, first_line, connect_timeout_s=3)
        except BaseException as e:  # noqa: BLE001 - looked at in the test thread
            outcome["error"] = e

    try:
        t = threading.Thread(target=run, daemon=True)
        t.start()
        t.join(120)
        # a cluster without workers kept the tasks waiting for one forever: the run hung without a word
        assert not t.is_alive(), "the run did not stop"
    finally:
        _stop(procs, logs)
    err = outcome.get("error")
    assert isinstance(err, BevError), err
    written = len((tmp_path / "predictions.jsonl").read_text().splitlines())
    assert 1 <= written < len(ids)
    if kill == "worker":
        assert f"the Dask cluster at {address} has had no worker for" in str(err)
    else:  # was "a Dask task failed after 2 retries (FutureCancelledError: ...)": no task had failed
        assert f"lost the connection to the Dask scheduler at {address} mid-run" in str(err)
    assert f"{written} of the 8 samples this run localizes written" in str(err)
    assert "re-run to resume" in str(err)
