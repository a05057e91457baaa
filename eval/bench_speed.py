"""CPU per query by stage, a baseline tree beside this one, in one run -> eval/results/speed.md.

Each tree localizes the same samples with the same preset in its own subprocess
(``PYTHONPATH`` = the tree), one core (OpenCV and BLAS threads off), and the localizer's
stage clock is ``time.process_time`` instead of the wall clock, so ``segment``, ``fuse``,
``prepare``, ``retrieve``, ``align``, ``integrity`` (p_2m and hypotheses) and ``total`` are
CPU seconds of this process; ``total`` is their sum, so it is everything the query costs. The
trees run one after the other, the baseline first, in chunks of ``--chunk`` samples
alternating between the trees, so a drift of the machine's load hits both alike.
The one-time build of a map's index (this tree) is reported separately.

Usage::

    python eval/bench_speed.py --dataset DATA --base /tmp/speed-base --out eval/results/speed.md
    python eval/bench_speed.py --dataset DATA --profile /tmp/prof.txt   # cProfile (CPU clock) of this tree only
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
STAGES = ("segment", "fuse", "prepare", "retrieve", "align", "integrity", "total")


def _worker(dataset: str, ids: list[str], preset: str) -> list[dict]:
    """Localize ``ids`` in this interpreter's bevclassic; one record per sample."""
    import time
    import types

    import cv2

    cv2.setNumThreads(1)
    try:  # the process as the command line and eval's workers set it up, in a tree that does
        from bevclassic._malloc import keep_large_buffers
    except ImportError:
        pass
    else:
        keep_large_buffers()
    import bevclassic.localizer as L
    from bevclassic.dataset import Dataset
    from bevclassic.presets import resolve

    L.time = types.SimpleNamespace(perf_counter=time.process_time)  # the stage clock: CPU seconds
    ds = Dataset(dataset)
    _, cfg = resolve(preset)
    t0 = time.process_time()
    loc = L.Localizer(cfg)
    out = []
    for sid in ids:
        s = ds[sid]
        r = loc.localize_sample(ds, s)
        grid = ds.grid(s)
        truth = (s.pose.x, s.pose.y)
        err = float(np.hypot(r.pose.x - truth[0], r.pose.y - truth[1])) if r.ok else float("inf")
        cell, true_cell = r.cell, grid.cell_of(truth)
        near = cell is not None and max(abs(cell[0] - true_cell[0]), abs(cell[1] - true_cell[1])) <= 1
        # what p_2m reads: the retrieval's cell scores and margin, the chosen alignment's level-0
        # score (the chosen one, not the first candidate's: the localizer may pick another)
        al = (r.alignment.debug or {}) if r.alignment is not None else {}
        out.append({"id": sid, **{k: float(r.timings.get(k, 0.0)) for k in STAGES + ("index",)},
                    "top1": cell == true_cell, "top3": near, "err": err,
                    "cells": np.asarray(r.retrieval.cell_scores, float).ravel().tolist(),
                    "margin": float(r.retrieval.margin), "p_2m": float(r.p_2m), "confidence": float(r.confidence),
                    "level0": float(al.get("level0_best", np.nan))})
    out.append({"_setup_s": time.process_time() - t0})
    return out


