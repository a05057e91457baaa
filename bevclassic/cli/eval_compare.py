"""``bevclassic eval-compare RUN1 RUN2 ...``: one table over several eval runs."""
from __future__ import annotations

import sys
from pathlib import Path

from . import failed, path

#: how every table file eval-compare writes starts
_HEAD = b"Split: "


def add_arguments(p):
    p.add_argument("runs", type=path, nargs="+", help="eval run folders (each with metrics.json and config.json)")
    p.add_argument("--split", default="overall", choices=("overall", "day", "night", "rain"),
                   help="the split whose numbers the table shows (default overall)")
    p.add_argument("--out", type=path, default=None, help="write the table to this markdown file too")
    p.add_argument("--names", default=None, help="comma-separated row names (default: folder names)")


def run(args) -> int:
    from ..report import compare_notes, compare_table, index_build_ms, load_run, overall_cpu_only

    if args.out:  # before any work; only a table of ours is replaced (it overwrote any file:
        # a run's predictions.jsonl, a dataset's samples.jsonl)
        from .._io import check_out_file, check_own_file
        from ..errors import InputError

        def ours(path: Path) -> bool:
            with open(path, "rb") as f:
                return f.read(len(_HEAD)) == _HEAD

        try:
            check_own_file(check_out_file(args.out), ours, "a table eval-compare wrote (those start with 'Split: ')")
        except InputError as e:
            return failed(args, str(e), 1)
    from .._io import first_spellings

    # one folder under two spellings (r and r/, ./r, its absolute path, a link to it) was two rows of one
    # run: told apart only by name, the names differed
    first = first_spellings(args.runs)
    twice = sorted({r for r, f in zip(args.runs, first) if first.count(f) > 1})
    if twice:
        return failed(args, f"a run folder is given twice ({', '.join(twice)})", 2)
    if args.names:
        names = [n.strip() for n in args.names.split(",")]  # "a, b" is two names; "a, " a blank row name
        if len(names) != len(args.runs):
            return failed(args, f"{len(names)} names for {len(args.runs)} runs", 2)
        if len(set(names)) < len(names) or not all(names):
            return failed(args, f"--names must name each run once, got {args.names!r}", 2)
    else:  # the folder's name ("." is the one it stands for); distinct folders (above) have distinct paths
        names = [Path(r).name or Path(r).resolve().name or str(r) for r in args.runs]
        if len(set(names)) < len(names):  # runs/a/fast, runs/b/fast: rows told apart by path
            names = [str(r) for r in args.runs]
    rows = []
    for name, folder in zip(names, args.runs):
        metrics, record = load_run(folder)
        rows.append((name, metrics, record))
    table = compare_table(rows, split=args.split)
    notes = compare_notes(rows)
    # a run folder of a version that timed the whole run only: beside a split's numbers (even of 0 samples), its
    # CPU column was read as the split's own
    whole = [name for name, m, _ in rows if overall_cpu_only(m, args.split)]
    if whole:
        notes.append(f"CPU ms/query of {', '.join(whole)} is the run's overall mean, not the {args.split} split's "
                     f"(its metrics.json times the whole run only; eval it again to time each split)")
    built = [(name, index_build_ms(m)) for name, m, _ in rows]
    if any(ms is not None for _, ms in built) and any(ms is None for _, ms in built):
        # the same configuration read 397 against 161 ms a query: the first run of a dataset built its map's index
        # (2.9 s in its first query's CPU), the next read it from the cache
        parts = ", ".join(f"{name} ({ms:.0f} ms a query of wall time)" for name, ms in built if ms is not None)
        notes.append(f"the CPU ms/query of {parts} includes building or loading map indexes (once per map), "
                     f"the other runs' does not (their indexes cost next to nothing to read): that column is not like "
                     f"for like (an eval into a new --out reads the index now cached)")
    empty = [name for name, m, _ in rows if not m["splits"][args.split]["n"]]
    if empty and args.split != "overall":  # a row of dashes read as a broken run, or as a split the run failed
        notes.append(f"the {args.split} split of {', '.join(empty)} holds no sample (the samples' context): "
                     f"{'its row is' if len(empty) == 1 else 'their rows are'} dashes")
    for text in notes:
        print(f"bevclassic eval-compare: note: {text}", file=sys.stderr)
    if args.out:
        from .._io import atomic_write_text

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(args.out), f"Split: {args.split}\n\n" + "".join(f"Note: {t}\n\n" for t in notes)
                          + table)
    print(table, end="")
    return 0
