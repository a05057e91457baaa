"""The localizer: segment -> (multi-frame fusion) -> retrieve -> align, on one sample.

A :class:`Localizer` is built from a :class:`LocalizerConfig` (or a plain mapping,
strictly checked: unknown keys raise :class:`~bevclassic.errors.ConfigError`). Each
stage is picked by name from :mod:`bevclassic.registry` with its own options::

    loc = Localizer({"retriever": {"name": "pyramid"}, "aligner": {"name": "correlation"},
                     "frames": 4, "top_k": 3})
    result = loc.localize_sample(dataset, sample)
    result.pose, result.ok, result.reason, result.timings

The coarse stage ranks the grid cells; the fine stage aligns the ``top_k`` best
candidates whose cell is not inside an earlier one's 3x3 block (``distinct_radius``; with
``top_k_margin`` < 1 only when the coarse margin is below it) and keeps one
estimate: the most confident (``select: confidence``) or the one whose pose scores
the highest masked NCC of the query against the map at the map's resolution
(``select: ncc``: the same score for every block, unlike an aligner's confidence,
which measures peak uniqueness inside its own block). Nothing here reads a
sample's ground-truth pose.
"""
from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from . import integrity, registry
from .config import check_options, from_mapping, option, to_mapping
from .predictions import Hypothesis
from .errors import ConfigError, InputError
from .geometry import Pose2D
from .grid import SearchGrid
from .raster import BEVRaster, MapRaster
from .stages import Alignment, Candidate, CountsFrames, InvalidResultError, Retrieval, SensorInput

__all__ = ["StageConfig", "LocalizerConfig", "Localizer", "LocalizationResult", "AlignedCandidate",
           "WindowCache", "align_candidates", "Stopwatch"]


@dataclass(frozen=True)
class StageConfig:
    """One stage: its registered ``name`` and the options of its own ``Config``."""

    name: str
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.name, str) or not isinstance(self.options, Mapping):
            raise ConfigError(f"a stage is a name (str) and a mapping of options, got name {self.name!r:.40} and "
                              f"options {self.options!r:.60}")


def _segmenter() -> StageConfig:
    return StageConfig("query")


def _retriever() -> StageConfig:
    return StageConfig("pyramid")


def _aligner() -> StageConfig:
    return StageConfig("correlation")


