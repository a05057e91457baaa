"""``bevclassic dataset``: build format-v1 datasets from real data.

    bevclassic dataset nuscenes --dataroot DIR --version v1.0-trainval --split val --out DIR
    bevclassic dataset from-map MAP --format nuscenes|geojson|av2|lanelet2|osm --samples N \\
        --level clean|noisy|hard --out DIR
    bevclassic dataset av2 LOGDIR --out DIR
"""
from __future__ import annotations

import sys
import time

from . import failed, non_negative_int, path, positive_int, whole_number
from .map import MAP_FORMATS, add_driving_side, reader_options


def add_arguments(p):
    sub = p.add_subparsers(dest="dataset_command", metavar="SOURCE", required=True)

    text = "nuScenes keyframes by the paper's protocol"
    n = sub.add_parser("nuscenes", help=text, description=text)
    n.add_argument("--dataroot", type=path, required=True, help="nuScenes root (tables, samples/, maps/expansion/)")
    n.add_argument("--version", default="v1.0-trainval", help="tables version (default v1.0-trainval)")
    n.add_argument("--split", default="val", choices=("val", "train", "mini_val", "mini_train", "all"),
                   help="val, train, mini_val, mini_train or all (default val)")
    n.add_argument("--scenes", nargs="+", default=None, help="explicit scene names instead of the split")
    n.add_argument("--history", type=non_negative_int, default=None,
                   help="ground-truth query frames at the previous keyframes of the scene, per sample (default 2; "
                        "the history of the ground-truth query, so none with --no-gt-query)")
    n.add_argument("--no-gt-query", action="store_true", help="reference sensors only, no ground-truth query")
    n.add_argument("--no-cameras", action="store_true", help="do not reference the six cameras")
    n.add_argument("--map-mode", choices=("per-sample", "shared"), default="per-sample",
                   help="500 m map crop per sample (paper, default) or one map per location")
    n.add_argument("--max-samples", type=positive_int, default=None, help="stop after this many samples")

    text = "ground-truth queries on a vector map (paper's GT-segmentation protocol)"
    f = sub.add_parser("from-map", help=text, description=text)
    f.add_argument("map", type=path, help="vector map file")
    f.add_argument("--format", choices=MAP_FORMATS, default=None,
                   help="map format (default: guessed from the file)")
    add_driving_side(f)
    f.add_argument("--samples", type=positive_int, required=True, help="number of samples")
    f.add_argument("--level", choices=("clean", "noisy", "hard"), default="clean",
                   help="query corruption level (default clean)")
    f.add_argument("--frames", type=_frames, default=1,
                   help=f"frames per sample (1 = no history, at most {MAX_FRAMES}: history frames are 5 m apart)")
    f.add_argument("--map-mode", choices=("auto", "shared", "per-sample"), default="auto",
                   help="one shared map or a crop per sample (auto: shared when the map is small)")
    f.add_argument("--name", default=None, help="map/sample name prefix (default: the map file's stem)")
    f.add_argument("--cell-m", type=float, default=None, metavar="M",
                   help="search each sample's whole map in cells of M metres (no window; the map grown to whole "
                        "cells; the same poses and queries as without it); default: the paper's 500 m window of "
                        "10 x 10 cells")

    text = "an Argoverse 2 sensor log (poses, lidar sweeps, map window)"
    a = sub.add_parser("av2", help=text, description=text)
    a.add_argument("logdir", type=path, help="log folder (city_SE3_egovehicle.feather, sensors/lidar/, map/)")
    a.add_argument("--lidar", choices=("feather", "derived"), default="feather",
                   help="reference the raw feather sweeps or derived/<ts>.npz (default feather)")
    a.add_argument("--history", type=non_negative_int, default=1,
                   help="previous sweeps per sample (default 1): ground-truth query frames at their poses "
                        "(history) and the sweeps themselves (sensors.lidar_history, which the lidar and fusion "
                        "segmenters accumulate)")

    for sp in (n, f, a):
        sp.add_argument("--out", type=path, required=True, help="output dataset folder")
        sp.add_argument("--seed", type=non_negative_int, default=0, help="window/pose seed (default 0)")
        sp.add_argument("--res", type=float, default=0.5, help="metres per pixel (default 0.5)")
        sp.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
        sp.add_argument("--max-raster-mb", type=float, default=None, metavar="MB",
                        help="refuse rasters above this many MiB (default 2048, or $BEVCLASSIC_MAX_RASTER_MB)")
        if sp is not f:
            sp.add_argument("--copy-sensors", action="store_true", help="copy sensor files instead of symlinking")


#: bevclassic.builders.from_map.MAX_FRAMES, as a literal (--help imports no builder)
MAX_FRAMES = 100


def _frames(text: str) -> int:
    """argparse type of --frames: a positive integer of at most :data:`MAX_FRAMES`."""
    positive_int(text)
    return whole_number(text, f"at most {MAX_FRAMES} frames (history frames 5 m apart: {MAX_FRAMES} reach "
                        f"{5 * MAX_FRAMES} m)", lo=1, hi=MAX_FRAMES)


