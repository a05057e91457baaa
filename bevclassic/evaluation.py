"""Evaluate a localizer on a dataset: predictions.jsonl, metrics.json, report.md, plots.

:func:`evaluate` is what ``bevclassic eval`` runs. A run folder holds::

    config.json        the resolved localizer config (+ dataset, preset, limit)
    predictions.jsonl  one line per sample (format v1), appended and fsynced as it goes
    metrics.json       the format document's metrics (bevclassic.metrics), per split
    report.md          the paper's tables for this run, paper numbers beside
    *.png              error CDF, error histogram, robustness curve, score heat maps

A call is finished when its metrics.json is written: the plots and report.md are written before it, and
config.json (rewritten as each call starts) and metrics.json carry the same ``call`` id. A folder whose two
ids differ (or whose metrics.json is missing) holds a call that stopped before it finished, whatever an
earlier call left there; :func:`bevclassic.report.load_run` (``eval-compare``) says so, and the same
command run again finishes it.

Resumable: samples already in predictions.jsonl are skipped (a torn last line is
repaired first), so a killed run restarted with the same command loses no finished
sample and duplicates none. A sample that fails or raises is written with
``ok: false`` and its ``reason``; nothing is dropped. A sample whose earlier run ended
in an *error* (reason ``error: ...``, e.g. a missing file since restored) is run again:
its line is removed first by an atomic rewrite of predictions.jsonl, so the file never
holds two lines for one id and a kill at any moment keeps every finished line. A
*declined* sample (retrieval or alignment said no) is an outcome and is kept.

One writer per run folder: the run holds ``run.lock`` (:class:`bevclassic._io.FolderLock`)
from start to end; a second run into the same folder stops at once, naming the first.
A non-empty folder that is not a run folder is refused rather than overwritten.

Distributed: ``scheduler="tcp://host:port"`` runs the samples as tasks on a Dask
cluster (:mod:`bevclassic.dist`); this process stays the only writer.

Parallel: ``workers > 1`` starts one process pool (``spawn``: a script calling
:func:`evaluate` must guard its entry point with ``if __name__ == "__main__":``); each worker opens the dataset
itself and builds its own localizer. Samples are ordered by (map, window) and
handed out in contiguous chunks, so a worker holds one map window (and the
retriever's index of it) at a time and reuses the index for consecutive samples
that share the window. Workers exit when this process dies, however it dies
(parent-death signal on Linux, a watchdog of the parent pid elsewhere).
"""
from __future__ import annotations

import contextlib
import json
import math
import numbers
import os
import sys
import time
import traceback
import unicodedata
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np

from ._checks import is_finite_number
from ._io import (FolderLock, atomic_write_bytes, atomic_write_text, check_out_dir, entries_besides_locks, json_loads,
                  MAX_LINE_BYTES, listing, raw_lines, read_jsonl)
from .dataset import Dataset, Sample, unread_classes_problem
from .predictions import DIGEST_KEY, Prediction, PredictionWriter, read_predictions
from .errors import ConfigError, DatasetError, InputError, WorkerDiedError

__all__ = ["EvalRun", "evaluate", "to_prediction", "run_summary", "order_by_window", "is_error",
           "check_run_folder", "read_run_config", "is_run_config", "versions", "pool_map", "one_thread_per_worker",
           "die_with_parent", "stop_workers", "MAX_CELL_SCORES", "TOP_CELLS"]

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
    retried: int = 0  # of ``new``: samples whose earlier line was an error, run again
    segmenters: dict = field(default_factory=dict)  # segmenter -> samples of the run it serves
    notes: tuple[str, ...] = ()  # things the caller may want to tell the user
    errors: int = 0   # samples of the run whose line is an error (raised), not a decline
    samples: int = 0  # samples of the run (after ``limit``)

    def __repr__(self) -> str:
        # a summary, as LocalizationResult's: the dataclass's own repr printed every split and reliability bin of
        # metrics (10,000 characters for a notebook cell); the numbers are in .metrics and report.md
        overall = (self.metrics.get("splits") or {}).get("overall") or {}
        r2 = (overall.get("recall_m") or {}).get("2")
        med = overall.get("median_error_m")
        parts = [f"out={str(self.out)!r}", f"samples={self.samples}", f"new={self.new}", f"skipped={self.skipped}"]
        parts += [f"{k}={v}" for k, v in (("retried", self.retried), ("errors", self.errors)) if v]
        if r2 is not None:
            parts.append(f"R@2m={100 * r2:.1f}%")
        if med is not None:
            parts.append(f"median_error={med:.2f} m")
        return f"EvalRun({', '.join(parts)}, wall {self.wall_s:.1f} s, {len(self.files)} file(s))"


def _round(v: float, nd: int = 5):
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


#: grids up to this many cells write every cell's score on each prediction line (the paper's
#: 10 x 10 and the 20 x 20 of a 1 km window); larger ones only their ``TOP_CELLS`` best
MAX_CELL_SCORES = 400
TOP_CELLS = 25


def to_prediction(sample_id: str, result, *, time_s: float, cpu_s: float, calibrated: bool = True) -> Prediction:
    """A :class:`~bevclassic.localizer.LocalizationResult` -> one predictions.jsonl line.

    Besides the format's keys the line carries (ignored by other readers): ``reason``
    (when not ok), ``confidence``, ``margin``, ``frames``, ``rank`` (retrieval rank of
    the winning candidate), ``cpu_s``, ``stage_s`` (per-stage wall seconds) and
    ``cell_scores`` (the coarse grid's best score per cell, rows north->south, ``null``
    where not evaluated) for the score heat maps. On grids of more than ``MAX_CELL_SCORES``
    cells (a whole city) the line carries ``top_cells`` instead: ``[row, col, score]`` of the
    ``TOP_CELLS`` best cells, best first. :func:`evaluate` adds ``segmenter`` when the
    configured segmenter picks one per sample (``auto``). Without ``calibrated`` (a localizer
    with ``calibration: none``) the line carries no ``p_2m``: the format's "absent, not zero", so
    no integrity metric is computed from a probability nobody estimated.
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
    if cs.size <= MAX_CELL_SCORES:
        extra["cell_scores"] = [[_round(v, 4) for v in row] for row in cs]
    else:  # a whole-city grid: a line per sample must stay small
        flat = np.where(np.isfinite(cs), cs, -np.inf).ravel()
        top = np.argsort(-flat, kind="stable")[:TOP_CELLS]
        extra["top_cells"] = [[int(i // cs.shape[1]), int(i % cs.shape[1]), _round(flat[i], 4)]
                              for i in top if np.isfinite(flat[i])]
    # a declined sample keeps its best pose (format: ok false, judged as a miss by the paper's
    # metrics, and by the integrity metrics through its low p_2m)
    from .integrity import best_pose

    pose = result.pose if result.ok else best_pose(result)
    if pose is not None and not all(math.isfinite(v) for v in (pose.x, pose.y, pose.yaw)):
        pose = None
    return Prediction(sample_id, result.cell, pose,
                      score=_round(result.score) or 0.0, ok=bool(result.ok), time_s=_round(time_s) or 0.0,
                      # unrounded: a threshold decides on the line as the localizer decided on the result
                      # (0.89996 written as 0.9 was covered at 0.9 while localize said REJECT)
                      extra=extra, p_2m=float(result.p_2m) if calibrated and result.p_2m is not None else None,
                      hypotheses=tuple(result.hypotheses))


def _failed_prediction(sample_id: str, reason: str, *, time_s: float, cpu_s: float,
                       calibrated: bool = True) -> Prediction:
    return Prediction(sample_id, None, None, score=0.0, ok=False, time_s=round(time_s, 5),
                      extra={"reason": reason, "cpu_s": round(cpu_s, 5)}, p_2m=0.0 if calibrated else None)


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


#: reason prefix of a sample that raised (retried on resume), as opposed to a declined one
ERROR_PREFIX = "error: "

# --- per-process state (worker or the main process when workers == 1) -----------------
_STATE: dict = {}


def _open_state(dataset_dir: str, config: dict, allow_outside: bool = False, localizer=None, dataset=None) -> dict:
    """The dataset and localizer one process (or one Dask worker thread) localizes with (``localizer``:
    one the caller built for ``config``, else one built here; ``dataset``: the caller's open Dataset of
    ``dataset_dir``, else one opened here)."""
    from .localizer import Localizer

    try:
        import cv2

        cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would fight them
    except Exception:  # noqa: BLE001 - threading tweak only
        pass
    return {"dataset": dataset if dataset is not None else Dataset(dataset_dir, allow_outside=allow_outside),
            "localizer": localizer if localizer is not None else Localizer(config)}


@contextlib.contextmanager
def _cv2_threads_kept():
    """Put OpenCV's thread count back as it was on leaving: :func:`_open_state` sets one thread, which a
    pool or Dask worker keeps, but an in-process run must not leave the caller's OpenCV single-threaded."""
    try:
        import cv2

        threads = cv2.getNumThreads()
    except Exception:  # noqa: BLE001 - as _open_state: no OpenCV, nothing to restore
        cv2 = None
    try:
        yield
    finally:
        if cv2 is not None:
            cv2.setNumThreads(threads)


