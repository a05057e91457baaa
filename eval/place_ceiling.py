"""Where the truth's place ranks in the descriptor shortlist of a whole-map search (its ceiling).

For each tuning town (``write_dataset`` noisy, its seed and side) and each descriptor variant,
the places of the whole map are built (:func:`bevclassic.retrieval.places.build_places` on the
coarse canvas, as ``PyramidRetriever.prepare_map`` builds it) and every query's shortlist is
ranked (:meth:`PlaceIndex.best`, one place per ``place_separation_m`` block). Prints per town
and pooled: the median rank of the first shortlisted place within ``--near-m`` of the truth,
the share of queries with it in the best 20 / 100 / 400 / ``candidates`` (the ceiling: what the
coarse filter can at best be given) / 2000, the CPU ms of ``best`` per query (``candidates``
places; variants alternate query by query) and the places' memory.

A variant is ``NAME=JSON`` with any of: ``rings``, ``harmonics``, ``marking_rings``, ``noise``
({}: unweighted), ``noise_floor``, ``weights`` (build; nested lists broadcast to channels x rings
x harmonics, instead of the noise weights), ``phase_weight``, ``pool``, ``candidates``,
``min_coverage`` (query); unset ones are ``PyramidRetriever.Config``'s place options
(``place_marking_rings``, ``place_noise``, ...). ``old={"marking_rings": 0, "noise": {}}`` is the
descriptor before session 9.
``--noise`` also prints, per descriptor dimension, the mean squared difference between a query's
z-scored magnitudes and those of the place nearest its truth (the places' own spread is 1), per
town and pooled in the form of ``places.PLACE_NOISE`` (the table was fitted as the pooled noise
of the ``mark2`` variant below over seeds 8, 9, 20, 21; the weights are ``(1 + f) / (noise + f)``).

A second place key (``eval/_fourier_key.py``, city_scale_notes.md "Session 13, desc13"): per
channel the 2-D Fourier magnitude of the place's disc patch on the coarse canvas (mean removed, a
radial Hann taper of ``taper_m``; marking channels ``mark_taper_m``, 0: left out), sampled in
polar frequency ``bands`` (in bins of 1 / (nfft x 4 m)) by the magnitudes of its even circular
``harmonics`` over the frequency angle (rotation-invariant; the query's over its observed pixels),
z-scored over the map. Variant keys: ``key`` "fourier" (that key alone over every place), "sum"
(the best ``fuse_pool`` places by ring magnitudes, plus the best ``fourier_pool`` by the key, ranked
by the ring distance with its phases + ``fuse_weight`` x the key's distance, each over its median
over the map) or "rank" (the two ranks, the same weight); ``fourier`` (the key's options),
``fourier_noise`` (C x D noise of each z-scored dimension or ``"FILE#VARIANT"`` of a table
``--fourier-noise`` wrote; weights ``(1 + f) / (noise + f)``, ``f = fourier_floor``),
``fourier_phase`` (+ that weight x the phase distance of the key's harmonics, its own heading) and
``joint`` ("phi": the key's and the rings' phases lined up at one heading). Session 13::

    python eval/place_ceiling.py --work /tmp/rank6 --towns 20:5000:40 21:3000:40 22:2000:40 8:5000:30 \
        9:5000:40 7:2000:40 --variants 'main={}' 'four={"key": "fourier"}' --fourier-noise /tmp/fn_old.json
    python eval/place_ceiling.py --work /tmp/recall11 --towns 31:5000:40 32:5000:40 33:5000:40 \
        --variants 'main={}' 's025={"key": "sum", "fuse_weight": 0.25, "fourier_pool": 0,
        "fourier_noise": "/tmp/fn_old.json#four"}'

Session 9 (city_scale_notes.md, "Session 9, recall4"), tuning seeds only::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/place_ceiling.py --work /tmp/recall4 \\
        --towns 8:5000:40 9:5000:40 20:5000:40 21:3000:40 --noise \\
        --variants 'old={"marking_rings": 0, "noise": {}}' 'mark2={"noise": {}}' 'new={}'
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

BUILD = ("rings", "harmonics", "marking_rings", "noise", "noise_floor", "weights")
QUERY = ("phase_weight", "pool", "candidates", "min_coverage")
#: the second key (the 2-D Fourier magnitude of each channel's disc patch, eval/_fourier_key.py) and
#: how it ranks the places: ``key`` "ring" (main's), "fourier" (alone), "sum" (ring + ``fuse_weight``
#: x Fourier distance, each over its median over the map), "rank" (place ranks, same weight)
FOURIER = ("key", "fuse_weight", "fuse_pool", "fourier_pool", "fourier_phase", "joint", "fourier", "fourier_noise", "fourier_floor")
FOURIER_DEFAULT = {"nfft": 32, "bands": [1.5, 3, 4.5, 6.5, 9, 12, 16.5], "harmonics": [0, 2, 4],
                   "taper_m": 50.0, "mark_taper_m": 26.0, "log": False}


def _variant(text: str) -> tuple[str, dict]:
    name, _, opts = text.partition("=")
    try:
        v = json.loads(opts or "{}")
    except json.JSONDecodeError as e:
        raise SystemExit(f"--variants {text!r}: the options after '=' must be a JSON object ({e.msg})") from None
    bad = set(v) - set(BUILD) - set(QUERY) - set(FOURIER)
    if bad:
        raise SystemExit(f"--variants {name}: unknown keys {sorted(bad)} (known: {BUILD + QUERY + FOURIER})")
    return name, v


def _settings(cfg, v: dict, specs) -> tuple[dict, dict]:
    """build_places and query options of variant ``v`` on top of ``cfg``'s place options."""
    from bevclassic.retrieval import places as P

    b = {"rings": cfg.place_rings, "harmonics": cfg.place_harmonics, "marking_rings": cfg.place_marking_rings,
         "noise": cfg.place_noise, "noise_floor": cfg.place_noise_floor}
    b.update({k: v[k] for k in BUILD if k in v})
    if "weights" not in v:
        try:
            b["weights"] = P.noise_weights(specs, b["noise"], b["noise_floor"], b["rings"], b["harmonics"],
                                           b["marking_rings"] > 0).tolist()
        except ValueError as e:  # e.g. other rings than the fitted table's: say which variant
            raise SystemExit(f"--variants {v}: {e} (give \"noise\": {{}} or a table of that shape)") from None
    del b["noise"], b["noise_floor"]
    query = {"phase_weight": cfg.place_phase_weight, "pool": cfg.place_phase_pool,
             "candidates": cfg.place_candidates, "min_coverage": cfg.place_min_coverage}
    query.update({k: v[k] for k in QUERY if k in v})
    return b, query


