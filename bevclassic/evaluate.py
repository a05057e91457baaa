"""Evaluate a localizer on a dataset: predictions.jsonl, metrics.json, report.md, plots.

:func:`evaluate` is what ``bevclassic eval`` runs. A run folder holds::

    config.json        the resolved localizer config (+ dataset, preset, limit)
    predictions.jsonl  one line per sample (format v1), appended and fsynced as it goes
    metrics.json       the format document's metrics (bevclassic.metrics), per split
    report.md          the paper's tables for this run, paper numbers beside
    *.png              error CDF, error histogram, robustness curve, score heat maps

Resumable: samples already in predictions.jsonl are skipped (a torn last line is
repaired first), so a killed run restarted with the same command loses no finished
sample and duplicates none. A sample that fails or raises is written with
``ok: false`` and its ``reason``; nothing is dropped.

Parallel: ``workers > 1`` starts one process pool (``spawn``: a script calling
:func:`evaluate` must guard its entry point with ``if __name__ == "__main__":``); each worker opens the dataset
itself and builds its own localizer. Samples are ordered by (map, window) and
handed out in contiguous chunks, so a worker holds one map window (and the
retriever's index of it) at a time and reuses the index for consecutive samples
that share the window.
"""
from __future__ import annotations

import json
import math
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from .dataset import Dataset, Prediction, PredictionWriter, Sample, read_predictions
from .errors import ConfigError

__all__ = ["EvalRun", "evaluate", "to_prediction", "run_summary", "order_by_window"]

CONFIG_FILE = "config.json"
PREDICTIONS_FILE = "predictions.jsonl"
METRICS_FILE = "metrics.json"
REPORT_FILE = "report.md"


@dataclass(frozen=True)
class EvalRun:
    """What :func:`evaluate` did."""

    out: Path
    metrics: dict
    new: int          # samples localized by this call
    skipped: int      # samples found already done in predictions.jsonl
    wall_s: float     # wall time of this call's localization loop
    files: tuple[Path, ...]


def _round(v: float, nd: int = 5):
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


def to_prediction(sample_id: str, result, *, time_s: float, cpu_s: float) -> Prediction:
    """A :class:`~bevclassic.localizer.LocalizationResult` -> one predictions.jsonl line.

    Besides the format's keys the line carries (ignored by other readers): ``reason``
    (when not ok), ``confidence``, ``margin``, ``frames``, ``rank`` (retrieval rank of
    the winning candidate), ``cpu_s``, ``stage_s`` (per-stage wall seconds) and
    ``cell_scores`` (the coarse grid's best score per cell, rows north->south, ``null``
    where not evaluated) for the score heat maps.
    """
    extra: dict = {}
    if not result.ok:
        extra["reason"] = result.reason
    extra["confidence"] = _round(result.confidence)
    extra["margin"] = _round(result.retrieval.margin)
    extra["frames"] = result.frames_used
    if result.chosen is not None:
        extra["rank"] = result.aligned[result.chosen].rank
    extra["cpu_s"] = _round(cpu_s)
    extra["stage_s"] = {k: _round(v) for k, v in result.timings.items()}
    cs = np.asarray(result.retrieval.cell_scores, float)
    extra["cell_scores"] = [[_round(v, 4) for v in row] for row in cs]
    return Prediction(sample_id, result.cell, result.pose if result.ok else None,
                      score=_round(result.score) or 0.0, ok=bool(result.ok), time_s=_round(time_s) or 0.0,
                      extra=extra, p_2m=_round(result.p_2m, 4) or 0.0, hypotheses=tuple(result.hypotheses))


def _failed_prediction(sample_id: str, reason: str, *, time_s: float, cpu_s: float) -> Prediction:
    return Prediction(sample_id, None, None, score=0.0, ok=False, time_s=round(time_s, 5),
                      extra={"reason": reason, "cpu_s": round(cpu_s, 5)}, p_2m=0.0)


def order_by_window(dataset: Dataset, samples: Sequence[Sample]) -> list[Sample]:
    """Samples grouped by map, then window, keeping file order inside each group.

    Consecutive samples that share a window reuse the retriever's index; a worker
    receiving a contiguous chunk holds one map (and one window) at a time.
    """
    first_seen: dict[str, int] = {}
    for i, s in enumerate(samples):
        first_seen.setdefault(s.map, i)
    keyed = []
    for i, s in enumerate(samples):
        w = s.window if s.window is not None else (-math.inf,) * 4
        keyed.append(((first_seen[s.map], w, i), s))
    return [s for _, s in sorted(keyed, key=lambda t: t[0])]


# --- per-process state (worker or the main process when workers == 1) -----------------
_STATE: dict = {}


