"""The ``fusion`` segmenter: lidar + cameras, combined as measured evidence per context.

The classical counterpart of the paper's learned context weights, written as a
naive-Bayes combination whose weights are *measured*, not guessed. Each sensor
``s`` gives per-class evidence ``e_s,c`` in [0, 1] where it observed the ground.
Its reading counts as a likelihood ratio: on the tuning towns (seeds 5-7, 20 poses x
day / night / rain each, not the benchmark's town 3) a sensor that said "class c here"
(``e >= 0.5``) was right with rate TPR and wrong with rate FPR, so its reading carries
``LLR+ = log(TPR / FPR)`` when it says present and ``LLR- = log((1 - TPR) / (1 - FPR))``
when it says absent. The fused log-odds of class ``c`` (flat prior) is::

    l_c = sum_s q_s * (e_s,c * LLR+_s,c + (1 - e_s,c) * LLR-_s,c)

over the sensors that observed the pixel, with ``q_s`` in [0, 1] the pixel's quality
(1 for the lidar; for the cameras the signal-to-noise and viewing distance measured
from the images, :mod:`bevclassic.camera.quality`). A class is *decided* where
``|l_c| >= min_evidence``; a pixel is valid where some class is decided, and there every
class keeps its graded posterior ``sigmoid(l_c)``. So:

* where one sensor alone observed, its evidence stands (at its measured strength);
* a confident reading is not diluted by an uncertain one (a near-zero LLR adds ~0);
* a sensor whose readings carry no information in this context (the camera at night:
  drivable LLR +0.34 / -0.38) decides nothing alone, and the fused BEV falls back to
  the lidar there, while its lit, noise-free pixels still add their paint;
* disagreements are settled by strength: by day the lidar's "not road" (-3.05) and the
  camera's "road" (+3.66) nearly cancel, and the camera's "not road" (-1.55) beats the
  lidar's "road" (+1.20), which over-calls road onto flat verges (FPR 0.29).

Where the lidar observed the ground, the camera's road reading counts at most
``camera_road_cap`` (1.0) log-odds either way: the lidar's flat-ground "road" (+1.20)
then stands against the camera's "not road", and its "not road" (-3.05) against the
camera's "road". The simulated tables say the camera's "not road" (-1.55) should win
there; on the real nuScenes keyframe it erased the lidar's road (lidar road IoU 0.876,
fused 0.717 on the same cells) and on the tuning towns the cap lost nothing (180
samples: 0 won / 0 lost with camera_shadow on; with it off R@2m 0.439 -> 0.450;
``camera_notes.md``, round 3b).

The lidar also helps the camera *before* fusion: its occupied cells (and their
shadows) are removed from the IPM, and its flat ground seeds the camera's road
colour model. Optionally (``camera_shadow``, off by default) the ground the occupancy
mask removed is segmented again without the mask and adds its own, much weaker,
measured evidence there (road LLR +1.17 / -0.14 by day). On the tuning towns it won
a net 2-4 samples of 180 (not significant); on the real keyframe it added 3,200 px to
the fused BEV at road IoU 0.18 (2,785 false road px), so it is off.

Default tables (:class:`ContextEvidence` per context; ``(LLR+, LLR-)`` per class), from
``.venv/bin/python eval/bench_camera.py --calibrate 5,6,7 --poses 20`` (``camera_calibration.md``;
measured while ``camera_shadow`` was on by default: its rows now need
``--fusion-set camera_shadow=true``, which leaves the other rows unchanged):

======== ============= ============== ============== ============== ============== ==============
context  input         drivable_area  walkway        ped_crossing   stop_line      divider
======== ============= ============== ============== ============== ============== ==============
day      lidar         +1.20 / -3.05  +1.62 / -0.68  +4.31 / -0.20  +5.48 / -0.03  +3.88 / -0.47
day      camera        +3.66 / -1.55  +3.08 / -1.49  +4.20 / -0.61  +3.54 / -0.09  +3.58 / -0.63
day      camera_shadow +1.17 / -0.14  +1.93 / -0.33  +3.54 / -0.05  +2.96 / -0.01  +4.09 / -0.18
night    lidar         +1.21 / -3.06  +1.63 / -0.68  +4.37 / -0.20  +5.34 / -0.03  +3.86 / -0.45
night    camera        +0.34 / -0.38  +0.90 / -0.16  +4.07 / -0.05  +4.82 / -0.02  +3.57 / -0.11
night    camera_shadow (too few)      +0.85 / -0.06  (too few)      (too few)      +4.92 / -0.07
rain     lidar         +1.02 / -2.90  +1.58 / -0.57  +4.52 / -0.20  (too few)      +3.90 / -0.38
rain     camera        +2.70 / -1.30  +2.93 / -0.99  +3.04 / -0.15  +3.30 / -0.03  +2.98 / -0.57
rain     camera_shadow +1.63 / -0.38  +1.72 / -0.44  +2.96 / -0.07  +3.74 / -0.01  +3.60 / -0.25
======== ============= ============== ============== ============== ============== ==============

Measured on the lidar front end of tree 207c9a9 (the lidar owner changes it in parallel;
re-run the command above when it settles: the fusion only needs its tables to match).
``carpark_area``: the tuning towns have too few car parks to measure; the lidar's
carpark reading uses its drivable values (the same flat-ground cue), the camera has
none. ``night_rain`` is not simulated: rain lidar, night camera at half strength.

Change any entry by name, e.g. ``--set segmenter.options.night.camera.divider=3.5,-0.1``
(or the bench's ``--fusion-set night.camera.divider=3.5,-0.1``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..camera.occupancy import GroundOccupancy, ground_occupancy
from ..camera.quality import CameraQuality, QualityConfig, camera_quality
from ..errors import ConfigError, InputError
from ..geometry import EgoFrame
from ..raster import CLASSES, BEVRaster
from ..registry import register
from ..stages import SensorInput
from .camera import CameraOutput, CameraSegmenter

__all__ = ["ClassEvidence", "ContextEvidence", "FusionSegmenter", "FusionOutput", "fuse_evidence",
           "context_name", "likelihood_ratios"]

_NONE = (0.0, 0.0)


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

    def get(self, cls: str) -> tuple[float, float]:
        return tuple(getattr(self, cls, _NONE))

    def scaled(self, k: float) -> "ClassEvidence":
        return ClassEvidence(**{f.name: (k * getattr(self, f.name)[0], k * getattr(self, f.name)[1])
                                for f in fields(self)})


def _ev(drivable, walkway, crossing, stop, divider, carpark=_NONE) -> ClassEvidence:
    return ClassEvidence(drivable_area=drivable, ped_crossing=crossing, walkway=walkway, stop_line=stop,
                         carpark_area=carpark, divider=divider)


# measured on the tuning towns (see the module docstring); lidar carpark = its drivable cue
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


def _check_thresholds(min_evidence: float, cap: float | None, cap_name: str) -> None:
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
    """Sum of the sensors' measured log-likelihood ratios per class (module docstring).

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
    _check_thresholds(min_evidence, None, "")
    for name, by_class in (caps or {}).items():
        for c, cap in by_class.items():
            _check_thresholds(min_evidence, cap, f"caps[{name!r}][{c!r}]")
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
    layers = np.where(valid & said, 1.0 / (1.0 + np.exp(-logodds)), 0.0).astype(np.float32)
    return BEVRaster(layers, tuple(classes), frame, valid)


