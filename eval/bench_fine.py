"""Where does the fine stage lose a correct coarse answer? Per-sample diagnosis of ``fast``.

For every sample: is the truth in the coarse top-1 cell / its 3x3 block, how far the
top-1 candidate's own pose (the pyramid's seed) is from the truth and whether its
heading seeds hold the true heading, which aligned candidate won and at what score,
the final error split along / across the true heading, a flipped heading, and
whether the true basin was among the aligner's level-0 hypotheses or its last-level
states. Each miss whose truth lay in the top-1 block gets one loss label
(:data:`bevclassic.diagnosis.FINE_LOSSES`, the labels ``bevclassic localize`` gives one sample).

The coarse retrieval does not depend on the fine stage's settings, so it is cached
per sample (``--cache``) and only the fine stage runs again for each variant; a
variant is ``--set key=value`` on top of ``--preset``, as in ``bevclassic eval``.
``--vs`` runs further configurations on the same samples in the same process and
prints the paired fixed / broken counts against the first and the CPU times (``time.process_time`` of
the fine stage, interleaved sample by sample, so machine load hits both alike). ``--truth-probe``
also tells each loss's search from its score (:func:`search_or_score`); ``--corridor-probe`` searches
every answer's road at the last level, both ways (:func:`corridor_probe`), and prints what taking the
corridor's best placement would fix and break at a few margins::

    PYTHONPATH=. .venv/bin/python eval/bench_fine.py DATASET [DATASET ...] --out OUT.jsonl \\
        [--set aligner.options.seed_radius_m=8] [--vs 'select=confidence top_k=1' ...] [--limit N]
"""
from __future__ import annotations

import argparse
import json
import math
import pickle
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import numpy as np

import _common
from bevclassic.config import parse_overrides
from bevclassic.dataset import Dataset
from bevclassic.alignment.correlation import level_states
from bevclassic.diagnosis import fine_loss, pose_errors, seeds_hold, truth_probe
from bevclassic.geometry import Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.localizer import Localizer, align_candidates, load_inputs
from bevclassic.presets import resolve

#: an error is a slide along the road when its along-heading part is this many times its
#: across part (and the heading is right mod 180 deg)
SLIDE_RATIO = 3.0


def _state_errors(debug, level, truth: Pose2D) -> list[dict]:
    """Each hypothesis an alignment recorded at ``level`` (None: its last), against the truth."""
    out = []
    for pose, score, seeded in level_states(debug, level):
        e = pose_errors(pose, truth)
        out.append({"err": round(e["err"], 2), "yaw_err": round(e["yaw_err"], 1), "score": round(float(score), 4),
                    "seed": bool(seeded)})
    return out


#: written into a cache folder: how its retrievals were made. Before session 19 the cache held
#: retrievals of an index built per window (``Localizer.prepare``), where eval serves a window as a
#: view of its map's index (``Localizer.localize_sample``); near a window's edge the two differ (on
#: clean seed 9, sample 10, coarse margins 0.165 and 0.065), so those caches are refused
CACHE_KIND = "retrievals of Localizer.localize_sample's index (a view of the map's index where the retriever has one)"
#: what the cached query and retrieval depend on: the same for every config of a run, recorded in the cache
COARSE_KEYS = ("segmenter", "fuse", "retriever", "frames")


