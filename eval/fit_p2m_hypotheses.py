"""Fit the recalibration of the hypotheses' p_2m (bevclassic/calibration/<family>_hypotheses.json) on tuning data.

The p_2m table (``eval/fit_p2m.py``) is fitted on answers: the best pose of each query, labelled "within 2 m of
the truth". The localizer scores each runner-up with the same table on the runner-up's own evidence (see
``bevclassic.integrity``), which no row of the fit described. This localizes tuning queries with the table as it
is (by path: no correction applied), takes every hypothesis written, labels it "within 2 m of the truth", and
fits ``integrity.HypothesisCorrection``: ``sigmoid(a + b logit(p))`` of the hypothesis' p_2m, by maximum
likelihood. It is kept only where it beats the table's p_2m out of fold (log loss, folds by dataset).

Tuning data (seeds < 100 only; ``eval/bench_trust.py`` reports on seeds >= 100): ``fit_p2m.py``'s sets of the
family, and a pool of further noisy queries (``fast``: synthetic towns of seeds 70-89 and the real maps of
``eval/bench_realmaps.py`` at seeds 70-74; ``lidar``: simulated lidar on towns of seeds 26-29).

Reproduce::

    BEVCLASSIC_DATA=/work/shared/data PYTHONPATH=. .venv/bin/python eval/fit_p2m_hypotheses.py --workers 2

Datasets are cached under ``--work`` (shared with ``fit_p2m.py``'s layout: ``data/<set>``), the hypotheses of
each set under ``--work``/hypotheses, keyed by the package's code.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from fit_p2m import FOLDS, PRESET, SETS, _code_hash, _git_commit, add_data_options, build

from bevclassic.metrics import WITHIN_M  # a hypothesis is a hit this close to the truth (the p_2m's own 2 m)

#: the tuning pool beside fit_p2m's sets: (name, kind, level, seed, samples, frames)
POOL = {
    "fast": [*[(f"noisy_s{s}", "synth", "noisy", s, 40, 1) for s in range(70, 90)],
             *[(f"{kind}_noisy_s{s}", kind, "noisy", s, 30, 1) for s in range(70, 75)
               for kind in ("av2-pit", "nuscenes-onenorth", "nuscenes-hollandvillage", "lanelet2-karlsruhe")]],
    "lidar": [(f"lidar_noisy_s{s}", "synth-lidar", "noisy", s, 30, 1) for s in range(26, 30)],
}


def hypotheses_of(ds_dir: Path, family: str, frames: int) -> list[dict]:
    """Localize every sample with the family's table as it is; one record per written hypothesis."""
    from bevclassic import integrity
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    ds = Dataset(ds_dir)
    table = integrity.CALIBRATION_DIR / f"{family}.json"
    _, cfg = resolve(PRESET[family], {"frames": frames, "calibration": str(table)})
    loc = Localizer(cfg)
    out = []
    for s in ds.samples:
        r = loc.localize_sample(ds, s)
        best = integrity.best_pose(r)  # a declined query's hypotheses are written beside its best pose
        if best is None or r.p_2m is None:
            continue
        for rank, h in enumerate(r.hypotheses):
            out.append({"id": s.id, "rank": rank, "p": float(h.p_2m), "p_answer": float(r.p_2m),
                        "error_m": round(float(h.pose.distance(s.pose)), 3),
                        "answer_error_m": round(float(best.distance(s.pose)), 3)})
    return out


def _collect(job) -> dict:
    spec, family, data, work = job  # (its process set up by the pool's initializer or by main)
    import hashlib

    from bevclassic import integrity

    cache = work / "hypotheses" / f"{family}_{spec[0]}.json"
    # the hypotheses' p_2m are the table's: a refitted table (a JSON file, outside the code's hash) scores anew;
    # so does another spec of the set (samples, frames, level, seed) or another version of this script or of
    # fit_p2m's dataset builder, none of them in the package's hash
    table = (integrity.CALIBRATION_DIR / f"{family}.json").read_bytes()
    here = Path(__file__).resolve().parent
    scripts = b"".join((here / name).read_bytes() for name in ("fit_p2m_hypotheses.py", "fit_p2m.py"))
    code = ":".join((_code_hash(), hashlib.sha1(table).hexdigest()[:12],
                     hashlib.sha1(scripts + json.dumps(list(spec)).encode()).hexdigest()[:12]))
    if cache.is_file():
        old = json.loads(cache.read_text())
        if old.get("code") == code:
            return old
    t0 = time.process_time()
    ds = build(spec, data, work)
    out = {"set": spec[0], "code": code, "hypotheses": hypotheses_of(ds, family, spec[5]),
           "samples": sum(1 for _ in open(ds / "samples.jsonl", encoding="utf-8")), "cpu_s": time.process_time() - t0}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(out))
    return out


def _logit(p: np.ndarray) -> np.ndarray:
    q = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(q / (1 - q))


