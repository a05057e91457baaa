"""Whole-map place-search settings against each other on tuning towns, query by query.

Each town (``write_dataset`` noisy, its seed and side) is searched as a whole by every variant
(retriever options on top of ``fast``; a ``"localizer"`` key holds localizer options), the variants taking turns query by query in one
process so that the machine's load hits them alike; ``window`` variants search the sample's
500 m window instead (the time the whole-map search is compared with). Prints, per town and
pooled: R@1m count, median and mean CPU ms (retrieve + align + integrity, ``time.process_time``),
each over the window variant's, how many queries took the place search's second pass, and the
queries won / lost against the first whole-map variant. Every variant localizes the town's first
query once, untimed, before the timed loop: one-time work of a map (an index's caches built
lazily by older code) is not charged to one query of the 40 (``bench_city.py`` reports the index's
build time, these caches included).

``--report DATASET:QUERIES`` adds existing whole-town datasets of any seed (held out): for
reporting settings already chosen, never for choosing them. With ``--base REV`` a variant
written ``base:NAME=JSON`` runs the code of git revision ``REV`` (its ``bevclassic`` exported as
a package ``bevbase``) in the same process, so that a code change is timed against the code
before it query by query, as a settings change is.

Reproduce ``city_scale_notes.md`` "Session 8, lead" (run 2; tuning seeds < 100 only)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python eval/city_variants.py --work /tmp/v8 \\
        --towns 20:5000:40 21:3000:40 22:2000:40 --variants \\
        'window={"place_search_min_km2": -1}' 'kept={"place_rescore_pairs": 150, "place_search_m": 4, "place_refine_search_m": 2}' \\
        's7={}' 'r300s4f2={"place_search_m": 4, "place_refine_search_m": 2}'
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def _variant(text: str) -> tuple[str, dict]:
    name, _, opts = text.partition("=")
    try:
        return name, json.loads(opts or "{}")
    except json.JSONDecodeError as e:
        raise SystemExit(f"--variants {text!r}: the options after '=' must be a JSON object ({e.msg})") from None


def base_package(rev: str) -> str:
    """Export git revision ``rev``'s ``bevclassic`` as package ``bevbase`` into a temporary folder
    on ``sys.path``; its own absolute module names (the registry's, the localizer's) are renamed."""
    import atexit
    import io
    import shutil
    import subprocess
    import tarfile
    import tempfile

    root = Path(__file__).resolve().parents[1]
    tar = subprocess.run(["git", "-C", str(root), "archive", rev, "bevclassic"], check=True,
                         capture_output=True).stdout
    out = Path(tempfile.mkdtemp(prefix="bevbase-"))
    atexit.register(shutil.rmtree, out, True)
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(out, filter="data")
    pkg = out / "bevbase"
    (out / "bevclassic").rename(pkg)
    for f in pkg.rglob("*.py"):
        text = f.read_text()
        if '"bevclassic.' in text:
            f.write_text(text.replace('"bevclassic.', '"bevbase.'))
    sys.path.insert(0, str(out))
    return "bevbase"


def run_town(path: Path, n: int, variants: dict[str, dict],
             package: dict[str, str] | None = None) -> dict[str, list[dict]]:
    """Rows (id, cpu s, error m) of every variant on the first ``n`` samples of one dataset;
    ``package``: the package each variant's code comes from (default ``bevclassic``)."""
    import importlib

    from _common import setup_process

    setup_process()
    from bench_city import whole_map_grid

    package = {name: (package or {}).get(name, "bevclassic") for name in variants}
    mods = {p: {m: importlib.import_module(f"{p}.{m}") for m in ("dataset", "localizer", "presets")}
            for p in sorted(set(package.values()))}
    data = {}
    for p, m in mods.items():
        ds = m["dataset"].Dataset(path)
        samples = list(ds)[:n]
        data[p] = (ds, samples, ds.load_map(samples[0].map))
    locs = {}
    for name, opts in variants.items():
        cfg = mods[package[name]]["presets"].preset("fast")
        opts = dict(opts)
        cfg.update(opts.pop("localizer", {}))  # a variant's localizer options (top_k ...), beside the retriever's
        # whole-map variants use the place search at any area; window variants never see one
        cfg["retriever"]["options"] = {"place_search_min_km2": 0.0, **opts}
        locs[name] = mods[package[name]]["localizer"].Localizer(cfg)
    # variants share a map index exactly when their code and the options it is built from agree
    # (PyramidRetriever.index_config: every option but the query-only ones); a window variant is
    # searched on the index of its own options too
    indexes: dict[str, object] = {}
    index_of = {}
    for name in variants:
        key = package[name] + json.dumps(locs[name].retriever.index_config(), sort_keys=True, default=str)
        if key not in indexes:
            indexes[key] = locs[name].retriever.prepare_map(data[package[name]][2])
        index_of[name] = indexes[key]
    _, samples, full = next(iter(data.values()))  # every package reads the same samples and map
    whole = whole_map_grid(full.frame.bounds)
    views: dict = {}
    rows: dict[str, list[dict]] = {k: [] for k in variants}
    names = list(variants)

    def setup(name: str, qi: int):
        """Variant ``name``'s sample ``qi``, its inputs and what it is searched in: (sample, inputs,
        history, grid, window, index view); a view is made once per grid."""
        ds, samples, full = data[package[name]]
        s = samples[qi]
        inputs, history = loaded[package[name]]
        grid, window = (ds.grid(s), None) if name.startswith("window") else (whole, full)
        window = full.crop(grid.window) if window is None else window
        if (name, grid) not in views:
            views[(name, grid)] = locs[name].retriever.view(index_of[name], grid)
        return s, inputs, history, grid, window, views[(name, grid)]

    for qi in range(len(samples)):
        loaded = {p: m["localizer"].load_inputs(data[p][0], data[p][1][qi]) for p, m in mods.items()}
        if qi == 0:
            for name in names:  # the untimed warm-up query (see the module docstring)
                _, inputs, history, grid, window, view = setup(name, 0)
                locs[name].localize(inputs, window, grid, index=view, history=history)
        for name in names[qi % len(names):] + names[:qi % len(names)]:
            s, inputs, history, grid, window, view = setup(name, qi)
            loc = locs[name]
            t = time.process_time()
            r = loc.localize(inputs, window, grid, index=view, history=history)
            dt = time.process_time() - t
            err = math.hypot(r.pose.x - s.pose.x, r.pose.y - s.pose.y) if r.ok and r.pose is not None else math.inf
            pose = (r.pose.x, r.pose.y, r.pose.yaw) if r.ok and r.pose is not None else None
            # the retrieval's own evidence (margin, best score) and whether the place search took its
            # second pass (None: not evaluated; else its margin, extra pairs, whether it refined again)
            ret = r.retrieval
            rows[name].append({"id": s.id, "s": dt, "err": err, "p_2m": float(r.p_2m), "pose": pose,
                               "margin": float(ret.margin) if ret is not None else 0.0,
                               "score": float(ret.best.score) if ret is not None and ret.best is not None else None,
                               "second": ret.debug.get("place_second_pass") if ret is not None else None})
    return rows


