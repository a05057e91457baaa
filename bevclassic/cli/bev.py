"""``bevclassic bev SAMPLE_OR_FILE --out DIR``: build and save the BEV raster of a lidar sweep.

Input is either a point-cloud file (``--format`` when the name does not tell it,
``--T`` a JSON 4x4 sensor -> ego matrix) or a dataset folder with ``--id``. Written to
``DIR``:

* ``bev.png`` (bitmask, format v1) and ``bev_valid.png`` (255 = observed);
* ``bev_color.png`` (classes, unknown dark blue) and ``bev_panels.png`` (classes next to
  the statistics);
* ``stats_count.png``, ``stats_min_height.png``, ``stats_max_height.png``,
  ``stats_intensity.png``, ``stats_ground.png`` (per-cell statistics, colour-mapped),
  ``barriers.png`` (obstacles red, curbs magenta, paint white);
* ``bev.json``: summary (classes, areas, timing, point counts, the resolved options).

Camera sections: when ``bevclassic.camera`` defines ``bev_arguments(parser)`` and
``bev_panels(inputs, out, *, lidar, args, segmenter) -> list[Path]``, this command adds the
former's options and calls the latter for samples with cameras (see :func:`run`), with the fusion
segmenter built from ``--camera-set`` before any work; bev.json records the context whose evidence
tables that segmenter takes (``fusion_context``), and the command prints it.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from . import add_verbosity, failed, non_negative_int, path

#: bevclassic.lidar.io.LIDAR_FORMATS, as a literal (--help imports no reader)
LIDAR_FORMATS = ("nuscenes_bin", "kitti_bin", "npy", "npz", "pcd", "ply", "feather")


def _camera_hooks():
    """The camera package's optional (arguments, panels) hooks, or (None, None)."""
    import importlib

    try:
        cam = importlib.import_module("bevclassic.camera")
    except ModuleNotFoundError:
        return None, None
    return getattr(cam, "bev_arguments", None), getattr(cam, "bev_panels", None)


