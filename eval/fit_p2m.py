"""Fit the p_2m tables (bevclassic/calibration/<family>.json) on tuning data only.

Reproduce (the lead re-runs this after any change of the fine stage)::

    BEVCLASSIC_DATA=/work/shared/data PYTHONPATH=. .venv/bin/python eval/fit_p2m.py --family fast lidar --workers 2

Tuning data (seeds < 100 only; eval/bench_trust.py reports on seeds >= 100):

* ``fast``: synthetic towns, levels clean / noisy / hard, one frame, and noisy / hard with
  4 and 8 frames (the latest-frame features); ground-truth queries on the real maps
  (``eval/bench_realmaps.py``'s MAPS, built by ``bevclassic.builders.build_from_map``),
  noisy and hard; preset ``fast``.
* ``lidar``: synthetic towns with simulated lidar, noisy and hard; preset ``lidar``.

Each sample is localized with ``calibration=none``; :func:`bevclassic.integrity.evidence`
gives the features of the best pose, the label is "within 2 m of the truth". The fit:
standardised features, L2 logistic regression (the strength picked by grouped
cross-validation over the datasets), then isotonic recalibration on the out-of-fold
logistic probabilities when that measures better (ECE + Brier, out of fold); last, the constant
of ``integrity.slide_cap`` on the same out-of-fold probabilities (``choose_slide_cap``).
Datasets and feature tables are cached under ``runs/p2m`` (``--work``); everything is
deterministic (fixed seeds, fixed folds).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bevclassic import integrity
from bevclassic.metrics import WITHIN_M, ece

REPO = Path(__file__).resolve().parents[1]

#: (name, kind, level, seed, samples, frames); kind "synth", "synth-lidar" or a MAPS name
SETS = {
    "fast": [
        ("synth_clean_s11", "synth", "clean", 11, 25, 1),
        ("synth_noisy_s12", "synth", "noisy", 12, 40, 1),
        ("synth_noisy_s13", "synth", "noisy", 13, 40, 1),
        ("synth_hard_s14", "synth", "hard", 14, 40, 1),
        ("synth_hard_s15", "synth", "hard", 15, 25, 1),
        ("synth_noisy_f4_s16", "synth", "noisy", 16, 25, 4),
        ("synth_hard_f4_s17", "synth", "hard", 17, 30, 4),
        ("synth_noisy_f8_s18", "synth", "noisy", 18, 30, 8),
        ("synth_hard_f8_s19", "synth", "hard", 19, 30, 8),
        ("av2_noisy_s1", "av2-pit", "noisy", 1, 20, 1),
        ("onenorth_noisy_s1", "nuscenes-onenorth", "noisy", 1, 20, 1),
        ("holland_noisy_s1", "nuscenes-hollandvillage", "noisy", 1, 20, 1),
        ("karlsruhe_noisy_s1", "lanelet2-karlsruhe", "noisy", 1, 20, 1),
        ("av2_hard_s2", "av2-pit", "hard", 2, 8, 1),
        ("onenorth_hard_s2", "nuscenes-onenorth", "hard", 2, 8, 1),
        ("holland_hard_s2", "nuscenes-hollandvillage", "hard", 2, 8, 1),
        ("karlsruhe_hard_s2", "lanelet2-karlsruhe", "hard", 2, 8, 1),
        # session 17: single-frame synthetic rows were 80 noisy and 65 hard of the 397
        *[(f"synth_noisy_s{s}", "synth", "noisy", s, 40, 1) for s in range(50, 58)],
        ("synth_hard_s58", "synth", "hard", 58, 40, 1),
        ("synth_hard_s59", "synth", "hard", 59, 40, 1),
    ],
    "lidar": [
        ("lidar_noisy_s21", "synth-lidar", "noisy", 21, 35, 1),
        ("lidar_noisy_s22", "synth-lidar", "noisy", 22, 35, 1),
        ("lidar_hard_s23", "synth-lidar", "hard", 23, 30, 1),
        ("lidar_noisy_s24", "synth-lidar", "noisy", 24, 35, 1),
        ("lidar_hard_s25", "synth-lidar", "hard", 25, 30, 1),
    ],
}
PRESET = {"fast": "fast", "lidar": "lidar"}
L2_GRID = (1e-3, 1e-2, 3e-2, 1e-1, 3e-1)
FOLDS = 5
#: constants of integrity.slide_cap tried; the smallest whose out-of-fold ECE + Brier is within
#: SLIDE_CAP_TOLERANCE of the best is kept (the stricter bound when the rows cannot tell them apart:
#: long uniform roads, which the bound is for, are rare in tuning data)
SLIDE_CAP_GRID = (4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0)
SLIDE_CAP_TOLERANCE = 0.002


def build(spec, data: Path, work: Path) -> Path:
    """The dataset of one set (built once, cached)."""
    from bench_realmaps import dataset_ready

    name, kind, level, seed, samples, frames = spec
    if seed >= 100:
        raise SystemExit(f"{name}: seed {seed} is a reporting seed; tuning uses seeds < 100")
    out = work / "data" / name
    if dataset_ready(out, samples):
        return out
    if kind in ("synth", "synth-lidar"):
        from bevclassic.synth import write_dataset

        write_dataset(out, seed=seed, samples=samples, level=level, frames=frames, overwrite=True,
                      sensors=("lidar",) if kind == "synth-lidar" else ())
    else:
        from bench_realmaps import MAPS
        from bevclassic.builders import build_from_map
        from bevclassic.vector import read_vector_map

        rel, fmt = MAPS[kind]
        build_from_map(read_vector_map(data / rel, fmt), out, samples=samples, level=level, seed=seed,
                       frames=frames, name=kind, overwrite=True)
    return out


def features_of(ds_dir: Path, preset: str, frames: int) -> tuple[list[list[float]], list[float], list[str]]:
    """Localize every sample; (feature rows, pose errors, sample ids)."""
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    ds = Dataset(ds_dir)
    _, cfg = resolve(preset, {"frames": frames, "calibration": "none"})
    loc = Localizer(cfg)
    rows, errs, ids = [], [], []
    cache: dict = {}
    for s in ds.samples:
        r = loc.localize_sample(ds, s)
        key = (s.map, ds.window_bounds(s))
        if key not in cache:
            cache.clear()
            cache[key] = ds.load_window(s)[0]
        ev = integrity.evidence(r, cache[key])
        pose = integrity.best_pose(r)
        if not ev.features or pose is None:
            continue  # no pose: p_2m is 0 by definition, nothing to learn
        rows.append([float(ev.features[k]) for k in integrity.FEATURES])
        errs.append(float(pose.distance(s.pose)))
        ids.append(s.id)
    return rows, errs, ids


def _collect(job):
    spec, data, work, preset, reuse = job
    t0 = time.process_time()
    ds = build(spec, data, work)
    cache = work / "features" / f"{spec[0]}.json"
    code = _code_hash()
    if cache.is_file():
        old = json.loads(cache.read_text())
        if old.get("features") == list(integrity.FEATURES) and (old.get("code") == code or reuse):
            return old
    rows, errs, ids = features_of(ds, preset, spec[5])
    out = {"set": spec[0], "features": list(integrity.FEATURES), "rows": rows, "errors_m": errs, "ids": ids,
           "code": code, "cpu_s": time.process_time() - t0}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(out))
    return out


def fit_score(p: np.ndarray, y: np.ndarray) -> float:
    """What the fit's choices minimise, out of fold: ECE (the format's, ``metrics.ece``) + Brier."""
    return ece(p, y) + float(np.mean((p - y) ** 2))


def out_of_fold(X, y, groups, l2: float, features=integrity.FEATURES) -> np.ndarray:
    """Logistic probabilities of each sample from a model fitted without its fold (on the columns
    ``features`` of ``X``)."""
    ug = sorted(set(groups))
    fold_of = {g: i % FOLDS for i, g in enumerate(ug)}
    folds = np.array([fold_of[g] for g in groups])
    # also split inside each dataset, so that every fold holds every kind of set
    folds = (folds + np.arange(len(y))) % FOLDS
    p = np.zeros(len(y))
    for f in range(FOLDS):
        tr, te = folds != f, folds == f
        m = integrity.fit_model(X[tr], y[tr], features=features, l2=l2)
        p[te] = m.predict(X[te])
    return p


def select_and_fit(X, y, groups, meta: dict) -> tuple[integrity.P2MModel, dict]:
    scores = {}
    for l2 in L2_GRID:
        p = out_of_fold(X, y, groups, l2)
        scores[l2] = (fit_score(p, y), p)
    l2 = min(scores, key=lambda k: scores[k][0])
    p_oof = scores[l2][1]
    p_iso = cross_fitted_isotonic(p_oof, y)
    logistic_score = scores[l2][0]
    iso_score = fit_score(p_iso, y)
    use_iso = iso_score < logistic_score
    cap_m, cap_scores = choose_slide_cap(p_iso if use_iso else p_oof, y, X)
    report = {"l2": l2, "cv_logistic": {"ece": ece(p_oof, y), "brier": float(np.mean((p_oof - y) ** 2))},
              "cv_isotonic": {"ece": ece(p_iso, y), "brier": float(np.mean((p_iso - y) ** 2))},
              "isotonic": bool(use_iso), "slide_cap_m": cap_m, "cv_slide_cap": cap_scores}
    model = integrity.fit_model(X, y, l2=l2, isotonic=p_oof if use_iso else None,
                                meta={**meta, "cv": report}, slide_cap_m=cap_m)
    return model, report


def cross_fitted_isotonic(p_oof: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The isotonic map after the logistic model, judged out of fold: each fold's map is
    fitted on the other folds' out-of-fold logistic probabilities."""
    folds = np.arange(len(y)) % FOLDS
    p_iso = np.zeros(len(y))
    for f in range(FOLDS):
        tr, te = folds != f, folds == f
        ix, iy = integrity.isotonic_fit(p_oof[tr], y[tr])
        p_iso[te] = np.interp(p_oof[te], ix, iy)
    return p_iso


