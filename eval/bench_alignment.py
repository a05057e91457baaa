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

The committed tables are made in two runs, so the expensive correlation rows can be
re-run alone (about 15 min on 2 quiet cores) and the feature aligners, whose code
changes rarely, separately::

    python eval/bench_alignment.py --n 100 --aligners orb sift sift:model=homography akaze \
        --workers 2 --out eval/results/alignment_features.md
    python eval/bench_alignment.py --n 300 --aligners correlation ecc --workers 2 \
        --carry eval/results/alignment_features.md --out eval/results/alignment.md

``--carry`` copies the rows of aligners not run now from a previous table and marks
them "(carried)". Tuning runs use other town seeds (``--seed-base 5000``) and may
reuse coarse answers (``--coarse-cache``); ``--selection`` runs the e2e condition
through the localizer's candidate selection (``bevclassic.localizer.align_candidates``).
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

import _common
from _common import LEVELS, Column, pct

CONDITIONS = ("block", "seeded", "e2e")
DEFAULT_ALIGNERS = ("correlation", "ecc", "orb", "sift", "sift:model=homography", "akaze")
#: aligners that ignore a pose hypothesis: their ``seeded`` row would repeat ``block``
SEEDLESS = ("orb", "sift", "akaze")
SEED_BASE = 7100           # held out: tests and development use other seeds
QUERIES_PER_TOWN = 50
SEED_SIGMA_M = 3.0
SEED_SIGMA_DEG = 3.0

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


def _stage(kind: str, spec: str):
    from bevclassic import registry

    if (kind, spec) not in _stages:
        name, opts = parse_aligner(spec)
        _stages[(kind, spec)] = registry.create(kind, name, opts)
    return _stages[(kind, spec)]


def make_sample(level: str, index: int, seed_base: int = SEED_BASE):
    """(true pose, window, grid, query, seeded hypothesis) of sample ``index``.

    Streams ``sample_rng(town seed, index, k)``: k = 0 pose then window, 1 the corruption
    (the same for every level), 2 the seeded hypothesis.
    """
    from bevclassic.geometry import Pose2D, wrap_angle

    seed = seed_base + index // QUERIES_PER_TOWN
    streams = _common.Streams.keyed(seed, index, pose=0, window=0, corrupt=1, extra={"hypothesis": 2})
    s = _common.make_sample(_common.town(seed), streams, (level,), margin_m=60.0)
    pose, r2 = s.pose, streams.extra["hypothesis"]
    hyp = Pose2D(pose.x + r2.normal(0, SEED_SIGMA_M), pose.y + r2.normal(0, SEED_SIGMA_M),
                 wrap_angle(pose.yaw + math.radians(r2.normal(0, SEED_SIGMA_DEG))))
    return pose, s.window.crop, s.window.grid, s.queries[level], hyp


def _candidate_to_json(c) -> dict:
    pose = None if c.pose is None else [c.pose.x, c.pose.y, c.pose.yaw]
    return {"cell": list(c.cell), "score": float(c.score), "pose": pose,
            "headings": [[float(y), float(v)] for y, v in c.headings]}


def _candidate_from_json(d):
    from bevclassic.geometry import Pose2D
    from bevclassic.stages import Candidate

    pose = None if d["pose"] is None else Pose2D(*d["pose"])
    return Candidate(tuple(d["cell"]), d["score"], pose, tuple(tuple(h) for h in d["headings"]))


def coarse_answer(task: dict, level: str, i: int, window, grid, query):
    """(candidates, margin, coarse seconds) of the retriever, from the cache when given."""
    key = f"{task['seed_base']}/{level}/{i}/{task['retriever']}"
    cache = task["coarse_cache"]
    if cache is not None and key in cache:
        d = cache[key]
        return [_candidate_from_json(c) for c in d["candidates"]], d["margin"], d["s"], None
    ret = _stage("retriever", task["retriever"])
    t = time.process_time()
    index = ret.prepare(window, grid)
    r = ret.retrieve(query, index)
    t_coarse = time.process_time() - t
    cands = list(r.candidates) if r.ok else []
    entry = {"key": key, "candidates": [_candidate_to_json(c) for c in cands[:10]],
             "margin": float(r.margin), "s": t_coarse}
    return cands, float(r.margin), t_coarse, entry


