"""Check a dataset against format v1 (``bevclassic validate``): every error collected, not stopped at, and
warnings for what the format allows but is likely a mistake."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

from .._checks import is_finite_number
from ..errors import DatasetError, InputError
from ..geometry import MapFrame, Pose2D
from ..raster import BEVRaster
from .model import Sample, _sensor_files
from .reader import Dataset, unread_classes_problem

__all__ = ["validate_dataset", "SWEEP_REACH_M"]


def validate_dataset(root: str | Path, *, deep: bool = True, allow_outside: bool = False,
                     query_resolutions_m: Sequence[float] = (),
                     reads_query: bool = True) -> tuple[Dataset | None, list[str], dict]:
    """Check a dataset against format v1.

    Returns ``(dataset or None, errors, summary)``. With ``deep`` every referenced file
    is opened and every raster's shape checked (each query's size also against
    ``query_resolutions_m``, the retriever's resolutions, see
    :func:`bevclassic.registry.query_resolutions`); errors are collected, not stopped at.
    ``summary["warnings"]`` lists what the format allows but is likely a mistake (a true
    pose outside the sample's search window), each naming file, line and key.
    An error of a map is reported once, with the number of samples that use the map (so is a grid the map's
    bounds cannot be cut into, with the number of samples that search the whole map). ``reads_query`` False (a
    config whose segmenter builds its BEV from sensors, :func:`~bevclassic.registry.reads_query_raster`): a query
    raster that observed nothing, or holds no class, is not warned of, as nothing reads it.
    """
    errors: list[str] = []
    warnings: list[str] = []
    try:
        ds = Dataset(root, allow_outside=allow_outside)
    except (DatasetError, InputError) as e:
        return None, [str(e)], {}
    samples_path = ds.root / "samples.jsonl"
    if not ds.samples:
        errors.append(str(DatasetError("no samples: the file holds no sample line", file=samples_path)))
    unread = unread_classes_problem(ds.classes)
    if unread:
        warnings.append(str(DatasetError(unread, file=ds.root / "dataset.json", key="classes")))
    maps: dict[str, MapFrame] = {}
    bad_maps: dict[str, list] = {}  # map -> [error, samples using it]
    bad_bounds: dict[str, list] = {}  # map -> [its bounds' grid error, samples without a window on it]
    present = {k: 0 for k in ("window", "pose", "query", "history", "context", "sensors", "query_valid")}
    for s in ds.samples:
        for k in present:
            if getattr(s, k):
                present[k] += 1
        if s.map in bad_maps:
            bad_maps[s.map][1] += 1
            continue
        try:
            if s.map not in maps:
                try:
                    maps[s.map] = ds.check_map(s.map, sample=s, decode=deep)
                except (DatasetError, InputError) as e:
                    bad_maps[s.map] = [e, 1]
                    continue
            try:
                grid = ds.grid(s)  # the window inside the map, and cut into cells the header allows
            except DatasetError as e:
                if s.window is not None:
                    raise
                # a map's own bounds that the header cannot cut fail every sample without a window alike:
                # one error for the map (20,000 samples gave 20,000 copies of it)
                bad_bounds.setdefault(s.map, [e, 0])[1] += 1
                grid = None
            if grid is not None and s.pose is not None and not grid.contains((s.pose.x, s.pose.y)):
                # the format does not forbid it (only a window outside its map is an error), so a
                # warning: the localizer searches the window only, the sample can only score a miss
                what = "window" if s.window is not None else "map's bounds (the sample has no window)"
                warnings.append(str(DatasetError(
                    f"the true position ({s.pose.x:g}, {s.pose.y:g}) lies outside the sample's {what} "
                    f"{list(grid.window)}: the localizer searches only there, so this sample scores a miss",
                    file=samples_path, line=s.line, key="pose")))
            for j, rec in enumerate((s.sensors or {}).get("lidar_history") or []):
                far = _sweep_out_of_reach(rec)
                if far:
                    warnings.append(str(DatasetError(far, file=samples_path, line=s.line,
                                                     key=f"sensors.lidar_history[{j}].rel_pose")))
            named: dict[str, str] = {} if s.query is None else {s.query: "the sample's query"}
            for j, h in enumerate(s.history):  # a script that wrote one path for every frame: fused, it smears itself
                if h.query in named:
                    warnings.append(str(DatasetError(
                        f"names the raster of {named[h.query]} ({h.query}): fused at its rel_pose, one raster is "
                        f"laid over itself, shifted", file=samples_path, line=s.line, key=f"history[{j}].query")))
                named.setdefault(h.query, f"history[{j}]")
            bare = [j for j, h in enumerate(s.history) if h.query_valid is None]
            if s.query_valid is not None and bare:  # legal, but the validity mask forgotten where it was written
                which = ", ".join(map(str, bare[:5])) + (", ..." if len(bare) > 5 else "")
                warnings.append(str(DatasetError(
                    f"no query_valid, while the sample's query has one: every pixel of the frame counts as observed "
                    f"(what it did not see reads as 'no road' when fused)", file=samples_path, line=s.line,
                    key=f"history[{which}].query_valid")))
            for key, rels in (("history", [(h.rel_pose.x, h.rel_pose.y) for h in s.history]),
                              ("sensors.lidar_history", _sweep_rel_poses(s))):
                for odd in (_newest_first(rels), _all_ahead(rels)):
                    if odd:
                        warnings.append(str(DatasetError(odd, file=samples_path, line=s.line, key=key)))
            for key, yaw in _yaws(s):
                if abs(yaw) > 2 * math.pi + 1e-9:  # legal, but a heading in degrees (90) reads as 14 turns + 1.7 rad
                    warnings.append(str(DatasetError(
                        f"yaw {yaw:g} is more than 2 pi: degrees? (yaw is in radians, counter-clockwise from +x)",
                        file=samples_path, line=s.line, key=key)))
            if deep and s.query is not None:
                ds.check_query_shape(s, query_resolutions_m)
                q = ds.load_query(s)
                # legal, but a localizer that reads it declines the sample: said of a history frame's empty mask,
                # not of the query's
                empty = None if not reads_query else (
                    ("query_valid", "observed nothing (its validity mask is all 0; a mask written inverted?)")
                    if not q.valid.any() else
                    ("query", "holds no class where it was observed (every pixel 0; probabilities cast to integers?)")
                    if not (q.layers[:, q.valid] >= 0.5).any() else None)
                if empty:
                    warnings.append(str(DatasetError(f"{empty[1]}: a localizer that reads the query declines the "
                                                     f"sample", file=samples_path, line=s.line, key=empty[0])))
                if s.history:
                    for j, hq, rel in ds.iter_history(s):  # a frame of another shape: iter_history's error
                        if not hq.valid.any():  # a drop-out: nothing to place, whatever its rel_pose
                            warnings.append(str(DatasetError(
                                "observed nothing (its validity mask is all 0): fused, it adds nothing, and "
                                "it is not counted among the frames used", file=samples_path, line=s.line,
                                key=f"history[{j}].query_valid")))
                            continue
                        far = _history_out_of_reach(q, hq, rel)
                        if far:
                            warnings.append(str(DatasetError(far, file=samples_path, line=s.line,
                                                             key=f"history[{j}].rel_pose")))
            if deep and s.sensors:
                for key, rel in _sensor_files(s.sensors):
                    if not ds.resolve(rel, key=key, line=s.line).is_file():
                        raise DatasetError(f"sensor file not found: {ds.root / rel}", file=samples_path,
                                           line=s.line, key=key)
                if s.sensors.get("cameras"):  # from the image headers: K against the size, an EXIF turn
                    from ..camera.rig import cameras_from_sensors, mounting_problem, principal_point_problem

                    cams = cameras_from_sensors(s.sensors, ds.root, file_for_errors=samples_path, line=s.line,
                                                load_images=False)
                    for j, (cam, _) in enumerate(cams):
                        for odd, field in ((mounting_problem(cam.T_ego_cam), "T_ego_cam"),
                                           (principal_point_problem(cam), "K")):
                            if odd:
                                warnings.append(str(DatasetError(f"camera {cam.name}: {odd}", file=samples_path,
                                                                 line=s.line, key=f"sensors.cameras[{j}].{field}")))
        except (DatasetError, InputError) as e:
            errors.append(str(e))
    if ds.samples:
        warnings.extend(_look_alike_keys(samples_path))
    for m, (e, n) in bad_maps.items():
        errors.append(f"{e} (map {m!r}, used by {n} sample{'s' if n != 1 else ''})")
    for m, (e, n) in bad_bounds.items():
        have, search = ("s have", "search") if n != 1 else (" has", "searches")
        errors.append(f"{e} (map {m!r}: {n} sample{have} no window and {search} it whole)")
    summary = {"root": str(ds.root), "samples": len(ds), "maps": len(maps) + len(bad_maps),
               "classes": list(ds.classes),
               # a header with cell_m cuts each window into cells of that edge: no grid_cells then
               "grid_cells": ds.header.grid_cells if ds.header.cell_m is None else None,
               "cell_m": ds.header.cell_m, "optional_fields": present,
               "contexts": {"night": sum(s.night for s in ds), "rain": sum(s.rain for s in ds)},
               "warnings": warnings}
    return ds, errors, summary


def _history_out_of_reach(query: BEVRaster, earlier: BEVRaster, rel_pose: Pose2D) -> str | None:
    """Why a history frame cannot overlap the current query (None when it can), by the localizer's own
    rule (:func:`~bevclassic.segmentation.query.reaches_canvas`: it fuses and counts only such frames). A
    rel_pose written as the earlier frame's world pose (hundreds of metres) puts the frame off the query."""
    from ..segmentation.query import reaches_canvas

    if reaches_canvas(query, earlier, rel_pose):
        return None
    d = math.hypot(rel_pose.x, rel_pose.y)
    return (f"puts this earlier frame {d:.4g} m from the current one, where nothing it observed reaches the "
            f"current query's canvas: it adds nothing and is not counted among the frames used. rel_pose is the "
            f"earlier ego pose in the current ego frame (odometry, a few metres a frame), not a world pose")


#: farther than this from the current ego frame, an earlier sweep's points fall off a lidar BEV of the usual size
#: (100 m across by default; a spinning lidar's returns reach about 100 m): its rel_pose is rather a world pose
SWEEP_REACH_M = 250.0


def _sweep_out_of_reach(rec) -> str | None:
    """Why a ``sensors.lidar_history`` entry's rel_pose puts its sweep off any lidar BEV (None when it does not,
    or when it has no usable rel_pose: the reader names that)."""
    rel = rec.get("rel_pose") if isinstance(rec, Mapping) else None
    if not isinstance(rel, Mapping):
        return None
    x, y = rel.get("x"), rel.get("y")
    if not all(is_finite_number(v) for v in (x, y)):
        return None
    d = math.hypot(x, y)
    if d <= SWEEP_REACH_M:
        return None
    return (f"puts this earlier sweep {d:.4g} m from the current ego frame (over {SWEEP_REACH_M:g} m; odometry "
            f"between sweeps is metres): accumulated, its points fall off a lidar BEV of the usual size. rel_pose is "
            f"the earlier ego pose in the current ego frame, not a world pose")


def _sweep_rel_poses(s: Sample) -> list:
    """The ``(x, y)`` of each ``sensors.lidar_history`` entry's rel_pose, in order; [] when one has none (ICP
    places it) or one the reader refuses."""
    out = []
    for rec in (s.sensors or {}).get("lidar_history") or []:
        rel = rec.get("rel_pose") if isinstance(rec, Mapping) else None
        if not isinstance(rel, Mapping) or not all(is_finite_number(rel.get(k)) for k in ("x", "y")):
            return []
        out.append((float(rel["x"]), float(rel["y"])))
    return out


def _newest_first(rels: list) -> str | None:
    """Why earlier frames (their rel_poses' (x, y)) look listed newest first, or None. The format lists them
    oldest first and the localizer fuses the most recent ones, the list's last (``frames`` - 1, a lidar's
    ``max_history``): listed the other way round, frames=2 fused the frame farthest back. Said when each frame is
    farther from now than the one before it, by more than a metre in all."""
    d = [math.hypot(x, y) for x, y in rels]
    if len(d) < 2 or d[-1] - d[0] <= 1.0 or any(b <= a for a, b in zip(d, d[1:])):
        return None
    shown = ", ".join(f"{v:.3g}" for v in d[:4]) + (", ..." if len(d) > 4 else "")
    return (f"each frame is farther from now than the one before it ({shown} m): newest first? The format lists "
            f"earlier frames oldest first, and the most recent ones (the last) are the ones fused")


def _all_ahead(rels: list) -> str | None:
    """Why earlier frames (their rel_poses' (x, y)) look placed by inverted odometry, or None: each lies ahead
    of the current ego pose (x > 0), one more than a metre. A vehicle driving forward leaves its earlier frames
    behind it; the current pose in the earlier frame (the inverse) puts them ahead, and the fused query is
    smeared while the localizer stays sure of it."""
    xs = [x for x, _ in rels]
    if not xs or min(xs) <= 0 or max(xs) <= 1.0:
        return None
    return (f"every earlier frame lies ahead of the current one (x {', '.join(f'{x:.3g}' for x in xs[:4])}"
            f"{', ...' if len(xs) > 4 else ''} m): inverted odometry? rel_pose is the earlier ego pose in the "
            f"current ego frame, behind a vehicle driving forward (x < 0); ahead only if it reversed")


def _yaws(s: Sample) -> list[tuple[str, float]]:
    """(key, yaw) of every heading a sample gives: its pose, its history's and its lidar history's rel_pose."""
    out = [("pose.yaw", s.pose.yaw)] if s.pose is not None else []
    out += [(f"history[{j}].rel_pose.yaw", h.rel_pose.yaw) for j, h in enumerate(s.history)]
    for j, rec in enumerate((s.sensors or {}).get("lidar_history") or []):
        rel = rec.get("rel_pose") if isinstance(rec, Mapping) else None
        if isinstance(rel, Mapping) and is_finite_number(rel.get("yaw")):
            out.append((f"sensors.lidar_history[{j}].rel_pose.yaw", float(rel["yaw"])))
    return out


_POSE = ("x", "y", "yaw")
#: the keys the reader reads at each level of a sample line (``[]``: each entry of a list)
_SAMPLE_KEYS = {
    "": ("id", "map", "window", "pose", "query", "query_resolution_m", "history", "context", "sensors",
         "query_valid"),
    "pose": _POSE, "history[]": ("query", "rel_pose", "query_valid"), "history[].rel_pose": _POSE,
    "context": ("night", "rain"),
    "sensors": ("lidar", "lidar_format", "T_ego_lidar", "cameras", "lidar_history"),
    "sensors.cameras[]": ("name", "image", "K", "T_ego_cam"),
    "sensors.lidar_history[]": ("lidar", "lidar_format", "T_ego_lidar", "rel_pose"),
    "sensors.lidar_history[].rel_pose": _POSE,
}


def _look_alike_keys(samples_path: Path) -> list[str]:
    """Warnings for keys of samples.jsonl that the format does not have but that look like one it has
    (``query_vaild``, ``Night``, ``T_ego_Lidar``): the format ignores unknown keys, so the query read as observed
    everywhere, the sample as daytime, the sweep as mounted at the ego origin, without a word. One warning per
    key and place, with the number of lines and the first; other unknown keys (another tool's) are not said."""
    from .._io import read_jsonl
    from ..errors import closest

    found: dict[tuple[str, str], list] = {}  # (where, key) -> [first line, lines, the key it looks like]
    likes: dict[tuple[str, str], str | None] = {}

    def walk(obj, where: str, line: int) -> None:
        known = _SAMPLE_KEYS.get(where)
        if known is None or not isinstance(obj, Mapping):
            return
        for k, v in obj.items():
            if k in known:
                inner = f"{where}.{k}" if where else k
                for item in (v if isinstance(v, list) else ()):
                    walk(item, inner + "[]", line)
                walk(v, inner, line)
                continue
            if (where, k) not in likes:  # once per key and place: another tool's key is on every line
                likes[where, k] = closest(k, known, cutoff=0.8)
            like = likes[where, k]
            if like is not None:
                entry = found.setdefault((where, k), [line, 0, like])
                entry[1] += 1

    for line, obj in read_jsonl(samples_path):
        walk(obj, "", line)
    out = []
    for (where, k), (line, n, like) in found.items():
        lines = f" (and {n - 1} more line{'s' if n > 2 else ''})" if n > 1 else ""
        key = f"{where.replace('[]', '[...]')}.{k}" if where else k
        out.append(str(DatasetError(f"is no key of the format, which ignores it: did you mean {like!r}?{lines}",
                                    file=samples_path, line=line, key=key)))
    return out