class RetrievalCache:
    """Coarse retrievals per sample on disk (they do not depend on the fine stage), made from the
    index eval uses (:meth:`Localizer.localize_sample`)."""

    def __init__(self, root: Path | None, loc: Localizer, config: dict):
        self.root = root
        self.loc = loc
        self._index_key = None
        self._index = None
        if root is not None:
            marker = root / "KIND"
            kind = CACHE_KIND + "\n" + json.dumps({k: config.get(k) for k in COARSE_KEYS},
                                                  sort_keys=True, default=str) + "\n"
            if root.is_dir() and any(root.iterdir()) and not marker.is_file():
                raise SystemExit(f"{root}: a retrieval cache of an older bench_fine.py (retrievals of a per-window "
                                 "index, which eval no longer uses): give a new --cache folder")
            if marker.is_file() and marker.read_text(encoding="utf-8") != kind:
                raise SystemExit(f"{root}: a retrieval cache of another segmenter / retriever / frames setting "
                                 f"({marker} says which): give a new --cache folder")
            root.mkdir(parents=True, exist_ok=True)
            marker.write_text(kind, encoding="utf-8")

    def get(self, ds: Dataset, sample, query, window, grid):
        path = None
        if self.root is not None:
            path = self.root / ds.root.name / f"{sample.id}.pkl"
            if path.is_file():
                return pickle.loads(path.read_bytes())
        key = (str(ds.root), sample.map, grid.window)
        if key != self._index_key:
            self._index, self._index_key = None, None
            self._index, self._index_key = self.loc.window_index(ds, sample, window, grid), key
        retrieval = self.loc.retriever.retrieve(query, self._index)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            slim = type(retrieval)(retrieval.candidates, retrieval.cell_scores, retrieval.margin,
                                   retrieval.ok, retrieval.reason, {})
            path.write_bytes(pickle.dumps(slim))
        return retrieval


def diagnose_sample(loc: Localizer, query, window, grid: SearchGrid, retrieval, truth: Pose2D,
                    truth_probe: bool = False, corridor: bool = False) -> dict:
    """Run the fine stage on one cached retrieval and describe what it did (``truth_probe``:
    a lost sample also gets :func:`search_or_score`)."""
    true_cell = grid.cell_of(truth.xy) if grid.contains(truth.xy) else None
    top = retrieval.best
    rec: dict = {"true_cell": list(true_cell) if true_cell else None,
                 "cell": list(top.cell) if top else None, "margin": float(retrieval.margin)}
    rec["in1"] = bool(top is not None and true_cell is not None and tuple(top.cell) == tuple(true_cell))
    rec["in3"] = bool(top is not None and true_cell is not None
                      and SearchGrid.cells_within(tuple(top.cell), tuple(true_cell), 1))
    rec["coarse"] = pose_errors(top.pose, truth) if top is not None and top.pose is not None else None
    rec["seed_has_truth"] = bool(top is None or seeds_hold(top, truth, loc.aligner.config))
    t0 = time.process_time()
    aligned, chosen = align_candidates(loc.aligner, query, window, grid, retrieval, loc.config)
    rec["align_cpu_s"] = time.process_time() - t0
    rec["aligned"] = []
    for a in aligned:
        al = a.alignment
        e = pose_errors(al.pose, truth) if al.pose is not None else None
        rec["aligned"].append({
            "rank": a.rank, "cell": list(a.candidate.cell), "score": round(float(a.score), 4),
            "ok": bool(al.ok), "confidence": round(float(al.confidence), 4),
            "err": None if e is None else round(e["err"], 3), "yaw_err": None if e is None else round(e["yaw_err"], 2),
            "level0": _state_errors(al.debug, 0, truth),
            "final": _state_errors(al.debug, None, truth),
            "alternatives": [dict(pose_errors(p, truth), score=round(float(s), 4))
                             for p, s, _s0 in al.debug.get("alternatives", [])]})
        if "corridor" in al.debug:  # the aligner searched the answer's road again (corridor_reach_m)
            rec["aligned"][-1]["corridor"] = {k: (round(float(v), 4) if not isinstance(v, bool) else v)
                                              for k, v in al.debug["corridor"].items()}
    rec["chosen_rank"] = None if chosen is None else aligned[chosen].rank
    final = None if chosen is None else aligned[chosen].alignment
    rec["final"] = pose_errors(final.pose, truth) if final is not None else None
    err = rec["final"]["err"] if rec["final"] else math.inf
    rec["slid"] = bool(rec["final"] is not None and err > 2.0 and not rec["final"]["flipped"]
                       and abs(rec["final"]["along"]) > SLIDE_RATIO * abs(rec["final"]["across"]))
    rec["loss"] = (fine_loss(SimpleNamespace(aligned=tuple(aligned), chosen=chosen), truth, loc.aligner.config)
                   if rec["in3"] and err > 2.0 else "")
    r0 = next((a for a in aligned if a.rank == 0), None)
    if truth_probe and rec["loss"] and r0 is not None and r0.alignment.pose is not None:
        rec["probe"] = search_or_score(loc, query, window, grid, r0, truth)
    if corridor and chosen is not None and aligned[chosen].alignment.pose is not None:
        rec["corridor"] = corridor_probe(loc, query, window, grid, aligned[chosen], truth)
    return rec