def _run_tree(tree: str, dataset: str, ids: list[str], preset: str) -> list[dict]:
    # the tree's bevclassic first, then this folder for ``_worker``
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([tree, str(REPO / "eval")]), OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = ("import json; from bench_speed import _worker; import bevclassic; "
            "assert bevclassic.__file__.startswith(%r), bevclassic.__file__; "
            "print(json.dumps(_worker(%r, %r, %r)))" % (str(Path(tree).resolve()), dataset, ids, preset))
    # cwd = the tree: ``-c`` puts the working directory first on sys.path
    res = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, capture_output=True, text=True,
                         check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _summary(recs: list[dict]) -> dict:
    rows = [r for r in recs if "id" in r]
    for r in rows:  # the sum of the stages (and of the one-time map index, where there is one)
        r["total"] = sum(r.get(k, 0.0) for k in STAGES[:-1]) + r.get("index", 0.0)
    s = {k: 1000 * float(np.median([r.get(k, 0.0) for r in rows])) for k in STAGES}
    s["mean_total"] = 1000 * float(np.mean([r["total"] for r in rows]))
    s["top1"] = 100 * float(np.mean([r["top1"] for r in rows]))
    s["top3"] = 100 * float(np.mean([r.get("top3", np.nan) for r in rows]))
    s["r1"] = 100 * float(np.mean([r["err"] <= 1.0 for r in rows]))
    s["r2"] = 100 * float(np.mean([r["err"] <= 2.0 for r in rows]))
    return s


def _paired(before: list[dict], after: list[dict], key: str) -> str:
    """Median over samples of after / before of one stage (``-`` when it takes no time)."""
    base = {r["id"]: r.get(key, 0.0) for r in before if "id" in r}
    ratios = [r.get(key, 0.0) / base[r["id"]] for r in after if "id" in r and base.get(r["id"], 0.0) > 5e-5]
    return f"{np.median(ratios):.2f}" if ratios else "-"


def _output_changes(before: dict[str, dict], after: list[dict]) -> list[str]:
    """The largest change of what p_2m reads (records with those fields only)."""
    pairs = [(before[r["id"]], r) for r in after if "cells" in r and "cells" in before[r["id"]]]
    if not pairs:
        return []

    def diff(a, b, key):  # largest |after - before|; inf where a value turned finite or not
        x, y = np.asarray(a[key], float), np.asarray(b[key], float)
        if np.any(np.isfinite(x) != np.isfinite(y)):
            return np.inf  # e.g. a cell refined in one tree only: not "no change"
        both = np.isfinite(x) & np.isfinite(y)
        return float(np.abs(x[both] - y[both]).max(initial=0.0))

    def largest(key):
        return f"{max(diff(a, b, key) for a, b in pairs):.2g}"

    def changed(key, tol):
        return sum(diff(a, b, key) > tol for a, b in pairs)

    return [f"Largest change: cell score {largest('cells')}, margin {largest('margin')}, p_2m {largest('p_2m')}; "
            f"the aligner's level-0 score moved by more than 1e-3 in {changed('level0', 1e-3)}, its confidence in "
            f"{changed('confidence', 1e-3)} of {len(pairs)} samples."]