def _init_state(dataset_dir: str, config: dict, allow_outside: bool = False, localizer=None, dataset=None) -> None:
    _STATE.clear()
    _STATE.update(_open_state(dataset_dir, config, allow_outside, localizer, dataset))


def _init_worker(dataset_dir: str, config: dict, allow_outside: bool = False,
                 limits: Mapping[str, str] | None = None) -> None:
    """Pool initializer (after :func:`pool_map` tied the worker's life to the parent's): take the parent's
    limits (``limits.overrides``), then open the state."""
    os.environ.update(limits or {})  # this process is ours: its environment carries them to every reader
    from ._malloc import keep_large_buffers

    keep_large_buffers()  # and its allocator: large buffers reused, not mapped anew per query
    _init_state(dataset_dir, config, allow_outside)


def die_with_parent(parent_pid: int, poll_s: float = 0.5) -> None:
    """Make this process exit when ``parent_pid`` goes, even by SIGKILL (which gives the
    parent no chance to stop its pool): the kernel's parent-death signal on Linux, and a
    daemon thread watching the parent pid everywhere (also covers a parent that died
    before the prctl call)."""
    import signal
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):  # no libc symbol: the watchdog still works
            pass

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(poll_s)

    threading.Thread(target=watch, name="bevclassic-parent-watchdog", daemon=True).start()


def _localize_one(sample_id: str, state: dict | None = None) -> Prediction:
    state = _STATE if state is None else state
    ds: Dataset = state["dataset"]
    loc = state["localizer"]
    from .integrity import estimates_p_2m

    t0, c0 = time.perf_counter(), time.process_time()
    # calibration "none": no p_2m on the line (a 0 written there was read as a probability: ECE 0.8)
    calibrated = estimates_p_2m(loc.config)
    try:
        sample = ds[sample_id]
        result = loc.localize_sample(ds, sample)
        pred = to_prediction(sample_id, result, time_s=time.perf_counter() - t0,
                             cpu_s=time.process_time() - c0, calibrated=calibrated)
        from .stages import ChoosesPerSample

        if isinstance(loc.segmenter, ChoosesPerSample):  # a segmenter that picks one per sample (``auto``)
            pred.extra["segmenter"] = loc.segmenter.chosen(sample)
        if sample.pose is not None:  # where the search met and lost the truth, after the fact (the report's counts)
            from .diagnosis import brief, window_search_verdict

            pred.extra["diagnosis"] = brief(window_search_verdict(result, sample.pose, ds.grid(sample)))
        return pred
    except Exception as exc:  # noqa: BLE001 - one bad sample must become ok:false, not end the run
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        name = type(exc).__name__
        if name == "error":  # OpenCV's class: the reason read "error: error: OpenCV(...) ..."
            name = f"{type(exc).__module__}.{name}"
        return _failed_prediction(sample_id, f"{ERROR_PREFIX}{name}: {exc}{where}",
                                  time_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0,
                                  calibrated=calibrated)


def is_error(pred: Prediction) -> bool:
    """True for a line written because localizing raised (worth re-trying), not a decline."""
    return not pred.ok and str(pred.extra.get("reason", "")).startswith(ERROR_PREFIX.strip())


