"""What the benchmarks under ``eval/`` share: the sample recipe with its random streams,
the process pool, the markdown table writer and the reproduce / version header.

Running a benchmark. The scripts import ``bevclassic`` like any user and ``_common`` from
their own folder (Python puts a script's folder first on ``sys.path``), so no script edits
``sys.path``. From the repository root::

    PYTHONPATH=. .venv/bin/python eval/bench_retrieval.py --seeds 0-2 --queries 30 --out -

``PYTHONPATH=.`` makes the checkout you stand in the one that is measured: the venv's
editable install points at one checkout (``pip show bevclassic``), and a git worktree is
another. In that checkout itself the prefix changes nothing. The reproduce line each
benchmark writes into its table (:func:`header`) carries the prefix for that reason.

The sample recipe (paper protocol) is town -> drive pose -> 500 m search window (truth
within +-200 m of its centre, 10 x 10 cells) -> ground-truth query rendered at the pose
-> corrupted query. :func:`make_sample` runs all of it; :func:`draw_pose`,
:func:`draw_window` and :func:`render` are its steps for the benchmarks that simulate
sensors instead of corrupting a render. Every step takes its generator explicitly, and
:class:`Streams` names where each comes from: :meth:`Streams.keyed` (one
``sample_rng(seed, index, stream=k)`` per purpose, so sample ``i`` is the same whatever
else is drawn) or :meth:`Streams.shared` (one generator for everything, drawn in recipe
order, as the sequential benchmarks do). The benchmarks keep the streams their committed
tables were made with; the recipe code is one.
"""
from __future__ import annotations

import math
import os
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: the paper's protocol (bevclassic.synth.search_window's defaults)
WINDOW_M = 500.0
MAX_OFFSET_M = 200.0
CELLS = 10
LEVELS = ("clean", "noisy", "hard")

__all__ = ["REPO", "LEVELS", "Streams", "Sample", "SearchWindow", "town", "draw_pose", "draw_window",
           "render", "make_sample", "pool_map", "setup_process", "Column", "markdown_table", "pct", "num",
           "iou_counts", "command_line", "provenance", "header"]


# --- the sample recipe ---------------------------------------------------------------------
class Streams:
    """The random generators one sample draws from, by purpose.

    Purposes: ``pose`` (:func:`draw_pose`), ``window`` (:func:`draw_window`), ``corrupt``
    (per level, :func:`render`) and any others a benchmark names (``extra``, e.g. a seeded
    pose hypothesis). Purposes that share one generator draw from it in the order the
    benchmark calls the steps.
    """

    def __init__(self, pose: np.random.Generator, window: np.random.Generator,
                 corrupt: np.random.Generator | Mapping[str, np.random.Generator] | None = None,
                 extra: Mapping[str, np.random.Generator] | None = None):
        self.pose, self.window = pose, window
        self._corrupt = corrupt
        self.extra = dict(extra or {})

    @classmethod
    def keyed(cls, seed: int, index: int, *, pose: int = 0, window: int = 0,
              corrupt: int | Mapping[str, int] = 1, extra: Mapping[str, int] | None = None) -> "Streams":
        """Each purpose from ``sample_rng(seed, index, stream=k)``; purposes given the same
        ``k`` share one generator (``pose=0, window=0``: the window is drawn after the pose
        from the same stream, as ``bevclassic.synth.write_dataset`` does). ``corrupt``: one
        stream for every level, or level -> stream."""
        from bevclassic.synth.search_window import sample_rng

        made: dict[int, np.random.Generator] = {}

        def gen(k: int) -> np.random.Generator:
            if k not in made:
                made[k] = sample_rng(seed, index, stream=k)
            return made[k]

        c = ({lv: gen(k) for lv, k in corrupt.items()} if isinstance(corrupt, Mapping) else gen(corrupt))
        return cls(gen(pose), gen(window), c, {name: gen(k) for name, k in (extra or {}).items()})

    @classmethod
    def shared(cls, rng: np.random.Generator, *, corrupt: np.random.Generator | None = None) -> "Streams":
        """Pose and window (and corruption unless given) from one generator, in call order."""
        return cls(rng, rng, corrupt if corrupt is not None else rng)

    def corrupt(self, level: str) -> np.random.Generator:
        c = self._corrupt
        if c is None:
            raise ValueError("these streams have no corruption stream")
        if isinstance(c, Mapping):
            if level not in c:
                raise ValueError(f"no corruption stream for level {level!r} (have {sorted(c)})")
            return c[level]
        return c