def _name_too_long(args) -> str | None:
    """Why the longest file from-map writes (``queries/NAME_00041_h2_valid.png``) cannot be created
    in --out, if it cannot: a 240-byte --name failed with "could not write ..." after the map was
    read and rendered (minutes for a city), leaving a partial dataset."""
    import os
    from pathlib import Path

    name = args.name if args.name is not None else Path(args.map).stem  # as build_from_map names them
    longest = (f"{name.split('/')[-1]}_{args.samples - 1:05d}" + (f"_h{args.frames - 2}" if args.frames > 1 else "")
               + "_valid.png")
    folder = Path(args.out).absolute()
    while not folder.is_dir() and folder != folder.parent:
        folder = folder.parent
    try:
        limit = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):  # not known there: the write says it
        return None
    n = len(os.fsencode(longest))
    if n <= limit:
        return None
    what = "--name" if args.name is not None else f"the map file's name ({Path(args.map).name}, used as --name)"
    return (f"{what} makes query files such as {longest[:40]}...{longest[-16:]} of {n} bytes, longer than the "
            f"{limit} bytes a file name may have in {folder}; give a shorter --name")


def run(args) -> int:
    from tqdm import tqdm

    from ..raster import set_max_raster_mb
    from ..vector.rasterize import check_resolution

    from ..errors import InputError

    try:  # arguments first, as the usage errors they are (2: the command line needs changing, not the data)
        set_max_raster_mb(args.max_raster_mb)
        check_resolution(args.res)
    except InputError as e:
        return failed(args, str(e), 2)
    from ..geometry import QUERY_M, EgoFrame

    try:  # the builders' queries (QUERY_M): checked before reading the map, not a traceback after it
        EgoFrame.square(QUERY_M, args.res)
    except ValueError:
        return failed(args, f"--res {args.res:g}: the {QUERY_M:g} m BEV query is not a whole number of "
                      f"{args.res:g} m pixels (e.g. --res 0.5, 0.25, 0.2 or 1)", 2)
    from ..dataset import DatasetWriter

    from .._io import check_out_dir

    try:  # the target folder before any source is read (a city map takes a while)
        check_out_dir(args.out)
        DatasetWriter.check_target(args.out, overwrite=args.overwrite)
    except (FileExistsError, InputError) as e:
        return failed(args, str(e), 1)
    if args.dataset_command == "nuscenes":
        if args.history is not None and args.history > 0 and args.no_gt_query:  # it wrote no history, silently
            return failed(args, f"--history {args.history}: history frames are ground-truth queries, and "
                          "--no-gt-query writes none", 2)
        args.history = 2 if args.history is None else args.history
    t0 = time.time()
    with tqdm(unit="sample", file=sys.stderr, disable=not sys.stderr.isatty()) as bar:
        if args.dataset_command == "nuscenes":
            from ..builders import build_nuscenes

            s = build_nuscenes(args.dataroot, args.out, version=args.version, split=args.split, seed=args.seed,
                               resolution=args.res, history=args.history, gt_query=not args.no_gt_query,
                               cameras=not args.no_cameras, copy_sensors=args.copy_sensors,
                               map_mode=args.map_mode, scenes=args.scenes, max_samples=args.max_samples,
                               overwrite=args.overwrite, progress=bar.update)
        elif args.dataset_command == "from-map":
            from ..builders import build_from_map
            from ..vector import read_vector_map

            from ..builders.from_map import check_cell_m

            try:  # before the map is read and rendered
                check_cell_m(args.cell_m, args.res, args.map_mode, key="--cell-m")
            except InputError as e:
                return failed(args, str(e), 2)
            if args.name is not None:
                from ..dataset import inner_file_name

                try:
                    inner_file_name(args.name, "--name")
                except ValueError as e:
                    return failed(args, str(e), 2)
            too_long = _name_too_long(args)
            if too_long:
                return failed(args, too_long, 2)
            try:
                options = reader_options(args)
            except InputError as e:
                return failed(args, str(e), 2)
            vmap = read_vector_map(args.map, args.format, **options)
            if vmap.repairs:
                print(f"{len(vmap.repairs)} geometry repair(s) in {args.map} (see from_map.json)", file=sys.stderr)
            bar.total = args.samples
            s = build_from_map(vmap, args.out, samples=args.samples, level=args.level, seed=args.seed,
                               resolution=args.res, frames=args.frames, map_mode=args.map_mode,
                               name=args.name, cell_m=args.cell_m, overwrite=args.overwrite,
                               progress=bar.update)
        else:
            from ..builders import build_av2

            s = build_av2(args.logdir, args.out, seed=args.seed, resolution=args.res, history=args.history,
                          lidar=args.lidar, copy_sensors=args.copy_sensors, overwrite=args.overwrite,
                          progress=bar.update)
    print(f"wrote {s.samples} samples, {s.maps} map file(s) ({s.map_mode}) to {s.root} "
          f"in {time.time() - t0:.1f} s")
    return 0
