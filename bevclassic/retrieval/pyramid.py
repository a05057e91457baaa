"""Coarse-to-fine correlation: cheap exhaustive search, then exact masked NCC on a few peaks.

1. **Coarse** (default 4 m/px, 36 headings): every heading x every position of the
   window, scored by a linear matched filter: the query is made zero-mean and
   unit-variance per channel over its observed pixels, the map channels are
   whitened once per window by their local mean and spread
   (:func:`~bevclassic.retrieval._matched.local_normalize`), and all channels are summed
   in the Fourier domain, so a heading costs one inverse FFT; template spectra are
   computed for a quarter of the headings and correlated with the map turned by
   0, 90, 180 and 270 deg. Boundaries are
   softened more here (``coarse_edge_sigma_m``) than at the fine level: with sharp
   boundaries a 4 m / 10 deg lattice steps over the true peak
   (``eval/results/retrieval_notes.md``). On a map of at least ``place_search_min_km2``
   only the surroundings of a few of its places are correlated instead, and their best
   pairs go to step 3 (:mod:`~bevclassic.retrieval.place_search`).
2. **Peaks**: the best ``peaks`` positions of the max-over-heading surface, at least
   ``nms_radius_m`` apart, each with its ``headings_per_peak`` best headings (a
   symmetric junction keeps both of its 180 / 90 deg readings).
3. **Fine** (default 2 m/px): for every (peak, heading) pair, the exact per-channel
   masked NCC of :mod:`~bevclassic.retrieval.correlation` over +-``fine_search_m``
   and +-``fine_span_deg`` around it, as direct sums (small matrix products: only
   a few offsets per template); sub-pixel and sub-step peaks by parabola. Pairs whose
   coarse score is below ``fine_min_coarse_ratio`` of the best pair's are only scored at
   their coarse pose and heading (no search; the place search's rescored pairs below
   ``place_refine_min_ratio`` of the best 2 m NCC keep that score at their rescored pose):
   their cells keep a fine-scale score, so the margin means what it meant, at a fraction of
   the cost.
4. **Re-rank** (default 1 m/px): the best ``final_places`` distinct places of step 3
   are searched again over +-``final_search_m`` and +-``final_span_deg`` in 1 deg
   steps and ranked by that score. At 2 m / 2.5 deg the lattice still decides between
   look-alike places whose scores differ by less than its own quantization, and the
   pose it gives decides the cell near a cell boundary. When the margin after step 3
   is already ``final_skip_margin`` or more, only the best place is re-searched (to
   sharpen its pose).
5. **Second pass** (the place search of a city only): when the answer's margin is below
   ``place_second_margin``, more of the places' pairs (and the places of a deeper shortlist)
   are rescored, merged with the first pass's and refined and re-ranked again; a confident
   answer is returned as the first pass gave it.

Every level scores the same *active* channels: those the query observed at least
``min_channel_area_m2`` of (:func:`~bevclassic.retrieval._features.channel_structure_m2`).
The measure is an area, not a per-pixel variance, because a variance test switches off
exactly the rarest and most discriminative evidence: a stop line or a few divider dashes
are far below 0.1 % of a 100 m disc, and look-alikes then win because the marking that
tells them apart does not count (measured in ``eval/results/retrieval_notes.md``).

Grid cells holding a refined hypothesis get its fine score; the other cells get
their coarse score mapped onto the fine scale by a least-squares line through the
refined peaks and kept below the lowest refined score (they were ranked lower), so
``cell_scores`` and ``margin`` stay comparable between cells. After the re-rank the
finalists carry their final score and every other cell its fine score moved by the
finalists' median change, again kept below the lowest finalist.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..config import check_options, option
from ..errors import InputError
from ..geometry import bounds_within
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..registry import register
from ..stages import Retrieval
from . import _common as C
from . import _features as F
from . import places as P
from .place_search import PlaceSearch
from .pyramid_index import LocalCanvas, PyramidIndex, PyramidMapIndex, inside_fraction, window_slice
from ..ncc import combine, masked_ncc_local, masked_ncc_shifted
from ._matched import _matched_templates, local_normalize, matched_filter, matched_filter_quarter
from .correlation import MAX_EDGE_SIGMA_M, MAX_ROTATIONS, MAX_SEARCH_M, build_candidates, default_channels

__all__ = ["PyramidRetriever", "PyramidIndex", "PyramidMapIndex"]


def _half_sweep(span_deg: float, step_deg: float) -> float:
    """Headings a local search tests either side of a pair's own (``round(span / step)``). A float
    (inf when the ratio overflows), so that the config's bound can compare it before anything is
    allocated."""
    half = span_deg / step_deg
    return float(round(half)) if half < 1e15 else math.inf


def _search_px(search_m: float, resolution: float) -> int:
    """A level's search margin in pixels (``LocalCanvas.extra``): the search reach, rounded up, plus one."""
    return int(math.ceil(search_m / resolution)) + 1


#: most headings one local search sweeps per pair (``2 span / step + 1``; the presets sweep 5): each
#: heading is a rendered template and a slice of every pair's scores, so a tiny step asks for
#: gigabytes (``fine_step_deg`` 0.01: 3 GB on one sample)
MAX_LOCAL_HEADINGS = 181


