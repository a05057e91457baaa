"""The fitted p_2m tables: which one a localizer configuration uses (by segmenter family), loading them
(cached per file version), the area correction of a whole-map search and the recalibration of the
hypotheses' p_2m."""
from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from ..config import load_config_json
from ..errors import ConfigError
from .model import P2MModel

__all__ = ["CALIBRATION_DIR", "WINDOW_KM2", "family_of", "table_segmenters", "uncalibrated_reason", "estimates_p_2m",
           "table_paths", "load_model", "search_scale", "AreaCorrection", "load_area_correction",
           "HypothesisCorrection", "load_hypothesis_correction"]

CALIBRATION_DIR = Path(__file__).resolve().parents[1] / "calibration"

#: area (km2) of the search the tables are fitted on: the paper's 500 m window
WINDOW_KM2 = 0.25

# -- tables and the localizer's hook -------------------------------------------------------------
def family_of(config, segmenter: str | None = None) -> str:
    """Which fitted table a localizer configuration uses: ``lidar`` for the lidar and fusion
    segmenters, ``fast`` for everything else (query rasters). ``segmenter``: the one that made the
    sample's BEV, where the configuration's (``auto``) chooses per sample; default the configuration's."""
    return "lidar" if (segmenter or config.segmenter.name) in ("lidar", "fusion") else "fast"


def table_segmenters(config) -> tuple[str | None, ...]:
    """The ``segmenter`` arguments (:func:`table_paths`, :func:`load_model`) of every table a configuration may
    read: its own segmenter's (None), and for ``auto``, which builds a sample's BEV from its query raster or
    from its sensors, also the lidar family's."""
    return (None, "lidar") if config.segmenter.name == "auto" else (None,)


#: the stages the committed tables were fitted (fast, lidar) or measured (accurate: trust.md) with; ecc refines a
#: correlation seed and carries its evidence (the seed's level states)
CALIBRATED_ALIGNERS = ("correlation", "ecc")
CALIBRATED_RETRIEVERS = ("pyramid", "correlation")


def uncalibrated_reason(config, segmenter: str | None = None) -> str | None:
    """Why the p_2m a localizer configuration writes (for a BEV made by ``segmenter``, see :func:`family_of`) is
    not calibrated, or None when it is (as far as the tables can tell). The committed tables are fitted on the
    correlation aligner's evidence, the pyramid retriever's coarse evidence and query rasters or lidar / fusion
    BEVs: another aligner's p_2m comes from its coarse and query features alone (:data:`MISSING`), another
    retriever's coarse features mean something else, and a camera BEV was never in a fit. ``auto`` decides per
    sample: with ``segmenter`` None its reason is None (its camera samples are rated by their own call)."""
    if config.calibration != "auto":
        return None
    tail = "so this p_2m is not calibrated and the integrity metrics describe an uncalibrated score"
    if config.aligner.name not in CALIBRATED_ALIGNERS:
        return (f"the {family_of(config, segmenter)} p_2m table was fitted on the correlation aligner's evidence; "
                f"aligner '{config.aligner.name}' lacks its fine-stage features, {tail}")
    if config.retriever.name not in CALIBRATED_RETRIEVERS:
        return (f"the {family_of(config, segmenter)} p_2m table was fitted on the pyramid retriever's coarse "
                f"evidence; retriever '{config.retriever.name}' gives other coarse features, {tail}")
    made = segmenter or config.segmenter.name
    if made == "camera":  # the tables' BEVs: query rasters (fast), lidar and fusion BEVs (lidar)
        return (f"no p_2m table was fitted on camera BEVs (the {family_of(config, made)} table, fitted on query "
                f"rasters, rates them), {tail}")
    return None


