"""``bevclassic demo --out runs/demo``: the whole job on an embedded synthetic town, no download.

Generates a small synthetic town dataset (noisy perception), evaluates it with the
default preset, prints a results table and writes pictures (plots + one
field-debugging bundle). About a minute or two on 2 cores.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

from . import add_verbosity, failed, non_negative_int, path, positive_int


def add_arguments(p):
    p.add_argument("--out", type=path, default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--samples", type=positive_int, default=40, help="synthetic samples (default 40)")
    p.add_argument("--level", default="noisy", choices=("clean", "noisy", "hard"),
                   help="perception corruption of the queries (default noisy)")
    p.add_argument("--seed", type=non_negative_int, default=7, help="town and sample seed (default 7)")
    p.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1),
                   help="eval processes (default: 2, or 1 on a one-CPU machine)")
    p.add_argument("--preset", type=path, default=None,
                   help="preset name (see `bevclassic presets`), a JSON config file or an eval run folder; "
                        "default: fast")
    p.add_argument("--fresh", action="store_true",
                   help="delete the demo's data/, eval/ and localize/ in OUT first (default: reuse the synthetic "
                        "dataset it generated before; the evaluation always runs again)")
    add_verbosity(p, quiet="no progress bars, only the results",
                  verbose="also one line per sample as it finishes (stderr)")


#: what the demo writes inside --out (and all that --fresh deletes)
_DEMO_PARTS = ("data", "eval", "localize")


def _same_synth(data: Path, *, seed: int, samples: int, level: str) -> bool:
    """True if ``data`` already holds the synthetic dataset these arguments would write."""
    import json

    try:
        rec = json.loads((data / "synth.json").read_text(encoding="utf-8"))
        lv = rec.get("level")
        name = lv.get("name") if isinstance(lv, dict) else lv
        return (rec.get("seed") == seed and rec.get("samples") == samples and name == level
                and (data / "samples.jsonl").is_file())
    except (OSError, ValueError, AttributeError):
        return False


def run(args) -> int:
    from .._io import check_out_dir, is_lock_name, listing

    if args.samples < 1 or args.workers < 1:
        return failed(args, "--samples and --workers must be >= 1", 2)
    from ..errors import ConfigError
    from ..localizer import Localizer
    from ..presets import resolve

    try:  # before any work: a misspelt preset failed after the town was built (or --fresh had deleted it)
        label, config = resolve(args.preset)
        localizer = Localizer(config)  # its stages, built once: the evaluation's config and the bundle's localizer
    except ConfigError as e:
        return failed(args, str(e), 2)
    out = check_out_dir(args.out)
    mine = [out / n for n in _DEMO_PARTS]
    strangers = sorted(p.name for p in out.iterdir() if p not in mine and not is_lock_name(p.name)) \
        if out.is_dir() else []
    if strangers:  # the demo deletes and rewrites its parts: never inside someone else's folder
        return failed(args, f"{out} holds files the demo did not write ({listing(strangers)}); "
                      f"pick an empty or new --out", 2)
    # its own parts only: a data/ without synth.json, an eval/ that is no run folder, a localize/
    # without bundle.json are someone's (a project's dataset), never deleted nor written into
    from .._io import check_own_folder
    from ..errors import InputError
    from ..evaluation import check_run_folder

    try:
        check_own_folder(out / "data", "synth.json", "synthetic dataset the demo wrote")
        check_run_folder(out / "eval")
        check_own_folder(out / "localize", "bundle.json", "localize bundle the demo wrote")
    except InputError as e:
        return failed(args, f"{e} (or another --out)", 2)

    from .._io import DEMO_LOCK, FolderLock

    out.mkdir(parents=True, exist_ok=True)
    # one demo per --out: a second one deleted the first's eval/ (its run.lock with it) and data/ under it,
    # and the first failed with "eval/predictions.jsonl: file not found"
    with FolderLock(out, name=DEMO_LOCK):
        return _run(args, out, mine, label, config, localizer)


def _run(args, out: Path, mine: list[Path], label: str, config: dict, localizer) -> int:
    from ..dataset import Dataset
    from ..debug import write_bundle
    from ..evaluation import evaluate, run_summary
    from .eval import print_table

    if args.fresh:
        for p in mine:
            if p.is_dir():
                shutil.rmtree(p)
    data = out / "data"
    t0 = time.perf_counter()
    if not _same_synth(data, seed=args.seed, samples=args.samples, level=args.level):
        from ..synth import write_dataset

        if data.exists():
            shutil.rmtree(data)
        print(f"generating a synthetic town: {args.samples} samples, level {args.level} -> {data}")
        write_dataset(data, seed=args.seed, samples=args.samples, level=args.level)
    if (out / "eval").exists():  # the demo re-runs from scratch (a minute); only the data is cached
        shutil.rmtree(out / "eval")
    print(f"evaluating with preset '{label}' ({args.workers} worker(s)) -> {out / 'eval'}")
    from tqdm import tqdm

    bar = {}

    def on_result(pred):
        bar["b"].update(1)
        if args.verbose:
            what = "ok" if pred.ok else f"not localized: {pred.extra.get('reason', '?')}"
            print(f"{pred.id}: {what} ({pred.time_s:.2f} s)", file=sys.stderr)

    def remark(text: str) -> None:  # above the progress bar: printed, it ran on after "1/2 [00:01<00:01, ...]"
        tqdm.write(f"bevclassic demo: {text}", file=sys.stderr)

    try:
        run_ = evaluate(data, out / "eval", localizer, label=label, workers=args.workers,
                        on_start=lambda todo, done: bar.setdefault(
                            "b", tqdm(total=todo, unit="sample", desc="localizing", file=sys.stderr,
                                      disable=args.quiet or args.verbose)),
                        on_result=on_result, on_note=remark)
    finally:
        if "b" in bar:
            bar["b"].close()
    ds = Dataset(data)
    first = ds.samples[0].id
    bundle = write_bundle(ds, first, localizer, out / "localize",
                          config_record={"preset": label, "localizer": config})
    print()
    print(f"results ({time.perf_counter() - t0:.0f} s):")
    print_table(run_summary(run_.metrics))
    print()
    print(f"report:    {out / 'eval' / 'report.md'}")
    print(f"plots:     {', '.join(str(p) for p in run_.files if p.suffix == '.png')}")
    print(f"debugging: {out / 'localize' / bundle['files']['composite']} (sample {first})")
    return 0
