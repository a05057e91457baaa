"""The place search of a whole map: which (position, heading) pairs of a city the refine sees.

On a map of at least ``place_search_min_km2`` the pyramid retriever
(:class:`~bevclassic.retrieval.pyramid.PyramidRetriever`) does not correlate the query with every
position of the map but with the surroundings of a few of the map's places (:mod:`.places`).
:class:`PlaceSearch` holds one query's search:

1. the ``place_candidates`` places nearest the query's ring descriptor, one per
   ``place_separation_m`` block (:meth:`~.places.PlaceIndex.best`);
2. the 4 m matched filter over +-``place_search_m`` around each, at the best headings of its
   harmonics' phases (every heading with ``place_headings`` 0; :func:`~.places.local_matched_filter`);
3. the places in the order of their best 4 m score less ``place_prior_weight`` x their
   descriptor distance over the shortlist's median, and their heading-mode pairs in that order
   until ``place_rescore_pairs`` pairs (with ``place_rescore_pairs`` 0 every pair of the best
   ``max_pairs`` places goes to the refine as it is);
4. those pairs scored again by the retriever's 2 m masked NCC (its rescore): at 4 m a city's
   look-alikes outrank the truth far more often;
5. on demand (:meth:`PlaceSearch.deeper`, the retriever's second pass for an unsure answer) the
   next pairs of that order merged with those of a deeper shortlist's places, rescored likewise.

Its :attr:`PlaceSearch.trace` records what the query met; :func:`place_search_verdict` reads it
to say where a truth was lost (``bevclassic localize`` draws it, ``eval/place_pairs_probe.py``
counts it).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable, Iterator, NamedTuple

import numpy as np

from . import _common as C
from . import places as P

if TYPE_CHECKING:
    from .pyramid import PyramidRetriever
    from .pyramid_index import PyramidIndex

__all__ = ["PlaceSearch", "PLACE_STAGES", "place_search_verdict"]

#: where a whole-map place search can lose the truth, in the order the search meets them
PLACE_STAGES = ("found", "shortlist", "4 m offset", "not sent", "pair", "pair rank", "refine/re-rank")

#: places whose heading modes are found in one batch (only the batches a pass reaches)
_MODE_BATCH = 32


#: a candidate (score, coarse row, column, yaw); after the 2 m rescore the row and column are
#: fractional (the rescored pose)
Pair = tuple[float, float, float, float]


class _Filtered(NamedTuple):
    """The 4 m matched filter around some places: ``headings`` (P, m) the heading indices tested
    (None: all), ``rows`` / ``cols`` (P,) each place's coarse position (clipped so that its
    offsets lie on the canvas), ``scores`` (P, m, span, span), ``best`` (P, span^2) the best
    heading's score at each offset."""

    headings: np.ndarray | None
    rows: np.ndarray
    cols: np.ndarray
    scores: np.ndarray
    best: np.ndarray


