"""The ``fusion`` segmenter: a sample's lidar sweep(s) and cameras -> one BEV raster.

A thin adapter: it reads each input once (the lidar sweep with its
``sensors.lidar_history``, the camera images) and hands them to
:func:`bevclassic.fusion.fuse_lidar_camera`, where the algorithm and its measured
evidence tables live. Change any table entry by name, e.g.
``--set segmenter.options.night.camera.divider=3.5,-0.1``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

from ..errors import InputError
from ..fusion import (ClassEvidence, ContextEvidence, FusionConfig, FusionOutput, context_name, fuse_evidence,
                      fuse_lidar_camera, likelihood_ratios)
from ..geometry import EgoFrame
from ..raster import BEVRaster
from ..registry import register
from ..stages import SensorInput
from .camera import CameraSegmenter
from .lidar import LidarSegmenter

# the evidence names are re-exported for the callers that import them from here
__all__ = ["FusionSegmenter", "FusionOutput", "ClassEvidence", "ContextEvidence", "fuse_evidence",
           "context_name", "likelihood_ratios"]


@register("segmenter", "fusion")
class FusionSegmenter:
    """Lidar + cameras fused per class as measured evidence per context (lidar masks the IPM)."""

    @dataclass(frozen=True)
    class Config(FusionConfig):
        """The fusion's options (:class:`~bevclassic.fusion.FusionConfig`) and the two sensors'.

        lidar : options of the ``lidar`` segmenter (:class:`~bevclassic.segmentation.lidar.LidarSegmenter`).
        camera : options of the ``camera`` segmenter (also sets the fused canvas).
        """

        lidar: LidarSegmenter.Config = field(default_factory=LidarSegmenter.Config)
        camera: CameraSegmenter.Config = field(default_factory=CameraSegmenter.Config)

    def __init__(self, config: "FusionSegmenter.Config"):
        self.config = config
        self.camera = CameraSegmenter(config.camera)
        self.lidar = LidarSegmenter(config.lidar)
        self.frame: EgoFrame = self.camera.frame

    def segment(self, inputs: SensorInput) -> BEVRaster:
        return self.run(inputs).bev

    def frames_fused(self, inputs: SensorInput) -> int:
        """The lidar sweeps accumulated (:meth:`LidarSegmenter.frames_fused`); 1 without a lidar."""
        return self.lidar.frames_fused(inputs) if "lidar" in (inputs.sensors or {}) else 1

    def run(self, inputs: SensorInput) -> FusionOutput:
        sensors = inputs.sensors or {}
        has_lidar, has_cam = "lidar" in sensors, bool(sensors.get("cameras"))
        if not has_lidar and not has_cam:
            raise InputError("the 'fusion' segmenter needs sensors.lidar and/or sensors.cameras", key="sensors")
        lidar = points = camera = None
        if has_lidar:
            cloud = self.lidar.read(inputs)  # the sweep and its lidar_history, accumulated
            lidar, points = self.lidar.build(inputs, cloud=cloud).raster, cloud.xyz
        if has_cam:
            camera = partial(self.camera.run_images, self.camera.read(inputs))
        return fuse_lidar_camera(self.frame, context=inputs.context, config=self.config, lidar=lidar,
                                 points=points, camera=camera, camera_range_m=self.config.camera.ipm.max_range_m)