def _answer_state(al):
    """The answer's own last-level state (pose, score, seeded) of an alignment's debug."""
    return min(level_states(al.debug), key=lambda st: st[0].distance(al.pose))


def corridor_probe(loc: Localizer, query, window, grid: SearchGrid, aligned, truth: Pose2D) -> dict:
    """The best last-level placement along the answer's road, either way (+-40 m, the reverse also
    across the road as the aligner's corridor searches it: ``last_level_along_road``), against the
    answer's own last-level score."""
    from bevclassic.alignment.correlation import last_level_along_road

    al = aligned.alignment
    cfg = loc.aligner.config
    peaks = last_level_along_road(query, window, grid, aligned.candidate, al.pose, cfg,
                                  turn_across_m=cfg.corridor_turn_across_m)
    out = {"answer_score": round(float(_answer_state(al)[1]), 4)}
    if peaks:
        e = pose_errors(peaks[0].pose, truth)
        out.update(best_score=round(float(peaks[0].score), 4), best_err=round(e["err"], 3),
                   best_yaw_err=round(e["yaw_err"], 2))
    return out


#: margins at which the corridor probe's replacement is counted
CORRIDOR_MARGINS = (0.0, 0.005, 0.01, 0.02, 0.03)


def corridor_counts(recs: list[dict], tol: float = 1.0) -> list[tuple[float, int, int, int]]:
    """(margin, hits, fixed, broken) at ``tol`` metres if the corridor's best placement replaced
    every answer it beats by more than the margin (records without a probe keep their answer)."""
    out = []
    for m in CORRIDOR_MARGINS:
        hits = fixed = broken = 0
        for r in recs:
            old = r["final"]["err"] if r["final"] else math.inf
            c = r.get("corridor", {})
            new = c["best_err"] if "best_score" in c and c["best_score"] > c["answer_score"] + m else old
            hits += new <= tol
            fixed += new <= tol < old
            broken += old <= tol < new
        out.append((m, hits, fixed, broken))
    return out


def search_or_score(loc: Localizer, query, window, grid: SearchGrid, aligned, truth: Pose2D) -> dict:
    """Was the loss the search's or the score's? (:func:`bevclassic.diagnosis.truth_probe`, as a record)"""
    probe = truth_probe(aligned, truth, query, window, grid, loc.aligner)
    if probe is None:
        return {}
    return {"truth_err": round(probe["truth_refined_err_m"], 2), "truth_score": round(probe["truth_score"], 4),
            "answer_score": round(probe["answer_score"], 4), "kind": probe["kind"]}


def _dataset(arg: str, limit: int | None) -> tuple[Dataset, int | None]:
    """``PATH`` or ``PATH:N`` (its first N samples; else the first ``limit``)."""
    path, _, n = str(arg).rpartition(":") if ":" in str(arg) else (str(arg), "", "")
    return Dataset(path), int(n) if n else limit


