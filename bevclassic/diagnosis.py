"""Where a localization in a search window lost the true pose.

A field engineer who knows where the vehicle was (a survey point, an RTK fix, a dataset's
ground truth) wants to know which stage lost it, and whether a wider search would have found
it or the map and the query simply prefer the wrong place. :func:`window_search_verdict` reads
a :class:`~bevclassic.localizer.LocalizationResult` against that truth:

- ``found``: the pose written as ok is within 2 m;
- ``outside``: the truth is not in the search window (the prior was wrong, no search can help);
- ``declined``: no pose was written as ok, although the best pose found is within 2 m (the
  localizer's ``min_confidence`` declined it), or no candidate reached the fine stage (a
  declined pose that is wrong is judged as the coarse or fine stage's loss);
- ``coarse``: the truth's cell is in no block the fine stage searched (the top cell's 3 x 3 block;
  with ``top_k`` > 1 each aligned candidate's): the retrieval ranked a look-alike higher, or never
  scored the truth's cell;
- ``fine``: the truth was in a searched block but the fine stage ended elsewhere, with one of
  :data:`FINE_LOSSES` as ``loss``.

With the query and the window (and the correlation aligner), a fine-stage loss is also told a
*search* loss (the truth's basin, refined at the last level, scores above the answer: the
search did not reach it) from a *score* loss (the answer scores higher: the query does not tell
the two apart, no search setting would keep the truth). The whole-map place search has its
own verdict (:func:`bevclassic.retrieval.place_search.place_search_verdict`).

``eval/bench_fine.py`` counts the same labels over datasets.
"""
from __future__ import annotations

import math

import numpy as np

from .geometry import Pose2D, angle_diff
from .grid import SearchGrid
from .metrics import WITHIN_M

__all__ = ["FINE_LOSSES", "FOUND_M", "STAGES", "pose_errors", "seeds_hold", "searched", "fine_loss", "truth_probe",
           "window_search_verdict", "brief", "tally"]

#: a pose within this distance of the truth is found (the issue's R@2 m, p_2m's event)
FOUND_M = WITHIN_M
#: a hypothesis is "the truth's basin" within this distance and heading of the truth: the
#: finer levels refine +-8 m around it, so a level-0 peak this close can still reach the truth
BASIN_M, BASIN_DEG = 4.0, 10.0
#: why a fine stage whose block held the truth ended more than FOUND_M off, in search order:
#: ``reselect`` one aligned block's pose within FOUND_M lost the pick to another block's (a lower-ranked
#: cell replaced the top cell's right answer, or the top cell's was kept over the truth's); ``failed`` the
#: top cell's alignment found no pose (or refused the one it found, for an aligner without level
#: states); ``seed_heading`` no heading the top candidate seeded the search with is near the true
#: one; ``level0`` the truth's basin was not among the coarsest level's hypotheses; ``pruned`` it
#: was, but no last-level state came within FOUND_M (dropped or slid at the finer levels);
#: ``final_pick`` a last-level state within FOUND_M existed, another won (for an aligner without
#: level states: its pose there is off)
FINE_LOSSES = ("reselect", "failed", "seed_heading", "level0", "pruned", "final_pick")
#: a verdict's ``stage``, in the order a report lists them
STAGES = ("found", "outside", "declined", "coarse", "fine")


def pose_errors(pose: Pose2D, truth: Pose2D) -> dict:
    """Distance, its parts along and across the true heading (metres), heading error (degrees)
    and whether the heading is turned round (more than 150 degrees off)."""
    ((along, across),) = truth.inverse().transform(np.array([pose.xy], float))
    dyaw = math.degrees(abs(angle_diff(pose.yaw, truth.yaw)))
    return {"err": float(math.hypot(along, across)), "along": float(along), "across": float(across),
            "yaw_err": float(dyaw), "flipped": bool(dyaw > 150.0)}


def seed_search(aligner_config):
    """The correlation search's options that decide which headings a candidate seeds: the correlation
    aligner's own, or those of the correlation seed that ``ecc`` refines; None for an aligner that seeds no
    correlation search (the feature aligners)."""
    from .alignment.correlation import CorrelationAligner

    for cfg in (aligner_config, getattr(aligner_config, "correlation", None)):
        if isinstance(cfg, CorrelationAligner.Config):
            return cfg
    return None


