"""The format document's metrics, computed from ``samples.jsonl`` + ``predictions.jsonl``.

Anyone can re-score a run with :func:`score_files` (nothing here looks at a
localizer's internals). Definitions, per ``dataset-format.md``:

* top-1x1: the predicted ``cell`` equals the grid cell holding the true position;
  top-3x3: it lies within one row and one column of it. The grid is the sample's
  ``window`` (default: the whole map) cut into ``grid_cells x grid_cells`` cells,
  row 0 north, column 0 west; a point on the window's east/south far edge belongs
  to the last cell. The coarse answer is scored whenever ``cell`` is present
  (even if the fine stage declined); a missing ``cell`` is a miss, one outside the grid
  an error naming its predictions.jsonl line (as is, in :func:`score_files`, an id the
  dataset does not hold: predictions of another dataset are not all misses).
* Recall@d: fraction of all scored samples with ``ok`` true, a ``pose``, and
  ``hypot(dx, dy) <= d`` metres, d in 1, 2, 5, 10. Scaled recall: Recall at
  ``d * 200 / 30``. Heading recall@a: ``|wrap(yaw - true_yaw)| <= a`` degrees,
  a in 1, 3, 5. A failure (``ok`` false, no pose, or no prediction line) is a
  miss at every threshold.
* Splits: overall; day = not night; night; rain (``context`` booleans, missing =
  false).
* Median errors (toolkit addition): median position error (m) and heading error
  (deg) over the samples with an ``ok`` pose.
* Integrity (only where predictions carry ``p_2m``; absent, not zero, otherwise):
  expected calibration error of ``p_2m`` against "the written pose is within 2 m"
  over 10 equal-width bins weighted by count (:func:`reliability_bins`), over the
  samples whose prediction carries ``p_2m``; for t in 0.5, 0.9, 0.99 the coverage
  (fraction of all scored samples with ``p_2m >= t``) and precision (fraction of
  those within 2 m); and "sure and wrong", the count with ``p_2m >= 0.9`` more than
  10 m off. A declined sample that still writes a pose is judged on that pose (the
  format lets it carry its best pose and a low ``p_2m``); one without a pose is not
  within 2 m.

Scored samples: those with a ground-truth ``pose``, restricted to ``ids`` when
given (a ``--limit`` run scores the samples it was asked to run). Fractions are in
[0, 1]; ``None`` when a split is empty.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from .dataset import Dataset, Sample
from .predictions import Prediction, read_predictions
from .errors import InputError
from .geometry import Pose2D, angle_diff
from .grid import SearchGrid

__all__ = ["RECALL_M", "SCALE", "HEADING_DEG", "SPLITS", "P_THRESHOLDS", "ECE_BINS", "SampleScore",
           "score_sample", "aggregate", "integrity", "reliability_bins", "ece", "ece_if_calibrated",
           "coverage_precision_curve",
           "score", "score_files", "iou", "iou_counts"]

RECALL_M: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0)
SCALE = 200.0 / 30.0
HEADING_DEG: tuple[float, ...] = (1.0, 3.0, 5.0)
SPLITS: tuple[str, ...] = ("overall", "day", "night", "rain")
P_THRESHOLDS: tuple[float, ...] = (0.5, 0.9, 0.99)
ECE_BINS = 10
#: the event p_2m gives the probability of: a pose within this distance of the truth (also R@2 m)
WITHIN_M = 2.0
#: a pose this far off with p_2m >= 0.9 is "sure and wrong"
SURE_P, WRONG_M = 0.9, 10.0


@dataclass(frozen=True)
class SampleScore:
    """Per-sample outcome (what every aggregate is built from)."""

    id: str
    night: bool
    rain: bool
    true_cell: tuple[int, int] | None
    cell: tuple[int, int] | None
    ok: bool
    error_m: float        # inf when there is no ok pose
    yaw_error_deg: float  # inf when there is no ok pose
    offset_m: float       # distance of the truth from the window centre (perturbation magnitude)
    time_s: float
    p_2m: float | None = None  # the prediction's p_2m (None when it wrote none)
    #: error of the written pose even when declined (inf without a pose): what p_2m is about
    pose_error_m: float = math.inf
    truth: Pose2D | None = None
    #: the prediction's hypotheses (other poses it could not rule out), best first
    hypotheses: tuple = ()
    #: the sample named a search window (its prior); False: searched over its whole map, where ``offset_m`` is the
    #: truth's distance from the map's centre, no prior's error
    windowed: bool = True

    @property
    def hypothesis_within_2m(self) -> bool:
        """Some hypothesis lies within 2 m of the truth (the answer may still be wrong)."""
        t = self.truth
        return t is not None and any(math.hypot(h.pose.x - t.x, h.pose.y - t.y) <= WITHIN_M
                                     for h in self.hypotheses)

    @property
    def within_2m(self) -> bool:
        return self.pose_error_m <= WITHIN_M

    @property
    def top1(self) -> bool:
        return self.cell is not None and self.true_cell is not None and self.cell == self.true_cell

    @property
    def top3(self) -> bool:
        return (self.cell is not None and self.true_cell is not None
                and SearchGrid.cells_within(self.cell, self.true_cell, 1))

    def to_dict(self) -> dict:
        f = (lambda v: None if not math.isfinite(v) else v)
        return {"id": self.id, "night": self.night, "rain": self.rain,
                "true_cell": list(self.true_cell) if self.true_cell else None,
                "cell": list(self.cell) if self.cell else None, "ok": self.ok,
                "error_m": f(self.error_m), "yaw_error_deg": f(self.yaw_error_deg),
                "offset_m": self.offset_m, "time_s": self.time_s, "p_2m": self.p_2m,
                "pose_error_m": f(self.pose_error_m)}


def iou_counts(pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None = None) -> tuple[int, int]:
    """(intersection, union) pixel counts of two boolean masks, counted inside ``region`` (default:
    everywhere): IoUs pooled over samples sum these (or stack the masks, :func:`iou`)."""
    pred, gt = np.asarray(pred, bool), np.asarray(gt, bool)
    both, either = pred & gt, pred | gt
    if region is not None:
        region = np.asarray(region, bool)
        both, either = both & region, either & region
    return int(both.sum()), int(either.sum())


def iou(pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None = None, *,
        empty: float = float("nan")) -> float:
    """Intersection over union of two boolean masks, counted inside ``region`` (default:
    everywhere); ``empty`` when the union is empty there. Pool several samples by stacking them.
    """
    both, union = iou_counts(pred, gt, region)
    return float(both / union) if union else float(empty)


def score_sample(sample: Sample, grid: SearchGrid, pred: Prediction | None) -> SampleScore:
    """Score one sample (which must carry a ground-truth pose) against its prediction."""
    truth = sample.pose
    if pred is not None and pred.cell is not None and not (0 <= pred.cell[0] < grid.rows
                                                          and 0 <= pred.cell[1] < grid.cols):
        # [-1, c] would count as a top-3x3 hit next to row 0; a 1-based cell as a plain miss
        file, line = pred.source or (None, None)
        raise InputError(f"cell {list(pred.cell)} is outside the sample's {grid.rows} x {grid.cols} grid "
                         f"(rows and columns count from 0, row 0 north)", file=file, line=line, key="cell")
    true_cell = grid.cell_of(truth.xy) if grid.contains(truth.xy) else None
    cx = (grid.window[0] + grid.window[2]) / 2
    cy = (grid.window[1] + grid.window[3]) / 2
    offset = math.hypot(truth.x - cx, truth.y - cy)
    cell = pred.cell if pred is not None else None
    ok = bool(pred is not None and pred.ok and pred.pose is not None)
    err = yaw = pose_err = math.inf
    if pred is not None and pred.pose is not None:
        pose_err = math.hypot(pred.pose.x - truth.x, pred.pose.y - truth.y)
    if ok:
        err = pose_err
        yaw = math.degrees(abs(angle_diff(pred.pose.yaw, truth.yaw)))
    return SampleScore(sample.id, sample.night, sample.rain, true_cell,
                       tuple(cell) if cell is not None else None, ok, err, yaw, offset,
                       float(pred.time_s) if pred is not None else 0.0,
                       pred.p_2m if pred is not None else None, pose_err, truth,
                       tuple(pred.hypotheses) if pred is not None else (), sample.window is not None)


def _fmt_key(d: float) -> str:
    return f"{d:g}"


def aggregate(scores: Sequence[SampleScore]) -> dict:
    """Metrics of one split: fractions in [0, 1] (None when the split is empty)."""
    n = len(scores)
    out: dict = {"n": n, "n_ok": sum(s.ok for s in scores)}
    frac = (lambda k: (k / n) if n else None)
    out["top1x1"] = frac(sum(s.top1 for s in scores))
    out["top3x3"] = frac(sum(s.top3 for s in scores))
    out["recall_m"] = {_fmt_key(d): frac(sum(s.error_m <= d for s in scores)) for d in RECALL_M}
    out["scaled_recall_m"] = {_fmt_key(d): frac(sum(s.error_m <= d * SCALE for s in scores))
                              for d in RECALL_M}
    out["heading_recall_deg"] = {_fmt_key(a): frac(sum(s.yaw_error_deg <= a for s in scores))
                                 for a in HEADING_DEG}
    okd = [s for s in scores if s.ok]
    out["median_error_m"] = float(np.median([s.error_m for s in okd])) if okd else None
    out["median_yaw_error_deg"] = float(np.median([s.yaw_error_deg for s in okd])) if okd else None
    if any(s.p_2m is not None for s in scores):
        out["integrity"] = integrity(scores)
    return out


def _p_arrays(scores: Sequence[SampleScore]) -> tuple[np.ndarray, np.ndarray]:
    """(p_2m, within 2 m) of the samples whose prediction carries p_2m."""
    has = [s for s in scores if s.p_2m is not None]
    return (np.array([s.p_2m for s in has], float).reshape(-1),
            np.array([s.within_2m for s in has], bool).reshape(-1))


def reliability_bins(p: np.ndarray, hit: np.ndarray, bins: int = ECE_BINS) -> list[dict]:
    """Equal-width bins of ``p`` in [0, 1] (the last one closed): count, mean p, hit rate.

    Parameters
    ----------
    p : (n,) float array of probabilities in [0, 1]
    hit : (n,) bool array, the event ``p`` predicts (here: within 2 m)
    """
    p = np.asarray(p, float)
    hit = np.asarray(hit, bool)
    idx = np.minimum((p * bins).astype(int), bins - 1)
    out = []
    for b in range(bins):
        m = idx == b
        n = int(m.sum())
        out.append({"lo": b / bins, "hi": (b + 1) / bins, "n": n,
                    "mean_p": float(p[m].mean()) if n else None,
                    "hit_rate": float(hit[m].mean()) if n else None})
    return out


def ece(p: np.ndarray, hit: np.ndarray) -> float | None:
    """Expected calibration error of probabilities ``p`` against outcomes ``hit`` over
    :data:`ECE_BINS` equal-width bins, weighted by count (None without samples)."""
    if len(p) == 0:
        return None
    return float(sum(b["n"] * abs(b["mean_p"] - b["hit_rate"]) for b in reliability_bins(p, hit)
                     if b["n"]) / len(p))


def ece_if_calibrated(p: np.ndarray, *, draws: int = 2000, seed: int = 0) -> np.ndarray:
    """ECEs a perfectly calibrated ``p`` would show on as many samples: its sampling noise.

    Each of ``draws`` replays keeps the probabilities and draws every outcome as Bernoulli(``p``), so
    the outcomes match ``p`` exactly in expectation and any ECE left is noise. It grows with the share
    of samples at middling probabilities and shrinks with their number: an observed ECE within these
    values' upper tail (say their 95th percentile) cannot be told from calibrated on this many samples.

    Returns
    -------
    (draws,) float array of the replays' ECEs (empty without samples).
    """
    p = np.asarray(p, float).reshape(-1)
    if not len(p) or draws < 1:
        return np.zeros(0)
    idx = np.minimum((p * ECE_BINS).astype(int), ECE_BINS - 1)  # reliability_bins' bins
    # per bin, |sum of p - hits| is its count times |mean p - hit rate|: the ECE's numerator
    p_sums = np.bincount(idx, weights=p, minlength=ECE_BINS)
    rng = np.random.default_rng(seed)
    out = np.empty(draws)
    block = max(1, min(draws, (1 << 22) // len(p)))  # replays drawn at once: memory stays ~ 32 MB at any n
    for start in range(0, draws, block):
        hits = rng.random((min(block, draws - start), len(p))) < p
        for k, row in enumerate(hits):
            out[start + k] = np.abs(p_sums - np.bincount(idx[row], minlength=ECE_BINS)).sum() / len(p)
    return out


def integrity(scores: Sequence[SampleScore]) -> dict:
    """The format document's integrity metrics of one split (see the module docstring).

    Returns ``{"n_with_p", "ece", "brier", "at": {"0.5": {"coverage", "precision", "n"}, ...},
    "sure_and_wrong", "reliability": [bin, ...], "with_hypotheses", "misses_in_hypotheses"}``;
    coverage is over all scored samples, precision over those at or above the threshold (None
    when there are none). ``misses_in_hypotheses`` counts samples whose pose is more than 2 m
    off but one of whose hypotheses is within 2 m of the truth.
    """
    n = len(scores)
    p, hit = _p_arrays(scores)
    at = {}
    for t in P_THRESHOLDS:
        sel = p >= t
        k = int(sel.sum())
        at[_fmt_key(t)] = {"n": k, "coverage": (k / n) if n else None,
                           "precision": float(hit[sel].mean()) if k else None}
    sure_wrong = sum(1 for s in scores if s.p_2m is not None and s.p_2m >= SURE_P
                     and not s.pose_error_m <= WRONG_M)
    return {"n_with_p": int(len(p)), "ece": ece(p, hit),
            "brier": float(np.mean((p - hit) ** 2)) if len(p) else None,
            "at": at, "sure_and_wrong": int(sure_wrong), "reliability": reliability_bins(p, hit),
            "with_hypotheses": sum(1 for s in scores if s.hypotheses),
            "misses_in_hypotheses": sum(1 for s in scores if not s.within_2m and s.hypothesis_within_2m)}


def coverage_precision_curve(scores: Sequence[SampleScore]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, coverage, precision) sweeping the p_2m threshold over every distinct value.

    Coverage is over all scored samples; precision is NaN where nothing is covered.
    """
    n = max(len(scores), 1)
    p, hit = _p_arrays(scores)
    ts = np.unique(np.concatenate([p, [0.0, 1.0]]))
    cov = np.array([(p >= t).sum() / n for t in ts])
    prec = np.array([hit[p >= t].mean() if (p >= t).any() else np.nan for t in ts])
    return ts, cov, prec