@dataclass(frozen=True)
class SearchWindow:
    """A search window: its bounds, the map cropped to it and its grid of cells."""

    bounds: tuple[float, float, float, float]
    crop: Any      # MapRaster
    grid: Any      # SearchGrid


@dataclass(frozen=True)
class Sample:
    """One sample of the recipe."""

    town: Any
    pose: Any                   # Pose2D, world frame
    window: SearchWindow
    truth: Any                  # BEVRaster: the ground truth rendered at the pose
    queries: dict = field(default_factory=dict)  # level -> corrupted BEVRaster

    @property
    def true_cell(self) -> tuple[int, int]:
        return self.window.grid.cell_of(self.pose.xy)


def tuning_towns(work: Path, specs: Sequence[str]) -> Iterator[tuple[int, int, int, Path]]:
    """``(seed, side m, queries, dataset)`` of each ``SEED:SIDE_M:QUERIES`` in ``specs``: a noisy
    whole-town dataset under ``work/s<seed>``, written when missing or too short. Tuning scripts
    only: a seed >= 100 (a reporting seed) stops the run."""
    from bevclassic.synth import write_dataset

    for spec in specs:
        try:
            seed, side, n = (int(v) for v in spec.split(":"))
        except ValueError:
            raise SystemExit(f"--towns {spec!r}: expected SEED:SIDE_M:QUERIES, e.g. 20:5000:40") from None
        if seed >= 100:
            raise SystemExit(f"--towns {spec}: seed {seed} is a reporting seed; tuning uses seeds < 100")
        d = Path(work) / f"s{seed}"
        if not (d / "samples.jsonl").is_file() or sum(1 for _ in open(d / "samples.jsonl")) < n:
            write_dataset(d, seed=seed, samples=n, level="noisy", town_size_m=float(side), overwrite=True)
        yield seed, side, n, d


_TOWNS: dict = {}


def town(seed: int, **options):
    """``bevclassic.synth.make_town(seed, **options)``, the last one kept per process (the
    benchmarks walk their samples town by town)."""
    from bevclassic.synth import make_town

    key = (seed, tuple(sorted(options.items())))
    if key not in _TOWNS:
        _TOWNS.clear()
        _TOWNS[key] = make_town(seed, **options)
    return _TOWNS[key]


def draw_pose(town_, rng: np.random.Generator, *, margin_m: float = 0.0):
    """A drive pose on a road of the town (:func:`bevclassic.synth.sample_drive_pose`)."""
    from bevclassic.synth import sample_drive_pose

    return sample_drive_pose(town_, rng, margin_m=margin_m)


def draw_window(town_, pose, rng: np.random.Generator, *, window_m: float = WINDOW_M,
                max_offset_m: float = MAX_OFFSET_M, cells: int = CELLS) -> SearchWindow:
    """The search window around ``pose`` by the paper's rule
    (:func:`bevclassic.synth.search_window.perturbed_window`), its crop and grid."""
    from bevclassic.grid import SearchGrid
    from bevclassic.synth.search_window import perturbed_window

    bounds = perturbed_window(pose.xy, rng, map_bounds=town_.bounds, window_m=window_m,
                              max_offset_m=max_offset_m, resolution=town_.frame.resolution)
    return SearchWindow(bounds, town_.map.crop(bounds), SearchGrid(bounds, cells))


def render(town_, pose, level: str | None = None, rng: np.random.Generator | None = None, *,
           frame=None, interpolation: str = "nearest"):
    """The ground-truth query at ``pose`` (100 m square at the map's resolution unless
    ``frame``), corrupted at ``level`` with ``rng`` when a level is given."""
    from bevclassic.raster import render_query

    q = render_query(town_.map, pose, frame, interpolation=interpolation)
    if level is None:
        return q
    from bevclassic.synth import corrupt

    if rng is None:
        raise ValueError("corrupting a query needs its generator")
    return corrupt(q, level, rng)