def seeds_hold(candidate, truth: Pose2D, aligner_config) -> bool:
    """Whether a heading the candidate seeds the fine stage with (its pose's, its alternatives',
    their reverses with ``seed_flip``) lies within the aligner's swept span of the true heading."""
    cfg = seed_search(aligner_config)
    if cfg is None or cfg.ignore_seeds:
        return True
    seeds = ([candidate.pose.yaw] if candidate.pose is not None else []) + [y for y, _ in candidate.headings]
    if not seeds:  # no seed: every heading is swept
        return True
    if cfg.seed_flip:
        seeds += [s + math.pi for s in seeds]
    span = float(cfg.seed_span_deg) + 1.5  # + half the level-0 step
    return any(math.degrees(abs(angle_diff(s, truth.yaw))) <= span for s in seeds)


def searched(result, true_cell) -> object | None:
    """The aligned candidate whose 3 x 3 block (the fine stage's search) holds ``true_cell``: the chosen one if
    its block does, else the best-ranked such; None when no aligned block holds it."""
    holding = [a for a in result.aligned if SearchGrid.cells_within(tuple(a.candidate.cell), tuple(true_cell), 1)]
    chosen = None if result.chosen is None else result.aligned[result.chosen]
    if chosen is not None and any(a is chosen for a in holding):
        return chosen
    return min(holding, key=lambda a: a.rank) if holding else None


def fine_loss(result, truth: Pose2D, aligner_config=None, aligned=None) -> str:
    """The :data:`FINE_LOSSES` label of a result whose fine stage searched the truth's block (``aligned``, the
    candidate of that block; default: the top-ranked one) but whose pose is more than FOUND_M off. Reads the
    aligner's recorded level states; an aligner that records none gives ``final_pick`` when the block's pose
    exists."""
    r0 = aligned if aligned is not None else next((a for a in result.aligned if a.rank == 0), None)
    chosen = None if result.chosen is None else result.aligned[result.chosen]
    if r0 is None or r0.alignment.pose is None:
        return "failed"
    if chosen is not None and chosen is not r0 and pose_errors(r0.alignment.pose, truth)["err"] <= FOUND_M:
        return "reselect"
    if aligner_config is not None and not seeds_hold(r0.candidate, truth, aligner_config):
        return "seed_heading"
    from .alignment.correlation import level_states

    debug = r0.alignment.debug or {}
    if "level0_states" in debug:  # an aligner that records its levels (the correlation aligner)
        near = [pose_errors(pose, truth) for pose, _, _ in level_states(debug, 0)]
        if not any(e["err"] <= BASIN_M and e["yaw_err"] <= BASIN_DEG for e in near):
            return "level0"
        last = [pose_errors(pose, truth) for pose, _, _ in level_states(debug)]
        if not any(e["err"] <= FOUND_M and e["yaw_err"] <= 3.0 for e in last):
            return "pruned"
    elif not r0.alignment.ok:  # a feature aligner refused its pose: it found none it would give
        return "failed"
    return "final_pick"


def truth_probe(aligned, truth: Pose2D, query, window, grid: SearchGrid, aligner) -> dict | None:
    """An aligned candidate's last level refined from the truth (+-1.5 m) against the answer's own
    last-level state: ``kind`` "search" when the truth's basin scores higher (the search did not reach it,
    or the seed margin kept the coarse basin), "score" when the answer does (no search setting keeps the
    truth). The correlation aligner only (its score is what chose the answer); None for another aligner,
    an alignment without a pose or level states, or a truth outside the candidate's search region."""
    from .alignment.correlation import CorrelationAligner, last_level_peak_near, level_states

    if not isinstance(aligner, CorrelationAligner) or aligned is None or aligned.alignment.pose is None:
        return None
    last = level_states(aligned.alignment.debug)
    if not last or len(aligner.config.resolutions) < 2:
        return None
    pose = aligned.alignment.pose
    answer = min(last, key=lambda st: st[0].distance(pose))
    try:
        peak = last_level_peak_near(query, window, grid, aligned.candidate, truth, aligner.config)
    except ValueError:  # the truth lies outside the candidate's search region
        return None
    truth_score, answer_score = float(peak.score), float(answer[1])
    return {"truth_score": truth_score, "answer_score": answer_score,
            "truth_refined_err_m": pose_errors(peak.pose, truth)["err"],
            "kind": "search" if truth_score > answer_score else "score"}


