"""The search window and its grid of cells (the coarse stage's answer space).

The window (paper: 500 m x 500 m) is cut into ``rows x cols`` equal cells (paper: 10 x 10
cells of 50 m; a whole city map with cells of a fixed size has rows != cols). Row 0 is
the north edge, column 0 the west edge, like the map.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import is_finite_number
from .geometry import MapFrame, four_numbers

__all__ = ["SearchGrid", "GridSpecError", "grid_spec", "grid_shape", "grid_for", "window_in"]


class GridSpecError(ValueError):
    """A search grid that cannot be made: a ``grid_cells`` / ``cell_m`` no window can be cut by, a window
    outside its map, cells finer than a map pixel. ``field`` names the value (``grid_cells``, ``cell_m`` or
    ``window``), ``problem`` says what is wrong without naming it, so that each caller names it as its user
    wrote it (the dataset reader: the file, line and key; ``bc.localize``, ``DatasetWriter`` and
    :class:`SearchGrid`: the argument, as ``str(e)`` does)."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field, self.problem = field, problem


def _count(v) -> int | None:
    """``v`` as a positive int, or None. A whole float is its int: JSON does not tell 10.0 from 10, and
    writers such as numpy's floats or JavaScript give it so."""
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        return None
    return int(v)


def grid_shape(cells, *, name: str = "cells") -> tuple[int, int]:
    """(rows, cols) of ``cells``: a positive integer (a square grid) or a (rows, cols) pair;
    anything else raises GridSpecError (a ValueError) naming it ``name``. Stored forms keep a
    square grid as one number."""
    shape = tuple(cells) if isinstance(cells, (tuple, list)) else (cells, cells)
    counts = [_count(v) for v in shape]
    if len(counts) != 2 or None in counts:
        raise GridSpecError(name, f"must be a positive integer or (rows, cols), got {cells!r}")
    return counts[0], counts[1]


def grid_spec(grid_cells=None, cell_m=None, *, pairs: bool = True,
              default: int = 10) -> tuple[int | tuple[int, int] | None, float | None]:
    """How a window is cut into cells, checked once for every caller (the dataset reader and writer,
    ``bc.localize``, :class:`SearchGrid`): ``grid_cells x grid_cells`` equal cells (``default`` when
    neither is given; with ``pairs``, also ``(rows, cols)``), or cells of a fixed edge ``cell_m`` in
    metres. Returns ``(cells, None)`` (a square grid as one number) or ``(None, cell_m)``.

    Raises GridSpecError naming the field: the pair given together, a grid_cells that is not a positive
    whole number (``10.0`` is 10), a cell_m that is not a positive finite number (booleans and strings
    are neither)."""
    if cell_m is not None:
        if grid_cells is not None:  # one would be dropped without a word (the reader refuses the pair)
            raise GridSpecError("cell_m", f"give grid_cells or cell_m, not both (got {grid_cells!r} and "
                                          f"{cell_m!r})")
        if not is_finite_number(cell_m, positive=True):
            raise GridSpecError("cell_m", f"must be a positive number of metres, got {cell_m!r}")
        return None, float(cell_m)
    cells = default if grid_cells is None else grid_cells
    if pairs:
        rows, cols = grid_shape(cells, name="grid_cells")
        return (rows if rows == cols else (rows, cols)), None
    n = _count(cells)
    if n is None:
        raise GridSpecError("grid_cells", f"must be a positive integer, got {cells!r}")
    return n, None


def window_in(window, frame: MapFrame) -> tuple[float, float, float, float]:
    """``window`` (world bounds; None: the map's own) as four floats, when it lies inside the map of
    ``frame``; GridSpecError (field ``window``) otherwise."""
    if window is None:
        return frame.bounds
    w = four_numbers(window, "window")
    if not (w[2] > w[0] and w[3] > w[1]):
        raise GridSpecError("window", f"needs x_max > x_min and y_max > y_min, got {list(w)}")
    if not frame.contains(w):
        raise GridSpecError("window", f"{list(w)} is not inside the map bounds {list(frame.bounds)}")
    return w