class PlaceSearch:
    """One query's place search on a map's :class:`~bevclassic.retrieval.pyramid.PyramidIndex`:
    constructing it runs the first pass (steps 1-4), :meth:`deeper` the second (step 5).

    ``config`` is the retriever's config, ``pc`` the index's coarse positions, ``descriptor`` the
    query's (:func:`~.places.query_descriptor`, with rings), ``templates`` its matched-filter
    templates at the headings ``yaws`` (every coarse heading; (R, K, S, S)), ``rescore(pairs,
    limit=None)`` the retriever's 2 m rescore of the best ``limit`` (default
    ``place_rescore_pairs``) pairs by 4 m score, used when ``place_rescore_pairs`` > 0 (else the
    4 m pairs go to the refine as they are).

    After construction: ``pairs`` the pairs that compete for the refine, ``coarse_cells`` the
    grid's cell scores (each cell's best 4 m place score), ``surface`` the coarse positions' 4 m
    scores at the places' offsets (the unrescored pairs' sub-pixel start; None with the rescore,
    whose pairs start from their 2 m pose).
    """

    def __init__(self, config: "PyramidRetriever.Config", index: "PyramidIndex", pc: C.Positions,
                 descriptor: P.QueryDescriptor, templates: np.ndarray, yaws: np.ndarray,
                 rescore: Callable[..., list[Pair]]):
        cfg = self.config = config
        self.index, self.pc, self.descriptor, self.templates, self.yaws = index, pc, descriptor, templates, yaws
        #: whether the first pass's pairs are rescored at 2 m (and a second pass can deepen them)
        self.rescored = cfg.place_rescore_pairs > 0
        self._rescore = rescore
        self.mode_separation = math.radians(cfg.heading_separation_deg)
        #: the 4 m filter's offsets either side of a place, in coarse pixels
        self.half_span = min(int(math.ceil(cfg.place_search_m / cfg.coarse_resolution)), (min(pc.shape) - 1) // 2)
        self.span = 2 * self.half_span + 1
        self.surface = None if self.rescored else np.full(pc.shape, -np.inf, np.float32)
        self.shortlist, dist = index.places.best(descriptor, cfg.place_candidates, cfg.place_separation_m,
                                                 phase_weight=cfg.place_phase_weight, pool=cfg.place_phase_pool,
                                                 with_distances=True)
        self.shortlist_filter = self._filtered(self.shortlist)
        self.coarse_cells = self._cell_scores(self.shortlist_filter)
        # (squared distances a hair below 0 are float32 cancellation; a median of 0, half the
        # shortlist matching the query exactly, e.g. an empty query on an empty map, ranks nothing)
        dist = np.maximum(dist, 0.0) if len(dist) else dist
        self.median = float(np.median(dist)) if len(dist) else 0.0
        #: each shortlisted place's ranking key, and the places in that order
        self.rank = self._ranked(self.shortlist_filter.best, dist)
        self.order = np.argsort(-self.rank, kind="stable")
        # only the best max_pairs (or place_rescore_pairs) pairs are kept: they come from at most
        # as many places that rank best (coarse score and, with place_prior_weight, descriptor distance)
        wanted = cfg.place_rescore_pairs or cfg.max_pairs
        pairs, self.places_sent = self._mode_pairs(self.shortlist_filter, self.order[:wanted],
                                                   wanted if self.rescored else math.inf)
        #: the first pass's pairs by 4 m score (the rescore took the best place_rescore_pairs)
        self.by_coarse = sorted(pairs, key=lambda p: -p[0])
        f, t = self.shortlist_filter, self.half_span
        at = f.best.argmax(1)
        #: what the search met, for :func:`place_search_verdict` (``debug["place_search"]``):
        #: ``shortlist_xy`` / ``distance`` the shortlisted places' world xy and descriptor distances
        #: (descriptor order), ``coarse_score`` / ``best_xy`` each place's best 4 m score and the world
        #: xy of that offset, ``rank_score`` the score less the prior that orders them,
        #: ``places_sent`` how many places of that order offered their heading-mode pairs (with the
        #: rescore, its best ``place_rescore_pairs`` by 4 m score are rescored: a place near the cut
        #: may offer pairs that are not), ``pairs`` the pairs that compete for the refine's
        #: ``max_pairs`` as (score, x, y, yaw): 2 m scores with the rescore (``rescore`` True), 4 m
        #: ones without; :meth:`deeper` adds ``second_pairs`` and, when it reaches a deeper
        #: shortlist, ``second_shortlist_xy`` (its places in blocks the first lacks)
        self.trace: dict = {"shortlist_xy": index.places.xy[self.shortlist], "distance": dist,
                            "coarse_score": f.best.max(1),
                            "best_xy": pc.world(f.rows - t + at // self.span,
                                                f.cols - t + at % self.span).astype(np.float32),
                            "rank_score": self.rank, "places_sent": int(self.places_sent),
                            "rescore": self.rescored, "max_pairs": cfg.max_pairs}
        self.pairs = self._rescore(self.by_coarse) if self.rescored else pairs
        self.trace["pairs"] = _world_pairs(pc, self.pairs)

    def deeper(self, n: int) -> list[Pair]:
        """Step 5: the next ``n`` pairs of the places' order (the first pass's pairs past its rescore
        budget first; with ``place_second_candidates`` the places of the deeper shortlist ranked
        among the rest of the first), rescored, and recorded in the trace as ``second_pairs``; []
        when ``n`` is 0 or none are left."""
        if not self.rescored:
            raise ValueError("a second pass deepens the rescored pairs: place_rescore_pairs must be > 0")
        extra = self._deeper(n) if n > 0 else []
        self.trace["second_pairs"] = _world_pairs(self.pc, extra)
        return extra

    def _deeper(self, n: int) -> list[Pair]:
        cfg = self.config
        more = self.by_coarse[cfg.place_rescore_pairs:]
        need = n - len(more)
        if need <= 0:
            return self._rescore(more, limit=n)
        sent = self.places_sent
        parts = [(self.shortlist_filter, self.order[sent:sent + need], self.rank)]
        if cfg.place_second_candidates > cfg.place_candidates:
            places = self.index.places
            pool = int(math.ceil(cfg.place_phase_pool * cfg.place_second_candidates / cfg.place_candidates))
            deep, d2 = places.best(self.descriptor, cfg.place_second_candidates, cfg.place_separation_m,
                                   phase_weight=cfg.place_phase_weight, pool=pool, with_distances=True)
            # one place per block: a block the first shortlist holds is not searched again (with
            # its larger phase pool the deeper shortlist may name another place of it)
            blocks = places.blocks(cfg.place_separation_m)
            new = ~np.isin(blocks[deep], blocks[self.shortlist])
            deep, d2 = deep[new], np.maximum(d2[new], 0.0)
            self.trace["second_shortlist_xy"] = places.xy[deep]  # descriptor order, the first's blocks out
            if len(deep):
                part = self._filtered(deep)
                r2 = self._ranked(part.best, d2)
                parts.append((part, np.argsort(-r2, kind="stable")[:need], r2))
        more += self._merged_pairs(parts, need)
        return self._rescore(more, limit=n)

    def _filtered(self, places: np.ndarray) -> _Filtered:
        """The 4 m matched filter around ``places`` (place indices) at their headings (every
        heading with ``place_headings`` 0)."""
        cfg, t, pc = self.config, self.half_span, self.pc
        hd = None
        if cfg.place_headings > 0:
            profiles = self.index.places.heading_profiles(self.descriptor, places, self.yaws)
            hd = P.heading_indices(profiles, cfg.place_headings, cfg.place_heading_spread)
        ci, cj = np.array(pc.indices_of(self.index.places.xy[places]), int).reshape(-1, 2).T
        ci, cj = np.clip(ci, t, pc.shape[0] - 1 - t), np.clip(cj, t, pc.shape[1] - 1 - t)
        # the template centred on position (i, j) has its top-left corner on canvas pixel (i, j)
        vol = P.local_matched_filter(self.templates, self.index.coarse, list(zip(ci - t, cj - t)), self.span, hd,
                                     run=1 if hd is None else 2 * cfg.place_heading_spread + 1)
        return _Filtered(hd, ci, cj, vol, vol.max(1).reshape(len(ci), -1))

    def _cell_scores(self, f: _Filtered) -> np.ndarray:
        """The grid's cell scores from the places' 4 m scores (and ``surface``, when kept)."""
        pc, span = self.pc, self.span
        off = np.arange(span) - self.half_span
        rows = (f.rows[:, None, None] + off[None, :, None]).repeat(span, 2).reshape(len(f.rows), -1)
        cols = (f.cols[:, None, None] + off[None, None, :]).repeat(span, 1).reshape(len(f.rows), -1)
        if self.surface is not None:
            np.maximum.at(self.surface, (rows, cols), f.best)
        # the surface is -inf away from the places: each cell's maximum is that of the place scores
        # inside it, without pooling the whole map's surface; a place whose offsets all lie in one
        # cell (nearly all: cells are far larger than +-place_search_m) gives it its best score
        cells = np.full(pc.grid.shape, -np.inf)
        cr, cc = pc.cell_rows[rows], pc.cell_cols[cols]
        one = (cr == cr[:, :1]).all(1) & (cc == cc[:, :1]).all(1)
        np.maximum.at(cells, (cr[one, 0], cc[one, 0]), f.best[one].max(1))
        np.maximum.at(cells, (cr[~one], cc[~one]), f.best[~one])
        return cells

    def _ranked(self, best: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Each place's best 4 m score less the prior: ``place_prior_weight`` x its descriptor
        distance ``d`` over the first shortlist's median (the deeper shortlist's places on that
        same scale)."""
        r = best.max(1)
        if self.config.place_prior_weight > 0 and self.median > 0:
            # the distance over the query's own median: its scale varies by query (observed rings,
            # channels) while the coarse scores' spread does not
            r = r - self.config.place_prior_weight * d / self.median
        return r

    def _mode_rows(self, part: _Filtered, top: np.ndarray) -> Iterator[tuple[int, list[Pair]]]:
        """Each place of ``top`` (indices into ``part``), in order, with its heading-mode pairs,
        lazily: the modes are found for a batch of places at a time, and only for the batches a
        caller reaches (the first pass stops at its rescore budget, the second pass's merge after
        the pairs it takes; each place's modes are its own row's) -> (place, pairs)."""
        span, t, yaws = self.span, self.half_span, self.yaws
        for lo in range(0, len(top), _MODE_BATCH):
            block = top[lo:lo + _MODE_BATCH]
            a_b = np.divmod(part.best[block].argmax(1), span)
            profiles = part.scores[block, :, a_b[0], a_b[1]]
            if part.headings is not None:  # headings not tested cannot be modes
                full = np.full((len(block), len(yaws)), -np.inf, np.float32)
                full[np.arange(len(block))[:, None], part.headings[block]] = profiles
                profiles = full
            modes = C.heading_modes_rows(profiles, yaws, self.config.headings_per_peak,
                                         min_separation=self.mode_separation)
            for p, a, b, found in zip(block.tolist(), a_b[0].tolist(), a_b[1].tolist(), modes):
                yield p, [(s, int(part.rows[p]) - t + a, int(part.cols[p]) - t + b, yaw) for yaw, s in found
                          if np.isfinite(s)]

    def _mode_pairs(self, part: _Filtered, top: np.ndarray, wanted: float) -> tuple[list[Pair], int]:
        """The heading-mode pairs of the places ``top`` of ``part`` in their order, until
        ``wanted`` (inf: all of them) -> (pairs, places used)."""
        out, used = [], len(top)
        for n, (_, got) in enumerate(self._mode_rows(part, top)):
            out += got
            if len(out) >= wanted:
                used = n + 1
                break
        return out, used

    def _merged_pairs(self, parts: list[tuple[_Filtered, np.ndarray, np.ndarray]], need: int) -> list[Pair]:
        """The first ``need`` pairs of the places of ``parts`` ((part, places, their keys), each
        in order of non-increasing key) taken by their place's key, highest first, an earlier
        part's place first on ties: a stable sort of all their pairs by key, without the modes
        of the places past the ``need``-th pair."""
        rows = [self._mode_rows(part, top) for part, top, _ in parts]
        keys = [np.asarray(k, float)[top] for _, top, k in parts]
        at = [0] * len(parts)
        heads = [next(r, None) for r in rows]
        out = []
        while len(out) < need:
            live = [i for i, h in enumerate(heads) if h is not None]
            if not live:
                break
            # the highest key; on ties the earliest part (max returns the first of equal keys)
            i = max(live, key=lambda i: keys[i][at[i]])
            out += heads[i][1]
            at[i] += 1
            heads[i] = next(rows[i], None)
        return out[:need]


def _world_pairs(pc: C.Positions, pairs) -> list[tuple[float, float, float, float]]:
    """Pairs (score, position row, column, yaw) as (score, world x, world y, yaw)."""
    xy = pc.world([p[1] for p in pairs], [p[2] for p in pairs]).reshape(-1, 2)
    return [(float(p[0]), float(x), float(y), float(p[3])) for p, (x, y) in zip(pairs, xy)]


def place_search_verdict(trace: dict, truth, pose=None, *, near_m: float = 12.0, pair_m: float = 6.0,
                         pair_deg: float = 15.0, found_m: float = 2.0) -> dict:
    """Where a place search (its ``debug["place_search"]`` trace, :attr:`PlaceSearch.trace`) met
    the true pose ``truth``, and where it lost it when the answer ``pose`` (None: no answer) is
    more than ``found_m`` off.

    ``shortlist_rank``: the descriptor rank of the first shortlisted place within ``near_m`` of
    the truth; ``order_rank``: the rank, in the order the places offer their pairs (best 4 m score
    less the prior), of the first place whose best 4 m offset is within ``pair_m`` of it
    (``places_sent`` of them offered theirs); ``pair_rank``: the rank by score of the first pair
    within ``pair_m`` and ``pair_deg`` of it among those that competed for the refine (the first
    pass's and a second pass's; the best ``max_pairs`` are refined). None: no such place or pair.
    ``stage`` is the first of :data:`PLACE_STAGES` that failed, or "found":

    - a pair at the truth competed: "pair rank" (ranked past ``max_pairs``) or "refine/re-rank";
    - else "shortlist" (no place near the truth), "4 m offset" (one is, but no place's best 4 m
      offset is at the truth), "not sent" (that place ranked past ``places_sent``) or "pair" (it
      offered its pairs, but none reached the refine at the truth: the 2 m rescore moved it,
      its heading modes missed the truth's, or the rescore's budget cut it).

    A second pass's pairs (``second_pairs``) compete with the first's. When only its deeper
    shortlist (``second_shortlist_xy``) holds a place near the truth, ``second_shortlist_rank`` says
    where, and a truth lost after it is "not sent" (the deeper places' 4 m scores are not in the
    trace); "shortlist" means neither shortlist held it."""
    tx, ty, tyaw = float(truth.x), float(truth.y), float(truth.yaw)

    def first(mask) -> int | None:
        hit = np.flatnonzero(np.asarray(mask, bool))
        return int(hit[0]) if len(hit) else None

    sxy = np.asarray(trace["shortlist_xy"], float).reshape(-1, 2)
    shortlist = first(np.hypot(sxy[:, 0] - tx, sxy[:, 1] - ty) <= near_m)
    dxy = np.asarray(trace.get("second_shortlist_xy", np.zeros((0, 2))), float).reshape(-1, 2)
    deeper = first(np.hypot(dxy[:, 0] - tx, dxy[:, 1] - ty) <= near_m)
    order = np.argsort(-np.asarray(trace["rank_score"], float), kind="stable")
    bxy = np.asarray(trace["best_xy"], float).reshape(-1, 2)[order]
    by_order = first(np.hypot(bxy[:, 0] - tx, bxy[:, 1] - ty) <= pair_m)
    second = trace.get("second_pairs")
    pool = sorted(list(trace["pairs"]) + list(second or []), key=lambda p: -p[0])
    pair = first([math.hypot(x - tx, y - ty) <= pair_m
                  and abs(math.degrees(math.remainder(yaw - tyaw, 2 * math.pi))) <= pair_deg
                  for _, x, y, yaw in pool])
    error = None if pose is None else math.hypot(pose.x - tx, pose.y - ty)
    if error is not None and error <= found_m:
        stage = "found"
    elif pair is not None:
        stage = "pair rank" if pair >= trace["max_pairs"] else "refine/re-rank"
    elif shortlist is None:
        stage = "shortlist" if deeper is None else "not sent"
    elif by_order is None:
        stage = "4 m offset"
    elif by_order >= trace["places_sent"]:
        stage = "not sent"
    else:
        stage = "pair"
    return {"stage": stage, "error_m": error, "shortlist_rank": shortlist, "shortlisted": len(sxy),
            "second_shortlist_rank": deeper, "second_shortlisted": len(dxy),
            "order_rank": by_order, "places_sent": int(trace["places_sent"]), "pair_rank": pair,
            "pairs": len(pool), "rescore": bool(trace["rescore"]), "second_pass": second is not None,
            "max_pairs": int(trace["max_pairs"])}
