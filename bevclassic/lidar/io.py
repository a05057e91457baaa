"""Point-cloud readers: every lidar format of the dataset document, into one typed cloud.

Formats (``sensors.lidar_format``):

* ``nuscenes_bin``: float32 records x, y, z, intensity, ring (``*.pcd.bin``).
* ``kitti_bin``: float32 records x, y, z, intensity (``*.bin``).
* ``npy``: an (N, >=3) array: x, y, z[, intensity[, ring]].
* ``npz``: arrays ``xyz`` (N, 3) with optional ``intensity`` and ``laser_number`` / ``ring``
  (the Argoverse 2 derived files), or a single (N, >=3) array ``points``.
* ``pcd`` / ``ply``: read with open3d (optional extra ``lidar``).
* ``feather``: an Argoverse 2 sweep (columns x, y, z, intensity, laser_number),
  read with pyarrow (optional extra ``av2``).

Bad input (missing file, empty cloud, a file whose size is not a whole number of
records, a cloud of NaNs) raises :class:`~bevclassic.errors.InputError` naming the file.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._optional import require
from ..errors import InputError

__all__ = ["PointCloud", "read_point_cloud", "guess_format", "LIDAR_FORMATS", "MIN_POINTS"]

LIDAR_FORMATS = ("nuscenes_bin", "kitti_bin", "npy", "npz", "pcd", "ply", "feather")
#: fewer finite points than this cannot support a ground estimate: an error, not a result
MIN_POINTS = 50
_RECORD_FLOATS = {"nuscenes_bin": 5, "kitti_bin": 4}


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A lidar sweep.

    Attributes
    ----------
    xyz : ndarray, (N, 3) float32
        Points, metres, in the frame named by the producer (sensor or ego frame).
    intensity : ndarray, (N,) float32 or None
        Return intensity in the sensor's own units (nuScenes 0-255, AV2 0-255, KITTI 0-1).
    ring : ndarray, (N,) int16 or None
        Laser (beam) index of each point, when the format carries it.
    n_dropped : int
        Non-finite rows removed when reading.
    sweep : ndarray, (N,) int16 or None
        Index of the sweep each point comes from (accumulated clouds).
    origins : ndarray, (S, 3) float64 or None
        Sensor position of each sweep in the cloud's frame (the rays start there).
    sweep_poses : ndarray, (S, 4, 4) float64 or None
        Each sweep's own ego frame in the cloud's frame (accumulated clouds), so a sweep
        can be moved back into its own frame.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    n_dropped: int = 0
    sweep: np.ndarray | None = None
    origins: np.ndarray | None = None
    sweep_poses: np.ndarray | None = None

    def __post_init__(self):
        xyz = np.asarray(self.xyz, np.float32)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz must be (N, 3), got shape {xyz.shape}")
        object.__setattr__(self, "xyz", xyz)
        n = len(xyz)
        if self.intensity is not None:
            inten = np.asarray(self.intensity, np.float32).reshape(-1)
            if len(inten) != n:
                raise ValueError(f"intensity has {len(inten)} values for {n} points")
            object.__setattr__(self, "intensity", inten)
        if self.ring is not None:
            ring = np.asarray(self.ring).reshape(-1).astype(np.int16)
            if len(ring) != n:
                raise ValueError(f"ring has {len(ring)} values for {n} points")
            object.__setattr__(self, "ring", ring)
        if self.sweep is not None:
            sw = np.asarray(self.sweep).reshape(-1).astype(np.int16)
            if len(sw) != n:
                raise ValueError(f"sweep has {len(sw)} values for {n} points")
            object.__setattr__(self, "sweep", sw)
        if self.origins is not None:
            org = np.asarray(self.origins, np.float64).reshape(-1, 3)
            object.__setattr__(self, "origins", org)
        if self.sweep_poses is not None:
            sp = np.asarray(self.sweep_poses, np.float64).reshape(-1, 4, 4)
            if not np.all(np.isfinite(sp)):
                raise ValueError("sweep_poses has NaN or inf entries")
            object.__setattr__(self, "sweep_poses", sp)

    def __len__(self) -> int:
        return len(self.xyz)

    def transformed(self, T: np.ndarray) -> "PointCloud":
        """The cloud with ``T`` (4x4, this frame -> target frame) applied to every point."""
        T = np.asarray(T, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T must be a finite 4x4 matrix, got shape {T.shape}")
        xyz = self.xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        # the sensor origin moves with the points (the origin of the source frame if unknown)
        org = self.origins if self.origins is not None else np.zeros((1, 3))
        org = org @ T[:3, :3].T + T[:3, 3]
        sp = None if self.sweep_poses is None else T[None] @ self.sweep_poses
        return PointCloud(xyz.astype(np.float32), self.intensity, self.ring, self.n_dropped,
                          self.sweep, org, sp)

    def subset(self, mask: np.ndarray) -> "PointCloud":
        return PointCloud(self.xyz[mask], None if self.intensity is None else self.intensity[mask],
                          None if self.ring is None else self.ring[mask], self.n_dropped,
                          None if self.sweep is None else self.sweep[mask], self.origins, self.sweep_poses)

    @staticmethod
    def concatenate(clouds: list["PointCloud"]) -> "PointCloud":
        """One cloud from several in the same frame (intensity/ring kept only if all have them)."""
        if not clouds:
            raise ValueError("no clouds to concatenate")
        xyz = np.concatenate([c.xyz for c in clouds])
        inten = (np.concatenate([c.intensity for c in clouds])
                 if all(c.intensity is not None for c in clouds) else None)
        ring = (np.concatenate([c.ring for c in clouds]) if all(c.ring is not None for c in clouds) else None)
        return PointCloud(xyz, inten, ring, sum(c.n_dropped for c in clouds))


def guess_format(path: str | Path) -> str:
    """The lidar format implied by a file name (``.pcd.bin`` -> nuscenes_bin, ``.bin`` -> kitti_bin ...)."""
    name = Path(path).name.lower()
    if name.endswith(".pcd.bin"):
        return "nuscenes_bin"
    suffix = Path(name).suffix.lstrip(".")
    table = {"bin": "kitti_bin", "npy": "npy", "npz": "npz", "pcd": "pcd", "ply": "ply",
             "feather": "feather"}
    if suffix not in table:
        raise InputError(f"cannot tell the lidar format from the file name; pass one of "
                         f"{list(LIDAR_FORMATS)}", file=path)
    return table[suffix]


def read_point_cloud(path: str | Path, fmt: str | None = None, *, T: np.ndarray | None = None,
                     min_points: int = MIN_POINTS) -> PointCloud:
    """Read a lidar sweep and optionally move it into another frame.

    Parameters
    ----------
    path : path-like
        The sweep file.
    fmt : str, optional
        One of :data:`LIDAR_FORMATS`; guessed from the file name when omitted.
    T : (4, 4) array, optional
        Sensor -> ego transform (the sample's ``T_ego_lidar``), applied after reading.
    min_points : int
        Fewer finite points than this is an error (nothing to build a BEV from).

    Returns
    -------
    PointCloud
        Non-finite rows are dropped and counted in ``n_dropped``.

    Raises
    ------
    InputError
        Missing or unreadable file, unknown format, wrong record size, too few finite points.
    """
    path = Path(path)
    fmt = fmt or guess_format(path)
    if fmt not in LIDAR_FORMATS:
        raise InputError(f"unknown lidar format {fmt!r}; expected one of {list(LIDAR_FORMATS)}",
                         file=path, key="lidar_format")
    if not path.is_file():
        raise InputError("lidar file not found", file=path)
    reader = {"nuscenes_bin": _read_bin, "kitti_bin": _read_bin, "npy": _read_npy, "npz": _read_npz,
              "pcd": _read_open3d, "ply": _read_open3d, "feather": _read_feather}[fmt]
    try:
        xyz, inten, ring = reader(path, fmt)
    except InputError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"cannot read as {fmt}: {exc}", file=path) from exc
    cloud = _clean(path, xyz, inten, ring, min_points)
    if T is not None:
        T = np.asarray(T, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"T_ego_lidar must be a finite 4x4 matrix, got shape {T.shape}",
                             file=path, key="T_ego_lidar")
        cloud = cloud.transformed(T)
    return cloud


def _clean(path, xyz, inten, ring, min_points) -> PointCloud:
    xyz = np.asarray(xyz, np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"expected (N, 3) point coordinates, got shape {xyz.shape}", file=path)
    n = len(xyz)
    if n == 0:
        raise InputError("the point cloud is empty", file=path)
    finite = np.all(np.isfinite(xyz), axis=1)
    if inten is not None:
        inten = np.asarray(inten, np.float64).reshape(-1)
        finite &= np.isfinite(inten)
    n_drop = int(n - finite.sum())
    if finite.sum() < min_points:
        raise InputError(f"only {int(finite.sum())} of {n} points are finite ({n_drop} rows with NaN/inf "
                         f"dropped); at least {min_points} are needed", file=path)
    return PointCloud(xyz[finite].astype(np.float32),
                      None if inten is None else inten[finite].astype(np.float32),
                      None if ring is None else np.asarray(ring).reshape(-1)[finite], n_drop)


def _columns(arr: np.ndarray, path) -> tuple:
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InputError(f"expected an (N, >=3) array of x, y, z[, intensity[, ring]], got shape "
                         f"{arr.shape}", file=path)
    inten = arr[:, 3] if arr.shape[1] >= 4 else None
    ring = arr[:, 4] if arr.shape[1] >= 5 else None
    if ring is not None and np.all(np.isfinite(ring)):
        ring = ring.astype(np.int64)
    else:
        ring = None
    return arr[:, :3], inten, ring


def _read_bin(path: Path, fmt: str):
    k = _RECORD_FLOATS[fmt]
    size = path.stat().st_size
    if size == 0:
        raise InputError("the point cloud is empty (0 bytes)", file=path)
    if size % (4 * k):
        raise InputError(f"file size {size} bytes is not a multiple of the {fmt} record size "
                         f"({k} x float32 = {4 * k} bytes); wrong --format?", file=path)
    arr = np.fromfile(path, dtype="<f4").reshape(-1, k)
    return _columns(arr, path)


def _read_npy(path: Path, fmt: str):
    arr = np.load(path, allow_pickle=False)
    return _columns(np.asarray(arr), path)


def _read_npz(path: Path, fmt: str):
    with np.load(path, allow_pickle=False) as z:
        keys = set(z.files)
        if "xyz" in keys:
            xyz = np.asarray(z["xyz"])
            if xyz.ndim != 2 or xyz.shape[1] != 3:
                raise InputError(f"array 'xyz' must be (N, 3), got shape {xyz.shape}", file=path, key="xyz")
            inten = np.asarray(z["intensity"]) if "intensity" in keys else None
            ring_key = "laser_number" if "laser_number" in keys else ("ring" if "ring" in keys else None)
            ring = np.asarray(z[ring_key]) if ring_key else None
            for name, a in (("intensity", inten), (ring_key, ring)):
                if a is not None and a.reshape(-1).shape[0] != len(xyz):
                    raise InputError(f"array '{name}' has {a.size} values for {len(xyz)} points",
                                     file=path, key=name)
            return xyz, inten, ring
        if "points" in keys:
            return _columns(np.asarray(z["points"]), path)
        raise InputError(f"expected arrays 'xyz' (+ intensity, laser_number) or 'points', found "
                         f"{sorted(keys)}", file=path)


def _read_open3d(path: Path, fmt: str):
    o3d = require("open3d")
    pcd = o3d.io.read_point_cloud(str(path), format=fmt)
    xyz = np.asarray(pcd.points)
    if len(xyz) == 0:
        raise InputError(f"the point cloud is empty (or not a readable .{fmt})", file=path)
    inten = None
    if pcd.has_colors():
        # open3d maps a scalar intensity field onto grey colours; keep it as intensity
        inten = np.asarray(pcd.colors)[:, 0] * 255.0
    return xyz, inten, None


def _read_feather(path: Path, fmt: str):
    feather = require("pyarrow.feather")
    table = feather.read_table(str(path))
    cols = set(table.column_names)
    missing = [c for c in ("x", "y", "z") if c not in cols]
    if missing:
        raise InputError(f"missing columns {missing} (found {sorted(cols)})", file=path)
    xyz = np.stack([table[c].to_numpy().astype(np.float64) for c in ("x", "y", "z")], 1)
    inten = table["intensity"].to_numpy().astype(np.float64) if "intensity" in cols else None
    ring = table["laser_number"].to_numpy() if "laser_number" in cols else None
    return xyz, inten, ring
