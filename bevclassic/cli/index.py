"""``bevclassic index MAP_OR_DATASET``: build the retrieval index of a map ahead of time.

For a dataset, every map it uses is indexed into the cache folder that ``bevclassic
eval`` reads (``--out`` another folder; point ``BEVCLASSIC_INDEX_CACHE`` at it). For
one map (``maps/NAME.png`` with its sidecar), ``--out FILE`` names the file. The index
is keyed by the map file's bytes and the preset's retriever configuration: build it
with the same ``--preset`` / ``--set`` as the evaluation that will use it.

A cache folder is kept under ``$BEVCLASSIC_INDEX_CACHE_MAX_GB`` (least recently used index
files go after each save; this run's are kept); ``--prune`` only prunes it and lists
what is left. A ``--out FILE`` of one map is never pruned.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from . import failed, path


def add_arguments(p):
    p.add_argument("target", type=path, metavar="MAP_OR_DATASET",
                   help="a dataset folder, or a base-map PNG with its .json sidecar")
    from . import add_allow_outside

    add_allow_outside(p)
    p.add_argument("--out", type=path, help="dataset: cache folder (default: the one eval reads, "
                                 "<dataset>/.cache/index or $BEVCLASSIC_INDEX_CACHE); map: the .npz file")
    p.add_argument("--preset", type=path, default=None,
                   help="preset name, a JSON config file or an eval run folder (its config.json) whose "
                        "retriever is indexed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, as in `bevclassic eval` (e.g. --set "
                        "retriever.options.coarse_resolution=8)")
    p.add_argument("--force", action="store_true", help="rebuild even when a valid index exists")
    p.add_argument("--prune", action="store_true",
                   help="build nothing: remove the least recently used index files of the cache folder (of the "
                        "dataset, --out, or MAP_OR_DATASET itself when it is a cache folder) beyond "
                        "$BEVCLASSIC_INDEX_CACHE_MAX_GB (default 20) and list the rest")


def run(args) -> int:
    from .. import mapindex as MI
    from ..config import parse_overrides
    from ..errors import ConfigError, InputError
    from .. import registry
    from ..localizer import Localizer
    from ..presets import resolve

    if args.prune:
        # --prune builds nothing: a preset, an override or --force would be ignored without a word (and
        # --prune --preset lidar does not prune only the lidar indexes: a key does not say its preset)
        given = [flag for flag, v in (("--preset", args.preset), ("--set", args.overrides), ("--force", args.force))
                 if v]
        if given:
            return failed(args, f"--prune builds nothing, so {' / '.join(given)} would do nothing; "
                          "leave them out (it removes the least recently used index files, whatever their config)", 2)
        return _prune(args)
    try:
        _, config = resolve(args.preset, parse_overrides(args.overrides))
        retriever = Localizer(config).retriever
    except ConfigError as e:
        return failed(args, str(e), 2)
    if not MI.supports_map_index(retriever):
        # named as the config names it ('descriptors'), not by its class (DescriptorRetriever)
        name = config["retriever"]["name"]
        indexed = [n for n in registry.available("retriever")
                   if MI.supports_map_index(registry.get("retriever", n).cls)]
        return failed(args, f"retriever '{name}' is prepared per window and has no map index (eval "
                      f"builds nothing ahead for it; retrievers with one: {', '.join(indexed)})", 2)
    target = Path(args.target)
    if target.is_dir():
        from ..dataset import Dataset

        cap = MI.cache_max_bytes()  # a bad value is said before minutes of building, not after
        ds = Dataset(target, allow_outside=args.allow_outside_paths)
        folder = Path(args.out) if args.out else MI.cache_dir(ds.root)
        if folder.exists() and not folder.is_dir():  # said before building (minutes on a city map)
            return failed(args, f"--out {folder} is a file; a dataset's indexes go into a folder", 2)
        from .._io import check_out_dir

        try:  # the save said only "File exists" (a dangling link), "Not a directory" or "Read-only file system:
            # FOLDER", after the build (minutes on a city map)
            check_out_dir(folder, option="--out" if args.out else "the map index cache")
        except InputError as e:
            hint = "" if args.out else " (set BEVCLASSIC_INDEX_CACHE, or give --out, to a writable folder)"
            return failed(args, f"{e}{hint}", 2)
        keys = {m: MI.index_key(ds.path(m), ds.classes, retriever) for m in dict.fromkeys(s.map for s in ds)}
        jobs = [(m, MI.cache_file(folder, m, key), key) for m, key in keys.items()]
        load = lambda m: ds.load_map(m)  # noqa: E731
        png_of = ds.path
        cached = tuple(out for _, out, _ in jobs)  # this run's files: kept by the pruning
    elif target.suffix.lower() == ".png":
        if not args.out:
            return failed(args, "--out FILE is required for a single map", 2)
        if Path(args.out).is_dir() or args.out.endswith(("/", "\\")):  # Path() drops a trailing '/'
            return failed(args, f"--out {args.out} is a folder; a single map's index is a file "
                          f"(e.g. --out {Path(args.out) / (target.stem + '.npz')})", 2)
        from .._io import check_out_file

        try:  # before the build: a folder that cannot be made (a dangling symlink) failed after it
            check_out_file(args.out)
        except InputError as e:
            return failed(args, str(e), 2)
        from ..raster import CLASSES

        jobs = [(target.name, Path(args.out), MI.index_key(target, CLASSES, retriever))]
        load = lambda m: _load_map_png(target, CLASSES)  # noqa: E731
        png_of = lambda m: target  # noqa: E731
        cached = None  # a file of the user's choosing: no cache folder, nothing pruned
    else:
        return failed(args, f"{target} is neither a dataset folder nor a .png map", 2)
    for name, out, key in jobs:
        if not args.force and out.is_file():
            try:
                # "up to date" is said of bytes read whole (an eval reads only the pages its searches touch);
                # a cache file: touched, pruned last
                MI.read_index(out, retriever, key, cached=cached is not None, verify=True)
                print(f"{name}: up to date  {out}")
                continue
            except InputError as e:
                if not MI.is_index_file(out):  # the map itself, someone's file: never overwritten
                    return failed(args, f"{out} exists and is not a map index: not overwritten "
                                  f"(pick another --out)", 1)
                print(f"{name}: rebuilding ({e})", file=sys.stderr)
        t0 = time.perf_counter()
        # a cache file under the lock an eval's MapIndexStore takes: it waits and loads this file, and
        # pruning in another process leaves a file alone while it is built and saved
        index, how = MI.build_and_save(out, retriever, key, lambda: load(name), cached=cached is not None,
                                       force=args.force, about=MI.index_about(png_of(name), retriever),
                                       verify=True)
        if how == "loaded":  # an eval (or another index run) built it while this one waited
            print(f"{name}: built meanwhile by another process  {out}")
            continue
        if cached is not None:
            for gone in MI.prune_cache(folder, keep=cached, max_bytes=cap):
                print(f"pruned {gone.name} (cache above {cap / 1e9:g} GB)", file=sys.stderr)
        print(f"{name}: built in {time.perf_counter() - t0:.1f} s, {index.nbytes / 1e6:.0f} MB  {out}")
    return 0


def _prune(args) -> int:
    """``--prune``: prune the cache folder to the cap, then list its index files."""
    from .. import mapindex as MI

    target = Path(args.target)
    if args.out:
        folder = Path(args.out)
    elif (target / "dataset.json").is_file():
        folder = MI.cache_dir(target)
    elif target.is_dir():
        folder = target
    else:
        return failed(args, f"--prune needs a dataset or a cache folder, got {target}", 2)
    if args.out and not folder.is_dir():  # a typo listed "0 index file(s)" as if the cache were empty
        what = "is a file" if folder.exists() else "does not exist"
        return failed(args, f"--prune --out {folder} {what}; it names the cache folder to prune", 2)
    cap = MI.cache_max_bytes()
    for gone in MI.prune_cache(folder, max_bytes=cap):
        print(f"removed {gone.name}")
    entries = MI.cache_entries(folder)
    for path, size, mtime in reversed(entries):  # most recently used first
        print(f"{size / 1e6:10.1f} MB  {time.strftime('%Y-%m-%d %H:%M', time.localtime(mtime))}  {path.name}")
    total = sum(size for _, size, _ in entries)
    there = "" if folder.is_dir() else " (no such folder: nothing cached yet)"
    print(f"{len(entries)} index file(s), {total / 1e9:.2f} GB (cap {cap / 1e9:g} GB)  {folder}{there}")
    return 0


def _load_map_png(png: Path, classes):
    from ..dataset import read_georeference
    from ..errors import DatasetError
    from ..raster import MapRaster, decode_bitmask, read_bitmask_bits

    frame = read_georeference(png.with_suffix(".json"))  # the dataset reader's parser, its messages
    bits = read_bitmask_bits(png, len(classes))  # the size checked before the classes are decoded (a byte each)
    if bits.shape != frame.shape:
        raise DatasetError(f"raster is {bits.shape[1]} x {bits.shape[0]} px but its sidecar needs "
                           f"{frame.shape[1]} x {frame.shape[0]}", file=png)
    return MapRaster(decode_bitmask(bits, len(classes)), tuple(classes), frame)