def _stamp(path) -> tuple[int, int] | None:
    """(mtime, size) of a table file, part of the tables' cache key, so that a table refitted under its name
    in this process (a notebook re-running eval/fit_p2m.py, then evaluate) is read again."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _load(path: str, stamp: tuple[int, int] | None = None) -> P2MModel:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"p_2m table not found: {p} (fit it with eval/fit_p2m.py, or set "
                          "calibration=none)")
    return P2MModel.from_dict(load_config_json(p), where=str(p))


def estimates_p_2m(config) -> bool:
    """Whether a localizer configuration (a ``LocalizerConfig`` or its mapping, as config.json holds
    it) estimates p_2m: every ``calibration`` but ``none``, under which p_2m is not written."""
    name = config.get("calibration", "auto") if isinstance(config, Mapping) else config.calibration
    return name != "none"


def table_paths(config, segmenter: str | None = None) -> tuple[Path | None, Path | None, Path | None]:
    """(the p_2m table, the area correction, the hypotheses' recalibration) files a localizer configuration
    uses (for a BEV made by ``segmenter``, see :func:`family_of`): the family's committed three for ``auto``,
    the named table alone (used as it is) for a path, none for ``none``."""
    if not estimates_p_2m(config):
        return None, None, None
    name = config.calibration
    if name == "auto":
        fam = family_of(config, segmenter)
        return (CALIBRATION_DIR / f"{fam}.json", CALIBRATION_DIR / f"{fam}_area.json",
                CALIBRATION_DIR / f"{fam}_hypotheses.json")
    return Path(name), None, None


def load_model(config, segmenter: str | None = None) -> P2MModel | None:
    """The table ``config.calibration`` names (None for ``none``; ``segmenter`` as in :func:`table_paths`);
    loaded once per path and file version (its modification time and size)."""
    path = table_paths(config, segmenter)[0]
    return None if path is None else _load(str(path), _stamp(path))


def search_scale(window) -> float:
    """``log10`` of the searched raster's area over twice :data:`WINDOW_KM2`, 0 below it: a
    window with a margin, or a somewhat larger one, keeps the table as it was fitted."""
    x0, y0, x1, y1 = window.frame.bounds
    return math.log10(max((x1 - x0) * (y1 - y0) / 1e6 / (2.0 * WINDOW_KM2), 1.0))


def _correction_fields(d, keys: tuple[str, ...], where: str, what: str) -> tuple:
    """The finite numbers ``keys`` of a correction file and its ``meta`` mapping, or a ConfigError naming the file
    and the key (a bool or a string is not a number)."""
    from .._checks import is_finite_number

    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: a {what} is a JSON object, got {type(d).__name__}")
    values = []
    for k in keys:
        if k not in d:
            raise ConfigError(f"{where}: the {what} needs key {k!r}")
        if not is_finite_number(d[k]):
            raise ConfigError(f"{where}: key {k!r}: the {what} needs a finite number, got {d[k]!r:.40}")
        values.append(float(d[k]))
    meta = d.get("meta", {})
    if not isinstance(meta, Mapping):
        raise ConfigError(f"{where}: key 'meta' must be a JSON object, got {type(meta).__name__}")
    return (*values, dict(meta))


@dataclass(frozen=True)
class AreaCorrection:
    """``p -> min(p, sigmoid(logit(p) (1 + slope L) + shift L))`` with ``L`` the
    :func:`search_scale`: identity in a window, and it only ever lowers p_2m."""

    slope: float
    shift: float
    meta: dict = field(default_factory=dict)

    def __call__(self, p: float, scale: float) -> float:
        if scale <= 0.0 or p <= 0.0:
            return p
        q = min(max(p, 1e-6), 1.0 - 1e-6)
        z = math.log(q / (1.0 - q)) * max(1.0 + self.slope * scale, 0.0) + self.shift * scale
        return min(p, 1.0 / (1.0 + math.exp(-z)))

    def to_dict(self) -> dict:
        return {"slope": self.slope, "shift": self.shift, "meta": self.meta}

    @classmethod
    def from_dict(cls, d: Mapping, *, where: str = "table") -> "AreaCorrection":
        slope, shift, meta = _correction_fields(d, ("slope", "shift"), where, "area correction")
        return cls(slope, shift, meta)


@functools.lru_cache(maxsize=8)
def _load_area(path: str, stamp: tuple[int, int] | None = None) -> AreaCorrection | None:
    p = Path(path)
    if not p.is_file():
        return None  # a family without whole-map tuning rows: no correction
    return AreaCorrection.from_dict(load_config_json(p), where=str(p))


def load_area_correction(config, segmenter: str | None = None) -> AreaCorrection | None:
    """The family's area correction, beside its table (None for ``calibration=none`` or a
    table given by path, which is used as it is)."""
    path = table_paths(config, segmenter)[1]
    return None if path is None else _load_area(str(path), _stamp(path))


@dataclass(frozen=True)
class HypothesisCorrection:
    """``p -> sigmoid(intercept + slope logit(p))``: the p_2m of a hypothesis as the table gives it, recalibrated.

    The table is fitted on answers. A runner-up's evidence is the answer's with the one gap that made it a
    runner-up swapped, so the table, read on it, rates a hypothesis too likely (``trust_notes.md``, session 26).
    Fitted by ``eval/fit_p2m_hypotheses.py`` on tuning hypotheses; monotone, so it keeps their order."""

    intercept: float
    slope: float
    meta: dict = field(default_factory=dict)

    def __call__(self, p: float) -> float:
        if p <= 0.0:
            return 0.0
        q = min(p, 1.0 - 1e-6)
        return 1.0 / (1.0 + math.exp(-(self.intercept + self.slope * math.log(q / (1.0 - q)))))

    def to_dict(self) -> dict:
        return {"intercept": self.intercept, "slope": self.slope, "meta": self.meta}

    @classmethod
    def from_dict(cls, d: Mapping, *, where: str = "table") -> "HypothesisCorrection":
        intercept, slope, meta = _correction_fields(d, ("intercept", "slope"), where, "hypotheses' recalibration")
        if slope <= 0.0:
            raise ConfigError(f"{where}: key 'slope': the hypotheses' recalibration must be monotone (a positive "
                              f"slope), got {slope!r}")
        return cls(intercept, slope, meta)


@functools.lru_cache(maxsize=8)
def _load_hypotheses(path: str, stamp: tuple[int, int] | None = None) -> HypothesisCorrection | None:
    p = Path(path)
    if not p.is_file():
        return None  # a family without a fitted recalibration: the table's p_2m as it is
    return HypothesisCorrection.from_dict(load_config_json(p), where=str(p))


@functools.lru_cache(maxsize=8)
def _sha1(path: str, stamp: tuple[int, int] | None = None) -> str:
    import hashlib

    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


def load_hypothesis_correction(config, segmenter: str | None = None) -> HypothesisCorrection | None:
    """The family's recalibration of the hypotheses' p_2m, beside its table (None for ``calibration=none`` or
    a table given by path, which is used as it is). It maps that table's p_2m, so one fitted on another version
    of the table (its ``meta.table_sha1``) is refused."""
    table, _, path = table_paths(config, segmenter)
    corr = None if path is None else _load_hypotheses(str(path), _stamp(path))
    fitted_on = corr.meta.get("table_sha1") if corr is not None else None
    stamp = _stamp(table) if fitted_on is not None else None  # (None: no table there, which load_model says)
    if stamp is not None and fitted_on != _sha1(str(table), stamp):
        raise ConfigError(f"{path}: the hypotheses' recalibration was fitted on another version of {table} "
                          f"(meta.table_sha1); refit it with eval/fit_p2m_hypotheses.py --family {table.stem}")
    return corr
