"""Per-class evidence of several sensors, combined as measured log-likelihood ratios.

The classical counterpart of the paper's learned context weights: a naive-Bayes
combination whose weights are measured, not guessed. Each sensor ``s`` gives per-class
evidence ``e_s,c`` in [0, 1] where it observed the ground. Its reading counts as a
likelihood ratio: a sensor that said "class c here" (``e >= 0.5``) is right with rate TPR
and wrong with rate FPR on the tuning towns, so its reading carries
``LLR+ = log(TPR / FPR)`` when it says present and ``LLR- = log((1 - TPR) / (1 - FPR))``
when it says absent. The fused log-odds of class ``c`` (flat prior) is::

    l_c = sum_s q_s * (e_s,c * LLR+_s,c + (1 - e_s,c) * LLR-_s,c)

over the sensors that observed the pixel, with ``q_s`` in [0, 1] the pixel's quality
(1 for the lidar; for the cameras :mod:`bevclassic.camera.quality`). A class is
*decided* where ``|l_c| >= min_evidence``; a pixel is valid where some class is decided,
and there every class keeps its graded posterior ``sigmoid(l_c)``. So a sensor alone
stands at its measured strength, a confident reading is not diluted by an uncertain one
(a near-zero LLR adds ~0), a sensor whose readings carry no information in a context
decides nothing alone, and disagreements are settled by measured strength.

The default tables (:data:`DEFAULT_TABLES`, one :class:`ContextEvidence` per context) were
measured with ``eval/bench_camera.py --calibrate`` (:func:`likelihood_ratios` turns its
confusion counts into the table entries); how they were measured, what they say and
the tuning history are in ``eval/results/camera_notes.md`` and
``eval/results/camera_calibration.md``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from ..raster import CLASSES, BEVRaster

__all__ = ["ClassEvidence", "ContextEvidence", "DEFAULT_TABLES", "fuse_evidence", "context_name",
           "likelihood_ratios", "check_thresholds"]

_NONE = (0.0, 0.0)
#: the largest table entry: odds of 10^13 to 1 (the measured ones are below 6). Entries of 1e38 ran, the
#: fused sum overflowed to inf (numpy printed an overflow warning) and stood for evidence nobody measured
MAX_LLR = 30.0


@dataclass(frozen=True)
class ClassEvidence:
    """What one sensor's reading is worth, per class: ``(LLR+, LLR-)`` in natural log-odds.

    ``LLR+`` is added where the sensor says the class is there (evidence 1), ``LLR-``
    where it says it is not (evidence 0), linearly in between; ``(0, 0)`` ignores the
    sensor for that class.
    """

    drivable_area: tuple[float, float] = _NONE
    ped_crossing: tuple[float, float] = _NONE
    walkway: tuple[float, float] = _NONE
    stop_line: tuple[float, float] = _NONE
    carpark_area: tuple[float, float] = _NONE
    divider: tuple[float, float] = _NONE

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            ok = isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)
            if not ok or not all(np.isfinite(v)) or v[0] < 0 or v[1] > 0:
                raise ValueError(f"{f.name} must be (LLR+ >= 0, LLR- <= 0), finite, got {v!r}")
            if max(abs(v[0]), abs(v[1])) > MAX_LLR:
                raise ValueError(f"{f.name} must be natural log-odds within +-{MAX_LLR:g} (the measured ones are "
                                 f"below 6), got {v!r}")

    def get(self, cls: str) -> tuple[float, float]:
        return tuple(getattr(self, cls, _NONE))

    def scaled(self, k: float) -> "ClassEvidence":
        return ClassEvidence(**{f.name: (k * getattr(self, f.name)[0], k * getattr(self, f.name)[1])
                                for f in fields(self)})


def _ev(drivable, walkway, crossing, stop, divider, carpark=_NONE) -> ClassEvidence:
    return ClassEvidence(drivable_area=drivable, ped_crossing=crossing, walkway=walkway, stop_line=stop,
                         carpark_area=carpark, divider=divider)


# measured on the tuning towns 5-7 (eval/results/camera_calibration.md). carpark_area: the towns
# have too few car parks to measure; the lidar's carpark reading is its drivable cue (the same
# flat ground), the camera has none
_LIDAR_DAY = _ev((1.20, -3.05), (1.62, -0.68), (4.31, -0.20), (5.48, -0.03), (3.88, -0.47), (1.20, -3.05))
_LIDAR_NIGHT = _ev((1.21, -3.06), (1.63, -0.68), (4.37, -0.20), (5.34, -0.03), (3.86, -0.45), (1.21, -3.06))
_LIDAR_RAIN = _ev((1.02, -2.90), (1.58, -0.57), (4.52, -0.20), _NONE, (3.90, -0.38), (1.02, -2.90))
_CAMERA_DAY = _ev((3.66, -1.55), (3.08, -1.49), (4.20, -0.61), (3.54, -0.09), (3.58, -0.63))
_CAMERA_NIGHT = _ev((0.34, -0.38), (0.90, -0.16), (4.07, -0.05), (4.82, -0.02), (3.57, -0.11))
_CAMERA_RAIN = _ev((2.70, -1.30), (2.93, -0.99), (3.04, -0.15), (3.30, -0.03), (2.98, -0.57))
_SHADOW_DAY = _ev((1.17, -0.14), (1.93, -0.33), (3.54, -0.05), (2.96, -0.01), (4.09, -0.18))
_SHADOW_NIGHT = _ev(_NONE, (0.85, -0.06), _NONE, _NONE, (4.92, -0.07))
_SHADOW_RAIN = _ev((1.63, -0.38), (1.72, -0.44), (2.96, -0.07), (3.74, -0.01), (3.60, -0.25))


@dataclass(frozen=True)
class ContextEvidence:
    """The evidence tables of one context.

    lidar : the lidar BEV's readings.
    camera : the lidar-masked, lidar-seeded camera BEV's readings.
    camera_shadow : the camera segmented without the lidar mask, on the ground that the
        mask removed (occupied cells and their shadows) only.
    """

    lidar: ClassEvidence = field(default_factory=lambda: _LIDAR_DAY)
    camera: ClassEvidence = field(default_factory=lambda: _CAMERA_DAY)
    camera_shadow: ClassEvidence = field(default_factory=lambda: _SHADOW_DAY)


#: the tables of each context. ``night_rain`` is not simulated: the rain lidar and the night
#: camera at half strength
DEFAULT_TABLES: dict[str, ContextEvidence] = {
    "day": ContextEvidence(),
    "night": ContextEvidence(_LIDAR_NIGHT, _CAMERA_NIGHT, _SHADOW_NIGHT),
    "rain": ContextEvidence(_LIDAR_RAIN, _CAMERA_RAIN, _SHADOW_RAIN),
    "night_rain": ContextEvidence(_LIDAR_RAIN, _CAMERA_NIGHT.scaled(0.5), _SHADOW_NIGHT.scaled(0.5)),
}


def context_name(context: dict | None) -> str:
    """'day', 'night', 'rain' or 'night_rain' from a sample's context booleans."""
    c = context or {}
    night, rain = bool(c.get("night", False)), bool(c.get("rain", False))
    return "night_rain" if night and rain else "night" if night else "rain" if rain else "day"


