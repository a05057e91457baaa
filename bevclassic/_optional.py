"""Lazy imports of heavy or optional libraries with a message naming the extra."""
from __future__ import annotations

import importlib
from types import ModuleType

from .errors import MissingExtraError

# module name -> (pip extra of bevclassic, pip package)
_EXTRAS = {
    "open3d": ("lidar", "open3d"),
    "pyarrow": ("av2", "pyarrow"),
    "torch": ("learned", "torch"),
    "kornia": ("learned", "kornia"),
    "osmium": ("osm", "osmium"),
    "dask": ("dist", "dask[distributed]"),
    "distributed": ("dist", "dask[distributed]"),
}


def require(module: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        extra, package = _EXTRAS.get(module.split(".")[0], (None, module.split(".")[0]))
        hint = (f"pip install 'bevclassic[{extra}]'" if extra else f"pip install {package}")
        raise MissingExtraError(
            f"{module!r} is needed for this feature but could not be imported ({exc}); "
            f"install it with: {hint}") from exc