def add_arguments(p):
    p.add_argument("source", type=path, help="a point-cloud file (.pcd.bin, .bin, .npy, .npz, .pcd, .ply, .feather) "
                                  "or a dataset folder (then --id)")
    from . import add_allow_outside

    add_allow_outside(p)
    p.add_argument("--out", type=path, required=True, help="output folder")
    p.add_argument("--format", default=None, choices=LIDAR_FORMATS,
                   help=f"lidar format of a file: {', '.join(LIDAR_FORMATS)} (default: from the file name)")
    p.add_argument("--T", default=None,
                   help="sensor -> ego 4x4 matrix, as JSON text ([[1, 0, 0, 0], ...]) or a JSON file holding only "
                        "that matrix (a point-cloud file input; default identity)")
    p.add_argument("--id", default=None, help="sample id (dataset input)")
    p.add_argument("--history", type=non_negative_int, default=None,
                   help="earlier sweeps of sensors.lidar_history to accumulate (default: the segmenter's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="segmenter option, e.g. --set bev.ground_tol_m=0.15 (repeatable)")
    add_verbosity(p, quiet="print only where the files went", verbose="also the resolved segmenter options")
    hook, _ = _camera_hooks()
    if hook is not None:
        hook(p)


def _colormap(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    import cv2

    v = np.nan_to_num((values - lo) / max(hi - lo, 1e-9), nan=-1.0)
    img = cv2.applyColorMap(np.clip(v * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    img[(v < 0) | ~np.isfinite(values)] = 0
    return img


def _stat_pictures(result) -> dict[str, np.ndarray]:
    s = result.stats
    count = s.count.astype(float)
    count[count == 0] = np.nan
    with np.errstate(invalid="ignore"):
        hi_i = float(np.nanpercentile(s.mean_intensity, 99)) if np.isfinite(s.mean_intensity).any() else 1.0
    gh = s.ground_height
    pics = {
        "stats_count": _colormap(np.log1p(count), 0.0, np.log1p(np.nanmax(count) if np.isfinite(count).any() else 1)),
        "stats_min_height": _colormap(s.min_height, -0.3, 0.6),
        "stats_max_height": _colormap(s.max_height, -0.3, 3.0),
        "stats_intensity": _colormap(s.mean_intensity, 0.0, max(hi_i, 1e-6)),
        "stats_ground": _colormap(gh, float(np.nanmin(gh)), float(np.nanmax(gh))),
    }
    bar = np.zeros(result.obstacle.shape + (3,), np.uint8)
    bar[result.markings.paint] = (255, 255, 255)
    bar[result.curb] = (230, 0, 230)
    bar[result.obstacle] = (230, 40, 40)
    pics["barriers"] = bar
    return pics


def _check_arguments(args) -> None:
    """Check the arguments against the source: an InputError for a command-line mistake, which :func:`run`
    reports as a usage error (exit 2). ``args.T`` becomes the matrix given as text, or the Path of the file that
    holds it: what that file holds is data, read (and said, exit 1) by :func:`_load_input`."""
    from ..errors import InputError

    src = Path(args.source)
    if src.is_dir():
        if not args.id:
            raise InputError("a dataset folder needs --id SAMPLE_ID", file=src)
        given = [flag for flag, v in (("--T", args.T), ("--format", args.format)) if v is not None]  # --T "" too
        if given:  # they were ignored: the sample's own T_ego_lidar / lidar_format were used without a word
            raise InputError(f"{' and '.join(given)} appl{'y' if len(given) > 1 else 'ies'} to a point-cloud file; "
                             f"a dataset sample's lidar_format and T_ego_lidar come from its samples.jsonl line",
                             file=src)
        return
    if not src.exists():
        return  # said by _load_input: a missing input is bad data, not a usage error
    if args.id:
        raise InputError(f"--id {args.id} names a sample of a dataset folder; {src.name} is a point-cloud file",
                         file=src)
    if args.history:  # it was ignored: a file is one sweep, with no sensors.lidar_history to accumulate
        raise InputError(f"--history {args.history} accumulates a dataset sample's sensors.lidar_history; "
                         f"{src.name} is one sweep", file=src)
    if args.T is not None:
        args.T = _T_argument(args)


_T_TAKES = "--T takes a 4x4 matrix as JSON text ([[1, 0, 0, 0], ...]) or a JSON file holding only that matrix"


def _T_argument(args):
    """The matrix of ``--T`` given as JSON text, or the Path of the file it names (read by :func:`_T_file`); an
    InputError for a value that is neither, which :func:`run` reports as the usage error it is (exit 2)."""
    from ..errors import InputError
    from .._io import empty_path_message, is_empty_path, json_loads, not_a_file

    if is_empty_path(args.T):  # Path("") is the working folder
        raise InputError(empty_path_message("--T"))
    try:  # json_loads: a 400-digit integer reads as inf (named by the matrix check), not an OverflowError
        return _T_matrix(json_loads(args.T), None)
    except json.JSONDecodeError as e:
        bad = e
    except RecursionError:
        raise InputError("--T is nested too deeply") from None
    # JSON text first, whatever it starts with: an inline {"T_ego_lidar": ...} (or 1) was "no such file"
    if args.T.lstrip().startswith(("[", "{")):
        raise InputError(f"--T is not valid JSON ({bad}); {_T_TAKES}")
    path = Path(args.T)
    if not path.is_file():  # a mistyped file name was "not valid JSON: Expecting value"
        looks_like_path = args.T.lower().endswith(".json") or "/" in args.T or "\\" in args.T or path.exists()
        raise InputError(f"--T {args.T}: " + (not_a_file(path, "JSON file") if looks_like_path
                                              else "not a JSON matrix and no such file") + f"; {_T_TAKES}")
    return path


def _T_file(path: Path):
    """The matrix in the JSON file ``path`` that ``--T`` names; a file that holds none is bad input (exit 1), an
    InputError naming the file (and the line of malformed JSON or a key given twice)."""
    from .._io import SMALL_JSON_BYTES, load_json

    return _T_matrix(load_json(path, what="JSON file of --T", max_bytes=SMALL_JSON_BYTES), path)


def _T_matrix(value, file: Path | None):
    """``value`` when it is a rigid 4x4 matrix, else an InputError naming ``file`` where the value is a file's,
    else the option."""
    from ..errors import InputError
    from ..geometry import rigid_transform_problem

    def bad(problem: str) -> InputError:
        return InputError(f"{problem} (the file of --T)" if file is not None else f"--T: {problem}", file=file)

    if isinstance(value, dict):  # a calibration record, {"T_ego_lidar": ...} or the like
        keys = ", ".join(list(map(str, value))[:5]) or "none"
        raise bad(f"holds a JSON object (keys: {keys}), not a matrix; {_T_TAKES}")
    # checked here, naming the option or its file: the reader names the dataset's key (sensors.T_ego_lidar)
    try:
        problem = rigid_transform_problem(value)
    except (TypeError, ValueError):  # ragged rows, strings
        problem = "must be a finite 4x4 matrix of numbers"
    if problem:
        raise bad(problem)
    return value


def _load_input(args):
    """(SensorInput, sample id or file stem), the arguments checked by :func:`_check_arguments`."""
    from ..errors import InputError
    from ..stages import SensorInput

    src = Path(args.source)
    if src.is_dir():
        from ..dataset import Dataset

        ds = Dataset(src, allow_outside=args.allow_outside_paths)
        sample = ds[args.id]
        if not sample.sensors or "lidar" not in sample.sensors:
            raise InputError("sample has no sensors.lidar", file=src / "samples.jsonl", line=sample.line,
                             key="sensors.lidar")
        return SensorInput(sample.sensors, dict(sample.context), src), sample.id
    if not src.exists():
        raise InputError("no such file or dataset folder", file=src)
    sensors = {"lidar": src.name}
    if args.format:
        sensors["lidar_format"] = args.format
    if args.T is not None:
        sensors["T_ego_lidar"] = _T_file(args.T) if isinstance(args.T, Path) else args.T  # see _check_arguments
    stem = src.name.split(".")[0]
    return SensorInput(sensors, {}, src.parent), stem


def run(args) -> int:
    from .._io import check_out_dir, check_own_folder, own_folder_lock, remove_stale, writing_own_folder
    from ..config import parse_overrides

    from ..errors import InputError

    out = check_out_dir(args.out)
    check_own_folder(out, "bev.json", "bev output folder")  # before the folder and its lock are made
    try:  # a command-line mistake is a usage error (exit 2), and no folder is made for it
        _check_arguments(args)
    except InputError as e:
        return failed(args, str(e), 2)
    inputs, name = _load_input(args)  # read below
    if getattr(args, "camera_set", None) and not inputs.sensors.get("cameras"):
        # the camera section runs only for a sample with cameras: the options (a typo too) were ignored;
        # a usage error (exit 2), as a bad --camera-set key is
        return failed(args, f"{args.source}: --camera-set {' '.join(args.camera_set)} applies to a sample "
                      f"with sensors.cameras; {name} has none (its BEV is the lidar's alone)", 2)
    from ..errors import ConfigError
    from ..registry import create

    try:  # a bad option is a usage error (exit 2), as in eval, and said before any work
        options = parse_overrides(args.set)
        if args.history is not None:
            options["max_history"] = args.history
        seg = create("segmenter", "lidar", options)
        # the camera hook's segmenter, built here (once): built in the hook, after the lidar BEV was
        # written, an unknown key left a folder of lidar pictures and an incomplete bev.json
        fusion = (create("segmenter", "fusion", parse_overrides(getattr(args, "camera_set", None) or []))
                  if inputs.sensors.get("cameras") and _camera_hooks()[1] is not None else None)
    except ConfigError as e:
        return failed(args, str(e), 2)
    # one writer per folder (two runs interleaved), taken before the BEV is built: a second run is refused
    # at once, and reads the earlier run's list of files (and removes them) only while no other writes them
    with own_folder_lock(out, "bev.json", "bev output folder") as earlier:
        t0 = time.process_time()
        result = seg.build(inputs)
        cpu_s = time.process_time() - t0
        files: list[str] = []
        # bev.json says "incomplete" while the pictures are written: a run stopped halfway left the earlier
        # sweep's bev.json beside this one's bev.png
        with writing_own_folder(out, "bev.json", earlier, _BEV_PICTURES, files, source=str(args.source), id=name):
            summary = _write(args, out, inputs, name, seg, result, cpu_s, files, fusion)
        remove_stale(out, earlier, files)  # e.g. an earlier sample's camera pictures beside a lidar-only BEV
    bev = result.raster
    if not args.quiet:
        # the sweeps accumulated (a sample's sensors.lidar_history): "198695 points" of two sweeps read as one's
        sweeps = summary["sweeps"]
        print(f"bev       {name}: {result.n_points} points" + (f" of {sweeps} sweeps" if sweeps > 1 else "")
              + f", {cpu_s * 1000:.0f} ms CPU")
        print(f"observed  {summary['valid_m2']:.0f} m2 of {bev.frame.extent_m[0] * bev.frame.extent_m[1]:.0f} m2")
        for note in getattr(result, "notes", ()):  # the lidar front end's: why nothing was observed
            print(f"note      {note}")
        if "fusion_context" in summary:  # the fused pictures' tables: a night sample read with day's said nothing
            print(f"fusion    evidence tables of context {summary['fusion_context']}")
        for c, a in summary["area_m2"].items():
            if a > 0:
                print(f"  {c:<14} {a:8.1f} m2")
    if args.verbose:
        print(f"options   {json.dumps(summary['options'])}")
    print(f"wrote     {out}/ ({', '.join(files)}, bev.json)")
    return 0


#: the pictures of the lidar section (besides the per-cell statistics)
_BEV_PICTURES = ("bev.png", "bev_valid.png", "bev_color.png", "bev_panels.png")


def _write(args, out: Path, inputs, name: str, seg, result, cpu_s: float, files: list[str], fusion=None) -> dict:
    """Write the pictures and bev.json (last); ``files`` gets each name as it is written."""
    from .._io import atomic_write_text
    from ..config import to_mapping
    from ..raster import write_bitmask_png, write_image
    from ..viz import colorize, save_rgb

    bev = result.raster
    # -- lidar section ------------------------------------------------------------------
    write_bitmask_png(out / "bev.png", (bev.layers >= 0.5) & bev.valid[None])
    files.append("bev.png")
    write_image(out / "bev_valid.png", bev.valid.astype(np.uint8) * 255)  # whole, or an error naming it
    files.append("bev_valid.png")
    color = colorize(bev.layers, bev.classes, bev.valid)
    save_rgb(out / "bev_color.png", color)
    files.append("bev_color.png")
    pics = _stat_pictures(result)
    for k, img in pics.items():
        save_rgb(out / f"{k}.png", img)
        files.append(f"{k}.png")
    row = [color, pics["stats_min_height"], pics["stats_intensity"], pics["barriers"]]
    save_rgb(out / "bev_panels.png", np.concatenate([np.pad(p, ((2, 2), (2, 2), (0, 0))) for p in row], 1))
    files.append("bev_panels.png")
    res2 = bev.resolution ** 2
    summary = {
        "source": str(args.source), "id": name, "points": result.n_points, "sweeps": seg.frames_fused(inputs),
        "cpu_s": round(cpu_s, 3), "valid_m2": float(bev.valid.sum() * res2),
        "area_m2": {c: float(((bev.layer(c) >= 0.5) & bev.valid).sum() * res2) for c in bev.classes},
        "marking_segments": int(len(result.markings.segments)),
        "options": to_mapping(seg.config),
    }

    # -- camera section (hook owned by bevclassic.camera) --------------------------------
    _, panels = _camera_hooks()
    if panels is not None and inputs.sensors.get("cameras"):
        try:
            extra = panels(inputs, out, lidar=result, args=args, segmenter=fusion)
        except BaseException:  # stopped inside the hook (Ctrl-C): its pictures so far, for the next run to remove
            files += sorted(p.name for p in out.glob("camera_*.png") if p.name not in files)
            raise
        files += [str(Path(p).name) for p in extra or []]
        from ..fusion import context_name

        summary["fusion_context"] = context_name(inputs.context)  # the tables the fused pictures were made with

    summary["files"] = list(files)
    atomic_write_text(out / "bev.json", json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":  # pragma: no cover
    from . import main

    sys.exit(main(["bev"] + sys.argv[1:]))
