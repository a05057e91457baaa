"""Coarse retrievers: rank the grid cells of a map window for a BEV query.

One module per method; importing this package registers them all.
"""
from .._plugins import import_stage_modules

LOADED = import_stage_modules(__name__, ["correlation", "descriptors", "pyramid"])
