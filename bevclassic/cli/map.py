"""``bevclassic map``: read vector maps and render them to base-map rasters.

    bevclassic map info MAP [--format F]
    bevclassic map render MAP --format nuscenes|geojson|av2|lanelet2|osm \\
        [--window x0 y0 x1 y1] --res 0.5 --out maps/NAME.png [--no-preview]

``render`` writes the bitmask PNG (dataset format v1 base map), its georeference
sidecar ``NAME.json`` (resolution_m, bounds, plus classes, frame, source and the
repairs the reader made) and a colour preview ``NAME_preview.png``.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from .._io import atomic_write_text, check_out_file, check_own_file, open_lock, render_lock_name, take_lock
from . import failed, path

#: the names of bevclassic.vector.io.READERS (a literal: --help must not import shapely)
MAP_FORMATS = ("nuscenes", "geojson", "av2", "lanelet2", "osm")


def add_arguments(p):
    sub = p.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    text = "summarise a vector map (classes, extent, repairs)"
    info = sub.add_parser("info", help=text, description=text)
    info.add_argument("map", type=path, help="vector map file")
    info.add_argument("--format", choices=MAP_FORMATS, default=None,
                      help="map format (default: guessed from the file)")
    add_driving_side(info)
    text = "render a vector map (or a window of it) to a base-map PNG"
    r = sub.add_parser("render", help=text, description=text)
    r.add_argument("map", type=path, help="vector map file")
    r.add_argument("--format", choices=MAP_FORMATS, default=None,
                   help="map format (default: guessed from the file)")
    add_driving_side(r)
    r.add_argument("--window", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"), default=None,
                   help="world window in metres (default: the whole map)")
    r.add_argument("--res", type=float, default=0.5, help="metres per pixel (default 0.5)")
    r.add_argument("--out", type=path, required=True, help="output bitmask PNG (sidecar .json written beside it)")
    r.add_argument("--no-preview", action="store_true", help="do not write the colour preview")
    r.add_argument("--max-raster-mb", type=float, default=None, metavar="MB",
                   help="refuse rasters above this many MiB (default 2048, or $BEVCLASSIC_MAX_RASTER_MB)")


def add_driving_side(p) -> None:
    """``--driving-side``: the side traffic keeps to on an OpenStreetMap map (the file does not say)."""
    p.add_argument("--driving-side", choices=("right", "left"), default=None,
                   help="OpenStreetMap maps: the side traffic keeps to, for stop lines and the lanes of two-way roads "
                        "(default right; left for the UK, Japan, Singapore, Australia, India, ...)")


def reader_options(args) -> dict:
    """The options ``read_vector_map`` takes from the command line (``--driving-side``); an InputError where the
    map's format has no such choice (its lanes carry their own direction)."""
    from ..errors import InputError
    from ..vector.io import guess_format

    side = getattr(args, "driving_side", None)
    if side is None:
        return {}
    try:
        fmt = args.format or guess_format(args.map)
    except InputError:
        return {"driving_side": side}  # the read then says what is wrong with the file
    if fmt != "osm":
        raise InputError(f"--driving-side applies to OpenStreetMap maps; a {fmt} map records its lanes' direction",
                         file=args.map)
    return {"driving_side": side}


def _check_render_outputs(args) -> None:
    """--out, its sidecar NAME.json and NAME_preview.png must not replace the map being read nor
    someone's file: ``render maps/town.json --out maps/town.png`` wrote the sidecar over the
    nuScenes map expansion town.json (630 KB -> 297 bytes)."""
    import os

    from ..errors import InputError

    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise InputError("--out must name a .png file (the base map; its sidecar NAME.json is written beside it)",
                         file=out)
    side = out.with_suffix(".json")
    outputs = [out, side] + ([] if args.no_preview else [out.with_name(out.stem + "_preview.png")])
    src = Path(args.map)
    for p in outputs:
        if p.exists() and src.exists() and os.path.samefile(p, src):
            raise InputError(f"writing {p.name} would overwrite the map being read; pick another --out name "
                             f"(e.g. {out.with_name(out.stem + '_raster.png')})", file=out)

    def is_sidecar(path: Path) -> bool:
        d = json.loads(path.read_text(encoding="utf-8-sig")) if path.stat().st_size < 2 ** 20 else None
        return isinstance(d, dict) and "resolution_m" in d and "bounds" in d

    # a sidecar of an earlier render is rewritten (an empty one too: a render stopped while writing it);
    # any other JSON file is kept
    check_own_file(side, is_sidecar, f"a map sidecar (the sidecar of --out, {side.name})", option="--out name")
    # the sidecar is written first: a base map (or a render stopped before its PNG) has one, a PNG
    # or a preview without one is someone's picture
    ours = side.is_file()
    for p in outputs[:1] + outputs[2:]:
        check_own_file(p, lambda _: ours, f"a base map or its preview (no sidecar {side.name} beside it)",
                       option="--out name")


