"""``bevclassic validate DATASET``: check a dataset against format v1."""
from __future__ import annotations

import json
import sys


def add_arguments(p):
    p.add_argument("dataset", help="dataset folder (with dataset.json and samples.jsonl)")
    p.add_argument("--shallow", action="store_true", help="do not open rasters and sensor files")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args) -> int:
    from ..dataset import validate_dataset

    _, errors, summary = validate_dataset(args.dataset, deep=not args.shallow)
    if errors:
        for e in errors:
            print(e, file=sys.stderr)
        print(f"{len(errors)} error(s) in {args.dataset}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    opt = summary["optional_fields"]
    n = summary["samples"]
    print(f"dataset   {summary['root']}  (format v1, valid)")
    print(f"samples   {n}")
    print(f"maps      {summary['maps']}")
    print(f"classes   {', '.join(summary['classes'])}")
    print(f"grid      {summary['grid_cells']} x {summary['grid_cells']} cells")
    print("optional  " + ", ".join(f"{k} {v}/{n}" for k, v in opt.items()))
    print(f"context   night {summary['contexts']['night']}/{n}, rain {summary['contexts']['rain']}/{n}")
    return 0