def likelihood_ratios(counts, *, min_positive: int = 50, min_said: int = 20) -> tuple[float, float]:
    """``(LLR+, LLR-)`` of a binary reading from its confusion counts.

    Parameters
    ----------
    counts : (tp, fn, fp, tn), pixels where the sensor observed the ground and the truth is
        known (reading = evidence >= 0.5).
    min_positive, min_said : with fewer true pixels or fewer "present" readings than this
        the reading is not measured and carries nothing: (0, 0).

    Returns
    -------
    (LLR+, LLR-), natural log, Laplace-smoothed rates, clipped to LLR+ >= 0 >= LLR- and
    rounded to 0.01 (the precision of the tables).
    """
    tp, fn, fp, tn = (float(x) for x in counts)
    if tp + fn < min_positive or tp + fp < min_said:
        return _NONE
    tpr, fpr = (tp + 1) / (tp + fn + 2), (fp + 1) / (fp + tn + 2)
    return (round(max(0.0, float(np.log(tpr / fpr))), 2), round(min(0.0, float(np.log((1 - tpr) / (1 - fpr)))), 2))


def check_thresholds(min_evidence: float, cap: float | None, cap_name: str) -> None:
    # min_evidence <= 0 would make every pixel valid, also where no sensor looked; a
    # negative cap would clip every capped reading to -cap (np.clip with min > max)
    if not min_evidence > 0:
        raise ValueError(f"min_evidence must be > 0, got {min_evidence!r}")
    if cap is not None and not cap >= 0:
        raise ValueError(f"{cap_name} (a log-odds cap) must be >= 0, got {cap!r}")