@dataclass(frozen=True)
class LocalizerConfig:
    """Everything that decides a localization result.

    Attributes
    ----------
    segmenter, retriever, aligner : StageConfig
        Stage name and options (see ``bevclassic plugins`` for each stage's options).
    frames : int
        Frames fused into the query: 1 = the current frame only; n uses the current
        frame and the n - 1 most recent ``history`` frames (fewer if the sample has fewer). History
        frames are query rasters: a BEV built from sensors fuses none (a lidar segmenter accumulates
        its own earlier sweeps, ``sensors.lidar_history``).
    fuse : {"mean", "max"}
        How frames are fused (:func:`bevclassic.segmentation.query.accumulate_frames`).
    top_k : int
        Coarse candidates to align at most; ``select`` picks the winner.
    top_k_margin : float
        Candidates after the first are aligned only when the retrieval's margin is
        below this (an unambiguous coarse answer is not second-guessed); 1 = always.
    select : {"confidence", "ncc"}
        Winner among the aligned candidates: the highest aligner confidence, or the
        highest masked NCC of the query at the aligned pose
        (:func:`bevclassic.ncc.placement_ncc`), comparable across blocks.
    select_min_gain : float
        A lower-ranked candidate replaces the first one only when its score is higher
        by more than this (the coarse rank breaks near-ties).
    distinct_radius : int
        A candidate whose cell lies within this many rows/cols of an already aligned
        candidate is skipped (its 3x3 block was searched already); 0 aligns every one.
    min_confidence : float
        Decline (``ok: false``) when the winning alignment's confidence is below this.
    accept_p_2m : float in [0, 1]
        ``bevclassic localize`` prints ACCEPT when the pose's ``p_2m`` reaches this.
    calibration : str
        The p_2m table (:mod:`bevclassic.integrity`): ``auto`` (the committed table of
        the segmenter's family), ``none`` (p_2m None, no hypotheses) or a JSON table's path.
    """

    segmenter: StageConfig = field(default_factory=_segmenter)
    retriever: StageConfig = field(default_factory=_retriever)
    aligner: StageConfig = field(default_factory=_aligner)
    frames: int = option(1, ge=1)
    fuse: Literal["mean", "max"] = "mean"
    top_k: int = option(1, ge=1)
    top_k_margin: float = option(1.0, ge=0.0, le=1.0)
    select: Literal["confidence", "ncc"] = "confidence"
    select_min_gain: float = option(0.0, ge=0.0, le=1.0)
    distinct_radius: int = option(1, ge=0)
    min_confidence: float = option(0.0, ge=0.0, le=1.0)
    accept_p_2m: float = option(0.9, ge=0.0, le=1.0)
    calibration: str = "auto"

    def __post_init__(self):
        # the ranges and choices above, for a config built directly too (from_mapping checks a mapping's)
        check_options(self, "localizer")
        # a blank path is refused: Path("") is the working directory
        if not self.calibration.strip():  # (a str: check_options above)
            raise ConfigError(f"localizer.calibration: must be 'auto', 'none' or the path of a p_2m table, got "
                              f"{self.calibration!r}")
        if self.calibration not in ("auto", "none"):
            # absolute, so that a run's recorded config names the table it used from any working directory
            # (--preset RUN_FOLDER elsewhere, a Dask worker started in another folder)
            object.__setattr__(self, "calibration", str(Path(self.calibration).expanduser().absolute()))

    @classmethod
    def from_mapping(cls, data: Mapping | None) -> "LocalizerConfig":
        return from_mapping(cls, data, where="localizer")

    def to_mapping(self) -> dict:
        return to_mapping(self)

    def resolved(self) -> dict:
        """:meth:`to_mapping` with every stage's options as the stage runs with them, its Config's defaults
        filled in (but ``auto``'s options for the sensor segmenters it may use, which stay as given). What a run records
        and ``bevclassic presets --show`` prints: options left at their defaults are written out, so the record
        still says what ran after a later commit changes a default."""
        out = self.to_mapping()
        for kind in ("segmenter", "retriever", "aligner"):
            out[kind]["options"] = _stage_options(kind, out[kind]["name"], out[kind]["options"])
        return out


def _stage_options(kind: str, name: str, options: Mapping) -> dict:
    """A stage's options with its Config's defaults filled; as given where its Config cannot say itself (a
    plugin whose Config does not survive to_mapping / from_mapping)."""
    stage = registry.get(kind, name).cls
    cls = stage.Config
    # (auto's options for the sensor segmenters it may hand a sample to stay as given: auto builds at once
    # each one whose options are given, and a query-raster run must not build, nor be refused by, a camera's;
    # their keys and values are checked here all the same, by each one's Config, which builds nothing)
    full = to_mapping(from_mapping(cls, options, where=f"{kind}[{name}]"))
    from .segmentation.auto import SENSOR_SEGMENTERS, AutoSegmenter

    if stage is AutoSegmenter:
        for sub in SENSOR_SEGMENTERS:
            if full.get(sub):
                from_mapping(registry.get("segmenter", sub).cls.Config, full[sub], where=f"{kind}[{name}].{sub}")
    try:
        same = to_mapping(from_mapping(cls, full, where=f"{kind}[{name}]")) == full
    except (ConfigError, TypeError, ValueError):
        same = False
    return full if same else dict(options)


@dataclass(frozen=True, eq=False)
class AlignedCandidate:
    """A coarse candidate, its rank in the retrieval, and what the fine stage made of it."""

    rank: int
    candidate: Candidate
    alignment: Alignment
    seconds: float
    #: what ``select`` compared: the confidence, or the placement NCC (-1 when not ok)
    score: float = 0.0


