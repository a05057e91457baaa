"""``bevclassic validate DATASET``: check a dataset against format v1."""
from __future__ import annotations

import sys

from . import path, print_json


def add_arguments(p):
    p.epilog = ("The format (dataset.json, samples.jsonl, maps, predictions, metrics and bevclassic's "
                "extensions) is described in docs/dataset-format.md of the bevclassic repository.")
    p.add_argument("dataset", type=path, help="dataset folder (with dataset.json and samples.jsonl)")
    p.add_argument("--shallow", action="store_true", help="do not open rasters and sensor files")
    p.add_argument("--json", action="store_true",
                   help="print the report as JSON on stdout: valid, errors, warnings and the summary "
                        "(also when the dataset is invalid; the exit code is 1 then)")
    p.add_argument("--preset", type=path, default=None,
                   help="check the dataset against this localizer config (a preset name, JSON file or eval "
                        "run folder): its stages' options, the query sizes its retriever needs, the sensors its "
                        "segmenter needs (default: fast)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override as for eval, e.g. --set retriever.name=correlation")
    from . import add_allow_outside

    add_allow_outside(p)
    p.add_argument("--max-errors", type=int, default=50, metavar="N",
                   help="print at most N errors, then their count (default 50; 0: all)")


def _capped(items: list, cap: int) -> tuple[list, str]:
    """The first ``cap`` of ``items`` (all when ``cap`` <= 0) and what says how many more there are."""
    shown = items if cap <= 0 else items[:cap]
    more = f" ({len(items) - len(shown)} more not shown; --max-errors 0 shows all)" if len(shown) < len(items) else ""
    return shown, more


def run(args) -> int:
    from ..config import parse_overrides
    from ..dataset import validate_dataset
    from ..errors import ConfigError
    from ..localizer import Localizer
    from ..presets import resolve
    from ..registry import query_resolutions, reads_query_raster

    try:
        _, config = resolve(args.preset, parse_overrides(args.overrides))
        resolutions = query_resolutions(config)
        # every stage's name and options, as eval checks them: an aligner option out of range was
        # "valid" here and refused by eval with the same --set
        localizer = Localizer(config)
    except ConfigError as e:
        from . import failed

        return failed(args, str(e), 2)  # with --json, the report's own shape
    ds, errors, summary = validate_dataset(args.dataset, deep=not args.shallow,
                                           allow_outside=args.allow_outside_paths,
                                           query_resolutions_m=resolutions, reads_query=reads_query_raster(config))
    if ds is not None:  # eval's own check: `validate --preset lidar` said valid where eval refused every sample
        from ..errors import DatasetError
        from ..evaluation import _preflight, reads_own_classes

        try:
            _preflight(ds, ds.samples, config, outcome="eval with this config would localize nothing",
                       retriever=localizer.retriever)
        except DatasetError as e:
            errors.append(str(e))
        if reads_own_classes(localizer.retriever):  # eval gives the unread-classes note by the same rule
            from ..dataset import unread_classes_problem

            unread = unread_classes_problem(ds.classes)
            told = str(DatasetError(unread, file=ds.root / "dataset.json", key="classes")) if unread else None
            summary["warnings"] = [w for w in summary.get("warnings", []) if w != told]
    if args.json:  # one machine-readable report, valid or not (every error: the list is in memory anyway)
        report = {"valid": not errors, "errors": errors, "warnings": summary.get("warnings", [])}
        report.update((k, v) for k, v in summary.items() if k not in report)
        print_json(report, indent=2)
    warnings = summary.get("warnings", [])
    shown, more = _capped(warnings, args.max_errors)
    for w in shown:
        print(f"warning: {w}", file=sys.stderr)
    if more:
        print(f"{len(warnings)} warning(s){more}", file=sys.stderr)
    if errors:
        shown, more = _capped(errors, args.max_errors)
        for e in shown:
            print(e, file=sys.stderr)
        print(f"{len(errors)} error(s) in {args.dataset}{more}", file=sys.stderr)
        return 1
    if args.json:
        return 0
    opt = summary["optional_fields"]
    n = summary["samples"]
    noted = f", {len(warnings)} warning(s) above" if warnings else ""
    print(f"dataset   {summary['root']}  (format v1, valid{noted})")
    print(f"samples   {n}")
    print(f"maps      {summary['maps']}")
    print(f"classes   {', '.join(summary['classes'])}")
    if summary["cell_m"] is not None:
        print(f"grid      cells of {summary['cell_m']:g} m (cell_m: as many rows and columns as each window "
              "holds, or the whole map a sample without a window searches)")
    else:
        print(f"grid      {summary['grid_cells']} x {summary['grid_cells']} cells")
    print("optional  " + ", ".join(f"{k} {v}/{n}" for k, v in opt.items()))
    print(f"context   night {summary['contexts']['night']}/{n}, rain {summary['contexts']['rain']}/{n}")
    return 0
