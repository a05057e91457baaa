"""Cameras: rig model, IPM to the ego BEV, classical BEV segmentation, simulation, pictures.

* :mod:`.rig` -- :class:`Camera` (K, T_ego_cam, size), image reading, dataset entries;
* :mod:`.ipm` -- ground homography, per-camera warp, lidar shadows, six-camera blend;
* :mod:`.segment` -- markings (top-hat, white/yellow) and road surface in the BEV;
* :mod:`.occupancy` -- occupied cells / flat ground from ego-frame lidar points;
* :mod:`.simulate` -- pinhole cameras over a synthetic town (day, night, rain);
* :mod:`.debug` -- :func:`camera_panels` and the ``bevclassic bev`` hooks.

Importing this package is cheap (numpy only); OpenCV loads inside functions.
"""
from .debug import bev_arguments, bev_panels, camera_panels
from .ipm import IPMConfig, IPMResult, fine_frame, ground_homography, ipm_mosaic, warp_camera
from .rig import Camera, cameras_from_sensors, nuscenes_rig, read_image

__all__ = ["Camera", "cameras_from_sensors", "nuscenes_rig", "read_image", "IPMConfig", "IPMResult",
           "fine_frame", "ground_homography", "ipm_mosaic", "warp_camera", "camera_panels",
           "bev_arguments", "bev_panels"]
