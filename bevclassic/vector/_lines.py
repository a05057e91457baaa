"""Small polyline helpers shared by the readers whose lanes come as left/right bounds."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # shapely loads in the functions that use it, not with the package
    from shapely.geometry import LineString

__all__ = ["orient_pair", "centerline"]


def orient_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
    """Return ``b`` (M, 2) oriented like ``a`` (N, 2), and whether it was reversed.

    Two bounds of one lane run the same way when their first points are closer to each
    other than to the other bound's last point (Lanelet2 re-orients bounds the same way).
    """
    same = np.linalg.norm(a[0] - b[0]) + np.linalg.norm(a[-1] - b[-1])
    flip = np.linalg.norm(a[0] - b[-1]) + np.linalg.norm(a[-1] - b[0])
    return (b[::-1], True) if flip < same else (b, False)


def centerline(left: np.ndarray, right: np.ndarray, n: int = 20) -> LineString:
    """Midline of two same-oriented bounds, both resampled to ``n`` points by arc length."""
    from shapely.geometry import LineString

    def resample(p):
        seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
        t = np.linspace(0.0, seg[-1], n)
        return np.c_[np.interp(t, seg, p[:, 0]), np.interp(t, seg, p[:, 1])]
    return LineString((resample(left) + resample(right)) / 2)
