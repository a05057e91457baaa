"""The pipeline's stages as small Protocols, and the typed values that flow between them.

segment (sensors -> :class:`BEVRaster`) -> retrieve (query + map window -> ranked
:class:`Candidate` s in a :class:`Retrieval`) -> align (query + map + candidate ->
:class:`Alignment`). A failed estimate is a value with ``ok=False`` and a
``reason``, never ``None``.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .geometry import Pose2D
from .grid import SearchGrid
from .raster import BEVRaster, MapRaster

__all__ = [
    "InvalidResultError", "Candidate", "Retrieval", "Alignment", "Segmenter", "Retriever", "Aligner", "MapIndex",
    "SensorInput", "CountsFrames", "ChoosesPerSample", "MapIndexedRetriever", "ReadsOwnClasses", "FixedGrid",
]


class InvalidResultError(ValueError):
    """A stage's result that breaks its type's rules (an ok Alignment without a pose, a failed one without a
    reason ...); the localizer names the stage that made it."""


def _says_why(reason) -> bool:
    """Whether a failed result's ``reason`` says something (a non-blank string)."""
    return isinstance(reason, str) and bool(reason.strip())


@dataclass(frozen=True)
class Candidate:
    """One coarse hypothesis: a grid cell, optionally a full pose, and its score."""

    cell: tuple[int, int]
    score: float
    pose: Pose2D | None = None
    #: alternative headings (radians) with their scores, best first, for the fine stage
    headings: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True, eq=False)
class Retrieval:
    """The coarse stage's answer for one query.

    Attributes
    ----------
    candidates : tuple of Candidate, best first
    cell_scores : (rows, cols) float ndarray, the best score found in each grid cell
        (row 0 north); ``-inf`` where nothing was evaluated.
    margin : float
        Best minus second-best *cell* score outside the best cell's 3x3 block,
        normalised to [0, 1]; small = ambiguous.
    ok : bool
        True means at least one candidate (checked on construction).
    reason : str
        Why the retrieval is not ok (e.g. "query has no valid pixels"); required when not ok.
    debug : dict
        Method-specific arrays for pictures (score surfaces ...).
    """

    candidates: tuple[Candidate, ...]
    cell_scores: np.ndarray
    margin: float = 0.0
    ok: bool = True
    reason: str = ""
    debug: dict = field(default_factory=dict)

    def __post_init__(self):
        # a failed estimate is a value with a reason; an ok one has what it claims, so a consumer tests ok alone
        if self.ok and not self.candidates:
            raise InvalidResultError("Retrieval(ok=True) needs at least one candidate; use Retrieval.failed(reason, "
                                     "shape)")
        if not self.ok and not _says_why(self.reason):
            raise InvalidResultError("Retrieval(ok=False) needs a reason saying why")

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates else None

    @classmethod
    def failed(cls, reason: str, shape: int | tuple[int, int]) -> "Retrieval":
        """No candidates; ``shape`` is the grid's (rows, cols) (an int: a square grid)."""
        rows, cols = (shape, shape) if isinstance(shape, int) else shape
        return cls((), np.full((rows, cols), -np.inf), 0.0, False, reason)


