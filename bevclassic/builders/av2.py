"""Argoverse 2 sensor log -> dataset format v1.

A log folder holds ``city_SE3_egovehicle.feather`` (ego -> city poses by timestamp),
``sensors/lidar/<timestamp_ns>.feather`` (sweeps, already in the ego frame: x forward,
y left, z up, origin at the rear axle) and ``map/log_map_archive_*.json`` (the vector
map in the same city frame). Per sweep:

* truth = the ego pose at the sweep's timestamp (exact match, or the nearest pose
  within ``max_pose_gap_ns``); poses come from the feather via pyarrow, or from
  ``derived/sweep_poses.json`` when that exists and pyarrow does not;
* window by the paper's rule around the truth on the log's map (one shared map: a log
  map is a few hundred metres; the canvas is grown to at least the window size);
* sensors: the sweep, linked as ``lidar_format: "feather"`` (columns x, y, z,
  intensity, ...), or with ``lidar="derived"`` the ``derived/<timestamp>.npz`` arrays
  (``lidar_format: "npz"``, key ``xyz``); ``T_ego_lidar`` is the identity;
* query: the ground-truth BEV raster from the map at the truth; history: ground-truth query rasters at
  the previous sweeps' poses, with their exact relative poses, and the previous sweeps themselves as
  ``sensors.lidar_history`` (with the same relative poses, from the log's ego poses), which the ``lidar`` and
  ``fusion`` segmenters accumulate.

A timestamp given two poses, a pose that is not finite, a zero quaternion and a truth outside the log's map are
errors naming the pose file, the timestamp and the column.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from .._io import atomic_write_text, load_json
from ..dataset import DatasetWriter, HistoryFrame, Sample
from ..errors import InputError
from ..geometry import QUERY_M, EgoFrame, Pose2D
from ..synth.search_window import perturbed_window, sample_rng
from ..raster import CLASSES
from ..vector.av2 import read_av2_map
from .common import BuildSummary, MapStore, check_inside, link_sensor
from .nuscenes import quaternion_matrix

__all__ = ["build_av2", "read_av2_poses", "av2_poses_file", "av2_sweeps"]


def _pyarrow_feather():
    try:
        import pyarrow.feather as pf
    except ImportError:  # the av2 extra is not installed
        return None
    return pf


def av2_poses_file(logdir: str | Path) -> Path:
    """The file :func:`read_av2_poses` reads a log's poses from: ``city_SE3_egovehicle.feather`` where it exists
    and pyarrow (the ``av2`` extra) is installed, else ``derived/sweep_poses.json`` (the feather's name where
    neither can be read)."""
    logdir = Path(logdir)
    feather = logdir / "city_SE3_egovehicle.feather"
    if feather.is_file() and _pyarrow_feather() is not None:
        return feather
    derived = logdir / "derived" / "sweep_poses.json"
    return derived if derived.is_file() else feather


def read_av2_poses(logdir: str | Path) -> dict[int, np.ndarray]:
    """timestamp_ns -> 4x4 city_SE3_egovehicle of a log (feather, else derived JSON: :func:`av2_poses_file`)."""
    logdir = Path(logdir)
    feather = logdir / "city_SE3_egovehicle.feather"
    derived = logdir / "derived" / "sweep_poses.json"
    src = av2_poses_file(logdir)  # the one choice of the file, which the builder's errors name too
    pf = _pyarrow_feather() if src == feather and feather.is_file() else None
    if pf is not None:
        from ..lidar.io import read_feather_table

        t = read_feather_table(feather)
        need = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
        missing = [c for c in need if c not in t.column_names]
        if missing:
            raise InputError(f"missing column(s) {missing}", file=feather, key=missing[0])
        cols = {c: t.column(c).to_numpy() for c in need}
        _check_pose_columns(cols, feather)
        out = {}
        for i, ts in enumerate(cols["timestamp_ns"]):
            m = np.eye(4)
            try:
                m[:3, :3] = quaternion_matrix([cols["qw"][i], cols["qx"][i], cols["qy"][i], cols["qz"][i]])
            except ValueError:  # its one check: no length to normalise (the values are finite numbers, above)
                raise InputError(f"the pose of timestamp {int(ts)} has a zero quaternion: no rotation", file=feather,
                                 key="qw") from None
            m[:3, 3] = [cols["tx_m"][i], cols["ty_m"][i], cols["tz_m"][i]]
            out[int(ts)] = m
        return out
    if src == derived:
        d = load_json(derived, what="sweep poses")  # malformed, too deep, non-UTF-8: named
        try:
            out = {int(ts): np.asarray(v["city_SE3_egovehicle"], float) for ts, v in d["sweeps"].items()}
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InputError(f"cannot read sweep poses ({type(e).__name__}: {e})", file=derived) from None
        for ts, m in out.items():
            if m.shape != (4, 4) or not np.isfinite(m).all():
                raise InputError(f"must be a 4x4 matrix of finite numbers, got shape {m.shape}", file=derived,
                                 key=f"sweeps.{ts}.city_SE3_egovehicle")
        return out
    raise InputError("no ego poses: need city_SE3_egovehicle.feather (with pyarrow) or "
                     "derived/sweep_poses.json", file=feather)


def _check_pose_columns(cols: dict[str, np.ndarray], feather: Path) -> None:
    """Refuse a timestamp given twice (the last pose was taken: a truth moved 100 m, silently) and a pose value that
    is not a finite number (a traceback), naming the file, the timestamp and the column (a zero quaternion is
    quaternion_matrix's to find)."""
    ts = cols["timestamp_ns"]
    uniq, counts = np.unique(ts, return_counts=True)
    if (counts > 1).any():
        twice = int(uniq[counts > 1][0])
        raise InputError(f"{twice} has {int(counts[counts > 1][0])} poses: which one is meant cannot be told",
                         file=feather, key="timestamp_ns")
    for c in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"):
        v = np.asarray(cols[c])
        bad = ~np.isfinite(v.astype(float)) if v.dtype.kind in "iuf" else np.ones(len(v), bool)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"the pose of timestamp {int(ts[i])} is not a finite number ({v[i]!r})", file=feather,
                             key=c)