@dataclass(frozen=True, eq=False)
class LocalizationResult:
    """The answer for one sample.

    Attributes
    ----------
    ok : bool
        A final pose exists and its confidence reached ``min_confidence`` (not the ACCEPT of
        ``bevclassic localize``, which is ``p_2m >= accept_p_2m``: an ok pose may be a REJECT).
    pose : Pose2D or None
        Final ego pose in the world frame (only when ``ok``).
    reason : str
        Why not ok (empty when ok).
    confidence : float in [0, 1]
        Confidence of the chosen alignment (0 when none).
    cell : (row, col) or None
        The coarse stage's top-1 cell (what ``predictions.jsonl`` reports as ``cell``).
    retrieval : Retrieval
    aligned : tuple of AlignedCandidate
        Every aligned candidate, in rank order.
    chosen : int or None
        Index into ``aligned`` of the winner.
    timings : dict of str -> float
        Wall seconds of ``segment``, ``fuse``, ``prepare`` (0 when the window index was
        reused), ``retrieve``, ``align``, ``integrity`` (p_2m and hypotheses) and ``total``; from
        :meth:`Localizer.localize_sample` and :meth:`Localizer.localize_map` also ``index`` (building or
        loading the map's index, 0 when it was kept or the retriever has none).
    query : BEVRaster or None
        The (fused) query that was localized, for pictures. It makes a result about 1.1 MB at the paper's
        query size (2 with ``latest``): a script localizing many queries keeps what it needs (``pose``,
        ``p_2m``, ``hypotheses``), not the results (10,000 of them hold about 10 GB).
    frames_used : int
        Frames fused into the query: the current one and the history frames that could reach it
        (:meth:`Localizer.fuse_history`); for a BEV built from sensors, which fuses no history query
        rasters, the lidar sweeps its segmenter accumulated (``frames_fused``: the sweep and up to the
        segmenter's ``max_history`` of ``sensors.lidar_history``, whatever ``frames`` says).
    p_2m : float in [0, 1] or None
        Calibrated probability that ``pose`` (or, when not ok, the best pose found) is
        within 2 m of the truth; 0 when no pose exists. None when the configuration estimates
        none (``calibration`` ``none``), as predictions.jsonl then has no ``p_2m`` (0 would read as
        a confident "wrong").
    hypotheses : tuple of Hypothesis
        Other poses that the evidence could not rule out, best first, each with its p_2m.
    latest : BEVRaster or None
        The current frame alone when history frames were fused into ``query`` (None
        otherwise): :mod:`bevclassic.integrity` checks that it agrees with the pose.
    accepted : bool or None
        The decision to use the pose, ``bevclassic localize``'s ACCEPT / REJECT: a pose exists and its
        ``p_2m`` reaches the configuration's ``accept_p_2m``. None (UNRATED) when the configuration
        estimates no p_2m (``calibration`` ``none``) or one no table was fitted for (a feature aligner, a
        retriever other than ``pyramid`` or ``correlation``, a BEV made from cameras alone:
        :func:`bevclassic.integrity.uncalibrated_reason`), where no threshold on it means anything.
    """

    ok: bool
    pose: Pose2D | None
    reason: str
    confidence: float
    cell: tuple[int, int] | None
    retrieval: Retrieval
    aligned: tuple[AlignedCandidate, ...]
    chosen: int | None
    timings: dict
    query: BEVRaster | None = None
    frames_used: int = 1
    p_2m: float | None = None
    hypotheses: tuple[Hypothesis, ...] = ()
    latest: BEVRaster | None = None
    accepted: bool | None = None

    def __repr__(self) -> str:
        # short enough for a notebook: the retrieval's cell scores and debug arrays, the aligned candidates'
        # debug and the query raster (17 KB together) go by their sizes
        pose = "None" if self.pose is None else (f"({self.pose.x:.2f}, {self.pose.y:.2f}, "
                                                 f"yaw {math.degrees(self.pose.yaw):.1f} deg)")
        cells = "x".join(str(v) for v in np.shape(self.retrieval.cell_scores)) or "no"
        query = "None" if self.query is None else "x".join(str(v) for v in self.query.layers.shape)
        p_2m = "None" if self.p_2m is None else f"{self.p_2m:.3f}"
        return (f"LocalizationResult(ok={self.ok}, pose={pose}, p_2m={p_2m}, accepted={self.accepted}, "
                f"confidence={self.confidence:.3f}, cell={self.cell}"
                + (f", reason={self.reason!r}" if self.reason else "")
                + f", retrieval: {len(self.retrieval.candidates)} candidates on {cells} cells, "
                  f"{len(self.aligned)} aligned, {len(self.hypotheses)} hypotheses, query {query}, "
                  f"frames_used={self.frames_used}, {1000.0 * self.timings.get('total', 0.0):.0f} ms)")

    @property
    def alignment(self) -> Alignment | None:
        return None if self.chosen is None else self.aligned[self.chosen].alignment

    @property
    def score(self) -> float:
        """The prediction score: chosen confidence, else the best coarse score."""
        if self.chosen is not None:
            return float(self.confidence)
        best = self.retrieval.best
        return float(best.score) if best is not None else 0.0