def run(datasets, configs: list[dict], *, cache: Path | None, limit: int | None, out: Path | None,
        truth_probe: bool = False, corridor: bool = False):
    """Diagnose every sample under each config (interleaved); returns one record list per config."""
    locs = [Localizer(c) for c in configs]
    rcache = RetrievalCache(cache, locs[0], configs[0])
    results: list[list[dict]] = [[] for _ in configs]
    fh = out.open("w", encoding="utf-8") if out is not None else None
    try:
        for d in datasets:
            ds, n = _dataset(d, limit)
            for sample in list(ds)[:n]:
                window, grid = ds.load_window(sample)
                inputs, _ = load_inputs(ds, sample)
                query = locs[0].segmenter.segment(inputs)
                if tuple(query.classes) != tuple(window.classes):
                    query = query.with_classes(window.classes)
                retrieval = rcache.get(ds, sample, query, window, grid)
                for i, loc in enumerate(locs):
                    rec = {"dataset": ds.root.name, "id": sample.id, "config": i}
                    rec.update(diagnose_sample(loc, query, window, grid, retrieval, sample.pose, truth_probe, corridor))
                    results[i].append(rec)
                    if fh is not None:
                        fh.write(json.dumps(rec) + "\n")
                        fh.flush()
    finally:
        if fh is not None:
            fh.close()
    return results


def summary(recs: list[dict]) -> dict:
    n = len(recs)
    err = np.array([r["final"]["err"] if r["final"] else np.inf for r in recs])
    losses: dict[str, int] = {}
    for r in recs:
        if r["loss"]:
            losses[r["loss"]] = losses.get(r["loss"], 0) + 1
    lost = [r for r in recs if r["loss"]]
    probed = [r["probe"]["kind"] for r in lost if "probe" in r]
    extra = {"search_losses": probed.count("search"), "score_losses": probed.count("score")} if probed else {}
    return {**extra, "n": n, "top1x1": float(np.mean([r["in1"] for r in recs])), "top3x3": float(np.mean([r["in3"] for r in recs])),
            "r1": float(np.mean(err <= 1.0)), "r2": float(np.mean(err <= 2.0)),
            "lost_in_block": len(lost), "losses": losses,
            "flipped": sum(bool(r["final"] and r["final"]["flipped"]) for r in lost),
            "slid": sum(r["slid"] for r in lost),
            "reselected": sum(r["chosen_rank"] not in (None, 0) for r in recs),
            "align_cpu_ms": 1000.0 * float(np.mean([r["align_cpu_s"] for r in recs]))}


def paired(a: list[dict], b: list[dict], tol: float = 2.0) -> tuple[list[str], list[str]]:
    """(fixed, broken) sample ids of ``b`` against ``a`` at ``tol`` metres."""
    def hit(r):
        return r["final"] is not None and r["final"]["err"] <= tol

    fixed = [f"{x['dataset']}/{x['id']}" for x, y in zip(a, b) if not hit(x) and hit(y)]
    broken = [f"{x['dataset']}/{x['id']}" for x, y in zip(a, b) if hit(x) and not hit(y)]
    return fixed, broken


def cpu_per_query(datasets, configs: list[dict], *, limit: int | None) -> list[float]:
    """Mean CPU ms of a whole ``Localizer.localize`` (segment, retrieve, align) per config.

    The configs run one after the other on each query (A B A B ...), so machine load hits
    them alike; each window's coarse index is made once, outside the timing, as eval makes it
    (:meth:`Localizer.window_index`; the localizer's window cache reuses it for samples that share a window).
    """
    locs = [Localizer(c) for c in configs]
    total = [0.0] * len(locs)
    n = 0
    for d in datasets:
        ds, m = _dataset(d, limit)
        key = index = None
        for sample in list(ds)[:m]:
            window, grid = ds.load_window(sample)
            if (sample.map, grid.window) != key:
                index, key = None, None
                index, key = locs[0].window_index(ds, sample, window, grid), (sample.map, grid.window)
            inputs, _ = load_inputs(ds, sample)
            for i, loc in enumerate(locs):
                t0 = time.process_time()
                loc.localize(inputs, window, grid, index=index)
                total[i] += time.process_time() - t0
            n += 1
    return [1000.0 * t / max(n, 1) for t in total]