@register("retriever", "pyramid")
class PyramidRetriever:
    """Coarse exhaustive matched filter -> peaks -> exact masked NCC locally -> re-rank (the default)."""

    @dataclass
    class Config:
        coarse_resolution: float = 4.0
        #: coarse headings over 360 deg; at most correlation.MAX_ROTATIONS: the coarse volume holds a
        #: map-sized surface per heading (~0.34 MB each on a 500 m window, far more on a city), and 720
        #: (0.5 deg) is finer than a 4 m lattice can tell apart
        coarse_rotations: int = option(36, ge=4, le=MAX_ROTATIONS)
        fine_resolution: float = 2.0
        #: fine headings: +-fine_span_deg around each coarse heading in fine_step_deg steps
        fine_span_deg: float = 5.0
        fine_step_deg: float = 2.5
        #: fine translation search, +- metres around each coarse peak
        fine_search_m: float = option(4.0, ge=0, le=MAX_SEARCH_M)
        #: the best ``fine_wide_pairs`` pairs (by coarse score) are searched over
        #: +-``fine_wide_search_m`` instead (a truth 5-8 m from its coarse peak); 0: off
        fine_wide_pairs: int = 0
        fine_wide_search_m: float = option(8.0, ge=0, le=MAX_SEARCH_M)
        #: centre the fine search on the coarse peak refined by parabola (sub-cell of 4 m)
        coarse_subpixel: bool = False
        #: coarse peaks kept (with ``headings_per_peak`` headings each); ``max_pairs`` of those pairs are
        #: refined (both chosen in ``eval/results/retrieval_notes.md``)
        peaks: int = 40
        nms_radius_m: float = option(12.0, ge=0, le=MAX_SEARCH_M)
        headings_per_peak: int = 2
        heading_separation_deg: float = 30.0
        #: most (peak, heading) pairs refined, best coarse scores first
        max_pairs: int = option(40, ge=1)
        #: pairs whose coarse score is below this fraction of the best pair's are not searched:
        #: they are scored at their coarse pose only (which keeps their cells' fine scores,
        #: and so the margin, on the refined scale); 0: every pair is searched. After the place
        #: search's rescore the pairs' scores are its 2 m NCC: ``place_refine_min_ratio`` applies
        fine_min_coarse_ratio: float = option(0.7, ge=0.0, lt=1.0)
        #: re-rank stage: the best ``final_places`` refined hypotheses that are distinct
        #: places (``final_separation_m`` apart or ``heading_separation_deg`` turned) are
        #: searched again at ``final_resolution`` over +-``final_search_m`` and
        #: +-``final_span_deg`` in ``final_step_deg`` steps, and ranked by that score; 0: off
        final_places: int = 4
        final_resolution: float = 1.0
        final_span_deg: float = 2.0
        final_step_deg: float = 1.0
        final_search_m: float = option(2.0, ge=0, le=MAX_SEARCH_M)
        final_separation_m: float = 8.0
        final_edge_sigma_m: float = option(1.5, ge=0, le=MAX_EDGE_SIGMA_M)
        #: when the fine stage's margin is at least this already, only the best
        #: ``final_places_confident`` places are searched again (0: none; it still sharpens
        #: the pose, which decides the cell near a cell boundary); a margin is in [0, 1], and
        #: ``final_places_confident = final_places`` searches them all again whatever the margin
        final_skip_margin: float = option(0.15, ge=0.0, le=1.0)
        final_places_confident: int = 1
        channels: dict[str, float] = field(default_factory=default_channels)
        #: boundary softening at the fine level (sharp: it ranks the final hypotheses)
        edge_sigma_m: float = option(1.5, ge=0, le=MAX_EDGE_SIGMA_M)
        #: boundary softening at the coarse level (wide: a 4 m / 10 deg lattice must not
        #: step over the true peak)
        coarse_edge_sigma_m: float = option(3.0, ge=0, le=MAX_EDGE_SIGMA_M)
        radius_m: float = option(50.0, gt=0.0, le=MAX_SEARCH_M)
        #: query pixels per template pixel (per axis) when rotating; 2 is smoother, slower
        supersample: int = 1
        #: floor of the local map spread in the coarse whitening (avoids amplifying noise)
        whiten_floor: float = option(0.05, gt=0.0)
        #: marking-only channels are correlated within the query's farthest observed
        #: marking plus this margin (perception sees paint only near the car); < 0: whole disc
        marking_margin_m: float = 4.0
        min_valid_fraction: float = 0.02
        #: a channel takes part when the query observed at least this much of its structure
        #: (:func:`~bevclassic.retrieval._features.channel_structure_m2`, m^2 at the query's
        #: resolution); < 0: the per-pixel variance test (> 1e-3 at the fine resolution)
        min_channel_area_m2: float = 1.0
        max_candidates: int = 10
        #: windows of at least this area (km^2; < 0: never) are searched at the best places
        #: by ring descriptor instead of exhaustively (a city map without window). From
        #: 1 km^2 the place search finds more and costs less than the exhaustive search;
        #: on the paper's 0.25 km^2 windows and maps under 1 km^2 the two are alike
        #: (eval/results/city_scale_notes.md)
        place_search_min_km2: float = 1.0
        place_rings: int = option(5, ge=1)
        place_harmonics: int = 2
        place_stride_m: float = option(8.0, gt=0.0)
        #: the ``place_candidates`` places nearest in descriptor space, one per
        #: ``place_separation_m`` block, correlated over +-``place_search_m`` (at the headings below).
        #: The rescore reaches a few dozen of them and an unsure query's second pass the deeper
        #: shortlist's (``place_second_candidates``), so a shortlist of a few hundred finds what a
        #: larger one does at less cost (eval/results/city_scale_notes.md)
        place_candidates: int = option(500, ge=1)
        place_separation_m: float = option(24.0, gt=0.0)
        place_search_m: float = option(8.0, ge=0, le=MAX_SEARCH_M)
        #: the best ``place_phase_pool`` places by harmonic magnitudes are ranked again with
        #: ``place_phase_weight`` x the distance their phases add (0: magnitudes only); a pool of a
        #: few thousand keeps what a far larger one shortlists (eval/results/city_scale_notes.md)
        place_phase_weight: float = option(0.5, ge=0.0)
        place_phase_pool: int = option(2000, ge=1)
        #: each place is correlated only at the ``place_headings`` best headings of its
        #: harmonics' phases and ``place_heading_spread`` coarse steps either side (0: every heading)
        place_headings: int = option(2, ge=0)
        place_heading_spread: int = option(1, ge=0)
        #: the places are ranked for the rescore by their best coarse score minus
        #: ``place_prior_weight`` x their descriptor distance over the shortlist's median distance
        #: (0: the coarse score alone): the 4 m filter alone sends the truth's place to the rescore
        #: less often than the two together (eval/results/city_scale_notes.md)
        place_prior_weight: float = option(0.3, ge=0.0)
        #: query rings observed less than this fraction end the descriptor
        place_min_coverage: float = option(0.5, gt=0.0, le=1.0)
        #: marking-only channels are described too, over their first ``place_marking_rings``
        #: rings (perception sees paint only near the car; 0: not described)
        place_marking_rings: int = option(2, ge=0)
        #: each descriptor dimension's squared distance is weighted by ``(1 + floor) / (noise + floor)``
        #: (``place_noise``: channel -> per ring None or the noise of harmonics 0..place_harmonics;
        #: a channel not named keeps :data:`~bevclassic.retrieval.places.PLACE_NOISE`'s row, None
        #: drops it; {}: unweighted). Stored resolved against ``channels``
        #: (:func:`~bevclassic.retrieval.places.resolve_noise`)
        place_noise: dict[str, list] = field(default_factory=P.default_place_noise)
        place_noise_floor: float = option(0.1, gt=0.0)
        #: ``place_rescore_pairs`` coarse pairs of the place search (the heading modes of the places
        #: that score best) are scored again by the fine level's masked NCC over
        #: +-``place_rescore_m`` and +-``place_rescore_span_deg`` (one step either side), and that
        #: score ranks them for the refine; 0: off (with the second pass below an unsure query reaches
        #: the pairs past them anyway, and a confident one rarely needs them: city_scale_notes.md)
        place_rescore_pairs: int = option(100, ge=0)
        place_rescore_m: float = option(2.0, ge=0.0, le=MAX_SEARCH_M)
        place_rescore_span_deg: float = option(5.0, ge=0.0)
        #: the rescored pairs already sit at the fine level's best pose: the refine searches them
        #: over +-``place_refine_search_m`` instead of +-``fine_search_m``
        place_refine_search_m: float = option(4.0, ge=0.0, le=MAX_SEARCH_M)
        #: ``fine_min_coarse_ratio`` for the rescored pairs: their 2 m NCC scores lie closer together
        #: than coarse scores, so the window's ratio would search nearly all of them, while no query
        #: of the tuning towns was found from a pair below this fraction of the best; the pairs not
        #: searched keep their rescore score and pose (0: all are searched)
        place_refine_min_ratio: float = option(0.9, ge=0.0, lt=1.0)
        #: second pass of an unsure place search: when the first pass's margin
        #: (:attr:`~bevclassic.stages.Retrieval.margin`) is below ``place_second_margin``, the next
        #: ``place_second_pairs`` pairs in the rescore's order (the places ranked past those the first
        #: ``place_rescore_pairs`` reached, and with ``place_second_candidates`` > ``place_candidates``
        #: the places of that deeper shortlist not in the first, ranked among them on the first's
        #: scale) are rescored too, and when any of them enters the best ``max_pairs`` the refine and
        #: re-rank run again on the merged pairs; 0 pairs: off. Confident queries take the first
        #: pass's path alone (the same answer at the same cost). Below a small margin lie nearly all
        #: of the first pass's misses and few of its finds, and the second pass finds queries the
        #: first cannot reach (eval/results/city_scale_notes.md)
        place_second_pairs: int = option(500, ge=0)
        place_second_margin: float = option(0.02, ge=0.0, le=1.0)
        place_second_candidates: int = option(1600, ge=0)

        def __post_init__(self):
            # every single option's range (option() or the naming rules), also for Config(...) built directly;
            # below only what ties options together
            check_options(self, "retriever[pyramid]")
            if self.place_harmonics == 0 and (self.place_headings > 0 or self.place_phase_weight > 0):
                # the headings and the phase re-rank come from harmonics 1..place_harmonics
                raise ValueError("place_harmonics 0 needs place_headings 0 and place_phase_weight 0")
            if self.place_marking_rings > self.place_rings:
                raise ValueError(f"place_marking_rings must not exceed place_rings ({self.place_rings})")
            described = [s.name for s in F.parse_channels(self.channels, where="retriever[pyramid].channels")]
            self.place_noise = P.resolve_noise(self.place_noise, described)
            P.check_noise(self.place_noise, self.place_rings, self.place_harmonics)
            reach = max(self.fine_search_m, self.fine_wide_search_m) if self.fine_wide_pairs > 0 else self.fine_search_m
            for name in ("place_rescore_m", "place_refine_search_m"):
                if getattr(self, name) > reach:
                    raise ValueError(f"{name} must not exceed the fine level's search")
            if self.place_headings > self.coarse_rotations:
                raise ValueError(f"place_headings must not exceed coarse_rotations ({self.coarse_rotations}), "
                                 f"got {self.place_headings}")
            for span, step in (("fine_span_deg", "fine_step_deg"), ("final_span_deg", "final_step_deg")):
                n = 2 * _half_sweep(getattr(self, span), getattr(self, step)) + 1
                if n > MAX_LOCAL_HEADINGS:
                    raise ValueError(f"{span} / {step} sweep {f'{n:.0f}' if n < 1e15 else f'{n:.3g}'} headings per "
                                     f"pair, more than {MAX_LOCAL_HEADINGS}; use a coarser {step}")

    map_index_class = PyramidMapIndex
    #: options only a query reads: a map index (:meth:`prepare_map`) is the same under any of their
    #: values, so they stay out of its cache key and changing one does not rebuild a city's index
    #: (tested: the index's arrays are equal with every one of them changed). Any other option,
    #: including one added later, is part of the key
    QUERY_OPTIONS = frozenset({
        "coarse_rotations", "fine_span_deg", "fine_step_deg", "coarse_subpixel", "peaks", "nms_radius_m",
        "headings_per_peak", "heading_separation_deg", "max_pairs", "fine_min_coarse_ratio", "final_places",
        "final_span_deg", "final_step_deg", "final_separation_m", "final_skip_margin", "final_places_confident",
        "supersample", "marking_margin_m", "min_valid_fraction", "min_channel_area_m2", "max_candidates",
        "place_search_min_km2", "place_candidates", "place_separation_m", "place_search_m", "place_phase_weight",
        "place_phase_pool", "place_headings", "place_heading_spread", "place_min_coverage", "place_rescore_pairs",
        "place_rescore_m", "place_rescore_span_deg", "place_refine_search_m", "place_prior_weight",
        "place_refine_min_ratio", "place_second_pairs", "place_second_margin",
        "place_second_candidates"})

    def __init__(self, config: "PyramidRetriever.Config | None" = None):
        self.config = config or self.Config()
        self.specs = F.parse_channels(self.config.channels, where="retriever[pyramid].channels")

    def index_config(self) -> dict:
        """The options :meth:`prepare_map` reads (every option but :attr:`QUERY_OPTIONS`): the map
        index's cache key."""
        return {k: v for k, v in dataclasses.asdict(self.config).items() if k not in self.QUERY_OPTIONS}

    # -- index ---------------------------------------------------------------------------
    def prepare(self, window: MapRaster, grid: SearchGrid) -> PyramidIndex:
        cfg = self.config
        sc = F.template_size(cfg.coarse_resolution, cfg.radius_m)
        coarse = F.map_canvas(window, grid.window, self.specs, resolution=cfg.coarse_resolution,
                              pad=sc // 2, edge_sigma_m=cfg.coarse_edge_sigma_m)
        disc = F.disc_mask(sc, cfg.coarse_resolution, cfg.radius_m)
        # unknown map (outside the raster) is whitened to 0: it neither matches nor mismatches
        white = local_normalize(coarse.channels, disc, floor=cfg.whiten_floor) * (coarse.valid >= 0.5)
        fine = self._local_canvas(window, grid, cfg.fine_resolution, self._fine_reach_m(), cfg.edge_sigma_m)
        final = self._local_canvas(window, grid, cfg.final_resolution, cfg.final_search_m,
                                   cfg.final_edge_sigma_m)
        return PyramidIndex.build(grid, [s.name for s in self.specs], white, coarse.frame, coarse.pad, fine, final)

    def prepare_map(self, map_raster: MapRaster) -> PyramidMapIndex:
        """Every level's channels over the whole map (:class:`PyramidMapIndex`), for :meth:`view`."""
        cfg = self.config
        sc = F.template_size(cfg.coarse_resolution, cfg.radius_m)
        bounds = map_raster.frame.bounds
        # one pixel more border than a window needs: a view's origin may sit a pixel in
        coarse = F.map_canvas(map_raster, bounds, self.specs, resolution=cfg.coarse_resolution, pad=sc // 2 + 1,
                              edge_sigma_m=cfg.coarse_edge_sigma_m)
        disc = F.disc_mask(sc, cfg.coarse_resolution, cfg.radius_m)
        white = local_normalize(coarse.channels, disc, floor=cfg.whiten_floor) * (coarse.valid >= 0.5)
        levels = {"coarse": LocalCanvas(white.astype(np.float32), coarse.valid, coarse.frame, coarse.pad, 0)}
        weights = P.noise_weights(self.specs, cfg.place_noise, cfg.place_noise_floor, cfg.place_rings,
                                  cfg.place_harmonics, cfg.place_marking_rings > 0)
        places = P.build_places(coarse, self.specs, radius_m=cfg.radius_m, rings=cfg.place_rings,
                                harmonics=cfg.place_harmonics, stride_m=cfg.place_stride_m, map_bounds=bounds,
                                marking_rings=cfg.place_marking_rings, weights=weights)
        for name, res, reach, sigma in (("fine", cfg.fine_resolution, self._fine_reach_m(), cfg.edge_sigma_m),
                                        ("final", cfg.final_resolution, cfg.final_search_m,
                                         cfg.final_edge_sigma_m)):
            size = F.template_size(res, cfg.radius_m)
            extra = _search_px(reach, res)
            c = F.map_canvas(map_raster, bounds, self.specs, resolution=res, pad=size // 2 + extra + 1,
                             edge_sigma_m=sigma)
            levels[name] = LocalCanvas(c.channels, c.valid, c.frame, c.pad, extra)
        return PyramidMapIndex(tuple(s.name for s in self.specs), tuple(bounds), **levels, places=places)

    def view(self, map_index: PyramidMapIndex, grid: SearchGrid) -> PyramidIndex:
        """The index of one window, sliced out of :meth:`prepare_map` (no rebuild)."""
        cfg = self.config
        C.check_channels(map_index.channels, [s.name for s in self.specs])
        if not bounds_within(grid.window, map_index.map_bounds):
            raise InputError(f"window {list(grid.window)} is not inside the indexed map {list(map_index.map_bounds)}",
                             key="window")
        sc = F.template_size(cfg.coarse_resolution, cfg.radius_m)
        coarse, _ = window_slice(map_index.coarse, grid, sc // 2, 0)
        # the coarse level scores placements of the whole query disc: beyond the window the
        # map is unknown to it, as in :meth:`prepare` (with the map beyond the edge known, cells
        # on the window's rim out-score the true cell: eval/results/speed_merged.md)
        coarse_channels = coarse.channels * (inside_fraction(coarse.frame, grid.window) >= 0.5)
        fine, _ = window_slice(map_index.fine, grid, F.template_size(cfg.fine_resolution, cfg.radius_m) // 2,
                               _search_px(self._fine_reach_m(), cfg.fine_resolution))
        final, _ = window_slice(map_index.final, grid, F.template_size(cfg.final_resolution, cfg.radius_m) // 2,
                                _search_px(cfg.final_search_m, cfg.final_resolution))
        x0, y0, x1, y1 = grid.window
        use_places = 0 <= cfg.place_search_min_km2 <= (x1 - x0) * (y1 - y0) / 1e6
        # a whole map's view searches the map's own places: their caches are built with it (once per
        # map), not in its first query. A window's subset is a new index per window, which builds
        # only what its queries use, as they go; windows that never search places skip them
        places = map_index.places.inside(grid.window) if use_places else None
        if places is map_index.places:
            places.warm()
        return PyramidIndex.build(grid, map_index.channels, coarse_channels, coarse.frame, coarse.pad, fine, final,
                                  places=places)

    def _fine_reach_m(self) -> float:
        cfg = self.config
        return max(cfg.fine_search_m, cfg.fine_wide_search_m) if cfg.fine_wide_pairs > 0 else cfg.fine_search_m

    def _local_canvas(self, window, grid, resolution, search_m, edge_sigma_m) -> LocalCanvas:
        size = F.template_size(resolution, self.config.radius_m)
        extra = _search_px(search_m, resolution)
        c = F.map_canvas(window, grid.window, self.specs, resolution=resolution, pad=size // 2 + extra,
                         edge_sigma_m=edge_sigma_m)
        return LocalCanvas(c.channels, c.valid, c.frame, c.pad, extra)

    # -- query ---------------------------------------------------------------------------
    def retrieve(self, query: BEVRaster, index: PyramidIndex) -> Retrieval:
        cfg = self.config
        C.check_channels(index.channels, [s.name for s in self.specs])
        if C.valid_fraction(query) < cfg.min_valid_fraction:
            return C.failed("query has (almost) no valid pixels", index.grid)
        (qc,) = F.query_pyramid(query, self.specs, edge_sigma_m=cfg.coarse_edge_sigma_m,
                                resolutions=[cfg.coarse_resolution / cfg.supersample])
        # one channel stack per edge softening: the fine level, the activity test and (with the
        # same softening, the default) the final level share theirs
        res = [cfg.fine_resolution / cfg.supersample, query.resolution]
        if cfg.final_places > 0 and cfg.final_edge_sigma_m == cfg.edge_sigma_m:
            res.append(cfg.final_resolution / cfg.supersample)
        qf, qfull, *qz = F.query_pyramid(query, self.specs, edge_sigma_m=cfg.edge_sigma_m, resolutions=res)
        active = F.active_channels(query, self.specs, min_area_m2=cfg.min_channel_area_m2,
                                   edge_sigma_m=cfg.edge_sigma_m, level=qf, full=qfull)
        if not active.any():
            return C.failed("query has no structure inside its valid area", index.grid)
        weights = np.array([s.weight for s in self.specs])
        support = self._support(query)

        # 1. coarse exhaustive matched filter (or around the best places of a city)
        pc = index.positions("coarse")
        sep = math.radians(cfg.heading_separation_deg)
        reach, rescored, search = cfg.fine_search_m, False, None
        if index.places is not None:
            search = self._place_search(qc, qf, index, pc, weights, active, support)
            if search is None:  # nothing to search around: no pairs, every cell unscored
                pairs, surface, coarse_cells = [], None, np.full(pc.grid.shape, -np.inf)
            else:
                pairs, surface, coarse_cells = list(search.pairs), search.surface, search.coarse_cells
            if cfg.place_rescore_pairs > 0:
                reach, rescored = cfg.place_refine_search_m, True
        else:
            pairs, surface, coarse_cells = self._exhaustive_pairs(qc, index, pc, weights, active, support)
        pairs.sort(key=lambda p: -p[0])
        first = pairs[:cfg.max_pairs]
        qz0 = qz[0] if qz else None
        second_pass = search is not None and search.rescored and cfg.place_second_pairs > 0
        # the refine's searches, kept for a second pass's refine of mostly the same pairs
        memo = {} if second_pass else None
        out = self._refine(query, qf, qz0, index, pc, first, surface, coarse_cells, weights, active, support, sep,
                           search_m=reach, rescored=rescored, memo=memo)
        if search is not None:
            out.debug["place_search"] = search.trace
        if not second_pass or not out.margin < cfg.place_second_margin:
            return out
        # 5. an unsure place search reaches deeper into the places' order: the extra rescored pairs
        # compete with the first pass's for the refine; when none enters the best max_pairs, the
        # refine would see the same pairs again and give the same answer
        extra = search.deeper(cfg.place_second_pairs)
        merged = sorted(pairs + extra, key=lambda p: -p[0])[:cfg.max_pairs]
        second = {"margin": out.margin, "extra_pairs": len(extra), "refined": merged != first}
        if merged != first:
            out = self._refine(query, qf, qz0, index, pc, merged, surface, coarse_cells, weights, active, support,
                               sep, search_m=reach, rescored=rescored, memo=memo)
        out.debug["place_second_pass"] = second
        out.debug["place_search"] = search.trace  # with the second pass's pairs
        return out

    def _exhaustive_pairs(self, qc, index: PyramidIndex, pc, weights, active, support):
        """Coarse matched filter at every position and heading -> (pairs, surface, cell scores)."""
        cfg = self.config
        yaws = C.yaw_grid(cfg.coarse_rotations)
        sc = F.template_size(cfg.coarse_resolution, cfg.radius_m)
        radii, groups = support
        # a template turned by 90 deg is the template of the heading 90 deg further on
        # (square, centred, disc-supported), so a quarter of the headings suffices
        quarter = cfg.coarse_rotations % 4 == 0
        base = yaws[:cfg.coarse_rotations // 4] if quarter else yaws
        vals, wts = F.templates(qc, base, resolution=cfg.coarse_resolution, size=sc, radius_m=cfg.radius_m)
        vals, wts = F.apply_support(vals, wts, radii, groups, resolution=cfg.coarse_resolution)
        if quarter:
            vol = matched_filter_quarter(index.coarse_spec_quarter, index.coarse.shape[1:], vals, wts, weights,
                                         active, groups=groups, out_shape=pc.shape,
                                         fft_shapes=index.coarse_fft_shapes())
        else:
            vol = matched_filter(index.coarse_spec, vals, wts, weights, active, groups=groups,
                                 fft_shape=index.coarse_fft_shapes()[0], out_shape=pc.shape)
        surface = vol.max(0)
        coarse_cells = C.cell_pool(surface, pc)
        return self._pairs_from_volume(vol, yaws, surface), surface, coarse_cells

    def _pairs_from_volume(self, vol: np.ndarray, yaws: np.ndarray, surface: np.ndarray | None = None) -> list:
        """Step 2: the coarse volume's (heading, row, col) peaks and their heading modes, as
        ``(coarse score, i, j, yaw)`` pairs; ``surface`` = ``vol.max(0)`` when the caller has it."""
        cfg = self.config
        surface = vol.max(0) if surface is None else surface
        sep = math.radians(cfg.heading_separation_deg)
        pairs = []
        peaks = C.nms_peaks(surface, cfg.peaks, cfg.nms_radius_m / cfg.coarse_resolution)
        # every peak's heading profile in one array (the same modes as one profile at a time)
        rows, cols = np.array(peaks, np.intp).reshape(-1, 2).T
        modes = C.heading_modes_rows(vol[:, rows, cols].T, yaws, cfg.headings_per_peak, min_separation=sep)
        for (i, j), found in zip(peaks, modes):
            for yaw, s in found:
                pairs.append((s, i, j, yaw))
        return pairs

    def _place_search(self, qc, qf, index: PyramidIndex, pc, weights, active, support) -> PlaceSearch | None:
        """The place search's first pass (:class:`~.place_search.PlaceSearch`): the coarse matched
        filter around the places whose ring descriptors are nearest the query's, its best pairs
        scored again by the fine level's masked NCC (:meth:`_rescore_pairs`; not with
        ``place_rescore_pairs`` 0). None when the query has no descriptor or the map no places."""
        cfg = self.config
        qd = P.query_descriptor(qc, index.places, self.specs, radius_m=cfg.radius_m,
                                min_coverage=cfg.place_min_coverage)
        if qd.rings == 0 or len(index.places.xy) == 0:
            return None
        yaws = C.yaw_grid(cfg.coarse_rotations)
        radii, groups = support
        vals, wts = self._turned_templates(qc, yaws, resolution=cfg.coarse_resolution,
                                           size=F.template_size(cfg.coarse_resolution, cfg.radius_m))
        vals, wts = F.apply_support(vals, wts, radii, groups, resolution=cfg.coarse_resolution)
        q = _matched_templates(vals, wts, weights, active, groups)

        def rescore(pairs, limit=None):
            return self._rescore_pairs(qf, index, pc, pairs, weights, active, support, limit=limit)

        return PlaceSearch(cfg, index, pc, qd, q, yaws, rescore)

    def _rescore_pairs(self, qf, index: PyramidIndex, pc, pairs, weights, active, support, *,
                       limit: int | None = None):
        """The best ``place_rescore_pairs`` of ``pairs`` by coarse score, each scored again by the fine
        level's masked NCC over +-``place_rescore_m`` at its heading and +-``place_rescore_span_deg``;
        returned as pairs at that refined pose with that score (the coarse order is replaced).

        At 4 m and with its wide softening the coarse filter ranks look-alikes of a city above
        the truth; the 2 m NCC tells them apart far better, at a fraction of a full refine
        per pair (``eval/results/city_scale_notes.md``)."""
        cfg = self.config
        pairs = sorted(pairs, key=lambda p: -p[0])[:cfg.place_rescore_pairs if limit is None else limit]
        if not pairs:
            return pairs
        pf = index.positions("fine")
        centres = pf.indices_of(pc.world([p[1] for p in pairs], [p[2] for p in pairs]))
        span = cfg.place_rescore_span_deg
        hyps = self._local_search(qf, index.fine, pf, centres, [p[3] for p in pairs], weights, active, support,
                                  resolution=cfg.fine_resolution, search_m=cfg.place_rescore_m, span_deg=span,
                                  step_deg=span if span > 0 else cfg.fine_step_deg, kernel="shifted")
        hyps = [h for h in hyps if h is not None]
        if not hyps:
            return []
        fi, fj = pc.fractional([(h[2], h[3]) for h in hyps])
        # (score, fractional coarse row, column, heading): the refine starts from the refined pose
        return [(h[0], float(i), float(j), h[4]) for h, i, j in zip(hyps, fi, fj)]

    def _refine(self, query, qf, qz, index: PyramidIndex, pc, pairs, surface, coarse_cells, weights, active,
                support, sep, *, search_m: float, rescored: bool = False, memo: dict | None = None):
        """Steps 3-4: exact masked NCC around each (peak, heading) pair over +-``search_m`` (the
        best ``fine_wide_pairs`` over +-``fine_wide_search_m``), then the re-rank. ``rescored``
        pairs already sit at a refined (fractional) position: no coarse sub-pixel step."""
        cfg = self.config
        # 3. fine exact masked NCC around each pair
        pf = index.positions("fine")
        peaks = np.array([(i, j) if rescored else self._peak_at(surface, i, j) for _, i, j, _ in pairs],
                         float).reshape(-1, 2)
        centres = pf.indices_of(pc.world(peaks[:, 0], peaks[:, 1]))
        yaws = [p[3] for p in pairs]
        # pairs are sorted by coarse score: the searched ones are a prefix (ratio 0: all of them,
        # also those scoring below 0, which ``score >= 0 x best`` would leave out)
        searched = len(pairs)
        ratio = cfg.place_refine_min_ratio if rescored else cfg.fine_min_coarse_ratio
        if pairs and pairs[0][0] > 0 and ratio > 0:
            searched = sum(p[0] >= ratio * pairs[0][0] for p in pairs)
        reaches = [cfg.fine_wide_search_m if i < cfg.fine_wide_pairs else search_m for i in range(searched)]
        fine = self._search_hypotheses(qf, index.fine, pf, centres[:searched], yaws[:searched], reaches, weights,
                                       active, support, resolution=cfg.fine_resolution, span_deg=cfg.fine_span_deg,
                                       step_deg=cfg.fine_step_deg, memo=memo)
        if searched < len(pairs) and rescored:
            # the rescore's 2 m NCC at the pair's own best pose is already its fine-scale score
            rest = pairs[searched:]
            xy = pc.world([p[1] for p in rest], [p[2] for p in rest])
            cl = pf.grid.cells_of(xy, clip=True)
            fine += [(p[0], (int(c[0]), int(c[1])), float(x), float(y), p[3]) for p, c, (x, y) in zip(rest, cl, xy)]
        elif searched < len(pairs):
            fine += self._local_search(qf, index.fine, pf, centres[searched:], yaws[searched:], weights, active,
                                       support, resolution=cfg.fine_resolution, search_m=0.0, span_deg=0.0,
                                       step_deg=cfg.fine_step_deg)
        fine = [h for h in fine if h is not None]
        cells, entries = self._cells(fine, coarse_cells, sep, coarse_scale=True)
        debug = {"coarse_surface": surface, "coarse_cell_scores": coarse_cells,
                 "coarse_resolution": pc.resolution, "pairs": len(pairs),
                 "searched_pairs": searched,
                 "pair_poses": [(*xy, p[3]) for xy, p in zip(pc.world([p[1] for p in pairs], [p[2] for p in pairs]),
                                                             pairs)],
                 "fine_hypotheses": list(fine), "final_places": 0}

        # 4. re-rank the best few distinct places at the final resolution
        if cfg.final_places > 0 and entries:
            best_cell = max(entries, key=lambda e: e[1])[0]
            places = cfg.final_places if C.margin_of(cells, best_cell) < cfg.final_skip_margin else \
                min(cfg.final_places, cfg.final_places_confident)
            if places > 0:
                cells, entries, finals = self._rerank(query, qz, index, fine, cells, entries, coarse_cells, weights,
                                                      active, support, sep, places=places, memo=memo)
                debug["final_places"] = len(finals)
                debug["final_hypotheses"] = finals
        return build_candidates(entries, cells, max_candidates=cfg.max_candidates, debug=debug)

    def _peak_at(self, surface: np.ndarray, i: int, j: int) -> tuple[float, float]:
        """Position index of a coarse peak, sub-pixel by parabola when ``coarse_subpixel``."""
        if not self.config.coarse_subpixel:
            return i, j
        di, dj = C.peak_offset(surface, i, j)
        return i + di, j + dj

    def _support(self, query: BEVRaster):
        cfg = self.config
        return F.support_groups(self.specs, query, radius_m=cfg.radius_m, margin_m=cfg.marking_margin_m)

    def _rerank(self, query, qz, index: PyramidIndex, fine, cells, entries, coarse_cells, weights, active, support,
                sep, *, places: int, memo: dict | None = None):
        """Search the best ``places`` distinct refined places again at the final resolution.

        The finalists take their final score; every other refined hypothesis is moved onto
        the final scale by the median score change of the finalists and kept below the
        lowest finalist (they ranked lower at the fine level), so cell scores and margin
        stay comparable. When no finalist can be searched again, ``cells`` and ``entries``
        (those of the refined hypotheses) are returned as they are.
        """
        cfg = self.config
        finalists, picked = [], []  # the finalists and their positions in ``fine``
        for k in sorted(range(len(fine)), key=lambda k: -fine[k][0]):
            h = fine[k]
            if all(math.hypot(h[2] - g[2], h[3] - g[3]) >= cfg.final_separation_m
                   or abs(math.remainder(h[4] - g[4], 2 * math.pi)) >= sep for g in finalists):
                finalists.append(h)
                picked.append(k)
            if len(finalists) == places:
                break
        if qz is None:  # the final level's channels, when their softening differs from the fine level's
            (qz,) = F.query_pyramid(query, self.specs, edge_sigma_m=cfg.final_edge_sigma_m,
                                    resolutions=[cfg.final_resolution / cfg.supersample])
        pz = index.positions("final")
        centres = pz.indices_of([(h[2], h[3]) for h in finalists])
        again = self._search_hypotheses(qz, index.final, pz, centres, [h[4] for h in finalists],
                                        [cfg.final_search_m] * len(centres), weights, active, support,
                                        resolution=cfg.final_resolution, span_deg=cfg.final_span_deg,
                                        step_deg=cfg.final_step_deg, memo=memo)
        kept = [(k, fine[k], a) for k, a in zip(picked, again) if a is not None]
        if not kept:
            return cells, entries, []
        finals = [a for _, _, a in kept]
        shift = float(np.median([h[0] - a[0] for _, h, a in kept]))
        floor = min(f[0] for f in finals) - 1e-6
        # by position, not identity: a hypothesis refined twice is two equal entries, one a finalist
        chosen = {k for k, _, _ in kept}
        moved = [min(h[0] - shift, floor) if k not in chosen else None for k, h in enumerate(fine)]
        hyps = [(m,) + tuple(h[1:]) for h, m in zip(fine, moved) if m is not None] + finals
        # cells never refined keep the coarse-to-fine mapping, moved by the same shift
        cells_f, entries = self._cells(hyps, coarse_cells, sep, coarse_scale=False,
                                       unrefined=np.where(np.isfinite(cells), cells - shift, -np.inf))
        return cells_f, entries, finals

    def _search_hypotheses(self, q, canvas: LocalCanvas, pos: C.Positions, centres, yaws, reaches, weights, active,
                           support, *, resolution, span_deg, step_deg, memo: dict | None = None):
        """:meth:`_local_search` of each centre over its own reach (``reaches``, metres), in
        the centres' order. A hypothesis given twice (the place search's pairs of two places can
        meet at one pose and heading) is searched once.

        ``memo`` (one query's, filled here): results of earlier calls by (canvas, centre, heading,
        reach, headings searched); a hypothesis found there is not searched again. The second
        pass's refine and re-rank see mostly the first pass's pairs: those keep the first
        pass's result (the same search, up to the rounding of another batch of hypotheses)."""
        found = {}
        first = {}
        tag = (id(canvas), resolution, span_deg, step_deg)
        for i, key in enumerate(zip(centres, yaws, reaches)):
            if first.setdefault(key, i) == i and memo is not None and (tag, key) in memo:
                found[i] = memo[(tag, key)]
        for reach in dict.fromkeys(reaches):
            part = [i for i, r in enumerate(reaches)
                    if r == reach and first[(centres[i], yaws[i], r)] == i and i not in found]
            if not part:
                continue
            hyps = self._local_search(q, canvas, pos, [centres[i] for i in part], [yaws[i] for i in part], weights,
                                      active, support, resolution=resolution, search_m=reach, span_deg=span_deg,
                                      step_deg=step_deg)
            found.update(zip(part, hyps))
            if memo is not None:
                memo.update(((tag, (centres[i], yaws[i], reach)), h) for i, h in zip(part, hyps))
        return [found[first[key]] for key in zip(centres, yaws, reaches)]

    def _local_search(self, q: F.QueryPyramid, canvas: LocalCanvas, pos: C.Positions, centres, yaws, weights,
                      active, support, *, resolution, search_m, span_deg, step_deg, kernel: str = "local"):
        """Exact masked NCC around each (position, heading) hypothesis.

        ``centres`` are position indices ``(i, j)`` of ``pos`` (the canvas's positions),
        ``yaws`` one heading per centre. Each is searched over +-``search_m`` and
        +-``span_deg`` in ``step_deg`` steps, with sub-pixel and sub-step peaks by parabola.
        Returns one ``(score, cell, x, y, yaw)`` per hypothesis, ``None`` where no offset
        lies inside the window. ``kernel``: ``"local"`` (:func:`~bevclassic.ncc.masked_ncc_local`, whose
        scores the refine and the window search are defined by) or ``"shifted"``
        (:func:`~bevclassic.ncc.masked_ncc_shifted`, the same scores up to the float summation order,
        cheaper for the place search's rescore: a few hundred pairs at a few dozen headings).
        """
        t = int(math.ceil(search_m / resolution))
        nrot = int(_half_sweep(span_deg, step_deg))
        offs = np.radians(np.arange(-nrot, nrot + 1) * step_deg)
        if not centres:
            return []
        if t + 1 > canvas.extra:
            raise InputError(f"index was built for a {canvas.extra - 1} px local search, this retriever needs "
                             f"{t} px; rebuild it with prepare()", key="search_m")
        score = self._local_scores(q, canvas, centres, yaws, offs, weights, active, support, resolution=resolution,
                                   t=t, kernel=kernel)
        return self._local_peaks(score, pos, centres, yaws, offs, t, math.radians(step_deg))

    def _local_scores(self, q, canvas: LocalCanvas, centres, yaws, offs, weights, active, support, *, resolution, t,
                      kernel: str = "local"):
        """Combined masked NCC of each centre at each of its headings ``yaws[p] + offs`` over
        +-``t`` pixels: (len(centres), len(offs), 2t + 1, 2t + 1) float32."""
        cfg = self.config
        sf = F.template_size(resolution, cfg.radius_m)
        span = 2 * t + 1
        size = sf + 2 * t
        # inactive channels weigh 0 in ``combine``: their NCC is not computed (left 0), nor
        # their patches copied (each patch's active channels written once, in place)
        act = np.flatnonzero(active)
        corner = {}
        e = canvas.extra
        for fi, fj in centres:
            corner.setdefault((fi, fj), (e + fi - t, e + fj - t))
        patch_of = {c: k for k, c in enumerate(corner)}
        r0, c0 = np.array(list(corner.values()), np.intp).reshape(-1, 2).T
        # every patch in one gather of the canvas's windows (one np.take per patch costs ~1.5x)
        windows = sliding_window_view(canvas.channels, (size, size), axis=(1, 2))
        patches = windows[act[None, :], r0[:, None], c0[:, None]]  # (patches, active channels, size, size)
        known = sliding_window_view(canvas.valid, (size, size))[r0, c0]
        yaws_all = np.array([y + o for y in yaws for o in offs], float)
        which = np.repeat([patch_of[c] for c in centres], len(offs))
        # pairs of one road direction share their headings: each template is made once
        if kernel == "local":
            uniq, tix = np.unique(yaws_all, return_inverse=True)
        else:
            # headings equal but for rounding (a mode 10 deg on, 5 deg back) are one template, and
            # a hypothesis twice on one patch is scored once
            _, first, tix = np.unique(np.round(yaws_all, 9), return_index=True, return_inverse=True)
            uniq = yaws_all[first]
        tix = tix.ravel()
        if kernel == "local":
            vals, wts = F.templates(q, uniq, resolution=resolution, size=sf, radius_m=cfg.radius_m)
        else:
            vals, wts = self._turned_templates(q, uniq, resolution=resolution, size=sf)
        groups = support[1][act]
        vals, wts = F.apply_support(vals[:, act], wts, support[0], groups, resolution=resolution)
        score = np.empty((len(which), span, span), np.float32)
        edge = known.min((1, 2))[which] < 1.0 - 1e-6
        # few offsets per template: direct sums are cheaper than padded FFT correlations. Patches
        # reaching past the map: map-masked NCC (the shifted kernel tells them apart itself, so
        # that they share the templates' bank of the rest)
        parts = ((~edge, None), (edge, known)) if kernel == "local" else \
            ((np.ones(len(which), bool), known if edge.any() else None),)
        for sel, kn in parts:
            if not sel.any():
                continue
            if kernel == "local":
                ncc = np.zeros((int(sel.sum()), len(active), span, span), np.float32)
                ncc[:, act] = masked_ncc_local(patches, which[sel], vals, wts, span=span, groups=groups, known=kn,
                                               template=tix[sel])
                score[sel] = combine(ncc, weights, active)
            else:
                # (patch, template) as one integer key: the same sorted pairs as ``np.unique(axis=0)``,
                # which sorts rows as opaque bytes at ~15x the cost
                keys, back = np.unique(which[sel] * len(uniq) + tix[sel], return_inverse=True)
                pairs = np.stack(np.divmod(keys, len(uniq)), 1)
                ncc = np.zeros((len(pairs), len(active), span, span), np.float32)
                ncc[:, act] = masked_ncc_shifted(patches, pairs[:, 0], vals, wts, span=span, groups=groups, known=kn,
                                                 template=pairs[:, 1])
                score[sel] = combine(ncc, weights, active)[back.ravel()]
        return score.reshape(len(centres), len(offs), span, span)

    def _turned_templates(self, q, yaws, *, resolution, size):
        """:func:`~bevclassic.retrieval._features.templates` at ``yaws``, where headings 90, 180 or
        270 deg apart are rendered once: the template is square with the ego origin at its centre
        (an even side) and disc-supported, so ``np.rot90`` of one by ``k`` is the heading ``k x 90
        deg`` further on (equal up to the rotation's rounding, ~1e-7; the place search's pairs often
        come as a road's two directions, or a junction's four)."""
        y = np.mod(np.asarray(yaws, float), 2 * np.pi)
        quarter = np.pi / 2
        # the heading's remainder modulo 90 deg names its family, the quotient its turn
        rest = np.round(np.mod(y, quarter), 9)
        turn = np.rint((y - np.mod(y, quarter)) / quarter).astype(int) % 4
        first = {}
        source = np.empty(len(y), np.intp)  # the rendered heading each one is turned from
        for i, key in enumerate(rest.tolist()):
            source[i] = first.setdefault(key, i)
        rendered = np.flatnonzero(source == np.arange(len(y)))
        vals_r, wts_r = F.templates(q, y[rendered], resolution=resolution, size=size, radius_m=self.config.radius_m)
        if len(rendered) == len(y):
            return vals_r, wts_r
        row = np.empty(len(y), np.intp)
        row[rendered] = np.arange(len(rendered))
        vals = np.empty((len(y),) + vals_r.shape[1:], vals_r.dtype)
        wts = np.empty((len(y),) + wts_r.shape[1:], wts_r.dtype)
        vals[rendered], wts[rendered] = vals_r, wts_r
        k = (turn - turn[source]) % 4  # 0: the heading itself again (a full turn on)
        for quarters in range(4):  # one turn of every template it applies to
            i = np.flatnonzero((source != np.arange(len(y))) & (k == quarters))
            if len(i):
                vals[i] = np.rot90(vals_r[row[source[i]]], quarters, axes=(-2, -1))
                wts[i] = np.rot90(wts_r[row[source[i]]], quarters, axes=(-2, -1))
        return vals, wts

    @staticmethod
    def _local_peaks(score, pos: C.Positions, centres, yaws, offs, t: int, step: float):
        """Best offset and heading of each centre's scores, sub-pixel and sub-step by parabola
        (:func:`~bevclassic.retrieval._common.parabolas`), all centres at once."""
        span = 2 * t + 1
        n = len(centres)
        ij = np.asarray(centres, int).reshape(n, 2)
        ii = ij[:, :1] - t + np.arange(span)  # (n, span) position rows of each centre's offsets
        jj = ij[:, 1:] - t + np.arange(span)
        outside = ((ii < 0) | (ii >= pos.shape[0]))[:, :, None] | ((jj < 0) | (jj >= pos.shape[1]))[:, None, :]
        s = np.where(outside[:, None], np.float32(-np.inf), score)  # (n, headings, span, span)
        p = np.arange(n)
        k, a, b = np.unravel_index(np.argmax(s.reshape(n, -1), axis=1), s.shape[1:])
        best = s[p, k, a, b]

        def fit(at, size, lo, hi):  # sub-step offset along one axis, 0 on the edge (float64)
            return np.where((at > 0) & (at < size - 1), C.parabolas(lo, best, hi), 0.0).astype(np.float64)

        def near(x, size):  # the neighbours' indices, clipped (unused on the edge)
            return np.maximum(x - 1, 0), np.minimum(x + 1, size - 1)

        (am, ap), (bm, bp), (km, kp) = near(a, span), near(b, span), near(k, len(offs))
        da = fit(a, span, s[p, k, am, b], s[p, k, ap, b])
        db = fit(b, span, s[p, k, a, bm], s[p, k, a, bp])
        dk = fit(k, len(offs), s[p, km, a, b], s[p, kp, a, b])
        xy = pos.world(ii[p, a] + da, jj[p, b] + db)
        cells = pos.grid.cells_of(xy, clip=True)
        yaw = np.asarray(yaws, float) + np.asarray(offs)[k] + dk * step
        return [(float(best[q]), (int(cells[q, 0]), int(cells[q, 1])), float(xy[q, 0]), float(xy[q, 1]),
                 float(yaw[q])) if np.isfinite(best[q]) else None for q in range(n)]

    def _cells(self, hyps, coarse_cells, sep: float, *, coarse_scale: bool, unrefined=None):
        """Per-cell best refined hypothesis (with its headings) and the 10x10 cell scores.

        Cells without a refined hypothesis get their coarse score mapped onto the refined
        scale (``coarse_scale``: a least-squares line through the refined cells) or the
        given ``unrefined`` scores, kept below the lowest refined score either way.
        """
        by_cell: dict[tuple[int, int], list] = {}
        for hyp in hyps:
            by_cell.setdefault(hyp[1], []).append(hyp)
        entries = []
        cells = np.array(coarse_cells, float)
        refined = np.zeros(cells.shape, bool)
        for cell, hs in by_cell.items():
            hs.sort(key=lambda h: -h[0])
            best = hs[0]
            heads: list[tuple[float, float]] = []
            for h in hs:
                if all(abs(math.remainder(h[4] - y, 2 * math.pi)) >= sep for y, _ in heads):
                    heads.append((h[4], h[0]))
            entries.append((cell, best[0], best[2], best[3], best[4], heads))
            refined[cell] = True
        if entries:
            fine_s = np.array([e[1] for e in entries])
            if coarse_scale:
                coarse_s = np.array([coarse_cells[e[0]] for e in entries])
                finite = np.isfinite(coarse_s)
                if finite.sum() >= 2 and np.ptp(coarse_s[finite]) > 1e-9:
                    slope, icpt = np.polyfit(coarse_s[finite], fine_s[finite], 1)
                    slope = max(slope, 0.0)
                else:
                    slope, icpt = 0.0, float(fine_s.min())
                mapped = np.full(cells.shape, -np.inf)
                finite_cells = np.isfinite(cells)
                mapped[finite_cells] = slope * cells[finite_cells] + icpt
            else:
                mapped = unrefined
            mapped = np.minimum(mapped, fine_s.min() - 1e-6)
            cells = np.where(refined, -np.inf, mapped)
            for e in entries:
                cells[e[0]] = e[1]
        return cells, entries
