"""Cameras: rig model, IPM to the ego BEV, classical BEV segmentation, simulation.

Importing this package is cheap (numpy only); OpenCV loads inside functions.
"""
from .ipm import IPMConfig, IPMResult, fine_frame, ground_homography, ipm_mosaic, warp_camera
from .rig import Camera, cameras_from_sensors, nuscenes_rig, read_image

__all__ = ["Camera", "cameras_from_sensors", "nuscenes_rig", "read_image", "IPMConfig", "IPMResult",
           "fine_frame", "ground_homography", "ipm_mosaic", "warp_camera"]