def make_sample(town_, streams: Streams, levels: Sequence[str] = (), *, margin_m: float = 0.0,
                frame=None, interpolation: str = "nearest", cells: int = CELLS) -> Sample:
    """Pose, window, ground truth and one corrupted query per level, each drawn from its
    stream in ``streams``; the ground truth is rendered once for every level."""
    pose = draw_pose(town_, streams.pose, margin_m=margin_m)
    window = draw_window(town_, pose, streams.window, cells=cells)
    truth = render(town_, pose, frame=frame, interpolation=interpolation)
    from bevclassic.synth import corrupt

    queries = {lv: corrupt(truth, lv, streams.corrupt(lv)) for lv in levels}
    return Sample(town_, pose, window, truth, queries)


# --- the process pool ----------------------------------------------------------------------
def setup_process() -> None:
    """A benchmark's process set up as the command line sets up its own: one core (OpenCV's own threads would
    distort ``process_time`` and fight the other workers for the cores) and glibc's malloc thresholds fixed
    (``bevclassic._malloc``: without them a query's large buffers are mapped anew, and its CPU time depends on
    what the process freed before)."""
    import cv2

    cv2.setNumThreads(1)
    from bevclassic._malloc import keep_large_buffers

    keep_large_buffers()


def _init_pool_worker(initializer, initargs) -> None:
    setup_process()
    if initializer is not None:
        initializer(*initargs)


