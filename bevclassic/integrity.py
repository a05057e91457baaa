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
family ``fast`` for query rasters, ``lidar`` for the lidar and fusion segmenters.
``LocalizerConfig.calibration`` picks ``auto`` (by family), ``none`` (p_2m stays 0,
no hypotheses) or the path of a table. The feature-matching aligners (ORB, SIFT, AKAZE)
lack the fine-stage features (``ecc`` carries its correlation seed's); they get the
family's table with those features at their neutral value (:data:`MISSING`), which the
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
share what the answer leaves (:func:`_coherent`).
"""
from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .config import load_config_json
from .errors import ConfigError
from .geometry import Pose2D, wrap_angle

__all__ = ["FEATURES", "MISSING", "Evidence", "P2MModel", "evidence", "local_surface", "assess",
           "uncalibrated_reason", "estimates_p_2m", "table_paths", "family_of", "load_model", "fit_model",
           "best_pose", "slide_cap", "slide_caps", "CALIBRATION_DIR", "AreaCorrection", "load_area_correction",
           "search_scale", "WINDOW_KM2"]

CALIBRATION_DIR = Path(__file__).resolve().parent / "calibration"

#: area (km2) of the search the tables are fitted on: the paper's 500 m window
WINDOW_KM2 = 0.25

#: evidence features, in the order of the model's coefficients
FEATURES: tuple[str, ...] = (
    "valid_frac", "structure", "classes_seen", "frames",
    "coarse_margin", "cell_separation", "rank", "coarse_shift_m",
    "level0_margin", "final_score", "rival_gap",
    "local_peak", "slide_gap", "flip_gap", "along_m", "across_m",
    "coarse_gap", "latest_drop", "latest_gap",
)
#: the value a feature takes when its evidence does not exist (no rival found, another aligner)
MISSING: dict[str, float] = {"level0_margin": 0.0, "final_score": 0.0, "rival_gap": 0.2,
                             "coarse_shift_m": 0.0, "cell_separation": 0.0,
                             "coarse_gap": 0.2, "latest_drop": 0.0, "latest_gap": 0.2}
#: sign each coefficient is held to (more margin never lowers p_2m, a longer ridge never raises it)
MONOTONE: dict[str, int] = {"slide_gap": 1, "flip_gap": 1, "rival_gap": 1, "level0_margin": 1,
                            "local_peak": 1, "along_m": -1, "coarse_gap": 1, "latest_gap": 1,
                            "latest_drop": -1}
#: local surface: resolution, radius searched around the answer, and what counts as "elsewhere"
LOCAL_RES_M = 1.0
LOCAL_RADIUS_M = 24.0
NEAR_M = 1.5
FAR_M = 3.0
#: a rival farther than this (or turned more than RIVAL_DEG) is a different answer
RIVAL_M = 2.0
RIVAL_DEG = 20.0
#: coarse candidates scored as far rivals (at most, and only within this coarse score of the
#: best: the look-alikes found on the real maps were 0.01-0.04 below it), the radius searched
#: around each coarse pose and the heading step either side of it (the pyramid's fine stage
#: steps 2.5 deg, 2 m/px)
COARSE_RIVALS = 3
RIVAL_COARSE_GAP = 0.05
RIVAL_SEARCH_M = 4.0
RIVAL_YAW_STEP_DEG = 1.25
#: hypotheses whose score is more than this below the answer's are not listed
HYPOTHESIS_GAP = 0.08
MAX_HYPOTHESES = 4
#: a runner-up this close to the answer's score is a tie: the evidence cannot tell them apart
TIE_GAP = 0.01
#: see :func:`slide_cap`; a table fitted before the bound was fitted (eval/fit_p2m.py) uses this
SLIDE_CAP_M = 8.0
SUM_TOLERANCE = 0.05


# -- evidence ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Evidence:
    """Features of the answer, and of each runner-up (pose, source, features, score gap to the answer)."""

    features: dict
    hypotheses: tuple = ()
    #: non-empty when the evidence is broken (non-finite scores, nothing observed)
    problem: str = ""


@dataclass(frozen=True)
class LocalSurface:
    """NCC around a pose at its heading (``same``) and turned by 180 deg (``flip``)."""

    same: np.ndarray
    flip: np.ndarray
    xy: np.ndarray  # (h, w, 2) world position of every placement


def best_pose(result) -> Pose2D | None:
    """The pose p_2m is about: the answer, or the declined result's best alignment pose."""
    if result.pose is not None:
        return result.pose
    al = result.alignment
    return al.pose if al is not None and al.pose is not None else None


def _prepared(query, window, resolution: float = LOCAL_RES_M):
    """(classes, layers, valid, frame, canvas) of the query at ``resolution`` for
    :func:`_surface`; None when the query and map share no class or nothing was observed."""
    from .alignment._search import common_classes, query_at, rotated_canvas_frame, valid_radius_m

    classes = common_classes(query, window)
    if not classes or not np.any(query.valid):
        return None
    try:
        layers, valid, qframe = query_at(query, classes, resolution)
    except ValueError:  # extent not a whole number of metre pixels: use the query's own
        layers, valid, qframe = query_at(query, classes, query.frame.resolution)
    if not np.any(valid > 0.5):
        return None
    return classes, layers, valid, qframe, rotated_canvas_frame(qframe, valid_radius_m(valid > 0.5, qframe))


def _surface(prep, window, x: float, y: float, yaws, radius_m: float, *, shared_var: bool = False
             ) -> tuple[np.ndarray, np.ndarray]:
    """Masked NCC of a prepared query at each of ``yaws`` and every position within
    ``radius_m`` of (x, y): ((len(yaws), h, w) scores, (h, w, 2) world positions).
    ``shared_var``: one map-variance surface (the middle heading's) for headings a degree
    or so apart, which costs about half (:func:`bevclassic.ncc.joint_ncc_shared_var`)."""
    from .ncc import MapSpectrum, joint_ncc
    from .alignment._search import map_canvas, rotate_queries

    classes, layers, valid, qframe, canvas = prep
    t, m = rotate_queries(layers, valid, qframe, list(yaws), canvas)
    h = canvas.bounds[2] + radius_m
    mlayers, _known, frame = map_canvas(window, classes, (x - h, y - h, x + h, y + h), qframe.resolution)
    spec = MapSpectrum(mlayers, canvas.shape)
    vol = spec.ncc(t, m, spec.variance(m[len(m) // 2])) if shared_var else joint_ncc(spec, t, m)
    oh, ow = vol.shape[1:]
    rr, cc = np.meshgrid(np.arange(oh), np.arange(ow), indexing="ij")
    d = canvas.shape[0]
    return vol, frame.to_world(np.stack([cc + d / 2, rr + d / 2], -1).astype(float))


def local_surface(query, window, pose: Pose2D, *, radius_m: float = LOCAL_RADIUS_M,
                  resolution: float = LOCAL_RES_M, prep=None) -> LocalSurface | None:
    """The query's masked NCC at every position within ``radius_m`` of ``pose``.

    None when the query and map share no class or the query observed nothing.
    """
    prep = _prepared(query, window, resolution) if prep is None else prep
    if prep is None:
        return None
    vol, xy = _surface(prep, window, pose.x, pose.y, (pose.yaw, pose.yaw + math.pi), radius_m)
    return LocalSurface(vol[0], vol[1], xy)


def _peak_near(prep, window, x: float, y: float, yaws, radius_m: float) -> tuple[float, Pose2D]:
    """The best score of a prepared query within ``radius_m`` of (x, y) at any of ``yaws``."""
    vol, xy = _surface(prep, window, x, y, yaws, radius_m, shared_var=len(yaws) > 1)
    d = np.hypot(xy[..., 0] - x, xy[..., 1] - y)
    v = np.where(d[None] <= radius_m, vol, -np.inf)
    k, i, j = np.unravel_index(int(np.argmax(v)), v.shape)
    return float(v[k, i, j]), Pose2D(float(xy[i, j, 0]), float(xy[i, j, 1]), wrap_angle(float(yaws[k])))


def _coarse_rival_poses(result, pose: Pose2D) -> list[Pose2D]:
    """Coarse poses of the best other retrieval candidates that the local surface around the
    answer does not cover (farther than LOCAL_RADIUS_M, or turned other than ~0 / 180 deg),
    at most COARSE_RIVALS, and only those whose coarse score is within RIVAL_COARSE_GAP of
    the best: a look-alike elsewhere that the fine stage never aligned. A query whose coarse
    answer stands out checks none (``coarse_gap`` stays at its MISSING value)."""
    out: list[Pose2D] = []
    cands = result.retrieval.candidates if result.retrieval is not None else ()
    top = max((float(c.score) for c in cands), default=0.0)
    for c in cands:
        if len(out) >= COARSE_RIVALS:
            break
        if float(c.score) < top - RIVAL_COARSE_GAP:
            break  # candidates come best first: the rest scored even lower
        q = c.pose
        if q is None or not all(math.isfinite(v) for v in (q.x, q.y, q.yaw)):
            continue
        turn = abs(math.degrees(wrap_angle(q.yaw - pose.yaw)))
        if q.distance(pose) <= LOCAL_RADIUS_M - RIVAL_SEARCH_M and min(turn, 180.0 - turn) <= RIVAL_DEG:
            continue
        # two coarse poses whose search discs overlap at about the same heading climb to the same peak
        if any(q.distance(o) <= 2 * RIVAL_SEARCH_M
               and abs(math.degrees(wrap_angle(q.yaw - o.yaw))) <= RIVAL_DEG for o in out):
            continue
        out.append(q)
    return out


def _yaws_around(yaw: float) -> tuple[float, ...]:
    step = math.radians(RIVAL_YAW_STEP_DEG)
    return (yaw - step, yaw, yaw + step)


def _rival_features(result, window, pose: Pose2D, prep, local_peak: float) -> tuple[dict, list]:
    """Far look-alikes among the coarse candidates, scored like the answer's local peak, and
    the latest frame alone (when history frames were fused) at the answer and at them.

    ``coarse_gap``: the answer's local peak minus the best coarse rival's;
    ``latest_drop``: the fused query's local peak minus the latest frame's at the answer
    (0 with one frame); ``latest_gap``: the latest frame's score at the answer minus its
    best at the coarse rivals (``coarse_gap`` with one frame). History frames carry their
    own odometry error: a fused pose the latest frame does not prefer is less certain.
    """
    rivals = []
    for q in _coarse_rival_poses(result, pose):
        score, at = _peak_near(prep, window, q.x, q.y, _yaws_around(q.yaw), RIVAL_SEARCH_M)
        if math.isfinite(score) and _differs(at, pose):
            rivals.append((at, score))
    out = {}
    far = [(p, s, "coarse") for p, s in rivals]
    if rivals:
        out["coarse_gap"] = float(np.clip(local_peak - max(s for _, s in rivals), -1.0, 1.0))
    lprep = _prepared(result.latest, window) if result.latest is not None else None
    if lprep is None:
        if "coarse_gap" in out:
            out["latest_gap"] = out["coarse_gap"]
        return out, far
    here, _ = _peak_near(lprep, window, pose.x, pose.y, (pose.yaw,), NEAR_M)
    if not math.isfinite(here):
        return out, far
    out["latest_drop"] = float(np.clip(local_peak - here, -1.0, 1.0))
    there = [_peak_near(lprep, window, p.x, p.y, (p.yaw,), NEAR_M)[0] for p, _ in rivals]
    there = [t for t in there if math.isfinite(t)]
    if there:
        out["latest_gap"] = float(np.clip(here - max(there), -1.0, 1.0))
    return out, far


def _final_states(alignment) -> list[tuple[Pose2D, float]]:
    """The refined hypotheses of an alignment at its last level (pose, score), best first."""
    from .alignment.correlation import level_states

    dbg = alignment.debug or {}
    out = [(pose, score) for pose, score, _ in level_states(dbg)]
    for alt in dbg.get("alternatives") or ():
        out.append((alt[0], float(alt[1])))
    return sorted(out, key=lambda ps: -ps[1])


def _differs(a: Pose2D, b: Pose2D) -> bool:
    return (a.distance(b) > RIVAL_M
            or abs(math.degrees(wrap_angle(a.yaw - b.yaw))) > RIVAL_DEG)


def _query_features(query, frames_used: int) -> dict:
    v = np.asarray(query.valid, bool)
    n = int(np.count_nonzero(v))
    if n == 0:
        return {"valid_frac": 0.0, "structure": 0.0, "classes_seen": 0.0, "frames": float(frames_used)}
    # counted in place, not gathered (``layers[:, v]`` copies every valid pixel of every class): the
    # same shares, each a count over n
    lay = (query.layers > 0.5) & v
    share = np.count_nonzero(lay, axis=(1, 2)) / n
    other = [i for i, c in enumerate(query.classes) if c != "drivable_area"]
    structure = float(np.count_nonzero(lay[other].any(axis=0)) / n) if other else 0.0
    return {"valid_frac": float(v.mean()), "structure": math.log1p(100.0 * structure),
            "classes_seen": float((share > 0.002).sum()), "frames": math.log2(max(1, frames_used))}


def _coarse_features(result, pose: Pose2D) -> dict:
    r = result.retrieval
    out = {"coarse_margin": float(r.margin), "rank": 0.0}
    cs = np.asarray(r.cell_scores, float)
    fin = cs[np.isfinite(cs)]
    if fin.size > 2 and r.best is not None:
        top = float(fin.max())
        spread = float(np.std(fin)) or 1.0
        out["cell_separation"] = float(np.clip((top - float(np.median(fin))) / spread, 0.0, 10.0))
    if result.chosen is not None:
        a = result.aligned[result.chosen]
        out["rank"] = float(min(a.rank, 3))
        if a.candidate.pose is not None:
            out["coarse_shift_m"] = math.log1p(a.candidate.pose.distance(pose))
    return out


def _fine_features(result, pose: Pose2D) -> tuple[dict, list]:
    """Level-0 margin, final score and the gap to the best rival; the rivals themselves."""
    out: dict = {}
    al = result.alignment
    if al is None:
        return out, []
    dbg = al.debug or {}
    b0, s0 = dbg.get("level0_best"), dbg.get("level0_second")
    if b0 is not None and s0 is not None and float(b0) > 0:
        out["level0_margin"] = float(np.clip(1.0 - max(float(s0), 0.0) / float(b0), -1.0, 1.0))
    states = _final_states(al)
    rivals: list[tuple[Pose2D, float, str]] = []
    if states:
        out["final_score"] = states[0][1] if not _differs(states[0][0], pose) else max(
            (s for p, s in states if not _differs(p, pose)), default=states[0][1])
        rivals += [(p, s, "refined") for p, s in states if _differs(p, pose)]
    for i, a in enumerate(result.aligned):
        if i == result.chosen or not a.alignment.ok or a.alignment.pose is None:
            continue
        other = _final_states(a.alignment) or [(a.alignment.pose, float(a.score))]
        rivals += [(p, s, f"cell {tuple(a.candidate.cell)}") for p, s in other if _differs(p, pose)]
    rivals.sort(key=lambda r: -r[1])
    if rivals and "final_score" in out:
        out["rival_gap"] = float(np.clip(out["final_score"] - rivals[0][1], -1.0, 1.0))
    return out, rivals


def _local_features(surf: LocalSurface | None, pose: Pose2D) -> tuple[dict, list]:
    if surf is None:
        return {}, []
    d = np.hypot(surf.xy[..., 0] - pose.x, surf.xy[..., 1] - pose.y)
    inside = d <= LOCAL_RADIUS_M
    near = d <= NEAR_M
    same = np.where(inside, surf.same, -np.inf)
    flip = np.where(inside, surf.flip, -np.inf)
    peak = float(np.max(np.where(near, same, -np.inf)))
    far = np.where(d > FAR_M, same, -np.inf)
    i_far = np.unravel_index(int(np.argmax(far)), far.shape)
    i_flip = np.unravel_index(int(np.argmax(flip)), flip.shape)
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    dx, dy = surf.xy[..., 0] - pose.x, surf.xy[..., 1] - pose.y
    along, across = dx * c + dy * s, -dx * s + dy * c
    w = np.where(inside, np.clip(surf.same - (peak - 0.03), 0.0, None), 0.0)
    w = np.where(np.isfinite(w), w, 0.0)
    sw = float(w.sum()) or 1.0
    out = {"local_peak": peak, "slide_gap": peak - float(far[i_far]), "flip_gap": peak - float(flip[i_flip]),
           "along_m": math.sqrt(float((w * along ** 2).sum()) / sw),
           "across_m": math.sqrt(float((w * across ** 2).sum()) / sw)}
    slide_pose = Pose2D(float(surf.xy[i_far][0]), float(surf.xy[i_far][1]), pose.yaw)
    flip_pose = Pose2D(float(surf.xy[i_flip][0]), float(surf.xy[i_flip][1]), wrap_angle(pose.yaw + math.pi))
    return out, [(slide_pose, float(far[i_far]), "slide"), (flip_pose, float(flip[i_flip]), "flip")]


def evidence(result, window) -> Evidence:
    """The features of ``result``'s best pose (and of its runners-up), from what it holds."""
    pose = best_pose(result)
    if pose is None or result.query is None:
        return Evidence({}, (), "")
    if not np.any(result.query.valid):
        return Evidence({}, (), "integrity: the query observed nothing")
    al = result.alignment
    if al is not None:
        surf0 = (al.debug or {}).get("level0_best_surface")
        if surf0 is not None and np.isnan(np.asarray(surf0, float)).any():
            return Evidence({}, (), "integrity: the fine stage's score surface holds NaN")
    if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.yaw)):
        return Evidence({}, (), "integrity: the pose is not finite")
    feats = {**MISSING, **_query_features(result.query, result.frames_used), **_coarse_features(result, pose)}
    fine, rivals = _fine_features(result, pose)
    prep = _prepared(result.query, window)
    surf = local_surface(result.query, window, pose, prep=prep)
    local, local_rivals = _local_features(surf, pose)
    if surf is not None and not (np.isfinite(local.get("local_peak", 0.0))):
        return Evidence({}, (), "integrity: the local score surface is not finite")
    if surf is None:
        local = {"local_peak": -1.0, "slide_gap": 0.0, "flip_gap": 0.0, "along_m": LOCAL_RADIUS_M,
                 "across_m": LOCAL_RADIUS_M}
    feats.update(fine)
    feats.update(local)
    far, far_rivals = _rival_features(result, window, pose, prep, feats["local_peak"]) if surf is not None else ({}, [])
    feats.update(far)
    bad = [k for k in FEATURES if not math.isfinite(float(feats[k]))]
    if bad:
        return Evidence({}, (), f"integrity: non-finite evidence ({', '.join(bad)})")

    # each runner-up, with itself as the answer and the answer as its rival
    hyps = []
    for p, score, src in local_rivals:
        gap_key = "slide_gap" if src == "slide" else "flip_gap"
        if not (math.isfinite(score) and feats["local_peak"] - score <= HYPOTHESIS_GAP):
            continue
        f = dict(feats, **{gap_key: score - feats["local_peak"], "local_peak": score})
        hyps.append((p, src, f, score - feats["local_peak"]))
    for p, score, src in far_rivals:
        gap = score - feats["local_peak"]
        if gap < -HYPOTHESIS_GAP:
            continue
        # seen from the look-alike, the latest frame's preference is reversed (when it was measured)
        lgap = -far["latest_gap"] if "latest_gap" in far else MISSING["latest_gap"]
        f = dict(feats, coarse_gap=gap, latest_gap=lgap, local_peak=score)
        hyps.append((p, src, f, gap))
    if "final_score" in fine:
        for p, score, src in rivals:
            if fine["final_score"] - score > HYPOTHESIS_GAP:
                continue
            gap = score - fine["final_score"]
            f = dict(feats, rival_gap=gap, final_score=score, local_peak=feats["local_peak"] + gap)
            hyps.append((p, src, f, gap))
    return Evidence(feats, tuple(hyps), "")


# -- the model --------------------------------------------------------------------------------
def _slide_cap_m(raw, where: str) -> float:
    """A table's ``slide_cap_m``: a JSON number of metres, at least 0.5 (a plateau's L / 4 m
    placements are 4 m apart, so a bound under a metre would hold every pose to almost 0)."""
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not (math.isfinite(raw) and raw >= 0.5):
        raise ConfigError(f"{where}: slide_cap_m must be a number of metres >= 0.5, got {raw!r}")
    return float(raw)


@dataclass(frozen=True)
class P2MModel:
    """Standardised features -> logistic regression -> (optional) isotonic map, as a table."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    iso_x: np.ndarray | None = None
    iso_y: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    #: the range each feature took in the tuning data: inputs are clipped to it, so a linear
    #: model never extrapolates (a perfect score 1.0 beyond every tuning sample is no proof)
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    #: the constant of :func:`slide_cap`, chosen with the table on the same tuning rows
    slide_cap_m: float = SLIDE_CAP_M

    def logistic(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, float)
        if self.lo is not None:
            X = np.clip(X, self.lo, self.hi)
        z = ((X - self.mean) / self.scale) @ self.coef + self.intercept
        return 1.0 / (1.0 + np.exp(-np.clip(z, -40.0, 40.0)))

    def predict(self, X: np.ndarray) -> np.ndarray:
        p = self.logistic(np.atleast_2d(X))
        if self.iso_x is not None:
            p = np.interp(p, self.iso_x, self.iso_y)
        return np.clip(p, 0.0, 1.0)

    def p(self, features: Mapping[str, float]) -> float:
        return float(self.predict(np.array([[float(features[k]) for k in self.features]]))[0])

    def p_bounded(self, features: Mapping[str, float]) -> float:
        """:meth:`p` bounded by :func:`slide_cap` at this table's constant: the answer's
        probability before the hypotheses' rules (:func:`assess`)."""
        return min(self.p(features), slide_cap(features, self.slide_cap_m))

    def bounded(self, X: np.ndarray) -> np.ndarray:
        """:meth:`p_bounded` of each row of ``X`` (columns in ``features`` order; a table without
        ``along_m`` among its features is not bounded)."""
        X = np.atleast_2d(np.asarray(X, float))
        p = self.predict(X)
        if "along_m" not in self.features:
            return p
        return np.minimum(p, slide_caps(X[:, self.features.index("along_m")], self.slide_cap_m))

    def to_dict(self) -> dict:
        out = {"features": list(self.features), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
               "coef": self.coef.tolist(), "intercept": float(self.intercept),
               "isotonic": (None if self.iso_x is None else
                            {"x": self.iso_x.tolist(), "y": self.iso_y.tolist()}),
               "missing": {k: MISSING[k] for k in self.features if k in MISSING},
               "range": None if self.lo is None else {"lo": self.lo.tolist(), "hi": self.hi.tolist()},
               "slide_cap_m": float(self.slide_cap_m)}
        out.update(meta=self.meta)
        return out

    @classmethod
    def from_dict(cls, d: Mapping, *, where: str = "table") -> "P2MModel":
        try:
            feats = tuple(d["features"])
            unknown = [f for f in feats if f not in FEATURES]
            if unknown:
                raise ConfigError(f"{where}: unknown features {unknown} (this code knows {list(FEATURES)})")
            iso, rng = d.get("isotonic"), d.get("range")
            m = cls(feats, np.asarray(d["mean"], float), np.asarray(d["scale"], float),
                    np.asarray(d["coef"], float), float(d["intercept"]),
                    None if iso is None else np.asarray(iso["x"], float),
                    None if iso is None else np.asarray(iso["y"], float), dict(d.get("meta") or {}),
                    None if rng is None else np.asarray(rng["lo"], float),
                    None if rng is None else np.asarray(rng["hi"], float),
                    _slide_cap_m(d.get("slide_cap_m", SLIDE_CAP_M), where))
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, ConfigError):
                raise
            if isinstance(e, KeyError):
                raise ConfigError(f"{where}: malformed p_2m table: no key {e.args[0]!r}") from None
            raise ConfigError(f"{where}: malformed p_2m table ({type(e).__name__}: {e})") from None
        if not (len(m.mean) == len(m.scale) == len(m.coef) == len(feats)):
            raise ConfigError(f"{where}: mean/scale/coef need {len(feats)} values each")
        cv = m.meta.get("cv")
        fitted = cv.get("slide_cap_m") if isinstance(cv, Mapping) else None
        if fitted is not None and fitted != m.slide_cap_m:
            # the fit's record beside the value used: a hand edit of one of them would go unseen
            raise ConfigError(f"{where}: slide_cap_m {m.slide_cap_m:g} is not the fitted "
                              f"meta.cv.slide_cap_m {fitted!r}")
        return m


def _logistic_fit(Z: np.ndarray, y: np.ndarray, w: np.ndarray, l2: float,
                  bounds=None) -> tuple[np.ndarray, float]:
    from scipy.optimize import minimize

    n, k = Z.shape

    def loss(theta):
        z = Z @ theta[:k] + theta[k]
        # log(1 + e^z) - y z, stably
        ll = np.logaddexp(0.0, z) - y * z
        p = 1.0 / (1.0 + np.exp(-np.clip(z, -40, 40)))
        g = w * (p - y)
        val = float((w * ll).sum() / w.sum() + 0.5 * l2 * theta[:k] @ theta[:k])
        grad = np.concatenate([Z.T @ g / w.sum() + l2 * theta[:k], [g.sum() / w.sum()]])
        return val, grad

    res = minimize(loss, np.zeros(k + 1), jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": 2000})
    return res.x[:k], float(res.x[k])


def _isotonic(p: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Knots of the increasing step function that best fits y against p (ties pooled).

    One pseudo-hit at p = 0 and one pseudo-miss at p = 1 keep the end blocks off exactly 0
    and 1: a finite tuning set never shows that a pose cannot be right (or wrong).
    """
    from scipy.optimize import isotonic_regression

    p = np.r_[0.0, np.asarray(p, float), 1.0]
    y = np.r_[1.0, np.asarray(y, float), 0.0]
    order = np.argsort(p, kind="stable")
    ps, ys = p[order], y[order].astype(float)
    # pool equal p first so that a tie never gets two values
    ux, inv = np.unique(ps, return_inverse=True)
    cnt = np.bincount(inv).astype(float)
    ym = np.bincount(inv, weights=ys) / cnt
    fit = isotonic_regression(ym, weights=cnt, increasing=True).x
    # knots at the ends of each constant block, and the block values
    keep = np.r_[True, np.diff(fit) != 0] | np.r_[np.diff(fit) != 0, True]
    x, v = ux[keep], fit[keep]
    return x, v


def fit_model(X: np.ndarray, y: np.ndarray, *, features: Sequence[str] = FEATURES, l2: float = 1e-2,
              isotonic: np.ndarray | None = None, meta: Mapping | None = None,
              slide_cap_m: float = SLIDE_CAP_M) -> P2MModel:
    """Fit the table on features ``X`` (n, k) and labels ``y`` (within 2 m).

    ``isotonic``: out-of-fold logistic probabilities of the same samples; when given, an
    isotonic map from those to ``y`` follows the logistic model (cross-fitted, so the
    recalibration does not learn the logistic model's in-sample optimism).
    """
    X, y = np.asarray(X, float), np.asarray(y, float)
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale
    bounds = [((0.0, None) if MONOTONE.get(f) == 1 else (None, 0.0) if MONOTONE.get(f) == -1 else (None, None))
              for f in features] + [(None, None)]
    coef, b = _logistic_fit(Z, y, np.ones(len(y)), l2, bounds)
    ix = iy = None
    if isotonic is not None:
        ix, iy = _isotonic(np.asarray(isotonic, float), y)
    return P2MModel(tuple(features), mean, scale, coef, b, ix, iy, dict(meta or {}), X.min(axis=0), X.max(axis=0),
                    float(slide_cap_m))


# -- tables and the localizer's hook -------------------------------------------------------------
def family_of(config) -> str:
    """Which fitted table a localizer configuration uses: ``lidar`` for the lidar and fusion
    segmenters, ``fast`` for everything else (query rasters)."""
    return "lidar" if config.segmenter.name in ("lidar", "fusion") else "fast"


def uncalibrated_reason(config) -> str | None:
    """Why the p_2m a localizer configuration writes is not calibrated, or None when it is (as far
    as the table can tell): the committed tables are fitted on the correlation aligner's evidence,
    so another aligner's p_2m comes from its coarse and query features alone (:data:`MISSING`)."""
    # ecc refines a correlation seed and carries its evidence (the seed's level states)
    if config.calibration != "auto" or config.aligner.name in ("correlation", "ecc"):
        return None
    return (f"the {family_of(config)} p_2m table was fitted on the correlation aligner's evidence; aligner "
            f"'{config.aligner.name}' lacks its fine-stage features, so this p_2m is not calibrated and the "
            f"integrity metrics describe an uncalibrated score")


def _stamp(path) -> tuple[int, int] | None:
    """(mtime, size) of a table file, part of the tables' cache key: a table refitted under its name
    in this process (a notebook re-running eval/fit_p2m.py, then evaluate) was served from the cache."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _load(path: str, stamp: tuple[int, int] | None = None) -> P2MModel:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"p_2m table not found: {p} (fit it with eval/fit_p2m.py, or set "
                          "calibration=none)")
    return P2MModel.from_dict(load_config_json(p), where=str(p))


def estimates_p_2m(config) -> bool:
    """Whether a localizer configuration (a ``LocalizerConfig`` or its mapping, as config.json holds
    it) estimates p_2m: every ``calibration`` but ``none``, under which p_2m is not written."""
    name = config.get("calibration", "auto") if isinstance(config, Mapping) else config.calibration
    return name != "none"


def table_paths(config) -> tuple[Path | None, Path | None]:
    """(the p_2m table, the area correction) files a localizer configuration uses: the family's
    committed pair for ``auto``, the named table alone (used as it is) for a path, none for ``none``."""
    if not estimates_p_2m(config):
        return None, None
    name = config.calibration
    if name == "auto":
        fam = family_of(config)
        return CALIBRATION_DIR / f"{fam}.json", CALIBRATION_DIR / f"{fam}_area.json"
    return Path(name), None


def load_model(config) -> P2MModel | None:
    """The table ``config.calibration`` names (None for ``none``); loaded once per path and file
    version (its modification time and size)."""
    path, _ = table_paths(config)
    return None if path is None else _load(str(path), _stamp(path))


def search_scale(window) -> float:
    """``log10`` of the searched raster's area over twice :data:`WINDOW_KM2`, 0 below it: a
    window with a margin, or a somewhat larger one, keeps the table as it was fitted."""
    x0, y0, x1, y1 = window.frame.bounds
    return math.log10(max((x1 - x0) * (y1 - y0) / 1e6 / (2.0 * WINDOW_KM2), 1.0))


@dataclass(frozen=True)
class AreaCorrection:
    """``p -> min(p, sigmoid(logit(p) (1 + slope L) + shift L))`` with ``L`` the
    :func:`search_scale`: identity in a window, and it only ever lowers p_2m."""

    slope: float
    shift: float
    meta: dict = field(default_factory=dict)

    def __call__(self, p: float, scale: float) -> float:
        if scale <= 0.0 or p <= 0.0:
            return p
        q = min(max(p, 1e-6), 1.0 - 1e-6)
        z = math.log(q / (1.0 - q)) * max(1.0 + self.slope * scale, 0.0) + self.shift * scale
        return min(p, 1.0 / (1.0 + math.exp(-z)))

    def to_dict(self) -> dict:
        return {"slope": self.slope, "shift": self.shift, "meta": self.meta}

    @classmethod
    def from_dict(cls, d: Mapping, *, where: str = "table") -> "AreaCorrection":
        try:
            slope, shift = float(d["slope"]), float(d["shift"])
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"{where}: area correction needs numbers 'slope' and 'shift' ({e})") from None
        if not (math.isfinite(slope) and math.isfinite(shift)):
            raise ConfigError(f"{where}: area correction 'slope' / 'shift' must be finite")
        return cls(slope, shift, dict(d.get("meta", {})))


@functools.lru_cache(maxsize=8)
def _load_area(path: str, stamp: tuple[int, int] | None = None) -> AreaCorrection | None:
    p = Path(path)
    if not p.is_file():
        return None  # a family without whole-map tuning rows: no correction
    return AreaCorrection.from_dict(load_config_json(p), where=str(p))


def load_area_correction(config) -> AreaCorrection | None:
    """The family's area correction, beside its table (None for ``calibration=none`` or a
    table given by path, which is used as it is)."""
    _, path = table_paths(config)
    return None if path is None else _load_area(str(path), _stamp(path))


def slide_cap(features: Mapping[str, float], cap_m: float = SLIDE_CAP_M) -> float:
    """Upper bound of p_2m from how far the score stays at its peak along the heading.

    ``along_m`` is the rms along-heading spread of the placements scoring within 0.03 of the
    peak; for a plateau of length L it is L / sqrt(12). A pose on such a plateau is one of
    about L / 4 m equally good placements (a 2 m radius covers 4 m of it), so it cannot be
    more probable than ``cap_m / L``. The fitted tables barely use ``along_m`` (long plateaus
    are rare on the tuning seeds), so a road the query sees as uniform needs this rule.
    ``cap_m`` is the table's ``slide_cap_m``, chosen by eval/fit_p2m.py on the tuning rows
    out of fold: the smallest constant whose calibration is as good as the best one's.
    """
    length = 2.0 * math.sqrt(3.0) * max(float(features.get("along_m", 0.0)), 1e-6)
    return min(1.0, cap_m / length)


def slide_caps(along_m, cap_m: float = SLIDE_CAP_M) -> np.ndarray:
    """:func:`slide_cap` of each value of ``along_m`` (an array of rows)."""
    return np.array([slide_cap({"along_m": float(a)}, cap_m) for a in np.ravel(along_m)])


def _coherent(answer: Pose2D, p_answer: float, hyps: list[tuple[Pose2D, float, float]]
              ) -> tuple[float, list]:
    """(p of the answer, hypotheses) from (pose, model p, score gap to the answer) runners-up.

    Far-apart poses only (more than 2 m or 20 deg from the answer and from each other), best
    first, at most MAX_HYPOTHESES. They are mutually exclusive, so: a runner-up that ties the
    answer (score within TIE_GAP) leaves the answer at most 1 / (1 + ties); no hypothesis is
    more probable than the answer; and the hypotheses share what the answer leaves, so the
    set sums to at most 1 + SUM_TOLERANCE.
    """
    from .predictions import Hypothesis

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


def assess(result, window, config):
    """``result`` with its ``p_2m`` and ``hypotheses`` filled (a new LocalizationResult).

    Broken evidence (NaN score surface, an empty query) turns the result into a declined
    one with the reason and p_2m 0.
    """
    model = load_model(config)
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
    area = load_area_correction(config)
    scale = search_scale(window) if area is not None else 0.0
    if scale > 0.0:
        # monotone and only lowering: hypotheses stay at most the answer, their sum shrinks
        p = area(p, scale)
        hyps = [replace(h, p_2m=float(area(h.p_2m, scale))) for h in hyps]
    return replace(result, p_2m=p, hypotheses=tuple(hyps))