# --- run folder -------------------------------------------------------------------------
def versions() -> dict[str, str]:
    """Versions of the libraries a run's numbers depend on (optional ones when installed)."""
    from importlib.metadata import PackageNotFoundError, version

    from . import __version__

    out = {"bevclassic": __version__}
    for name in ("numpy", "scipy"):
        out[name] = version(name)
    try:
        import cv2

        out["opencv"] = cv2.__version__
    except ImportError:
        pass
    for name in ("open3d", "torch", "pyproj", "osmium", "dask", "distributed"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


#: the prefix of the p_2m table entries in a run's recorded versions
P2M_TABLE = "p_2m table "


def p2m_tables(config: Mapping) -> dict[str, str]:
    """``{"p_2m table NAME": short sha1}`` of the p_2m table files a localizer config uses (none for
    ``calibration: none``). They are refitted between sessions under one name: a run resumed across a
    refit mixes two calibrations in one ECE, so :func:`evaluate` records them beside the versions."""
    import hashlib

    from .integrity import table_paths, table_segmenters
    from .localizer import LocalizerConfig

    cfg = LocalizerConfig.from_mapping(config)
    # segmenter auto takes a sensor BEV's p_2m from the lidar family's table: both may serve a run
    paths = list(dict.fromkeys(p for seg in table_segmenters(cfg) for p in table_paths(cfg, seg) if p is not None))
    return {f"{P2M_TABLE}{p.name}": hashlib.sha1(p.read_bytes()).hexdigest()[:12] for p in paths if p.is_file()}


def is_run_config(record) -> bool:
    """Whether ``record`` (a parsed JSON value) is what :func:`evaluate` writes into a run folder's config.json:
    an object with the run's ``localizer`` options and its ``dataset``."""
    return isinstance(record, Mapping) and isinstance(record.get("localizer"), Mapping) and "dataset" in record


def _config_record(path: Path) -> tuple[object, str]:
    """(the JSON value of the config.json ``path``, "") or (None, why it is no record of a run). A byte-order
    mark (an editor's) is read past; OSError is the caller's."""
    try:
        record = json_loads(path.read_text(encoding="utf-8-sig"))
    except (ValueError, RecursionError) as e:  # torn, hand-edited, not text (UnicodeDecodeError), nested deep
        return None, f"not JSON: {type(e).__name__}"
    return record, ("" if isinstance(record, dict) else f"a JSON {type(record).__name__}, not an object")


def read_run_config(folder: str | Path) -> dict | None:
    """The record of the eval run in ``folder`` (its config.json: ``localizer``, ``dataset``, ``preset`` ...),
    or None when the folder holds none: no config.json, one that is not a regular file (opening a FIFO there
    waited for a writer, for ever), cannot be read, or is not such a record (:func:`is_run_config`). The one
    reader of a run folder's config.json: the dataset reader (a run folder given as a dataset), the run-folder
    check and ``--preset RUN_FOLDER`` apply its rule."""
    path = Path(folder) / CONFIG_FILE
    if not path.is_file():
        return None
    try:
        record, why = _config_record(path)
    except OSError:
        return None
    return record if not why and is_run_config(record) else None


def _is_run_folder(out: Path) -> bool:
    return read_run_config(out) is not None or (out / PREDICTIONS_FILE).is_file()


def check_run_folder(out: str | Path) -> None:
    """Refuse an existing, non-empty folder that is not a bevclassic run folder (its files
    would be overwritten: someone's report.md, metrics.json ...)."""
    out = Path(out)
    if not out.is_dir():
        return
    entries = entries_besides_locks(out)  # a lock file alone is a run (of any command) stopped before it wrote
    if entries and not _is_run_folder(out):
        raise InputError(f"folder is not empty and is not a bevclassic run folder (no {CONFIG_FILE} of a "
                         f"run, no {PREDICTIONS_FILE}; it holds {listing(entries)}); use a new or empty folder",
                         file=out)
    pred = out / PREDICTIONS_FILE
    if pred.is_symlink():  # appended to (and its torn tail cut) in place: through a link, another run's file
        raise InputError(f"is a symbolic link (to {os.readlink(pred)}); eval appends to its run's predictions "
                         f"in place, so it would write into that file: copy it here instead", file=pred)


def _check_config(out: Path, record: dict) -> tuple[list[str], dict]:
    """Refuse a run folder holding another config; write ours. Returns notes (library
    versions that changed since the folder's earlier part ran: reported, not refused) and the record written
    (with what it keeps of the folder's earlier one: ``earlier_versions``, ``foreign_lines``)."""
    path = out / CONFIG_FILE
    notes: list[str] = []
    if path.is_file():
        old, why = _config_record(path)
        if why:
            old = None
            pred = out / PREDICTIONS_FILE
            if pred.is_file() and pred.stat().st_size:  # whose predictions are they? unknown: never mixed in
                raise ConfigError(f"{path} cannot be read ({why}), so nothing tells which dataset and config "
                                  f"wrote {pred.name}; resuming could mix results. Use a new --out folder (or "
                                  f"delete {CONFIG_FILE} to take {pred.name} as this run's)")
        if old is not None and old.get("dataset") == record["dataset"] and not old.get("options_resolved") and (
                _recorded_before_resolving(old.get("localizer"), record["localizer"])):
            notes.append(f"{path} was written before bevclassic recorded every stage option: its earlier lines are "
                         "taken as run with today's defaults, which it cannot confirm")
        elif old is not None and (old.get("localizer") != record["localizer"]
                                  or old.get("dataset") != record["dataset"]):
            raise ConfigError(f"{out} holds a run with a different dataset or localizer config "
                              f"(see {path}); resuming would mix results. Use a new --out folder.")
        before = old.get("versions") if old is not None else None
        # a key the folder never recorded (a run folder older than its p_2m table hashes) tells
        # nothing about what wrote its lines: only keys both records hold can have changed
        changed = ([f"{k} {before[k]} -> {record['versions'][k]}"
                    for k in sorted(set(before) & set(record["versions"])) if before[k] != record["versions"][k]]
                   if isinstance(before, dict) else [])
        # a p_2m table the folder's record lacks where it lists others: the run now reads a table its earlier
        # lines did not (session 23: auto's sensor BEVs read lidar.json)
        if isinstance(before, dict) and any(k.startswith(P2M_TABLE) for k in before):
            changed += [f"{k} (not read before) -> {record['versions'][k]}" for k in sorted(record["versions"])
                        if k.startswith(P2M_TABLE) and k not in before]
        if changed:
            notes.append(f"library versions or p_2m tables changed since this run folder was started (its earlier "
                         f"lines were written with the old ones): {', '.join(changed)} "
                         f"(earlier versions kept in {CONFIG_FILE} under earlier_versions)")
            record = dict(record, earlier_versions=list(old.get("earlier_versions") or []) + [before])
        elif old is not None and old.get("earlier_versions"):
            record = dict(record, earlier_versions=old["earlier_versions"])
        if old is not None and old.get("foreign_lines"):  # the folder's first eval's mark (evaluate)
            record = dict(record, foreign_lines=True)
    atomic_write_text(path, json.dumps(record, indent=2, allow_nan=False) + "\n")
    return notes, record


def _recorded_before_resolving(old, new: Mapping) -> bool:
    """Whether a run folder's recorded localizer ``old``, written before records held every stage option (options
    as given; such a record lacks ``options_resolved``), resolves today to ``new``."""
    from .localizer import LocalizerConfig

    if not isinstance(old, Mapping) or old == new:
        return False
    try:
        return LocalizerConfig.from_mapping(old).resolved() == new
    except ConfigError:
        return False


def _holds_foreign_lines(path: Path) -> bool:
    """Whether a predictions file holds a line bevclassic did not write (its lines carry ``DIGEST_KEY``): a text
    scan that stops at the first such line, and reads no line as JSON, so a bad line cannot stop it."""
    key = f'"{DIGEST_KEY}"'.encode()
    for _, line in raw_lines(path):  # lines read up to the readers' cap: a 400 MB line took 895 MB here
        if len(line) > MAX_LINE_BYTES or (not line.isspace() and key not in line):  # read_jsonl names a long one
            return True
    return False


def _drop_lines(path: Path, ids: set[str]) -> None:
    """Rewrite predictions.jsonl atomically without the lines of ``ids``; every other line is
    kept byte for byte. A kill at any moment leaves the old file or the new one."""
    drop = {line for line, obj in read_jsonl(path) if isinstance(obj, dict) and obj.get("id") in ids}
    with open(path, "rb") as f:
        kept = [text for i, text in enumerate(f, 1) if i not in drop]
    atomic_write_bytes(path, b"".join(kept))


def reads_own_classes(retriever) -> bool:
    """Whether ``retriever`` reads classes of its own (a learned model's, by name: it says what it lacks through
    its ``classes_problem``) rather than picking layers by :data:`bevclassic.raster.CLASSES`."""
    from .stages import ReadsOwnClasses

    return isinstance(retriever, ReadsOwnClasses)


def _check_map_resolutions(ds: Dataset, samples: Sequence[Sample], cfg: dict, outcome: str) -> None:
    """Stop before any work when a map's pixel does not divide the resolutions the retriever block-averages the
    map to (a 0.3 m/px map against the pyramid's 4 / 2 / 1 m levels: "valid", then every sample an error row
    that named no file). Read from each map's sidecar, the PNG not decoded."""
    from .registry import map_resolutions
    from .retrieval._features import block_factor

    levels = map_resolutions(cfg)
    if not levels:
        return
    seen: set[str] = set()
    for s in samples:
        if s.map in seen:
            continue
        seen.add(s.map)
        res = ds.map_frame(s.map, sample=s).resolution
        bad = []
        for r in levels:  # the rule the retriever's map canvas applies (every sample failed on it before)
            try:
                block_factor(r, res, "map")
            except InputError:
                bad.append(r)
        if bad:
            raise DatasetError(f"map {s.map!r} is at {res:g} m/px, which does not divide the "
                               f"{', '.join(f'{r:g}' for r in bad)} m/px retriever '{cfg['retriever']['name']}' "
                               f"averages it to; {outcome}. Resample the map to 0.5 m/px (or another divisor of "
                               "those)",
                               file=ds.root / str(Path(s.map).with_suffix(".json")), key="resolution_m")


def _preflight(ds: Dataset, samples: Sequence[Sample], cfg: dict, *,
               outcome: str = "nothing was localized", retriever=None) -> dict[str, int]:
    """Stop before any work when the segmenter cannot run on the samples (a dataset without
    sensors under ``--preset fusion``), or ``retriever`` cannot read the dataset's classes or score their grids
    (a learned model of other classes or cells: its ``classes_problem`` / ``grid_problem``); returns {segmenter
    used: samples}. ``validate --preset`` runs the same check (``outcome``: what the refusal means there)."""
    from .segmentation.auto import plan

    name = cfg["segmenter"]["name"]
    counts, lacking, needs = plan(name, samples)
    _check_map_resolutions(ds, samples, cfg, outcome)
    if lacking:
        first = lacking[0]
        raise DatasetError(f"segmenter '{name}' needs {needs}, which {len(lacking)} of {len(samples)} "
                           f"sample(s) lack (first: id {first.id!r}); {outcome}. Pick a "
                           f"segmenter that fits the data, e.g. --set segmenter.name=auto",
                           file=ds.root / "samples.jsonl", line=first.line, key="sensors")
    from .stages import FixedGrid

    problem = retriever.classes_problem(ds.classes) if reads_own_classes(retriever) else None
    if problem:
        raise DatasetError(f"retriever '{cfg['retriever']['name']}': {problem}; {outcome}",
                           file=ds.root / "dataset.json", key="classes")
    if isinstance(retriever, FixedGrid):
        grid_problem = retriever.grid_problem
        problems = []
        for s in samples:
            try:
                problem = grid_problem(ds.grid(s))
            except DatasetError:  # a window the reader refuses: said by the dataset checks themselves
                continue
            if problem:
                problems.append((s, problem))
        if problems:
            first, problem = problems[0]
            raise DatasetError(f"retriever '{cfg['retriever']['name']}': {problem}, for {len(problems)} of "
                               f"{len(samples)} sample(s) (first: id {first.id!r}); {outcome}",
                               file=ds.root / "dataset.json", key="grid_cells")
    return counts


def evaluate(dataset_dir: str | Path, out: str | Path, config: Mapping | None = None, *,
             label: str | None = None,
             workers: int = 1, limit: int | None = None, plots: bool = True,
             on_result: Callable[[Prediction], None] | None = None,
             on_start: Callable[[int, int], None] | None = None,
             on_note: Callable[[str], None] | None = None,
             scheduler: str | None = None, allow_outside_paths: bool = False) -> EvalRun:
    """Localize every sample of a dataset and score the run.

    Parameters
    ----------
    dataset_dir : path of a format-v1 dataset (or a :class:`~bevclassic.dataset.Dataset`).
    out : run folder (created; a non-empty folder that is not a run folder is refused).
    config : mapping for :class:`~bevclassic.localizer.LocalizerConfig` (already resolved,
        e.g. by :func:`bevclassic.presets.resolve`), or a :class:`~bevclassic.localizer.Localizer`
        (its config); None = the CLI's default preset.
    label : preset name recorded in config.json and the report (default: the default
        preset's name without ``config``, else "custom").
    workers : processes; 1 runs in this process. At most the CPUs available (more are
        capped, with a note).
    limit : only the first ``limit`` samples of samples.jsonl (>= 1; None: every sample).
    plots : write the PNG plots (needs matplotlib).
    on_result : called with each new prediction as it is written (progress bars).
    on_start : called once with (samples to run now, samples already done).
    on_note : called with one-line remarks worth telling the user (a stale lock taken
        over, errors being retried, library versions or p_2m tables changed since the folder was started).
    scheduler : address of a Dask scheduler (``tcp://host:port``): run the samples there
        (:mod:`bevclassic.dist`, needs the ``dist`` extra) instead of locally.
    allow_outside_paths : accept sample paths outside the dataset folder (absolute, or
        through ``..``), as dataset.json's ``"allow_outside_paths": true`` does.
    """
    args = _check_arguments(dataset_dir, config, label=label, workers=workers, limit=limit, plots=plots,
                            hooks={"on_result": on_result, "on_start": on_start, "on_note": on_note},
                            scheduler=scheduler, allow_outside=allow_outside_paths)
    cfg, label, workers = args.cfg, args.label, args.workers
    note = on_note or (lambda text: None)
    out = check_out_dir(out, option="out")  # a file there was "[Errno 17] File exists" (as the CLI's --out check)
    ds = Dataset(args.dataset_dir, allow_outside=args.allow_outside)
    samples = ds.samples[:args.limit] if args.limit is not None else list(ds.samples)
    from .registry import query_resolutions

    ds.preflight(samples, query_resolutions_m=query_resolutions(cfg))  # dataset-wide errors stop the run
    segmenters = _preflight(ds, samples, cfg, retriever=args.retriever)
    check_run_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []

    def tell(text: str) -> None:
        notes.append(text)
        note(text)

    index_cache = _IndexCache(ds, args.retriever)
    for text in _dataset_notes(ds, args.retriever, index_cache):
        tell(text)
    with FolderLock(out) as lock:
        if lock.took_over_text:
            tell(lock.took_over_text)
        cpus = available_cpus()
        if workers > cpus and scheduler is None:
            # localizing is CPU-bound: more processes than CPUs gain nothing, and each costs an
            # interpreter with its map (~150 MB); 10**6 would start one per chunk
            tell(f"workers {workers}: using {cpus}, the CPUs available to this process")
            workers = cpus
        for tmp in out.glob(".*.tmp"):  # a rewrite killed before its replace; we are the only writer
            tmp.unlink()
        from . import __version__

        # a folder holding predictions and no config.json: its lines are taken as this run's (the documented way
        # to score another tool's predictions), so which of them this run did not write is said below
        foreign = not (out / CONFIG_FILE).exists()
        # metrics.json of this call carries the same id: an earlier call's metrics (and report) beside this
        # call's config.json, or a call stopped while it drew its plots, did read as a finished run
        call = {"id": uuid.uuid4().hex[:16], "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        pred_path = out / PREDICTIONS_FILE
        record = {"preset": label, "localizer": cfg, "options_resolved": True, "call": call,
                  "dataset": str(Path(args.dataset_dir).resolve()), "limit": args.limit, "bevclassic": __version__,
                  "versions": {**versions(), **p2m_tables(cfg)}}
        if foreign and pred_path.is_file() and _holds_foreign_lines(pred_path):
            # marked in the same write as the config: a first call stopped before it read those lines (a bad
            # line, a Ctrl-C) left a config.json without the mark, and later calls scored them as this preset's
            record["foreign_lines"] = True
        said, record = _check_config(out, record)
        for text in said:
            tell(text)
        digests = {s.id: ds.digest(s) for s in samples}
        retry = _reconcile(pred_path, ds, digests, foreign=foreign, label=label, tell=tell)
        writer = PredictionWriter(pred_path, digests=digests, guard=lock.check)
        t0 = time.perf_counter()
        try:
            done = {k for k in writer.done if k in digests}
            todo = [s for s in order_by_window(ds, samples) if s.id not in done]
            if on_start is not None:
                on_start(len(todo), len(done))
            _run_samples(ds, cfg, [s.id for s in todo], writer, workers=workers, scheduler=scheduler,
                         localizer=args.given, on_result=on_result)
        finally:
            writer.close()
        wall = time.perf_counter() - t0
        if todo:
            for text in _unsaved_indexes(index_cache, [s.map for s in todo]):
                tell(text)

        preds = read_predictions(pred_path)
        files = finish_run(out, ds, preds, ids=[s.id for s in samples], label=label, config=cfg,
                           plots=plots, wall_s=wall, workers=workers, new=len(todo), call=call["id"],
                           foreign=bool(record.get("foreign_lines")))
    metrics = json.loads((out / METRICS_FILE).read_text(encoding="utf-8"))
    errors = [preds[s.id] for s in samples if s.id in preds and is_error(preds[s.id])]
    for text in _after_run_notes(metrics, errors, len(samples), frames=cfg.get("frames", 1)):
        tell(text)
    return EvalRun(out, metrics, len(todo), len(done), wall, tuple(files), retried=len(retry),
                   segmenters=segmenters, notes=tuple(notes), errors=len(errors), samples=len(samples))


@dataclass(frozen=True)
class _Arguments:
    """:func:`evaluate`'s arguments, checked (:func:`_check_arguments`)."""

    dataset_dir: str | Path
    cfg: dict  # the resolved localizer config, as config.json records it
    label: str
    given: object  # the Localizer the caller gave (an in-process run localizes with it), or None
    retriever: object
    limit: int | None
    workers: int
    allow_outside: bool


def _check_arguments(dataset_dir, config, *, label, workers, limit, plots, hooks: Mapping, scheduler,
                     allow_outside: bool) -> _Arguments:
    """Every argument of :func:`evaluate` checked before any file is touched, the config resolved (None: the
    CLI's default preset) and its stages built once (an unknown stage or option raises here, not inside a pool
    worker); ConfigError names the argument."""
    from .localizer import Localizer, LocalizerConfig

    if scheduler is not None:  # a malformed address or a missing extra is said before any work
        from .dist import check_scheduler_address, require_distributed

        check_scheduler_address(scheduler)
        require_distributed()
    if config is None:
        from .presets import resolve

        default_label, config = resolve(None)
        label = label or default_label
    # what a test suite has at hand: its bc.Dataset ("expected str, bytes or os.PathLike object, not
    # Dataset") and its bc.Localizer ("expected a mapping of options, got <...Localizer object at 0x...>")
    if isinstance(dataset_dir, Dataset):
        allow_outside = allow_outside or dataset_dir.allow_outside
        dataset_dir = dataset_dir.root
    # a Localizer given is the one an in-process run localizes with (the demo builds one to check its
    # preset; it was built twice more here)
    given = config if isinstance(config, Localizer) else None
    if given is not None:
        config = config.config.to_mapping()
    if label is not None and (not isinstance(label, str) or (label and not label.strip())
                              or any(unicodedata.category(c) in ("Cc", "Zl", "Zp") for c in label)):
        # a line break split report.md's title and eval-compare's row; 5 went into config.json as a number
        raise ConfigError(f"label must be a name on one line (no control characters), got {label!r:.60}")
    if not isinstance(plots, bool):  # plots="no" drew them
        raise ConfigError(f"plots must be True or False, got {plots!r:.40}")
    for name, hook in hooks.items():
        if hook is not None and not callable(hook):  # on_result=5 raised TypeError after the first sample
            raise ConfigError(f"{name} must be a function (or None), got {hook!r:.40}")
    if isinstance(config, str):  # "expected a mapping of options, got 'accurate'" said what, not how
        raise ConfigError(f"config must be a mapping of localizer options, got the string {config!r:.60}; a preset "
                          f"by name is bc.preset({config!r:.40}) (or presets.resolve for a JSON file)")
    if isinstance(config, os.PathLike):  # a preset file: "expected a mapping of options, got PosixPath(...)"
        raise ConfigError(f"config must be a mapping of localizer options, got the path {str(config)!r}; a "
                          f"preset file is bevclassic.presets.resolve({str(config)!r})[1]")
    cfg = LocalizerConfig.from_mapping(config).resolved()  # every option written out, as config.json records it
    label = label or _preset_named(cfg) or "custom"
    # unknown stages / stage options raise here, not inside a pool worker (the stages are not kept)
    retriever = (given if given is not None else Localizer(cfg)).retriever
    # numbers.Integral: a count computed with numpy (np.int64(2)) is a whole number too
    # >= 1, as the CLI's --limit: 0 wrote a report of dashes and said nothing
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, numbers.Integral) or limit < 1):
        raise ConfigError(f"limit must be a whole number >= 1 (or None: every sample), got {limit!r}")
    if isinstance(workers, bool) or not isinstance(workers, numbers.Integral) or workers < 1:
        raise ConfigError(f"workers must be >= 1 (a whole number), got {workers!r}")
    check_limits()  # a bad limit in the environment: one error here, not every sample's
    return _Arguments(dataset_dir, cfg, label, given, retriever, None if limit is None else int(limit), int(workers),
                      allow_outside)