def _is_synthetic(group: str) -> bool:
    """Synthetic datasets are grouped by level (the folder name's first word, e.g. ``noisy`` or ``clean48``, a
    clean query cut to 48 m); the others are maps."""
    return group.rstrip("0123456789") in _common.LEVELS


def _groups(recs: list[dict]) -> list[tuple[str, Callable[[dict], bool]]]:
    """(name, record filter) of each dataset group, and of all real maps together."""
    names = sorted({r["dataset"].split("_")[0] for r in recs})
    groups = [(g, lambda r, g=g: r["dataset"].split("_")[0] == g) for g in names]
    if sum(not _is_synthetic(g) for g in names) > 1:
        groups.append(("real maps (all)", lambda r: not _is_synthetic(r["dataset"].split("_")[0])))
    return groups


def report(res: list[list[dict]], labels: list[str], argv: list[str] | None, cpu: list[float] | None) -> str:
    """Markdown: per dataset group, each config's recalls, losses and CPU, and paired counts."""
    C, pct = _common.Column, _common.pct
    groups = _groups(res[0])
    lines = _common.header("Fine stage: does it keep what the coarse stage found?", __file__, argv,
                           python=".venv/bin/python")
    lines += ["Same samples and the same cached coarse retrievals for every configuration; the fine stage "
              "runs for each in turn on each sample (CPU interleaved). `lost` = truth in the top-1 cell's "
              "3x3 block but final error > 2 m, by cause (see `bevclassic.diagnosis.FINE_LOSSES`).", ""]
    rows = []
    for g, keep in groups:
        for label, recs in zip(labels, res):
            sm = summary([r for r in recs if keep(r)])
            causes = ", ".join(f"{k} {v}" for k, v in sorted(sm["losses"].items()))
            rows.append({"set": g, "config": label, **sm, "causes": causes or "-"})
    right = dict(align="right")
    lines += _common.markdown_table(
        [C("set", "set"), C("config", "config"), C("n", "n", **right), C("top-1x1 %", "top1x1", pct, **right),
         C("top-3x3 %", "top3x3", pct, **right), C("R@1 m %", "r1", pct, **right), C("R@2 m %", "r2", pct, **right),
         C("lost in block", "lost_in_block", **right), C("causes", "causes"), C("flipped", "flipped", **right),
         C("slid", "slid", **right), C("fine-stage CPU ms", "align_cpu_ms", ".0f", **right)], rows)
    lines += ["", "Paired against the first configuration (samples fixed / broken):", ""]
    paired_rows = []
    for g, keep in groups:
        for i in range(1, len(res)):
            a = [r for r in res[0] if keep(r)]
            b = [r for r in res[i] if keep(r)]
            (f1, b1), (f2, b2) = paired(a, b, 1.0), paired(a, b, 2.0)
            paired_rows.append((g, labels[i], len(f1), len(b1), len(f2), len(b2)))
    lines += _common.markdown_table([C("set"), C("config"), C("@1 m fixed", **right), C("@1 m broken", **right),
                                     C("@2 m fixed", **right), C("@2 m broken", **right)], paired_rows)
    if cpu is not None:
        lines += ["", "CPU per query of the whole localizer (segment + retrieve + align, window index built "
                      "once outside the timing), configs interleaved on the same queries in one process:", ""]
        lines += _common.markdown_table([C("config"), C("CPU ms per query", fmt=".0f", **right)], zip(labels, cpu))
    return "\n".join(lines) + "\n"


