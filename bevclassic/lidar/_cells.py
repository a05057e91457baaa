"""Per-point views of a cell mask (the points' cells come from ``EgoFrame.flat_index``)."""
from __future__ import annotations

import numpy as np

__all__ = ["at_points"]


def at_points(cell_mask: np.ndarray, flat: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(N,) bool: ``cell_mask`` (any shape, flat cell order) at each selected point's cell,
    False at the points not in ``sel`` (e.g. off the canvas)."""
    out = np.zeros(len(flat), bool)
    out[sel] = cell_mask.reshape(-1)[flat[sel]]
    return out