def fit_platt(p: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(a, b) of ``sigmoid(a + b logit(p))`` by maximum likelihood (b held positive: monotone)."""
    from scipy.optimize import minimize

    x = _logit(p)

    def nll(w):
        z = w[0] + w[1] * x
        # log(1 + e^z) - y z, written stably
        return float(np.sum(np.logaddexp(0.0, z) - y * z))

    res = minimize(nll, np.array([0.0, 1.0]), method="L-BFGS-B", bounds=[(-20.0, 20.0), (1e-3, 10.0)])
    return float(res.x[0]), float(res.x[1])


def platt(p: np.ndarray, a: float, b: float) -> np.ndarray:
    """The recalibration as the localizer applies it (``integrity.HypothesisCorrection``), of each of ``p``."""
    from bevclassic.integrity import HypothesisCorrection

    corr = HypothesisCorrection(a, b)
    return np.array([corr(float(x)) for x in np.ravel(p)]).reshape(np.shape(p))


def log_loss(q: np.ndarray, y: np.ndarray) -> float:
    q = np.clip(q, 1e-9, 1 - 1e-9)
    return float(-np.mean(y * np.log(q) + (1 - y) * np.log(1 - q)))


def folds_of(groups: list[str]) -> np.ndarray:
    """Folds by dataset (every hypothesis of one query in one fold)."""
    order = {g: i % FOLDS for i, g in enumerate(sorted(set(groups)))}
    return np.array([order[g] for g in groups])


def fit_family(tables: list[dict]) -> dict:
    """The fit and what it measures out of fold, from the per-set hypothesis records."""
    from bevclassic.metrics import ece

    rows = [(t["set"], h) for t in tables for h in t["hypotheses"]]
    p = np.array([h["p"] for _, h in rows])
    y = np.array([h["error_m"] <= WITHIN_M for _, h in rows], float)
    pa = np.array([h["p_answer"] for _, h in rows])
    folds = folds_of([g for g, _ in rows])
    q = np.zeros_like(p)
    for f in range(FOLDS):
        tr, te = folds != f, folds == f
        a, b = fit_platt(p[tr], y[tr])
        q[te] = np.minimum(platt(p[te], a, b), pa[te])
    a, b = fit_platt(p, y)

    def measured(v):
        return {"ece": round(ece(v, y), 4), "log_loss": round(log_loss(v, y), 4), "mean_p": round(float(v.mean()), 4)}

    return {"intercept": a, "slope": b, "n": int(len(y)), "positives": int(y.sum()),
            "hit_rate": round(float(y.mean()), 4), "cv_table": measured(p), "cv_recalibrated": measured(q),
            "keep": log_loss(q, y) < log_loss(p, y)}


def main(argv=None) -> int:
    import _common

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", nargs="+", default=["fast", "lidar"], choices=sorted(POOL))
    add_data_options(ap)
    ap.add_argument("--out", default=None, help="folder of the tables (default: bevclassic/calibration)")
    args = ap.parse_args(argv)
    _common.setup_process()
    from bevclassic import integrity

    out_dir = Path(args.out) if args.out else integrity.CALIBRATION_DIR
    data, work = Path(args.data), Path(args.work)
    for fam in args.family:
        specs = [*SETS[fam], *POOL[fam]]
        tables = list(_common.pool_map(_collect, [(s, fam, data, work) for s in specs], args.workers))
        fit = fit_family(tables)
        path = out_dir / f"{fam}_hypotheses.json"
        cv = {k: fit[k] for k in ("n", "positives", "hit_rate", "cv_table", "cv_recalibrated")}
        print(f"{fam}: {fit['n']} hypotheses ({fit['positives']} within {WITHIN_M:g} m) of "
              f"{sum(t['samples'] for t in tables)} queries; out of fold: table {fit['cv_table']}, recalibrated "
              f"{fit['cv_recalibrated']}; a {fit['intercept']:.4f} b {fit['slope']:.4f}", flush=True)
        if not fit["keep"]:
            # a recalibration left from an earlier fit is of another table or code: the table's p_2m as it is
            gone = path.is_file()
            path.unlink(missing_ok=True)
            print(f"{fam}: the recalibration does not beat the table out of fold; "
                  f"{f'{path} removed' if gone else 'none written'}", flush=True)
            continue
        import hashlib

        table_sha1 = hashlib.sha1((integrity.CALIBRATION_DIR / f"{fam}.json").read_bytes()).hexdigest()
        meta = {"family": fam, "preset": PRESET[fam],
                "command": _common.command_line(__file__, ["--family", *args.family], python=".venv/bin/python"),
                "commit": _git_commit(), "table": f"{fam}.json", "table_sha1": table_sha1,
                "sets": [dict(zip(("name", "kind", "level", "seed", "samples", "frames"), s)) for s in specs],
                "label": f"hypothesis within {WITHIN_M:g} m of the truth", **cv,
                "fitted": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        corr = integrity.HypothesisCorrection(fit["intercept"], fit["slope"], meta)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(corr.to_dict(), indent=1) + "\n", encoding="utf-8")
        print(f"wrote {path}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
