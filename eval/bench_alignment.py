"""Benchmark of the fine aligners on synthetic towns (held-out seeds).

Conditions (per corruption level ``clean`` / ``noisy`` / ``hard``):

* ``block``:  candidate = the TRUE cell, no pose hypothesis (all headings swept);
* ``seeded``: the true cell plus a coarse-like pose hypothesis (truth perturbed by
  N(0, 3 m) per axis and N(0, 3 deg) in heading);
* ``e2e``:    the candidate of the coarse retriever (``--retriever``, default
  ``pyramid``) on the paper's 500 m window (+-200 m offset), as the pipeline does.

Metrics follow ``dataset-format.md``: a declined answer (``ok`` false) is a miss at
every threshold. ``conf>=thr`` columns: share of queries whose answer reaches the
aligner's documented ``CONFIDENCE_THRESHOLD``, and the share of those within 2 m
(the precision a user gets by rejecting low-confidence fixes); AUC = probability
that a right answer (<= 2 m) gets a higher confidence than a wrong one.

Example (the committed table)::

    python eval/bench_alignment.py --n 300 --workers 2 --out eval/results/alignment.md
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

LEVELS = ("clean", "noisy", "hard")
CONDITIONS = ("block", "seeded", "e2e")
DEFAULT_ALIGNERS = ("correlation", "ecc", "orb", "sift", "sift:model=homography", "akaze")
#: aligners that ignore a pose hypothesis: their ``seeded`` row would repeat ``block``
SEEDLESS = ("orb", "sift", "akaze")
SEED_BASE = 7100           # held out: tests and development use other seeds
QUERIES_PER_TOWN = 50
SEED_SIGMA_M = 3.0
SEED_SIGMA_DEG = 3.0

_towns: dict = {}
_stages: dict = {}


def parse_aligner(spec: str) -> tuple[str, dict]:
    """``name`` or ``name:key=value,key=value`` (values parsed as JSON when possible)."""
    name, _, rest = spec.partition(":")
    opts = {}
    # a comma starts a new option only when "key=" follows (values may hold commas: [1.0,0.5])
    for item in filter(None, re.split(r",(?=\w+=)", rest)):
        k, _, v = item.partition("=")
        try:
            opts[k] = json.loads(v)
        except json.JSONDecodeError:
            opts[k] = v
    return name, opts


def _town(seed: int):
    from bevclassic.synth import make_town

    if seed not in _towns:
        _towns.clear()
        _towns[seed] = make_town(seed)
    return _towns[seed]


def _stage(kind: str, spec: str):
    from bevclassic import registry

    if (kind, spec) not in _stages:
        name, opts = parse_aligner(spec)
        _stages[(kind, spec)] = registry.create(kind, name, opts)
    return _stages[(kind, spec)]


def make_sample(level: str, index: int):
    """(town, true pose, window, grid, query, seeded hypothesis) of sample ``index``."""
    from bevclassic.geometry import Pose2D, wrap_angle
    from bevclassic.grid import SearchGrid
    from bevclassic.protocol import perturbed_window, sample_rng
    from bevclassic.raster import render_query
    from bevclassic.synth import corrupt, sample_drive_pose

    seed = SEED_BASE + index // QUERIES_PER_TOWN
    town = _town(seed)
    rng = sample_rng(seed, index, stream=0)
    pose = sample_drive_pose(town, rng, margin_m=60.0)
    win = perturbed_window(pose.xy, rng, map_bounds=town.bounds, resolution=town.frame.resolution)
    grid = SearchGrid(win, 10)
    window = town.map.crop(win)
    query = corrupt(render_query(town.map, pose), level, sample_rng(seed, index, stream=1))
    r2 = sample_rng(seed, index, stream=2)
    hyp = Pose2D(pose.x + r2.normal(0, SEED_SIGMA_M), pose.y + r2.normal(0, SEED_SIGMA_M),
                 wrap_angle(pose.yaw + math.radians(r2.normal(0, SEED_SIGMA_DEG))))
    return pose, window, grid, query, hyp


def run_task(task) -> list[dict]:
    """Worker: every aligner x condition on a list of sample indices of one level."""
    import cv2

    from bevclassic.stages import Candidate

    cv2.setNumThreads(1)
    level, indices, aligners, conditions, retriever, features_end = task
    out = []
    for i in indices:
        if i >= features_end:
            aligners = tuple(a for a in aligners if parse_aligner(a)[0] not in SEEDLESS)
        pose, window, grid, query, hyp = make_sample(level, i)
        true_cell = grid.cell_of(pose.xy)
        cands = {}
        if "block" in conditions:
            cands["block"] = (Candidate(true_cell, 1.0), 0.0)
        if "seeded" in conditions:
            cands["seeded"] = (Candidate(true_cell, 1.0, hyp), 0.0)
        if "e2e" in conditions:
            ret = _stage("retriever", retriever)
            t = time.process_time()
            index = ret.prepare(window, grid)
            r = ret.retrieve(query, index)
            t_coarse = time.process_time() - t
            cands["e2e"] = (r.best, t_coarse) if r.ok and r.best is not None else (None, t_coarse)
        done = {}
        for cond, (cand, t_coarse) in cands.items():
            for spec in sorted(aligners, key=lambda a: a != "correlation"):
                if cond == "seeded" and parse_aligner(spec)[0] in SEEDLESS:
                    continue
                rec = {"level": level, "index": i, "condition": cond, "aligner": spec,
                       "coarse_ms": 1000 * t_coarse}
                if cand is None:
                    rec.update(ok=False, err=math.inf, yaw=math.inf, conf=0.0, ms=0.0,
                               cell_ok=False, reason="retrieval failed")
                    out.append(rec)
                    continue
                al = _stage("aligner", spec)
                seedless = parse_aligner(spec)[0] in SEEDLESS
                if seedless and cond == "e2e" and cand.cell == true_cell and ("block", spec) in done:
                    # same cell, and the hypothesis is ignored: the block answer, recomputed
                    a, ms = done[("block", spec)]
                elif spec == "ecc" and (cond, "correlation") in done:
                    # ecc = the default correlation aligner + ECC: reuse the correlation answer
                    seed, seed_ms = done[(cond, "correlation")]
                    t = time.process_time()
                    a = al.refine_alignment(query, window, seed)
                    ms = seed_ms + 1000 * (time.process_time() - t)
                else:
                    t = time.process_time()
                    a = al.align(query, window, grid, cand)
                    ms = 1000 * (time.process_time() - t)
                done[(cond, spec)] = (a, ms)
                has = a.ok and a.pose is not None
                rec.update(ok=bool(a.ok), ms=ms, conf=float(a.confidence),
                           cell_ok=bool(grid.cells_within(cand.cell, true_cell, 0)),
                           err=pose.distance(a.pose) if has else math.inf,
                           yaw=math.degrees(a.pose.yaw_error(pose)) if has else math.inf,
                           err_any=pose.distance(a.pose) if a.pose is not None else math.inf,
                           reason=a.reason)
                out.append(rec)
    return out


def _auc(conf, right) -> float:
    conf, right = np.asarray(conf, float), np.asarray(right, bool)
    pos, neg = conf[right], conf[~right]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    # probability that a right answer outranks a wrong one (ties count half)
    allc = np.concatenate([pos, neg])
    order = np.argsort(allc, kind="mergesort")
    ranks = np.empty(len(allc))
    ranks[order] = np.arange(1, len(allc) + 1)
    for v in np.unique(allc):
        m = allc == v
        ranks[m] = ranks[m].mean()
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def threshold_of(spec: str) -> float:
    from bevclassic import registry

    name, _ = parse_aligner(spec)
    mod = sys.modules[registry.get("aligner", name).cls.__module__]
    return float(getattr(mod, "CONFIDENCE_THRESHOLD", 0.0))


def summarize(records: list[dict]) -> dict:
    groups = defaultdict(list)
    for r in records:
        groups[(r["level"], r["condition"], r["aligner"])].append(r)
    rows = {}
    for key, rs in groups.items():
        err = np.array([r["err"] for r in rs])
        yaw = np.array([r["yaw"] for r in rs])
        conf = np.array([r["conf"] for r in rs])
        thr = threshold_of(key[2])
        okm = np.isfinite(err)
        right = err <= 2.0
        sel = okm & (conf >= thr)
        rows[key] = {
            "n": len(rs),
            **{f"R@{d}m": float(np.mean(err <= d)) for d in (1, 2, 5, 10)},
            **{f"H@{a}": float(np.mean(yaw <= a)) for a in (1, 3, 5)},
            "med_m": float(np.median(err[okm])) if okm.any() else math.nan,
            "med_deg": float(np.median(yaw[okm])) if okm.any() else math.nan,
            "ms": float(np.mean([r["ms"] for r in rs])),
            "coarse_ms": float(np.mean([r["coarse_ms"] for r in rs])),
            "cell": float(np.mean([r["cell_ok"] for r in rs])),
            "ok": float(np.mean(okm)),
            "thr": thr,
            "cov": float(np.mean(sel)),
            "prec": float(np.mean(right[sel])) if sel.any() else math.nan,
            "auc": _auc(conf[okm], right[okm]),
        }
    return rows


def _pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def render(rows: dict, args, wall_s: float) -> str:
    lines = ["# Fine alignment benchmark (synthetic towns, held-out seeds)", "",
             "Reproduce with:", "", "```", "python " + " ".join(["eval/bench_alignment.py"] + args.argv),
             "```", "",
             f"Towns `make_town(seed)` (1 km, organic) with seeds {SEED_BASE}+, "
             f"{QUERIES_PER_TOWN} queries per town; queries `corrupt(render_query(...), level)`; "
             "window by `perturbed_window` (500 m, +-200 m). Conditions: `block` = true cell, no "
             f"hypothesis (360 deg sweep); `seeded` = true cell + hypothesis N(0, {SEED_SIGMA_M:g} m), "
             f"N(0, {SEED_SIGMA_DEG:g} deg); `e2e` = the `{args.retriever}` retriever's top cell and its "
             "hypotheses. ms = fine stage only, `time.process_time()` on one core (the machine is shared: "
             "noisy). A declined answer is a miss. Feature aligners ignore pose hypotheses, so they "
             "have no `seeded` rows (they would repeat `block`); their `e2e` answer is the `block` one "
             "whenever the coarse top cell is the true cell (recomputed only otherwise).", "",
             "Paper (BEVMapMatch, nuScenes, learned matcher on predicted BEV): R@1m 38.5-39.8 %, "
             "R@2m 52-54 %.", ""]
    head = ("| level | condition | aligner | n | R@1m | R@2m | R@5m | R@10m | H@1° | H@3° | H@5° | "
            "med m | med ° | ms/q | ok % | conf>=thr % | prec@thr % | AUC |")
    lines += [head, "|" + "|".join(["---"] * 18) + "|"]
    for key in sorted(rows, key=lambda k: (LEVELS.index(k[0]), CONDITIONS.index(k[1]), k[2])):
        r = rows[key]
        lines.append(
            f"| {key[0]} | {key[1]} | `{key[2]}` | {r['n']} | {_pct(r['R@1m'])} | {_pct(r['R@2m'])} | "
            f"{_pct(r['R@5m'])} | {_pct(r['R@10m'])} | {_pct(r['H@1'])} | {_pct(r['H@3'])} | "
            f"{_pct(r['H@5'])} | {r['med_m']:.2f} | {r['med_deg']:.2f} | {r['ms']:.0f} | "
            f"{_pct(r['ok'])} | {_pct(r['cov'])} (thr {r['thr']:g}) | {_pct(r['prec'])} | "
            f"{r['auc']:.2f} |")
    e2e = [k for k in rows if k[1] == "e2e"]
    if e2e:
        lines += ["", "End to end: the coarse stage's top cell is the true cell in "
                  + ", ".join(f"{_pct(rows[k]['cell'])} % ({k[0]})" for k in sorted(e2e)
                              if k[2] == sorted(e2e)[0][2])
                  + f"; coarse stage {np.mean([rows[k]['coarse_ms'] for k in e2e]):.0f} ms/query."]
    lines += ["", f"Wall time {wall_s / 60:.1f} min with {args.workers} worker(s)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=300, help="queries per level")
    p.add_argument("--levels", nargs="+", default=list(LEVELS), choices=LEVELS)
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS)
    p.add_argument("--aligners", nargs="+", default=list(DEFAULT_ALIGNERS),
                   help="name or name:key=value,... (JSON values)")
    p.add_argument("--retriever", default="pyramid")
    p.add_argument("--features-n", type=int, default=None,
                   help="run the feature aligners on the first N queries per level only (default: all)")
    p.add_argument("--start", type=int, default=0, help="first sample index")
    p.add_argument("--workers", type=int, default=1, help="processes (at most 2 on the shared machine)")
    p.add_argument("--out", type=Path, default=None, help="markdown table to write")
    p.add_argument("--records", type=Path, default=None, help="also write every record (JSON lines)")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.workers > 2:
        p.error("at most 2 workers on the shared machine")
    if "e2e" in args.conditions:
        from bevclassic import registry

        try:
            registry.get("retriever", args.retriever)
        except Exception as e:  # noqa: BLE001 - say why the column is missing and go on
            print(f"e2e skipped: {e}", file=sys.stderr)
            args.conditions = [c for c in args.conditions if c != "e2e"]
    idx = list(range(args.start, args.start + args.n))
    features_n = args.n if args.features_n is None else min(args.n, args.features_n)
    # one task per (level, town): each worker builds a town once
    tasks = []
    for level in args.levels:
        for t in range(idx[0] // QUERIES_PER_TOWN, idx[-1] // QUERIES_PER_TOWN + 1):
            chunk = [i for i in idx if i // QUERIES_PER_TOWN == t]
            for s in range(0, len(chunk), 10):
                tasks.append((level, chunk[s:s + 10], tuple(args.aligners), tuple(args.conditions),
                              args.retriever, args.start + features_n))
    # interleave the levels so that a partial run covers all of them
    tasks.sort(key=lambda t: (t[1][0], LEVELS.index(t[0])))
    t0 = time.time()
    records: list[dict] = []

    def write(partial: str = "") -> str:
        text = render(summarize(records), args, time.time() - t0)
        if partial:
            text = text.replace("\n\n", f"\n\n**Partial run: {partial}.**\n\n", 1)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(text)
        if args.records:
            with open(args.records, "w") as f:
                for r in records:
                    f.write(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                        for k, v in r.items()}) + "\n")
        return text

    def progress(k: int) -> None:
        print(f"{k + 1}/{len(tasks)} tasks", file=sys.stderr, flush=True)
        if k + 1 < len(tasks):
            write(f"{k + 1} of {len(tasks)} tasks done")

    if args.workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            for k, rs in enumerate(pool.imap_unordered(run_task, tasks)):
                records += rs
                progress(k)
    else:
        for k, task in enumerate(tasks):
            records += run_task(task)
            progress(k)
    print(write())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
