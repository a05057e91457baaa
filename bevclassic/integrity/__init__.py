"""How far to trust a pose: evidence features, a calibrated ``p_2m`` and the runners-up.

``p_2m`` is the probability that a pose lies within 2 m of the truth (the format's
Predictions section). It is computed from what the localizer saw, never from the
truth:

* the query: observed fraction, share of structure (anything but drivable area:
  markings, walkways ...) among the observed pixels, classes seen, frames fused;
* the coarse stage: retrieval margin, separation of the best cell score from the
  rest, rank of the chosen candidate, distance between coarse and fine pose;
* the fine stage: level-0 peak ratio (best vs the best placement elsewhere in the
  3x3 block), the final score against the other refined hypotheses (other states,
  the other aligned cells, ``debug["alternatives"]`` when the aligner provides it);
* a local score surface of its own (:func:`local_surface`): the query correlated at
  1 m/px within ``LOCAL_RADIUS_M`` of the answer, at the answer's heading and turned
  by 180 deg. A query that sees one straight road slides along it: the surface is
  flat along the heading (``slide_gap`` ~ 0, long ``along_m``) and the best placement
  a few metres further along is a runner-up;
* far look-alikes (:func:`_rival_features`): the best other coarse candidates that the
  local surface does not cover (``COARSE_RIVALS``), each scored like the answer's local
  peak within ``RIVAL_SEARCH_M`` of its coarse pose (``coarse_gap``). With ``top_k`` 1 the
  fine stage aligns one block only, and a look-alike 100 m away that scores as well is
  otherwise never seen;
* the latest frame alone, when history frames were fused (``LocalizationResult.latest``):
  its score at the answer against the fused query's (``latest_drop``) and against its own
  score at the far look-alikes (``latest_gap``). With one frame it is the query itself
  (``latest_drop`` 0, ``latest_gap`` = ``coarse_gap``).

A :class:`P2MModel` (standardised features -> L2-regularised logistic regression,
optionally followed by isotonic recalibration) maps the features to ``p_2m``. Its
fitted table is JSON under ``bevclassic/calibration/`` (``<family>.json``, written by
``eval/fit_p2m.py``, which records the command, commit and seeds), loaded lazily:
family ``fast`` for query rasters, ``lidar`` for BEVs of the lidar and fusion segmenters
(also those ``auto`` builds from a sample's sensors). ``LocalizerConfig.calibration`` picks
``auto`` (by family), ``none`` (p_2m None, no hypotheses) or the path of a table. The
feature-matching aligners (ORB, SIFT, AKAZE) lack the fine-stage features (``ecc`` carries
its correlation seed's); they get the family's table with those features at their neutral value (:data:`MISSING`), which the
table was not fitted on: their p_2m is uncalibrated, and an eval run says so
(:func:`uncalibrated_reason`).

The tables are fitted on queries searched in the paper's 500 m windows. A search over a
whole map of many km2 meets look-alikes the window never holds, some of them outside what
the evidence sees (the place search's shortlist), so there the table is over-confident:
:class:`AreaCorrection` (``<family>_area.json``, written by ``eval/fit_p2m_area.py`` on
whole-map tuning queries) lowers p_2m by the searched area, and changes nothing in a window.

Runners-up become :class:`~bevclassic.predictions.Hypothesis` entries, each scored by
the same model on its own evidence (the answer is then its rival); the poses are
mutually exclusive, so a tie caps the answer at 1 / (1 + ties) and the hypotheses
share what the answer leaves (:func:`_coherent`). The table, fitted on answers, rates a
runner-up too likely: :class:`HypothesisCorrection` (``<family>_hypotheses.json``, written by
``eval/fit_p2m_hypotheses.py`` on tuning hypotheses) recalibrates their p_2m.
"""
from __future__ import annotations

from dataclasses import replace

from ..geometry import Pose2D

# the package's surface; a module's private helper is imported from its module
from .features import FEATURES, HYPOTHESIS_GAP, MISSING, Evidence, _differs, best_pose, evidence, local_surface
from .model import SLIDE_CAP_M, P2MModel, fit_model, isotonic_fit, logistic_fit, slide_cap, slide_caps
from .tables import (CALIBRATION_DIR, WINDOW_KM2, AreaCorrection, HypothesisCorrection, estimates_p_2m, family_of,
                     load_area_correction, load_hypothesis_correction, load_model, search_scale, table_paths,
                     table_segmenters, uncalibrated_reason)

