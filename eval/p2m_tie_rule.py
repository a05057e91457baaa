"""Tuning-seed check of the hypothesis tie rule (eval/results/p2m_notes.md).

    PYTHONPATH=. .venv/bin/python eval/p2m_tie_rule.py

Localizes tuning sets of eval/fit_p2m.py (seeds < 100; datasets cached under runs/p2m) and
scores the answer's p_2m under three rules: the model alone (bounded by its slide cap, as the
localizer bounds it), a cap of 1 / (1 + ties) counting only ties on the local surface (slide,
flip), and the cap counting every tie (the default).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from bevclassic import integrity
from bevclassic.integrity.tables import _load
from bevclassic.metrics import ece

import _common
from _common import REPO
from fit_p2m import SETS, build, default_data

NAMES = ("synth_noisy_s12", "synth_hard_s14", "holland_noisy_s1")


def main() -> int:
    from _common import setup_process

    setup_process()
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    model = _load(str(integrity.CALIBRATION_DIR / "fast.json"))
    loc = Localizer(resolve("fast", {"calibration": "none"})[1])
    out = {"model alone": [], "local ties": [], "all ties": []}
    hits = []
    for spec in SETS["fast"]:
        if spec[0] not in NAMES:
            continue
        ds = Dataset(build(spec, Path(default_data()), REPO / "runs" / "p2m"))
        for s in ds.samples:
            r = loc.localize_sample(ds, s)
            ev = integrity.evidence(r, ds.load_window(s)[0])
            pose = integrity.best_pose(r)
            if not ev.features:
                continue
            p = model.p_bounded(ev.features)
            local = sum(1 for h in ev.hypotheses if h[1] in ("slide", "flip") and h[3] >= -integrity.TIE_GAP)
            pa, _ = integrity._coherent(pose, p, [(h[0], model.p(h[2]), h[3]) for h in ev.hypotheses])
            out["model alone"].append(p)
            out["local ties"].append(min(p, 1.0 / (1 + local)))
            out["all ties"].append(pa)
            hits.append(float(pose.distance(s.pose) <= 2.0))
    y = np.array(hits)
    print(f"{len(y)} poses of {', '.join(NAMES)}, {y.mean():.3f} within 2 m")
    rows = []
    for k, v in out.items():
        p = np.array(v)
        sel = p >= 0.9
        rows.append((k, ece(p, y), np.mean((p - y) ** 2), sel.mean(), y[sel].mean() if sel.any() else None))
    print("\n".join(_common.markdown_table(
        ["rule", _common.Column("ECE", fmt=".3f"), _common.Column("Brier", fmt=".3f"),
         _common.Column("coverage at 0.9", fmt=lambda v: _common.pct(v, 0, " %")),
         _common.Column("precision at 0.9", fmt=lambda v: _common.pct(v, 1, " %"))], rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