def _localizer():
    """The localizer whose place search is probed: ``fast``, the place search at any area."""
    from bevclassic.localizer import Localizer
    from bevclassic.presets import preset

    cfg = preset("fast")
    cfg["retriever"]["options"] = {"place_search_min_km2": 0.0}
    return Localizer(cfg)


def run_town(path: Path, n: int, variants: dict[str, dict], near_m: float, rank_n: int) -> dict:
    """Per variant: rows (id, rank, best() s) and the places' bytes; per variant the noise sums."""
    from _common import setup_process

    setup_process()
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import load_inputs
    from bevclassic.retrieval import _features as F
    from bevclassic.retrieval import places as P

    import _fourier_key as FK

    ds = Dataset(path)
    samples = list(ds)[:n]
    full = ds.load_map(samples[0].map)
    loc = _localizer()
    r = loc.retriever
    cfg = r.config
    sc = F.template_size(cfg.coarse_resolution, cfg.radius_m)
    bounds = full.frame.bounds
    # the coarse canvas of PyramidRetriever.prepare_map (its places are built on it)
    coarse = F.map_canvas(full, bounds, r.specs, resolution=cfg.coarse_resolution, pad=sc // 2 + 1,
                          edge_sigma_m=cfg.coarse_edge_sigma_m)
    built, out = {}, {}
    for name, v in variants.items():
        b, _ = _settings(cfg, v, r.specs)
        key = json.dumps(b, sort_keys=True)
        if key not in built:
            t = time.process_time()
            pi = P.build_places(coarse, r.specs, radius_m=cfg.radius_m, stride_m=cfg.place_stride_m,
                                map_bounds=bounds, **b)
            built[key] = (pi, time.process_time() - t)
        pi, bt = built[key]
        nbytes = sum(a.nbytes for a in pi.arrays().values())
        out[name] = {"rows": [], "bytes": nbytes, "build_s": bt, "noise": None, "count": None,
                     "names": [r.specs[c].name for c in pi.channels], "scale": pi.scale,
                     "fnoise": None, "fcount": None}
        if v.get("key", "ring") != "ring":
            fo = _fourier_opts(v, r.specs, pi.channels)
            fkey = json.dumps(fo, sort_keys=True)
            if fkey not in built:
                t = time.process_time()
                res = coarse.frame.resolution
                bx0, _, _, by1 = coarse.frame.bounds
                jj = np.unique(np.round((pi.xy[:, 0] - bx0) / res).astype(int))
                ii = np.unique(np.round((by1 - pi.xy[:, 1]) / res).astype(int))
                assert len(ii) * len(jj) == len(pi.xy)
                zc = FK.place_fourier(coarse, pi.channels, ii, jj, sc, res, fo)
                feat = np.abs(zc)
                mean, std = feat.mean(0), np.maximum(feat.std(0), 1e-6)
                built[fkey] = ((feat - mean) / std, mean, std, time.process_time() - t, zc / std)
            out[name]["fourier_build_s"] = built[fkey][3]
            out[name]["bytes_fourier"] = built[fkey][0].nbytes
    names = list(variants)
    for qi, s in enumerate(samples):
        inputs, _ = load_inputs(ds, s)
        query = loc.segmenter.segment(inputs)
        (qc,) = F.query_pyramid(query, r.specs, edge_sigma_m=cfg.coarse_edge_sigma_m,
                                resolutions=[cfg.coarse_resolution / cfg.supersample])
        for name in names[qi % len(names):] + names[:qi % len(names)]:
            b, q = _settings(cfg, variants[name], r.specs)
            pi = built[json.dumps(b, sort_keys=True)][0]
            qd = P.query_descriptor(qc, pi, r.specs, radius_m=cfg.radius_m, min_coverage=q["min_coverage"])
            if qd.rings == 0:
                out[name]["rows"].append({"id": s.id, "rank": math.inf, "s": 0.0})
                continue
            v = variants[name]
            if v.get("key", "ring") != "ring":
                fo = _fourier_opts(v, r.specs, pi.channels)
                fz, fmean, fstd, _, fzc = built[json.dumps(fo, sort_keys=True)]
                fqc = FK.query_fourier(qc, pi.channels, sc, coarse.frame.resolution, fo)
                fq = (np.abs(fqc) - fmean) / fstd
                fqc = fqc / fstd
                fscale = _fourier_scale(v, r.specs, pi.channels, fz.shape[1:])
                t = time.process_time()
                ranked = _fused_rank(pi, qd, fz, fq, fscale, v, q, cfg.place_separation_m, (fzc, fqc, fo))
                dt = time.process_time() - t
                at = int(np.argmin(np.hypot(*(pi.xy - [s.pose.x, s.pose.y]).T)))
                o = out[name]
                fd = (fq - fz[at]) ** 2
                o["fnoise"] = fd if o["fnoise"] is None else o["fnoise"] + fd
                o["fcount"] = 1 if o["fcount"] is None else o["fcount"] + 1
            else:
                t = time.process_time()
                pi.best(qd, q["candidates"], cfg.place_separation_m, phase_weight=q["phase_weight"], pool=q["pool"])
                dt = time.process_time() - t
                ranked = pi.best(qd, max(rank_n, q["candidates"]), cfg.place_separation_m,
                                 phase_weight=q["phase_weight"], pool=q["pool"])
            near = np.flatnonzero(np.hypot(*(pi.xy[ranked] - [s.pose.x, s.pose.y]).T) <= near_m)
            out[name]["rows"].append({"id": s.id, "rank": int(near[0]) if len(near) else math.inf, "s": dt})
            # noise: the query's z-scored magnitudes against the place nearest the truth's, per
            # dimension, in units of the places' spread (1 after z-scoring)
            at = int(np.argmin(np.hypot(*(pi.xy - [s.pose.x, s.pose.y]).T)))
            sc2 = pi.scale ** 2
            d = np.where(sc2 > 0, (qd.mag - pi.desc[at]) ** 2 / np.maximum(sc2, 1e-12), 0.0)
            d[:, qd.rings:] = 0
            cnt = np.zeros_like(d)
            cnt[:, :qd.rings] = 1
            o = out[name]
            o["noise"] = d if o["noise"] is None else o["noise"] + d
            o["count"] = cnt if o["count"] is None else o["count"] + cnt
    return out


