"""Pooled integrity metrics (within 2 m, ECE, coverage / precision at p_2m >= 0.5 / 0.9 / 0.99, sure-and-wrong)
of several eval run folders, each scored against its dataset. Prints one row per group of runs::

    PYTHONPATH=. .venv/bin/python eval/pool_integrity.py --group NAME RUN=DATASET [RUN=DATASET ...] [--group ...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def pooled(pairs: list[tuple[Path, Path]]) -> dict:
    from bevclassic.dataset import Dataset
    from bevclassic.metrics import integrity, score_sample
    from bevclassic.predictions import read_predictions

    scores = []
    for run, data in pairs:
        ds = Dataset(data)
        preds = read_predictions(run / "predictions.jsonl")
        scores += [score_sample(s, ds.grid(s), preds.get(s.id)) for s in ds.samples]
    m = integrity(scores)
    at = m["at"]
    return {"n": len(scores), "within_2m": sum(s.pose_error_m <= 2.0 for s in scores) / len(scores), "ece": m["ece"],
            **{f"{k}@{t}": at[t][k] for t in ("0.5", "0.9", "0.99") for k in ("coverage", "precision")},
            "sure_and_wrong": m["sure_and_wrong"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--group", nargs="+", action="append", required=True, metavar="NAME RUN=DATASET",
                    help="a name, then run folders each with its dataset")
    args = ap.parse_args(argv)
    print("| group | n | within 2 m % | ECE | cov@0.9 % | prec@0.9 % | sure-and-wrong |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, *items in args.group:
        pairs = [tuple(Path(p) for p in item.split("=", 1)) for item in items]
        r = pooled(pairs)
        prec = r["precision@0.9"]
        print(f"| {name} | {r['n']} | {100 * r['within_2m']:.1f} | {r['ece']:.3f} | {100 * r['coverage@0.9']:.1f} | "
              f"{'-' if prec is None else f'{100 * prec:.1f}'} | {r['sure_and_wrong']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
