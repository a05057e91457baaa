"""A multi-beam lidar ray-cast against a synthetic town (:class:`~bevclassic.synth.Town`).

Every beam (elevation) x azimuth ray is marched from the sensor through the town's
height fields: it stops at the first sample below the ground surface (road,
0.15 m curbs and raised sidewalks, smooth terrain) or inside an obstacle column
(buildings, parked vehicles, poles), so curbs, occlusion and the ring pattern are
those of a real spinning lidar. Intensity depends on the surface (paint bright,
asphalt dark, concrete medium), on a per-laser gain and on range, so the
per-laser normalisation of the front end is exercised. Rain drops returns
(more at long range), damps intensity and adds a few spurious near returns.

Points are returned in the ego frame (x forward, y left, z up; z = 0 on the ground
under the vehicle), with ``ring`` = beam index and the sensor origin recorded.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..geometry import Pose2D
from .io import PointCloud

__all__ = ["SimLidarConfig", "simulate_sweep", "write_sensor_files", "sensor_record"]


@dataclass
class SimLidarConfig:
    """Sensor model of :func:`simulate_sweep` (defaults: a 32-beam roof lidar)."""

    n_beams: int = 32
    min_elevation_deg: float = -30.0
    max_elevation_deg: float = 10.0
    azimuth_step_deg: float = 0.3
    sensor_height_m: float = 1.8
    max_range_m: float = 80.0
    min_range_m: float = 1.0
    #: ray-marching step, metres (half a town pixel at 0.5 m/px)
    march_step_m: float = 0.25
    range_noise_m: float = 0.02
    #: per-laser gain spread (uniform in 1 +- this)
    gain_spread: float = 0.3
    #: mean intensity per surface (0-255 scale)
    intensity_paint: float = 70.0
    intensity_asphalt: float = 9.0
    intensity_concrete: float = 22.0
    intensity_terrain: float = 15.0
    intensity_obstacle: float = 30.0
    #: dropout in dry conditions, and the rain model
    dropout: float = 0.02
    rain_dropout: float = 0.25
    rain_dropout_per_m: float = 0.004
    rain_intensity_factor: float = 0.6
    rain_clutter: float = 0.003

    @classmethod
    def hdl64(cls) -> "SimLidarConfig":
        """A 64-beam sensor like a Velodyne HDL-64E (KITTI) or the two stacked 32-beam
        units of Argoverse 2: -24.9..+2 deg (0.43 deg between beams), 0.2 deg azimuth
        (~110k returns per sweep, as the real AV2 sweeps). The default is a 32-beam
        HDL-32E like nuScenes' (-30..+10 deg, 1.3 deg between beams)."""
        return cls(n_beams=64, min_elevation_deg=-24.9, max_elevation_deg=2.0, azimuth_step_deg=0.2)