def oof_bounded(X, y, groups, cv: dict) -> np.ndarray:
    """Out-of-fold probabilities of a table fitted with ``cv`` (its ``meta["cv"]``: l2, isotonic,
    slide cap) on these rows, bounded as the localizer bounds them."""
    p = out_of_fold(X, y, groups, cv["l2"])
    if cv.get("isotonic"):
        p = cross_fitted_isotonic(p, y)
    along = X[:, integrity.FEATURES.index("along_m")]
    return np.minimum(p, integrity.slide_caps(along, cv.get("slide_cap_m", integrity.SLIDE_CAP_M)))


def choose_slide_cap(p: np.ndarray, y: np.ndarray, X: np.ndarray) -> tuple[float, dict]:
    """(constant, {constant: out-of-fold ECE + Brier}) of integrity.slide_cap for out-of-fold
    probabilities ``p`` of the rows ``X``: the bound applied as the localizer applies it."""
    along = X[:, integrity.FEATURES.index("along_m")]
    scores = {}
    for c in SLIDE_CAP_GRID:
        q = np.minimum(p, integrity.slide_caps(along, c))
        scores[c] = round(fit_score(q, y), 6)
    best = min(scores.values())
    chosen = min(c for c, v in scores.items() if v <= best + SLIDE_CAP_TOLERANCE)
    return chosen, {str(c): v for c, v in scores.items()}