def run(args) -> int:
    if args.map_command == "render":  # before any work: --out must be a writable file path
        check_out_file(args.out)
        _check_render_outputs(args)
    from ..raster import set_max_raster_mb
    from ..vector import rasterize, read_vector_map
    from ..vector.rasterize import check_resolution, map_frame_holding, window_frame

    from ..errors import InputError

    try:
        options = reader_options(args)
    except InputError as e:
        return failed(args, str(e), 2)
    if args.map_command == "render":
        # arguments first: a bad --res/--window/--max-raster-mb fails before a big map is read, as the usage
        # error it is (2: the command line needs changing, not the map)
        try:
            set_max_raster_mb(args.max_raster_mb)
            check_resolution(args.res)
            if args.window is not None:
                window_frame(args.window, args.res)
        except InputError as e:
            return failed(args, str(e), 2)
    vmap = read_vector_map(args.map, args.format, **options)
    if args.map_command == "info":
        print(vmap.summary())
        x0, y0, x1, y1 = vmap.bounds
        print(f"bounds    [{x0:.2f}, {y0:.2f}, {x1:.2f}, {y1:.2f}]  frame {vmap.frame}")
        for c, n in vmap.count().items():
            print(f"  {c:<14} {n}")
        for line in vmap.notes:
            print(f"note      {line}")
        for line in vmap.repairs:
            print(f"repair    {line}")
        return 0
    try:
        frame = window_frame(args.window if args.window else vmap.bounds, args.res, map_bounds=vmap.bounds)
        if args.window is None:
            frame = map_frame_holding(vmap, frame)
    except InputError as e:
        if args.window is None:  # the map's own bounds: the map is at fault
            raise
        return failed(args, str(e), 2)  # a --window wholly outside the map: the argument needs changing
    t0 = time.process_time()
    raster = rasterize(vmap, frame)
    dt = time.process_time() - t0
    out = Path(args.out)
    side = {"resolution_m": frame.resolution, "bounds": list(frame.bounds), "classes": list(raster.classes),
            "frame": vmap.frame, "source": str(args.map), "repairs": list(vmap.repairs)}
    if vmap.projection is not None:
        side["projection"] = vmap.projection.to_json()
    out.parent.mkdir(parents=True, exist_ok=True)
    # one render of an --out at a time: two interleaved left one's sidecar beside the other's PNG (two windows
    # of one size: a base map silently misplaced); the second is refused, as a second bev or localize into a
    # folder is
    lock = out.with_name(render_lock_name(out.name))
    fd = open_lock(lock, what="a map render's lock", read=False)
    try:
        if not take_lock(fd):
            return failed(args, f"--out {out} is being written by another `bevclassic map render` (its lock "
                          f"{lock.name} is held); wait for it to finish or pick another --out", 1)
        _write_render(args, out, side, frame, raster, dt)
    finally:
        os.close(fd)  # closing drops the lock; the empty lock file stays (removing it would let two late renders
        # lock two different files)
    _say_render(args, vmap, frame, raster)
    return 0


def _write_render(args, out: Path, side: dict, frame, raster, dt: float) -> None:
    """The sidecar, the PNG and the preview of a render, under its lock."""
    from ..raster import write_bitmask_png

    # the sidecar first and whole (a render stopped after it leaves a sidecar and no PNG, which the
    # next render replaces; a PNG without its sidecar would be refused as someone's picture).
    # An earlier render's PNG (and preview) go first: stopped between the new sidecar and the new PNG, the
    # old PNG beside the new sidecar read as a base map of the new bounds (a shifted window of the same
    # size: the same shape, silently misplaced); _check_render_outputs made sure they are ours
    for old in (out, out.with_name(out.stem + "_preview.png")):
        old.unlink(missing_ok=True)
    atomic_write_text(out.with_suffix(".json"), json.dumps(side, indent=1) + "\n")
    write_bitmask_png(out, raster.layers)
    h, w = frame.shape
    print(f"wrote {out} ({w} x {h} px at {frame.resolution} m/px, bounds {list(frame.bounds)}) "
          f"in {dt:.2f} s CPU")
    if not args.no_preview:
        from ..viz import colorize, save_rgb

        prev = save_rgb(out.with_name(out.stem + "_preview.png"), colorize(raster.layers, raster.classes))
        print(f"wrote {prev}")


def _say_render(args, vmap, frame, raster) -> None:
    """What the render drew, and notes on its window."""
    for c, n in zip(raster.classes, raster.layers.reshape(len(raster.classes), -1).sum(1)):
        print(f"  {c:<14} {int(n):>9} px")
    if vmap.repairs:
        print(f"{len(vmap.repairs)} geometry repair(s) (listed in the sidecar)")
    mx0, my0, mx1, my1 = vmap.bounds
    x0, y0, x1, y1 = frame.bounds
    inside = max(0.0, min(x1, mx1) - max(x0, mx0)) * max(0.0, min(y1, my1) - max(y0, my0))
    if inside < 0.999 * (x1 - x0) * (y1 - y0):
        print(f"note: {100 * (1 - inside / ((x1 - x0) * (y1 - y0))):.0f} % of the window lies outside the "
              f"map's extent [{mx0:.1f}, {my0:.1f}, {mx1:.1f}, {my1:.1f}] (drawn empty)")
    if args.window is not None and any(abs(a - b) > 1e-6 * max(1.0, abs(a)) for a, b in zip(frame.bounds, args.window)):
        print(f"note: --window [{', '.join(f'{v:g}' for v in args.window)}] grown outward to whole "
              f"{frame.resolution:g} m pixels: [{', '.join(f'{v:g}' for v in frame.bounds)}]")
    empty = [c for c in vmap.classes_present() if not raster.layer(c).any()]
    if empty:
        print(f"note: {', '.join(empty)} present in the map but not inside this window")