def av2_sweeps(logdir: str | Path) -> list[int]:
    """Timestamps (ns) of the log's lidar sweeps, ascending."""
    d = Path(logdir) / "sensors" / "lidar"
    if not d.is_dir():
        raise InputError("lidar sweep folder not found", file=d)
    ts = []
    for p in d.glob("*.feather"):
        try:
            ts.append(int(p.stem))
        except ValueError:
            raise InputError("sweep file name must be <timestamp_ns>.feather", file=p) from None
    if not ts:
        raise InputError("no lidar sweeps (*.feather)", file=d)
    return sorted(ts)


def _pose_at(poses: dict[int, np.ndarray], stamps: np.ndarray, ts: int, max_gap: int, file: Path) -> np.ndarray:
    """The pose of sweep ``ts``: its own, else the nearest within ``max_gap`` ns; else an error naming ``file``,
    the file the poses were read from (:func:`av2_poses_file`), and its timestamps' key."""
    if ts in poses:
        return poses[ts]
    i = int(np.argmin(np.abs(stamps - ts)))
    if abs(int(stamps[i]) - ts) > max_gap:
        raise InputError(f"no ego pose within {max_gap / 1e6:.0f} ms of sweep {ts}", file=file,
                         key="timestamp_ns" if file.suffix == ".feather" else "sweeps")
    return poses[int(stamps[i])]