def _dataset_notes(ds: Dataset, retriever, cache: _IndexCache) -> list[str]:
    """What to tell before the run about the dataset and the retriever's map index cache: classes the retriever
    does not read, a cache that cannot be written, an index of a map cached for another config."""
    notes = []
    # a retriever that reads classes of its own (a learned model's, whatever they are called) says what it lacks
    # through its classes_problem (_preflight); the others pick layers by raster.CLASSES. Told by the stage, not
    # by the preset's name: a user's preset of the learned retriever was given the note of the others
    unread = None if reads_own_classes(retriever) else unread_classes_problem(ds.classes)
    if unread:  # said first: a run of 0 % would otherwise read as the localizer's failure
        notes.append(str(DatasetError(unread, file=ds.root / "dataset.json", key="classes")))
    if cache.unusable:  # the index is then built in memory by each process, on every run: said, not silent
        notes.append(cache.unusable)
    elif cache.saved:
        notes.extend(_index_of_other_config(cache))
    return notes


def _reconcile(pred_path: Path, ds: Dataset, digests: Mapping[str, str], *, foreign: bool, label: str,
               tell: Callable[[str], None]) -> set[str]:
    """Bring the run folder's earlier predictions in line with the samples to run now (``digests``: {id:
    :meth:`~bevclassic.dataset.Dataset.digest`}): the lines of samples whose earlier run ended in an error, or
    whose sample changed since, are dropped (to be localized again); what was found is told. Returns the ids
    re-tried for an error."""
    if not pred_path.exists():
        return set()
    earlier = read_predictions(pred_path, repair_torn_tail=True)
    from .metrics import predictions_of_no_sample

    gone = predictions_of_no_sample(ds, earlier)
    if gone:  # a dataset shrunk since: scored by nobody (metrics.score_files scores it with ids=)
        first = gone[0]
        tell(f"{len(gone)} line(s) of {PREDICTIONS_FILE} name samples the dataset no longer holds (first: "
             f"{first.id}, line {first.source[1] if first.source else '?'}): kept, not scored")
    if foreign:
        taken = sum(1 for k, p in earlier.items() if k in digests and DIGEST_KEY not in p.extra)
        if taken:  # recorded (config.json): the report and eval-compare say it on every later call too
            tell(f"{taken} line(s) of {PREDICTIONS_FILE} were there before this run (the folder had no "
                 f"{CONFIG_FILE}): scored as they are, as if localized by preset {label!r} (the report and "
                 f"{CONFIG_FILE} name this run's config, not what wrote them)")
    retry = {k for k, p in earlier.items() if k in digests and is_error(p)}
    if retry:
        tell(f"re-trying {len(retry)} sample(s) whose earlier run ended in an error")
    # a dataset rewritten in place keeps its ids: an old pose must not be scored against a new
    # truth (lines written before digests existed carry none and are kept)
    changed = {k for k, p in earlier.items() if k in digests and k not in retry
               and p.extra.get(DIGEST_KEY, digests[k]) != digests[k]}
    if changed:
        tell(f"{len(changed)} sample(s) changed since their prediction was written (their samples.jsonl "
             f"line, a file they name, or dataset.json's grid or classes): localizing them again")
    if retry or changed:
        _drop_lines(pred_path, retry | changed)
    return retry