def ablation(tables, fam: str) -> None:
    """Out-of-fold ECE / Brier / coverage and precision at 0.9 / poses > 10 m off at p >= 0.9 and
    the highest p_2m of a pose > 10 m off: all features, all but session 6's, the level-0 ratio."""
    X = np.array([r for t in tables for r in t["rows"]], float)
    err = np.array([e for t in tables for e in t["errors_m"]])
    y = (err <= WITHIN_M).astype(float)
    groups = [t["set"] for t in tables for _ in t["rows"]]
    new = ("coarse_gap", "latest_drop", "latest_gap")  # session 6: far look-alikes, the latest frame
    for name, cols in (("all", list(range(len(integrity.FEATURES)))),
                       ("without far look-alikes / latest frame",
                        [i for i, f in enumerate(integrity.FEATURES) if f not in new]),
                       ("level-0 ratio only", [integrity.FEATURES.index("level0_margin")])):
        p = out_of_fold(X[:, cols], y, groups, 0.03, features=[integrity.FEATURES[i] for i in cols])
        sel = p >= 0.9
        prec = f"{100 * y[sel].mean():.1f} %" if sel.any() else "-"
        print(f"| {fam} | {name} | {ece(p, y):.3f} | {np.mean((p - y) ** 2):.3f} | "
              f"{100 * sel.mean():.0f} % | {prec} | {int((sel & (err > 10)).sum())} | "
              f"{p[err > 10].max() if (err > 10).any() else float('nan'):.3f} |", flush=True)


def _code_hash() -> str:
    """Hash of the package's Python sources: a cached feature table is reused only for
    exactly the code that computed it (a changed fine stage recomputes everything)."""
    import hashlib

    h = hashlib.sha1()
    for f in sorted((REPO / "bevclassic").rglob("*.py")):
        h.update(str(f.relative_to(REPO)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _git_commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "bevclassic", ":!bevclassic/calibration"], cwd=REPO,
                               capture_output=True, text=True, check=True).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def default_data() -> str:
    """``../shared/data`` beside the checkout, or two levels up (a worktree under ``wt/``)."""
    for base in (REPO.parent, REPO.parent.parent):
        if (base / "shared" / "data").is_dir():
            return str(base / "shared" / "data")
    return str(REPO.parent / "shared" / "data")


