"""Write a synthetic-town dataset in format v1.

One dataset holds one town map (``maps/town.png``) and ``samples`` samples. Sample
``i`` draws everything from :func:`bevclassic.synth.search_window.sample_rng` ``(seed, i)``
streams, so it is identical whatever the number of samples:

* ``pose``: :func:`~bevclassic.synth.poses.sample_drive_pose` (on a road inside the
  map, heading along it); query pixels that fall past the map edge are unknown;
* ``window``: :func:`~bevclassic.synth.search_window.perturbed_window` (paper protocol: truth
  uniform within +-200 m of the window centre, shifted to lie inside the map);
* ``context``: ``night`` with probability 0.2 and ``rain`` with probability 0.2,
  independently; they make the corruption harder (see
  :func:`~bevclassic.synth.corrupt.for_context`);
* ``query`` + ``query_valid``: the ground truth rendered from the map at the pose
  (200 x 200 px at 0.5 m/px), corrupted at ``level``;
* ``history`` (``frames > 1``): the ``frames - 1`` earlier frames
  ``step_m`` = 5 m apart along the road (:func:`~bevclassic.synth.poses.trajectory_back`),
  oldest first, each corrupted independently, with odometry ``rel_pose`` drifted by
  :class:`~bevclassic.synth.poses.OdometryNoise` (1.5 % of distance per axis and
  0.2 deg per step);
* ``sensors`` (optional): ``"lidar"`` calls ``bevclassic.lidar.simulate_sweep`` and
  stores ``sensors/<id>_lidar.bin`` in the ego frame (``nuscenes_bin``: float32 x, y,
  z, intensity, ring; ``kitti_bin`` when the simulator gives no ring) and, with ``frames > 1``, one sweep
  at each history pose as ``sensors.lidar_history`` (``sensors/<id>_lidar_h<j>.bin``, oldest first, with
  the history's drifted odometry as ``rel_pose``), which the ``lidar`` segmenter accumulates;
  ``"camera"`` calls ``bevclassic.camera.simulate.simulate_cameras`` and stores the shots with
  ``bevclassic.camera.simulate.write_camera_files`` (JPEGs + K, T_ego_cam).

A ``synth.json`` next to ``dataset.json`` records the generator settings, so any
dataset can be regenerated exactly.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .._checks import is_finite_number
from .._io import atomic_write_text
from ..dataset import DatasetWriter, HistoryFrame, Sample
from ..errors import MissingExtraError
from ..geometry import EgoFrame
from .search_window import PAPER_MAX_OFFSET_M, perturbed_window, sample_rng
from ..raster import CLASSES
from .corrupt import LEVELS, CorruptionLevel, corrupt, for_context
from .poses import OdometryNoise, odometry_rel_poses, sample_drive_pose, trajectory_back
from .town import STYLES, Town, make_town

__all__ = ["write_dataset", "check_window", "SynthSummary", "NIGHT_PROB", "RAIN_PROB", "SENSORS", "MAX_SEED"]

NIGHT_PROB = 0.2
RAIN_PROB = 0.2
SENSORS = ("lidar", "camera")
#: the largest seed: its sample ids name files (``queries/synth<seed>_00000_h0_valid.png``), and a seed of 250
#: digits failed after the town was built, "could not write ..." (ENAMETOOLONG)
MAX_SEED = 2 ** 64 - 1

# sub-streams of sample_rng(seed, i, stream=...)
# (the history sweeps have their own, so a dataset's current sweeps and cameras are those of frames=1)
_POSE, _CORRUPT, _HISTORY, _SENSOR, _LIDAR_HISTORY = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class SynthSummary:
    """What :func:`write_dataset` wrote."""

    root: Path
    samples: int
    map: str
    level: str
    frames: int
    night: int
    rain: int
    town: Town


def _lidar_hook():
    try:
        from ..lidar import simulate_sweep
    except (ImportError, AttributeError) as e:
        raise MissingExtraError("sensors=('lidar',) needs bevclassic.lidar.simulate_sweep, which could not "
                                f"be imported ({e})") from e
    return simulate_sweep


def _write_sweep(out: Path, rel: str, cloud) -> dict:
    """Store ``cloud`` (ego frame) at ``out / rel`` as float32 records; its ``sensors`` keys."""
    (out / rel).parent.mkdir(parents=True, exist_ok=True)
    n = len(cloud.xyz)
    inten = cloud.intensity if cloud.intensity is not None else np.zeros(n)
    cols = [np.asarray(cloud.xyz, np.float32), np.asarray(inten, np.float32)[:, None]]
    fmt = "kitti_bin"
    if cloud.ring is not None:
        cols.append(np.asarray(cloud.ring, np.float32)[:, None])
        fmt = "nuscenes_bin"
    np.concatenate(cols, 1).astype("<f4").tofile(out / rel)
    return {"lidar": rel, "lidar_format": fmt, "T_ego_lidar": np.eye(4).tolist()}


def _camera_hook():
    try:
        from ..camera.simulate import simulate_cameras, write_camera_files
    except (ImportError, AttributeError) as e:
        raise MissingExtraError("sensors=('camera',) needs bevclassic.camera.simulate.simulate_cameras, "
                                f"which could not be imported ({e})") from e
    return simulate_cameras, write_camera_files


def _is_whole(v) -> bool:
    """An integer, numpy's too (a seed or count computed with numpy); a bool is none."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def check_window(window_m, *, extent_m: tuple[float, float], resolution: float = 0.5, name: str = "window_m") -> None:
    """Refuse a search window (:func:`~bevclassic.synth.search_window.perturbed_window`) that no sample can draw:
    not a whole number of ``resolution`` pixels, no wider than twice the paper's position error (the truth lies
    up to that far from its centre), or wider than the town's ``extent_m`` (x, y). ValueError naming the window
    ``name`` (``bevclassic synth`` checks its ``--window`` with it before the town is built)."""
    if not is_finite_number(window_m, positive=True):
        raise ValueError(f"{name} must be a positive number of metres, got {window_m!r:.40}")
    try:
        EgoFrame.square(float(window_m), resolution)
    except ValueError:
        raise ValueError(f"{name} {window_m:g} m is not a whole number of the town's {resolution:g} m pixels") from None
    if window_m <= 2 * PAPER_MAX_OFFSET_M:
        raise ValueError(f"{name} {window_m:g} m must be wider than twice the position error of +-"
                         f"{PAPER_MAX_OFFSET_M:g} m (the truth would fall outside the window)")
    if window_m > min(extent_m) + 1e-9:
        raise ValueError(f"{name} {window_m:g} m is larger than the town ({extent_m[0]:g} m x {extent_m[1]:g} m)")