def _moved(a, b) -> float:
    if a is None or b is None:
        return 0.0 if a is b else math.inf
    return math.hypot(a[0] - b[0], a[1] - b[1])


def summary(rows: dict[str, list[dict]]) -> list[str]:
    names = list(rows)
    window = next((k for k in names if k.startswith("window")), None)
    base = next((k for k in names if not k.startswith("window")), names[0])
    w = np.median([x["s"] for x in rows[window]]) if window else float("nan")
    w_mean = np.mean([x["s"] for x in rows[window]]) if window else float("nan")
    out = []
    for name in names:
        r = rows[name]
        hit = [x["err"] <= 1.0 for x in r]
        ref = [x["err"] <= 1.0 for x in rows[base]]
        med = float(np.median([x["s"] for x in r]))
        mean = float(np.mean([x["s"] for x in r]))
        second = [x.get("second") for x in r]
        taken = sum(x is not None for x in second)
        again = sum(bool(x and x.get("refined")) for x in second)
        extra = f"  second pass {taken}/{len(r)} (refined again {again})" if taken else ""
        # how far each query's pose moved against the first whole-map variant: two failures have
        # not moved, a failure against a pose has moved without bound
        moved = [_moved(x["pose"], y["pose"]) for x, y in zip(r, rows[base])]
        same = sum(x["pose"] == y["pose"] for x, y in zip(r, rows[base]))
        ratio = np.median([x["s"] / y["s"] for x, y in zip(r, rows[base])])
        out.append(f"  {name:12s} R@1m {sum(hit)}/{len(r)}  median {1000 * med:.0f} ms  x window {med / w:.2f}  "
                   f"mean {1000 * mean:.0f} ms  x window {mean / w_mean:.2f}  "
                   f"vs {base}: +{sum(h and not b for h, b in zip(hit, ref))} -{sum(b and not h for h, b in zip(hit, ref))}"
                   f"  time x{ratio:.2f}  poses identical {same}, moved > 1 cm {sum(m > 0.01 for m in moved)}, "
                   f"max moved {max(moved, default=0.0):.3g} m{extra}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, help="the tuning towns' datasets (written when missing, reused)")
    ap.add_argument("--towns", nargs="+", default=[], help="SEED:SIDE_M:QUERIES, tuning seeds < 100")
    ap.add_argument("--report", nargs="+", default=[], metavar="DATASET:QUERIES",
                    help="existing whole-town datasets of any seed (held out), to report on settings "
                         "already chosen")
    ap.add_argument("--variants", nargs="+", required=True, help="NAME=JSON retriever options; NAME window*: the 500 m window")
    ap.add_argument("--json", type=Path, help="also write every row here")
    ap.add_argument("--base", metavar="REV", help="git revision whose code runs the variants written base:NAME=JSON")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import tuning_towns

    variants, package = {}, {}
    for v in a.variants:
        from_base = v.startswith("base:")
        if from_base and not a.base:
            raise SystemExit(f"--variants {v!r}: a base: variant needs --base REV")
        name, opts = _variant(v[len("base:"):] if from_base else v)
        if name in variants:  # the later one would replace the earlier without a word
            raise SystemExit(f"--variants {v!r}: the name {name!r} is given twice (a base: variant needs a name "
                             "of its own)")
        variants[name] = opts
        package[name] = "bevbase" if from_base else "bevclassic"
    if not a.towns and not a.report:
        raise SystemExit("give --towns (tuning) or --report (held-out datasets)")
    if a.towns and a.work is None:
        raise SystemExit("--towns needs --work (where the tuning towns are written)")
    if a.base:
        base_package(a.base)
    towns = [(f"seed {seed}, {side} m", f"{seed}:{side}:{n}", n, d) for seed, side, n, d in tuning_towns(a.work, a.towns)]
    for spec in a.report:
        path, _, n = spec.rpartition(":")
        if not path or not n.isdigit() or not (Path(path) / "samples.jsonl").is_file():
            raise SystemExit(f"--report {spec!r}: expected DATASET:QUERIES with DATASET a dataset folder")
        towns.append((f"{path} (held out)", spec, int(n), Path(path)))
    pooled: dict[str, list[dict]] = {k: [] for k in variants}
    everything = {}
    for label, spec, n, d in towns:
        rows = run_town(d, n, variants, package)
        everything[spec] = rows
        print(f"town {label}, {n} queries")
        print("\n".join(summary(rows)), flush=True)
        for k in variants:
            pooled[k] += rows[k]
    print("pooled")
    print("\n".join(summary(pooled)))
    if a.json:
        a.json.write_text(json.dumps(everything))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
