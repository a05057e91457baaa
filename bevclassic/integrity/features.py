"""The evidence p_2m is computed from (:func:`evidence`): features of the query, the coarse and the fine
stage, a local score surface of the answer's own and the far look-alikes, for the answer and each runner-up
(see :mod:`bevclassic.integrity`)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import Pose2D, wrap_angle

__all__ = ["FEATURES", "MISSING", "Evidence", "LocalSurface", "evidence", "local_surface", "best_pose"]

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
    from ..alignment._search import common_classes, query_at, rotated_canvas_frame, valid_radius_m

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
    from ..ncc import MapSpectrum, joint_ncc
    from ..alignment._search import class_canvas, rotate_queries

    classes, layers, valid, qframe, canvas = prep
    t, m = rotate_queries(layers, valid, qframe, list(yaws), canvas)
    h = canvas.bounds[2] + radius_m
    mlayers, _known, frame = class_canvas(window, classes, (x - h, y - h, x + h, y + h), qframe.resolution)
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
        if q is None:  # (a Pose2D is finite: its constructor refuses NaN and infinities)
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

    Each rival comes as ``(pose, score, "coarse", latest_gap)``, the last its own latest-frame
    gap seen from it (its latest score minus the answer's; its ``score - local_peak`` with
    one frame; None where the latest frame was not measured there).
    """
    rivals = []
    for q in _coarse_rival_poses(result, pose):
        score, at = _peak_near(prep, window, q.x, q.y, _yaws_around(q.yaw), RIVAL_SEARCH_M)
        if math.isfinite(score) and _differs(at, pose):
            rivals.append((at, score))
    out = {}
    if rivals:
        out["coarse_gap"] = float(np.clip(local_peak - max(s for _, s in rivals), -1.0, 1.0))
    lprep = _prepared(result.latest, window) if result.latest is not None else None
    if lprep is None:
        if "coarse_gap" in out:
            out["latest_gap"] = out["coarse_gap"]
        return out, [(p, s, "coarse", float(np.clip(s - local_peak, -1.0, 1.0))) for p, s in rivals]
    here, _ = _peak_near(lprep, window, pose.x, pose.y, (pose.yaw,), NEAR_M)
    if not math.isfinite(here):
        return out, [(p, s, "coarse", None) for p, s in rivals]
    out["latest_drop"] = float(np.clip(local_peak - here, -1.0, 1.0))
    there = [_peak_near(lprep, window, p.x, p.y, (p.yaw,), NEAR_M)[0] for p, _ in rivals]
    seen = [t for t in there if math.isfinite(t)]
    if seen:
        out["latest_gap"] = float(np.clip(here - max(seen), -1.0, 1.0))
    return out, [(p, s, "coarse", float(np.clip(t - here, -1.0, 1.0)) if math.isfinite(t) else None)
                 for (p, s), t in zip(rivals, there)]


def _final_states(alignment) -> list[tuple[Pose2D, float]]:
    """The refined hypotheses of an alignment at its last level (pose, score), best first."""
    from ..alignment.correlation import level_states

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
    for p, score, src, lgap in far_rivals:
        gap = score - feats["local_peak"]
        if gap < -HYPOTHESIS_GAP:
            continue
        lgap = MISSING["latest_gap"] if lgap is None else lgap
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