def _init_state(dataset_dir: str, config: dict) -> None:
    from .localizer import Localizer

    try:
        import cv2

        cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would fight them
    except Exception:  # noqa: BLE001 - threading tweak only
        pass
    _STATE.clear()
    _STATE["dataset"] = Dataset(dataset_dir)
    _STATE["localizer"] = Localizer(config)


def _localize_one(sample_id: str) -> Prediction:
    ds: Dataset = _STATE["dataset"]
    loc = _STATE["localizer"]
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        sample = ds[sample_id]
        result = loc.localize_sample(ds, sample)
        return to_prediction(sample_id, result, time_s=time.perf_counter() - t0,
                             cpu_s=time.process_time() - c0)
    except Exception as exc:  # noqa: BLE001 - one bad sample must become ok:false, not end the run
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        return _failed_prediction(sample_id, f"error: {type(exc).__name__}: {exc}{where}",
                                  time_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0)


def _check_config(out: Path, record: dict) -> None:
    path = out / CONFIG_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = None
        if old is not None and (old.get("localizer") != record["localizer"]
                                or old.get("dataset") != record["dataset"]):
            raise ConfigError(f"{out} holds a run with a different dataset or localizer config "
                              f"(see {path}); resuming would mix results. Use a new --out folder.")
    path.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")


def evaluate(dataset_dir: str | Path, out: str | Path, config: Mapping, *, label: str = "custom",
             workers: int = 1, limit: int | None = None, plots: bool = True,
             on_result: Callable[[Prediction], None] | None = None,
             on_start: Callable[[int, int], None] | None = None) -> EvalRun:
    """Localize every sample of a dataset and score the run.

    Parameters
    ----------
    dataset_dir : path of a format-v1 dataset.
    out : run folder (created).
    config : mapping for :class:`~bevclassic.localizer.LocalizerConfig` (already resolved,
        e.g. by :func:`bevclassic.presets.resolve`).
    label : preset name recorded in config.json and the report.
    workers : processes; 1 runs in this process.
    limit : only the first ``limit`` samples of samples.jsonl.
    plots : write the PNG plots (needs matplotlib).
    on_result : called with each new prediction as it is written (progress bars).
    on_start : called once with (samples to run now, samples already done).
    """
    from .localizer import Localizer, LocalizerConfig

    cfg = LocalizerConfig.from_mapping(config).to_mapping()
    Localizer(cfg)  # unknown stages / stage options raise here, not inside a pool worker
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = Dataset(dataset_dir)
    samples = ds.samples[:limit] if limit is not None else list(ds.samples)
    from .registry import query_resolutions
    ds.preflight(samples, query_resolutions_m=query_resolutions(cfg))  # dataset-wide errors stop the run
    if limit is not None and limit < 0:
        raise ConfigError(f"limit must be >= 0, got {limit}")
    from . import __version__

    _check_config(out, {"preset": label, "localizer": cfg, "dataset": str(Path(dataset_dir).resolve()),
                        "limit": limit, "bevclassic": __version__})

    writer = PredictionWriter(out / PREDICTIONS_FILE)
    t0 = time.perf_counter()
    try:
        wanted = {s.id for s in samples}
        done = {k for k in writer.done if k in wanted}
        todo = [s for s in order_by_window(ds, samples) if s.id not in done]
        if on_start is not None:
            on_start(len(todo), len(done))
        ids = [s.id for s in todo]
        if workers <= 1 or len(ids) <= 1:
            _init_state(str(ds.root), cfg)
            try:
                for sid in ids:
                    pred = _localize_one(sid)
                    writer.write(pred)
                    if on_result:
                        on_result(pred)
            finally:
                _STATE.clear()
        elif ids:
            _run_pool(str(ds.root), cfg, ids, workers, writer, on_result)
    finally:
        writer.close()
    wall = time.perf_counter() - t0

    preds = read_predictions(out / PREDICTIONS_FILE)
    files = finish_run(out, ds, preds, ids=[s.id for s in samples], label=label, config=cfg,
                       plots=plots, wall_s=wall, workers=workers, new=len(todo))
    metrics = json.loads((out / METRICS_FILE).read_text(encoding="utf-8"))
    return EvalRun(out, metrics, len(todo), len(done), wall, tuple(files))


def _localize_chunk(ids: list[str]) -> list[Prediction]:
    return [_localize_one(i) for i in ids]