def write_dataset(out, *, seed: int, samples: int, level="noisy", frames: int = 1,
                  sensors: Sequence[str] = (), town_size_m: float = 1000.0, window_m: float = 500.0,
                  style: str = "organic", query_m: float = 100.0, resolution: float = 0.5,
                  step_m: float = 5.0, overwrite: bool = False, town: Town | None = None,
                  progress: Callable[[int], None] | None = None) -> SynthSummary:
    """Write a synthetic dataset in format v1 (see the module docstring).

    Parameters
    ----------
    out : path
        Dataset folder (created).
    seed : int
        Town and sample seed.
    samples : int
        Number of samples (>= 1).
    level : {"clean", "noisy", "hard"} or CorruptionLevel
        Perception corruption of the queries.
    frames : int
        Frames per sample: 1 = no history, K > 1 = K - 1 history frames.
    sensors : sequence of {"lidar", "camera"}
        Also simulate raw sensor data (needs those modules).
    town_size_m, style : town size and style (:func:`~bevclassic.synth.make_town`).
    window_m : float
        Search window edge (paper: 500 m); grid of 10 x 10 cells.
    query_m, resolution : query extent (metres) and metres per pixel of map and queries.
    step_m : float
        Distance between history frames, metres.
    overwrite : bool
        Replace an existing dataset in ``out``.
    town : Town, optional
        Use this (already generated) town instead of ``make_town(seed, size_m=town_size_m,
        style=style)``; ``town_size_m`` and ``style`` are then ignored.
    progress : callable, optional
        Called with 1 after each sample (e.g. ``tqdm.update``).

    Returns
    -------
    SynthSummary
    """
    if not _is_whole(seed) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed must be an integer in 0..{MAX_SEED} (2**64 - 1), got {seed!r:.40}")
    if not _is_whole(samples) or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples!r}")
    if not _is_whole(frames) or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames!r}")
    # numpy's integers as the Python ints they are: synth.json wrote np.int64(7) as the string "7"
    seed, samples, frames = int(seed), int(samples), int(frames)
    lv = level if isinstance(level, CorruptionLevel) else LEVELS.get(level)
    if lv is None:
        raise ValueError(f"unknown level {level!r}; choose one of {sorted(LEVELS)}")
    sensors = tuple(sensors)
    bad = [s for s in sensors if s not in SENSORS]
    if bad:
        raise ValueError(f"unknown sensors {bad}; choose from {list(SENSORS)}")
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    lidar = _lidar_hook() if "lidar" in sensors else None
    camera = _camera_hook() if "camera" in sensors else None
    out = Path(out)
    town = town if town is not None else make_town(seed, size_m=town_size_m, resolution=resolution, style=style)
    x0, y0, x1, y1 = town.bounds
    # before anything is written: the first sample's window failed
    check_window(window_m, extent_m=(x1 - x0, y1 - y0), resolution=resolution)
    window_m = window_m.item() if isinstance(window_m, np.generic) else window_m  # (np.float32: no JSON)
    qframe = EgoFrame.square(query_m, resolution)
    odo = OdometryNoise()
    n_night = n_rain = 0
    with DatasetWriter(out, classes=CLASSES, grid_cells=10, overwrite=overwrite) as w:
        map_rel = w.add_map("town", town.map)
        atomic_write_text(out / "synth.json", json.dumps({
            "generator": "bevclassic.synth.write_dataset", "seed": seed, "samples": samples,
            "level": asdict(lv), "frames": frames, "sensors": list(sensors), "town_seed": town.seed,
            "town_size_m": town.bounds[2] - town.bounds[0], "window_m": window_m, "style": town.style,
            "query_m": query_m, "resolution": resolution,
            "step_m": step_m, "night_prob": NIGHT_PROB, "rain_prob": RAIN_PROB,
            "odometry": asdict(odo)}, indent=2, default=str) + "\n")
        for i in range(samples):
            sid = f"synth{seed}_{i:05d}"
            rng = sample_rng(seed, i, stream=_POSE)
            pose = sample_drive_pose(town, rng)
            window = perturbed_window(pose.xy, rng, map_bounds=town.bounds, window_m=window_m,
                                      resolution=resolution)
            night = bool(rng.random() < NIGHT_PROB)
            rain = bool(rng.random() < RAIN_PROB)
            n_night += night
            n_rain += rain
            ctx_level = for_context(lv, night=night, rain=rain)
            crng = sample_rng(seed, i, stream=_CORRUPT)
            q = corrupt(town.render(pose, qframe), ctx_level, crng)
            qrel, qvrel = w.write_query(sid, q, write_valid=True)
            history = []
            if frames > 1:
                hrng = sample_rng(seed, i, stream=_HISTORY)
                earlier = trajectory_back(town, pose, frames - 1, step_m, hrng)
                rel = odometry_rel_poses(pose, earlier, hrng, odo)
                for j, (p, rp) in enumerate(zip(earlier, rel)):
                    hq = corrupt(town.render(p, qframe), ctx_level, crng)
                    hrel, hvrel = w.write_query(f"{sid}_h{j}", hq, write_valid=True)
                    history.append(HistoryFrame(hrel, rp, hvrel))
            sensor_entry = None
            if sensors:
                srng = sample_rng(seed, i, stream=_SENSOR)
                sensor_entry = {}
                if lidar is not None:
                    sensor_entry.update(_write_sweep(out, f"sensors/{sid}_lidar.bin",
                                                     lidar(town, pose, rain=rain, rng=srng)))
                    if frames > 1:  # the history queries' earlier poses and drifted odometry
                        lrng = sample_rng(seed, i, stream=_LIDAR_HISTORY)
                        sensor_entry["lidar_history"] = [
                            dict(_write_sweep(out, f"sensors/{sid}_lidar_h{j}.bin",
                                              lidar(town, p, rain=rain, rng=lrng)), rel_pose=rp.to_dict())
                            for j, (p, rp) in enumerate(zip(earlier, rel))]
                if camera is not None:
                    simulate_cameras, write_camera_files = camera
                    shots = simulate_cameras(town, pose, night=night, rain=rain, rng=srng)
                    sensor_entry["cameras"] = write_camera_files(out, sid, shots)
            w.add_sample(Sample(id=sid, map=map_rel, window=window, pose=pose, query=qrel,
                                query_resolution_m=resolution, history=tuple(history),
                                context={"night": night, "rain": rain}, sensors=sensor_entry,
                                query_valid=qvrel))
            if progress is not None:
                progress(1)
    return SynthSummary(out, samples, map_rel, lv.name, frames, n_night, n_rain, town)
