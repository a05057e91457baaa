"""The ``fusion`` segmenter: lidar + cameras, combined with context-aware weights.

The classical counterpart of the paper's learned context weights. Each sensor
gives per-class evidence ``e_s`` in [0, 1] and a validity ``v_s`` (observed
there); the fused evidence of class ``c`` is the weighted mean over the sensors
that observed the pixel::

    e_c = sum_s w[ctx][s][c] * v_s * e_s,c / sum_s w[ctx][s][c] * v_s

with the weight table ``w`` chosen by the sample's context (``day``, ``night``,
``rain``, ``night_rain``). A class is decided at a pixel where the summed weight
of the sensors that observed it reaches ``min_support`` (so a distrusted sensor
alone decides nothing); the pixel is valid where some class is decided. With the
default tables every camera drivable weight reaches ``min_support`` except in
``night_rain``, so the fused validity is the *union* of what the lidar and the
camera observed, and each class's evidence comes from the sensors trusted for it
in that context. The lidar also helps the camera *before* fusion: its occupied
cells (and their shadows) are removed from the IPM, and its flat ground seeds the
camera's road colour model.

Default table (why):

======== ================================ =======================================
context  lidar                            camera
======== ================================ =======================================
day      drivable, carpark 1.0; walkway   road 0.6, markings 0.5, walkway 0.6
         0.3 and paint 0.3 (the camera    (colour leaks onto sidewalks and
         sees both better by day)         verges); no carpark
night    drivable, walkway, carpark 1.0;  road 0.3, markings 0.3, walkway 0 (only
         paint 0.5                        lit ground is observed: headlights and
                                          street lights; noise)
rain     as day (paint 0.3: damped,       road 0.5, markings 0.3, walkway 0.5
         dropped returns on a wet road)   (haze, glare blobs look like paint)
night +  geometry 1.0, paint 0.4          as night before tuning (road 0.1,
rain     (untuned)                        markings 0.2): the lidar alone decides
======== ================================ =======================================

How the entries were chosen, on a tuning town (seed 5, 30 poses x day / night /
rain, not the benchmark's seed 3), by localization R@2m of the fused BEV (the lidar
front end was being changed in parallel, so only variants scored on the same cached
sensor BEVs are compared with each other):

* rain: first lidar paint 0.15 / camera markings 0.5 (the textbook "trust lidar
  intensity less"); that made the fused divider IoU 0.09 against 0.20 for the
  lidar alone, because the simulated rain camera's glare is worse for paint than
  the damped lidar intensity; 0.4 / 0.3 gave 0.18 (session 1; lidar paint is 0.3
  now, see the last point).
* night: camera weights 0.1 / 0.2 (below ``min_support``: fused = lidar) gave
  0.30; 0.3 / 0.3 (the camera's lit ground joins the validity) 0.37; 0.5 / 0.5,
  0.3 / 0.6 and 0.6 / 0.3 0.33 each (n = 30: one sample is 0.033). This did not
  transfer to the benchmark town (seed 3, n = 40): night fused 0.275 vs lidar 0.375
  (paired 2 vs 6); 0.1 / 0.2 would make the fused night equal the lidar's.
* walkway: the camera's walkway (light achromatic ground beside the road, see
  :mod:`bevclassic.camera.segment`) at weight 0.6 / 0.5 instead of 0 lifted the
  fused R@2m 0.33 -> 0.37 over the 90 samples (1.0 / 1.0: the same).
* day / rain lidar walkway and paint 1.0 / 0.5 (0.4 in rain) -> 0.3: fused R@2m over
  the 60 day + rain samples 0.42 -> 0.45 (paired 2 right-only vs 0: not significant;
  kept because it is the design rule: camera paint and sidewalks by day, lidar
  geometry always). The unmasked camera alone scored 0.48 there: by day the fusion
  does not beat the camera (it wins at night, where the camera alone finds nothing).
  Lidar paint is not trusted less in rain than by day: the rain camera's markings
  are worse still, and below ``min_support`` the lidar-only paint would be dropped.

Measured with ``eval/bench_camera.py`` (``eval/results/camera.md``, town seed 3,
with the paired counts behind the "fused better than either" claim).

Change any entry by name, e.g. ``--set segmenter.options.night.camera.divider=0.5``
(or the bench's ``--fusion-set night.camera.divider=0.5``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..camera.occupancy import GroundOccupancy, ground_occupancy
from ..errors import ConfigError, InputError
from ..geometry import EgoFrame
from ..raster import CLASSES, BEVRaster
from ..registry import register
from ..stages import SensorInput
from .camera import CameraOutput, CameraSegmenter

__all__ = ["ClassWeights", "SensorWeights", "FusionSegmenter", "FusionOutput", "fuse_evidence",
           "context_name"]


@dataclass(frozen=True)
class ClassWeights:
    """Trust in one sensor, per class (0 = ignore that sensor for the class)."""

    drivable_area: float = 1.0
    ped_crossing: float = 1.0
    walkway: float = 1.0
    stop_line: float = 1.0
    carpark_area: float = 1.0
    divider: float = 1.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and 0.0 <= v < float("inf")):
                raise ValueError(f"weight {f.name} must be a finite number >= 0, got {v!r}")

    def get(self, cls: str) -> float:
        return float(getattr(self, cls, 0.0))


def _lidar(paint: float, walk: float = 1.0) -> ClassWeights:
    return ClassWeights(drivable_area=1.0, ped_crossing=paint, walkway=walk, stop_line=paint,
                        carpark_area=1.0, divider=paint)


def _camera(road: float, marks: float, walk: float = 0.0) -> ClassWeights:
    return ClassWeights(drivable_area=road, ped_crossing=marks, walkway=walk, stop_line=marks,
                        carpark_area=0.0, divider=marks)


@dataclass(frozen=True)
class SensorWeights:
    """The weight table of one context."""

    lidar: ClassWeights = field(default_factory=lambda: _lidar(0.3, 0.3))
    camera: ClassWeights = field(default_factory=lambda: _camera(0.6, 0.5, 0.6))


def context_name(context: dict | None) -> str:
    """'day', 'night', 'rain' or 'night_rain' from a sample's context booleans."""
    c = context or {}
    night, rain = bool(c.get("night", False)), bool(c.get("rain", False))
    return "night_rain" if night and rain else "night" if night else "rain" if rain else "day"