def run_task(task: dict) -> tuple[list[dict], list[dict]]:
    """Worker: every aligner x condition on a list of sample indices of one level.

    Returns the records and the new coarse-cache entries.
    """
    from bevclassic.stages import Candidate

    _common.setup_process()
    level, aligners, conditions = task["level"], task["aligners"], task["conditions"]
    out, new_cache = [], []
    for i in task["indices"]:
        if i >= task["features_end"]:
            aligners = tuple(a for a in aligners if parse_aligner(a)[0] not in SEEDLESS)
        pose, window, grid, query, hyp = make_sample(level, i, task["seed_base"])
        true_cell = grid.cell_of(pose.xy)
        cands = {}
        if "block" in conditions:
            cands["block"] = (Candidate(true_cell, 1.0), 0.0, None)
        if "seeded" in conditions:
            cands["seeded"] = (Candidate(true_cell, 1.0, hyp), 0.0, None)
        if "e2e" in conditions:
            ranked, margin, t_coarse, entry = coarse_answer(task, level, i, window, grid, query)
            if entry is not None:
                new_cache.append(entry)
            cands["e2e"] = (ranked[0] if ranked else None, t_coarse, (ranked, margin, entry is None))
        done = {}
        for cond, (cand, t_coarse, coarse) in cands.items():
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
                elif cond == "e2e" and task["selection"] is not None:
                    t = time.process_time()
                    a, picked, scores = select_alignment(al, query, window, grid, coarse[0],
                                                         coarse[1], task["selection"])
                    ms = 1000 * (time.process_time() - t)
                    rec["picked_rank"] = picked
                    rec["selection_scores"] = scores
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
                           reason=a.reason, margin=coarse[1] if coarse else None)
                if cond == "e2e":
                    rec["coarse_cached"] = coarse[2]
                    rec["truth_rank"] = next((k for k, c in enumerate(coarse[0])
                                              if grid.cells_within(c.cell, true_cell, 0)), None)
                out.append(rec)
    return out, new_cache


def select_alignment(aligner, query, window, grid, ranked, margin, selection: dict):
    """The localizer's candidate selection (``bevclassic.localizer.select``) on a retrieval."""
    from bevclassic.localizer import LocalizerConfig, align_candidates
    from bevclassic.stages import Retrieval

    import numpy as np

    cfg = LocalizerConfig.from_mapping(selection)
    r = Retrieval(tuple(ranked), np.zeros((grid.cells, grid.cells)), margin)
    aligned, chosen = align_candidates(aligner, query, window, grid, r, cfg)
    scores = [[a.rank, a.score, a.alignment.confidence] for a in aligned]
    if chosen is None:
        return aligned[0].alignment, 0, scores
    return aligned[chosen].alignment, aligned[chosen].rank, scores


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


#: the table's columns: (title, row key, format) of a summarized row
COLUMNS = [Column("level", "level"), Column("condition", "condition"), Column("aligner", "aligner"),
           Column("n", "n"),
           *(Column(f"R@{d}m", f"R@{d}m", pct) for d in (1, 2, 5, 10)),
           *(Column(f"H@{a}°", f"H@{a}", pct) for a in (1, 3, 5)),
           Column("med m", "med_m", ".2f"), Column("med °", "med_deg", ".2f"), Column("ms/q", "ms", ".0f"),
           Column("ok %", "ok", pct),
           Column("conf>=thr %", "cov_thr"),
           Column("prec@thr %", "prec", pct), Column("AUC", "auc", ".2f")]


