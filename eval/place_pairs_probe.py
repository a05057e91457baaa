"""Where a whole-map place search loses the truth's pair: shortlist, coarse pairs, rescore, refine.

For each tuning town (``write_dataset`` noisy, its seed and side) every query is localized on
the whole map in place mode (``place_search_min_km2`` 0, retriever options ``--options`` on top
of ``fast``) with the place search's steps recorded, and prints per query:

- ``desc``: the shortlist rank (``PlaceIndex.best``) of the first place within ``--near-m`` of
  the truth (inf: not in the ``place_candidates``),
- ``coarse``: the rank, among the shortlisted places ordered by their best 4 m score alone, of the
  first place whose best offset is within ``--pair-m`` of the truth; ``cut``: how many places
  the pair loop took (the rest are never rescored),
- ``sent``: the coarse rank of the truth's pair (within ``--pair-m`` and ``--pair-deg``) among
  the pairs sent to the 2 m rescore (inf: not sent),
- ``resc``: its rank after the rescore (``max_pairs`` best are refined),
- the final error and, from ``--ref`` (a ``city_variants.py --json`` file), the window's.

and a table of where the queries the window finds and the place search misses were lost (the
stage of :func:`bevclassic.retrieval.place_search.place_search_verdict`, as ``bevclassic localize`` names
it, from the retrieval's own trace; found: within 1 m; it orders the places with the prior, as the
search does, where the ``coarse`` column uses the 4 m score alone). Every
step is the first pass's: an unsure query's second pass (``place_second_pairs``) filters and
rescores a deeper shortlist too, and ``2nd`` marks the queries that took it.
``--json`` also keeps, per query, every shortlisted place's best 4 m score, descriptor distance
and hit (``place_*``) and every rescored pair's 2 m score, hit and its place's distance
(``pair_*``): the offline re-rankings of city_scale_notes.md "Session 10, rank6" read those.
Tuning seeds only; the window reference is a ``city_variants.py --json`` run of the same towns::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/city_variants.py --work /tmp/rank6 \
        --towns 20:5000:40 8:5000:30 21:3000:40 22:2000:40 --variants 'window={"place_search_min_km2": -1}' \
        'main={}' --json /tmp/rank6/ref.json
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/place_pairs_probe.py --work /tmp/rank6 \
        --towns 20:5000:40 8:5000:30 21:3000:40 22:2000:40 --ref /tmp/rank6/ref.json \
        --options '{"place_prior_weight": 0}' --json /tmp/rank6/probe.json
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def _angle(a, b) -> float:
    return abs(math.degrees(math.remainder(a - b, 2 * math.pi)))


def run_town(path: Path, n: int, options: dict, near_m: float, pair_m: float, pair_deg: float) -> list[dict]:
    from _common import setup_process

    setup_process()
    from bench_city import whole_map_grid
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer, load_inputs
    from bevclassic.presets import preset
    from bevclassic.retrieval import places as P
    from bevclassic.retrieval import pyramid as PY
    from bevclassic.retrieval.place_search import place_search_verdict

    ds = Dataset(path)
    samples = list(ds)[:n]
    full = ds.load_map(samples[0].map)
    cfg = preset("fast")
    cfg["retriever"]["options"] = {"place_search_min_km2": 0.0, **options}
    loc = Localizer(cfg)
    rc = loc.retriever.config
    index = loc.retriever.prepare_map(full)
    grid = whole_map_grid(full.frame.bounds)
    view = loc.retriever.view(index, grid)
    rec: dict = {}
    lmf, best, rescore = P.local_matched_filter, P.PlaceIndex.best, PY.PyramidRetriever._rescore_pairs

    def lmf_rec(templates, coarse, corners, span, headings=None, run=1):
        vol = lmf(templates, coarse, corners, span, headings, run=run)
        if "best" not in rec:  # the first pass's (a second pass filters a deeper shortlist again)
            rec.update(corners=np.asarray(corners).reshape(-1, 2), span=span, best=vol.max(1).reshape(len(vol), -1))
        return vol

    def best_rec(self, q, k, block_m, **kw):
        out = best(self, q, k, block_m, **{**kw, "with_distances": True})
        # the shortlist's own distances (magnitudes plus the phase term), for --json; the first pass's
        if "xy" not in rec:
            rec.update(shortlist=out[0], xy=self.xy[out[0]], dd=out[1])
        return out if kw.get("with_distances") else out[0]

    def rescore_rec(self, qf, index, pc, pairs, *a, **kw):
        out = rescore(self, qf, index, pc, pairs, *a, **kw)
        if "pc" not in rec:  # the first pass's
            rec.update(pc=pc, sent=list(pairs), rescored=list(out))
        return out

    P.local_matched_filter, P.PlaceIndex.best, PY.PyramidRetriever._rescore_pairs = lmf_rec, best_rec, rescore_rec
    rows = []
    try:
        for s in samples:
            rec.clear()
            inputs, history = load_inputs(ds, s)
            t = time.process_time()
            r = loc.localize(inputs, full, grid, index=view, history=history)
            dt = time.process_time() - t
            err = math.hypot(r.pose.x - s.pose.x, r.pose.y - s.pose.y) if r.ok and r.pose is not None else math.inf
            row = {"id": s.id, "err": err, "s": dt, "p_2m": float(r.p_2m), "desc": math.inf, "coarse": math.inf,
                   "cut": 0, "sent": math.inf, "resc": math.inf, "n_sent": 0,
                   "second": r.retrieval is not None and "place_second_pass" in r.retrieval.debug}
            truth = np.array([s.pose.x, s.pose.y])
            if "xy" in rec:
                near = np.flatnonzero(np.hypot(*(rec["xy"] - truth).T) <= near_m)
                row["desc"] = int(near[0]) if len(near) else math.inf
            if "best" in rec and "pc" in rec:
                pc, span = rec["pc"], rec["span"]
                t_ = (span - 1) // 2
                b = rec["best"]
                at = b.argmax(1)
                i = rec["corners"][:, 0] + at // span
                j = rec["corners"][:, 1] + at % span
                wxy = np.asarray(pc.world(i, j), float).reshape(-1, 2) if len(i) else np.zeros((0, 2))
                order = np.argsort(-b.max(1), kind="stable")
                hit = np.hypot(*(wxy[order] - truth).T) <= pair_m
                row["coarse"] = int(np.flatnonzero(hit)[0]) if hit.any() else math.inf
                row["coarse_desc"] = int(order[np.flatnonzero(hit)[0]]) if hit.any() else math.inf
                # per shortlisted place (descriptor order): its best 4 m score, its descriptor
                # score and whether its best offset is within --pair-m of the truth
                row["place_best"] = b.max(1).tolist()
                row["place_dd"] = np.asarray(rec["dd"], float).tolist()
                row["place_hit"] = (np.hypot(*(wxy - truth).T) <= pair_m).astype(int).tolist()
                sent = sorted(rec["sent"], key=lambda p: -p[0])
                row["n_sent"] = len(sent)
                # places the pair loop took: those whose best offset made a sent pair
                keys = {(int(p[1]), int(p[2])) for p in sent}
                row["cut"] = sum((int(a), int(c)) in keys for a, c in zip(i, j))
                for k, p in enumerate(sent):
                    x, y = np.asarray(pc.world([p[1]], [p[2]]), float).reshape(2)
                    if math.hypot(x - truth[0], y - truth[1]) <= pair_m and _angle(p[3], s.pose.yaw) <= pair_deg:
                        row["sent"] = k
                        break
                res = sorted(rec["rescored"], key=lambda p: -p[0])
                for k, p in enumerate(res):
                    x, y = np.asarray(pc.world([p[1]], [p[2]]), float).reshape(2)
                    if math.hypot(x - truth[0], y - truth[1]) <= pair_m and _angle(p[3], s.pose.yaw) <= pair_deg:
                        row["resc"] = k
                        break
                # per rescored pair (the rescore's input order, which holds only when it dropped
                # none: a hypothesis without an offset inside the map is left out): its 2 m score,
                # whether it is the truth's and the descriptor distance of the place it came from
                # (NaN: no shortlisted place's best offset is at that pair)
                fed = sorted(rec["sent"], key=lambda p: -p[0])[:rc.place_rescore_pairs]
                if len(fed) == len(rec["rescored"]):
                    place_of = {}
                    for pl, (a, c) in enumerate(zip(i.tolist(), j.tolist())):
                        place_of.setdefault((int(a), int(c)), pl)
                    dd = np.asarray(rec["dd"], float)
                    hits = []
                    for p in rec["rescored"]:
                        x, y = np.asarray(pc.world([p[1]], [p[2]]), float).reshape(2)
                        hits.append(int(math.hypot(x - truth[0], y - truth[1]) <= pair_m
                                        and _angle(p[3], s.pose.yaw) <= pair_deg))
                    row["pair_score"] = [float(p[0]) for p in rec["rescored"]]
                    row["pair_dd"] = [float(dd[place_of[(int(p[1]), int(p[2]))]]) if (int(p[1]), int(p[2])) in place_of
                                      else math.nan for p in fed]
                    row["pair_hit"] = hits
            # the stage that lost the truth, as bevclassic localize's bundle names it (found: within 1 m)
            trace = r.retrieval.debug.get("place_search") if r.retrieval is not None else None
            row["stage"] = ("found" if err <= 1.0 else "no descriptor") if trace is None else \
                place_search_verdict(trace, s.pose, r.pose if r.ok else None, found_m=1.0, near_m=near_m,
                                     pair_m=pair_m, pair_deg=pair_deg)["stage"]
            rows.append(row)
    finally:
        P.local_matched_filter, P.PlaceIndex.best, PY.PyramidRetriever._rescore_pairs = lmf, best, rescore
    return rows


def prior_table(rows: list[dict], weights=(0.0, 0.1, 0.2, 0.3, 0.5, 1.0), ks=(5, 20, 50, 150, 300)) -> list[str]:
    """Offline: how many queries have a truth's place (best offset within ``--pair-m``) among the best
    k places when ranked by best 4 m score - w x descriptor distance / the shortlist's median
    (``place_prior_weight`` w), and the truth's pair among the best k rescored pairs when ranked by
    2 m score - w x its place's distance / median (a prior on the rescore, not in the library)."""

    def first_hit(score, hit):
        h = np.flatnonzero(np.asarray(hit, bool)[np.argsort(-score, kind="stable")])
        return h[0] if len(h) else math.inf

    out = [f"  places: truth's place within the best k of {ks}, by coarse - w dist / median"]
    pl = [r for r in rows if "place_best" in r]
    for w in weights:
        rk = [first_hit(np.array(r["place_best"]) - w * np.array(r["place_dd"]) / max(np.median(r["place_dd"]), 1e-12),
                        r["place_hit"]) for r in pl]
        out.append(f"    w {w:4.2f}: " + " ".join(f"{sum(x < k for x in rk):4d}" for k in ks) + f"   of {len(pl)}")
    out.append(f"  rescored pairs: truth's pair within the best k of {ks}, by 2 m score - w dist / median")
    pr = [r for r in rows if r.get("pair_score")]
    for w in weights:
        rk = [first_hit(np.array(r["pair_score"]) - w * np.array(r["pair_dd"]) / max(np.median(r["place_dd"]), 1e-12),
                        r["pair_hit"]) for r in pr]
        out.append(f"    w {w:4.2f}: " + " ".join(f"{sum(x < k for x in rk):4d}" for k in ks) + f"   of {len(pr)}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="town datasets (reused; made when missing)")
    ap.add_argument("--towns", nargs="+", required=True, help="SEED:SIDE_M:QUERIES, tuning seeds < 100")
    ap.add_argument("--options", default="{}", help="JSON retriever options")
    ap.add_argument("--ref", type=Path, help="city_variants.py --json output with a 'window' variant")
    ap.add_argument("--near-m", type=float, default=12.0)
    ap.add_argument("--pair-m", type=float, default=6.0)
    ap.add_argument("--pair-deg", type=float, default=15.0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bevclassic.retrieval.pyramid import PyramidRetriever
    from _common import tuning_towns

    options = json.loads(a.options)
    cfg = PyramidRetriever.Config(**{k: v for k, v in options.items()})
    ref = json.loads(a.ref.read_text()) if a.ref else {}
    everything, lost = {}, {}
    for seed, side, n, d in tuning_towns(a.work, a.towns):
        spec = f"{seed}:{side}:{n}"
        rows = run_town(d, n, options, a.near_m, a.pair_m, a.pair_deg)
        win = {x["id"]: x["err"] for x in ref.get(spec, {}).get("window", [])}
        print(f"town seed {seed}, {side} m, {n} queries: R@1m {sum(r['err'] <= 1 for r in rows)}")
        print("  id              err(m)  win(m)   desc  coarse (desc) cut  sent/n   resc   stage (2nd: a second pass ran, its pairs count; "
              "the other columns are the first pass's)")
        for r in rows:
            r["win"] = win.get(r["id"], math.nan)
            st = r["stage"]
            if st != "found":
                print(f"  {r['id']:15s} {r['err']:7.1f} {r['win']:7.1f} {r['desc']:6} {r['coarse']:6} "
                      f"({r.get('coarse_desc', '-')}) {r['cut']:4} {r['sent']:4}/{r['n_sent']:<4} {r['resc']:5}   {st}"
                      f"{' 2nd' if r['second'] else ''}")
            if st != "found" and r["win"] <= 1.0:
                lost.setdefault(st, []).append(r["id"])
        everything[spec] = rows
        sys.stdout.flush()
    print("window finds, place search misses, by stage lost:")
    for st, ids in lost.items():
        print(f"  {st:14s} {len(ids):3d}  {' '.join(ids)}")
    print("\n".join(prior_table([r for rows in everything.values() for r in rows])))
    if a.json:
        a.json.write_text(json.dumps(everything))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