def _split(scores: Sequence[SampleScore], name: str) -> list[SampleScore]:
    if name == "overall":
        return list(scores)
    if name == "day":
        return [s for s in scores if not s.night]
    if name == "night":
        return [s for s in scores if s.night]
    if name == "rain":
        return [s for s in scores if s.rain]
    raise ValueError(f"unknown split {name!r}")


def score(dataset: Dataset, predictions: Mapping[str, Prediction], *,
          ids: Iterable[str] | None = None) -> tuple[dict, list[SampleScore]]:
    """Score ``predictions`` against ``dataset``'s ground truth.

    Returns
    -------
    metrics : dict
        ``{"splits": {split: aggregate}, "n_samples", "n_predicted", "n_unscored"}``
        (``n_unscored``: samples without a ground-truth pose), and ``n_whole_map`` when some scored samples
        named no window (searched over their whole map: no prior).
    per_sample : list of SampleScore, in dataset order.
    """
    wanted = set(ids) if ids is not None else None
    per: list[SampleScore] = []
    unscored = 0
    for s in dataset.samples:
        if wanted is not None and s.id not in wanted:
            continue
        if s.pose is None:
            unscored += 1
            continue
        per.append(score_sample(s, dataset.grid(s), predictions.get(s.id)))
    metrics = {
        "n_samples": len(per),
        "n_predicted": sum(1 for s in per if s.id in predictions),
        "n_unscored": unscored,
        "thresholds": {"recall_m": list(RECALL_M), "scale": SCALE, "heading_deg": list(HEADING_DEG)},
        "splits": {name: aggregate(_split(per, name)) for name in SPLITS},
    }
    whole = sum(not s.windowed for s in per)
    if whole:  # a key of its own, only then: the windowed runs' metrics.json stay as they were
        metrics["n_whole_map"] = whole
    return metrics, per


