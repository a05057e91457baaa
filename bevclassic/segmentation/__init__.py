"""Segmenters: sensors -> BEV raster. Registered by name (see :mod:`bevclassic.registry`).

One module per method; importing this package registers them all.
"""
from .._plugins import import_stage_modules

LOADED = import_stage_modules(__name__, ["query", "lidar", "camera", "fusion", "auto"])