def _run_samples(ds: Dataset, cfg: dict, ids: list[str], writer: PredictionWriter, *, workers: int,
                 scheduler: str | None, localizer, on_result) -> None:
    """Localize the samples ``ids`` (in that order, window-ordered) into ``writer``: on a Dask cluster
    (``scheduler``), in this process (one worker, or one sample; with the caller's ``localizer`` when given,
    OpenCV's thread count put back as it was), or in one process pool."""
    if not ids:
        return
    if scheduler is not None:
        from .dist import run_on_dask

        run_on_dask(scheduler, str(ds.root.resolve()), cfg, ids, writer, on_result, allow_outside=ds.allow_outside)
    elif workers <= 1 or len(ids) <= 1:
        with _cv2_threads_kept():
            # the run's own Dataset: opening it again read samples.jsonl a second time (200,000 samples: 14 s and
            # 310 MB more for `--limit 2`)
            _init_state(str(ds.root), cfg, ds.allow_outside, localizer=localizer, dataset=ds)
            try:
                for sid in ids:
                    pred = _localize_one(sid)
                    writer.write(pred)
                    if on_result:
                        on_result(pred)
            finally:
                _STATE.clear()
    else:
        _run_pool(str(ds.root), cfg, ids, workers, writer, on_result, ds.allow_outside)