def _fourier_opts(v: dict, specs, chans) -> dict:
    fo = dict(FOURIER_DEFAULT)
    fo.update(v.get("fourier", {}))
    bad = set(fo) - set(FOURIER_DEFAULT)
    if bad:
        raise SystemExit(f"--variants: unknown fourier keys {sorted(bad)} (known: {sorted(FOURIER_DEFAULT)})")
    from bevclassic.raster import MARKING_CLASSES

    fo["marking"] = [bool(all(c in MARKING_CLASSES for c in specs[i].classes)) for i in chans]
    return fo


def _fourier_scale(v: dict, specs, chans, shape) -> np.ndarray:
    """(C, D) factor of each z-scored Fourier dimension: sqrt(channel weight x noise weight)."""
    w = np.array([specs[c].weight for c in chans], float)[:, None] * np.ones(shape)
    noise = v.get("fourier_noise", {})
    if isinstance(noise, str):  # "FILE#NAME": a table --fourier-noise wrote
        path, _, key = noise.partition("#")
        noise = json.loads(Path(path).read_text())[key]
    if noise:
        f = v.get("fourier_floor", 0.1)
        w = w * (1 + f) / (np.asarray(noise, float) + f)
    return np.sqrt(w).astype(np.float32)


def _block_order(pi, order: np.ndarray, block_m: float) -> np.ndarray:
    """``order`` (places, best first) with only the first place of each block kept."""
    _, first = np.unique(pi.blocks(block_m)[order], return_index=True)
    first.sort()
    return order[first]


