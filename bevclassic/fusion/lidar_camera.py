"""Lidar + cameras -> one BEV: the lidar helps the camera, then both count as measured evidence.

Two steps (:func:`fuse_lidar_camera`):

1. The lidar helps the camera *before* fusion. Its occupied cells and the ground they
   hide are removed from the IPM (a car's roof projected to the ground is not road),
   and its flat road ground seeds the camera's road colour model.
2. Both BEVs count as measured evidence (:func:`~bevclassic.fusion.evidence.fuse_evidence`,
   the tables of the sample's context), the camera's scaled per pixel by its measured
   quality (:mod:`bevclassic.camera.quality`). Where the lidar observed the ground, the
   camera's road reading counts at most ``camera_road_cap`` log-odds either way: the
   lidar measured that road surface, and on the real nuScenes keyframe an uncapped camera
   "not road" erased it.

Optionally (``camera_shadow``) the ground the occupancy mask removed is segmented again
without the mask and adds its own, much weaker, evidence there; it over-calls road on
real images, so it is off. The measurements behind each default are in
``eval/results/camera_notes.md``.

This module reads no files: the caller passes the lidar BEV and points it built from the
sample's sweeps, and the camera stage on the images it read.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..camera.occupancy import GroundOccupancy, ground_occupancy
from ..camera.quality import CameraQuality, QualityConfig, camera_quality
from ..geometry import EgoFrame
from ..raster import CLASSES, BEVRaster
from .evidence import DEFAULT_TABLES, ContextEvidence, check_thresholds, context_name, fuse_evidence

if TYPE_CHECKING:
    from ..segmentation.camera import CameraOutput

__all__ = ["FusionConfig", "FusionOutput", "fuse_lidar_camera"]


@dataclass(frozen=True)
class FusionConfig:
    """Evidence tables per context, and how the lidar helps the camera.

    day, night, rain, night_rain : ContextEvidence, picked by the sample's context.
    occupancy_mask : remove lidar-occupied cells and their shadows from the IPM.
    lidar_seed : seed the camera's road colour model with the lidar's flat ground.
    occupancy_min_returns : raised returns a cell needs to count as occupied for the
        IPM mask (:func:`~bevclassic.camera.occupancy.ground_occupancy`); 2 ignores the
        single floating echoes of rain.
    camera_shadow : also segment the images without the lidar mask and add that
        evidence (``camera_shadow`` table) on the ground the mask removed. Off: it
        over-calls road on real images.
    min_evidence : |log-odds| (> 0) needed to decide a class at a pixel (see
        :func:`~bevclassic.fusion.evidence.fuse_evidence`); a pixel is valid where some
        class is decided.
    camera_road_cap : where the lidar observed the ground, the camera's
        drivable_area reading adds at most this many log-odds (>= 0) either way (None: no
        cap), so the lidar decides the road surface it measured.
    camera_quality : scale the camera's evidence per pixel by its measured quality.
    quality : the quality's options (:class:`~bevclassic.camera.quality.QualityConfig`).
    """

    day: ContextEvidence = field(default_factory=lambda: DEFAULT_TABLES["day"])
    night: ContextEvidence = field(default_factory=lambda: DEFAULT_TABLES["night"])
    rain: ContextEvidence = field(default_factory=lambda: DEFAULT_TABLES["rain"])
    night_rain: ContextEvidence = field(default_factory=lambda: DEFAULT_TABLES["night_rain"])
    occupancy_mask: bool = True
    lidar_seed: bool = True
    occupancy_min_returns: int = 2
    camera_shadow: bool = False
    min_evidence: float = 0.5
    camera_road_cap: float | None = 1.0
    camera_quality: bool = True
    quality: QualityConfig = field(default_factory=QualityConfig)

    def __post_init__(self):
        check_thresholds(self.min_evidence, self.camera_road_cap, "camera_road_cap")


@dataclass(frozen=True, eq=False)
class FusionOutput:
    """The fused raster plus each sensor's contribution (for pictures and benchmarks).

    Attributes
    ----------
    bev : BEVRaster, fused.
    lidar : BEVRaster or None, on the fused canvas.
    camera : CameraOutput or None, the lidar-masked camera.
    occupancy : GroundOccupancy or None
    context : str, the evidence table used.
    camera_quality : CameraQuality or None, the per-pixel quality that scaled the camera.
    camera_shadow : BEVRaster or None, the unmasked camera on the ground the mask removed.
    """

    bev: BEVRaster
    lidar: BEVRaster | None
    camera: "CameraOutput | None"
    occupancy: GroundOccupancy | None
    context: str
    camera_quality: CameraQuality | None = None
    camera_shadow: BEVRaster | None = None


#: runs the camera segmentation of a sample's (already read) images, optionally with the
#: lidar's occupancy (``obstacle_height``, ``obstacle_bottom``) and road seed (``seed``),
#: each an (H, W) array on the fused canvas or None
CameraStage = Callable[..., "CameraOutput"]


def fuse_lidar_camera(frame: EgoFrame, *, context: dict | None, config: FusionConfig = FusionConfig(),
                      lidar: BEVRaster | None = None, points: np.ndarray | None = None,
                      camera: CameraStage | None = None, camera_range_m: float = 0.0) -> FusionOutput:
    """Fuse a sample's lidar BEV and camera segmentation (see the module docstring).

    Parameters
    ----------
    frame : EgoFrame, the fused canvas (the camera's).
    context : the sample's context booleans (``night``, ``rain``); picks the tables.
    config : FusionConfig
    lidar : BEVRaster, optional; the lidar BEV (resampled to ``frame`` if on another canvas).
    points : (N, >=3) float, ego frame, optional; the points ``lidar`` was built from
        (every accumulated sweep), for the occupancy that helps the camera. Needed with ``lidar``.
    camera : CameraStage, optional; called once, twice with ``camera_shadow``.
    camera_range_m : the IPM's range limit (the camera quality's distance scale).

    Returns
    -------
    FusionOutput
    """
    if lidar is None and camera is None:
        raise ValueError("fuse_lidar_camera needs a lidar BEV and/or a camera stage")
    if lidar is not None and points is None:
        raise ValueError("fuse_lidar_camera needs the lidar's points with its BEV")
    cfg = config
    ctx = context_name(context)
    table: ContextEvidence = getattr(cfg, ctx)
    rasters: dict[str, BEVRaster] = {}
    qmap: dict[str, np.ndarray] = {}  # per-pixel quality of the camera inputs
    occ = cam = shadow = quality = None
    if lidar is not None:
        if lidar.frame != frame:
            lidar = lidar.resampled(frame.resolution, frame.shape)
        rasters["lidar"] = lidar.with_classes(CLASSES)
        occ = ground_occupancy(points, frame, min_obstacle_returns=cfg.occupancy_min_returns)
    if camera is not None:
        seed = None
        if occ is not None and cfg.lidar_seed:
            seed = occ.ground & (rasters["lidar"].layer("drivable_area") >= 0.5)
        use_occ = occ is not None and cfg.occupancy_mask
        cam = camera(obstacle_height=occ.obstacle_height if use_occ else None,
                     obstacle_bottom=occ.obstacle_bottom if use_occ else None, seed=seed)
        rasters["camera"] = cam.bev
        if cfg.camera_quality:
            quality = camera_quality(cam.ipm, cam.images, max_range_m=camera_range_m, config=cfg.quality)
            qmap["camera"] = quality.quality
        if use_occ and cfg.camera_shadow:
            plain = camera(obstacle_height=None, obstacle_bottom=None, seed=seed)
            hidden = plain.bev.valid & ~cam.bev.valid
            shadow = BEVRaster(np.where(hidden, plain.bev.layers, 0.0).astype(np.float32), plain.bev.classes,
                               plain.bev.frame, hidden)
            rasters["camera_shadow"] = shadow
            if cfg.camera_quality:
                qmap["camera_shadow"] = camera_quality(plain.ipm, plain.images, max_range_m=camera_range_m,
                                                       config=cfg.quality).quality
    tables = {"lidar": table.lidar, "camera": table.camera, "camera_shadow": table.camera_shadow}
    capped = caps = None
    if lidar is not None and cfg.camera_road_cap is not None:
        capped = rasters["lidar"].valid
        caps = {n: {"drivable_area": cfg.camera_road_cap} for n in ("camera", "camera_shadow")}
    bev = fuse_evidence(rasters, tables, min_evidence=cfg.min_evidence, quality=qmap or None,
                        capped=capped, caps=caps)
    return FusionOutput(bev, lidar, cam, occ, ctx, quality, shadow)