def pool_map(fn: Callable, items: Iterable, workers: int = 1, *, initializer: Callable | None = None,
             initargs: tuple = ()) -> Iterator:
    """``fn(item)`` for every item, yielded in the order of ``items``.

    ``workers > 1``: the library's pool (``bevclassic.evaluation.pool_map``: ``spawn`` processes, so a
    script must guard its entry point with ``if __name__ == "__main__":``; BLAS / OpenMP / OpenCV at one
    thread each, workers that exit with this process, a dead worker raised as ``WorkerDiedError``, an
    interrupt stopping the workers at once). ``workers == 1`` runs in this process (``initializer`` first).
    There is no cap: the caller's ``workers`` is what runs.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return _pool_iter(fn, list(items), workers, initializer, initargs)


def _pool_iter(fn, items: list, workers: int, initializer, initargs) -> Iterator:
    if workers == 1 or len(items) <= 1:
        if initializer is not None:
            initializer(*initargs)
        for it in items:
            yield fn(it)
        return
    from bevclassic.evaluation import pool_map as library_pool_map

    yield from library_pool_map(fn, items, workers, initializer=_init_pool_worker, initargs=(initializer, initargs),
                                died="a benchmark worker process died (out of memory, a crash in a native "
                                     "library, or a script without an `if __name__ == '__main__':` guard)")


# --- numbers and tables --------------------------------------------------------------------
def _missing(v) -> bool:
    return v is None or (isinstance(v, (float, np.floating)) and math.isnan(v))


def pct(v, nd: int = 1, unit: str = "") -> str:
    """``bevclassic.report.pct`` without a unit by default (table cells under a "%" header):
    ``0.4567`` -> ``45.7``; ``-`` when missing (None or NaN)."""
    from bevclassic.report import pct as report_pct

    return report_pct(v, nd, unit)


def num(v, nd: int = 2, unit: str = "") -> str:
    """A number with ``nd`` decimals; ``-`` when missing (None or NaN)."""
    return "-" if _missing(v) else f"{v:.{nd}f}{unit}"


@dataclass(frozen=True)
class Column:
    """One column of :func:`markdown_table`.

    ``key``: the row's item (a mapping key, or an index for sequence rows; default: the
    column's position), or a function of the row. ``fmt``: a format spec (``".2f"``), a
    function of the value returning text, or None (``str``; a float is written with
    ``.2f``). Formats apply to numbers: a text value is written as it is, and a missing
    value (None, NaN) as ``-`` unless ``fmt`` is a function (which then decides).
    ``align``: ``"left"``, ``"right"`` or None (markdown's default).
    """

    title: str
    key: Any = None
    fmt: str | Callable[[Any], str] | None = None
    align: str | None = None

    def __post_init__(self):
        if self.align not in (None, "left", "right"):
            raise ValueError(f"align must be None, 'left' or 'right', got {self.align!r}")

    def cell(self, row, position: int) -> str:
        key = position if self.key is None else self.key
        v = key(row) if callable(key) else row[key]
        if isinstance(v, str):  # text (a label, a cell carried from an older table) as it is
            return v
        if callable(self.fmt):
            return self.fmt(v)
        if _missing(v):
            return "-"
        if self.fmt is None:
            return f"{v:.2f}" if isinstance(v, (float, np.floating)) else str(v)
        return format(v, self.fmt)


def markdown_table(columns: Sequence[Column | str], rows: Iterable) -> list[str]:
    """A markdown table (header, rule, one line per row) as lines; a plain string column
    takes the row's item at its position, written with :class:`Column`'s defaults."""
    cols = [c if isinstance(c, Column) else Column(c) for c in columns]
    rule = {None: "---", "left": ":---", "right": "---:"}
    lines = ["| " + " | ".join(c.title for c in cols) + " |",
             "|" + "|".join(rule[c.align] for c in cols) + "|"]
    for row in rows:
        cells = [c.cell(row, k) for k, c in enumerate(cols)]
        lines.append("| " + " | ".join(s.replace("|", "\\|") for s in cells) + " |")
    return lines


def iou_counts(pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None = None) -> tuple[int, int]:
    """``bevclassic.metrics.iou_counts``: (intersection, union) pixel counts of two boolean masks inside
    ``region``, for IoUs pooled over samples by summing counts."""
    from bevclassic.metrics import iou_counts as counts

    return counts(pred, gt, region)


# --- reproduce / version header ------------------------------------------------------------
def command_line(script: str, argv: Sequence[str] | None = None, *, prefix: str = "PYTHONPATH=. ",
                 python: str = "python") -> str:
    """The shell command that reruns ``script`` (a path under the repository) with ``argv``
    (default: this process's arguments), from the repository root."""
    path = Path(script).resolve()
    rel = path.relative_to(REPO) if path.is_relative_to(REPO) else path
    args = list(sys.argv[1:] if argv is None else argv)
    return f"{prefix}{python} {rel.as_posix()}" + "".join(" " + shlex.quote(str(a)) for a in args)


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout


def provenance() -> dict:
    """Where the numbers come from: git commit (and uncommitted code files), package
    versions (``bevclassic.evaluation.versions``), python, machine and the UTC time."""
    from bevclassic.evaluation import versions

    try:
        commit = _git("rev-parse", "--short", "HEAD").strip()
        dirty = [ln[3:] for ln in _git("status", "--porcelain", "--", "bevclassic", "eval").splitlines()
                 if ln[3:].endswith(".py")]
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, []
    return {"commit": commit, "dirty": dirty, "versions": versions(), "python": platform.python_version(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def header(title: str, script: str, argv: Sequence[str] | None = None, *, prov: dict | None = None,
           python: str = "python") -> list[str]:
    """The opening lines of a results file: title, the reproduce command (:func:`command_line`),
    the commit, package versions and date (``prov``: a :func:`provenance` taken earlier)."""
    p = prov or provenance()
    if p["commit"] is None:
        code = "code version unknown (not a git checkout)"
    else:
        code = f"commit {p['commit']}" + (f" with uncommitted changes in {', '.join(p['dirty'])}"
                                          if p["dirty"] else "")
    vers = ", ".join(f"{k} {v}" for k, v in p["versions"].items())
    return [f"# {title}", "", "Reproduce (from the repository root):", "", "```", command_line(script, argv, python=python),
            "```", "", f"Code: {code}; python {p['python']}, {vers}; {p['machine']}; run {p['date']}.", ""]
