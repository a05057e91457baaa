"""``bevclassic eval DATASET --out DIR``: localize every sample, score it, write the report."""
from __future__ import annotations

import sys

from . import add_verbosity, path, print_json


def add_arguments(p):
    p.add_argument("dataset", type=path, help="dataset folder (format v1)")
    p.add_argument("--out", type=path, required=True, help="run folder (created; re-running resumes it)")
    p.add_argument("--preset", type=path, default=None,
                   help="preset name (see `bevclassic presets`), a JSON config file, or a run folder "
                        "(RUN_FOLDER: the config.json of that run, to reproduce it); default: fast")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set frames=4 --set aligner.name=orb "
                        "--set retriever.options.coarse_rotations=72 (repeatable; values parsed as JSON)")
    p.add_argument("--workers", type=int, default=1, help="processes (one pool; default 1)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the samples on an existing Dask cluster, e.g. tcp://head:8786 (needs the "
                        "dist extra; --workers is then ignored)")
    p.add_argument("--limit", type=int, default=None, help="only the first N samples")
    from . import add_allow_outside

    add_allow_outside(p)
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--json", action="store_true",
                   help="print the results as one JSON object on stdout (nothing else goes to stdout): the "
                        "table as printed under results, metrics.json's numbers under metrics, the remarks "
                        "under notes; on a failure {\"error\": ..., \"exit_code\": ...}")
    add_verbosity(p, quiet="no progress bar, only the results and remarks that matter (a stale lock taken "
                        "over, errors re-tried)",
                  verbose="also one line per sample as it finishes (stderr)")


def print_table(rows, file=None) -> None:
    file = file or sys.stdout
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v}", file=file)


def segmenter_line(name: str, used: dict[str, int]) -> str:
    """``segmenter auto: query for 40 samples, lidar for 2`` / ``segmenter fusion: 12 samples``."""
    if list(used) == [name]:
        return f"segmenter {name}: {used[name]} samples"
    parts = [f"{k} for {n}" + (" samples" if i == 0 else "") for i, (k, n) in
             enumerate(sorted(used.items(), key=lambda kv: -kv[1]))]
    return f"segmenter {name}: {', '.join(parts) or 'no samples'}"


class _DaskLostSchedulerLine:
    """A logging filter that drops distributed's "Failed to reconnect to scheduler" record."""

    def filter(self, record) -> bool:
        return not str(record.msg).startswith("Failed to reconnect to scheduler")


def run(args) -> int:
    from . import failed
    from .._io import check_out_dir
    from ..config import parse_overrides
    from ..errors import ConfigError, InputError
    from ..evaluation import evaluate, run_summary
    from ..presets import resolve

    check_out_dir(args.out)
    if args.workers < 1:
        return failed(args, "--workers must be >= 1", 2)
    if args.limit is not None and args.limit < 1:  # 0 wrote a report of dashes and said nothing
        return failed(args, "--limit must be >= 1 (leave it out for every sample)", 2)
    try:
        if args.scheduler is not None:
            from ..dist import check_scheduler_address

            check_scheduler_address(args.scheduler)
        label, config = resolve(args.preset, parse_overrides(args.overrides))
    except ConfigError as e:
        return failed(args, str(e), 2)

    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr)

    bar = {}

    def remark(text: str) -> None:  # worth seeing even with --quiet
        if "bar" in bar:  # above the progress bar: printed on its line, it ran on after "4/4 [00:04<00:00, ...]"
            bar["bar"].write(f"bevclassic eval: {text}", file=sys.stderr)
        else:
            print(f"bevclassic eval: {text}", file=sys.stderr)

    def on_start(todo, done):
        if done:
            say(f"resuming: {done} sample(s) already in {args.out}/predictions.jsonl")
        if not args.quiet and not args.verbose:
            from tqdm import tqdm

            bar["bar"] = tqdm(total=todo, unit="sample", desc="localizing", file=sys.stderr)

    def on_result(pred):
        if "bar" in bar:
            bar["bar"].update(1)
        if args.verbose:
            what = "ok" if pred.ok else f"not localized: {pred.extra.get('reason', '?')}"
            print(f"{pred.id}: {what} ({pred.time_s:.2f} s)", file=sys.stderr)

    try:
        from ..localizer import Localizer

        Localizer(config)  # a bad stage name or option is a usage error (exit 2)
    except ConfigError as e:
        return failed(args, str(e), 2)
    try:  # a bad limit in the environment is a usage error (exit 2), said before any work
        from ..evaluation import check_limits

        check_limits()
    except InputError as e:
        return failed(args, str(e), 2)
    notes_before = []
    if args.scheduler is not None and args.workers != 1:
        # the cluster's workers run the tasks; a --workers 8 that did nothing was said nowhere
        notes_before.append(f"--workers {args.workers} is ignored with --scheduler: the cluster's workers "
                            "run the samples")
        remark(notes_before[-1])
    import logging

    # distributed logs "Failed to reconnect to scheduler after 30.00 seconds, closing client" as an ERROR when it
    # loses the scheduler: a line of another format before this command's own error, which says that and what
    # was kept; the client's other log lines are left as the user's logging set-up has them
    quiet = _DaskLostSchedulerLine()
    client_log = logging.getLogger("distributed.client")
    if args.scheduler is not None:
        client_log.addFilter(quiet)
    try:
        result = evaluate(args.dataset, args.out, config, label=label, workers=args.workers,
                          limit=args.limit, plots=not args.no_plots, on_result=on_result, on_start=on_start,
                          on_note=remark, scheduler=args.scheduler,
                          allow_outside_paths=args.allow_outside_paths)
    finally:
        client_log.removeFilter(quiet)
        if "bar" in bar:
            bar["bar"].close()
    seg = segmenter_line(config["segmenter"]["name"], result.segmenters)
    head = (f"preset {label}: {result.new} localized now, {result.skipped} resumed, {result.retried} "
            f"retried; run folder {result.out}")
    rows = run_summary(result.metrics)
    if args.json:
        print_json({"preset": label, "run_folder": str(result.out), "new": result.new,
                    "resumed": result.skipped, "retried": result.retried,
                    "segmenters": result.segmenters, "report": str(result.out / "report.md"),
                    "results": dict(rows),
                    # the remarks stderr shows (every sample an error, lines taken from the folder ...): a
                    # script reading stdout alone saw a run of 0 % and no word why
                    "notes": notes_before + list(result.notes),
                    # the numbers themselves (results holds them as the table prints them)
                    "metrics": result.metrics}, indent=2)
        say(head)
        say(seg)
        return _status(result)
    print(head)
    print(seg)
    print_table(rows)
    print(f"report: {result.out / 'report.md'}")
    return _status(result)


def _status(result) -> int:
    """1 when every sample ended in an error (a broken option, file or install: a script must not
    read the run as a finished one), else 0; the samples that errored are said above either way."""
    return 1 if result.samples and result.errors == result.samples else 0
