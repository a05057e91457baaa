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
import sys
import time
from pathlib import Path

#: the names of bevclassic.vector.io.READERS (a literal: --help must not import shapely)
MAP_FORMATS = ("nuscenes", "geojson", "av2", "lanelet2", "osm")


def add_arguments(p):
    sub = p.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="summarise a vector map (classes, extent, repairs)")
    info.add_argument("map", help="vector map file")
    info.add_argument("--format", choices=MAP_FORMATS, default=None,
                      help="map format (default: guessed from the file)")
    r = sub.add_parser("render", help="render a vector map (or a window of it) to a base-map PNG")
    r.add_argument("map", help="vector map file")
    r.add_argument("--format", choices=MAP_FORMATS, default=None,
                   help="map format (default: guessed from the file)")
    r.add_argument("--window", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"), default=None,
                   help="world window in metres (default: the whole map)")
    r.add_argument("--res", type=float, default=0.5, help="metres per pixel (default 0.5)")
    r.add_argument("--out", required=True, help="output bitmask PNG (sidecar .json written beside it)")
    r.add_argument("--no-preview", action="store_true", help="do not write the colour preview")


def run(args) -> int:
    from ..raster import write_bitmask_png
    from ..vector import map_frame_for, rasterize, read_vector_map

    vmap = read_vector_map(args.map, args.format)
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
    if not args.res > 0:
        print("bevclassic map render: error: --res must be positive", file=sys.stderr)
        return 2
    frame = map_frame_for(args.window if args.window else vmap.bounds, args.res)
    t0 = time.process_time()
    raster = rasterize(vmap, frame)
    dt = time.process_time() - t0
    out = Path(args.out)
    write_bitmask_png(out, raster.layers)
    side = {"resolution_m": frame.resolution, "bounds": list(frame.bounds), "classes": list(raster.classes),
            "frame": vmap.frame, "source": str(args.map), "repairs": list(vmap.repairs)}
    if vmap.projection is not None:
        side["projection"] = vmap.projection.to_json()
    out.with_suffix(".json").write_text(json.dumps(side, indent=1) + "\n")
    h, w = frame.shape
    print(f"wrote {out} ({w} x {h} px at {frame.resolution} m/px, bounds {list(frame.bounds)}) "
          f"in {dt:.2f} s CPU")
    if not args.no_preview:
        from ..viz import colorize, save_rgb

        prev = save_rgb(out.with_name(out.stem + "_preview.png"), colorize(raster.layers, raster.classes))
        print(f"wrote {prev}")
    for c, n in zip(raster.classes, raster.layers.reshape(len(raster.classes), -1).sum(1)):
        print(f"  {c:<14} {int(n):>9} px")
    if vmap.repairs:
        print(f"{len(vmap.repairs)} geometry repair(s) (listed in the sidecar)")
    empty = [c for c in vmap.classes_present() if not raster.layer(c).any()]
    if empty:
        print(f"note: {', '.join(empty)} present in the map but not inside this window")
    return 0