def build_av2(logdir, out, *, seed: int = 0, resolution: float = 0.5, window_m: float = 500.0,
              max_offset_m: float = 200.0, query_m: float = QUERY_M, history: int = 1, lidar: str = "feather",
              copy_sensors: bool = False, max_pose_gap_ns: int = 50_000_000, overwrite: bool = False,
              progress: Callable[[int], None] | None = None) -> BuildSummary:
    """Write every lidar sweep of an Argoverse 2 log as a format-v1 sample.

    Parameters
    ----------
    logdir : the log folder.
    out : dataset folder.
    lidar : "feather" (the raw sweep) or "derived" (``derived/<ts>.npz``).
    history : previous sweeps per sample: ground-truth query frames at their poses (``history``) and the
        sweeps (``sensors.lidar_history``).
    copy_sensors : copy instead of symlink.
    """
    logdir, out = Path(logdir), Path(out)
    if lidar not in ("feather", "derived"):
        raise ValueError(f"lidar must be 'feather' or 'derived', got {lidar!r}")
    maps = sorted((logdir / "map").glob("log_map_archive_*.json"))
    if not maps:
        raise InputError("no map/log_map_archive_*.json in the log", file=logdir / "map")
    if len(maps) > 1:  # the first by name was taken, the other unread: a log has one map, only the user knows which
        raise InputError(f"{len(maps)} map archives in the log ({', '.join(m.name for m in maps)}): an Argoverse 2 "
                         f"log has one; move the other log's out", file=logdir / "map")
    vmap = read_av2_map(maps[0])
    poses = read_av2_poses(logdir)
    poses_file = av2_poses_file(logdir)  # the one read: the derived JSON where pyarrow is missing
    stamps = np.array(sorted(poses), np.int64)
    sweeps = av2_sweeps(logdir)
    qframe = EgoFrame.square(query_m, resolution)
    log = logdir.name
    with DatasetWriter(out, classes=CLASSES, grid_cells=10, overwrite=overwrite,
                       allow_outside_paths=not copy_sensors) as w:  # symlinked sensors
        store = MapStore(w, vmap, name=log, resolution=resolution, window_m=window_m, mode="shared")
        atomic_write_text(out / "av2.json", json.dumps({
            "generator": "bevclassic.builders.build_av2", "log": str(logdir), "map": str(maps[0]),
            "seed": seed, "lidar": lidar, "resolution": resolution, "window_m": window_m,
            "max_offset_m": max_offset_m, "query_m": query_m, "history": history}, indent=2) + "\n")
        done: list[tuple[Pose2D, dict]] = []  # the sweeps written so far: pose, sensors record
        for i, ts in enumerate(sweeps):
            T = _pose_at(poses, stamps, ts, max_pose_gap_ns, poses_file)
            pose = Pose2D.from_matrix(T)
            sid = f"{log}_{ts}"
            check_inside(pose, store.bounds, f"sweep {ts}: the ego pose", file=poses_file,
                         key="tx_m" if poses_file.suffix == ".feather" else f"sweeps.{ts}.city_SE3_egovehicle",
                         hint="another log's map?")
            window = perturbed_window(pose.xy, sample_rng(seed, i), map_bounds=store.bounds,
                                      window_m=window_m, max_offset_m=max_offset_m, resolution=resolution)
            map_rel, _ = store.map_for(sid, window)
            if lidar == "feather":
                src, fmt = logdir / "sensors" / "lidar" / f"{ts}.feather", "feather"
            else:
                src, fmt = logdir / "derived" / f"{ts}.npz", "npz"
            rel = f"sensors/{log}/{src.name}"
            link_sensor(src, out / rel, copy_sensors, what="sweep file")
            qrel, qvrel = w.write_query(sid, store.query(pose, qframe), write_valid=True)
            hist, sweeps_before = [], []
            record = {"lidar": rel, "lidar_format": fmt, "T_ego_lidar": np.eye(4).tolist()}
            for j, (hp, hrec) in enumerate(done[-history:] if history > 0 else []):
                hrel, hvrel = w.write_query(f"{sid}_h{j}", store.query(hp, qframe), write_valid=True)
                rel_pose = pose.inverse() @ hp
                hist.append(HistoryFrame(hrel, rel_pose, hvrel))
                sweeps_before.append(dict(hrec, rel_pose=rel_pose.to_dict()))
            sensors = dict(record, lidar_history=sweeps_before) if sweeps_before else record
            w.add_sample(Sample(id=sid, map=map_rel, window=window, pose=pose, query=qrel,
                                query_resolution_m=resolution, history=tuple(hist),
                                context={"night": False, "rain": False}, sensors=sensors,
                                query_valid=qvrel, extra={"log": log, "timestamp_ns": ts,
                                                          "city_SE3_egovehicle": np.asarray(T).tolist()}))
            done.append((pose, record))
            if progress is not None:
                progress(1)
    return BuildSummary(out, len(sweeps), store.n_maps, store.mode)
