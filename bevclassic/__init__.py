"""bevclassic: classical BEV map matching for GNSS-free re-localization.

Importing the package is cheap (numpy only); OpenCV, open3d, torch and matplotlib
load inside the functions that need them.
"""
from .geometry import EgoFrame, MapFrame, Pose2D
from .grid import SearchGrid
from .raster import CLASSES, BEVRaster, MapRaster

__version__ = "0.1.0"

__all__ = ["Pose2D", "MapFrame", "EgoFrame", "SearchGrid", "BEVRaster", "MapRaster", "CLASSES",
           "__version__"]
