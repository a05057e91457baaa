"""The format document's metrics, computed from ``samples.jsonl`` + ``predictions.jsonl``.

Anyone can re-score a run with :func:`score_files` (nothing here looks at a
localizer's internals). Definitions, per ``dataset-format.md``:

* top-1x1: the predicted ``cell`` equals the grid cell holding the true position;
  top-3x3: it lies within one row and one column of it. The grid is the sample's
  ``window`` (default: the whole map) cut into ``grid_cells x grid_cells`` cells,
  row 0 north, column 0 west; a point on the window's east/south far edge belongs
  to the last cell. The coarse answer is scored whenever ``cell`` is present
  (even if the fine stage declined); a missing ``cell`` is a miss.
* Recall@d: fraction of all scored samples with ``ok`` true, a ``pose``, and
  ``hypot(dx, dy) <= d`` metres, d in 1, 2, 5, 10. Scaled recall: Recall at
  ``d * 200 / 30``. Heading recall@a: ``|wrap(yaw - true_yaw)| <= a`` degrees,
  a in 1, 3, 5. A failure (``ok`` false, no pose, or no prediction line) is a
  miss at every threshold.
* Splits: overall; day = not night; night; rain (``context`` booleans, missing =
  false).
* Median errors (toolkit addition): median position error (m) and heading error
  (deg) over the samples with an ``ok`` pose.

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

from .dataset import Dataset, Prediction, Sample, read_predictions
from .geometry import angle_diff
from .grid import SearchGrid

__all__ = ["RECALL_M", "SCALE", "HEADING_DEG", "SPLITS", "SampleScore", "score_sample", "aggregate",
           "score", "score_files"]

RECALL_M: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0)
SCALE = 200.0 / 30.0
HEADING_DEG: tuple[float, ...] = (1.0, 3.0, 5.0)
SPLITS: tuple[str, ...] = ("overall", "day", "night", "rain")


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
                "offset_m": self.offset_m, "time_s": self.time_s}


def score_sample(sample: Sample, grid: SearchGrid, pred: Prediction | None) -> SampleScore:
    """Score one sample (which must carry a ground-truth pose) against its prediction."""
    truth = sample.pose
    true_cell = grid.cell_of(truth.xy) if grid.contains(truth.xy) else None
    cx = (grid.window[0] + grid.window[2]) / 2
    cy = (grid.window[1] + grid.window[3]) / 2
    offset = math.hypot(truth.x - cx, truth.y - cy)
    cell = pred.cell if pred is not None else None
    ok = bool(pred is not None and pred.ok and pred.pose is not None)
    err = yaw = math.inf
    if ok:
        err = math.hypot(pred.pose.x - truth.x, pred.pose.y - truth.y)
        yaw = math.degrees(abs(angle_diff(pred.pose.yaw, truth.yaw)))
    return SampleScore(sample.id, sample.night, sample.rain, true_cell,
                       tuple(cell) if cell is not None else None, ok, err, yaw, offset,
                       float(pred.time_s) if pred is not None else 0.0)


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
    return out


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
        (``n_unscored``: samples without a ground-truth pose).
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
    return metrics, per


def score_files(dataset_dir: str | Path, predictions_path: str | Path, *,
                ids: Iterable[str] | None = None) -> dict:
    """Re-score a run from its files: ``bevclassic``-independent inputs only."""
    ds = Dataset(dataset_dir)
    metrics, _ = score(ds, read_predictions(predictions_path), ids=ids)
    return metrics
