"""Exhaustive masked correlation: every heading x every position of the window (the ceiling).

For each of ``rotations`` headings the query is rotated into a north-up template and
correlated with the whole map window by FFT. The score is a class-weighted mean of
per-channel normalized cross-correlations summed over the query's *observed* pixels
only (masked NCC, Padfield 2012), so unknown pixels never count as "no road". Scores
are pooled per grid cell with the max. It is the accuracy ceiling of the correlation
family and is slow on purpose; :mod:`bevclassic.retrieval.pyramid` is the fast one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import check_options, option
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..registry import register
from ..stages import Candidate, Retrieval
from ..geometry import MapFrame, Pose2D, wrap_angle
from . import _common as C
from . import _features as F
from ..ncc import combine, masked_ncc, rspectrum

__all__ = ["CorrelationRetriever", "CorrelationIndex", "default_channels", "build_candidates"]


def default_channels() -> dict[str, float]:
    """Class weights: boundaries and rare markings carry more position signal than area."""
    return {"drivable_area": 1.0, "edge:drivable_area": 1.0, "walkway": 0.7,
            "ped_crossing+stop_line": 1.0, "divider": 0.7, "carpark_area": 0.5}


@dataclass(frozen=True, eq=False)
class CorrelationIndex:
    """What :class:`CorrelationRetriever` precomputes per map window (picklable).

    Attributes
    ----------
    grid : SearchGrid
    channels : tuple of str, channel names (in order)
    canvas : (K, H, W) float32 map channels on the padded canvas
    frame : MapFrame of the canvas
    pad : int, border pixels (half a template)
    valid : (H, W) float32, where the map is known on the canvas
    spec, spec_sq, spec_valid : complex64 spectra of the channels, their squares and
        ``valid`` (``spec_valid`` is None when the map covers the whole canvas)
    """

    grid: SearchGrid
    channels: tuple[str, ...]
    canvas: np.ndarray
    frame: MapFrame
    pad: int
    valid: np.ndarray = field(repr=False)
    spec: np.ndarray = field(repr=False)
    spec_sq: np.ndarray = field(repr=False)
    spec_valid: np.ndarray | None = field(repr=False)

    method = "correlation"

    @property
    def fft_shape(self) -> tuple[int, int]:
        return self.canvas.shape[1:]

    @property
    def positions(self) -> C.Positions:
        return C.Positions.of_canvas(self.grid, self.frame, self.pad)

    @classmethod
    def build(cls, grid: SearchGrid, specs, canvas: F.MapCanvas) -> "CorrelationIndex":
        shape = canvas.channels.shape[1:]
        return cls(grid, tuple(s.name for s in specs), canvas.channels, canvas.frame, canvas.pad,
                   canvas.valid, rspectrum(canvas.channels, shape), rspectrum(canvas.channels ** 2, shape),
                   None if canvas.complete else rspectrum(canvas.valid, shape))


def build_candidates(entries, cell_scores: np.ndarray, *, max_candidates: int, debug: dict) -> Retrieval:
    """Assemble a :class:`Retrieval` from per-cell best hypotheses.

    ``entries``: iterable of ``(cell, score, x, y, yaw, headings)``, any order, at most
    one per cell.
    """
    entries = sorted(entries, key=lambda e: -e[1])[:max_candidates]
    cands = tuple(Candidate(cell=e[0], score=float(e[1]), pose=Pose2D(e[2], e[3], wrap_angle(e[4])),
                            headings=tuple((float(wrap_angle(y)), float(s)) for y, s in e[5]))
                  for e in entries)
    if not cands:
        return Retrieval((), cell_scores, 0.0, False, "no candidate position scored", debug)
    return Retrieval(cands, cell_scores, C.margin_of(cell_scores, cands[0].cell), True, "", debug)


#: most headings of an exhaustive search (this retriever's ``rotations``, the pyramid's
#: ``coarse_rotations``): it keeps a window-sized surface per heading (~0.47 MB each on a 500 m
#: window: 2880 took 1.5 GB); 720 is 0.5 deg
MAX_ROTATIONS = 720
#: the largest search / disc radius and boundary softening, metres: a canvas or a kernel grows with them
#: (edge_sigma_m=1e9 grew to 22 GB over 4 minutes; a search of 1e9 m failed every sample, MemoryError)
MAX_SEARCH_M = 1000.0
MAX_EDGE_SIGMA_M = 50.0
#: most headings correlated at once: each keeps its templates' spectra and NCC planes (~22 MB a heading on a
#: 500 m window at 2 m/px; a chunk of 720 took 16 GB over 68 s where the default 8 takes 0.35 GB)
MAX_ROTATION_CHUNK = 32


@register("retriever", "correlation")
class CorrelationRetriever:
    """Exhaustive rotation x translation masked NCC over the whole window (accuracy ceiling)."""

    @dataclass
    class Config:
        #: metres per pixel of the correlation (a multiple of twice the query resolution)
        resolution: float = 2.0
        #: heading hypotheses over 360 degrees
        rotations: int = option(72, ge=4, le=MAX_ROTATIONS)
        #: channel -> weight; "a+b" is a union of classes, "edge:a" the softened boundary of a
        channels: dict[str, float] = field(default_factory=default_channels)
        #: Gaussian softening of boundary channels, metres
        edge_sigma_m: float = option(1.5, ge=0, le=MAX_EDGE_SIGMA_M)
        #: disc of the query that is correlated, metres (the query's half extent)
        radius_m: float = option(50.0, gt=0.0, le=MAX_SEARCH_M)
        #: query pixels per template pixel (per axis) when rotating; 2 is smoother, slower
        supersample: int = 1
        #: marking-only channels are correlated within the query's farthest observed
        #: marking plus this margin (perception sees paint only near the car); < 0: whole disc
        marking_margin_m: float = 4.0
        #: below this fraction of observed query pixels the retrieval declines
        min_valid_fraction: float = 0.02
        #: a channel takes part when the query observed at least this much of its structure
        #: (:func:`~bevclassic.retrieval._features.channel_structure_m2`, m^2; as the pyramid's
        #: option); < 0: the per-pixel variance test (> 1e-3 at ``resolution``)
        min_channel_area_m2: float = 1.0
        max_candidates: int = 10
        headings_per_candidate: int = 3
        heading_separation_deg: float = 30.0
        #: headings correlated per batch (bounds memory)
        rotation_chunk: int = option(8, ge=1, le=MAX_ROTATION_CHUNK)

        def __post_init__(self):
            # every option's range (option() or the naming rules: resolution > 0, the counts >= 1), also for
            # Config(...) built directly; then the channels, as the pyramid's Config does: an unknown class, a
            # negative weight or no positive one failed only when the stage was built
            check_options(self, "retriever[correlation]")
            F.parse_channels(self.channels, where="retriever[correlation].channels")

    def __init__(self, config: "CorrelationRetriever.Config | None" = None):
        self.config = config or self.Config()
        self.specs = F.parse_channels(self.config.channels, where="retriever[correlation].channels")

    def prepare(self, window: MapRaster, grid: SearchGrid) -> CorrelationIndex:
        """Channels of ``window`` on a canvas padded by half a template, and their spectra."""
        cfg = self.config
        size = F.template_size(cfg.resolution, cfg.radius_m)
        canvas = F.map_canvas(window, grid.window, self.specs, resolution=cfg.resolution,
                              pad=size // 2, edge_sigma_m=cfg.edge_sigma_m)
        return CorrelationIndex.build(grid, self.specs, canvas)

    def score_volume(self, query: BEVRaster, index: CorrelationIndex) -> tuple[np.ndarray, np.ndarray]:
        """(R, h, w) combined NCC for every heading and position, and the (R,) headings."""
        cfg = self.config
        (q,) = F.query_pyramid(query, self.specs, resolutions=[cfg.resolution / cfg.supersample],
                               edge_sigma_m=cfg.edge_sigma_m)
        active = F.active_channels(query, self.specs, min_area_m2=cfg.min_channel_area_m2,
                                   edge_sigma_m=cfg.edge_sigma_m, level=q)
        weights = np.array([s.weight for s in self.specs])
        size = F.template_size(cfg.resolution, cfg.radius_m)
        pos = index.positions
        yaws = C.yaw_grid(cfg.rotations)
        vol = np.empty((len(yaws),) + pos.shape, np.float32)
        radii, groups = F.support_groups(self.specs, query, radius_m=cfg.radius_m, margin_m=cfg.marking_margin_m)
        for k in range(0, len(yaws), cfg.rotation_chunk):
            ys = yaws[k:k + cfg.rotation_chunk]
            vals, wts = F.templates(q, ys, resolution=cfg.resolution, size=size, radius_m=cfg.radius_m)
            vals, wts = F.apply_support(vals, wts, radii, groups, resolution=cfg.resolution)
            ncc = masked_ncc(index.spec, index.spec_sq, vals, wts, fft_shape=index.fft_shape,
                             out_shape=pos.shape, map_valid_spec=index.spec_valid, groups=groups)
            vol[k:k + len(ys)] = combine(ncc, weights, active)
        return vol, yaws

    def retrieve(self, query: BEVRaster, index: CorrelationIndex) -> Retrieval:
        cfg = self.config
        C.check_channels(index.channels, [s.name for s in self.specs])
        if C.valid_fraction(query) < cfg.min_valid_fraction:
            return C.failed("query has (almost) no valid pixels", index.grid)
        vol, yaws = self.score_volume(query, index)
        if not np.any(vol):
            return C.failed("query has no structure inside its valid area", index.grid)
        pos = index.positions
        surface = vol.max(0)
        best_rot = vol.argmax(0)
        cells = C.cell_pool(surface, pos)
        sep = math.radians(cfg.heading_separation_deg)
        step = 2 * math.pi / len(yaws)
        entries = []
        for (r, c), (i, j) in C.top_cells(cells, surface, pos, cfg.max_candidates):
            k = int(best_rot[i, j])
            di, dj = C.peak_offset(vol[k], i, j)
            prof = vol[:, i, j]
            dk = C.parabola(prof[k - 1], prof[k], prof[(k + 1) % len(yaws)])
            x, y = pos.world(i + di, j + dj)
            if C.cell_of_point(index.grid, (x, y)) != (r, c):  # keep the pose inside its cell
                x, y = pos.world(i, j)
            yaw = yaws[k] + dk * step
            heads = C.heading_modes(prof, yaws, cfg.headings_per_candidate, min_separation=sep)
            heads = [(yaw, float(prof[k]))] + [h for h in heads[1:]]
            entries.append(((r, c), float(cells[r, c]), float(x), float(y), float(yaw), heads))
        debug = {"surface": surface, "resolution": pos.resolution}
        return build_candidates(entries, cells, max_candidates=cfg.max_candidates, debug=debug)