def _after_run_notes(metrics: Mapping, errors: Sequence[Prediction], n_samples: int, *, frames: int) -> list[str]:
    """What to tell after the run: an uncalibrated p_2m, samples that ended in an error (the first one's reason),
    samples localized with fewer frames than ``frames``."""
    notes = []
    if metrics.get("p_2m_uncalibrated"):
        notes.append(f"p_2m is not calibrated here: {metrics['p_2m_uncalibrated']}")
    # a sample that raised scores as a miss like a decline: without a word, a broken option or file
    # reads as a bad localizer (every sample 0 %)
    if errors:
        first = errors[0]
        where = f"predictions.jsonl:{first.source[1]}" if first.source else "predictions.jsonl"
        reason = " ".join(str(first.extra.get("reason", ""))[len(ERROR_PREFIX):].split())
        if len(reason) > 300:  # cut mid-word, it read as the whole reason ("... the model does not r")
            reason = f"{reason[:300]}... (cut: the whole reason is in {where})"
        notes.append(f"{len(errors)} of {n_samples} sample(s) ended in an error, not a decline: they score as "
                     f"misses and are re-tried when this command runs again; first: {first.id} ({where}): {reason}")
    fewer = {int(k): n for k, n in metrics["frames_used"].items() if int(k) < frames}
    if fewer:
        notes.append(f"frames={frames}, but {sum(fewer.values())} of {sum(metrics['frames_used'].values())} "
                     f"sample(s) were localized with fewer (at most {max(fewer)}): their history is shorter, a "
                     "history frame cannot reach the query (validate names it), or their BEV is built from "
                     "sensors, into which no history query raster is fused (a lidar BEV accumulates "
                     "sensors.lidar_history up to the segmenter's max_history)")
    return notes


def _preset_named(cfg: Mapping) -> str | None:
    """The name of the built-in preset whose resolved config ``cfg`` is (bc.preset("accurate") passed
    as the config was recorded, reported and compared as "custom"), or None."""
    from .presets import PRESETS, resolve

    for name in PRESETS:
        try:
            if resolve(name)[1] == cfg:
                return name
        except ConfigError:  # a preset whose extra is missing (learned without torch)
            continue
    return None


#: the most preset changes metrics.json lists (``--set`` of a few keys; a JSON file may change many)
MAX_PRESET_CHANGES = 12


def preset_changes(label: str, cfg: Mapping) -> list[str]:
    """``key=value`` (the key as ``--set`` spells it, the value as the resolved config holds it: ``60.0`` for
    ``--set ...=60`` on a float option) of every option in which ``cfg`` differs from the built-in preset
    ``label`` names; [] when it is that preset, or ``label`` names none. A stage of another name is said by its
    name alone (its options are another stage's). A run with ``--set`` is recorded under its preset's name, and
    its report and eval-compare's row read as the preset's own."""
    from .presets import PRESETS, resolve

    if label not in PRESETS:
        return []
    try:
        base = resolve(label)[1]
    except ConfigError:  # a preset whose extra is missing
        return []
    out: list[str] = []

    def defaults(kind: str, name) -> dict | None:
        """A stage's options at their defaults (the fresh Config's), None for a stage this tree cannot build."""
        from . import registry
        from .config import to_mapping

        try:
            return to_mapping(registry.get(kind, name).cls.Config())
        except (ConfigError, TypeError):
            return None

    def derived(kind: str, name, options: dict, o: str) -> bool:
        """Whether option ``o`` holds what the stage's Config derives from the other options (a run's record
        writes it out: the place search's noise table of changed channels is no change of its own)."""
        from .localizer import _stage_options

        try:
            return _stage_options(kind, name, {k: v for k, v in options.items() if k != o}).get(o) == options[o]
        except (ConfigError, KeyError, TypeError, ValueError):
            return False

    def walk(a, b, key: str) -> None:
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            if a.get("name", b.get("name")) != b.get("name"):  # another stage: its name says it
                out.append(f"{key}.name={b.get('name')}")
                return
            for k in sorted(set(a) | set(b), key=str):
                sub = f"{key}.{k}" if key else str(k)
                if k == "options" and key in ("segmenter", "retriever", "aligner"):
                    # each option compared whole (a mapping option such as channels is replaced whole by --set),
                    # an option left out standing for its default on both sides: an option set to its default is
                    # no change, and one derived from another (place_noise from channels) is not listed
                    dflt = defaults(key, b.get("name")) or {}
                    oa, ob = dict(a.get(k) or {}), dict(b.get(k) or {})
                    for o in sorted(set(oa) | set(ob), key=str):
                        va, vb = oa.get(o, dflt.get(o)), ob.get(o, dflt.get(o))
                        if va != vb and not derived(key, b.get("name"), ob, o):
                            out.append(f"{sub}.{o}={vb if isinstance(vb, str) else json.dumps(vb)}")
                    continue
                walk(a.get(k), b.get(k), sub)
        elif a != b:
            out.append(f"{key}={b if isinstance(b, str) else json.dumps(b)}")

    walk(base, cfg, "")
    return out


def check_limits() -> None:
    """Raise :class:`InputError` naming the variable when ``$BEVCLASSIC_INDEX_CACHE_MAX_GB``,
    ``$BEVCLASSIC_MAX_POINTS`` or ``$BEVCLASSIC_MAX_RASTER_MB`` holds no valid limit. They are read
    inside each sample's work, where a bad value became every sample's error row (a run of misses)."""
    from .lidar.io import max_points
    from .mapindex import cache_max_bytes
    from .raster import max_raster_mb

    cache_max_bytes()
    max_points()
    max_raster_mb()


class _IndexCache:
    """The map index cache as a run sees it, looked at once for the notes before the run and after it: whether
    the run saves map indexes there (a retriever that indexes whole maps, not where every map is a crop of one
    sample: indexed in memory anyway, mapindex.MapIndexStore), why the folder cannot be written ("" when it
    can), and each map's index key, hashed once (a read and SHA-256 of the map's raster and sidecar)."""

    def __init__(self, ds: Dataset, retriever):
        from .mapindex import cache_dir, one_sample_map, samples_per_map, supports_map_index

        self.ds, self.retriever = ds, retriever
        self.folder = cache_dir(ds.root)
        self.uses = samples_per_map(ds.samples)
        self.shared = [m for m in self.uses if not one_sample_map(self.uses, m)]  # the maps whose index is saved
        self.saved = supports_map_index(retriever) and bool(self.shared)
        self.unusable = _unusable_index_cache(ds) if self.saved else ""
        self._keys: dict[str, str] = {}

    def shared_of(self, maps: Sequence[str], max_maps: int) -> list[str]:
        """The first ``max_maps`` of ``maps`` (in order, each once) whose index is saved."""
        shared = set(self.shared)
        return [m for m in dict.fromkeys(maps) if m in shared][:max_maps]

    def key(self, map_rel: str) -> str:
        from .mapindex import index_key

        if map_rel not in self._keys:
            self._keys[map_rel] = index_key(self.ds.path(map_rel), self.ds.classes, self.retriever)
        return self._keys[map_rel]