class Stopwatch:
    """Seconds per named stage: ``with watch("align"): ...`` adds the block's time to
    ``watch.times["align"]``; :meth:`elapsed` is the time since the watch was made."""

    def __init__(self, *stages: str):
        self.start = time.perf_counter()
        self.times = dict.fromkeys(stages, 0.0)

    @contextmanager
    def __call__(self, stage: str):
        t = time.perf_counter()
        yield
        self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


class WindowCache:
    """The retriever's index of the most recent map window, reused while samples share it.

    Holds exactly one window (raster, grid, index) so memory stays at one window, and
    (``maps``) the map-level index of the most recent map, of which a window's index is a
    view when the retriever supports it (:mod:`bevclassic.mapindex`).
    """

    def __init__(self):
        from .mapindex import MapIndexStore

        self.key: tuple | None = None
        self.window: MapRaster | None = None
        self.grid: SearchGrid | None = None
        self.index: Any = None
        self.maps = MapIndexStore()

    def drop_window(self) -> None:
        """Forget the window (its index may be a view of the map index, which it would keep alive);
        the map index stays."""
        self.key = None
        self.window = self.grid = self.index = None

    def get(self, key: tuple, build) -> tuple[MapRaster, SearchGrid, Any, bool]:
        """``(window, grid, index, reused)``; ``build()`` -> (window, grid, index) on a miss."""
        if key == self.key:
            return self.window, self.grid, self.index, True
        self.drop_window()  # before building the next one
        self.window, self.grid, self.index = build()
        self.key = key
        return self.window, self.grid, self.index, False