def add_data_options(ap: argparse.ArgumentParser) -> None:
    """--data, --work and --workers, as the fitting scripts of the p_2m tables share them."""
    ap.add_argument("--data", default=os.environ.get("BEVCLASSIC_DATA") or default_data(),
                    help="real data folder (default: BEVCLASSIC_DATA, else ../shared/data or ../../shared/data)")
    ap.add_argument("--work", default=str(REPO / "runs" / "p2m"))
    ap.add_argument("--workers", type=int, default=1, help="processes (one set each); default 1")


def main(argv=None) -> int:
    import _common  # eval/'s scaffold; here, not at the top: tests load this file by path

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", nargs="+", default=["fast", "lidar"], choices=sorted(SETS))
    add_data_options(ap)
    ap.add_argument("--fresh", action="store_true", help="recompute the cached feature tables")
    ap.add_argument("--reuse-features", action="store_true",
                    help="reuse cached feature tables even if the code changed (development only: a "
                    "table fitted so records the commit but may not match it)")
    ap.add_argument("--out", default=str(integrity.CALIBRATION_DIR))
    ap.add_argument("--ablation", action="store_true",
                    help="print out-of-fold metrics of all features vs the level-0 ratio alone; no fit")
    ap.add_argument("--only", nargs="+", default=None, metavar="SET",
                    help="only compute (and cache) the feature tables of these sets, in this order; no fit")
    args = ap.parse_args(argv)
    _common.setup_process()
    data, work = Path(args.data), Path(args.work)
    if args.fresh:
        for f in (work / "features").glob("*.json"):
            f.unlink()
    if args.only:
        specs = {s[0]: (s, fam) for fam in SETS for s in SETS[fam]}
        for name in args.only:
            spec, fam = specs[name]
            t = _collect((spec, data, work, PRESET[fam], args.reuse_features))
            print(f"{name}: {len(t['rows'])} samples, {sum(e <= 2 for e in t['errors_m'])} within 2 m", flush=True)
        return 0
    for fam in args.family:
        t0 = time.time()
        jobs = [(spec, data, work, PRESET[fam], args.reuse_features) for spec in SETS[fam]]
        tables = list(_common.pool_map(_collect, jobs, args.workers))
        X = np.array([r for t in tables for r in t["rows"]], float).round(6)
        err = np.array([e for t in tables for e in t["errors_m"]], float).round(3)
        y = (err <= WITHIN_M).astype(float)
        groups = [t["set"] for t in tables for _ in t["rows"]]
        cmd = _common.command_line(__file__, ["--family", *args.family], python=".venv/bin/python")
        code = _code_hash()
        meta = {"family": fam, "preset": PRESET[fam], "command": cmd, "commit": _git_commit(),
                "invocation": _common.command_line(__file__, argv, prefix="", python="").strip(),
                # feature tables computed by other code than this commit's (only with --reuse-features)
                "feature_tables_from_other_code": [t["set"] for t in tables if t.get("code") != code],
                "sets": [dict(zip(("name", "kind", "level", "seed", "samples", "frames"), s)) for s in SETS[fam]],
                "n": int(len(y)), "positives": int(y.sum()),
                "label": "best pose within 2 m of the truth"}
        if args.ablation:
            ablation(tables, fam)
            continue
        model, rep = select_and_fit(X, y, groups, meta)
        out = Path(args.out) / f"{fam}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(model.to_dict(), indent=1) + "\n", encoding="utf-8")
        # the fitted rows beside the table: tests/test_trust.py refits them and must get the table
        (Path(args.out) / f"{fam}_features.json").write_text(json.dumps(
            {"features": list(integrity.FEATURES), "groups": groups, "rows": X.round(6).tolist(),
             "errors_m": err.round(3).tolist()}, separators=(",", ":")) + "\n", encoding="utf-8")
        coefs = ", ".join(f"{k} {c:+.2f}" for k, c in zip(model.features, model.coef))
        print(f"{fam}: n={len(y)} within 2 m {y.mean():.3f}; l2={rep['l2']}; out-of-fold ECE logistic "
              f"{rep['cv_logistic']['ece']:.3f} / +isotonic {rep['cv_isotonic']['ece']:.3f} -> "
              f"{'isotonic' if rep['isotonic'] else 'logistic'}; slide cap {rep['slide_cap_m']:g} m; wrote {out} "
              f"({time.time() - t0:.0f} s)\n"
              f"  coefficients: {coefs}\n"
              f"  the hypotheses' recalibration ({fam}_hypotheses.json) was fitted on the old table: refit it with "
              f"eval/fit_p2m_hypotheses.py --family {fam} (tests/test_session27.py checks that the two match)",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
