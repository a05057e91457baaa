"""Correlation aligner (the default): rotation sweep + masked multi-class NCC, coarse to fine.

Level 0 (default 2 m/px) sweeps the headings -- all of them, or a span around the
coarse stage's heading seeds -- and every ego position in the 3x3 block, by FFT.
The best distinct peaks are then refined at the finer levels (default 1 m/px,
then 0.5 m/px) in a small window of positions and headings around each, and the
final peak is interpolated to sub-pixel position and sub-degree heading by
parabolic fits.

* Search region: ego positions inside the 3x3 block around the candidate cell
  (clipped at the window edge, never rescaled); the map evidence is the window
  around the block (the query reaches ~71 m beyond its centre); outside the window
  the map is unknown and filled neutrally (see ``_search``).
* Seeds: with ``candidate.pose`` / ``candidate.headings`` level 0 sweeps only
  ``+-seed_span_deg`` around each seed heading, and the best level-0 peak within
  ``seed_radius_m`` of the candidate's position is always refined to the last
  level (coarse levels can prefer a mode that slides along a curved road and that
  only the finest level rejects); ``seed_flip`` also sweeps each seed's reverse heading.
  Without seeds all headings are swept. The coarse
  stage's pose is usually right when its cell is: that basin stays the answer unless
  another hypothesis (another basin of the block, the reversed heading, a mode further
  along the road) beats it at the last level by more than ``seed_margin`` (an unsure answer:
  see Corridor).
* Unknown query pixels do not count (masked NCC, :mod:`bevclassic.ncc`); the multi-class
  score is the joint NCC of the stacked, weighted classes. The marking classes weigh
  ``DEFAULT_CLASS_WEIGHTS`` (10x the areas: they place a query along a road), and at
  every level they count only within the reach the query saw markings at
  (``marking_reach``, ``level0_marking_reach``): a segmenter sees paint less far than road,
  so a mapped crossing beyond that reach is no evidence against a placement.
* Finer levels search +-8 m (1 m/px and 0.5 m/px) around each hypothesis with the map
  variance of the NCC computed at every placement: narrower windows, or the variance
  taken at the window centre only, lost queries whose level-0 peak had slid along a road
  (along a straight road 2 m/px and even 1 m/px are nearly flat; only dash ends and
  walkway gaps at 0.5 m/px tell). Hypotheses that converge to one basin are merged
  before the next level; the best two (and the seed's) reach the last level. Hypotheses
  that enter a level at the same heading a few metres apart (``shared_window_m``) are
  searched on one canvas covering their windows, each within its own window.
* Corridor: an unsure answer that matches well (level-0 confidence below ``corridor_below``,
  last-level score at least ``corridor_min_score``) is searched again at the last level along
  its road, +-``corridor_reach_m`` either way, at its heading and its reverse, on one canvas per
  direction; the reverse also on lines beside the road's (``corridor_turn_across_m``), as a query
  matched turned round lands on the road's far side. A basin there that beats both the answer's
  score and the answer's basin re-scored on that canvas by more than ``corridor_margin`` replaces it
  (as the block search refined it, when it did): for these answers the corridor margin stands in
  for ``seed_margin``. In a corridor the coarser levels lose the truth's basin to peaks slid along
  the road (level 0 ranks it low, or level 1 slides it and the last level's cut drops it); a clean
  query keeps the 0.5 m margin that tells them apart, a noisy one mostly does not (``eval/results/fine_notes.md``).
  The corridor's placement joins the last level's states and the alternatives; one at a heading
  level 0 never swept has level-0 score 0, so a reversed answer reports confidence 0.
* Cost (one core, ``eval/bench_fine.py``): about 20-40 ms per query seeded, a corridor search
  about 40-60 ms more where it runs (a minority of the queries; ``eval/results/speed_session19.md``);
  0.4 s for a full 360 deg sweep.
* ``Alignment.debug["alternatives"]``: the other distinct last-level hypotheses, best
  first, as (pose, last-level score, level-0 score), the answer excluded.

Confidence
----------
``confidence = clip((1 - second / best) / CONFIDENCE_SCALE, 0, 1)`` where ``best``
is the level-0 score of the answer and ``second`` the best level-0 score outside
its neighbourhood (farther than ``exclusion_m`` *or* more than ``exclusion_deg``
away in heading): a unique peak gives 1, a tie (repeated road pattern, heading
flip) gives 0. Answers with ``confidence >= CONFIDENCE_THRESHOLD`` are the ones to
trust (see ``eval/results/alignment.md`` for the measured precision).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .._checks import is_finite_number
from ..config import check_options, option
from ..errors import did_you_mean
from ..geometry import EgoFrame, MapFrame, Pose2D, wrap_angle
from ..grid import SearchGrid
from ..raster import CLASSES, MARKING_CLASSES, BEVRaster, MapRaster
from ..registry import register
from ..stages import Alignment, Candidate
from ..ncc import GroupedMapSpectrum, MapSpectrum, joint_ncc_centre_var
from ..retrieval._common import parabola, peak_offset
from ._search import (SearchRegion, class_canvas, common_classes, live_planes, query_at,
                      query_to_window_transform, rotate_masks, rotate_stacked_query, rotated_canvas_frame,
                      search_region, seed_headings, stacked_query, valid_radius_m)

__all__ = ["CorrelationAligner", "CONFIDENCE_THRESHOLD", "CONFIDENCE_SCALE", "Peak",
           "correlation_search", "last_level_peak_near", "last_level_along_road"]

#: answers at or above this confidence are the trustworthy ones
CONFIDENCE_THRESHOLD = 0.3
#: relative margin ``1 - second / best`` that maps to confidence 1
CONFIDENCE_SCALE = 0.3
#: the marking reach extends this far beyond the farthest marking pixel the query saw
MARKING_REACH_MARGIN_M = 2.0
#: the sparse marking classes weigh this much more than the areas in the joint NCC: their few
#: pixels (stop lines, crossings, dash ends) are what places a query along a road, and with
#: weight 1 drivable_area's large overlap drowns them (eval/results/fine_notes.md)
DEFAULT_CLASS_WEIGHTS = {"ped_crossing": 10.0, "stop_line": 10.0, "divider": 10.0}


@dataclass(frozen=True)
class Peak:
    """One pose hypothesis of the search: world pose and its NCC score."""

    pose: Pose2D
    score: float


@dataclass
class _Level:
    """A query prepared at one resolution: layers, validity and rotated canvas frame."""

    resolution: float
    layers: np.ndarray
    valid: np.ndarray
    qframe: EgoFrame
    canvas: MapFrame
    blur_m: float = 0.0
    #: (class indices, disc on the rotated canvas) of the marking classes when they count only
    #: within the reach the query saw markings at (``marking_reach="seen"``); None: the valid mask
    marking: tuple[np.ndarray, np.ndarray] | None = None
    #: the layers weighted by the validity, then the validity (``_search.stacked_query``): what each
    #: heading's rotation warps, built once per query and level
    stack: np.ndarray | None = None
    #: the stack's planes that are not zero everywhere (``_search.live_planes``), found once too
    live: tuple[int, ...] | None = None

    @property
    def half_m(self) -> float:
        return (self.canvas.bounds[2] - self.canvas.bounds[0]) / 2


def _blur(stack: np.ndarray, sigma_px: float) -> np.ndarray:
    import cv2

    if sigma_px <= 0:
        return stack
    return np.stack([cv2.GaussianBlur(s, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
                     for s in stack])


def marking_reach_m(query: BEVRaster, classes, margin_m: float = MARKING_REACH_MARGIN_M) -> float:
    """Distance from the ego of the farthest observed marking pixel, plus ``margin_m`` (0: none seen)."""
    idx = [query.classes.index(c) for c in classes if c in MARKING_CLASSES]
    if not idx:
        return 0.0
    seen = (query.layers[idx] >= 0.5).any(axis=0) & (query.valid > 0)
    if not seen.any():
        return 0.0
    rows, cols = np.nonzero(seen)
    ego = query.frame.to_ego(np.stack([cols + 0.5, rows + 0.5], -1).astype(float))
    return float(np.hypot(ego[:, 0], ego[:, 1]).max()) + margin_m


def _prepare_level(query: BEVRaster, classes, resolution: float, weights: np.ndarray,
                   blur_m: float, mark_reach_m: float | None = None) -> _Level:
    layers, valid, qframe = query_at(query, classes, resolution)
    if blur_m > 0:
        # normalised convolution: unknown pixels do not leak into the known ones
        num = _blur(np.concatenate([layers * valid[None], valid[None]]), blur_m / resolution)
        layers = np.where(valid[None] > 0, num[:-1] / np.maximum(num[-1:], 1e-6), 0.0)
    layers = layers * weights[:, None, None]
    radius = valid_radius_m(valid > 0.5, qframe)
    canvas = rotated_canvas_frame(qframe, radius)
    marking = None
    mark_idx = np.array([i for i, c in enumerate(classes) if c in MARKING_CLASSES], int)
    if mark_reach_m is not None and 0 < len(mark_idx) < len(classes):
        d = canvas.shape[0]
        uv = (np.arange(d) + 0.5 - d / 2) * resolution
        disc = (np.hypot(uv[None, :], uv[:, None]) <= mark_reach_m).astype(np.float32)
        marking = (mark_idx, disc)
    layers = layers.astype(np.float32)
    stack = stacked_query(layers, valid)
    return _Level(resolution, layers, valid, qframe, canvas, blur_m, marking, stack, live_planes(stack))


def _templates(level: _Level, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return rotate_stacked_query(level.stack, level.qframe, yaws, level.canvas, level.live)


def _surfaces(level: _Level, yaws: np.ndarray, spec: MapSpectrum, batch: int,
              centre: tuple[int, int] | None = None, var: np.ndarray | None = None) -> np.ndarray:
    """NCC surfaces for each heading; with ``centre`` the map variance is taken there,
    with ``var`` (the spectrum's ``variance`` surface) that one is used for every heading;
    otherwise each heading gets its own exact variance."""
    out = []
    for s in range(0, len(yaws), batch):
        t, m = _templates(level, yaws[s:s + batch])
        if var is not None:  # one variance surface (a MapSpectrum or a GroupedMapSpectrum)
            out.append(spec.ncc(t, m, var))
        elif centre is not None:
            out.append(joint_ncc_centre_var(spec, t, m, centre))
        else:  # level 0 sweeps headings tens of degrees apart: the variance of each under its own mask
            out.append(spec.ncc_each(t, m))
    return np.concatenate(out)


def _ego_world(canvas_frame: MapFrame, level: _Level, rows, cols) -> np.ndarray:
    """World xy of the ego when the rotated query's top-left sits at canvas (row, col)."""
    d = level.canvas.shape[0]
    uv = np.stack([np.asarray(cols, float) + d / 2, np.asarray(rows, float) + d / 2], -1)
    return canvas_frame.to_world(uv)


def _search_canvas(window: MapRaster, classes, weights, level: _Level, center_bounds, grouped: bool = False):
    """Map canvas on which every ego position inside ``center_bounds`` is a valid placement
    (``grouped``: split by the level's marking reach, when it has one)."""
    h = level.half_m
    b = (center_bounds[0] - h, center_bounds[1] - h, center_bounds[2] + h, center_bounds[3] + h)
    layers, _known, frame = class_canvas(window, classes, b, level.resolution)
    layers = _blur(layers, level.blur_m / level.resolution) * weights[:, None, None]
    if grouped and level.marking is not None:
        return GroupedMapSpectrum(layers, level.canvas.shape, level.marking), frame
    return MapSpectrum(layers, level.canvas.shape), frame


def _circ_diff_deg(a, b):
    return np.abs((np.asarray(a) - b + 180.0) % 360.0 - 180.0)


def _pick_peaks(vol: np.ndarray, yaws_deg: np.ndarray, xy: np.ndarray, n: int,
                exclusion_m: float, exclusion_deg: float) -> list[tuple[int, int, int, float]]:
    """Greedy non-maximum suppression over (heading, row, col): at most ``n`` picks."""
    vol = vol.copy()
    picks = []
    for _ in range(n):
        idx = int(np.argmax(vol))
        k, r, c = np.unravel_index(idx, vol.shape)
        val = float(vol[k, r, c])
        if not np.isfinite(val):
            break
        picks.append((int(k), int(r), int(c), val))
        near_h = _circ_diff_deg(yaws_deg, yaws_deg[k]) < exclusion_deg
        near_p = np.hypot(xy[..., 0] - xy[r, c, 0], xy[..., 1] - xy[r, c, 1]) < exclusion_m
        sub = vol[near_h]
        sub[:, near_p] = -np.inf
        vol[near_h] = sub
    return picks


def _prepare_levels(query: BEVRaster, window: MapRaster, cfg: "CorrelationAligner.Config"):
    """(classes, per-class amplitude weights, one prepared query per level)."""
    classes = common_classes(query, window)
    weights = np.array([float(cfg.class_weights.get(c, 1.0)) for c in classes], np.float32)
    weights = np.sqrt(np.maximum(weights, 0.0))
    blurs = cfg.blur_m or (0.0,) * len(cfg.resolutions)
    reach = marking_reach_m(query, classes) if cfg.marking_reach == "seen" else None
    levels = [_prepare_level(query, classes, r, weights, b,
                             reach if li > 0 or cfg.level0_marking_reach else None)
              for li, (r, b) in enumerate(zip(cfg.resolutions, blurs))]
    return classes, weights, levels


def _variance_mode(cfg: "CorrelationAligner.Config", li: int) -> str:
    """How level ``li`` (>= 1) takes the map variance (see ``Config.refine_variance``)."""
    last = li == len(cfg.resolutions) - 1
    if cfg.refine_variance == "centre" or (cfg.refine_variance == "last" and last):
        return "centre"
    return "shared" if cfg.refine_variance == "shared" else "exact"


def _last_level_from(window, classes, weights, levels: list, region: SearchRegion, starts, radius_m: float,
                     cfg: "CorrelationAligner.Config") -> list[list]:
    """The last level's local search (+-``radius_m``) from the points of each ``(yaw_deg, xys)`` of
    ``starts`` inside the region: one canvas per heading (per point with the centre variance, which
    belongs to one window), one list of states per start. The body of the corridor search and of
    the diagnoses."""
    li = len(levels) - 1
    steps = cfg.heading_steps_deg
    variance = _variance_mode(cfg, li)
    out = []
    for yaw_deg, xys in starts:
        xys = [xy for xy in np.asarray(xys, float).reshape(-1, 2) if region.contains(xy[None])[0]]
        groups = [[xy] for xy in xys] if variance == "centre" else ([xys] if xys else [])
        out.append([st for g in groups for st in _refine_shared(window, classes, weights, levels[li], region, yaw_deg,
                                                               g, float(steps[li]), float(steps[li - 1]), radius_m,
                                                               cfg, variance)])
    return out


def _last_level(query: BEVRaster, window: MapRaster, grid: SearchGrid, candidate: Candidate,
                cfg: "CorrelationAligner.Config", starts, radius_m: float) -> list[list]:
    """:func:`_last_level_from` on the candidate's block, the levels prepared here (the diagnoses)."""
    if len(cfg.resolutions) < 2:
        raise ValueError("the aligner has one level only: no local last-level search")
    classes, weights, levels = _prepare_levels(query, window, cfg)
    return _last_level_from(window, classes, weights, levels, search_region(window, grid, candidate), starts,
                            radius_m, cfg)


def last_level_peak_near(query: BEVRaster, window: MapRaster, grid: SearchGrid, candidate: Candidate,
                         pose: Pose2D, cfg: "CorrelationAligner.Config", radius_m: float = 1.5) -> Peak:
    """The last level's best placement within ``radius_m`` (and a step or two of heading) of
    ``pose``, with the score the search gives its states. A diagnosis: refined from the true
    pose, it tells a search loss (the truth's basin scores higher than the answer, the search
    did not reach it) from a score loss (the answer scores higher)."""
    (states,) = _last_level(query, window, grid, candidate, cfg, [(math.degrees(pose.yaw), [pose.xy])], radius_m)
    if not states:
        raise ValueError(f"pose ({pose.x:.1f}, {pose.y:.1f}) lies outside the candidate's search region")
    return Peak(_state_pose(states[0]), states[0][2])


def last_level_along_road(query: BEVRaster, window: MapRaster, grid: SearchGrid, candidate: Candidate,
                          pose: Pose2D, cfg: "CorrelationAligner.Config", reach_m: float = 40.0,
                          step_m: float = 3.0, radius_m: float = 2.0,
                          turn_across_m: float = 0.0) -> list[Peak]:
    """The last level's best placement near each point of the line through ``pose`` along its
    heading, ``-reach_m`` to ``+reach_m`` every ``step_m`` (each point +-``radius_m``), at the
    pose's heading and at its reverse (the reverse also on the lines beside it out to
    ``turn_across_m``, as the aligner's corridor with ``corridor_turn_across_m``); best first. A
    diagnosis of corridors: where a road looks alike further along (or turned round), the coarser
    levels rank the truth's basin below slid peaks, and this search of the whole corridor at the
    finest level tells whether the score would still prefer it. One map canvas per direction."""
    if not (reach_m >= 0 and step_m > 0 and radius_m > 0) or 2.0 * radius_m < step_m:
        raise ValueError(f"reach_m >= 0, step_m > 0 and radius_m >= step_m / 2 (the points' windows must "
                         f"cover the line), got {reach_m}, {step_m}, {radius_m}")
    if len(cfg.resolutions) < 2:
        raise ValueError("the aligner has one level only: no local last-level search")
    classes, weights, levels = _prepare_levels(query, window, cfg)
    states = _corridor_states(window, classes, weights, levels, search_region(window, grid, candidate), pose,
                              math.degrees(pose.yaw), reach_m, step_m, radius_m, cfg, turn_across_m)
    return sorted((Peak(_state_pose(st), st[2]) for st in states), key=lambda p: -p.score)


def correlation_search(query: BEVRaster, window: MapRaster, region: SearchRegion, seeds: list[float],
                       cfg: "CorrelationAligner.Config", seed_pose: Pose2D | None = None) -> tuple[Peak | None, float, float, dict]:
    """Run the coarse-to-fine search; returns (best peak, level-0 best, level-0 second, debug)."""
    classes, weights, levels = _prepare_levels(query, window, cfg)
    steps = [float(s) for s in cfg.heading_steps_deg]

    # -- level 0: all positions of the block, seeded or full heading sweep -----------------
    t_level = time.process_time()
    lv0 = levels[0]
    if seeds:
        if cfg.seed_flip:
            seeds = list(seeds) + [s + math.pi for s in seeds]
        offs = np.arange(-cfg.seed_span_deg, cfg.seed_span_deg + 1e-9, steps[0])
        yaws = np.unique(np.round(np.concatenate([math.degrees(s) + offs for s in seeds]) % 360.0, 6))
    else:
        yaws = np.arange(0.0, 360.0 - 1e-9, steps[0])
    spec0, frame0 = _search_canvas(window, classes, weights, lv0, region.block,
                                   grouped=cfg.level0_marking_reach)
    vol = _surfaces(lv0, np.radians(yaws), spec0, cfg.batch)
    oh, ow = vol.shape[1:]
    rr, cc = np.meshgrid(np.arange(oh), np.arange(ow), indexing="ij")
    xy0 = _ego_world(frame0, lv0, rr, cc)
    vol[:, ~region.contains(xy0)] = -np.inf
    picks = _pick_peaks(vol, yaws, xy0, cfg.hypotheses, cfg.hypothesis_spacing_m,
                        cfg.hypothesis_spacing_deg)
    debug = {"level0_best_surface": np.max(vol, axis=0), "level0_yaws_deg": yaws}
    if not picks:
        return None, 0.0, 0.0, debug
    # states: (yaw_deg, xy, score at the current level, level-0 score, is the seed's)
    states = [(float(yaws[k]), xy0[r, c], s0, s0, False) for k, r, c, s0 in picks]
    if seed_pose is not None and cfg.seed_radius_m > 0:
        # the coarse pose's own basin always reaches the last level: coarse levels can
        # prefer a sliding mode along a curved road that only the finest level rejects
        near = np.hypot(xy0[..., 0] - seed_pose.x, xy0[..., 1] - seed_pose.y) <= cfg.seed_radius_m
        masked = np.where(near[None], vol, -np.inf)
        k, r, c = np.unravel_index(int(np.argmax(masked)), vol.shape)
        if np.isfinite(masked[k, r, c]):  # some placement near the seed lies in the block
            dup = [i for i, st in enumerate(states)
                   if np.hypot(*(st[1] - xy0[r, c])) < cfg.hypothesis_spacing_m
                   and _circ_diff_deg(st[0], yaws[k]) < cfg.hypothesis_spacing_deg]
            if dup:
                st = states[dup[0]]
                states[dup[0]] = st[:4] + (True,)
            else:
                states.append((float(yaws[k]), xy0[r, c], float(vol[k, r, c]),
                               float(vol[k, r, c]), True))
    debug["level0_states"] = _recorded(states)
    debug["level_process_s"] = [time.process_time() - t_level]

    # -- finer levels: local search around each hypothesis ----------------------------------
    # every hypothesis goes through the intermediate levels; the best few (and the seed's)
    # through the last
    for li in range(1, len(levels)):
        states = _merge_states(states, 0.25 * cfg.refine_radius_m[li - 1], 2.0 * steps[li - 1])
        if li == len(levels) - 1:
            ranked = sorted(states, key=lambda st: -st[2])
            states = ranked[: cfg.final_hypotheses] + [st for st in ranked[cfg.final_hypotheses:]
                                                       if st[4]]
        local_var = _variance_mode(cfg, li)
        span = cfg.shared_window_m if local_var != "centre" else 0.0
        refined: list = [None] * len(states)
        for group in _same_heading_groups(states, span):
            res = _refine_shared(window, classes, weights, levels[li], region, states[group[0]][0],
                                 [states[i][1] for i in group], steps[li], steps[li - 1],
                                 cfg.refine_radius_m[li - 1], cfg, local_var)
            for i, r in zip(group, res):
                refined[i] = (*r, states[i][3], states[i][4])
        states = refined
        debug[f"level{li}_states"] = _recorded(states)
        debug["level_process_s"].append(time.process_time() - t_level - sum(debug["level_process_s"]))
    answer = _answer(states, cfg.seed_margin)
    second = _second_peak(vol, yaws, xy0, _state_pose(answer), cfg)
    if (cfg.corridor_reach_m > 0 and len(levels) > 1 and answer[2] >= cfg.corridor_min_score
            and correlation_confidence(answer[3], second) < cfg.corridor_below):
        t_corr = time.process_time()
        corridor = _corridor_states(window, classes, weights, levels, region, _state_pose(answer), answer[0],
                                    cfg.corridor_reach_m, CORRIDOR_STEP_M, CORRIDOR_RADIUS_M, cfg,
                                    cfg.corridor_turn_across_m)
        # the answer's own basin on the corridor's canvas: the comparison is made on one canvas
        # (a basin re-searched on another canvas moves by ~0.01), and against the answer's own
        # score too, so only a clearly better basin elsewhere on the road replaces it
        own = [st for st in corridor if _same_basin(st, answer)]
        rivals = [st for st in corridor if not _same_basin(st, answer)]
        debug["corridor"] = {"answer_score": answer[2], "replaced": False}
        if own:
            debug["corridor"]["own_score"] = max(st[2] for st in own)
        if rivals:
            found = max(rivals, key=lambda st: st[2])
            bar = max([answer[2]] + [st[2] for st in own])
            replaced = found[2] > bar + cfg.corridor_margin
            debug["corridor"].update(best_score=found[2], replaced=replaced)
            # that basin as the block search refined it, if it did (its own window and level-0
            # score), else the corridor's placement with the level-0 score near it
            known = [st for st in states if _same_basin(st, found)]
            if known and max(st[2] for st in known) >= found[2] - CORRIDOR_SAME_TOL:
                best = max(known, key=lambda st: st[2])
            else:
                best = (found[0], found[1], found[2],
                        _level0_near(vol, yaws, xy0, _state_pose(found), steps[0], lv0.resolution), False)
                states = states + [best]
                # the last level's states are what the evidence reads (p_2m): the corridor's
                # placement is one of them
                li = len(levels) - 1
                debug[f"level{li}_states"] = _recorded(states)
            if replaced:
                answer = best
                second = _second_peak(vol, yaws, xy0, _state_pose(answer), cfg)
        debug["corridor"]["process_s"] = time.process_time() - t_corr
    yaw_deg, xy, score, s0, _ = answer
    peak = Peak(_state_pose(answer), score)
    debug["alternatives"] = _alternatives(states, answer)
    return peak, max(s0, 1e-9), second, debug


def level_states(debug, level: int | None = None) -> list[tuple[Pose2D, float, bool]]:
    """The hypotheses a search recorded at one level of its ``debug`` (``level<i>_states``, as
    :func:`_recorded` writes them): (pose, score at that level, whether it is the coarse pose's basin), in
    the search's order; ``level`` None: the last level recorded. [] when ``debug`` holds none (another
    aligner). The one reader of those records (p_2m's evidence, the diagnoses)."""
    keys = {int(k[5:-7]): k for k in (debug or {}) if k.startswith("level") and k.endswith("_states")
            and k[5:-7].isdigit()}
    key = (keys[max(keys)] if keys else None) if level is None else keys.get(level)
    if key is None:
        return []
    return [(Pose2D(float(xy[0]), float(xy[1]), wrap_angle(math.radians(float(yaw_deg)))), float(score), bool(seed))
            for yaw_deg, xy, score, seed, *_ in debug[key]]


def _recorded(states: list) -> list:
    """A level's states as ``debug["level<i>_states"]`` records them (what the p_2m evidence and the
    diagnoses read): (yaw_deg, xy to the cm, score, is the seed's)."""
    return [(y, tuple(np.round(p, 2)), sc, sd) for y, p, sc, _, sd in states]


def _second_peak(vol: np.ndarray, yaws: np.ndarray, xy0: np.ndarray, ans: Pose2D, cfg) -> float:
    """The best level-0 score outside the neighbourhood of ``ans`` (the confidence's second peak)."""
    near_h = _circ_diff_deg(yaws, math.degrees(ans.yaw)) < cfg.exclusion_deg
    near_p = np.hypot(xy0[..., 0] - ans.x, xy0[..., 1] - ans.y) < cfg.exclusion_m
    outside = ~(near_h[:, None, None] & near_p[None])
    return float(np.max(vol[outside])) if np.any(outside & np.isfinite(vol)) else 0.0


def _level0_near(vol: np.ndarray, yaws: np.ndarray, xy0: np.ndarray, pose: Pose2D, step_deg: float,
                 res_m: float) -> float:
    """The best level-0 score within a pixel and a heading step of ``pose`` (0 where none is finite:
    a corridor placement whose heading level 0 never swept)."""
    near_h = _circ_diff_deg(yaws, math.degrees(pose.yaw)) <= step_deg
    near_p = np.hypot(xy0[..., 0] - pose.x, xy0[..., 1] - pose.y) <= res_m
    sub = vol[near_h][:, near_p]
    fin = sub[np.isfinite(sub)]
    return float(fin.max()) if fin.size else 0.0


#: the corridor search's points along the road, and each point's window (the window must
#: cover the gap between two points)
CORRIDOR_STEP_M, CORRIDOR_RADIUS_M = 3.0, 2.0
#: a basin the block search refined stands for the corridor's placement of it unless the corridor
#: scores it higher by more than this (two canvases score one basin ~0.01 apart)
CORRIDOR_SAME_TOL = 0.01


def _corridor_line(pose: Pose2D, reach_m: float, step_m: float) -> np.ndarray:
    """Points every ``step_m`` on the line through ``pose`` along its heading, within ``reach_m`` either
    way, ``pose`` itself among them."""
    along = np.array([math.cos(pose.yaw), math.sin(pose.yaw)])
    n = int(math.floor(reach_m / step_m + 1e-9))
    return np.array([pose.x, pose.y])[None] + (step_m * np.arange(-n, n + 1))[:, None] * along[None]


def _same_basin(st, other) -> bool:
    return bool(np.hypot(*(np.asarray(st[1]) - np.asarray(other[1]))) < _SAME_BASIN_M
                and _circ_diff_deg(st[0], other[0]) < _SAME_BASIN_DEG)


def _corridor_states(window, classes, weights, levels: list, region: SearchRegion, pose: Pose2D, yaw_deg: float,
                     reach_m: float, step_m: float, radius_m: float, cfg, turn_across_m: float = 0.0) -> list:
    """The last level's placements along the road through ``pose`` (:func:`_corridor_line`), at
    ``yaw_deg`` and its reverse, the reverse also on parallel lines ``2 * radius_m`` apart out to
    ``turn_across_m`` either way: one state (yaw, xy, score, level-0 score 0, not the seed's) per point
    inside the region with a finite score. Each point's window is a square on the map's axes, so on a
    road at an angle to them the windows leave small gaps between lines (up to ~0.5 m from the nearest
    window at 45 deg, ~11 % of a +-6 m band, review19); a truth there is reached only at a window's
    edge."""
    pts = _corridor_line(pose, reach_m, step_m)
    across = np.array([-math.sin(pose.yaw), math.cos(pose.yaw)])
    n = max(0, math.ceil((turn_across_m - radius_m) / (2.0 * radius_m) - 1e-9))
    turned = np.concatenate([pts + (2.0 * radius_m * k) * across[None] for k in range(-n, n + 1)])
    runs = _last_level_from(window, classes, weights, levels, region, [(yaw_deg, pts), (yaw_deg + 180.0, turned)],
                            radius_m, cfg)
    return [(y, xy, sc, 0.0, False) for states in runs for y, xy, sc in states if np.isfinite(sc)]


def _state_pose(st) -> Pose2D:
    return Pose2D(float(st[1][0]), float(st[1][1]), wrap_angle(math.radians(st[0])))


def _answer(states: list, seed_margin: float):
    """The last level's answer: the best state, except that the coarse pose's own basin
    (a seed-flagged state) is kept unless another beats it by more than ``seed_margin``."""
    best = max(states, key=lambda st: st[2])
    seeded = [st for st in states if st[4]]
    if seed_margin <= 0 or not seeded:
        return best
    own = max(seeded, key=lambda st: st[2])
    return best if best[2] > own[2] + seed_margin else own


#: last-level states closer than this to a kept one (position and heading) are the same basin
_SAME_BASIN_M, _SAME_BASIN_DEG = 1.0, 3.0


def _alternatives(states: list, answer) -> list[tuple[Pose2D, float, float]]:
    """The other distinct last-level states, best first: (pose, last-level score, level-0 score)."""
    kept = [answer]
    out = []
    for st in sorted(states, key=lambda st: -st[2]):
        if any(_same_basin(st, k) for k in kept):
            continue
        kept.append(st)
        out.append((_state_pose(st), float(st[2]), float(st[3])))
    return out


def _merge_states(states: list, radius_m: float, radius_deg: float) -> list:
    """Merge hypotheses that have converged to one basin (best score kept, seed flag or-ed).

    The next level searches ``4 * radius_m`` around each, so a merged neighbour's basin
    is still searched; refining both would repeat the same search.
    """
    out: list = []
    for st in sorted(states, key=lambda st: -st[2]):
        for j, kept in enumerate(out):
            if (np.hypot(*(np.asarray(st[1]) - kept[1])) <= radius_m
                    and _circ_diff_deg(st[0], kept[0]) <= radius_deg):
                out[j] = kept[:4] + (kept[4] or st[4],)
                break
        else:
            out.append(st)
    return out


def _same_heading_groups(states: list, span_m: float) -> list[list[int]]:
    """Indices of the states refined together: the same starting heading and all their positions
    within ``span_m`` in x and in y (greedy, in order; 0 = every state alone)."""
    groups: list[list[int]] = []
    for i, (yaw_deg, xy, *_rest) in enumerate(states):
        for g in groups if span_m > 0 else ():
            pts = np.array([states[j][1] for j in g] + [xy], float)
            if states[g[0]][0] == yaw_deg and np.all(pts.max(axis=0) - pts.min(axis=0) <= span_m):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def _refine(window, classes, weights, level: _Level, region: SearchRegion, yaw_deg: float, xy,
            step: float, prev_step: float, radius: float, cfg, variance: str):
    """Local search at one level; returns (yaw_deg, xy, score) of the interpolated peak."""
    return _refine_shared(window, classes, weights, level, region, yaw_deg, [xy], step, prev_step, radius,
                          cfg, variance)[0]


def _half_sweep(prev_step: float, step: float) -> float:
    """Headings a finer level searches either side of its start: the previous level's interpolated
    heading is good to about half its step. A float (inf when the ratio overflows), so that the
    config's bound can compare it before anything is allocated."""
    half = 0.5 * prev_step / step
    return float(max(1, math.ceil(half - 1e-9))) if half < 1e15 else math.inf


def _refine_shared(window, classes, weights, level: _Level, region: SearchRegion, yaw_deg: float, xys,
                   step: float, prev_step: float, radius: float, cfg, variance: str) -> list:
    """:func:`_refine` of hypotheses that start at one heading, on one canvas covering all their
    windows: the map spectrum, the shared variance and every heading's surface are computed once
    for all of them (hypotheses a few metres apart search nearly the same ground). Each one keeps
    its own window, heading sweep and peak; one (yaw, xy, score) per hypothesis. Two that climb to
    the same peak get the same score, so the merge before the next level keeps the first of them
    (states are in level-0 rank order: the one with the higher level-0 score, which the
    confidence then reads)."""
    n = int(_half_sweep(prev_step, step))
    pts = np.asarray(xys, float).reshape(-1, 2)
    center_b = (pts[:, 0].min() - radius, pts[:, 1].min() - radius,
                pts[:, 0].max() + radius, pts[:, 1].max() + radius)
    spec, frame = _search_canvas(window, classes, weights, level, center_b, grouped=variance == "shared")
    cache: dict[float, np.ndarray] = {}
    centre = var = None
    if variance == "centre":
        if len(pts) > 1:
            raise ValueError("the centre variance belongs to one window: refine one hypothesis at a time")
        oh, ow = spec.out_shape
        centre = (oh // 2, ow // 2)
    elif variance == "shared":
        # the headings swept here differ by a fraction of a degree: one variance surface
        var = spec.variance(rotate_masks(level.valid, level.qframe, np.radians([yaw_deg]), level.canvas)[0])
    oh, ow = spec.out_shape
    rr, cc = np.meshgrid(np.arange(oh), np.arange(ow), indexing="ij")
    pos = _ego_world(frame, level, rr, cc)
    outside = ~region.contains(pos)
    # the canvas is axis-aligned: x depends on the column only, y on the row only
    col_x, row_y = pos[0, :, 0], pos[:, 0, 1]
    out = []
    for xy in pts:
        center = yaw_deg
        # each hypothesis' window, plus a pixel of border for the sub-pixel fit, as a slice of the
        # canvas: on a canvas shared by many windows (a corridor) the rest is masked anyway
        rows = np.flatnonzero(np.abs(row_y - xy[1]) <= radius + 1e-6)
        cols = np.flatnonzero(np.abs(col_x - xy[0]) <= radius + 1e-6)
        if not len(rows) or not len(cols):
            out.append((float(center), np.asarray(xy, float), -np.inf))
            continue
        r0, r1 = max(0, rows[0] - 1), min(oh, rows[-1] + 2)
        c0, c1 = max(0, cols[0] - 1), min(ow, cols[-1] + 2)
        sub = pos[r0:r1, c0:c1]
        bad = outside[r0:r1, c0:c1] | (np.hypot(sub[..., 0] - xy[0], sub[..., 1] - xy[1]) > radius + 1e-6)
        for _attempt in range(2):
            yaws = np.round(center + step * np.arange(-n, n + 1), 6)
            todo = np.array([y for y in yaws if y not in cache])
            if len(todo):
                for y, s in zip(todo, _surfaces(level, np.radians(todo), spec, cfg.batch, centre, var)):
                    cache[float(y)] = s
            vol = np.stack([cache[float(y)][r0:r1, c0:c1] for y in yaws])
            vol = np.where(bad[None], -np.inf, vol)
            k, r, c = np.unravel_index(int(np.argmax(vol)), vol.shape)
            if 0 < k < len(yaws) - 1:
                break
            center = float(yaws[k])  # the peak is at the edge of the sweep: move the sweep
        per_yaw = vol.reshape(len(yaws), -1).max(axis=1)
        dk = 0.0
        if 0 < k < len(yaws) - 1:
            dk = parabola(per_yaw[k - 1], per_yaw[k], per_yaw[k + 1])
        surf = np.where(np.isfinite(vol[k]), vol[k], np.nanmin(np.where(np.isfinite(vol[k]), vol[k], np.inf)))
        dr, dc = peak_offset(surf, int(r), int(c))
        fr, fc = r0 + int(r) + dr, c0 + int(c) + dc
        out.append((float(yaws[k] + dk * step), _ego_world(frame, level, fr, fc), float(vol[k, r, c])))
    return out


#: most headings one level sweeps (0.1 deg over 360: ~0.3 GB on a 3 x 3 block of 50 m cells)
MAX_HEADINGS_PER_LEVEL = 3600
#: widest blur of a level, metres (1e6 ran past a minute per sample)
MAX_BLUR_M = 50.0


@register("aligner", "correlation")
class CorrelationAligner:
    """Rotation sweep + masked multi-class NCC, coarse to fine, sub-pixel and sub-degree."""

    @dataclass
    class Config:
        #: metres per pixel of each level, coarse to fine (level 0 searches the whole block)
        resolutions: tuple[float, ...] = (2.0, 1.0, 0.5)
        #: heading step of each level, degrees
        heading_steps_deg: tuple[float, ...] = (3.0, 1.0, 0.5)
        #: +- span swept around each heading seed at level 0 (when the candidate has seeds)
        seed_span_deg: float = option(9.0, ge=0.0, le=180.0)
        #: the best level-0 peak within this distance of the candidate's pose is refined to
        #: the last level whatever its rank (0 = no special treatment)
        seed_radius_m: float = 5.0
        #: that basin stays the answer unless another hypothesis beats it at the last level
        #: by more than this NCC (0 = the best last-level score wins; eval/results/fine_notes.md)
        seed_margin: float = option(0.03, ge=0.0, le=1.0)
        #: +- position window of each finer level around the previous estimate, metres
        #: (4 / 1.5 m lost along-road slides of 2-20 m whose true basin was a few metres
        #: away; the last level's FFT costs little more for a wider window)
        refine_radius_m: tuple[float, ...] = (8.0, 8.0)
        #: map variance of the finer levels' NCC: at every placement ("exact"); at every
        #: placement but under the mask of the sweep's central heading only ("shared": the
        #: swept headings differ by < 2 deg, half the FFTs of "exact"); or at the centre of the
        #: search window only ("centre": all finer levels, "last": the last level only; biased
        #: once the window is a few metres wide)
        refine_variance: Literal["exact", "shared", "centre", "last"] = "shared"
        #: hypotheses that enter a finer level at the same heading with positions within this span
        #: (metres, in x and in y) are searched on one map canvas covering all their windows: at
        #: level 1 most such pairs lie 4-5 m apart (the level-0 peak spacing), so two windows are
        #: mostly the same ground and a canvas for both costs little more than one for either
        #: (0 = each hypothesis on its own canvas)
        shared_window_m: float = 16.0
        #: Gaussian blur (sigma, metres) of query and map at each level; empty = none. At most the
        #: query's radius (MAX_BLUR_M): a wider blur erases it, and its kernel's cost grows without limit
        blur_m: tuple[float, ...] = option((), ge=0.0, le=MAX_BLUR_M)
        #: distinct level-0 peaks refined at the finer levels
        hypotheses: int = 3
        #: minimum distance between two of those hypotheses (position and heading)
        hypothesis_spacing_m: float = 4.0
        hypothesis_spacing_deg: float = 10.0
        #: of those, the best ones (at the previous level) refined at the last level
        final_hypotheses: int = 2
        #: a peak's neighbourhood for the second-peak ratio of the confidence
        exclusion_m: float = 6.0
        exclusion_deg: float = 20.0
        #: relative weight of each class in the joint NCC (classes not named weigh 1; a
        #: mapping given here replaces the default one)
        class_weights: dict = field(default_factory=lambda: dict(DEFAULT_CLASS_WEIGHTS))
        #: where the marking classes count: wherever the query is valid
        #: ("valid"), or only within the distance of the farthest marking the query saw
        #: ("seen"; segmenters see markings less far than areas; needs refine_variance "shared")
        marking_reach: Literal["valid", "seen"] = "seen"
        #: with "seen", level 0 too counts the markings only within that reach (each heading then
        #: needs the map variance of both class groups; False: level 0 under the plain mask)
        level0_marking_reach: bool = True
        #: decline queries with less observed area than this fraction
        min_valid_fraction: float = 0.05
        #: decline answers below this confidence (0 = return every answer, flagged by confidence)
        min_confidence: float = option(0.0, ge=0.0, le=1.0)
        #: also sweep +-seed_span_deg around each seed's reverse heading at level 0 (a coarse
        #: pose matched 180 deg turned has no seed near the truth); off by default, as measured
        #: in eval/results/fine.md
        seed_flip: bool = False
        #: an unsure, well-matching answer is searched again at the last level along its road,
        #: +-this many metres either way, at its heading and its reverse, every CORRIDOR_STEP_M (3 m;
        #: a shorter reach searches only the answer's own point, turned round; 0 = off; a one-level
        #: search has no finer level to do it at). Where a road looks alike further along, the
        #: coarser levels lose the truth's basin to slid peaks before the last level sees it
        corridor_reach_m: float = option(40.0, ge=0.0, le=200.0)
        #: ... only when the answer's level-0 confidence is below this
        corridor_below: float = option(0.15, ge=0.0, le=1.0)
        #: ... and its last-level score at least this (a noisy query's 0.5 m score no longer
        #: tells the truth from the slide: eval/results/fine_notes.md)
        corridor_min_score: float = option(0.75, ge=-1.0, le=1.0)
        #: a basin on the road replaces the answer when it scores more than this above both the
        #: answer's score and the answer's basin re-scored on the corridor's canvas (for these
        #: unsure answers it stands in for ``seed_margin``)
        corridor_margin: float = option(0.005, ge=0.0, le=1.0)
        #: ... and at its reverse heading on lines beside the road's too, covering this many metres
        #: across either way (0 = the road's line only): a query matched turned round lands on the
        #: road's far side, twice the vehicle's offset from the road's middle (4-6 m on the tuning
        #: seeds' flips), beyond the points' +-CORRIDOR_RADIUS_M
        corridor_turn_across_m: float = option(6.0, ge=0.0, le=20.0)
        #: ignore the candidate's heading seeds and sweep all headings
        ignore_seeds: bool = False
        #: headings correlated per FFT batch (memory vs overhead)
        batch: int = 12

        def __post_init__(self):
            n = len(self.resolutions)
            if n < 1:
                raise ValueError("resolutions must name at least one level")
            if len(self.heading_steps_deg) != n:
                raise ValueError(f"heading_steps_deg needs {n} values (one per level)")
            if len(self.refine_radius_m) != n - 1:
                raise ValueError(f"refine_radius_m needs {n - 1} values (one per finer level)")
            if self.blur_m and (len(self.blur_m) != n or any(b < 0 for b in self.blur_m)):
                raise ValueError(f"blur_m needs {n} values >= 0 (one per level) or none")
            if any(r <= 0 for r in self.resolutions) or any(s <= 0 for s in self.heading_steps_deg):
                raise ValueError("resolutions and heading steps must be positive")
            # each level holds a surface per heading it sweeps: unbounded, memory is (seed_span_deg=1e9
            # made a 6.7e8-value offset array, 17 GB peak, for the 120 headings of a 3 deg step; 180
            # sweeps every heading)
            check_options(self, "aligner[correlation]")  # the option() ranges also for Config(...) built directly
            steps = [float(s) for s in self.heading_steps_deg]
            sweeps = [360.0 / steps[0]] + [2 * _half_sweep(p, s) + 1 for p, s in zip(steps, steps[1:])]
            for li, n in enumerate(sweeps):
                if n > MAX_HEADINGS_PER_LEVEL:
                    raise ValueError(f"heading_steps_deg[{li}] = {steps[li]:g} sweeps "
                                     f"{f'{n:.0f}' if n < 1e15 else f'{n:.3g}'} headings at level {li}, "
                                     f"more than {MAX_HEADINGS_PER_LEVEL} (level 0 sweeps 360 / step, level i "
                                     f"+-half of level i-1's step)")
            if self.shared_window_m < 0:
                raise ValueError(f"shared_window_m must be >= 0, got {self.shared_window_m}")
            if self.marking_reach not in ("valid", "seen"):
                raise ValueError(f"marking_reach must be 'valid' or 'seen', got {self.marking_reach!r}")
            if self.marking_reach == "seen" and self.refine_variance != "shared":
                raise ValueError("marking_reach 'seen' needs refine_variance 'shared'")
            if self.hypotheses < 1 or self.final_hypotheses < 1 or self.batch < 1:
                raise ValueError("hypotheses, final_hypotheses and batch must be >= 1")
            for k, v in self.class_weights.items():
                if k not in CLASSES:  # a misspelt class would keep weight 1 without a word
                    raise ValueError(f"class_weights: unknown class {k!r}{did_you_mean(k, CLASSES)} (classes: "
                                     f"{', '.join(CLASSES)})")
                if not is_finite_number(v) or v < 0:  # check_options has checked the range, not the type
                    raise ValueError(f"class_weights[{k!r}] must be a number >= 0, got {v!r}")
            if not any(self.class_weights.get(c, 1.0) > 0 for c in CLASSES):
                # every sample would decline with "best correlation 0.000 <= 0: the query does not match"
                raise ValueError("class_weights: at least one class needs a positive weight (classes not named "
                                 "weigh 1)")

    def __init__(self, config: "CorrelationAligner.Config"):
        self.config = config

    def align(self, query: BEVRaster, window: MapRaster, grid: SearchGrid,
              candidate: Candidate) -> Alignment:
        cfg = self.config
        t0 = time.process_time()
        if not common_classes(query, window):
            return Alignment.failed(f"query classes {query.classes} share none with the map's "
                                    f"{window.classes}")
        frac = float(query.valid.mean())
        if frac < cfg.min_valid_fraction:
            return Alignment.failed(f"query has {frac:.1%} observed pixels "
                                    f"(< min_valid_fraction {cfg.min_valid_fraction:.1%})")
        region = search_region(window, grid, candidate)
        seeds = [] if cfg.ignore_seeds else seed_headings(candidate)
        seed_pose = None if cfg.ignore_seeds else candidate.pose
        peak, best0, second, debug = correlation_search(query, window, region, seeds, cfg, seed_pose)
        debug["process_time_s"] = time.process_time() - t0
        if peak is None:
            return Alignment.failed("no placement of the query inside the block", debug=debug)
        conf = correlation_confidence(best0, second)
        debug.update(level0_best=best0, level0_second=second, block=region.block, seeds=seeds)
        transform = query_to_window_transform(query, window, peak.pose)
        if peak.score <= 0.0:
            return Alignment.failed(f"best correlation {peak.score:.3f} <= 0: the query does not "
                                    "match the block", pose=peak.pose, confidence=0.0,
                                    transform=transform, debug=debug)
        if conf < cfg.min_confidence:
            return Alignment.failed(f"ambiguous: confidence {conf:.2f} < min_confidence "
                                    f"{cfg.min_confidence:.2f} (second peak {second:.3f} vs best "
                                    f"{best0:.3f})", pose=peak.pose, confidence=conf,
                                    transform=transform, debug=debug)
        return Alignment(peak.pose, True, "", conf, 0, transform, debug)


def correlation_confidence(best: float, second: float) -> float:
    """Map the level-0 peak ratio to [0, 1] (see the module docstring)."""
    if best <= 1e-9:  # no level-0 evidence (a corridor answer at a heading level 0 never swept)
        return 0.0
    return float(np.clip((1.0 - max(second, 0.0) / best) / CONFIDENCE_SCALE, 0.0, 1.0))
