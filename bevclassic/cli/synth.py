"""``bevclassic synth``: write a synthetic-town dataset in format v1."""
from __future__ import annotations

import argparse
import math
import sys
import time

from . import add_verbosity, failed, path, positive_int, whole_number


def _seed(text: str) -> int:
    from ..synth.dataset import MAX_SEED

    return whole_number(text, f"a seed in 0..{MAX_SEED} (2**64 - 1)", lo=0, hi=MAX_SEED)


def _sensors(text: str) -> tuple[str, ...]:
    from ..synth.dataset import SENSORS

    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in SENSORS]
    if not names:  # "," or "": no sensor at all, which simulated none without a word
        raise argparse.ArgumentTypeError(f"expected one or more of {', '.join(SENSORS)} (comma-separated), "
                                         f"got {text!r}")
    if bad:
        raise argparse.ArgumentTypeError(f"unknown sensor(s) {', '.join(bad)}; choose from {', '.join(SENSORS)}")
    return names


def _level(text: str):
    """A built-in level name, or a JSON file overriding fields of one ("base")."""
    from pathlib import Path

    from ..errors import ConfigError
    from ..synth.corrupt import LEVELS, CorruptionLevel

    if text in LEVELS:
        return text
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is neither a level ({', '.join(LEVELS)}) nor a JSON file")
    try:  # argparse says only "invalid _level value" of a ValueError: the reason, as for a preset file
        return CorruptionLevel.from_file(text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_arguments(p):
    p.add_argument("--out", type=path, required=True, help="dataset folder to write")
    p.add_argument("--seed", type=_seed, default=0, help="town and sample seed, 0 .. 2**64 - 1 (default 0)")
    p.add_argument("--samples", type=positive_int, default=100, help="number of samples (default 100)")
    p.add_argument("--level", type=_level, default="noisy", metavar="LEVEL",
                   help="perception corruption of the queries: clean, noisy (default), hard, or a JSON "
                        'file of CorruptionLevel fields, e.g. {"base": "noisy", "marking_drop": 0.5}')
    p.add_argument("--frames", type=positive_int, default=1,
                   help="frames per sample; K > 1 adds K-1 history frames 5 m apart, and with --sensors lidar one "
                        "sweep at each (sensors.lidar_history) (default 1)")
    p.add_argument("--style", choices=("organic", "grid"), default="organic",
                   help="irregular town or regular Manhattan grid (default organic)")
    p.add_argument("--town-size", type=float, default=1000.0, metavar="M",
                   help="edge length of the square town, metres (default 1000)")
    p.add_argument("--window", type=float, default=500.0, metavar="M",
                   help="search-window edge, metres (default 500, the paper's)")
    p.add_argument("--sensors", type=_sensors, default=(), metavar="LIST",
                   help="also simulate raw sensors: lidar, camera or lidar,camera")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    p.add_argument("--no-picture", action="store_true", help="do not write DIR/town.png")
    add_verbosity(p, verbose="also the town's roads and the time of each step (stderr)")


def run(args) -> int:
    from pathlib import Path

    import numpy as np
    from tqdm import tqdm

    from .._io import check_out_dir
    from ..synth import make_town, write_dataset
    from ..viz import colorize, save_rgb

    out = check_out_dir(args.out)
    from ..dataset import DatasetWriter

    try:  # before the town is built
        DatasetWriter.check_target(out, overwrite=args.overwrite)
    except FileExistsError as e:
        return failed(args, str(e), 2)
    from ..geometry import EgoFrame

    # nan passed every comparison below, and nan, inf or 800.3 m was a traceback from the map's frame
    if not (math.isfinite(args.town_size) and args.town_size > 0):
        return failed(args, f"--town-size must be a positive number of metres, got {args.town_size:g}", 2)
    try:
        EgoFrame.square(args.town_size, 0.5)
    except ValueError:
        return failed(args, f"--town-size {args.town_size:g} m is not a whole number of the town's 0.5 m pixels", 2)
    from ..synth.dataset import check_window

    try:  # write_dataset's own check, before the town is built
        check_window(args.window, extent_m=(args.town_size, args.town_size), name="--window")
    except ValueError as e:
        return failed(args, str(e), 2)
    t0 = time.perf_counter()
    try:
        town = make_town(args.seed, size_m=args.town_size, style=args.style)
    except ValueError as e:  # "size_m must be between 100 and 20000 metres": the option's name, not the argument's
        return failed(args, f"--town-size: {e}".replace("size_m must", "must"), 2)
    t_town = time.perf_counter() - t0
    if args.verbose:
        print(f"town: {len(town.roads)} roads, {args.town_size:g} m, {args.style}, built in {t_town:.1f} s",
              file=sys.stderr)
    with tqdm(total=args.samples, desc="synth", unit="sample", file=sys.stderr, disable=args.quiet) as bar:
        summary = write_dataset(out, seed=args.seed, samples=args.samples, level=args.level,
                                frames=args.frames, sensors=args.sensors, town_size_m=args.town_size,
                                window_m=args.window, style=args.style, overwrite=args.overwrite,
                                town=town, progress=bar.update)
    if not args.no_picture:
        rgb = colorize(town.map.layers, town.map.classes)
        built = town.obstacle_height > 0
        rgb[built] = (0.35 * rgb[built] + 0.65 * np.array([70, 110, 170])).astype(np.uint8)
        save_rgb(out / "town.png", rgb)
    dt = time.perf_counter() - t0
    if args.verbose:
        print(f"samples written in {dt - t_town:.1f} s", file=sys.stderr)
    print(f"wrote {summary.samples} samples ({summary.level}, {args.frames} frame(s), {args.style} town "
          f"{args.town_size:g} m, {len(town.roads)} roads) to {out} in {dt:.1f} s "
          f"(town {t_town:.1f} s); night {summary.night}, rain {summary.rain}"
          + ("" if args.no_picture else f"; picture {out / 'town.png'}"))
    return 0
