"""Dataset builders: real maps and logs -> dataset format v1.

* :func:`build_from_map`: ground-truth queries on any vector map (the paper's
  ground-truth-segmentation protocol);
* :func:`build_nuscenes`: nuScenes keyframes (LIDAR_TOP ego poses, sensors referenced);
* :func:`build_av2`: an Argoverse 2 sensor log (city_SE3_egovehicle poses, lidar sweeps).
"""
from .from_map import build_from_map

__all__ = ["build_from_map", "build_nuscenes", "build_av2"]


def __getattr__(name):
    if name == "build_nuscenes":
        from .nuscenes import build_nuscenes
        return build_nuscenes
    if name == "build_av2":
        from .av2 import build_av2
        return build_av2
    raise AttributeError(name)