def score_files(dataset_dir: str | Path, predictions_path: str | Path, *,
                ids: Iterable[str] | None = None) -> dict:
    """Re-score a run from its files: ``bevclassic``-independent inputs only."""
    ds = Dataset(dataset_dir)
    preds = read_predictions(predictions_path, extra=False)  # the format's keys: 1 KB a line, not 7
    if not preds and len(ds):  # an empty (or truncated to nothing) file would score as all misses
        raise InputError(f"holds no prediction line: all {len(ds)} samples would score as misses",
                         file=predictions_path)
    unknown = predictions_of_no_sample(ds, preds)
    if unknown and ids is None:  # predictions of another dataset would score as all misses
        first = unknown[0]
        raise InputError(f"no sample {first.id!r} in {ds.root / 'samples.jsonl'} ({len(unknown)} of {len(preds)} "
                         f"prediction ids are not in the dataset: predictions of another dataset? ids= scores "
                         f"the samples it names)",
                         file=predictions_path, line=first.source[1] if first.source else None, key="id")
    if unknown:  # a run whose dataset shrank since (eval keeps such lines): ids= says which samples count
        gone = {p.id for p in unknown}
        preds = {k: p for k, p in preds.items() if k not in gone}
    metrics, _ = score(ds, preds, ids=ids)
    return metrics


def predictions_of_no_sample(ds: Dataset, preds: Mapping[str, Prediction]) -> list[Prediction]:
    """The prediction lines whose id names no sample of ``ds``, in file order."""
    known = {s.id for s in ds}
    return sorted((p for k, p in preds.items() if k not in known), key=lambda p: p.source[1] if p.source else 0)
