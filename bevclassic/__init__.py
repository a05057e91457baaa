"""bevclassic: classical BEV map matching for GNSS-free re-localization.

Importing the package is cheap (numpy only); OpenCV, open3d, torch and matplotlib
load inside the functions that need them. The API in a few names::

    import bevclassic as bc
    result = bc.localize(query_bitmask, map_bitmask, resolution=0.5, bounds=(x0, y0, x1, y1))
    accept = result.accepted                  # ACCEPT / REJECT at accept_p_2m; None where p_2m is unrated
    loc = bc.Localizer()                      # the CLI's default preset
    loc = bc.Localizer(bc.preset("accurate"))
    ds = bc.Dataset("data/town")
    run = bc.evaluate("data/town", "runs/town")
"""
from .geometry import EgoFrame, MapFrame, Pose2D
from .grid import SearchGrid
from .raster import CLASSES, BEVRaster, MapRaster, render_query

__version__ = "0.1.0"

__all__ = ["Pose2D", "MapFrame", "EgoFrame", "SearchGrid", "BEVRaster", "MapRaster", "CLASSES",
           "render_query", "Localizer", "LocalizationResult", "Dataset", "evaluate", "preset", "localize",
           "as_map", "as_query", "__version__"]

# name -> (module, attribute): loaded on first use, so that `import bevclassic` stays cheap
_LAZY = {
    "Localizer": ("localizer", "Localizer"),
    "LocalizationResult": ("localizer", "LocalizationResult"),
    "Dataset": ("dataset", "Dataset"),
    "evaluate": ("evaluation", "evaluate"),
    "preset": ("presets", "preset"),
    "localize": ("api", "localize"),
    "as_map": ("api", "as_map"),
    "as_query": ("api", "as_query"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(f".{module}", __name__), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'bevclassic' has no attribute {name!r}")


def __dir__() -> list[str]:
    # the lazy names too: a notebook's `bc.<TAB>` offered no localize, Localizer, Dataset or evaluate until
    # each had been used once (listing them imports nothing)
    return sorted(set(globals()) | set(__all__))