def window_search_verdict(result, truth: Pose2D, grid: SearchGrid, *, aligner=None, query=None,
                          window=None) -> dict:
    """Where the localization ``result`` of a window search (``grid``) met and lost ``truth``.

    Returns a JSON-ready dict: ``stage`` (see the module docstring), ``message`` (one line for a
    person), ``error_m`` / ``yaw_error_deg`` of the pose (None without one), the truth's cell,
    its rank among the window's cells by coarse score (1 = best; None where the retriever never
    scored it), its score and the best cell's, whether it was in the top cell and its 3 x 3 block;
    a fine-stage loss adds ``loss`` and, given ``aligner`` (a correlation aligner), ``query`` and
    ``window``, ``probe``: the truth's and the answer's last-level scores and ``kind`` search /
    score. After a whole-map place search, ``place_search`` is that search's own verdict
    (:func:`~bevclassic.retrieval.place_search.place_search_verdict`)."""
    out: dict = {"stage": "", "message": "", "error_m": None, "yaw_error_deg": None}
    trace = (result.retrieval.debug or {}).get("place_search") if result.retrieval is not None else None
    if trace is not None:  # a whole-map place search: where it met and lost the truth, in its own steps
        from .retrieval.place_search import place_search_verdict

        out["place_search"] = place_search_verdict(trace, truth, result.pose)
    pose = result.pose
    if pose is None and result.chosen is not None:  # declined on confidence: the best pose found
        pose = result.aligned[result.chosen].alignment.pose
    if pose is None and result.aligned and grid.contains(truth.xy):
        # every alignment refused its pose (a feature aligner short of inliers): the truth's block's, if any
        block = searched(result, grid.cell_of(truth.xy))
        pose = block.alignment.pose if block is not None else None
    if pose is not None:
        e = pose_errors(pose, truth)
        out.update(error_m=e["err"], yaw_error_deg=e["yaw_err"], along_m=e["along"], across_m=e["across"],
                   flipped=e["flipped"])
    if not grid.contains(truth.xy):
        out.update(stage="outside", message=f"the truth ({truth.x:.1f}, {truth.y:.1f}) lies outside the search "
                                            f"window {tuple(round(v, 1) for v in grid.window)}: no search of it "
                                            "can find it (the window's prior is wrong)")
        return out
    true_cell = grid.cell_of(truth.xy)
    scores = np.asarray(result.retrieval.cell_scores, float)
    best = result.retrieval.best
    ts = float(scores[true_cell]) if scores.shape == grid.shape else float("nan")
    finite = np.isfinite(ts)
    out.update(true_cell=list(true_cell), true_cell_score=ts if finite else None,
               true_cell_rank=int(np.sum(scores > ts)) + 1 if finite else None,
               best_cell=list(best.cell) if best is not None else None,
               best_cell_score=float(np.max(scores)) if scores.size and np.isfinite(np.max(scores)) else None,
               cells=int(scores.size))
    out["in_top_cell"] = bool(best is not None and tuple(best.cell) == tuple(true_cell))
    # the blocks the fine stage searched: each aligned candidate's (top_k of them), else the top one's
    block = searched(result, true_cell)
    out["in_block"] = bool(block is not None or (not result.aligned and best is not None and
                                                 SearchGrid.cells_within(tuple(best.cell), tuple(true_cell), 1)))
    if out["error_m"] is not None and out["error_m"] <= FOUND_M:
        if result.ok:
            out.update(stage="found", message=f"found: {out['error_m']:.2f} m and {out['yaw_error_deg']:.1f} deg off")
        else:  # a miss by the paper's metrics: no pose was written as ok
            out.update(stage="declined", message=f"declined: the best pose found is {out['error_m']:.2f} m off, but "
                                                 f"it was not written as ok ({result.reason})")
        return out
    if pose is None and not result.aligned:
        out.update(stage="declined", message=f"declined before the fine stage: {result.reason or 'no candidate'}")
        return out
    where = (f"{out['error_m']:.1f} m off" if out["error_m"] is not None else "no pose")
    if not out["in_block"]:
        if not finite:
            why = "the retriever never scored the truth's cell (pruned at a coarser level)"
        else:
            why = (f"the truth's cell {tuple(true_cell)} ranked #{out['true_cell_rank']} of {out['cells']} "
                   f"({ts:.3f} against the best {out['best_cell_score']:.3f}): a look-alike place scores higher "
                   "at the coarse level")
        out.update(stage="coarse", message=f"lost by the coarse stage ({where}): {why}")
        return out
    aligner_config = getattr(aligner, "config", None)
    loss = fine_loss(result, truth, aligner_config, block)
    out.update(stage="fine", loss=loss)
    refused = block.alignment.reason if block is not None and not block.alignment.ok else ""
    levels = block is not None and "level0_states" in (block.alignment.debug or {})
    text = {"reselect": "another candidate's pose was chosen over the truth's block's, which was right",
            "failed": "the alignment of the truth's block found no pose" + (f" it would give ({refused})"
                                                                             if refused else ""),
            "seed_heading": "no heading the coarse stage seeded the fine stage with is near the true one",
            "level0": "the truth's basin was not among the coarsest level's hypotheses",
            "pruned": "the truth's basin was a coarse hypothesis, but the finer levels dropped it or slid it away",
            "final_pick": ("a last-level state at the truth existed, but another scored higher" if levels else
                           "its aligner's pose there is off, and it records no hypotheses that tell where it "
                           "lost the truth")}[loss]
    msg = f"lost by the fine stage ({where}; the truth was in a block it searched): {text}"
    if query is not None and window is not None and aligner is not None:
        probe = truth_probe(block, truth, query, window, grid, aligner)
        if probe is not None:
            out["probe"] = probe
            if probe["kind"] == "search" and loss == "final_pick":
                # the truth's state reached the last level and scored higher, yet lost: the answer is the
                # coarse pose's basin, which stays unless beaten by more than the aligner's seed_margin
                msg += (f"; at the last level the truth scores {probe['truth_score']:.3f} against the answer's "
                        f"{probe['answer_score']:.3f}, too little to displace the coarse pose's basin "
                        "(the aligner's seed_margin)")
            elif probe["kind"] == "search":
                msg += (f"; at the last level the truth scores {probe['truth_score']:.3f} against the answer's "
                        f"{probe['answer_score']:.3f}: a search loss, the search did not reach the truth's basin")
            else:
                msg += (f"; at the last level the answer scores {probe['answer_score']:.3f} against the truth's "
                        f"{probe['truth_score']:.3f}: a score loss, the query does not tell the two apart")
    out["message"] = msg
    return out


def brief(verdict: dict) -> dict:
    """The part of a verdict a prediction line carries (``diagnosis``): stage, fine loss, the truth's cell
    rank, the place search's stage; no message, no probe."""
    out = {"stage": verdict["stage"]}
    if "loss" in verdict:
        out["loss"] = verdict["loss"]
    if verdict.get("place_search"):
        out["place_stage"] = verdict["place_search"]["stage"]
    if verdict.get("true_cell_rank") is not None:
        out["true_cell_rank"] = verdict["true_cell_rank"]
    return out


def tally(briefs) -> dict:
    """Counts over samples' :func:`brief` verdicts (None: a sample without one, not counted): ``n``, one count
    per stage of :data:`STAGES`, and ``fine_losses`` the fine-stage losses by :data:`FINE_LOSSES` label."""
    counts = {"n": 0, **{s: 0 for s in STAGES}, "fine_losses": {k: 0 for k in FINE_LOSSES}}
    for b in briefs:
        if not isinstance(b, dict) or b.get("stage") not in STAGES:
            continue
        counts["n"] += 1
        counts[b["stage"]] += 1
        if b["stage"] == "fine" and b.get("loss") in FINE_LOSSES:
            counts["fine_losses"][b["loss"]] += 1
    return counts
