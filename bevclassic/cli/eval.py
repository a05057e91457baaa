"""``bevclassic eval DATASET --out DIR``: localize every sample, score it, write the report."""
from __future__ import annotations

import sys


def add_arguments(p):
    p.add_argument("dataset", help="dataset folder (format v1)")
    p.add_argument("--out", required=True, help="run folder (created; re-running resumes it)")
    p.add_argument("--preset", default=None,
                   help="preset name (see `bevclassic presets`) or a JSON config file; default: fast")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set frames=4 --set aligner.name=orb "
                        "--set retriever.options.coarse_rotations=72 (repeatable; values parsed as JSON)")
    p.add_argument("--workers", type=int, default=1, help="processes (one pool; default 1)")
    p.add_argument("--limit", type=int, default=None, help="only the first N samples")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def print_table(rows, file=None) -> None:
    file = file or sys.stdout
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v}", file=file)


def run(args) -> int:
    from ..config import parse_overrides
    from ..errors import ConfigError
    from ..evaluate import evaluate, run_summary
    from ..presets import resolve

    if args.workers < 1:
        print("bevclassic eval: error: --workers must be >= 1", file=sys.stderr)
        return 2
    if args.limit is not None and args.limit < 0:
        print("bevclassic eval: error: --limit must be >= 0", file=sys.stderr)
        return 2
    try:
        label, config = resolve(args.preset, parse_overrides(args.overrides))
    except ConfigError as e:
        print(f"bevclassic eval: error: {e}", file=sys.stderr)
        return 2

    bar = {}

    def on_start(todo, done):
        if done:
            print(f"resuming: {done} sample(s) already in {args.out}/predictions.jsonl", file=sys.stderr)
        if not args.quiet:
            from tqdm import tqdm

            bar["bar"] = tqdm(total=todo, unit="sample", desc="localizing", file=sys.stderr)

    def on_result(pred):
        if "bar" in bar:
            bar["bar"].update(1)

    try:
        from ..localizer import Localizer

        Localizer(config)  # a bad stage name or option is a usage error (exit 2)
    except ConfigError as e:
        print(f"bevclassic eval: error: {e}", file=sys.stderr)
        return 2
    try:
        result = evaluate(args.dataset, args.out, config, label=label, workers=args.workers,
                          limit=args.limit, plots=not args.no_plots, on_result=on_result, on_start=on_start)
    finally:
        if "bar" in bar:
            bar["bar"].close()
    print(f"preset {label}: {result.new} localized now, {result.skipped} resumed; run folder {result.out}")
    print_table(run_summary(result.metrics))
    print(f"report: {result.out / 'report.md'}")
    return 0