def _fixed_cells(window: tuple[float, float, float, float], cell_m: float) -> tuple[int, int]:
    """(rows, cols) of cells of edge ``cell_m`` in ``window``; GridSpecError (field ``window``) unless both
    edges are whole multiples of it."""
    x0, y0, x1, y1 = window
    rows, cols = round((y1 - y0) / cell_m), round((x1 - x0) / cell_m)
    for edge, n in ((y1 - y0, rows), (x1 - x0, cols)):
        if n < 1 or abs(edge - n * cell_m) > 1e-6 * max(1.0, edge):
            raise GridSpecError("window", f"{[x0, y0, x1, y1]} edge {edge:g} m is not a whole multiple of "
                                          f"cell_m {cell_m:g} m")
    return rows, cols


def grid_for(window, frame: MapFrame, *, grid_cells=None, cell_m=None) -> "SearchGrid":
    """The search grid of ``window`` (world bounds; None: the whole map) on the map of ``frame``, cut into
    ``grid_cells`` cells (default 10; a (rows, cols) pair too) or cells of edge ``cell_m`` metres: the one
    check of ``bc.localize`` and the dataset reader.

    Raises GridSpecError naming the field: a bad ``grid_cells`` / ``cell_m`` (see :func:`grid_spec`); a
    window outside the map (``window``); cells finer than a map pixel (``grid_cells`` / ``cell_m``: finer
    cells mean nothing, and the per-cell score arrays grow without bound, grid_cells 100000 asked numpy for
    74.5 GiB); window edges that are no whole multiples of ``cell_m`` (``window``)."""
    cells, cell_m = grid_spec(grid_cells, cell_m)
    bounds = window_in(window, frame)
    x0, y0, x1, y1 = bounds
    res = frame.resolution
    if cell_m is not None:
        if cell_m < res * (1 - 1e-9):
            raise GridSpecError("cell_m", f"cells of {cell_m:g} m are finer than the map's {res:g} m pixels")
        return SearchGrid(bounds, _fixed_cells(bounds, cell_m))
    rows, cols = grid_shape(cells)
    w, h = x1 - x0, y1 - y0
    edge = min(w / cols, h / rows)
    if edge < res * (1 - 1e-9):
        raise GridSpecError("grid_cells", f"{rows} x {cols} cells cut the {w:g} m x {h:g} m window "
                                          f"{list(bounds)} into cells of {edge:g} m, finer "
                                          f"than the map's {res:g} m pixels")
    return SearchGrid(bounds, cells)