__all__ = ["FEATURES", "MISSING", "Evidence", "P2MModel", "evidence", "local_surface", "assess",
           "uncalibrated_reason", "estimates_p_2m", "table_paths", "family_of", "table_segmenters", "load_model",
           "fit_model",
           "logistic_fit", "isotonic_fit", "best_pose", "slide_cap", "slide_caps", "CALIBRATION_DIR",
           "AreaCorrection", "load_area_correction", "HypothesisCorrection", "load_hypothesis_correction",
           "search_scale", "WINDOW_KM2", "HYPOTHESIS_GAP", "SLIDE_CAP_M", "Evidence"]

MAX_HYPOTHESES = 4
#: a runner-up this close to the answer's score is a tie: the evidence cannot tell them apart
TIE_GAP = 0.01
SUM_TOLERANCE = 0.05


def _coherent(answer: Pose2D, p_answer: float, hyps: list[tuple[Pose2D, float, float]]
              ) -> tuple[float, list]:
    """(p of the answer, hypotheses) from (pose, model p, score gap to the answer) runners-up.

    Far-apart poses only (more than 2 m or 20 deg from the answer and from each other), best
    first, at most MAX_HYPOTHESES. They are mutually exclusive, so: a runner-up that ties the
    answer (score within TIE_GAP) leaves the answer at most 1 / (1 + ties); no hypothesis is
    more probable than the answer; and the hypotheses share what the answer leaves, so the
    set sums to at most 1 + SUM_TOLERANCE.
    """
    from ..predictions import Hypothesis

    kept: list[tuple[Pose2D, float, float]] = []
    for pose, p, gap in sorted(hyps, key=lambda h: -h[1]):
        if len(kept) >= MAX_HYPOTHESES:
            break
        if not _differs(pose, answer) or any(not _differs(pose, k[0]) for k in kept):
            continue
        kept.append((pose, p, gap))
    ties = sum(1 for _, _, gap in kept if gap >= -TIE_GAP)
    p_answer = min(p_answer, 1.0 / (1 + ties))
    ps = [min(p, p_answer) for _, p, _ in kept]
    room = max(0.0, 1.0 + SUM_TOLERANCE - p_answer)
    f = min(1.0, room / sum(ps)) if sum(ps) > 0 else 1.0
    # unrounded, as the answer's p_2m is written: a hypothesis rounded up could outrank its answer
    return p_answer, [Hypothesis(pose, float(p * f)) for (pose, _, _), p in zip(kept, ps)]


def assess(result, window, config, segmenter: str | None = None):
    """``result`` with its ``p_2m`` and ``hypotheses`` filled (a new LocalizationResult), from the table of
    the segmenter that made its BEV (``segmenter``; default the configuration's, see :func:`family_of`).

    Broken evidence (NaN score surface, an empty query) turns the result into a declined
    one with the reason and p_2m 0.
    """
    model = load_model(config, segmenter)
    if model is None:
        return result
    ev = evidence(result, window)
    if ev.problem:
        reason = "; ".join(r for r in (result.reason, ev.problem) if r)
        return replace(result, ok=False, pose=None, reason=reason, p_2m=0.0, hypotheses=())
    if not ev.features:
        return replace(result, p_2m=0.0, hypotheses=())
    pose = best_pose(result)
    p_model = model.p_bounded(ev.features)
    p, hyps = _coherent(pose, p_model, [(h, model.p(f), gap) for h, _src, f, gap in ev.hypotheses])
    recalibrate = load_hypothesis_correction(config, segmenter)
    if recalibrate is not None:
        # monotone: the hypotheses keep their order, and stay at most the answer
        hyps = [replace(h, p_2m=min(recalibrate(h.p_2m), p)) for h in hyps]
    area = load_area_correction(config, segmenter)
    scale = search_scale(window) if area is not None else 0.0
    if scale > 0.0:
        # monotone and only lowering: hypotheses stay at most the answer, their sum shrinks
        p = area(p, scale)
        hyps = [replace(h, p_2m=float(area(h.p_2m, scale))) for h in hyps]
    return replace(result, p_2m=p, hypotheses=tuple(hyps))
