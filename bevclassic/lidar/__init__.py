"""Lidar front end: point clouds -> BEV semantic rasters, and a simulated lidar.

Modules, in pipeline order:

* :mod:`.io` -- readers of every lidar format (``read_point_cloud`` -> :class:`PointCloud`);
* :mod:`.ground` -- slope- and camber-robust ground surface;
* :mod:`.curbs` -- curb steps in cells and along laser rings, joined into curb lines;
* :mod:`.march` -- the polar march: road, walkway and validity along every azimuth;
* :mod:`.material` -- road / walkway / other ground by calibrated intensity;
* :mod:`.markings` -- paint from per-laser normalized intensity;
* :mod:`.bev` -- assembles the steps into the BEV raster with per-cell statistics
  (``lidar_bev`` -> :class:`LidarBEV`; options :class:`LidarBEVConfig`, one nested config
  per step);
* :mod:`.accumulate` -- several sweeps merged into the current ego frame;
* :mod:`.simulate` -- a multi-beam lidar ray-cast against a synthetic town.

Importing this package is cheap (numpy only); OpenCV/scipy load inside functions.
"""
from .io import LIDAR_FORMATS, PointCloud, guess_format, read_point_cloud
from .ground import GroundConfig, GroundModel, estimate_ground
from .markings import MarkingConfig, Markings
from .curbs import CurbConfig
from .march import MarchConfig
from .material import MaterialConfig
from .bev import CellStats, LidarBEV, LidarBEVConfig, lidar_bev
# imported eagerly: the function shares its name with its module, and a lazy attribute
# would be shadowed by the submodule once anything imports ``bevclassic.lidar.accumulate``
from .accumulate import accumulate

__all__ = [
    "LIDAR_FORMATS", "PointCloud", "guess_format", "read_point_cloud",
    "GroundConfig", "GroundModel", "estimate_ground",
    "MarkingConfig", "Markings", "CurbConfig", "MarchConfig", "MaterialConfig",
    "CellStats", "LidarBEV", "LidarBEVConfig", "lidar_bev",
    "accumulate", "simulate_sweep", "SimLidarConfig", "write_sensor_files",
]


def __getattr__(name):
    # the simulator is imported on first use
    if name in ("simulate_sweep", "SimLidarConfig", "write_sensor_files"):
        from . import simulate
        return getattr(simulate, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
