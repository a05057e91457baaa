"""Fit the whole-map correction of p_2m (bevclassic/calibration/fast_area.json) on tuning towns.

The p_2m table (``eval/fit_p2m.py``) is fitted on queries searched in 500 m windows. This
searches whole synthetic towns of 4-25 km2 (no window, the place search from
``place_search_min_km2``) with the table as it is, and fits
``integrity.AreaCorrection``: ``logit(p) (1 + slope L) + shift L``, ``L`` the
``integrity.search_scale`` of the map, by maximum likelihood of "within 2 m".

Reproduce (tuning seeds < 100 only; ``--report`` scores the committed correction on seeds >= 100)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/fit_p2m_area.py --work /tmp/p2m_area
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/fit_p2m_area.py --work /tmp/p2m_area --report \\
        --out eval/results/p2m_area.md
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: (seed, town side m, queries): the city tuning towns of city_scale_notes.md
TUNING = [(7, 2000, 40), (8, 5000, 30), (9, 5000, 40), (20, 5000, 40), (21, 3000, 40), (22, 2000, 40)]
#: held-out towns, never tuned on
REPORT = [(500, 2000, 20), (501, 3000, 20), (502, 5000, 20)]


def _rows(work: Path, towns) -> list[dict]:
    """Each town searched as a whole with the window-fitted table: p_2m, error, search scale."""
    from _common import setup_process

    setup_process()
    from bevclassic import integrity
    from bevclassic.dataset import Dataset
    from bench_city import whole_map_grid
    from bevclassic.localizer import Localizer, load_inputs
    from bevclassic.presets import preset
    from bevclassic.synth import write_dataset

    cfg = preset("fast")
    # the table by path: the localizer then applies no area correction
    cfg["calibration"] = str(integrity.CALIBRATION_DIR / "fast.json")
    loc = Localizer(cfg)
    out = []
    for seed, size, n in towns:
        d = work / f"town{size}_s{seed}"
        if not (d / "samples.jsonl").is_file() or sum(1 for _ in open(d / "samples.jsonl")) < n:
            write_dataset(d, seed=seed, samples=n, level="noisy", town_size_m=float(size), overwrite=True)
        ds = Dataset(d)
        samples = list(ds)[:n]
        full = ds.load_map(samples[0].map)
        x0, y0, x1, y1 = full.frame.bounds
        whole = whole_map_grid(full.frame.bounds)
        view = loc.retriever.view(loc.retriever.prepare_map(full), whole)
        scale = integrity.search_scale(full)
        for s in samples:
            inputs, history = load_inputs(ds, s)
            r = loc.localize(inputs, full, whole, index=view, history=history)
            err = math.hypot(r.pose.x - s.pose.x, r.pose.y - s.pose.y) if r.ok and r.pose is not None else math.inf
            out.append({"id": s.id, "seed": seed, "km2": (x1 - x0) * (y1 - y0) / 1e6, "scale": scale,
                        "p": float(r.p_2m), "err": err})
        print(f"[fit_p2m_area] town {size} m seed {seed}: {n} queries", file=sys.stderr, flush=True)
    return out


def _fit(rows) -> tuple[float, float, float, float]:
    """(slope, shift, nll before, nll after) by maximum likelihood."""
    from scipy.optimize import minimize

    from bevclassic.metrics import WITHIN_M

    p = np.clip([r["p"] for r in rows], 1e-6, 1 - 1e-6)
    z, L = np.log(p / (1 - p)), np.array([r["scale"] for r in rows])
    y = np.array([r["err"] <= WITHIN_M for r in rows], float)

    def nll(theta):
        slope, shift = theta
        q = 1.0 / (1.0 + np.exp(-(z * np.maximum(1.0 + slope * L, 0.0) + shift * L)))
        q = np.clip(q, 1e-9, 1 - 1e-9)
        return -float(np.mean(y * np.log(q) + (1 - y) * np.log(1 - q)))

    res = minimize(nll, np.zeros(2), method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-7})
    return float(res.x[0]), float(res.x[1]), nll(np.zeros(2)), float(res.fun)


def _metrics(ps, errs) -> dict:
    from bevclassic.metrics import WITHIN_M, ece

    ps, errs = np.asarray(ps, float), np.asarray(errs, float)
    y = (errs <= WITHIN_M).astype(float)
    hi = ps >= 0.9
    return {"n": len(ps), "within_2m": float(y.mean()), "ece": ece(ps, y),
            "cov90": float(hi.mean()), "prec90": float(y[hi].mean()) if hi.any() else float("nan"),
            "sure_wrong": int(np.sum(hi & (errs > 10.0))), "max_p_off": float(ps[y == 0].max(initial=0.0))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=REPO / "runs" / "p2m_area", help="town datasets (reused)")
    ap.add_argument("--report", action="store_true", help="score the committed correction on held-out towns")
    ap.add_argument("--out", default="-", help="markdown report (with --report)")
    a = ap.parse_args(argv)
    # a 5 km town at 0.5 m/px is a 3 GB raster, above the library's default limit (as bench_city.py)
    os.environ.setdefault("BEVCLASSIC_MAX_RASTER_MB", "4096")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bevclassic import integrity

    path = integrity.CALIBRATION_DIR / "fast_area.json"
    if not a.report:
        rows = _rows(a.work, TUNING)
        slope, shift, before, after = _fit(rows)
        corr = integrity.AreaCorrection(slope, shift)
        ps = [r["p"] for r in rows]
        errs = [r["err"] for r in rows]
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
        meta = {"command": "OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/fit_p2m_area.py",
                "commit": commit, "towns": TUNING, "n": len(rows), "nll": [before, after],
                "tuning_before": _metrics(ps, errs),
                "tuning_after": _metrics([corr(p, r["scale"]) for p, r in zip(ps, rows)], errs),
                "fitted": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        path.write_text(json.dumps(integrity.AreaCorrection(slope, shift, meta).to_dict(), indent=1) + "\n")
        print(json.dumps({"slope": slope, "shift": shift, **meta}, indent=1))
        return 0
    corr = integrity.AreaCorrection.from_dict(json.loads(path.read_text()), where=str(path))
    rows = _rows(a.work, REPORT)
    lines = ["# p_2m of whole-map queries, with and without the area correction", "",
             "Reproduce (from the repository root):", "", "```",
             f"OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/fit_p2m_area.py --work {a.work} --report --out {a.out}",
             "```", "",
             f"Correction: slope {corr.slope:.4f}, shift {corr.shift:.4f}, fitted on tuning towns {corr.meta.get('towns')} "
             f"at {corr.meta.get('commit', '?')[:7]}. Held-out noisy towns (seed, side m, queries): {REPORT}, each "
             "searched as a whole (no window), preset `fast`. Sure and wrong = p_2m >= 0.9 and > 10 m off.", "",
             "| towns | p_2m | n | within 2 m % | ECE | cov@0.9 % | prec@0.9 % | sure and wrong | max p_2m > 2 m off |",
             "|---|---|---|---|---|---|---|---|---|"]
    groups = [(f"{size} m (seed {seed})", [r for r in rows if r["seed"] == seed]) for seed, size, _ in REPORT]
    groups.append(("all", rows))
    for name, rs in groups:
        errs = [r["err"] for r in rs]
        for label, ps in (("table", [r["p"] for r in rs]), ("+ area correction", [corr(r["p"], r["scale"]) for r in rs])):
            m = _metrics(ps, errs)
            lines.append(f"| {name} | {label} | {m['n']} | {100 * m['within_2m']:.1f} | {m['ece']:.3f} | "
                         f"{100 * m['cov90']:.1f} | {100 * m['prec90']:.1f} | {m['sure_wrong']} | {m['max_p_off']:.3f} |")
    text = "\n".join(lines) + "\n"
    if a.out == "-":
        print(text)
    else:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