def simulate_sweep(town, pose: Pose2D, *, rain: bool = False, rng: np.random.Generator | None = None,
                   config: SimLidarConfig | None = None) -> PointCloud:
    """Simulate one lidar sweep of a vehicle at ``pose`` in ``town``.

    Parameters
    ----------
    town : bevclassic.synth.Town
        Needs ``frame``, ``ground_height``, ``obstacle_height``, ``paint`` and ``map``.
    pose : Pose2D
        Ego pose in the town's world frame.
    rain : bool
        Rain model: dropout growing with range, damped intensity, spurious near returns.
    rng : numpy Generator
        Noise source (required for reproducibility; a fixed seed when omitted).
    config : SimLidarConfig

    Returns
    -------
    PointCloud
        Ego frame, intensity 0-255 (float32), ring = beam index, origins = the sensor.
    """
    cfg = config or SimLidarConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    frame = town.frame
    ground = np.asarray(town.ground_height, np.float32)
    obst = np.asarray(town.obstacle_height, np.float32)
    g0 = float(frame.lookup(ground, np.array([[pose.x, pose.y]]), 0.0)[0])
    zs = cfg.sensor_height_m  # sensor height above the ground under the vehicle (ego z = 0 there)

    elev = np.radians(np.linspace(cfg.min_elevation_deg, cfg.max_elevation_deg, cfg.n_beams))
    az = np.radians(np.arange(0.0, 360.0, cfg.azimuth_step_deg))
    ranges = np.arange(cfg.min_range_m, cfg.max_range_m, cfg.march_step_m, dtype=np.float32)
    ca, sa = np.cos(az + pose.yaw), np.sin(az + pose.yaw)
    # world xy of every (azimuth, range) sample: shared by all beams
    wx = pose.x + ca[:, None] * ranges[None, :]
    wy = pose.y + sa[:, None] * ranges[None, :]
    wxy = np.stack([wx, wy], -1)
    g = frame.lookup(ground, wxy, np.nan) - g0  # (A, R) ground, relative to the ego ground
    top = g + frame.lookup(obst, wxy, 0.0)
    gain = 1.0 + rng.uniform(-cfg.gain_spread, cfg.gain_spread, cfg.n_beams)

    pts, rings, hit_top = [], [], []
    A = len(az)
    for b, e in enumerate(elev):
        z = zs + ranges * np.tan(e)  # (R,)
        below_ground = z[None, :] <= g
        in_obst = (z[None, :] <= top) & ~below_ground
        hit = below_ground | in_obst
        hit &= np.isfinite(g)
        any_hit = hit.any(1)
        k = np.where(any_hit, hit.argmax(1), 0)
        a_idx = np.flatnonzero(any_hit)
        k = k[a_idx]
        r = ranges[k].astype(np.float64)
        ground_hit = below_ground[a_idx, k]
        # sub-step crossing of the ground surface (linear between the last two samples)
        kp = np.maximum(k - 1, 0)
        f0 = z[kp] - g[a_idx, kp]
        f1 = z[k] - g[a_idx, k]
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.clip(np.nan_to_num(f0 / (f0 - f1), nan=1.0), 0.0, 1.0)
        r_ground = ranges[kp] + t * (ranges[k] - ranges[kp])
        r = np.where(ground_hit & (k > 0), r_ground, r)
        r = r + rng.normal(0.0, cfg.range_noise_m, len(r))
        zz = zs + r * np.tan(e)
        x = np.cos(az[a_idx]) * r
        y = np.sin(az[a_idx]) * r
        pts.append(np.stack([x, y, zz], 1))
        rings.append(np.full(len(r), b, np.int16))
        hit_top.append(~ground_hit)
    xyz = np.concatenate(pts) if pts else np.zeros((0, 3))
    ring = np.concatenate(rings) if rings else np.zeros(0, np.int16)
    is_obst = np.concatenate(hit_top).astype(bool) if hit_top else np.zeros(0, bool)

    # surface material at each hit -> intensity
    world = pose.transform(xyz[:, :2])
    paint = frame.lookup(np.asarray(town.paint, bool), world, False)
    cls = town.map.classes
    walk = frame.lookup(town.map.layers[cls.index("walkway")], world, False) if "walkway" in cls else 0
    road = frame.lookup(town.map.layers[cls.index("drivable_area")], world, False)
    base = np.where(road, cfg.intensity_asphalt, np.where(walk, cfg.intensity_concrete, cfg.intensity_terrain))
    base = np.where(paint, cfg.intensity_paint, base)
    base = np.where(is_obst, cfg.intensity_obstacle, base)
    rr = np.hypot(xyz[:, 0], xyz[:, 1])
    inten = base * gain[ring] * (1.0 - 0.004 * rr) * rng.lognormal(0.0, 0.25, len(base))

    keep_p = np.full(len(xyz), 1.0 - cfg.dropout)
    if rain:
        keep_p -= cfg.rain_dropout + cfg.rain_dropout_per_m * rr
        inten = inten * cfg.rain_intensity_factor
    keep = rng.random(len(xyz)) < keep_p
    xyz, inten, ring = xyz[keep], inten[keep], ring[keep]
    if rain and cfg.rain_clutter > 0:
        n_c = rng.binomial(A * cfg.n_beams, cfg.rain_clutter)
        r_c = rng.uniform(1.5, 12.0, n_c)
        a_c = rng.uniform(0, 2 * np.pi, n_c)
        b_c = rng.integers(0, cfg.n_beams, n_c)
        z_c = zs + r_c * np.tan(elev[b_c])
        xyz = np.concatenate([xyz, np.stack([r_c * np.cos(a_c), r_c * np.sin(a_c), z_c], 1)])
        inten = np.concatenate([inten, rng.uniform(0, 5, n_c)])
        ring = np.concatenate([ring, b_c.astype(np.int16)])
    inten = np.clip(inten, 0, 255)
    return PointCloud(xyz.astype(np.float32), inten.astype(np.float32), ring, 0, None,
                      np.array([[0.0, 0.0, zs]]))


def sensor_record(rel_path: str) -> dict:
    """The ``sensors`` entry of a sample for a simulated sweep stored at ``rel_path``."""
    return {"lidar": rel_path, "lidar_format": "npy", "T_ego_lidar": np.eye(4).tolist()}


def _save_npy(path: Path, cloud: PointCloud) -> None:
    inten = cloud.intensity if cloud.intensity is not None else np.zeros(len(cloud), np.float32)
    ring = cloud.ring if cloud.ring is not None else np.zeros(len(cloud), np.int16)
    arr = np.c_[cloud.xyz, inten, ring.astype(np.float32)].astype(np.float32)
    from .._io import atomic_writer

    path.parent.mkdir(parents=True, exist_ok=True)
    # streamed through the library's one atomic writer (no second copy of the ~2 MB sweep in memory): a fixed
    # temp name let two writers of one sweep collide, and a failed save left the temp file; no fsync, as the
    # dataset's other files (raster.write_image)
    with atomic_writer(path, sync=False) as f:
        np.save(f, arr)


def write_sensor_files(root: str | Path, name: str, cloud: PointCloud, *,
                       history: Sequence[tuple[PointCloud, Pose2D]] = ()) -> dict:
    """Store a simulated sweep (and earlier sweeps) under ``root/sensors/`` as ``.npy``.

    Parameters
    ----------
    root : path-like
        The dataset folder.
    name : str
        File stem (the sample id), e.g. ``"town0_0007"``.
    cloud : PointCloud
        The current sweep, ego frame.
    history : sequence of (PointCloud, Pose2D)
        Earlier sweeps, oldest first, each in its own ego frame with its pose relative
        to the current ego frame (as ``Sample.history``).

    Returns
    -------
    dict
        The sample's ``sensors`` object: ``lidar``, ``lidar_format: "npy"``,
        ``T_ego_lidar`` (identity: points are stored in the ego frame) and, with
        history, ``lidar_history``: ``[{lidar, lidar_format, T_ego_lidar, rel_pose}]``.
    """
    root = Path(root)
    rel = f"sensors/{name}_lidar.npy"
    _save_npy(root / rel, cloud)
    rec = sensor_record(rel)
    if history:
        hist = []
        for j, (c, rel_pose) in enumerate(history):
            rel_j = f"sensors/{name}_lidar_h{j}.npy"
            _save_npy(root / rel_j, c)
            hist.append(dict(sensor_record(rel_j), rel_pose=rel_pose.to_dict()))
        rec["lidar_history"] = hist
    return rec
