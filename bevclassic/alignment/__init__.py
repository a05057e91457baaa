"""Fine aligners: the 3-DoF pose inside the 3x3 block around a coarse candidate.

One module per method; importing this package registers them all.
"""
from .._plugins import import_stage_modules

LOADED = import_stage_modules(__name__, ["features", "correlation", "ecc"])
