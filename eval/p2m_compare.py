"""Another p_2m table against the committed one, on the tuning rows of eval/fit_p2m.py.

    git show 1494072:bevclassic/calibration/fast.json > /tmp/fast_s16.json
    PYTHONPATH=. .venv/bin/python eval/p2m_compare.py /tmp/fast_s16.json

Reads the cached feature tables of ``fit_p2m.py``'s sets (``runs/p2m/features``; run ``fit_p2m.py``
first). The other table is applied as it is; the committed one is scored out of fold (``fit_p2m``'s
folds and its chosen l2), so neither is scored on rows it was fitted on, except the other table on its
own sets (marked). The model probabilities bounded by each table's own slide cap, as the localizer
bounds them, before the hypotheses' tie rule. Rows: those of sets the other table was not fitted on,
those it was, and the single-frame synthetic noisy ones.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bevclassic import integrity
from bevclassic.metrics import ece

import _common
from _common import REPO
from fit_p2m import SETS, oof_bounded


def _row(label: str, p: np.ndarray, y: np.ndarray, err: np.ndarray) -> tuple:
    sure = p >= 0.9
    half = p >= 0.5
    return (label, len(p), ece(p, y), half.mean(), y[half].mean() if half.any() else None,
            sure.mean(), y[sure].mean() if sure.any() else None, int((sure & (err > 10.0)).sum()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("other", help="a p_2m table (JSON), e.g. an earlier commit's bevclassic/calibration/fast.json")
    ap.add_argument("--family", default="fast", choices=sorted(SETS))
    ap.add_argument("--work", default=str(REPO / "runs" / "p2m"))
    args = ap.parse_args(argv)
    other_d = json.loads(Path(args.other).read_text())
    other = integrity.P2MModel.from_dict(other_d)
    mine_d = json.loads((integrity.CALIBRATION_DIR / f"{args.family}.json").read_text())
    fitted_on = {s["name"] for s in other_d.get("meta", {}).get("sets", [])}
    tables = []
    for s in SETS[args.family]:
        path = Path(args.work) / "features" / f"{s[0]}.json"
        t = json.loads(path.read_text())
        if t.get("features") != list(integrity.FEATURES):
            raise SystemExit(f"{path}: its columns {t.get('features')} are not this code's features "
                             f"{list(integrity.FEATURES)}; run eval/fit_p2m.py --work {args.work} first")
        tables.append(t)
    # as fit_p2m.py rounds them, so that the out-of-fold fit is the committed one's
    X = np.array([r for t in tables for r in t["rows"]], float).round(6)
    err = np.array([e for t in tables for e in t["errors_m"]], float).round(3)
    y = (err <= 2.0).astype(float)
    groups = [t["set"] for t in tables for _ in t["rows"]]
    p_other = other.bounded(X[:, [integrity.FEATURES.index(f) for f in other.features]])
    p_mine = oof_bounded(X, y, groups, mine_d["meta"]["cv"])
    g = np.array(groups)
    masks = [("rows of sets the other table was not fitted on", ~np.isin(g, list(fitted_on))),
             ("rows of sets it was fitted on (in sample for it)", np.isin(g, list(fitted_on))),
             ("single-frame synthetic noisy", np.array([s.startswith("synth_noisy_s") and "_f" not in s
                                                        for s in groups]))]
    rows = []
    for what, m in masks:
        if m.any():
            rows.append(_row(f"{what}: the other table", p_other[m], y[m], err[m]))
            rows.append(_row(f"{what}: the committed one, out of fold", p_mine[m], y[m], err[m]))
    pct = _common.pct
    print("\n".join(_common.markdown_table(
        ["rows, table", _common.Column("n"), _common.Column("ECE", fmt=".3f"), _common.Column("cov@0.5", fmt=pct),
         _common.Column("prec@0.5", fmt=pct), _common.Column("cov@0.9", fmt=pct),
         _common.Column("prec@0.9", fmt=pct), _common.Column("sure-and-wrong")], rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
