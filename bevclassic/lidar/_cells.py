"""Points -> cells of the BEV canvas (the index shared by the lidar front end's steps)."""
from __future__ import annotations

import numpy as np

from ..geometry import EgoFrame

__all__ = ["cell_index", "at_points"]


def cell_index(frame: EgoFrame, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index (row * W + col) of every point and whether it lies on the canvas."""
    rc = frame.rowcol(xy)
    h, w = frame.shape
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    return rc[:, 0] * w + rc[:, 1], inside


def at_points(cell_mask: np.ndarray, flat: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(N,) bool: ``cell_mask`` (any shape, flat cell order) at each selected point's cell,
    False at the points not in ``sel`` (e.g. off the canvas)."""
    out = np.zeros(len(flat), bool)
    out[sel] = cell_mask.reshape(-1)[flat[sel]]
    return out
