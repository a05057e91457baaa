"""Benchmark the coarse retrievers on synthetic towns -> eval/results/retrieval.md.

Every sample follows the paper's protocol: a drive pose on a synthetic town
(:func:`bevclassic.synth.sample_drive_pose`), a 500 m window around it drawn by
:func:`bevclassic.synth.search_window.perturbed_window` (truth within +-200 m of the centre), a
10 x 10 grid of 50 m cells, the ground-truth query rendered at the pose and
corrupted to each level (``clean`` / ``noisy`` / ``hard``). The index of a window is
built once per method and reused by the three levels. Heading is unknown to the
retrievers. ms/query and index time are ``time.process_time()`` (one core).

Usage (from the repository root; ``PYTHONPATH=.`` measures this checkout, see ``eval/_common.py``)::

    PYTHONPATH=. python eval/bench_retrieval.py --seeds 100-105 --queries 300 --workers 2
    PYTHONPATH=. python eval/bench_retrieval.py --seeds 0-2 --queries 50 --methods pyramid --out -

Sample ``i`` of town ``seed`` draws from ``sample_rng(seed, i, stream=k)``: k = 0 the pose
then the window, 1 / 2 / 3 the corruption at clean / noisy / hard; the query is rendered
with linear interpolation.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

import _common
from _common import LEVELS, REPO, Column

PAPER = {"learned (paper, nuScenes val)": (46.7, 86.4), "learned, GT BEV (paper)": (50.9, 89.9)}


def _make_retriever(method: str, options: dict):
    from bevclassic.registry import create

    return create("retriever", method, options)


def run_job(job: dict) -> list[dict]:
    """One (seed, sample range) job: returns one record per (sample, method, level)."""
    from bevclassic.geometry import EgoFrame
    from bevclassic.grid import SearchGrid

    town = _common.town(job["seed"], style=job["style"])
    retrievers = {m: _make_retriever(m, job["options"].get(m, {})) for m in job["methods"]}
    frame = EgoFrame.square(100.0, 0.5)
    out = []
    for i in job["samples"]:
        streams = _common.Streams.keyed(job["seed"], i, pose=0, window=0,
                                        corrupt={lv: 1 + LEVELS.index(lv) for lv in job["levels"]})
        s = _common.make_sample(town, streams, job["levels"], frame=frame, interpolation="linear")
        pose, grid, win, queries, true_cell = s.pose, s.window.grid, s.window.crop, s.queries, s.true_cell
        for m, r in retrievers.items():
            t0 = time.process_time()
            index = r.prepare(win, grid)
            t_index = time.process_time() - t0
            for level, q in queries.items():
                t0 = time.process_time()
                res = r.retrieve(q, index)
                dt = time.process_time() - t0
                rec = {"seed": job["seed"], "sample": i, "method": m, "level": level, "ms": dt * 1e3,
                       "index_s": t_index, "ok": bool(res.ok), "margin": float(res.margin)}
                if res.ok and res.best is not None:
                    b = res.best
                    rec.update(cell=list(b.cell), top1=b.cell == true_cell,
                               top3=SearchGrid.cells_within(b.cell, true_cell),
                               pos_err=b.pose.distance(pose), yaw_err=math.degrees(b.pose.yaw_error(pose)),
                               any_heading_3=min(abs(math.degrees(math.remainder(h - pose.yaw, 2 * math.pi)))
                                                 for h, _ in (b.headings or ((b.pose.yaw, 0.0),))) <= 3.0)
                else:
                    rec.update(cell=None, top1=False, top3=False, pos_err=math.inf, yaw_err=180.0,
                               any_heading_3=False)
                out.append(rec)
    return out


def summarize(records: list[dict], methods, levels) -> list[dict]:
    rows = []
    for m in methods:
        for level in levels:
            rs = [r for r in records if r["method"] == m and r["level"] == level]
            if not rs:
                continue
            idx = {(r["seed"], r["sample"]): r["index_s"] for r in rs}
            rows.append({
                "method": m, "level": level, "n": len(rs),
                "top1": 100 * np.mean([r["top1"] for r in rs]),
                "top3": 100 * np.mean([r["top3"] for r in rs]),
                "pos_med": float(np.median([r["pos_err"] for r in rs])),
                "pos_le5": 100 * np.mean([r["pos_err"] <= 5.0 for r in rs]),
                "yaw_med": float(np.median([r["yaw_err"] for r in rs])),
                "head3": 100 * np.mean([r["any_heading_3"] for r in rs]),
                "ms": float(np.mean([r["ms"] for r in rs])),
                "ms_p90": float(np.percentile([r["ms"] for r in rs], 90)),
                "index_s": float(np.mean(list(idx.values()))),
                "declined": 100 * np.mean([not r["ok"] for r in rs]),
            })
    return rows


COLUMNS = [Column("method", "method"), Column("level", "level"), Column("n", "n"),
           Column("top-1x1 %", "top1", ".1f"), Column("top-3x3 %", "top3", ".1f"),
           Column("pos med m", "pos_med", ".2f"), Column("pos<=5m %", "pos_le5", ".1f"),
           Column("yaw med deg", "yaw_med", ".2f"), Column("head<=3deg %", "head3", ".1f"),
           Column("ms/query (p90)", lambda r: f"{r['ms']:.0f} ({r['ms_p90']:.0f})" if "ms" in r else None),
           Column("index s", "index_s", ".2f"), Column("declined %", "declined", ".1f")]


def to_markdown(rows, args, argv, wall_s: float) -> str:
    lines = _common.header("Coarse retrieval on synthetic towns", __file__, argv)
    lines += [
        f"Towns: `make_town(seed, style={args.style!r})` for seeds {args.seeds} (never used for tuning; "
        f"tuning used seeds 0-5), {args.queries} samples per seed x level. Paper protocol: 500 m "
        "window, truth within +-200 m of its centre, 10 x 10 cells of 50 m, heading unknown. "
        "Query: 100 m x 100 m at 0.5 m/px rendered at the true pose, then `bevclassic.synth.corrupt`.",
        "",
        "Columns: top-1x1 / top-3x3 = best cell is the true cell / within one cell of it; pos / yaw = "
        "median error of the best candidate's pose hypothesis; pos<=5m = share of samples whose coarse "
        "hypothesis is within 5 m; head<=3deg = the true heading is within 3 deg of one of the best "
        "candidate's heading hypotheses; ms/query = mean (p90) `time.process_time()` of `retrieve` on "
        "one core; index = `prepare` per 500 m window; declined = `ok=False`.",
        "",
    ]
    paper = [{"method": name, "level": "nuScenes", "top1": t1, "top3": t3} for name, (t1, t3) in PAPER.items()]
    lines += _common.markdown_table(COLUMNS, [*rows, *({c.key: None for c in COLUMNS if isinstance(c.key, str)}
                                                       | p for p in paper)])
    load = getattr(args, "load", None)
    load_txt = f" Load average (1 min) {load[0]:.1f} at the start, {load[1]:.1f} at the end, on " \
               f"{os.cpu_count()} cores (ms/query rises with contention)." if load else ""
    lines += ["", f"Wall time {wall_s / 60:.1f} min with {args.workers} worker(s).{load_txt}", ""]
    return "\n".join(lines)


def _parse_seeds(text: str) -> list[int]:
    """``100-105`` or ``0,1,2`` (or both, comma-separated); a usage error for a typo or an empty range."""
    out = []
    for part in text.split(","):
        try:
            if "-" in part:
                a, b = part.split("-")
                if int(b) < int(a):
                    raise SystemExit(f"--seeds {text}: {part} is an empty range (write the low seed first)")
                out.extend(range(int(a), int(b) + 1))
            elif part:
                out.append(int(part))
        except ValueError:
            raise SystemExit(f"--seeds {text}: expected seeds such as 100-105 or 0,1,2, got {part!r}") from None
    if not out:
        raise SystemExit(f"--seeds {text!r}: no seeds")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="100-105", help="town seeds, e.g. 100-105 or 0,1,2")
    ap.add_argument("--queries", type=int, default=300, help="samples per level (spread over the seeds)")
    ap.add_argument("--methods", default="pyramid,correlation,descriptors")
    ap.add_argument("--levels", default="clean,noisy,hard")
    ap.add_argument("--style", default="organic", choices=["organic", "grid"])
    ap.add_argument("--options", default="{}", help='JSON {method: {key: value}}')
    ap.add_argument("--workers", type=int, default=1, help="process pool size (the machine has 2 cores)")
    ap.add_argument("--out", default=str(REPO / "eval" / "results" / "retrieval.md"),
                    help="markdown table path, or - for stdout only")
    ap.add_argument("--records", default=None, help="also write every sample's record (JSON lines)")
    args = ap.parse_args(argv)
    seeds = _parse_seeds(args.seeds)
    if args.queries < 1:
        raise SystemExit(f"--queries {args.queries}: at least 1 sample per level")
    methods = [m for m in args.methods.split(",") if m]
    levels = [lv for lv in args.levels.split(",") if lv]
    options = json.loads(args.options)
    per_seed = [args.queries // len(seeds) + (k < args.queries % len(seeds)) for k in range(len(seeds))]
    jobs = []
    for seed, n in zip(seeds, per_seed):
        for a in range(0, n, 25):
            jobs.append({"seed": seed, "samples": list(range(a, min(n, a + 25))), "methods": methods,
                         "levels": levels, "options": options, "style": args.style})
    t0 = time.time()
    load0 = os.getloadavg()[0]
    records: list[dict] = []
    _common.setup_process()  # timings are per core (the pool's workers run one thread each too)
    for recs in _common.pool_map(run_job, jobs, args.workers):
        records.extend(recs)
    wall = time.time() - t0
    args.load = (load0, os.getloadavg()[0])
    rows = summarize(records, methods, levels)
    md = to_markdown(rows, args, argv, wall)
    print(md)
    if args.records:
        with open(args.records, "w") as fh:
            for r in records:
                fh.write(json.dumps(r) + "\n")
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