def _run_pool(root: str, cfg: dict, ids: list[str], workers: int, writer: PredictionWriter,
              on_result) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    # contiguous chunks keep each worker on one window (and its index); small, so that a
    # killed run loses little in-flight work and 2 workers stay balanced
    size = max(1, min(8, len(ids) // (4 * workers) or 1))
    chunks = [ids[i:i + size] for i in range(0, len(ids), size)]
    saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    for k in saved:  # one process per core: BLAS / OpenMP threads in each would fight the others
        os.environ[k] = "1"
    try:
        # spawn, not fork: fork after OpenCV / BLAS threads ran can deadlock. The executor
        # (unlike multiprocessing.Pool) raises BrokenProcessPool when a worker dies instead
        # of respawning it forever.
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_state,
                                 initargs=(root, cfg)) as ex:
            pending = set()
            queue = iter(chunks)
            try:
                for c in queue:  # keep two chunks per worker in flight, hand out the rest in order
                    pending.add(ex.submit(_localize_chunk, c))
                    if len(pending) >= 2 * workers:
                        break
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        for pred in fut.result():
                            writer.write(pred)
                            if on_result:
                                on_result(pred)
                        nxt = next(queue, None)
                        if nxt is not None:
                            pending.add(ex.submit(_localize_chunk, nxt))
            except BrokenProcessPool as e:
                raise RuntimeError("an eval worker process died (out of memory, a crash in a native "
                                   "library, or a script calling evaluate(workers > 1) without an "
                                   "`if __name__ == '__main__':` guard); finished samples are kept in "
                                   "predictions.jsonl, re-run to resume") from e
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _timing(preds: Mapping[str, Prediction], ids: Sequence[str]) -> dict:
    ps = [preds[i] for i in ids if i in preds]
    if not ps:
        return {}
    wall = np.array([p.time_s for p in ps])
    cpu = np.array([p.extra.get("cpu_s", np.nan) or np.nan for p in ps], float)
    stages: dict[str, list[float]] = {}
    for p in ps:
        for k, v in (p.extra.get("stage_s") or {}).items():
            if v is not None:
                stages.setdefault(k, []).append(v)
    return {"mean_time_s": float(wall.mean()), "median_time_s": float(np.median(wall)),
            "mean_cpu_ms": float(np.nanmean(cpu) * 1000) if np.isfinite(cpu).any() else None,
            "stage_mean_ms": {k: float(np.mean(v) * 1000) for k, v in stages.items()}}


def finish_run(out: Path, ds: Dataset, preds: Mapping[str, Prediction], *, ids: Sequence[str], label: str,
               config: dict, plots: bool = True, wall_s: float | None = None, workers: int = 1,
               new: int = 0) -> list[Path]:
    """Write metrics.json, report.md and plots for a run folder from its predictions."""
    from . import metrics as M
    from .report import write_report

    metrics, per_sample = M.score(ds, preds, ids=ids)
    metrics["preset"] = label
    metrics["frames"] = config.get("frames", 1)
    metrics["timing"] = _timing(preds, ids)
    if wall_s is not None and new:
        metrics["timing"]["last_call"] = {"samples": new, "wall_s": wall_s, "workers": workers,
                                          "samples_per_s": new / wall_s if wall_s > 0 else None}
    failures: dict[str, int] = {}
    for i in ids:
        p = preds.get(i)
        if p is not None and not p.ok:
            key = str(p.extra.get("reason", "unknown")).split(":")[0]
            failures[key] = failures.get(key, 0) + 1
    metrics["failures"] = failures
    files = []
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    files.append(out / METRICS_FILE)
    pictures: list[Path] = []
    if plots:
        from .plots import write_plots

        pictures = write_plots(out, per_sample, preds)
    files.append(write_report(out / REPORT_FILE, metrics, config=config, label=label,
                              dataset=str(ds.root), pictures=[p.name for p in pictures]))
    return files + pictures


def run_summary(metrics: dict) -> list[tuple[str, str]]:
    """(name, value) rows of the headline numbers, for the CLI's results table."""
    o = metrics["splits"]["overall"]
    pct = (lambda v: "-" if v is None else f"{100 * v:.1f}%")
    rows = [("samples", str(o["n"])), ("localized (ok)", f"{o['n_ok']}"),
            ("top-1x1", pct(o["top1x1"])), ("top-3x3", pct(o["top3x3"]))]
    rows += [(f"Recall@{k} m", pct(v)) for k, v in o["recall_m"].items()]
    rows += [(f"heading@{k} deg", pct(v)) for k, v in o["heading_recall_deg"].items()]
    med = o["median_error_m"]
    rows.append(("median error", "-" if med is None else f"{med:.2f} m"))
    t = metrics.get("timing") or {}
    if t.get("mean_cpu_ms") is not None:
        rows.append(("CPU per query", f"{t['mean_cpu_ms']:.0f} ms"))
    return rows