@dataclass(frozen=True, eq=False)
class Alignment:
    """The fine stage's answer: a world pose, its support, and ``ok`` with a reason.

    Attributes
    ----------
    pose : Pose2D or None
        The ego pose in the world frame; always present when ``ok`` (checked on construction),
        and possibly when a declined low-confidence estimate exists, for debugging.
    ok : bool
    reason : str
        Empty when ok; otherwise why the estimate was declined (required).
    confidence : float in [0, 1], or NaN
        Higher = more likely right; compare against the aligner's documented threshold. NaN where the
        aligner's evidence is undefined (a NaN score surface): the localizer declines such an estimate.
    inliers : int
        Feature inliers (feature aligners) or 0.
    transform : (3, 3) ndarray or None
        The fitted transform, query continuous pixels -> map-window continuous pixels.
    debug : dict
        Method-specific data for pictures (matches, correlation surface ...).
    """

    pose: Pose2D | None
    ok: bool
    reason: str = ""
    confidence: float = 0.0
    inliers: int = 0
    transform: np.ndarray | None = None
    debug: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.ok and self.pose is None:
            raise InvalidResultError("Alignment(ok=True) needs a pose; use Alignment.failed(reason)")
        if not self.ok and not _says_why(self.reason):
            raise InvalidResultError("Alignment(ok=False) needs a reason saying why")
        c = self.confidence
        if isinstance(c, bool) or not isinstance(c, numbers.Real) or not (math.isnan(c) or 0.0 <= c <= 1.0):
            raise InvalidResultError(f"Alignment.confidence must be a number in [0, 1] (or NaN: undefined), got {c!r}")

    @classmethod
    def failed(cls, reason: str, **kw) -> "Alignment":
        return cls(kw.pop("pose", None), False, reason, **kw)


@dataclass(frozen=True, eq=False)
class SensorInput:
    """What a segmenter gets: a sample's raw sensors (paths resolved) and its context."""

    sensors: dict
    context: dict
    root: Any = None  # dataset folder, for relative paths
    query: BEVRaster | None = None


class MapIndex(Protocol):
    """What a retriever precomputes once per map window (must be picklable / savable)."""

    grid: SearchGrid


@runtime_checkable
class Segmenter(Protocol):
    """Sensors -> BEV raster."""

    def segment(self, inputs: SensorInput) -> BEVRaster: ...


@runtime_checkable
class Retriever(Protocol):
    """Coarse stage: rank the grid cells of a map window for a query."""

    def prepare(self, window: MapRaster, grid: SearchGrid) -> Any: ...

    def retrieve(self, query: BEVRaster, index: Any) -> Retrieval: ...


@runtime_checkable
class Aligner(Protocol):
    """Fine stage: the 3-DoF pose inside the 3x3 block of cells around a candidate."""

    def align(self, query: BEVRaster, window: MapRaster, grid: SearchGrid,
              candidate: Candidate) -> Alignment: ...


# -- optional capabilities: a stage that has one implements its method; the pipeline asks with isinstance --------
@runtime_checkable
class CountsFrames(Protocol):
    """A segmenter that fuses earlier frames of its own (a lidar one accumulates the sample's
    ``sensors.lidar_history``): how many frames went into the BEV it built (``frames_used``)."""

    def frames_fused(self, inputs: SensorInput) -> int: ...


@runtime_checkable
class ChoosesPerSample(Protocol):
    """A segmenter that picks one of several segmenters per sample (``auto``): which one (eval writes it into
    the prediction line as ``segmenter``)."""

    def chosen(self, sample) -> str | None: ...


@runtime_checkable
class MapIndexedRetriever(Protocol):
    """A retriever that indexes a whole map once (:mod:`bevclassic.mapindex` saves, caches and memory-maps the
    index; ``map_index_class`` loads it) and serves each search window as a view of it. It may also say which
    of its options the index depends on (``index_config() -> dict``, the cache key; default: all of them)."""

    map_index_class: type

    def prepare_map(self, map_raster: MapRaster) -> Any: ...

    def view(self, map_index: Any, grid: SearchGrid) -> Any: ...


@runtime_checkable
class ReadsOwnClasses(Protocol):
    """A retriever that reads classes of its own (a learned model's, by name) instead of picking layers by
    :data:`bevclassic.raster.CLASSES`: what it cannot read in a dataset's classes (None: nothing)."""

    def classes_problem(self, classes) -> str | None: ...


@runtime_checkable
class FixedGrid(Protocol):
    """A retriever that scores grids of one shape only (a learned model's cells are fixed when trained): why it
    cannot score ``grid`` (None: it can)."""

    def grid_problem(self, grid: SearchGrid) -> str | None: ...
