"""What every retriever needs: score surfaces -> cells, peaks, headings, margin.

A *score surface* ``(h, w)`` holds one score per candidate ego position; position
``(i, j)`` is the world point ``(x_min + j * res, y_max - i * res)`` of the search
window (positions sit on the window's pixel corners, both edges included).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..geometry import MapFrame, grid_steps, wrap_angle
from ..grid import SearchGrid
from ..raster import BEVRaster
from ..stages import Retrieval

__all__ = ["Positions", "cell_pool", "top_cells", "margin_of", "nms_peaks", "heading_modes", "parabola",
           "parabolas", "peak_offset", "valid_fraction"]


@dataclass(frozen=True, eq=False)
class Positions:
    """Candidate ego positions of a window at one resolution and their cells.

    Attributes
    ----------
    grid : SearchGrid
    frame : MapFrame whose pixel corners are the positions: position (i, j) is the north-west
        corner of pixel (row i, col j), world ``frame.to_world((j, i))``; its north-west corner
        is the window's (snapped to the canvas pixels, so within a map pixel of it)
    cell_rows : (h,) int, grid row of each position row
    cell_cols : (w,) int, grid column of each position column
    """

    grid: SearchGrid
    frame: MapFrame
    cell_rows: np.ndarray
    cell_cols: np.ndarray

    @classmethod
    def at(cls, grid: SearchGrid, origin: tuple[float, float], resolution: float, shape: tuple[int, int],
           cell_rows: np.ndarray, cell_cols: np.ndarray) -> "Positions":
        """``shape`` positions ``resolution`` apart from ``origin`` (position (0, 0)) east- and southwards."""
        (ox, oy), r, (h, w) = origin, float(resolution), shape
        return cls(grid, MapFrame((ox, oy - h * r, ox + w * r, oy), r), cell_rows, cell_cols)

    @classmethod
    def of(cls, grid: SearchGrid, resolution: float, origin: tuple[float, float] | None = None) -> "Positions":
        x0, y0, x1, y1 = grid.window
        ox, oy = (x0, y1) if origin is None else (float(origin[0]), float(origin[1]))
        h = grid_steps(oy, y0, resolution, "down") + 1
        w = grid_steps(x1, ox, resolution, "down") + 1
        xs = ox + np.arange(w) * resolution
        ys = oy - np.arange(h) * resolution
        cols = grid.cells_of(np.stack([xs, np.full(w, y1)], -1), clip=True)[:, 1]
        rows = grid.cells_of(np.stack([np.full(h, x0), ys], -1), clip=True)[:, 0]
        return cls.at(grid, (ox, oy), resolution, (h, w), rows, cols)

    @property
    def origin(self) -> tuple[float, float]:
        """(x, y) world metres of position (0, 0)."""
        return (self.frame.bounds[0], self.frame.bounds[3])

    @property
    def resolution(self) -> float:
        """Metres between neighbouring positions."""
        return self.frame.resolution

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w) positions."""
        return self.frame.shape

    @classmethod
    def of_canvas(cls, grid: SearchGrid, frame: MapFrame, pad: int) -> "Positions":
        """Positions of a canvas padded by ``pad`` pixels (origin ``pad`` pixels in from its north-west corner)."""
        r = frame.resolution
        return cls.of(grid, r, (frame.bounds[0] + pad * r, frame.bounds[3] - pad * r))

    def world(self, i, j) -> np.ndarray:
        """World (x, y) of (possibly fractional) position indices."""
        return self.frame.to_world(np.stack([np.asarray(j, float), np.asarray(i, float)], -1))

    def index_of(self, xy) -> tuple[int, int]:
        """Nearest position (i, j) to a world point, clipped to the surface."""
        return self.indices_of([xy])[0]

    def fractional(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Fractional position indices (i, j) of the world points ``xy`` (n, 2): :meth:`world`'s inverse."""
        uv = self.frame.to_pixel(np.asarray(xy, float).reshape(-1, 2))
        return uv[:, 1], uv[:, 0]

    def indices_of(self, xy) -> list[tuple[int, int]]:
        """Nearest positions (i, j) to the world points ``xy`` (n, 2), clipped to the surface."""
        if not np.isfinite(np.asarray(xy, float)).all():  # rint would give INT_MIN silently
            raise ValueError("Positions.indices_of: a point is not finite")
        fi, fj = self.fractional(xy)
        # np.rint rounds halves to even, as round() does
        i = np.clip(np.rint(fi), 0, self.shape[0] - 1).astype(int)
        j = np.clip(np.rint(fj), 0, self.shape[1] - 1).astype(int)
        return list(zip(i.tolist(), j.tolist()))

    def cell(self, i: int, j: int) -> tuple[int, int]:
        return (int(self.cell_rows[i]), int(self.cell_cols[j]))


def cell_of_point(grid: SearchGrid, xy) -> tuple[int, int]:
    """Cell of a world point, the nearest cell when it lies outside the window (sub-pixel
    peaks may sit just past its edge)."""
    r, c = grid.cells_of((float(xy[0]), float(xy[1])), clip=True)
    return int(r), int(c)


def cell_pool(surface: np.ndarray, pos: Positions) -> np.ndarray:
    """Max of a (h, w) surface within each grid cell -> (rows, cols); -inf for cells without positions."""
    out = np.full(pos.grid.shape, -np.inf)
    r_starts = np.flatnonzero(np.r_[True, np.diff(pos.cell_rows) != 0])
    c_starts = np.flatnonzero(np.r_[True, np.diff(pos.cell_cols) != 0])
    pooled = np.maximum.reduceat(np.maximum.reduceat(surface, r_starts, axis=0), c_starts, axis=1)
    out[np.ix_(pos.cell_rows[r_starts], pos.cell_cols[c_starts])] = pooled
    return out


def top_cells(cell_scores: np.ndarray, surface: np.ndarray, pos: Positions, k: int):
    """The ``k`` best scored cells, best first, each as ``((r, c), (i, j))`` with ``(i, j)``
    the best position of ``surface`` inside the cell; cells without a finite score are skipped."""
    n = cell_scores.shape[1]
    for flat in np.argsort(-cell_scores, axis=None)[:k]:
        r, c = divmod(int(flat), n)
        if not np.isfinite(cell_scores[r, c]):
            continue
        ii = np.flatnonzero(pos.cell_rows == r)
        jj = np.flatnonzero(pos.cell_cols == c)
        sub = surface[np.ix_(ii, jj)]
        a, b = divmod(int(np.argmax(sub)), sub.shape[1])
        yield (r, c), (int(ii[a]), int(jj[b]))


def margin_of(cell_scores: np.ndarray, best: tuple[int, int]) -> float:
    """``(best - best outside its 3x3 block) / |best|``, clipped to [0, 1]; 0 when undefined."""
    s1 = float(cell_scores[best])
    mask = np.ones(cell_scores.shape, bool)
    r, c = best
    mask[max(0, r - 1):r + 2, max(0, c - 1):c + 2] = False
    rest = cell_scores[mask]
    rest = rest[np.isfinite(rest)]
    if not np.isfinite(s1) or s1 <= 0:
        return 0.0
    if rest.size == 0:
        return 1.0
    return float(np.clip((s1 - rest.max()) / abs(s1), 0.0, 1.0))


def nms_peaks(surface: np.ndarray, k: int, radius: float) -> list[tuple[int, int]]:
    """Up to ``k`` local maxima of a (h, w) surface, greedily, at least ``radius`` px apart."""
    s = np.array(surface, np.float64, copy=True)
    h, w = s.shape
    rr = int(math.ceil(radius))
    yy, xx = np.mgrid[-rr:rr + 1, -rr:rr + 1]
    disc = yy ** 2 + xx ** 2 <= radius ** 2
    out = []
    for _ in range(k):
        idx = int(np.argmax(s))
        i, j = divmod(idx, w)
        if not np.isfinite(s[i, j]):
            break
        out.append((i, j))
        i0, i1, j0, j1 = max(0, i - rr), min(h, i + rr + 1), max(0, j - rr), min(w, j + rr + 1)
        sub = disc[i0 - i + rr:i1 - i + rr, j0 - j + rr:j1 - j + rr]
        s[i0:i1, j0:j1][sub] = -np.inf
    return out


def heading_modes(profile: np.ndarray, yaws: np.ndarray, k: int, *,
                  min_separation: float) -> list[tuple[float, float]]:
    """The ``k`` best circular local maxima of a score-vs-heading profile, best first, as
    ``(heading, score)``.

    ``yaws`` must be evenly spaced over the full circle. Modes closer than
    ``min_separation`` radians to a better one are dropped.
    """
    return next(heading_modes_rows(np.asarray(profile, float)[None], yaws, k, min_separation=min_separation))


def heading_modes_rows(profiles: np.ndarray, yaws: np.ndarray, k: int, *, min_separation: float):
    """:func:`heading_modes` of each row of ``profiles`` (M, len(yaws)), the array work done for all
    rows at once; yielded row by row (a caller may stop early)."""
    p = np.asarray(profiles, float)
    # circular neighbours by slicing (np.roll's generality costs more than the rest of this)
    left, right = np.empty_like(p), np.empty_like(p)
    left[:, 0], left[:, 1:] = p[:, -1], p[:, :-1]
    right[:, -1], right[:, :-1] = p[:, 0], p[:, 1:]
    is_max = (p >= left) & (p >= right)
    order = np.argsort(-p, axis=1)
    yl = [float(y) for y in yaws]
    wrapped: dict[int, float] = {}
    far: dict[tuple[int, int], bool] = {}  # separation of lattice headings i, j (the rows share it)
    for row, ranked, ism in zip(p.tolist(), order.tolist(), is_max.tolist()):
        found: list[tuple[float, float]] = []
        idx: list[int] = []
        for i in ranked:
            if not ism[i]:
                continue
            ok = True
            for j in idx:
                f = far.get((i, j))
                if f is None:
                    f = far[(i, j)] = abs(wrap_angle(yl[i] - wrapped[j])) >= min_separation
                if not f:
                    ok = False
                    break
            if ok:
                if i not in wrapped:
                    wrapped[i] = float(wrap_angle(yl[i]))
                found.append((wrapped[i], row[i]))
                idx.append(i)
            if len(found) == k:
                break
        yield found


def parabola(sm: float, s0: float, sp: float) -> float:
    """Sub-sample offset in [-0.5, 0.5] of the peak of the parabola through (-1, sm), (0, s0),
    (1, sp); 0 when the three samples are not a finite maximum (flat, a minimum or a line).

    The one peak fit of the package: the retrievers and the aligners use it.
    """
    den = sm - 2.0 * s0 + sp
    if not np.isfinite(den) or den >= -1e-12:
        return 0.0
    return float(np.clip(0.5 * (sm - sp) / den, -0.5, 0.5))


def parabolas(sm: np.ndarray, s0: np.ndarray, sp: np.ndarray) -> np.ndarray:
    """:func:`parabola` element by element over arrays, in their dtype (the same operations:
    float32 samples give float32 offsets, as the scalar form computes them)."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        den = sm - 2.0 * s0 + sp
        off = np.clip(0.5 * (sm - sp) / den, -0.5, 0.5)
    return np.where(np.isfinite(den) & (den < -1e-12), off, 0)


def peak_offset(surface: np.ndarray, i: int, j: int) -> tuple[float, float]:
    """Sub-pixel (di, dj) of the peak at (i, j) of a 2-D surface, by :func:`parabola` along
    each axis (0 on the surface's edge)."""
    h, w = surface.shape
    di = parabola(surface[i - 1, j], surface[i, j], surface[i + 1, j]) if 0 < i < h - 1 else 0.0
    dj = parabola(surface[i, j - 1], surface[i, j], surface[i, j + 1]) if 0 < j < w - 1 else 0.0
    return di, dj


def valid_fraction(query: BEVRaster) -> float:
    return float(query.valid.mean()) if query.valid.size else 0.0


def failed(reason: str, grid: SearchGrid) -> Retrieval:
    """A failed retrieval with a cell-score array of the grid's shape (rows may differ from cols)."""
    return Retrieval.failed(reason, grid.shape)


def yaw_grid(n: int) -> np.ndarray:
    """``n`` evenly spaced headings over the circle, radians, starting at 0."""
    return np.arange(n) * (2 * np.pi / n)


def check_channels(index_channels: Sequence[str], mine: Sequence[str]) -> None:
    if tuple(index_channels) != tuple(mine):
        raise InputError(f"index was built for channels {list(index_channels)}, this retriever "
                         f"uses {list(mine)}; rebuild it with prepare()", key="channels")