def render(rows: dict, args, wall_s: float) -> str:
    lines = _common.header("Fine alignment benchmark (synthetic towns, held-out seeds)", __file__,
                           args.argv, prov=args.provenance)
    lines += [f"Towns `make_town(seed)` (1 km, organic) with seeds {args.seed_base}+ "
             f"({'held out' if args.seed_base == SEED_BASE else 'NOT the held-out seeds: tuning'}), "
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
    if args.selection is not None:
        lines += [f"e2e candidate selection: the localizer's `align_candidates` with "
                  f"`{json.dumps(args.selection)}` (ms includes every aligned candidate).", ""]
    hits = sum(1 for r in args.all_records if r.get("coarse_cached"))
    if hits:
        n_e2e = sum(1 for r in args.all_records if r["condition"] == "e2e")
        lines += [f"Coarse answers of {hits} of {n_e2e} e2e records were read from the cache "
                  f"`{args.coarse_cache}` (coarse ms are those of the run that filled it).", ""]
    carried = {k: v for k, v in args.carried.items() if k not in rows}
    if carried:
        lines += [f"Rows marked **(carried)** were NOT run now: they are copied from `{args.carry}` "
                  "(aligners whose code did not change; their e2e rows used that table's coarse "
                  "stage).", ""]
    table = []
    everything = {**{k: None for k in carried}, **rows}
    for key in sorted(everything, key=lambda k: (LEVELS.index(k[0]), CONDITIONS.index(k[1]), k[2])):
        if key in carried:  # the old table's cells, as they were written
            cells = [c.strip() for c in carried[key].strip().strip("|").split("|")]
            cells[2] = f"`{key[2]}` **(carried)**"
            table.append(dict(zip([c.key for c in COLUMNS], cells)))
            continue
        r = rows[key]
        table.append({**r, "level": key[0], "condition": key[1], "aligner": f"`{key[2]}`",
                      "cov_thr": f"{pct(r['cov'])} (thr {r['thr']:g})"})
    lines += _common.markdown_table(COLUMNS, table)
    e2e = [k for k in rows if k[1] == "e2e"]
    if e2e:
        lines += ["", "End to end: the coarse stage's top cell is the true cell in "
                  + ", ".join(f"{pct(rows[k]['cell'])} % ({k[0]})" for k in sorted(e2e)
                              if k[2] == sorted(e2e)[0][2])
                  + f"; coarse stage {np.mean([rows[k]['coarse_ms'] for k in e2e]):.0f} ms/query."]
    lines += ["", f"Wall time {wall_s / 60:.1f} min with {args.workers} worker(s)."]
    return "\n".join(lines) + "\n"


def parse_carried(path: Path) -> dict:
    """Rows of a previous table written by this script: (level, condition, aligner) -> line."""
    rows = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 18 and cells[0] in LEVELS and cells[1] in CONDITIONS:
            rows[(cells[0], cells[1], cells[2].strip("`"))] = line
    if not rows:
        raise SystemExit(f"{path}: no table rows to carry over")
    return rows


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
    p.add_argument("--seed-base", type=int, default=SEED_BASE,
                   help=f"first town seed (default {SEED_BASE}: held out; tune on another range)")
    p.add_argument("--selection", type=json.loads, default=None,
                   help="e2e: align candidates as the localizer does with these LocalizerConfig "
                        "keys (JSON, e.g. '{\"top_k\": 2, \"select\": \"ncc\"}'); default: top cell only")
    p.add_argument("--coarse-cache", type=Path, default=None,
                   help="JSON lines of coarse answers (read, then extended): reruns skip the "
                        "retriever (tuning only; the table says when it was used)")
    p.add_argument("--carry", type=Path, default=None,
                   help="a previous table of this script: its rows for (level, condition, aligner) "
                        "not run now are copied, marked as carried over")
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
    if args.selection is not None:
        from bevclassic.localizer import LocalizerConfig

        LocalizerConfig.from_mapping(args.selection)  # unknown keys fail before any work
    cache: dict = {}
    if args.coarse_cache is not None and args.coarse_cache.exists():
        for line in args.coarse_cache.read_text().splitlines():
            d = json.loads(line)
            cache[d["key"]] = d
    args.cache_used = args.coarse_cache is not None
    args.carried = parse_carried(args.carry) if args.carry is not None else {}
    idx = list(range(args.start, args.start + args.n))
    features_n = args.n if args.features_n is None else min(args.n, args.features_n)
    # one task per (level, town): each worker builds a town once
    tasks = []
    for level in args.levels:
        for t in range(idx[0] // QUERIES_PER_TOWN, idx[-1] // QUERIES_PER_TOWN + 1):
            chunk = [i for i in idx if i // QUERIES_PER_TOWN == t]
            for s in range(0, len(chunk), 10):
                keys = [f"{args.seed_base}/{level}/{i}/{args.retriever}" for i in chunk[s:s + 10]]
                tasks.append({"level": level, "indices": chunk[s:s + 10],
                              "aligners": tuple(args.aligners), "conditions": tuple(args.conditions),
                              "retriever": args.retriever, "features_end": args.start + features_n,
                              "seed_base": args.seed_base, "selection": args.selection,
                              "coarse_cache": ({k: cache[k] for k in keys if k in cache}
                                               if args.cache_used else None)})
    # interleave the levels so that a partial run covers all of them
    tasks.sort(key=lambda t: (t["indices"][0], LEVELS.index(t["level"])))
    args.provenance = _common.provenance()
    t0 = time.time()
    records: list[dict] = []
    new_cache: list[dict] = []

    def write(partial: str = "") -> str:
        args.all_records = records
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
        if args.coarse_cache is not None and new_cache:
            with open(args.coarse_cache, "a") as f:
                for e in new_cache:
                    f.write(json.dumps(e) + "\n")
            new_cache.clear()
        return text

    def progress(k: int) -> None:
        print(f"{k + 1}/{len(tasks)} tasks", file=sys.stderr, flush=True)
        if k + 1 < len(tasks):
            write(f"{k + 1} of {len(tasks)} tasks done")

    for k, (rs, cs) in enumerate(_common.pool_map(run_task, tasks, args.workers)):
        records += rs
        new_cache.extend(cs)
        progress(k)
    print(write())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