def fuse_evidence(rasters: dict[str, BEVRaster], tables: dict[str, ClassEvidence], *,
                  classes=CLASSES, min_evidence: float = 0.5,
                  quality: dict[str, np.ndarray] | None = None,
                  capped: np.ndarray | None = None,
                  caps: dict[str, dict[str, float]] | None = None) -> BEVRaster:
    """Sum of the sensors' measured log-likelihood ratios per class (see the module docstring).

    Parameters
    ----------
    rasters : {name: BEVRaster}, same frame (e.g. "lidar", "camera", "camera_shadow").
    tables : {name: ClassEvidence}; a raster without a table raises ValueError.
    classes : output classes.
    min_evidence : a class is decided at a pixel where ``|l_c|`` reaches this (log-odds, > 0;
        0.5 = posterior 0.62 / 0.38 under a flat prior); the pixel is valid where some
        class is decided.
    quality : {name: (H, W) float in [0, 1]}, optional; scales that sensor's readings
        per pixel (0 = that pixel of the sensor counts as unobserved).
    capped : (H, W) bool, optional; the pixels where ``caps`` apply.
    caps : {name: {class: cap}}, optional; on ``capped`` pixels that sensor's reading of
        that class adds at most ``cap`` (>= 0) log-odds either way (e.g. the camera's road
        where the lidar observed the ground); ignored without ``capped``.

    Returns
    -------
    BEVRaster: evidence ``sigmoid(l_c)`` on valid pixels (0 for a class no sensor with a
    table entry observed there, and 0 off the valid pixels); ``valid`` as above.
    """
    if not rasters:
        raise ValueError("fuse_evidence needs at least one sensor raster")
    check_thresholds(min_evidence, None, "")
    for name, by_class in (caps or {}).items():
        for c, cap in by_class.items():
            check_thresholds(min_evidence, cap, f"caps[{name!r}][{c!r}]")
    frame = next(iter(rasters.values())).frame
    if capped is not None and np.shape(capped) != frame.shape:
        # np.where would broadcast e.g. one row of it over the canvas without a word
        raise ValueError(f"capped has shape {np.shape(capped)}, expected {frame.shape}")
    logodds = np.zeros((len(classes),) + frame.shape, np.float32)
    said = np.zeros(logodds.shape, bool)  # some sensor with a table entry looked
    for name, r in rasters.items():
        if r.frame != frame:
            raise ValueError(f"sensor raster {name!r} is on {r.frame}, expected {frame}")
        if name not in tables:
            raise ValueError(f"no evidence table for sensor {name!r} (have {sorted(tables)})")
        t = r.valid.astype(np.float32)
        if quality is not None and name in quality:
            q = np.asarray(quality[name], np.float32)
            if q.shape != frame.shape:
                raise ValueError(f"quality of {name!r} has shape {q.shape}, expected {frame.shape}")
            t = t * np.clip(q, 0.0, 1.0)
        for i, c in enumerate(classes):
            pos, neg = tables[name].get(c)
            if (pos == 0 and neg == 0) or c not in r.classes:
                continue
            e = np.clip(r.layer(c), 0.0, 1.0)
            llr = t * (e * pos + (1.0 - e) * neg)
            cap = (caps or {}).get(name, {}).get(c)
            if cap is not None and capped is not None:
                llr = np.where(capped, np.clip(llr, -cap, cap), llr)
            logodds[i] += llr
            said[i] |= t > 0
    valid = np.any(np.abs(logodds) >= min_evidence, axis=0)
    # on a valid pixel every class keeps its graded posterior, also a weak one (a faint
    # "no stop line" is still 0.48, not 0.5): on towns 5-7 zeroing the undecided classes
    # cost 14 samples against 6 won. A class that no sensor with a table entry looked at
    # reads 0, as in the sensors' own rasters, rather than a flat 0.5.
    # several sensors' sums may pass float32's exp range: the posterior is 0 or 1 there anyway
    layers = np.where(valid & said, 1.0 / (1.0 + np.exp(-np.clip(logodds, -60.0, 60.0))), 0.0).astype(np.float32)
    return BEVRaster(layers, tuple(classes), frame, valid)