#: per-sample outcomes compared between the trees
OUTCOMES = {"top-1x1": lambda r: r["top1"], "top-3x3": lambda r: r.get("top3"), "R@1m": lambda r: r["err"] <= 1.0,
            "R@2m": lambda r: r["err"] <= 2.0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, nargs="+", help="dataset folder(s)")
    p.add_argument("--base", help="baseline tree (e.g. a git worktree of main)")
    p.add_argument("--preset", default="fast")
    p.add_argument("--limit", type=int, default=40, help="samples per dataset")
    p.add_argument("--chunk", type=int, default=20, help="samples per subprocess, trees alternating")
    p.add_argument("--out", default="-")
    p.add_argument("--profile", help="write a cProfile top-functions summary of this tree here")
    p.add_argument("--records", help="re-tabulate the records (.json) of an earlier run instead of running")
    a = p.parse_args(argv)

    from bevclassic.dataset import Dataset
    from bevclassic.errors import BevError

    if a.limit < 1 or a.chunk < 1:
        raise SystemExit(f"--limit {a.limit} / --chunk {a.chunk}: each must be at least 1")
    try:
        jobs = [(d, s.id) for d in a.dataset for s in list(Dataset(d))[:a.limit]]
    except BevError as e:  # a dataset that is not there, or not one: what eval says, not a traceback
        raise SystemExit(f"bench_speed: {e}") from None
    if a.profile:
        import cProfile
        import io
        import pstats

        import time

        for d in a.dataset:  # warm up: imports and the map indexes (built once, cached) stay out
            _worker(d, [i for dd, i in jobs if dd == d][:1], a.preset)
        prof = cProfile.Profile(time.process_time)
        prof.enable()
        for d in a.dataset:
            _worker(d, [i for dd, i in jobs if dd == d], a.preset)
        prof.disable()
        buf = io.StringIO()
        st = pstats.Stats(prof, stream=buf).sort_stats("tottime")
        st.print_stats(25)
        st.sort_stats("cumulative").print_stats(40)
        Path(a.profile).write_text(buf.getvalue())
        return 0
    trees = {"after": str(REPO)} if not a.base else {"before": a.base, "after": str(REPO)}
    recs = {k: [] for k in trees}
    if a.records:  # re-tabulate a finished run
        recs = json.loads(Path(a.records).read_text())
        jobs = [r for r in recs["after"] if "id" in r]
    for i in range(0, 0 if a.records else len(jobs), a.chunk):
        part = jobs[i:i + a.chunk]
        for name, tree in trees.items():
            for d in dict.fromkeys(dd for dd, _ in part):
                recs[name] += _run_tree(tree, d, [sid for dd, sid in part if dd == d], a.preset)
    summ = {k: _summary(v) for k, v in recs.items()}
    import _common

    lines = _common.header("CPU per query by stage", __file__, argv)
    lines += [f"{len(jobs)} samples, preset `{a.preset}`, one core; CPU ms per query (median over samples); "
              "`total` is the sum of the stages and of the one-time map index (this tree), median and mean.", ""]
    C = _common.Column
    keys = ("segment", "fuse", "prepare", "retrieve", "align", "integrity", "total", "mean_total")
    rows = [{"tree": k, **s} for k, s in summ.items()]
    if "before" in summ:
        b, n = summ["before"], summ["after"]
        # ratios as text, two decimals (the stage columns' format is for milliseconds)
        rows.append({"tree": "after / before", **{k: (f"{n[k] / b[k]:.2f}" if b[k] > 0.05 else "-") for k in keys},
                     **{k: "" for k in ("top1", "top3", "r1", "r2")}})
        # the median of each sample's own ratio: a load spike during one tree's chunk moves the
        # ratio of medians (which samples sit at the median changes), much less this
        rows.append({"tree": "paired", **{k: _paired(recs["before"], recs["after"], k) for k in keys[:-1]},
                     "mean_total": "", **{k: "" for k in ("top1", "top3", "r1", "r2")}})
    stage = [C(t, k, ".1f") for t, k in zip(("segment", "fuse", "prepare", "retrieve", "align", "integrity",
                                             "total (median)", "total (mean)"), keys)]
    lines += _common.markdown_table(
        [C("tree", "tree"), *stage, C("top-1x1 %", "top1", ".1f"), C("top-3x3 %", "top3", ".1f"),
         C("R@1m %", "r1", ".1f"), C("R@2m %", "r2", ".1f")], rows)
    if "before" in summ:  # every sample whose outcome differs between the trees
        before = {r["id"]: r for r in recs["before"] if "id" in r}
        moved, changed = 0, []
        for r in (r for r in recs["after"] if "id" in r):
            o = before[r["id"]]
            moved += r["err"] != o["err"]
            flips = [("won " if test(r) else "lost ") + name for name, test in OUTCOMES.items() if test(r) != test(o)]
            if flips:
                changed.append(f"{r['id']} ({', '.join(flips)}; error {o['err']:.2f} -> {r['err']:.2f} m)")
        lines += ["", f"{moved} of {len(before)} samples changed their error; outcomes changed: "
                  + ("; ".join(changed) if changed else "none")]
        lines += _output_changes(before, [r for r in recs["after"] if "id" in r])
    text = "\n".join(lines) + "\n"
    if a.out == "-":
        print(text)
    else:
        Path(a.out).write_text(text)
        Path(a.out).with_suffix(".json").write_text(json.dumps(recs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