def _index_of_other_config(cache: _IndexCache, max_maps: int = 20) -> list[str]:
    """A note per map (of the first ``max_maps`` a saved index serves) whose index the cache holds only for
    another retriever configuration: `bevclassic index` run with another --preset / --set was rebuilt by
    the run without a word (minutes on a city map)."""
    from .mapindex import other_indexes

    if not cache.folder.is_dir():
        return []
    out = []
    for m in cache.shared[:max_maps]:
        png = cache.ds.path(m)
        if not png.is_file():
            continue
        others = other_indexes(cache.folder, m, png, cache.retriever, cache.key(m))
        if others:
            out.append(f"map index of {m}: the cache holds it only for another configuration ({others[0]}"
                       f"{f'; and {len(others) - 1} more' if len(others) > 1 else ''}), so this run builds its "
                       f"own; to build it ahead, run `bevclassic index` with this run's --preset / --set")
    return out


def _unsaved_indexes(cache: _IndexCache, maps: Sequence[str], max_maps: int = 20) -> list[str]:
    """A note per map (of the first ``max_maps``) this run localized on whose index should now be in the cache
    (a map that serves several samples) but is not: its save failed (a full disk), which each process met alone
    and took in its stride (``built-unsaved``), so every run built it again without a word."""
    from .mapindex import cache_file

    if not cache.saved or cache.unusable:  # that one was said before the run
        return []
    out = []
    for m in cache.shared_of(maps, max_maps):
        if cache.ds.path(m).is_file() and not cache_file(cache.folder, m, cache.key(m)).is_file():
            out.append(f"map index of {m}: built, but not saved in {cache.folder} (a full disk? `bevclassic index` "
                       f"says why): the next run builds it again")
    return out