@dataclass(frozen=True, eq=False)
class FusionOutput:
    """The fused raster plus each sensor's contribution (for pictures and benchmarks).

    Attributes
    ----------
    bev : BEVRaster, fused.
    lidar : BEVRaster or None
    camera : CameraOutput or None, the lidar-masked camera.
    occupancy : GroundOccupancy or None
    context : str, the evidence table used.
    camera_quality : CameraQuality or None, the per-pixel quality that scaled the camera.
    camera_shadow : BEVRaster or None, the unmasked camera on the ground the mask removed.
    """

    bev: BEVRaster
    lidar: BEVRaster | None
    camera: CameraOutput | None
    occupancy: GroundOccupancy | None
    context: str
    camera_quality: CameraQuality | None = None
    camera_shadow: BEVRaster | None = None


@register("segmenter", "fusion")
class FusionSegmenter:
    """Lidar + cameras fused per class as measured evidence per context (lidar masks the IPM)."""

    @dataclass(frozen=True)
    class Config:
        """Evidence tables per context, the two sensors' options, and how lidar helps the camera.

        day, night, rain, night_rain : ContextEvidence, picked by the sample's context.
        lidar : options of the registered ``lidar`` segmenter.
        camera : options of the ``camera`` segmenter (also sets the canvas).
        occupancy_mask : remove lidar-occupied cells and their shadows from the IPM.
        lidar_seed : seed the camera's road colour model with the lidar's flat ground.
        occupancy_min_returns : raised returns a cell needs to count as occupied for the
            IPM mask (:func:`~bevclassic.camera.occupancy.ground_occupancy`); 2 ignores the
            single floating echoes of rain.
        camera_shadow : also segment the images without the lidar mask and add that
            evidence (``camera_shadow`` table) on the ground the mask removed. Off: it
            over-calls road on real images (module docstring).
        min_evidence : |log-odds| (> 0) needed to decide a class at a pixel (see
            :func:`fuse_evidence`); a pixel is valid where some class is decided.
        camera_road_cap : where the lidar observed the ground, the camera's
            drivable_area reading adds at most this many log-odds (>= 0) either way (None: no
            cap), so the lidar decides the road surface it measured.
        camera_quality : scale the camera's evidence per pixel by its measured quality.
        quality : the quality's options (:class:`~bevclassic.camera.quality.QualityConfig`).
        """

        day: ContextEvidence = field(default_factory=ContextEvidence)
        night: ContextEvidence = field(default_factory=lambda: ContextEvidence(
            _LIDAR_NIGHT, _CAMERA_NIGHT, _SHADOW_NIGHT))
        rain: ContextEvidence = field(default_factory=lambda: ContextEvidence(
            _LIDAR_RAIN, _CAMERA_RAIN, _SHADOW_RAIN))
        night_rain: ContextEvidence = field(default_factory=lambda: ContextEvidence(
            _LIDAR_RAIN, _CAMERA_NIGHT.scaled(0.5), _SHADOW_NIGHT.scaled(0.5)))
        lidar: dict[str, Any] = field(default_factory=dict)
        camera: CameraSegmenter.Config = field(default_factory=CameraSegmenter.Config)
        occupancy_mask: bool = True
        lidar_seed: bool = True
        occupancy_min_returns: int = 2
        camera_shadow: bool = False
        min_evidence: float = 0.5
        camera_road_cap: float | None = 1.0
        camera_quality: bool = True
        quality: QualityConfig = field(default_factory=QualityConfig)

        def __post_init__(self):
            _check_thresholds(self.min_evidence, self.camera_road_cap, "camera_road_cap")

    def __init__(self, config: "FusionSegmenter.Config"):
        self.config = config
        self.camera = CameraSegmenter(config.camera)
        self.frame: EgoFrame = self.camera.frame
        self._lidar = None

    def _lidar_segmenter(self):
        if self._lidar is None:
            from ..registry import create

            try:
                self._lidar = create("segmenter", "lidar", self.config.lidar)
            except ConfigError as e:
                if "unknown segmenter 'lidar'" not in str(e):
                    raise
                self._lidar = _DirectLidar(self.frame)
        return self._lidar

    def _quality(self, cam: CameraOutput) -> CameraQuality:
        return camera_quality(cam.ipm, cam.images, max_range_m=self.config.camera.ipm.max_range_m,
                              config=self.config.quality)

    def segment(self, inputs: SensorInput) -> BEVRaster:
        return self.run(inputs).bev

    def run(self, inputs: SensorInput) -> FusionOutput:
        sensors = inputs.sensors or {}
        has_lidar, has_cam = "lidar" in sensors, bool(sensors.get("cameras"))
        if not has_lidar and not has_cam:
            raise InputError("the 'fusion' segmenter needs sensors.lidar and/or sensors.cameras", key="sensors")
        ctx = context_name(inputs.context)
        table: ContextEvidence = getattr(self.config, ctx)
        rasters: dict[str, BEVRaster] = {}
        qmap: dict[str, np.ndarray] = {}  # per-pixel quality of the camera inputs
        lidar_bev = occ = cam = shadow = quality = None
        if has_lidar:
            lidar_bev = self._lidar_segmenter().segment(inputs)
            if lidar_bev.frame != self.frame:
                lidar_bev = lidar_bev.resampled(self.frame.resolution, self.frame.shape)
            rasters["lidar"] = lidar_bev.with_classes(CLASSES)
            occ = ground_occupancy(_read_cloud(inputs).xyz, self.frame,
                                   min_obstacle_returns=self.config.occupancy_min_returns)
        if has_cam:
            seed = None
            if occ is not None and self.config.lidar_seed:
                seed = occ.ground & (rasters["lidar"].layer("drivable_area") >= 0.5)
            use_occ = occ is not None and self.config.occupancy_mask
            cam = self.camera.run(inputs, obstacle_height=occ.obstacle_height if use_occ else None,
                                  obstacle_bottom=occ.obstacle_bottom if use_occ else None, seed=seed)
            rasters["camera"] = cam.bev
            if self.config.camera_quality:
                quality = self._quality(cam)
                qmap["camera"] = quality.quality
            if use_occ and self.config.camera_shadow:
                plain = self.camera.run(inputs, seed=seed)
                hidden = plain.bev.valid & ~cam.bev.valid
                shadow = BEVRaster(np.where(hidden, plain.bev.layers, 0.0).astype(np.float32), plain.bev.classes,
                                   plain.bev.frame, hidden)
                rasters["camera_shadow"] = shadow
                if self.config.camera_quality:
                    qmap["camera_shadow"] = self._quality(plain).quality
        tables = {"lidar": table.lidar, "camera": table.camera, "camera_shadow": table.camera_shadow}
        capped = caps = None
        if lidar_bev is not None and self.config.camera_road_cap is not None:
            capped = rasters["lidar"].valid
            caps = {n: {"drivable_area": self.config.camera_road_cap} for n in ("camera", "camera_shadow")}
        bev = fuse_evidence(rasters, tables, min_evidence=self.config.min_evidence, quality=qmap or None,
                            capped=capped, caps=caps)
        return FusionOutput(bev, lidar_bev, cam, occ, ctx, quality, shadow)


def _read_cloud(inputs: SensorInput):
    from ..lidar import read_point_cloud

    s = inputs.sensors
    root = Path(inputs.root) if inputs.root is not None else Path(".")
    T = np.asarray(s["T_ego_lidar"], float) if "T_ego_lidar" in s else None
    return read_point_cloud(root / s["lidar"], s.get("lidar_format"), T=T)


class _DirectLidar:
    """Stand-in while the registered ``lidar`` segmenter is absent: ``lidar_bev`` on the sweep."""

    def __init__(self, frame: EgoFrame):
        self.frame = frame

    def segment(self, inputs: SensorInput) -> BEVRaster:
        from ..lidar import lidar_bev

        return lidar_bev(_read_cloud(inputs), frame=self.frame).raster