class Localizer:
    """Runs the configured stages on one sample at a time.

    Parameters
    ----------
    config : LocalizerConfig or mapping, optional
        Unknown keys (at any level, stage options included) raise ConfigError. None = the
        CLI's default preset (:data:`bevclassic.presets.DEFAULT_PRESET`); an empty mapping
        = the plain :class:`LocalizerConfig` defaults.
    """

    def __init__(self, config: LocalizerConfig | Mapping | None = None):
        if config is None:
            from .presets import DEFAULT_PRESET, preset

            config = preset(DEFAULT_PRESET)
        if isinstance(config, str):  # a preset's name: say how to get its options
            raise ConfigError(f"config must be a LocalizerConfig or a mapping of options, got the string "
                              f"{config!r:.60}; a preset by name is bc.Localizer(bc.preset({config!r:.40})) (or "
                              f"bc.presets.resolve for a JSON file or a run folder)")
        self.config = config if isinstance(config, LocalizerConfig) else LocalizerConfig.from_mapping(config)
        c = self.config
        self.segmenter = registry.create("segmenter", c.segmenter.name, c.segmenter.options)
        self.retriever = registry.create("retriever", c.retriever.name, c.retriever.options)
        self.aligner = registry.create("aligner", c.aligner.name, c.aligner.options)
        # a missing or malformed p_2m table fails here, before any work: auto's sensor BEVs read the lidar table
        for segmenter in integrity.table_segmenters(c):
            integrity.load_model(c, segmenter)
        self._cache = WindowCache()
        # the map localize_map last indexed and its key in self._cache.maps (whose index it is, until replaced)
        self._map: MapRaster | None = None
        self._map_key: str | None = None

    # -- stages ---------------------------------------------------------------------------
    def prepare(self, window: MapRaster, grid: SearchGrid) -> Any:
        """The retriever's per-window index (build once, reuse for every sample in it)."""
        return self.retriever.prepare(window, grid)

    def _check_inputs(self, inputs: SensorInput) -> None:
        """Refuse inputs the configuration's (built-in) segmenter cannot make a BEV of, naming what it needs."""
        from .segmentation import auto

        name = self.config.segmenter.name
        if name not in auto.NEEDS:
            return  # a plugin: its own segment() says what it lacks
        if not auto.runs_on(name, inputs.query is not None, inputs.sensors):
            content = auto._content(inputs.query is not None, inputs.sensors)  # (has query, lidar, cameras)
            given = [what for what, has in zip(("a query raster", "sensors.lidar", "sensors.cameras"), content) if has]
            hint = (" (segmenter 'query' or 'auto' localizes a BEV query raster)"
                    if content[0] and name in auto.SENSOR_SEGMENTERS else "")
            raise InputError(f"the '{name}' segmenter needs {auto.NEEDS[name][0]}; these inputs give "
                             f"{' and '.join(given) or 'nothing it can use'}{hint}")

    def _bev_from_sensors(self, query: bool, sensors) -> bool:
        """Whether the segmenter builds a sample's BEV (with or without a query raster) from its sensors."""
        from .segmentation.auto import builds_from_sensors

        return builds_from_sensors(self.config.segmenter.name, query, sensors)

    def fuse_history(self, current: BEVRaster, history: Sequence[tuple[BEVRaster, Pose2D]]
                     ) -> tuple[BEVRaster, int]:
        """Fuse the ``frames - 1`` most recent history frames (oldest first) into ``current``.

        Returns the fused raster and the frames it fused: ``current`` and those of the recent history
        frames whose observed area can reach its canvas (one that cannot adds nothing to it, and counting
        it would report a fusion that did not happen). When none can, the raster is ``current`` itself,
        as with ``frames`` 1.
        """
        from .segmentation.query import accumulate_frames, reaches_canvas

        n = self.config.frames - 1
        recent = [f for f in list(history)[-n:] if reaches_canvas(current, *f)] if n > 0 else []
        if not recent:
            return current, 1
        return accumulate_frames(current, recent, fuse=self.config.fuse), 1 + len(recent)

    def localize(self, inputs: SensorInput, window: MapRaster, grid: SearchGrid, *, index: Any = None,
                 history: Sequence[tuple[BEVRaster, Pose2D]] = ()) -> LocalizationResult:
        """Localize one query in one map window.

        Parameters
        ----------
        inputs : SensorInput
            The sample's sensors / query raster for the segmenter.
        window : MapRaster
            The map crop covering ``grid.window``.
        grid : SearchGrid
        index : optional
            ``self.prepare(window, grid)``, when already built for this window.
        history : sequence of (BEVRaster, Pose2D)
            Earlier BEV frames with their pose relative to now, oldest first.
        """
        from .segmentation import auto

        watch = Stopwatch("segment", "fuse", "prepare", "retrieve", "align")
        # the segmenter that makes this sample's BEV (auto chooses per sample): whether it fuses history
        # query rasters, and its family's p_2m table
        made_by = auto.made_by(self.config.segmenter.name, inputs.query is not None, inputs.sensors)
        with watch("segment"):
            query = self.segmenter.segment(inputs)
        with watch("fuse"):
            # history frames carry query rasters, the kind of the sample's own `query`; into a BEV built from
            # sensors instead they would mix another source (synth and the AV2 builder write map-made ones,
            # which would make a sensor BEV look far better than its sensors are: probe20_notes.md)
            if made_by in auto.SENSOR_SEGMENTERS:
                # such a BEV fuses no history query rasters; a lidar one accumulated its own earlier sweeps
                fused = query
                frames_used = self.segmenter.frames_fused(inputs) if isinstance(self.segmenter, CountsFrames) else 1
            else:
                fused, frames_used = self.fuse_history(query, history)
            latest = query if fused is not query else None  # the frame of now, where history was fused into it
            if tuple(fused.classes) != tuple(window.classes):
                fused = fused.with_classes(window.classes)
            if latest is not None and tuple(latest.classes) != tuple(window.classes):
                latest = latest.with_classes(window.classes)
        if index is None:
            with watch("prepare"):
                index = self.prepare(window, grid)
        with watch("retrieve"):
            try:
                retrieval = self.retriever.retrieve(fused, index)
            except InvalidResultError as e:  # a plugin's: say whose
                raise InvalidResultError(f"retriever '{self.config.retriever.name}': {e}") from None
        cell = retrieval.best.cell if retrieval.best is not None else None

        def finish(ok, pose, reason, conf, aligned, chosen):
            result = LocalizationResult(ok, pose, reason, float(conf), cell, retrieval, tuple(aligned),
                                        chosen, watch.times, fused, frames_used, latest=latest)
            # p_2m and hypotheses from the evidence (never the truth); see bevclassic.integrity
            with watch("integrity"):
                result = integrity.assess(result, window, self.config, made_by)
            result = replace(result, accepted=self.decide(result, made_by))
            watch.times["total"] = watch.elapsed()
            return result

        if not retrieval.ok:
            return finish(False, None, f"retrieval: {retrieval.reason}", 0.0, [], None)

        with watch("align"):
            aligned, chosen = align_candidates(self.aligner, fused, window, grid, retrieval, self.config)
        if chosen is None:
            reasons = "; ".join(f"#{a.rank} {a.alignment.reason}" for a in aligned)
            return finish(False, None, f"alignment: {reasons}", 0.0, aligned, None)
        best = aligned[chosen].alignment
        if math.isnan(best.confidence):  # an undefined confidence supports nothing, whatever min_confidence is
            return finish(False, None, "declined: the aligner's confidence is undefined (NaN)", best.confidence,
                          aligned, chosen)
        if best.confidence < self.config.min_confidence:
            return finish(False, None, f"declined: confidence {best.confidence:.3f} < min_confidence "
                                       f"{self.config.min_confidence:.3f}", best.confidence, aligned, chosen)
        return finish(True, best.pose, "", best.confidence, aligned, chosen)

    def decide(self, result: LocalizationResult, segmenter: str | None = None) -> bool | None:
        """ACCEPT (True) or REJECT (False) a result at ``accept_p_2m``; None (UNRATED) when this
        configuration's p_2m (for a BEV made by ``segmenter``, where ``auto`` chose) is not a calibrated
        probability (see :attr:`LocalizationResult.accepted`)."""
        c = self.config
        if not integrity.estimates_p_2m(c) or integrity.uncalibrated_reason(c, segmenter) is not None:
            return None
        return bool(result.pose is not None and result.p_2m >= c.accept_p_2m)

    def localize_map(self, inputs: SensorInput, map_raster: MapRaster, grid: SearchGrid, *,
                     history: Sequence[tuple[BEVRaster, Pose2D]] = ()) -> LocalizationResult:
        """Localize one query in the search window ``grid`` of a whole map, as eval does.

        A retriever that indexes whole maps (``prepare_map`` / ``view``) indexes ``map_raster`` once
        and serves the window as a view of that index, as :meth:`localize_sample` serves a dataset's
        windows: the map beyond the window counts at the finer levels, so the answer (and p_2m, whose
        tables were fitted this way) is eval's for the same map and window. A window index
        (:meth:`prepare` of the crop) would not see that map and can rank other cells near the
        window's edge. The index of the most recent map is kept for the next call with the same map
        (the same object, or equal layers, classes and frame: a map edited in place after a call is
        still the same object, so pass a copy). A Localizer holds one map's index at a time, for this
        method and :meth:`localize_sample` alike: switching between a dataset's map and another raster
        builds (or loads) it again; ``timings["index"]`` is the time building it took (0
        when kept). Its cost grows with the map's area, in time and memory (a 3 km town: about 6 s and
        1.1 GB, against about 1 s for a 500 m crop), so a caller with a city map and many queries
        keeps one Localizer. Other retrievers prepare the window as :meth:`localize` does.
        """
        from .mapindex import build_index, supports_map_index

        self._check_inputs(inputs)  # before the map's index, which takes seconds to minutes on a city
        window = map_raster.crop(grid.window)
        if not supports_map_index(self.retriever):
            result = self.localize(inputs, window, grid, history=history)
            result.timings["index"] = 0.0  # no map index: as localize_sample says it
            return result
        # one map's index in memory at a time, whichever path built it: the store localize_sample uses,
        # under a key of the raster's digest (a dataset's map is keyed by its file, so the two never match)
        store = self._cache.maps
        index_s = 0.0
        if self._map is not map_raster or store.key != self._map_key:
            key = "raster:" + _map_digest(map_raster)
            if key != store.key:
                # the old index goes before the next is built, with the window view of it localize_sample kept
                self._cache.drop_window()
                store.key = store.index = None
                t0 = time.perf_counter()
                index = build_index(self.retriever, map_raster)
                index_s = time.perf_counter() - t0
                store.key, store.index = key, index
            self._map, self._map_key = map_raster, key
        tp = time.perf_counter()
        index = self.retriever.view(store.index, grid)
        prep = time.perf_counter() - tp
        return _with_index_times(self.localize(inputs, window, grid, index=index, history=history), prep, index_s)

    def localize_sample(self, dataset, sample, *, reuse_window: bool = True) -> LocalizationResult:
        """Load one sample of a :class:`~bevclassic.dataset.Dataset` and localize it.

        The retriever's index is kept for the most recent window and reused by the
        next sample with the same map and window. A retriever that indexes whole maps
        (``prepare_map`` / ``view``) builds or loads its map's index once
        (:class:`~bevclassic.mapindex.MapIndexStore`, cached on disk) and serves each
        window as a view of it; ``timings["index"]`` is the time that took (0 when the
        map's index was in memory already), ``timings["prepare"]`` the window's share.
        """
        # history rasters a sensor BEV will not fuse (localize) are not read either
        sensor_bev = self._bev_from_sensors(sample.query is not None, sample.sensors)
        inputs, history = load_inputs(dataset, sample, frames=1 if sensor_bev else self.config.frames)
        grid = dataset.grid(sample)
        key = (_map_files(dataset, sample.map), tuple(dataset.classes), grid)
        prep = index_s = 0.0

        def build():
            nonlocal prep, index_s
            window, grid = dataset.load_window(sample)
            index, index_s, prep = self._window_index(dataset, sample, window, grid)
            return window, grid, index

        if not reuse_window:
            self._cache.drop_window()  # the window is built again; the map's index (in memory) is kept
        window, grid, index, _ = self._cache.get(key, build)
        return _with_index_times(self.localize(inputs, window, grid, index=index, history=history), prep, index_s)

    def window_index(self, dataset, sample, window: MapRaster, grid: SearchGrid):
        """The retriever's index of ``sample``'s window as :meth:`localize_sample` makes it: a view of
        its map's index (built or loaded once per map) where the retriever has one, else one built for
        the window. Diagnoses that retrieve on their own (``eval/bench_fine.py``) use it to see what
        eval sees."""
        return self._window_index(dataset, sample, window, grid)[0]

    def _window_index(self, dataset, sample, window: MapRaster, grid: SearchGrid):
        """(index, seconds building or loading the map's index, seconds of the window's share)."""
        from .mapindex import supports_map_index

        index_s = 0.0
        if supports_map_index(self.retriever):
            map_index = self._cache.maps.get(dataset, sample.map, self.retriever, sample=sample)
            index_s = self._cache.maps.build_s
            tp = time.perf_counter()
            index = self.retriever.view(map_index, grid)
        else:
            tp = time.perf_counter()
            index = self.prepare(window, grid)
        return index, index_s, time.perf_counter() - tp


