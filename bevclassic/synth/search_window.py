"""The evaluation protocol of the paper: where the search window lies around the truth.

BEVMapMatch (Sural & Rajkumar) evaluates re-localization without GNSS: the vehicle
knows only that it is somewhere inside a 500 m x 500 m search window, and the true
position is uniformly distributed within +-200 m (per axis) of the window centre.
The heading is unknown to the localizer (uniform over 360 deg from its point of view;
the true heading of a synthetic sample follows the road, see
:func:`bevclassic.synth.sample_drive_pose`).

:func:`perturbed_window` implements that rule for one sample:

1. centre = truth + ``uniform(-max_offset_m, +max_offset_m)`` independently in x and y;
2. window = centre +- ``window_m / 2``;
3. the window corners are snapped to whole map pixels (so the crop of the map is the
   window exactly and its 10 x 10 grid cells are whole pixels at 0.5 m/px);
4. if the window sticks out of the map it is shifted (never shrunk) back inside.

Step 4 changes the offset distribution for samples near the map edge (the truth is
then closer to the window edge than the offset drawn in step 1); the truth always
stays inside the window, at least ``window_m / 2 - max_offset_m`` minus one pixel
from the edge it was drawn away from. A window larger than the map is an error.

:func:`sample_rng` gives every sample its own reproducible random stream, so sample
``i`` of a seeded dataset is the same whatever the number of samples written.
"""
from __future__ import annotations

import math

import numpy as np

from ..geometry import _shape_of, grid_steps

__all__ = ["perturbed_window", "sample_rng", "PAPER_WINDOW_M", "PAPER_MAX_OFFSET_M", "PAPER_GRID_CELLS"]

#: The paper's search window edge length (metres), offset bound and grid.
PAPER_WINDOW_M = 500.0
PAPER_MAX_OFFSET_M = 200.0
PAPER_GRID_CELLS = 10


def sample_rng(seed: int, sample_index: int, *, stream: int = 0) -> np.random.Generator:
    """An independent, reproducible generator for one sample of a seeded dataset.

    Parameters
    ----------
    seed : int
        The dataset seed.
    sample_index : int
        0-based index of the sample.
    stream : int
        Separate sub-streams for different purposes of the same sample (e.g. 0 = pose
        and window, 1 = corruption), so changing one does not shift the other.
    """
    for name, v in (("seed", seed), ("sample_index", sample_index), ("stream", stream)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(sample_index), int(stream)]))


def perturbed_window(true_xy, rng: np.random.Generator, *, map_bounds, window_m: float = PAPER_WINDOW_M,
                     max_offset_m: float = PAPER_MAX_OFFSET_M,
                     resolution: float = 0.5) -> tuple[float, float, float, float]:
    """A search window around the true position, drawn by the paper's rule.

    Parameters
    ----------
    true_xy : (2,) array-like
        True position (x, y), world metres; must lie inside ``map_bounds``.
    rng : numpy.random.Generator
    map_bounds : (x_min, y_min, x_max, y_max)
        Bounds of the base map, world metres.
    window_m : float
        Window edge length, metres (paper: 500). Must be a whole number of pixels and
        not larger than the map.
    max_offset_m : float
        Bound of the uniform per-axis offset of the window centre from the truth
        (paper: 200). Must be smaller than ``window_m / 2``.
    resolution : float
        Map metres per pixel; the window corners are snapped to this pixel grid.

    Returns
    -------
    (x_min, y_min, x_max, y_max) : tuple of float
        Inside ``map_bounds``, ``window_m`` on each side, containing ``true_xy``.
    """
    x, y = (float(v) for v in np.asarray(true_xy, dtype=float).reshape(2))
    bx0, by0, bx1, by1 = (float(v) for v in map_bounds)
    if not all(math.isfinite(v) for v in (x, y, bx0, by0, bx1, by1)):
        raise ValueError(f"true_xy {true_xy!r} and map_bounds {map_bounds!r} must be finite")
    if not (resolution > 0 and window_m > 0 and max_offset_m >= 0):
        raise ValueError("resolution and window_m must be positive and max_offset_m non-negative")
    _shape_of(window_m, resolution, "window_m")  # ValueError: not a whole number of pixels
    if max_offset_m >= window_m / 2:
        raise ValueError(f"max_offset_m {max_offset_m} must be < window_m / 2 = {window_m / 2} "
                         "(else the truth could fall outside the window)")
    if window_m > (bx1 - bx0) + 1e-9 or window_m > (by1 - by0) + 1e-9:
        raise ValueError(f"a {window_m} m window does not fit the map bounds {map_bounds}")
    if not (bx0 <= x <= bx1 and by0 <= y <= by1):
        raise ValueError(f"true position ({x:.2f}, {y:.2f}) is outside the map bounds {map_bounds}")
    cx = x + rng.uniform(-max_offset_m, max_offset_m)
    cy = y + rng.uniform(-max_offset_m, max_offset_m)
    lo = []
    for c, t, b0, b1 in ((cx, x, bx0, bx1), (cy, y, by0, by1)):
        # snap the low corner to the map's pixel grid, then shift inside the map
        k = grid_steps(c - window_m / 2, b0, resolution, "nearest")
        k_max = grid_steps(b1 - b0 - window_m, 0.0, resolution, "nearest")  # steps in the room left
        k = min(max(k, 0), k_max)
        # snapping moves the edge by < 1 px; keep the truth strictly inside regardless
        while b0 + k * resolution > t and k > 0:
            k -= 1
        while b0 + k * resolution + window_m < t and k < k_max:
            k += 1
        lo.append(b0 + k * resolution)
    return (lo[0], lo[1], lo[0] + window_m, lo[1] + window_m)
