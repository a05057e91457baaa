"""Rotation-invariant polar-harmonic descriptors (Scan Context ring key + Fourier magnitude).

Around a position ``p`` the map channels are cut into ``rings`` annuli of the query
disc; for each channel ``c``, ring ``r`` and angular harmonic ``k`` the coefficient

    ``a[c, r, k](p) = mean over the ring of m_c(p + x) * exp(-i k phi(x))``

is a cross-correlation of the map with a complex ring kernel, so the whole window
is described densely with a few FFTs (``dense`` mode), or only at the cell centres
(``cells`` mode, the classic place-recognition set-up). Rotating the scene by
``yaw`` multiplies ``a[c, r, k]`` by ``exp(-i k yaw)``: ``|a|`` is the
rotation-invariant descriptor (``k = 0`` is Scan Context's ring key, ``k >= 1`` the
Fourier magnitudes of its sectors), and the phases give the heading back.

The query's coefficients are averaged over its *observed* pixels only, and rings
that are less than ``min_ring_coverage`` observed are left out of the comparison.
That keeps the ring key unbiased under occlusion but not the harmonics, whose
magnitude an occluded sector changes: this retriever degrades under occlusion
(see ``eval/results/retrieval.md``); it is here as the descriptor baseline.
Descriptors are z-scored per dimension with the window's statistics and compared by
a class-weighted cosine similarity.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..config import check_options, option
from ..errors import ConfigError
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..registry import register
from ..stages import Retrieval
from . import _common as C
from . import _features as F
from .correlation import MAX_EDGE_SIGMA_M, build_candidates, default_channels

#: most rings and circular harmonics: the index holds rings x (harmonics + 1) complex planes per channel and
#: position, and the dense build twice that over the window (rings=100000 asked 6.9 GiB, harmonics=10^6 103 GiB);
#: 32 rings of a 48 m disc at 2 m/px are already thinner than a pixel
MAX_RINGS, MAX_HARMONICS = 32, 16

__all__ = ["DescriptorRetriever", "DescriptorIndex", "ring_kernels"]


def ring_kernels(size: int, resolution: float, radius_m: float, rings: int, harmonics: int) -> np.ndarray:
    """(rings, harmonics + 1, size, size) complex64 ring x circular-harmonic kernels.

    Pixel ``(a, b)`` of a kernel sits at east ``(b + 0.5 - size/2) * res`` and north
    ``(size/2 - a - 0.5) * res`` of the centre; each ring's kernel has unit mass.
    """
    c = (np.arange(size) + 0.5 - size / 2) * resolution
    east, north = c[None, :], -c[:, None]
    rho = np.hypot(east, north)
    phi = np.arctan2(north, east)
    edges = np.linspace(0.0, radius_m, rings + 1)
    out = np.zeros((rings, harmonics + 1, size, size), np.complex64)
    for r in range(rings):
        ring = (rho >= edges[r]) & (rho < edges[r + 1])
        area = max(int(ring.sum()), 1)
        for k in range(harmonics + 1):
            out[r, k] = ring * np.exp(-1j * k * phi) / area
    return out


def _query_coefficients(q: F.QueryPyramid, radius_m: float, rings: int, harmonics: int):
    """(K, rings, H+1) complex coefficients over observed pixels and (rings,) coverage."""
    ego = q.frame.pixel_centers_ego()
    x, y = ego[..., 0], ego[..., 1]
    rho = np.hypot(x, y)
    phi = np.arctan2(y, x)
    edges = np.linspace(0.0, radius_m, rings + 1)
    coef = np.zeros((q.values.shape[0], rings, harmonics + 1), np.complex128)
    cover = np.zeros(rings)
    harm = np.exp(-1j * np.arange(harmonics + 1)[:, None, None] * phi[None])
    for r in range(rings):
        ring = (rho >= edges[r]) & (rho < edges[r + 1])
        wsum = float(q.weight[ring].sum())
        cover[r] = wsum / max(int(ring.sum()), 1)
        if wsum > 0:
            coef[:, r] = np.einsum("kij,hij->kh", q.values * ring, harm) / wsum
    return coef, cover


@dataclass(frozen=True, eq=False)
class DescriptorIndex:
    """Dense (or per-cell-centre) map coefficients of one window (picklable).

    Attributes
    ----------
    grid : SearchGrid
    channels : tuple of str
    coef : (K, rings, H+1, h, w) complex64 coefficients at every position
    positions : Positions
    mean, std : (K, rings, H+1) float32 statistics of ``|coef|`` over positions
    """

    grid: SearchGrid
    channels: tuple[str, ...]
    coef: np.ndarray
    positions: C.Positions
    mean: np.ndarray
    std: np.ndarray

    method = "descriptors"

    @classmethod
    def build(cls, grid, channels, coef, positions) -> "DescriptorIndex":
        mag = np.abs(coef)
        axes = (3, 4)
        return cls(grid, tuple(channels), coef, positions, mag.mean(axes).astype(np.float32),
                   np.maximum(mag.std(axes), 1e-6).astype(np.float32))


def _cell_centre_positions(grid: SearchGrid, shape) -> C.Positions:
    """One position per cell, for ``cell_pool`` / ``top_cells``; ``world`` is the cell centre only for square
    cells (``SearchGrid.cell_center`` is the one to read)."""
    rows, cols = grid.shape
    cw, ch = grid.cell_size
    x0, _, _, y1 = grid.window
    return C.Positions.at(grid, (x0 + cw / 2, y1 - ch / 2), float(cw), (rows, cols), np.arange(rows), np.arange(cols))


@register("retriever", "descriptors")
class DescriptorRetriever:
    """Rotation-invariant ring-key + Fourier-magnitude descriptors, dense or per cell centre."""

    @dataclass
    class Config:
        #: "dense": every position on a stride_m lattice; "cells": the cell centres only
        mode: Literal["dense", "cells"] = "dense"
        resolution: float = option(2.0, gt=0.0)
        stride_m: float = option(4.0, gt=0.0)
        rings: int = option(6, ge=1, le=MAX_RINGS)
        harmonics: int = option(3, ge=0, le=MAX_HARMONICS)
        radius_m: float = option(48.0, gt=0.0)
        channels: dict[str, float] = field(default_factory=default_channels)
        edge_sigma_m: float = option(1.0, ge=0, le=MAX_EDGE_SIGMA_M)
        #: rings observed less than this fraction are left out of the comparison
        min_ring_coverage: float = option(0.5, ge=0.0, le=1.0)
        min_valid_fraction: float = 0.02
        max_candidates: int = 10
        headings_per_candidate: int = 3
        heading_separation_deg: float = 30.0

        def __post_init__(self):
            check_options(self, "retriever[descriptors]")  # the option() ranges also for Config(...) built directly
            step = self.stride_m / self.resolution
            if abs(step - round(step)) > 1e-6:
                raise ConfigError(f"retriever[descriptors].stride_m: {self.stride_m} must be a multiple of "
                                  f"resolution {self.resolution}")
            # as the pyramid's and the correlation retriever's: a bad channel failed only when the stage was built
            F.parse_channels(self.channels, where="retriever[descriptors].channels")

    def __init__(self, config: "DescriptorRetriever.Config | None" = None):
        self.config = config or self.Config()
        self.specs = F.parse_channels(self.config.channels, where="retriever[descriptors].channels")

    def prepare(self, window: MapRaster, grid: SearchGrid) -> DescriptorIndex:
        import scipy.fft as sfft

        cfg = self.config
        size = F.template_size(cfg.resolution, cfg.radius_m)
        canvas = F.map_canvas(window, grid.window, self.specs, resolution=cfg.resolution,
                              pad=size // 2, edge_sigma_m=cfg.edge_sigma_m)
        kern = ring_kernels(size, cfg.resolution, cfg.radius_m, cfg.rings, cfg.harmonics)
        r = cfg.resolution
        full = C.Positions.of_canvas(grid, canvas.frame, canvas.pad)
        K = len(self.specs)
        if cfg.mode == "cells":
            pos = _cell_centre_positions(grid, None)
            coef = np.zeros((K, cfg.rings, cfg.harmonics + 1) + grid.shape, np.complex64)
            for a in range(grid.rows):
                for b in range(grid.cols):
                    i, j = full.index_of(grid.cell_center(a, b))
                    patch = canvas.channels[:, i:i + size, j:j + size]
                    coef[..., a, b] = np.einsum("kij,rhij->krh", patch, kern)
            return DescriptorIndex.build(grid, [s.name for s in self.specs], coef, pos)
        shape = canvas.channels.shape[1:]
        mspec = sfft.fft2(canvas.channels, workers=1)
        kspec = np.conj(sfft.fft2(np.conj(kern), s=shape, workers=1))
        step = int(round(cfg.stride_m / r))
        pos = C.Positions.of(grid, cfg.stride_m, full.origin)
        coef = np.empty((K, cfg.rings, cfg.harmonics + 1) + pos.shape, np.complex64)
        for k in range(K):
            a = sfft.ifft2(mspec[k][None, None] * kspec, workers=1)
            coef[k] = a[..., :full.shape[0]:step, :full.shape[1]:step][..., :pos.shape[0], :pos.shape[1]]
        return DescriptorIndex.build(grid, [s.name for s in self.specs], coef, pos)

    def retrieve(self, query: BEVRaster, index: DescriptorIndex) -> Retrieval:
        cfg = self.config
        C.check_channels(index.channels, [s.name for s in self.specs])
        if C.valid_fraction(query) < cfg.min_valid_fraction:
            return C.failed("query has (almost) no valid pixels", index.grid)
        (q,) = F.query_pyramid(query, self.specs, resolutions=[cfg.resolution], edge_sigma_m=cfg.edge_sigma_m)
        if not (F.channel_variance(q) > 1e-3).any():
            return C.failed("query has no structure inside its valid area", index.grid)
        qcoef, cover = _query_coefficients(q, cfg.radius_m, cfg.rings, cfg.harmonics)
        use = np.broadcast_to((cover >= cfg.min_ring_coverage)[None, :, None], qcoef.shape)
        if not use.any():
            return C.failed("no descriptor ring is observed enough", index.grid)
        wdim = np.broadcast_to(np.array([s.weight for s in self.specs])[:, None, None], qcoef.shape)[use]
        zq = ((np.abs(qcoef) - index.mean) / index.std)[use]
        mag = np.abs(index.coef[use])  # (D, h, w)
        zm = (mag - index.mean[use][:, None, None]) / index.std[use][:, None, None]
        num = np.tensordot(wdim * zq, zm, axes=(0, 0))
        den = np.sqrt(float((wdim * zq ** 2).sum()) * np.tensordot(wdim, zm ** 2, axes=(0, 0)))
        surface = (num / np.maximum(den, 1e-9)).astype(np.float32)
        pos = index.positions
        cells = C.cell_pool(surface, pos)
        yaws = C.yaw_grid(360)
        sep = math.radians(cfg.heading_separation_deg)
        harm = np.arange(cfg.harmonics + 1)
        ring_ok = cover >= cfg.min_ring_coverage
        weights = np.array([s.weight for s in self.specs])
        entries = []
        for (r, c), (i, j) in C.top_cells(cells, surface, pos, cfg.max_candidates):
            # heading: a_map = exp(-i k yaw) a_query, so maximise Re sum a_map conj(a_query) e^{i k yaw}
            cross = (index.coef[:, :, :, i, j] * np.conj(qcoef))[:, ring_ok] * weights[:, None, None]
            per_k = cross.sum((0, 1))  # (H+1,)
            prof = np.real(np.exp(1j * np.outer(yaws, harm)) @ per_k)
            heads = C.heading_modes(prof, yaws, cfg.headings_per_candidate, min_separation=sep)
            heads = [(y, float(cells[r, c]) * (p / max(heads[0][1], 1e-12))) for y, p in heads]
            # a cell-centre index's positions are the cells (their rows and columns need not be equally far
            # apart: a 10 x 5 grid of a square window): read the centre off the grid
            x, y = index.grid.cell_center(r, c) if cfg.mode == "cells" else pos.world(i, j)
            entries.append(((r, c), float(cells[r, c]), float(x), float(y), heads[0][0], heads))
        debug = {"surface": surface, "resolution": pos.resolution, "ring_coverage": cover}
        return build_candidates(entries, cells, max_candidates=cfg.max_candidates, debug=debug)