def _fused_rank(pi, qd, fz, fq, fscale, v, q, block_m, cplx=None) -> np.ndarray:
    """Places (one per block, best first) by the Fourier key alone or fused with the ring distance:
    over the best ``fuse_pool`` places by ring magnitudes and the best ``fourier_pool`` by the
    Fourier key (0: the ring pool only, the key then only re-ranks it)."""
    fzs = (fz * fscale).reshape(len(fz), -1)
    fqs = (fq * fscale).reshape(-1)
    df = np.einsum("nd,nd->n", fzs, fzs) - 2.0 * (fzs @ fqs) + float(fqs @ fqs)
    key = v["key"]
    if key == "fourier":
        return _block_order(pi, np.argsort(df, kind="stable"), block_m)
    dm = pi.distances(qd.mag, qd.rings)
    n, nf = v.get("fuse_pool", q["pool"]), v.get("fourier_pool", v.get("fuse_pool", q["pool"]))
    part = np.argpartition(dm, n - 1)[:n]
    if nf > 0:
        part = np.union1d(part, np.argpartition(df, nf - 1)[:nf])
    dr = dm[part] + q["phase_weight"] * pi.phase_distances(qd, part)
    lam = v.get("fuse_weight", 1.0)
    mu, joint = v.get("fourier_phase", 0.0), v.get("joint", "none")
    if mu > 0 or joint != "none":
        fzc, fqc, fo = cplx
        kk = np.array(fo["harmonics"], float)
        nb = len(fo["bands"]) - 1
        hk = np.tile(kk, nb)  # harmonic of each Fourier dimension
        on = hk > 0
        zp = (fzc[part] * fscale)[:, :, on].reshape(len(part), -1)
        zq = (fqc * fscale)[:, on].reshape(-1)
        kd = np.broadcast_to(hk[on], fscale[:, on].shape).reshape(-1)
        if joint == "conj":
            zq = np.conj(zq)
        elif joint == "phi":
            # the ring harmonics' angle convention (from east / the vehicle's x, counter-clockwise):
            # a place's frequency angle is measured from east towards south (-phi), a query's from
            # its column axis (-y) towards its row axis (-x) (-phi - 90 deg)
            zp = np.conj(zp)
            zq = np.conj(zq) * np.exp(1j * kd * np.pi / 2)
        yaws = np.arange(36) * (2 * np.pi / 36)
        prod = zp * np.conj(zq)[None]
        ang = np.outer(kd, yaws)
        prof_f = prod.real @ np.cos(ang) - prod.imag @ np.sin(ang)  # Re sum z e^{i k yaw}
        mags_f = np.abs(zp) @ np.abs(zq)
        if joint != "none":
            from bevclassic.retrieval.places import _profiles
            prof_r = _profiles(pi.coef[part], qd, yaws)
            mags_r = np.abs(pi.coef[part]).reshape(len(part), -1) @ np.abs(qd.coef).reshape(-1)
            # ring phases + lam-scaled Fourier phases lined up at one heading
            sr = q["phase_weight"] / max(float(np.median(dm[::16])), 1e-9)
            sf = mu / max(float(np.median(df[::16])), 1e-9)
            tot = sr * prof_r + sf * prof_f
            pd = 2.0 * np.maximum(sr * mags_r + sf * mags_f - tot.max(1), 0.0)
            score = dm[part] / max(float(np.median(dm[::16])), 1e-9) + lam * df[part] / max(float(np.median(df[::16])), 1e-9) + pd
            return _block_order(pi, part[np.argsort(score, kind="stable")], block_m)
        fpd = 2.0 * np.maximum(mags_f - prof_f.max(1), 0.0)
        df = df.copy()
        df[part] = df[part] + mu * fpd
    if key == "sum":
        score = dr / max(float(np.median(dm[::16])), 1e-9) + lam * df[part] / max(float(np.median(df[::16])), 1e-9)
    elif key == "rank":
        rr = np.empty(len(part))
        rr[np.argsort(dr, kind="stable")] = np.arange(len(part))
        rf = np.empty(len(part))
        rf[np.argsort(df[part], kind="stable")] = np.arange(len(part))
        score = rr + lam * rf
    else:
        raise SystemExit(f"--variants: key must be ring, fourier, sum or rank, got {key!r}")
    return _block_order(pi, part[np.argsort(score, kind="stable")], block_m)