def _config(preset: str, sets: list[str]) -> dict:
    return resolve(preset, parse_overrides(sets))[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("datasets", nargs="+", help="dataset folders, each optionally PATH:N (its first N samples)")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--vs", action="append", default=[],
                    help="space-separated KEY=VALUE overrides of another config (repeatable), on top of --set")
    ap.add_argument("--cache", default=None, help="folder for cached retrievals")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--out", default=None, help="per-sample records (jsonl)")
    ap.add_argument("--from-records", default=None,
                    help="re-read the per-sample records of an earlier --out instead of running")
    ap.add_argument("--report", default=None, help="write the markdown tables here")
    ap.add_argument("--labels", nargs="+", default=None, help="names of the configs in the report")
    ap.add_argument("--truth-probe", action="store_true",
                    help="refine each lost sample's truth at the last level: a search or a score loss?")
    ap.add_argument("--corridor-probe", action="store_true",
                    help="search every answer's road at the last level, both ways: what would the best fix / break?")
    ap.add_argument("--cpu", nargs="*", default=None, metavar="DATASET",
                    help="also time whole queries of every config on these datasets (PATH or PATH:N)")
    args = ap.parse_args(argv)
    _common.setup_process()
    configs = [_config(args.preset, args.sets)]
    configs += [_config(args.preset, args.sets + vs.split()) for vs in args.vs]
    if configs[0].get("frames", 1) > 1:  # the query would be the current frame alone, not eval's fused one
        ap.error("bench_fine localizes single frames (frames 1): it fuses no history frames as eval does")
    for vs, cfg in zip(args.vs, configs[1:]):
        # every config is served config 0's query and coarse retrieval: a --vs of another stage would
        # show config 0's coarse numbers under its name
        differ = [k for k in COARSE_KEYS if cfg.get(k) != configs[0].get(k)]
        if differ:
            ap.error(f"--vs {vs!r} changes {', '.join(differ)}: bench_fine varies the fine stage only (every "
                     f"config gets config 0's query and retrieval); run it again with --set and its own --cache")
    if args.from_records:
        res = [[] for _ in configs]
        for line in Path(args.from_records).read_text(encoding="utf-8").splitlines():
            rec = json.loads(line)
            res[rec["config"]].append(rec)
    else:
        res = run(args.datasets, configs, cache=Path(args.cache) if args.cache else None, limit=args.limit,
                  out=Path(args.out) if args.out else None, truth_probe=args.truth_probe,
                  corridor=args.corridor_probe)
    for i, recs in enumerate(res):
        print(f"config {i}: {json.dumps(summary(recs))}")
        for r in recs:
            if r["loss"]:
                f = r["final"]
                print(f"  {r['dataset']}/{r['id']} loss={r['loss']} err={f['err']:.1f} along={f['along']:.1f} "
                      f"yaw_err={f['yaw_err']:.0f} rank={r['chosen_rank']} coarse_err="
                      f"{r['coarse']['err'] if r['coarse'] else -1:.1f}/{r['coarse']['yaw_err'] if r['coarse'] else -1:.0f}"
                      f" aligned={[(a['rank'], a['score'], a['err']) for a in r['aligned']]}"
                      + (f" probe={r['probe']}" if "probe" in r else ""))
        if any("corridor" in r for r in recs):
            print(f"  corridor probe, R@1 m if its best replaced the answer: " + "; ".join(
                f"margin {m:g}: {h} (+{f} -{b})" for m, h, f, b in corridor_counts(recs)))
    if args.report:
        labels = args.labels or [f"config {i}" for i in range(len(res))]
        cpu = cpu_per_query(args.cpu, configs, limit=args.limit) if args.cpu else None
        Path(args.report).write_text(report(res, labels, argv, cpu), encoding="utf-8")
    for i in range(1, len(res)):
        for tol in (1.0, 2.0):
            fixed, broken = paired(res[0], res[i], tol)
            print(f"config {i} vs 0 @{tol:g} m: fixed {len(fixed)} {fixed}; broken {len(broken)} {broken}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