def fuse_evidence(rasters: dict[str, BEVRaster], weights: SensorWeights, *,
                  classes=CLASSES, min_support: float = 0.0) -> BEVRaster:
    """Weighted per-class mean of sensor evidence over the sensors that observed each pixel.

    Parameters
    ----------
    rasters : {"lidar": BEVRaster, "camera": BEVRaster}, same frame; either may be absent.
    weights : SensorWeights of the sample's context.
    classes : output classes.
    min_support : a class is decided at a pixel only where the summed weight of the
        sensors observing it reaches this (a distrusted sensor alone decides nothing).

    Returns
    -------
    BEVRaster with ``valid`` = some class reaches ``min_support`` (and a non-zero weight).
    """
    if not rasters:
        raise ValueError("fuse_evidence needs at least one sensor raster")
    frame = next(iter(rasters.values())).frame
    num = np.zeros((len(classes),) + frame.shape, np.float32)
    den = np.zeros_like(num)
    for name, r in rasters.items():
        if r.frame != frame:
            raise ValueError(f"sensor raster {name!r} is on {r.frame}, expected {frame}")
        table: ClassWeights = getattr(weights, name)
        v = r.valid.astype(np.float32)
        for i, c in enumerate(classes):
            w = table.get(c)
            if w <= 0 or c not in r.classes:
                continue
            num[i] += w * v * r.layer(c)
            den[i] += w * v
    supported = (den > 0) & (den >= min_support)
    layers = np.where(supported, num / np.maximum(den, 1e-12), 0.0).astype(np.float32)
    valid = np.any(supported, axis=0)
    return BEVRaster(layers, tuple(classes), frame, valid)


@dataclass(frozen=True, eq=False)
class FusionOutput:
    """The fused raster plus each sensor's contribution (for pictures and benchmarks).

    Attributes
    ----------
    bev : BEVRaster, fused.
    lidar : BEVRaster or None
    camera : CameraOutput or None
    occupancy : GroundOccupancy or None
    context : str, the weight table used.
    """

    bev: BEVRaster
    lidar: BEVRaster | None
    camera: CameraOutput | None
    occupancy: GroundOccupancy | None
    context: str


@register("segmenter", "fusion")
class FusionSegmenter:
    """Lidar + cameras fused per class with day/night/rain weights (lidar masks the IPM)."""

    @dataclass(frozen=True)
    class Config:
        """Weight tables per context, the two sensors' options, and how lidar helps the camera.

        lidar : options of the registered ``lidar`` segmenter.
        camera : options of the ``camera`` segmenter (also sets the canvas).
        occupancy_mask : remove lidar-occupied cells and their shadows from the IPM.
        lidar_seed : seed the camera's road colour model with the lidar's flat ground.
        occupancy_min_returns : raised returns a cell needs to count as occupied for the
            IPM mask (:func:`~bevclassic.camera.occupancy.ground_occupancy`); 2 ignores the
            single floating echoes of rain.
        min_support : summed weight needed to decide a class at a pixel: with the default
            night table the camera alone (weights 0.1-0.2) decides nothing where the lidar
            did not look.
        """

        day: SensorWeights = field(default_factory=SensorWeights)
        night: SensorWeights = field(default_factory=lambda: SensorWeights(
            lidar=_lidar(0.5), camera=_camera(0.3, 0.3)))
        rain: SensorWeights = field(default_factory=lambda: SensorWeights(
            lidar=_lidar(0.3, 0.3), camera=_camera(0.5, 0.3, 0.5)))
        night_rain: SensorWeights = field(default_factory=lambda: SensorWeights(
            lidar=_lidar(0.4), camera=_camera(0.1, 0.2)))
        lidar: dict[str, Any] = field(default_factory=dict)
        camera: CameraSegmenter.Config = field(default_factory=CameraSegmenter.Config)
        occupancy_mask: bool = True
        lidar_seed: bool = True
        occupancy_min_returns: int = 2
        min_support: float = 0.3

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

    def segment(self, inputs: SensorInput) -> BEVRaster:
        return self.run(inputs).bev

    def run(self, inputs: SensorInput) -> FusionOutput:
        sensors = inputs.sensors or {}
        has_lidar, has_cam = "lidar" in sensors, bool(sensors.get("cameras"))
        if not has_lidar and not has_cam:
            raise InputError("the 'fusion' segmenter needs sensors.lidar and/or sensors.cameras", key="sensors")
        ctx = context_name(inputs.context)
        weights: SensorWeights = getattr(self.config, ctx)
        rasters: dict[str, BEVRaster] = {}
        lidar_bev = occ = cam = None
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
        bev = fuse_evidence(rasters, weights, min_support=self.config.min_support)
        return FusionOutput(bev, lidar_bev, cam, occ, ctx)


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
