"""Benchmark the coarse retrievers on synthetic towns -> eval/results/retrieval.md.

Every sample follows the paper's protocol: a drive pose on a synthetic town
(:func:`bevclassic.synth.sample_drive_pose`), a 500 m window around it drawn by
:func:`bevclassic.synth.search_window.perturbed_window` (truth within +-200 m of the centre), a
10 x 10 grid of 50 m cells, the ground-truth query rendered at the pose and
corrupted to each level (``clean`` / ``noisy`` / ``hard``). The index of a window is
built once per method and reused by the three levels. Heading is unknown to the
retrievers. ms/query and index time are ``time.process_time()`` (one core).

Usage::

    python eval/bench_retrieval.py --seeds 100-105 --queries 300 --workers 2
    python eval/bench_retrieval.py --seeds 0-2 --queries 50 --methods pyramid --out -
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

# one core per worker: timings are per core and OpenCV threads would distort process_time
cv2.setNumThreads(1)

from bevclassic.geometry import EgoFrame  # noqa: E402
from bevclassic.grid import SearchGrid  # noqa: E402
from bevclassic.raster import render_query  # noqa: E402

LEVELS = ("clean", "noisy", "hard")
PAPER = {"learned (paper, nuScenes val)": (46.7, 86.4), "learned, GT BEV (paper)": (50.9, 89.9)}
_TOWNS: dict = {}


def _town(seed: int, style: str):
    from bevclassic.synth import make_town

    key = (seed, style)
    if key not in _TOWNS:
        _TOWNS.clear()
        _TOWNS[key] = make_town(seed, style=style)
    return _TOWNS[key]


def _make_retriever(method: str, options: dict):
    from bevclassic.registry import create

    return create("retriever", method, options)


def run_job(job: dict) -> list[dict]:
    """One (seed, sample range) job: returns one record per (sample, method, level)."""
    from bevclassic.synth.search_window import perturbed_window, sample_rng
    from bevclassic.synth import corrupt, sample_drive_pose

    town = _town(job["seed"], job["style"])
    retrievers = {m: _make_retriever(m, job["options"].get(m, {})) for m in job["methods"]}
    frame = EgoFrame.square(100.0, 0.5)
    out = []
    for i in job["samples"]:
        rng = sample_rng(job["seed"], i, stream=0)
        pose = sample_drive_pose(town, rng)
        window = perturbed_window(pose.xy, rng, map_bounds=town.frame.bounds)
        grid = SearchGrid(window, 10)
        win = town.map.crop(window)
        gt = render_query(town.map, pose, frame, interpolation="linear")
        queries = {}
        for k, level in enumerate(job["levels"]):
            queries[level] = corrupt(gt, level, sample_rng(job["seed"], i, stream=1 + LEVELS.index(level)))
        true_cell = grid.cell_of(pose.xy)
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


def to_markdown(rows, args, command: str, wall_s: float) -> str:
    lines = [
        "# Coarse retrieval on synthetic towns",
        "",
        f"Command: `{command}`",
        "",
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
        "| method | level | n | top-1x1 % | top-3x3 % | pos med m | pos<=5m % | yaw med deg | "
        "head<=3deg % | ms/query (p90) | index s | declined % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['method']} | {r['level']} | {r['n']} | {r['top1']:.1f} | {r['top3']:.1f} | "
                     f"{r['pos_med']:.2f} | {r['pos_le5']:.1f} | {r['yaw_med']:.2f} | {r['head3']:.1f} | "
                     f"{r['ms']:.0f} ({r['ms_p90']:.0f}) | {r['index_s']:.2f} | {r['declined']:.1f} |")
    for name, (t1, t3) in PAPER.items():
        lines.append(f"| {name} | nuScenes | - | {t1} | {t3} | - | - | - | - | - | - | - |")
    load = getattr(args, "load", None)
    load_txt = f" Load average (1 min) {load[0]:.1f} at the start, {load[1]:.1f} at the end, on " \
               f"{os.cpu_count()} cores (ms/query rises with contention)." if load else ""
    lines += ["", f"Wall time {wall_s / 60:.1f} min with {args.workers} worker(s).{load_txt}", ""]
    return "\n".join(lines)


def _parse_seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="100-105", help="town seeds, e.g. 100-105 or 0,1,2")
    ap.add_argument("--queries", type=int, default=300, help="samples per level (spread over the seeds)")
    ap.add_argument("--methods", default="pyramid,correlation,descriptors")
    ap.add_argument("--levels", default="clean,noisy,hard")
    ap.add_argument("--style", default="organic", choices=["organic", "grid"])
    ap.add_argument("--options", default="{}", help='JSON {method: {key: value}}')
    ap.add_argument("--workers", type=int, default=1, help="process pool size (at most 2 on this machine)")
    ap.add_argument("--out", default=str(REPO / "eval" / "results" / "retrieval.md"),
                    help="markdown table path, or - for stdout only")
    ap.add_argument("--records", default=None, help="also write every sample's record (JSON lines)")
    args = ap.parse_args(argv)
    seeds = _parse_seeds(args.seeds)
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
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=min(args.workers, 2)) as ex:
            for recs in ex.map(run_job, jobs):
                records.extend(recs)
    else:
        for job in jobs:
            records.extend(run_job(job))
    wall = time.time() - t0
    args.load = (load0, os.getloadavg()[0])
    rows = summarize(records, methods, levels)
    command = "python eval/bench_retrieval.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = to_markdown(rows, args, command.strip(), wall)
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