def _with_index_times(result: LocalizationResult, prepare_s: float, index_s: float) -> LocalizationResult:
    """``result`` with the index's times in its timings: its window's share (``prepare``) and building or
    loading its map's (``index``), both in ``total`` too (localize was handed the index ready)."""
    result.timings["prepare"] = prepare_s
    result.timings["index"] = index_s
    result.timings["total"] += prepare_s + index_s
    return result


def _map_files(dataset, map_rel: str) -> tuple:
    """What a dataset's map window is read from: the map's raster and sidecar, by absolute path and stat
    signature (:meth:`~bevclassic.dataset.Dataset.map_signature`). A window kept for the next sample is the same
    only when these are: another dataset naming the same ``maps/town.png``, or one regenerated in place, has other
    files (two stats, no read)."""
    return (str(dataset.path(map_rel).resolve()), *dataset.map_signature(map_rel))


def _map_digest(map_raster: MapRaster) -> str:
    """A digest of a map's layers, classes and frame: two maps with equal digests have one index."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    f = map_raster.frame
    h.update(repr((tuple(map_raster.classes), tuple(f.bounds), f.resolution, map_raster.layers.shape,
                   str(map_raster.layers.dtype))).encode())
    h.update(memoryview(np.ascontiguousarray(map_raster.layers)).cast("B"))
    return h.hexdigest()


def align_candidates(aligner, query: BEVRaster, window: MapRaster, grid: SearchGrid,
                     retrieval: Retrieval, config: LocalizerConfig
                     ) -> tuple[list[AlignedCandidate], int | None]:
    """Align the candidates ``config`` asks for and pick one (see :class:`LocalizerConfig`).

    Returns the aligned candidates in rank order and the index of the winner
    (None when no alignment is ok).
    """
    # 1 = always: a margin is clipped to [0, 1] and reads exactly 1 when nothing outside the best block scores
    k = config.top_k if config.top_k_margin >= 1.0 or retrieval.margin < config.top_k_margin else 1
    aligned: list[AlignedCandidate] = []
    for rank, cand in enumerate(retrieval.candidates):
        if len(aligned) >= k:
            break
        if config.distinct_radius > 0 and any(
                SearchGrid.cells_within(cand.cell, a.candidate.cell, config.distinct_radius)
                for a in aligned):
            continue
        ta = time.perf_counter()
        try:
            al = aligner.align(query, window, grid, cand)
        except InvalidResultError as e:  # a plugin's: say whose
            raise InvalidResultError(f"aligner '{config.aligner.name}': {e}") from None
        # an undefined (NaN) confidence ranks below every number, so max() below never meets a NaN
        conf = float(al.confidence)
        aligned.append(AlignedCandidate(rank, cand, al, time.perf_counter() - ta, -1.0 if math.isnan(conf) else conf))
    if config.select == "ncc" and len(aligned) > 1:
        # one score for every block (only needed when there is something to compare)
        aligned = [replace(a, score=_ncc_score(query, window, a.alignment)) for a in aligned]
    good = [i for i, a in enumerate(aligned) if a.alignment.ok]
    if not good:
        return aligned, None
    # an undefined (NaN) confidence is picked only when no other ok one is left (and is then declined):
    # under select "ncc" its score is the placement's NCC, which would let it win
    good = [i for i in good if not math.isnan(float(aligned[i].alignment.confidence))] or good
    best = max(good, key=lambda i: aligned[i].score)
    first = good[0]
    if aligned[best].score - aligned[first].score <= config.select_min_gain:
        best = first
    return aligned, best


def _ncc_score(query: BEVRaster, window: MapRaster, alignment: Alignment) -> float:
    if not alignment.ok:  # an ok alignment has a pose (stages.Alignment)
        return -1.0
    from .ncc import placement_ncc

    return placement_ncc(query, window, alignment.pose)


def load_inputs(dataset, sample, *, frames: int = 1) -> tuple[SensorInput, list[tuple[BEVRaster, Pose2D]]]:
    """The segmenter's input for a sample and the history frames ``frames`` will use."""
    query = dataset.load_query(sample) if sample.query is not None else None
    inputs = SensorInput(sensors=dict(sample.sensors or {}), context=dict(sample.context),
                         root=dataset.root, query=query)
    history: list[tuple[BEVRaster, Pose2D]] = []
    if frames > 1 and sample.history:
        history = dataset.load_history(sample, last=frames - 1)
    return inputs, history