def _unusable_index_cache(ds: Dataset) -> str:
    """Why the map index cache folder cannot be written ("" when it can): BEVCLASSIC_INDEX_CACHE
    naming a file, a read-only dataset folder."""
    from ._io import dangling_link, nearest_existing
    from .mapindex import cache_dir

    folder = cache_dir(ds.root)
    base = nearest_existing(folder)
    if folder.exists() and not folder.is_dir():
        why = "it is a file"
    elif dangling_link(folder):  # mkdir fails: every run built the index again, without a word
        why = dangling_link(folder)
    elif not base.is_dir():
        why = f"{base} is a file"
    elif not os.access(base, os.W_OK | os.X_OK):
        why = f"{base} is not writable"
    else:
        return ""
    return (f"the map index cache {folder} cannot be written ({why}): each process builds the map index in memory, "
            f"on every run (set BEVCLASSIC_INDEX_CACHE to a writable folder)")


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, e.g. a batch job's share), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def chunk_ids(ids: list[str], workers: int) -> list[list[str]]:
    """Contiguous chunks of window-ordered ids: each worker stays on one window (and its
    index); small, so that a killed run loses little in-flight work and workers stay
    balanced."""
    size = max(1, min(8, len(ids) // (4 * max(1, workers)) or 1))
    return [ids[i:i + size] for i in range(0, len(ids), size)]


def _localize_chunk(ids: list[str]) -> list[Prediction]:
    return [_localize_one(i) for i in ids]


def stop_workers(ex) -> None:
    """Terminate a pool's worker processes now (interrupt, SIGTERM): waiting for their
    running chunks would keep a killed run alive for many seconds."""
    for proc in list((getattr(ex, "_processes", None) or {}).values()):
        try:
            proc.terminate()
        except Exception:  # noqa: BLE001 - already gone
            pass
    ex.shutdown(wait=True, cancel_futures=True)


@contextmanager
def one_thread_per_worker():
    """While inside: pool workers started now get one BLAS / OpenMP thread each (one process
    per core; their own threads would fight the other workers)."""
    saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    for k in saved:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_pool_process(parent_pid: int, initializer, initargs) -> None:
    die_with_parent(parent_pid)
    if initializer is not None:
        initializer(*initargs)


def pool_map(fn: Callable, items: Sequence, workers: int, *, initializer: Callable | None = None,
             initargs: tuple = (), ordered: bool = True, died: str = "a worker process died") -> Iterator:
    """``fn(item)`` of every item, computed by ``workers`` processes: yielded in the order of ``items``
    (``ordered``) or as they finish. The one process pool of the library and its benchmarks:

    ``spawn``, not fork (fork after OpenCV / BLAS threads ran can deadlock; a script must guard its entry
    point with ``if __name__ == "__main__":``); one BLAS / OpenMP thread per worker; workers that exit when
    this process dies, however it dies (:func:`die_with_parent`, then ``initializer(*initargs)``); two items
    per worker in flight, the rest handed out as they finish (memory stays bounded by the results waiting to
    be yielded); a dead worker raised as :class:`~bevclassic.errors.WorkerDiedError` (the executor, unlike
    ``multiprocessing.Pool``, says so instead of respawning it forever), ``died`` its message; an interrupt
    (or any error) stops the workers at once (:func:`stop_workers`)."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    items = list(items)
    with one_thread_per_worker():
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_pool_process,
                                 initargs=(os.getpid(), initializer, initargs)) as ex:
            queue = iter(enumerate(items))
            pending: dict = {}
            finished: dict[int, object] = {}
            following = 0  # the next index to yield when ordered
            try:
                for k, it in queue:
                    pending[ex.submit(fn, it)] = k
                    if len(pending) >= 2 * workers:
                        break
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in sorted(done, key=pending.get):
                        k = pending.pop(fut)
                        result = fut.result()
                        nxt = next(queue, None)
                        if nxt is not None:
                            pending[ex.submit(fn, nxt[1])] = nxt[0]
                        if not ordered:
                            yield result
                            continue
                        finished[k] = result
                        while following in finished:
                            yield finished.pop(following)
                            following += 1
            except BrokenProcessPool as e:
                raise WorkerDiedError(died) from e
            except BaseException:
                for fut in pending:
                    fut.cancel()
                stop_workers(ex)
                raise


def _run_pool(root: str, cfg: dict, ids: list[str], workers: int, writer: PredictionWriter,
              on_result, allow_outside: bool = False) -> None:
    from .limits import overrides

    died = ("an eval worker process died (out of memory, a crash in a native library, or a script calling "
            "evaluate(workers > 1) without an `if __name__ == '__main__':` guard); finished samples are kept in "
            "predictions.jsonl, re-run to resume")
    # chunks of window-ordered ids: a worker holds one map window (and its index) at a time
    results = pool_map(_localize_chunk, chunk_ids(ids, workers), workers, initializer=_init_worker,
                       initargs=(root, cfg, allow_outside, overrides()), ordered=False, died=died)
    with contextlib.closing(results):  # an error here (a lost lock, a full disk) stops the workers at once
        for preds in results:
            for pred in preds:
                writer.write(pred)
                if on_result:
                    on_result(pred)


def _seconds(v) -> float | None:
    """``v`` as a finite number of seconds, else None (a key of a line this run may not have written)."""
    return float(v) if is_finite_number(v) else None


def _timing(preds: Mapping[str, Prediction], ids: Sequence[str]) -> dict:
    ps = [preds[i] for i in ids if i in preds]
    if not ps:
        return {}
    wall = np.array([p.time_s for p in ps])
    # cpu_s and stage_s are bevclassic's keys, which another tool's line (or a hand-edited one) may hold as
    # anything: "cpu_s": "x" or "stage_s": [1, 2] was a traceback after every sample had been localized
    cpu = np.array([_seconds(p.extra.get("cpu_s")) or np.nan for p in ps], float)
    stages: dict[str, list[float]] = {}
    for p in ps:
        by_stage = p.extra.get("stage_s")
        for k, v in (by_stage.items() if isinstance(by_stage, Mapping) else ()):
            if (sec := _seconds(v)) is not None:
                stages.setdefault(str(k), []).append(sec)
    return {"mean_time_s": float(wall.mean()), "median_time_s": float(np.median(wall)),
            "mean_cpu_ms": float(np.nanmean(cpu) * 1000) if np.isfinite(cpu).any() else None,
            "stage_mean_ms": {k: float(np.mean(v) * 1000) for k, v in stages.items()}}


def finish_run(out: Path, ds: Dataset, preds: Mapping[str, Prediction], *, ids: Sequence[str], label: str,
               config: dict, plots: bool = True, wall_s: float | None = None, workers: int = 1,
               new: int = 0, call: str | None = None, foreign: bool = False) -> list[Path]:
    """Write the plots, report.md and, last, metrics.json (with ``call``, the id config.json records for
    this call) for a run folder from its predictions: a metrics.json of this call says the rest is written.
    ``foreign``: the folder's first eval took lines another tool wrote; metrics.json's ``foreign_lines`` counts
    those still scored (lines without bevclassic's digest)."""
    from . import metrics as M
    from .integrity import estimates_p_2m
    from .report import write_report

    if not estimates_p_2m(config):
        # no p_2m was estimated: lines an older version wrote with "p_2m": 0.0 (and every line from
        # now on, without one) score no integrity metrics
        import dataclasses

        preds = {k: dataclasses.replace(p, p_2m=None, hypotheses=()) for k, p in preds.items()}
    metrics, per_sample = M.score(ds, preds, ids=ids)
    metrics["preset"] = label
    changes = preset_changes(label, config)
    if changes:  # a run with --set was "preset fast" in its report and eval-compare's row, as the preset's own
        more = len(changes) - MAX_PRESET_CHANGES
        metrics["preset_changes"] = changes[:MAX_PRESET_CHANGES] + ([f"... {more} more (config.json)"] if more > 0
                                                                    else [])
    metrics["frames"] = config.get("frames", 1)
    # what top-1x1 / top-3x3 are measured on, and the cells' size over the scored samples (the report
    # sets them beside the paper's 50 m cells; eval-compare notes runs on different grids)
    metrics["grid"] = ds.grid_record(ids)
    used: dict[int, int] = {}  # frames each sample was localized with (its history may be shorter)
    for i in ids:
        n = preds[i].extra.get("frames") if i in preds else None
        if isinstance(n, int) and not isinstance(n, bool):
            used[n] = used.get(n, 0) + 1
    metrics["frames_used"] = {str(k): used[k] for k in sorted(used)}
    metrics["timing"] = _timing(preds, ids)
    # each split's own mean over its scored samples (eval-compare --split showed the run's overall CPU beside a
    # split's numbers, even of a split of 0 samples)
    metrics["timing"]["split_mean_cpu_ms"] = {
        name: _timing(preds, [s.id for s in M._split(per_sample, name)]).get("mean_cpu_ms") for name in M.SPLITS}
    if metrics["splits"]["overall"].get("integrity"):
        from .integrity import uncalibrated_reason
        from .localizer import LocalizerConfig
        from .segmentation.auto import plan

        cfg = LocalizerConfig.from_mapping(config)
        why = uncalibrated_reason(cfg)
        if not why:  # auto chooses per sample: its camera BEVs are rated by a table fitted on none
            cameras = plan(cfg.segmenter.name, [ds[i] for i in ids])[0].get("camera", 0)
            if cameras:
                why = f"{cameras} of {len(ids)} samples: {uncalibrated_reason(cfg, 'camera')}"
        if why:  # the paper's ORB / SIFT baselines: the table's features are the correlation aligner's
            metrics["p_2m_uncalibrated"] = why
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
    from .diagnosis import tally

    # where the misses were lost, over the lines that say (another tool's, or an older eval's, do not)
    counts = tally(preds[i].extra.get("diagnosis") for i in ids if i in preds)
    if counts["n"]:
        metrics["diagnosis"] = counts
    if foreign:
        n = sum(1 for i in ids if i in preds and DIGEST_KEY not in preds[i].extra)
        if n:  # "Evaluation: preset `fast`" of lines fast did not write, said nowhere after the first call
            metrics["foreign_lines"] = n
    if call is not None:
        metrics["call"] = call
    pictures: list[Path] = []
    if plots:
        from .plots import write_plots

        pictures = write_plots(out, per_sample, preds)
    from ._io import remove_stale
    from .plots import PLOT_FILES

    # an earlier call's plot (other samples; --no-plots now) would pass for this run's
    remove_stale(out, set(PLOT_FILES), [p.name for p in pictures])
    report = write_report(out / REPORT_FILE, metrics, config=config, label=label, dataset=str(ds.root),
                          pictures=[p.name for p in pictures])
    # last: a SIGTERM while the plots were drawn left metrics.json without report.md, read as a finished run
    atomic_write_text(out / METRICS_FILE, json.dumps(metrics, indent=2) + "\n")
    return [out / METRICS_FILE, report] + pictures


def run_summary(metrics: dict) -> list[tuple[str, str]]:
    """(name, value) rows of the headline numbers, for the CLI's results table."""
    o = metrics["splits"]["overall"]
    from .report import number_text, pct

    rows = [("samples", str(o["n"])), ("localized (ok)", f"{o['n_ok']}")]
    if metrics.get("n_unscored"):  # "samples 0" alone read as nothing localized on a dataset without truth
        rows.append(("no true pose", f"{metrics['n_unscored']} (localized, not scored: predictions.jsonl)"))
    rows += [("top-1x1", pct(o["top1x1"])), ("top-3x3", pct(o["top3x3"]))]
    rows += [(f"Recall@{k} m", pct(v)) for k, v in o["recall_m"].items()]
    rows += [(f"heading@{k} deg", pct(v)) for k, v in o["heading_recall_deg"].items()]
    med = o["median_error_m"]
    rows.append(("median error", number_text(med, " m")))
    it = o.get("integrity")
    if it:
        at = it["at"]["0.9"]
        # a feature-matching aligner's p_2m: the table was not fitted on its evidence
        mark = " (not calibrated)" if metrics.get("p_2m_uncalibrated") else ""
        rows.append(("p_2m ECE", ("-" if it["ece"] is None else f"{it['ece']:.3f}") + mark))
        rows.append(("p_2m >= 0.9", f"{pct(at['coverage'])} covered, {pct(at['precision'])} within 2 m"))
        rows.append(("sure and wrong", str(it["sure_and_wrong"])))
    d = metrics.get("diagnosis")
    if d and d["n"] > d["found"]:  # where the misses were lost (report.md has the fine stage's steps)
        parts = [f"{d[k]} {k}" for k in ("coarse", "fine", "outside", "declined") if d[k]]
        rows.append(("misses lost by", ", ".join(parts)))
    t = metrics.get("timing") or {}
    if t.get("mean_cpu_ms") is not None:
        from .report import index_build_ms

        index = index_build_ms(metrics)
        rows.append(("CPU per query", f"{t['mean_cpu_ms']:.0f} ms" + (
            f" (with building or loading map indexes, once per map: {index:.0f} ms a query of wall time)"
            if index is not None else "")))
    return rows
