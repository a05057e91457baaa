"""The pyramid retriever's indexes: :class:`PyramidIndex` (one window, what a query is searched in),
:class:`PyramidMapIndex` (a whole map, computed once; every window is a view of it) and their
:class:`LocalCanvas` levels, with the slicing a view is made of."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..geometry import MapFrame, grid_steps
from ..grid import SearchGrid
from ..ncc import fast_shape, rspectrum
from . import _common as C
from . import places as P

__all__ = ["LocalCanvas", "PyramidIndex", "PyramidMapIndex", "inside_fraction", "window_slice"]


@dataclass(frozen=True, eq=False)
class LocalCanvas:
    """Map channels for local masked-NCC searches at one resolution (part of the index).

    Attributes
    ----------
    channels : (K, H, W) float32 map channels (zero where the map is unknown)
    valid : (H, W) float32, where the map is known
    frame : MapFrame of the canvas
    pad : int, border in pixels: half a template plus ``extra``
    extra : int, search margin in pixels beyond half a template
    """

    channels: np.ndarray
    valid: np.ndarray
    frame: MapFrame
    pad: int
    extra: int

    def positions(self, grid: SearchGrid) -> C.Positions:
        return C.Positions.of_canvas(grid, self.frame, self.pad)

    def meta(self) -> dict:
        return {"bounds": list(self.frame.bounds), "res": self.frame.resolution, "pad": self.pad,
                "extra": self.extra}

    @classmethod
    def from_meta(cls, meta: dict, channels: np.ndarray, valid: np.ndarray) -> "LocalCanvas":
        return cls(channels, valid, MapFrame(tuple(meta["bounds"]), meta["res"]), int(meta["pad"]),
                   int(meta["extra"]))


@dataclass(frozen=True, eq=False)
class PyramidIndex:
    """What :class:`PyramidRetriever` precomputes per map window (picklable).

    Attributes
    ----------
    grid : SearchGrid
    channels : tuple of str
    coarse : (K, Hc, Wc) float32 whitened map channels on the coarse canvas
    coarse_frame : MapFrame, coarse_pad : int
    fine : LocalCanvas at the fine resolution (refines the coarse peaks)
    final : LocalCanvas at the final resolution (re-ranks the best few places)
    coarse_spec_quarter : tuple of 4 complex64 spectra of ``rot90(coarse, -k)``, k = 0..3
        (the coarse stage turns the map instead of computing 3/4 of the template spectra);
        empty when ``places`` replaces the exhaustive coarse search
    places : PlaceIndex or None
        Ring descriptors of the window's places (:mod:`~bevclassic.retrieval.places`): the
        coarse stage then correlates only around the best places instead of everywhere
    """

    grid: SearchGrid
    channels: tuple[str, ...]
    coarse: np.ndarray
    coarse_frame: MapFrame
    coarse_pad: int
    fine: LocalCanvas
    final: LocalCanvas
    coarse_spec_quarter: tuple[np.ndarray, ...] = field(repr=False)
    places: P.PlaceIndex | None = field(default=None, repr=False)

    method = "pyramid"

    @property
    def coarse_spec(self) -> np.ndarray:
        """Spectrum of ``coarse`` itself."""
        return self.coarse_spec_quarter[0]

    @classmethod
    def build(cls, grid, channels, coarse, coarse_frame, coarse_pad, fine: LocalCanvas,
              final: LocalCanvas, places: P.PlaceIndex | None = None) -> "PyramidIndex":
        quarter = ()
        if places is None:
            turned = [np.ascontiguousarray(np.rot90(coarse, -k, axes=(1, 2))) for k in range(4)]
            # zero-padded to an FFT-friendly size (a 500 m window at 4 m/px is 151 px, a prime)
            quarter = tuple(rspectrum(t, fast_shape(t.shape[1:])) for t in turned)
        return cls(grid, tuple(channels), coarse, coarse_frame, coarse_pad, fine, final, quarter, places)

    def coarse_fft_shapes(self) -> list[tuple[int, int]]:
        """FFT size of each of ``coarse_spec_quarter``."""
        h, w = self.coarse.shape[1:]
        return [fast_shape((h, w) if k % 2 == 0 else (w, h)) for k in range(4)]

    def positions(self, level: str) -> C.Positions:
        if level == "coarse":
            return C.Positions.of_canvas(self.grid, self.coarse_frame, self.coarse_pad)
        return getattr(self, level).positions(self.grid)


@dataclass(frozen=True, eq=False)
class PyramidMapIndex:
    """The pyramid's channels of a whole map, computed once; every window is a view of it.

    Each level's canvas covers the map bounds plus a border, on a lattice anchored at the
    map's north-west corner. :meth:`PyramidRetriever.view` slices a window out of it (no
    copy): the window's positions start at the first lattice point inside its north-west
    corner (at most one level pixel in), and the map beyond the window's edge is the map
    itself, not unknown. Only the coarse level's spectra are computed per window.

    Attributes
    ----------
    channels : tuple of str
    map_bounds : (x_min, y_min, x_max, y_max) of the map raster
    coarse : LocalCanvas of the whitened coarse channels (``extra`` unused, 0)
    fine, final : LocalCanvas of the fine and final channels
    places : PlaceIndex, ring descriptors of the map's places (city-scale candidates)
    """

    channels: tuple[str, ...]
    map_bounds: tuple[float, float, float, float]
    coarse: LocalCanvas
    fine: LocalCanvas
    final: LocalCanvas
    places: P.PlaceIndex

    method = "pyramid"
    LEVELS = ("coarse", "fine", "final")

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name in self.LEVELS:
            c = getattr(self, name)
            out[name], out[name + "_valid"] = c.channels, c.valid
        return {**out, **self.places.arrays()}

    def meta(self) -> dict:
        return {"method": self.method, "channels": list(self.channels), "map_bounds": list(self.map_bounds),
                **{name: getattr(self, name).meta() for name in self.LEVELS}}

    @classmethod
    def from_arrays(cls, meta: dict, arrays: dict[str, np.ndarray]) -> "PyramidMapIndex":
        levels = {name: LocalCanvas.from_meta(meta[name], arrays[name], arrays[name + "_valid"])
                  for name in cls.LEVELS}
        return cls(tuple(meta["channels"]), tuple(meta["map_bounds"]), **levels,
                   places=P.PlaceIndex.from_arrays(arrays))

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays().values())


def inside_fraction(frame: MapFrame, bounds) -> np.ndarray:
    """(H, W) share of each pixel of ``frame`` that lies inside ``bounds`` (world metres)."""
    x0, y0, x1, y1 = bounds
    fx0, fy0, fx1, fy1 = frame.bounds
    res = frame.resolution
    h, w = frame.shape
    lo_x = fx0 + res * np.arange(w)
    top_y = fy1 - res * np.arange(h)
    ox = np.clip((np.minimum(lo_x + res, x1) - np.maximum(lo_x, x0)) / res, 0.0, 1.0)
    oy = np.clip((np.minimum(top_y, y1) - np.maximum(top_y - res, y0)) / res, 0.0, 1.0)
    return (oy[:, None] * ox[None, :]).astype(np.float32)


def window_slice(level: LocalCanvas, grid: SearchGrid, half: int, extra: int) -> tuple[LocalCanvas, int]:
    """The part of a map-level canvas a window needs: positions from the first lattice point
    inside the window's north-west corner, a border of ``half + extra`` pixels (a view)."""
    res = level.frame.resolution
    if extra > level.extra:
        raise InputError(f"map index was built for a {level.extra - 1} px local search, this retriever needs "
                         f"{extra - 1} px; rebuild it", key="search_m")
    bx0, _, _, by1 = level.frame.bounds
    x0, y0, x1, y1 = grid.window
    # lattice index (from the canvas corner) of the first position inside the window
    j0, i0 = grid_steps(x0, bx0, res, "up"), grid_steps(by1, y1, res, "up")
    h = grid_steps(by1 - i0 * res, y0, res, "down") + 1
    w = grid_steps(x1 - bx0, j0 * res, res, "down") + 1
    pad = half + extra
    r0, c0 = i0 - pad, j0 - pad
    r1, c1 = i0 + h - 1 + pad, j0 + w - 1 + pad  # as a per-window canvas: positions - 1 + 2 pad
    H, W = level.valid.shape
    if r0 < 0 or c0 < 0 or r1 > H or c1 > W:
        raise InputError(f"window {list(grid.window)} reaches past the map index's border", key="window")
    frame = MapFrame((bx0 + c0 * res, by1 - r1 * res, bx0 + c1 * res, by1 - r0 * res), res)
    return LocalCanvas(level.channels[:, r0:r1, c0:c1], level.valid[r0:r1, c0:c1], frame, pad, extra), pad