@dataclass(frozen=True)
class SearchGrid:
    """A search window in world metres cut into ``rows x cols`` equal cells.

    ``cells`` is an int (a square grid, ``cells x cells``) or ``(rows, cols)``; a square
    ``(n, n)`` is stored as ``n``.
    """

    window: tuple[float, float, float, float]
    cells: int | tuple[int, int] = 10

    def __post_init__(self):
        w = four_numbers(self.window, "window")
        if not (w[2] > w[0] and w[3] > w[1]):
            raise ValueError(f"window must satisfy x_max > x_min and y_max > y_min, got {w}")
        r, c = grid_shape(self.cells)
        object.__setattr__(self, "window", w)
        object.__setattr__(self, "cells", r if r == c else (r, c))

    @classmethod
    def of_cell_size(cls, window, cell_m: float) -> "SearchGrid":
        """Cells of a fixed edge ``cell_m``: ``round(height / cell_m)`` rows x ``round(width /
        cell_m)`` columns. Raises GridSpecError (a ValueError) unless ``cell_m`` is a positive number and both
        edges are whole multiples of it."""
        window = four_numbers(window, "window")
        _, cell_m = grid_spec(cell_m=cell_m)
        return cls(window, _fixed_cells(window, cell_m))

    @property
    def rows(self) -> int:
        return self.cells if isinstance(self.cells, int) else self.cells[0]

    @property
    def cols(self) -> int:
        return self.cells if isinstance(self.cells, int) else self.cells[1]

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols), the shape of every per-cell array (``cell_scores``)."""
        return (self.rows, self.cols)

    @property
    def cell_size(self) -> tuple[float, float]:
        """(width along x, height along y) of one cell, metres."""
        x0, y0, x1, y1 = self.window
        return ((x1 - x0) / self.cols, (y1 - y0) / self.rows)

    def cell_of(self, xy) -> tuple[int, int]:
        """(row, col) of the cell holding world point ``xy``; points on the window's far
        edges belong to the last cell. Raises if the point lies outside the window."""
        x, y = float(xy[0]), float(xy[1])
        x0, y0, x1, y1 = self.window
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise ValueError(f"point ({x:.2f}, {y:.2f}) is outside the window {self.window}")
        row, col = self.cells_of(np.array([x, y]), clip=True)
        return (int(row), int(col))

    def cells_of(self, xy, *, clip: bool = False) -> np.ndarray:
        """(row, col) of the cells holding world points ``xy`` (..., 2) -> (..., 2) int.

        A point on a boundary between cells belongs to the cell east / south of it (a
        1e-9 cell tolerance absorbs float noise of points computed on a lattice), except on
        the window's far edges, which belong to the last cell. With ``clip`` points outside
        the window are clamped to the nearest cell; otherwise they raise.
        """
        xy = np.asarray(xy, dtype=float)
        x0, y0, x1, y1 = self.window
        if not clip and np.any((xy[..., 0] < x0) | (xy[..., 0] > x1) | (xy[..., 1] < y0) | (xy[..., 1] > y1)):
            raise ValueError(f"points outside the window {self.window}")
        cw, ch = self.cell_size
        cols = np.clip(np.floor((xy[..., 0] - x0) / cw + 1e-9), 0, self.cols - 1)
        rows = np.clip(np.floor((y1 - xy[..., 1]) / ch + 1e-9), 0, self.rows - 1)
        return np.stack([rows, cols], -1).astype(int)

    def contains(self, xy) -> bool:
        x0, y0, x1, y1 = self.window
        return bool(x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1)

    def cell_bounds(self, row: int, col: int) -> tuple[float, float, float, float]:
        self._check(row, col)
        x0, _, _, y1 = self.window
        cw, ch = self.cell_size
        return (x0 + col * cw, y1 - (row + 1) * ch, x0 + (col + 1) * cw, y1 - row * ch)

    def cell_center(self, row: int, col: int) -> np.ndarray:
        b = self.cell_bounds(row, col)
        return np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])

    def block_bounds(self, row: int, col: int, radius: int = 1) -> tuple[float, float, float, float]:
        """Bounds of the (2r+1) x (2r+1) block of cells around (row, col), clipped at the
        window edge (the block shrinks; scale is never changed)."""
        self._check(row, col)
        r0, r1 = max(0, row - radius), min(self.rows - 1, row + radius)
        c0, c1 = max(0, col - radius), min(self.cols - 1, col + radius)
        a = self.cell_bounds(r1, c0)
        b = self.cell_bounds(r0, c1)
        return (a[0], a[1], b[2], b[3])

    def neighbours(self, row: int, col: int, radius: int = 1) -> list[tuple[int, int]]:
        self._check(row, col)
        return [(r, c) for r in range(max(0, row - radius), min(self.rows, row + radius + 1))
                for c in range(max(0, col - radius), min(self.cols, col + radius + 1))]

    def all_cells(self) -> list[tuple[int, int]]:
        return [(r, c) for r in range(self.rows) for c in range(self.cols)]

    def cell_index(self, row: int, col: int) -> int:
        """Flat index ``row * cols + col`` (the learned retriever's logit index)."""
        self._check(row, col)
        return row * self.cols + col

    def _check(self, row, col):
        if not (0 <= row < self.rows and 0 <= col < self.cols):
            raise ValueError(f"cell ({row}, {col}) outside a {self.rows} x {self.cols} grid")

    @staticmethod
    def cells_within(a: tuple[int, int], b: tuple[int, int], radius: int = 1) -> bool:
        """True if cell ``a`` lies within ``radius`` rows and columns of ``b`` (top-3x3)."""
        return abs(a[0] - b[0]) <= radius and abs(a[1] - b[1]) <= radius