def summary(rows: dict[str, dict], candidates: dict[str, int]) -> list[str]:
    lines = ["  variant       median  <20  <100  <150  <400  <cand(ceiling)  <2000   best ms   places MB"
             "   (counts <20 / <150 / <cand of n)"]
    for name, o in rows.items():
        rk = np.array([x["rank"] for x in o["rows"]], float)
        pct = lambda k: 100.0 * np.mean(rk < k)  # noqa: E731
        c = candidates[name]
        ms = 1000 * float(np.median([x["s"] for x in o["rows"]]))
        mb = (o["bytes"] + o.get("bytes_fourier", 0)) / 1e6
        lines.append(f"  {name:12s} {np.median(rk):6.1f} {pct(20):4.0f} {pct(100):5.0f} {pct(150):5.0f} {pct(400):5.0f} "
                     f"{pct(c):8.0f} ({c}) {pct(2000):6.0f} {ms:9.1f} {mb:10.0f}"
                     f"   ({int((rk < 20).sum())} / {int((rk < 150).sum())} / {int((rk < c).sum())} of {len(rk)})")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="town datasets (reused; made when missing)")
    ap.add_argument("--towns", nargs="+", required=True, help="SEED:SIDE_M:QUERIES, tuning seeds < 100")
    ap.add_argument("--variants", nargs="+", required=True, help="NAME=JSON descriptor options")
    ap.add_argument("--near-m", type=float, default=12.0, help="a shortlisted place this near the truth finds it")
    ap.add_argument("--rank-n", type=int, default=4000, help="blocks ranked (ranks beyond are inf)")
    ap.add_argument("--noise", action="store_true", help="print the per-dimension noise of the first variant")
    ap.add_argument("--fourier-noise", type=Path,
                    help="write the pooled per-dimension noise of each Fourier variant here (JSON, name -> C x D)")
    ap.add_argument("--json", type=Path, help="also write every row here")
    a = ap.parse_args(argv)
    from _common import tuning_towns

    variants = dict(_variant(v) for v in a.variants)
    cfg = _localizer().retriever.config  # the candidates run_town queries with
    cands = {k: v.get("candidates", cfg.place_candidates) for k, v in variants.items()}
    pooled = {k: {"rows": [], "bytes": 0} for k in variants}
    noise_sum = noise_cnt = noise_names = None
    everything = {}
    fsum, fcnt = {}, {}
    for seed, side, n, d in tuning_towns(a.work, a.towns):
        spec = f"{seed}:{side}:{n}"
        rows = run_town(d, n, variants, a.near_m, a.rank_n)
        print(f"town seed {seed}, {side} m, {n} queries")
        print("\n".join(summary(rows, cands)), flush=True)
        first = rows[next(iter(variants))]
        if a.noise and first["noise"] is not None:
            noise = first["noise"] / np.maximum(first["count"], 1)
            print("  noise (mean squared z difference at the truth) per channel: rings x harmonics")
            for c in range(noise.shape[0]):
                print(f"    {first['names'][c]}: " + "  ".join("/".join(f"{x:.2f}" for x in ring) for ring in noise[c]))
        if first["noise"] is not None:
            noise_sum = first["noise"] + noise_sum if noise_sum is not None else first["noise"]
            noise_cnt = first["count"] + noise_cnt if noise_cnt is not None else first["count"]
            noise_names = first["names"]
        for k in variants:
            if rows[k]["fnoise"] is not None:
                fsum[k] = rows[k]["fnoise"] + fsum.get(k, 0)
                fcnt[k] = rows[k]["fcount"] + fcnt.get(k, 0)
            pooled[k]["rows"] += rows[k]["rows"]
            pooled[k]["bytes"] = max(pooled[k]["bytes"], rows[k]["bytes"])
        everything[spec] = {k: {kk: (vv.tolist() if isinstance(vv, np.ndarray) else vv) for kk, vv in o.items()}
                            for k, o in rows.items()}
    print("pooled")
    print("\n".join(summary(pooled, cands)))
    if a.noise and noise_sum is not None:
        # the pooled noise as places.PLACE_NOISE is written (a ring a variant did not describe: None)
        mean = noise_sum / np.maximum(noise_cnt, 1)
        built_scale = np.asarray(rows[next(iter(variants))]["scale"])
        print("PLACE_NOISE = {")
        for c, name in enumerate(noise_names):
            per = ["None" if not (built_scale[c, r] > 0).any() else
                   "(" + ", ".join(f"{x:.2f}" for x in mean[c, r]) + ")" for r in range(mean.shape[1])]
            print(f'    "{name}": (' + ", ".join(per) + "),")
        print("}")
    if a.fourier_noise and fsum:
        a.fourier_noise.write_text(json.dumps({k: np.round(fsum[k] / fcnt[k], 3).tolist() for k in fsum}))
    if a.json:
        a.json.write_text(json.dumps(everything, default=float))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    raise SystemExit(main())
