"""The ``camera`` segmenter: surround images -> IPM mosaic -> classical BEV classes.

Camera only: no lidar is read, the road colour model is seeded by the ground
just ahead of and behind the car, and nothing masks what stands on the ground
(the ``fusion`` segmenter adds the lidar's occupancy and ground seed).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera.ipm import IPMConfig, IPMResult, ipm_mosaic
from ..camera.rig import cameras_from_sensors
from ..camera.segment import CAMERA_CLASSES, CameraSegmentation, SegmentConfig, segment_mosaic
from ..errors import InputError
from ..geometry import EgoFrame
from ..raster import CLASSES, BEVRaster
from ..registry import register
from ..stages import SensorInput

__all__ = ["CameraSegmenter", "CameraOutput"]


@dataclass(frozen=True, eq=False)
class CameraOutput:
    """Everything the camera stage computed, for fusion and pictures.

    Attributes
    ----------
    bev : BEVRaster, on the query canvas, in the requested classes.
    ipm : IPMResult, the blended mosaic (fine canvas) and each camera's view.
    segmentation : CameraSegmentation, fine-canvas masks.
    images : list of (h, w, 3) uint8 RGB, the input images.
    """

    bev: BEVRaster
    ipm: IPMResult
    segmentation: CameraSegmentation
    images: list


@register("segmenter", "camera")
class CameraSegmenter:
    """Surround cameras -> IPM mosaic -> markings and road surface (camera only)."""

    @dataclass(frozen=True)
    class Config:
        """size_m / resolution: the query canvas; ipm, segment: the two stages' options."""

        size_m: float = 100.0
        resolution: float = 0.5
        ipm: IPMConfig = field(default_factory=IPMConfig)
        segment: SegmentConfig = field(default_factory=SegmentConfig)

    def __init__(self, config: "CameraSegmenter.Config"):
        self.config = config
        self.frame = EgoFrame.square(config.size_m, config.resolution)
        from ..raster import check_raster_size

        check_raster_size(self.frame.shape, 16, 4.0, what=f"camera BEV of {config.size_m:g} m at "
                          f"{config.resolution:g} m/px", key="segmenter.options.size_m")
        # the IPM mosaic is sampled fine_factor x finer (1000: a 37 GiB mask asked per sample)
        f = config.ipm.fine_factor
        check_raster_size((self.frame.shape[0] * f, self.frame.shape[1] * f), 8, 4.0,
                          what=f"camera IPM canvas at {config.resolution / f:g} m/px (resolution / ipm.fine_factor)",
                          key="segmenter.options.ipm.fine_factor")

    def segment(self, inputs: SensorInput) -> BEVRaster:
        return self.run(inputs).bev

    def run(self, inputs: SensorInput, *, occupied: np.ndarray | None = None,
            obstacle_height: np.ndarray | None = None, obstacle_bottom: np.ndarray | None = None,
            seed: np.ndarray | None = None, classes=CLASSES) -> CameraOutput:
        """Segment a sample's cameras.

        Parameters
        ----------
        inputs : SensorInput with ``sensors["cameras"]`` (dataset format v1).
        occupied, obstacle_height, obstacle_bottom : (H, W) on the query canvas, optional
            Lidar occupancy (see :func:`~bevclassic.camera.ipm.ipm_mosaic`).
        seed : (H, W) bool on the query canvas, optional; known road for the colour model.
        classes : output class order; classes the camera has no evidence for stay empty.
        """
        return self.run_images(self.read(inputs), occupied=occupied, obstacle_height=obstacle_height,
                               obstacle_bottom=obstacle_bottom, seed=seed, classes=classes)

    def read(self, inputs: SensorInput) -> list:
        """The sample's cameras and images: [(Camera, (h, w, 3) uint8 RGB)]."""
        sensors = inputs.sensors or {}
        if not sensors.get("cameras"):
            raise InputError("the 'camera' segmenter needs a sample with sensors.cameras", key="sensors.cameras")
        root = Path(inputs.root) if inputs.root is not None else None
        return cameras_from_sensors(sensors, root)

    def run_images(self, pairs: list, *, occupied: np.ndarray | None = None,
                   obstacle_height: np.ndarray | None = None, obstacle_bottom: np.ndarray | None = None,
                   seed: np.ndarray | None = None, classes=CLASSES) -> CameraOutput:
        """:meth:`run` on cameras and images already read (:meth:`read`)."""
        cams = [c for c, _ in pairs]
        imgs = [i for _, i in pairs]
        ipm = ipm_mosaic(imgs, cams, self.frame, config=self.config.ipm, occupied=occupied,
                         obstacle_height=obstacle_height, obstacle_bottom=obstacle_bottom)
        seg = segment_mosaic(ipm, seed=seed, config=self.config.segment)
        bev = seg.to_bev(self.frame, classes=CAMERA_CLASSES,
                         marking_full_fraction=self.config.segment.marking_full_fraction)
        return CameraOutput(bev.with_classes(classes), ipm, seg, imgs)
