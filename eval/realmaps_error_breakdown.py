"""Break down the errors of a finished ``bench_realmaps.py --localize`` run.

The prose of ``eval/results/realmaps_localization_notes.md`` quotes these numbers: how many
queries were declined, whether the 1-10 m errors run along the road or across it, how many
misses beyond 10 m are slides along the road with the right heading (mod 180 deg), and how
drivable the missed Holland Village queries are.

Usage (after the benchmark, which leaves its datasets and runs under ``--work``)::

    .venv/bin/python eval/realmaps_error_breakdown.py --work runs/realmaps
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from bevclassic.dataset import Dataset
from bevclassic.geometry import angle_diff
from bevclassic.predictions import read_predictions

import _common

MAPS = ("av2-pit", "nuscenes-onenorth", "nuscenes-hollandvillage", "lanelet2-karlsruhe", "osm-helsinki",
        "synthetic-town")
# A miss beyond 10 m counts as a slide along the road when it stays within this distance
# of the true road axis (the line through the true pose along its heading) ...
SLIDE_ACROSS_M = 2.0
# ... and its heading is within this angle of the truth, modulo 180 deg.
SLIDE_HEADING_DEG = 3.0


def _errors(pred, sample) -> tuple[float, float, float, float] | None:
    """(distance, |along|, |across|, heading error mod 180 in degrees) of a prediction in the
    true pose's frame (along = its heading), or None if the localizer declined."""
    if pred is None or not pred.ok or pred.pose is None:
        return None
    truth = sample.pose
    ((along, across),) = truth.inverse().transform(np.array([pred.pose.xy]))
    dyaw = abs(angle_diff(pred.pose.yaw, truth.yaw))
    return math.hypot(along, across), abs(along), abs(across), math.degrees(min(dyaw, math.pi - dyaw))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/realmaps", help="the benchmark's --work directory")
    ap.add_argument("--samples", type=int, default=200)
    args = ap.parse_args(argv)
    _common.setup_process()
    work = Path(args.work)
    rows = []
    for name in MAPS:
        for level in ("clean", "noisy"):
            run = work / "runs" / f"{name}_{level}_fast"
            data = work / "data" / f"{name}_{level}_n{args.samples}"
            if not (run / "predictions.jsonl").is_file():
                continue
            preds, ds = read_predictions(run / "predictions.jsonl"), Dataset(data)
            declined, along, across, far, slides = 0, [], [], 0, 0
            for sample in ds:
                e = _errors(preds.get(sample.id), sample)
                if e is None:
                    declined += 1
                    continue
                dist, a, c, dyaw = e
                if 1.0 < dist <= 10.0:
                    along.append(a)
                    across.append(c)
                elif dist > 10.0:
                    far += 1
                    slides += c < SLIDE_ACROSS_M and dyaw < SLIDE_HEADING_DEG
            med = f"{np.median(along):.1f} / {np.median(across):.1f}" if along else "-"
            rows.append((name, level, declined, len(along), med, far, slides))
    R = "right"
    print("\n".join(_common.markdown_table(
        ["map", "level", _common.Column("declined", align=R), _common.Column("1-10 m errors", align=R),
         "median along / across m", _common.Column("misses > 10 m", align=R),
         _common.Column("of them slides", align=R)], rows)))

    data = work / "data" / f"nuscenes-hollandvillage_noisy_n{args.samples}"
    run = work / "runs" / "nuscenes-hollandvillage_noisy_fast"
    if (run / "predictions.jsonl").is_file():
        preds, ds = read_predictions(run / "predictions.jsonl"), Dataset(data)
        missed, others = [], []
        for sample in ds:
            q = ds.load_query(sample)
            drivable = q.layers[list(q.classes).index("drivable_area")] > 0.5
            share = float(drivable[q.valid].mean()) if q.valid.any() else 0.0
            e = _errors(preds.get(sample.id), sample)
            (others if e is not None and e[0] <= 10.0 else missed).append(share)
        print(f"\nnoisy Holland Village, drivable share of the observed query: misses (> 10 m or declined) "
              f"n={len(missed)} median {np.median(missed):.2f}; the others n={len(others)} median "
              f"{np.median(others):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
