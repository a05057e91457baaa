"""Checks of a vector map against real sensor data: do ground points fall on the road?

A map is only useful for localization when it lines up with what the sensors see.
These functions put the lidar ground points of a real sweep into the map frame with
the ground-truth pose and measure the fraction that lands on a class
(:func:`fraction_on_class`). Loaders for the two real formats in the project's data
folder:

* :func:`av2_ground_points`: an Argoverse 2 sweep (``derived/<ts>.npz``); ground =
  the sweep's ``is_ground`` flag when present, else points within ``tol_m`` of the
  log's ground-height surface (``map/*ground_height_surface*.npy`` with its
  ``*Sim2_city.json``: raster = s * (R @ city_xy + t)), which agrees with ``is_ground``
  on ~99.5 % of the labelled sweep's points;
* :func:`nuscenes_ground_points`: a nuScenes keyframe (``*.pcd.bin`` + ``calib_pose.json``
  with ``lidar2ego`` and ``ego2global``); ground = ``|z_ego| < tol_m`` (the ego origin
  sits on the ground under the rear axle).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._io import SMALL_JSON_BYTES, load_json
from ..errors import InputError
from .model import VectorMap
from .rasterize import map_frame_for, rasterize

__all__ = ["fraction_on_class", "av2_ground_points", "nuscenes_ground_points"]


def fraction_on_class(xy: np.ndarray, vmap: VectorMap, cls: str = "drivable_area", *,
                      resolution: float = 0.25) -> float:
    """Fraction of world points (N, 2) that fall on ``cls`` of the rasterized map."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    if len(xy) == 0:
        raise InputError("no points to check")
    frame = map_frame_for((xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max()), resolution,
                          margin_m=1.0)
    layer = rasterize(vmap, frame, classes=(cls,)).layers[0]
    rc = frame.rowcol(xy)
    return float(layer[rc[:, 0], rc[:, 1]].mean())


def _labels(path: Path, name: str, n: int) -> np.ndarray | None:
    """Array ``name`` of the sweep archive ``path`` as n bools, or None when it is missing or has another
    length (its size is checked from the zip directory before it is read: the point cap covers only the
    arrays the point reader knows)."""
    with np.load(path, allow_pickle=False) as z:
        if name not in z.files or z.zip.getinfo(name + ".npy").file_size > 8 * n + 4096:
            return None
        flags = np.asarray(z[name]).reshape(-1)
    return flags.astype(bool) if len(flags) == n else None


def av2_ground_points(logdir: str | Path, timestamp_ns: int, *, tol_m: float = 0.3,
                      max_range_m: float = 50.0, use_labels: bool = True) -> tuple[np.ndarray, np.ndarray, str]:
    """Ground points of an AV2 sweep in the city frame.

    Returns
    -------
    xy : (N, 2) city metres of the ground points within ``max_range_m`` of the ego vehicle.
    T : (4, 4) city_SE3_egovehicle of the sweep.
    how : "is_ground" or "ground-height surface".
    """
    from ..builders.av2 import read_av2_poses
    from ..lidar.io import read_point_cloud

    logdir = Path(logdir)
    path = logdir / "derived" / f"{timestamp_ns}.npz"
    # the one point reader: its point cap ($BEVCLASSIC_MAX_POINTS) holds before the arrays are read
    cloud = read_point_cloud(path, "npz", min_points=1)
    xyz = cloud.xyz.astype(float)
    poses = read_av2_poses(logdir)
    if int(timestamp_ns) not in poses:
        raise InputError(f"no ego pose at {timestamp_ns}", file=logdir / "city_SE3_egovehicle.feather")
    T = poses[int(timestamp_ns)]
    city = xyz @ T[:3, :3].T + T[:3, 3]
    near = np.linalg.norm(xyz[:, :2], axis=1) <= max_range_m
    # the labels line up with the points only when the reader dropped no (NaN) row
    labels = _labels(path, "is_ground", len(xyz)) if use_labels and cloud.n_dropped == 0 else None
    if labels is not None:
        ground, how = labels, "is_ground"
    else:
        ground, how = _near_ground_surface(logdir, city, tol_m), "ground-height surface"
    return city[ground & near, :2], T, how


def _near_ground_surface(logdir: Path, city: np.ndarray, tol_m: float) -> np.ndarray:
    heights = sorted((logdir / "map").glob("*ground_height_surface*.npy"))
    sims = sorted((logdir / "map").glob("*Sim2_city.json"))
    if not heights or not sims:
        raise InputError("no ground-height surface (*ground_height_surface*.npy + *Sim2_city.json)",
                         file=logdir / "map")
    from ..lidar.io import npy_header_shape
    from ..raster import check_raster_size

    # its header's shape first: a corrupt header asking for GBs is refused before anything is read
    try:
        with open(heights[0], "rb") as f:
            shape = npy_header_shape(f)
    except ValueError as e:
        raise InputError(f"not a NumPy .npy file ({e})", file=heights[0]) from None
    if len(shape) != 2:
        raise InputError(f"a ground-height surface is one 2-D array, got shape {shape}", file=heights[0])
    check_raster_size(shape, 1, 8.0, what="ground-height surface", file=heights[0])
    gh = np.load(heights[0], allow_pickle=False).astype(float)
    sim = load_json(sims[0], what="Sim2 file", max_bytes=SMALL_JSON_BYTES)  # malformed, a key twice: located
    R = np.asarray(sim["R"], float).reshape(2, 2)
    uv = float(sim["s"]) * (city[:, :2] @ R.T + np.asarray(sim["t"], float))
    c, r = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (r >= 0) & (r < gh.shape[0]) & (c >= 0) & (c < gh.shape[1])
    out = np.zeros(len(city), bool)
    h = gh[r[ok], c[ok]]
    out[ok] = np.isfinite(h) & (np.abs(city[ok, 2] - h) < tol_m)
    return out


def nuscenes_ground_points(sample_dir: str | Path, *, tol_m: float = 0.1,
                           max_range_m: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Ground points of the nuScenes keyframe in ``sample_dir`` in the global (map) frame.

    Returns
    -------
    xy : (N, 2) map metres; T : (4, 4) ego2global.
    """
    sample_dir = Path(sample_dir)
    cp_path = sample_dir / "calib_pose.json"
    if not cp_path.is_file():
        raise InputError("calib_pose.json not found", file=cp_path)
    cp = load_json(cp_path, what="calibration file", max_bytes=SMALL_JSON_BYTES)
    try:
        L = np.asarray(cp["lidar"]["lidar2ego"], float)
        E = np.asarray(cp["ego2global"], float)
        fname = cp["lidar"]["file"]
        nfeat = int(cp["lidar"].get("num_pts_feats", 5))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"missing key {e}", file=cp_path) from None
    fmt = {5: "nuscenes_bin", 4: "kitti_bin"}.get(nfeat)
    if fmt is None:
        raise InputError(f"num_pts_feats {nfeat}: a lidar .bin record holds 5 (nuScenes) or 4 (KITTI) floats",
                         file=cp_path, key="lidar.num_pts_feats")
    from ..lidar.io import read_point_cloud

    # the one point reader: its point cap ($BEVCLASSIC_MAX_POINTS) and record checks hold before the file is read
    pts = read_point_cloud(sample_dir / fname, fmt, min_points=1).xyz.astype(float)
    ego = pts @ L[:3, :3].T + L[:3, 3]
    keep = (np.abs(ego[:, 2]) < tol_m) & (np.linalg.norm(ego[:, :2], axis=1) <= max_range_m)
    world = ego[keep] @ E[:3, :3].T + E[:3, 3]
    return world[:, :2], E
