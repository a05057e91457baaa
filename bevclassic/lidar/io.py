"""Point-cloud readers: every lidar format of the dataset document, into one typed cloud.

Formats (``sensors.lidar_format``):

* ``nuscenes_bin``: float32 records x, y, z, intensity, ring (``*.pcd.bin``).
* ``kitti_bin``: float32 records x, y, z, intensity (``*.bin``).
* ``npy``: an (N, >=3) array: x, y, z[, intensity[, ring]]; or a structured array with fields ``x``,
  ``y``, ``z`` (and ``intensity`` / ``reflectance`` / ``i``, ``ring`` / ``laser_number``), as pypcd and
  ros_numpy save one.
* ``npz``: arrays ``xyz`` (N, 3) with optional ``intensity`` and ``laser_number`` / ``ring``
  (the Argoverse 2 derived files), or a single (N, >=3) array ``points``.
* ``pcd`` / ``ply``: read with open3d's tensor reader (optional extra ``lidar``), which keeps
  every field: ``intensity`` (or ``reflectance``, or ``i``) and ``ring`` (or ``laser_number``) are
  used, an ``rgb`` colour is not intensity. The header is checked against the data first
  (points declared vs present, SIZE/TYPE/COUNT vs record length).
* ``feather``: an Argoverse 2 sweep (columns x, y, z, intensity, laser_number),
  read with pyarrow (optional extra ``av2``).

Field, column and array names are matched regardless of case and of CloudCompare's ``scalar_`` prefix
(``Intensity``, ``scalar_Intensity``). Intensities outside 0..65535 are refused in every format.

Bad input (missing file, empty cloud, a file whose size is not a whole number of
records, a ``.bin`` whose values do not fit its format, e.g. nuScenes records read as KITTI,
a truncated ``.pcd``/``.ply``, a cloud of NaNs, a cloud mostly more than 500 m from the sensor: millimetres
or a world frame) raises :class:`~bevclassic.errors.InputError` naming the file.
So does a file that holds, or whose header promises, more than :func:`max_points` points
(``$BEVCLASSIC_MAX_POINTS``, default 50 million), said before any memory is allocated for them.
"""
from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._optional import require
from ..errors import InputError
from ..limits import Limit

__all__ = ["PointCloud", "read_point_cloud", "guess_format", "LIDAR_FORMATS", "MIN_POINTS", "MAX_POINTS_ENV",
           "DEFAULT_MAX_POINTS", "max_points", "set_max_points"]

LIDAR_FORMATS = ("nuscenes_bin", "kitti_bin", "npy", "npz", "pcd", "ply", "feather")
#: fewer finite points than this cannot support a ground estimate: an error, not a result
MIN_POINTS = 50
_RECORD_FLOATS = {"nuscenes_bin": 5, "kitti_bin": 4}
# value ranges a real sweep stays within (.bin records carry no header, so a wrong layout is
# seen only in its values): ranges of automotive lidars are < 300 m, intensities 0-1 (KITTI),
# 0-255 (nuScenes, AV2) or 16-bit (Ouster), lasers < 128
_MAX_COORD_M = 500.0
#: no lidar return lies this close to the sensor: byte-swapped float32 (denormals, ~1e-38 m) and a file of zeros do
_MIN_REACH_M = 1e-3
_MAX_INTENSITY = 65535.0
_MAX_RING = 127

# --- the one point-count guard ------------------------------------------------------------------
#: environment variable holding the most points one file may hold
MAX_POINTS_ENV = "BEVCLASSIC_MAX_POINTS"
#: default limit: a sweep of a 128-beam lidar holds ~260,000 points, ten accumulated ones a few
#: million; reading costs ~60 bytes a point at its peak (float64 copy, mask, float32 result), so
#: 50 million is ~3 GB, while a header promising 10^9 points (a corrupt or hostile file) is
#: refused before the reader allocates tens of GB
DEFAULT_MAX_POINTS = 50_000_000
#: values a row of a point array may hold (x, y, z and attributes) before an .npy/.npz array is
#: refused by its size alone (a (10, 10^9) array has few rows but is no cloud either)
_MAX_VALUES_PER_POINT = 16


def _valid_max_points(value, where: str) -> int:
    try:
        v = float(str(value).strip().replace("_", ""))  # 1e8 and 100_000_000 too
    except (TypeError, ValueError):
        v = float("nan")
    if not (math.isfinite(v) and v >= 1 and v == int(v)):
        raise InputError(f"the point-count limit must be a positive whole number, got {value!r}", key=where)
    return int(v)


_POINTS_LIMIT = Limit(MAX_POINTS_ENV, DEFAULT_MAX_POINTS, _valid_max_points)


def set_max_points(n: int | None) -> None:
    """Set the point-count limit of this process (None: back to the environment/default)."""
    _POINTS_LIMIT.set(n, "max_points")


def max_points() -> int:
    """The limit in force: :func:`set_max_points`, else ``$BEVCLASSIC_MAX_POINTS``, else
    :data:`DEFAULT_MAX_POINTS`."""
    return _POINTS_LIMIT.get()


def _check_points(n: int, path, field: str, *, line: int | None = None, values: int | None = None) -> None:
    """Refuse, before reading them, the ``n`` points (``values`` numbers) that ``field`` of the
    file promises when they exceed :func:`max_points`."""
    limit = max_points()
    if n > limit or (values is not None and values > limit * _MAX_VALUES_PER_POINT):
        what = f"{n:,} points" if n > limit else f"{values:,} values ({n:,} rows)"
        raise InputError(f"{field} says {what}, above the limit of {limit:,} points per file (a sweep holds "
                         f"well under a million): a corrupt file? If it is real, raise the limit with the "
                         f"environment variable {MAX_POINTS_ENV}=N", file=path, line=line, key=field)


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
        Non-finite rows are dropped and counted in ``n_dropped``; an intensity column without one
        finite value is no intensity (``None``), its points kept.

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
        xyz, inten, ring, inten_key = reader(path, fmt)
    except InputError:
        raise
    except zipfile.BadZipFile as exc:  # a traceback: np.load's zip error is none of the others
        raise InputError(f"cannot read as {fmt}: not a whole zip archive ({exc}): a truncated file (copy cut "
                         f"short?)", file=path) from None
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"cannot read as {fmt}: {exc}", file=path) from exc
    cloud = _clean(path, xyz, inten, ring, min_points, inten_key=inten_key)
    if T is not None:
        from ..geometry import rigid_transform_problem

        problem = rigid_transform_problem(T)
        if problem:
            raise InputError(f"T_ego_lidar {problem}", file=path, key="T_ego_lidar")
        T = np.asarray(T, float)
        cloud = cloud.transformed(T)
    return cloud


def _intensity_problem(values: np.ndarray) -> str | None:
    """Why finite ``values`` cannot be return strengths, or None: the one range check of every format."""
    # a return strength is never negative, nor above 16 bits: a signed column or another quantity read as
    # intensity would weigh the paint test wrongly
    bad = (values < 0) | (values > _MAX_INTENSITY)
    if not bad.any():
        return None
    return (f"{int(bad.sum())} of {len(values)} intensities are outside 0..{_MAX_INTENSITY:g} "
            f"(e.g. {float(values[bad][0]):g})")


def _clean(path, xyz, inten, ring, min_points, *, inten_key: str = "intensity") -> PointCloud:
    """The cloud of a reader's columns; ``inten_key`` names where the intensities were read (a field, a column)."""
    for name, a in (("x, y, z", xyz), (inten_key, inten)):
        # an .npy of strings converted or raised; one of booleans put every point at (1, 1, 1)
        if a is not None and np.asarray(a).dtype.kind not in "iuf":
            raise InputError(f"{name} must be numbers, got dtype {np.asarray(a).dtype}", file=path)
    xyz = np.asarray(xyz, np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"expected (N, 3) point coordinates, got shape {xyz.shape}", file=path)
    n = len(xyz)
    if n == 0:
        raise InputError("the point cloud is empty", file=path)
    # finite as float32, the cloud's type: a float64 1e300 became inf there (a RuntimeWarning printed), kept
    # as a point; NaN compares False
    top = float(np.finfo(np.float32).max)
    finite = np.all(np.abs(xyz) <= top, axis=1)
    if inten is not None:
        inten = np.asarray(inten, np.float64).reshape(-1)
        ok = np.abs(inten) <= top
        if ok.any():
            finite &= ok
        else:  # a column of NaN is an intensity the sensor did not give: the points stand ("0 of N finite")
            inten = None
    problem = None if inten is None else _intensity_problem(inten[finite])
    if problem:
        raise InputError(f"{problem}: a return strength, in the sensor's units", file=path, key=inten_key)
    n_drop = int(n - finite.sum())
    if finite.sum() < min_points:
        raise InputError(f"only {int(finite.sum())} of {n} points are finite ({n_drop} rows with NaN/inf "
                         f"dropped); at least {min_points} are needed", file=path)
    reach = float(np.abs(xyz[finite]).max()) if finite.any() else math.inf
    if reach < _MIN_REACH_M:  # no return comes from the sensor itself: zeros (a file preallocated, never filled)
        raise InputError(f"all {int(finite.sum())} points lie within {_MIN_REACH_M:g} m of the sensor (the origin; "
                         f"e.g. {xyz[finite][0].tolist()}): a file of zeros, or another byte order / format?",
                         file=path)
    far = np.abs(xyz[finite]).max(axis=1) > _MAX_COORD_M
    if far.size and far.mean() > 0.5:  # no sweep is mostly beyond any lidar's range: another unit or a world frame
        raise InputError(f"{int(far.sum())} of {int(finite.sum())} points lie more than {_MAX_COORD_M:g} m from the "
                         f"sensor (e.g. {xyz[finite][far][0].round(1).tolist()}): millimetres, or a map / world "
                         f"frame? A sweep is read in metres in its sensor (or ego) frame", file=path)
    if ring is not None:
        ring = np.asarray(ring).reshape(-1)[finite]
        # a laser index is whole numbers an int16 holds (PointCloud keeps int16): a column of NaN, of
        # timestamps or of 10**6 is none, and is dropped rather than cast (NaN would become laser 0, 10**6
        # would wrap round)
        whole = ring.dtype.kind in "biu" or (np.all(np.isfinite(ring)) and np.all(ring == np.round(ring)))
        lim = np.iinfo(np.int16)
        if (ring.dtype.kind not in "biuf" or not whole
                or (ring.size and (ring.min() < lim.min or ring.max() > lim.max))):
            ring = None
    return PointCloud(xyz[finite].astype(np.float32),
                      None if inten is None else inten[finite].astype(np.float32), ring, n_drop)


def _columns(arr: np.ndarray, path) -> tuple:
    if arr.dtype.names is not None:
        return _named_columns(arr, path)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InputError(f"expected an (N, >=3) array of x, y, z[, intensity[, ring]], got shape "
                         f"{arr.shape}", file=path)
    if arr.shape[0] <= 5 < arr.shape[1]:  # a few rows of thousands of columns: points stored as columns
        raise InputError(f"array of shape {arr.shape} holds the points as columns; an (N, >=3) array holds one "
                         f"point per row (x, y, z[, intensity[, ring]]): transpose it", file=path)
    inten = arr[:, 3] if arr.shape[1] >= 4 else None
    ring = arr[:, 4] if arr.shape[1] >= 5 else None  # kept by _clean only when it is a laser index
    return arr[:, :3], inten, ring, "intensity (column 3)"


def _named_columns(arr: np.ndarray, path) -> tuple:
    """x, y, z, intensity and ring of a structured array (fields by name, as pypcd and ros_numpy save a
    cloud): it was refused as "expected an (N, >=3) array, got shape (N,)"."""
    names = arr.dtype.names
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise InputError(f"a structured array needs fields x, y and z; {missing} missing (fields: {list(names)})",
                         file=path, key=", ".join(missing))
    a = arr.reshape(-1)
    inten_key, ring_key = _field(names, _INTENSITY_FIELDS), _field(names, _RING_FIELDS)
    inten = None if inten_key is None else a[inten_key]
    ring = None if ring_key is None else a[ring_key]
    for k in ("x", "y", "z"):
        if a[k].dtype.kind not in "iuf" or a[k].dtype.shape:
            raise InputError(f"field {k!r} must be numbers, got dtype {a[k].dtype}", file=path, key=k)
    return np.stack([a["x"], a["y"], a["z"]], 1), inten, ring, inten_key or "intensity"


def _read_bin(path: Path, fmt: str):
    k = _RECORD_FLOATS[fmt]
    size = path.stat().st_size
    if size == 0:
        raise InputError("the point cloud is empty (0 bytes)", file=path)
    if size % (4 * k):
        raise InputError(f"file size {size} bytes is not a multiple of the {fmt} record size "
                         f"({k} x float32 = {4 * k} bytes); wrong --format?", file=path)
    _check_points(size // (4 * k), path, "file size")
    flat = np.fromfile(path, dtype="<f4")
    arr = flat.reshape(-1, k)
    problem = _bin_layout_problem(arr, fmt)
    if problem:
        # a file of 16- and 20-byte records alike (nuScenes read as KITTI or back) is told
        # apart only by its values: say which layout they fit
        other = "kitti_bin" if fmt == "nuscenes_bin" else "nuscenes_bin"
        k2 = _RECORD_FLOATS[other]
        hint = "wrong --format?"
        if flat.size % k2 == 0 and not _bin_layout_problem(flat.reshape(-1, k2), other):
            hint = f"the records fit {other} ({k2} x float32): likely --format {other}"
        raise InputError(f"does not look like {fmt} ({k} x float32 records x, y, z, intensity"
                         f"{', ring' if k == 5 else ''}): {problem}; {hint}", file=path, key="lidar_format")
    return _columns(arr, path)


def _bin_layout_problem(arr: np.ndarray, fmt: str) -> str | None:
    """Why the records ``arr`` cannot be ``fmt`` (values out of any sensor's range), or None."""
    rows = arr[np.all(np.isfinite(arr), axis=1)]
    if len(rows) == 0:
        return None  # all NaN: the finite-point check reports it
    far = np.abs(rows[:, :3]).max(axis=1) > _MAX_COORD_M
    if far.mean() > 0.01:
        return (f"{int(far.sum())} of {len(rows)} points lie more than {_MAX_COORD_M:g} m from the "
                f"sensor")
    problem = _intensity_problem(rows[:, 3])
    if problem:
        return problem
    if fmt == "nuscenes_bin":
        ring = rows[:, 4]
        bad = (ring != np.round(ring)) | (ring < 0) | (ring > _MAX_RING)
        if bad.any():
            return (f"{int(bad.sum())} of {len(rows)} ring numbers are not whole numbers in "
                    f"0..{_MAX_RING} (e.g. {float(ring[bad][0]):g})")
    return None


def _check_array(shape: tuple, path, field: str) -> None:
    """:func:`_check_points` of an array of ``shape`` (rows: its first axis)."""
    n = int(shape[0]) if len(shape) else 1
    _check_points(n, path, field, values=int(np.prod(shape, dtype=object)))


#: first bytes of an .npy file and of a zip archive (.npz): np.load takes anything else for a pickle
#: and says "contains pickled (object) data ... load it unsafely", the wrong advice for a wrong --format
_NPY_MAGIC, _ZIP_MAGIC = b"\x93NUMPY", (b"PK\x03\x04", b"PK\x05\x06")


def _check_magic(path: Path, fmt: str) -> None:
    with open(path, "rb") as f:
        head = f.read(6)
    if head[:4] in _ZIP_MAGIC or fmt == "npy" and head == _NPY_MAGIC:  # a zip as .npy: said by _read_npy
        return
    what = "NumPy .npy file (no \\x93NUMPY header)" if fmt == "npy" else ".npz archive (not a zip file)"
    raise InputError(f"not a {what}: wrong --format / lidar_format?", file=path, key="lidar_format")


def _read_npy(path: Path, fmt: str):
    _check_magic(path, fmt)
    # mmap: the header's shape is checked before the data is read (then read from the map)
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except ValueError as e:  # numpy: "mmap length is greater than file size"
        if "mmap length" not in str(e):
            raise
        raise InputError("holds fewer bytes than its header's shape asks: a truncated file (copy or download "
                         "cut short?)", file=path, key="shape") from None
    if not isinstance(arr, np.ndarray):  # np.load opens a zip whatever its name
        arr.close()
        raise InputError("holds an .npz archive, not one array: --format npz?", file=path)
    _check_array(arr.shape, path, "shape")
    return _columns(np.asarray(arr), path)


def npy_header_shape(f) -> tuple:
    """The shape an .npy file (an open binary file at its start) declares, from its header alone:
    checked before the data is read or mapped (mapping a truncated file raises, reading a huge one
    allocates it). ValueError: not an .npy header."""
    version = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    return read(f)[0]


def _npz_shape(z, name: str) -> tuple:
    """The shape of member ``name`` of an open npz, from its header (the data is not read)."""
    with z.zip.open(name + ".npy") as f:
        return npy_header_shape(f)


def _read_npz(path: Path, fmt: str):
    _check_magic(path, fmt)
    # the file opened here: np.load left its own handle open when the zip was cut short (BadZipFile)
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
        keys = set(z.files)
        inten_key, ring_key = _field(keys, _INTENSITY_FIELDS), _field(keys, _RING_FIELDS)
        for name in ("xyz", inten_key, ring_key, "points"):
            if name in keys:
                _check_array(_npz_shape(z, name), path, name)
        if "xyz" in keys:
            xyz = np.asarray(z["xyz"])
            if xyz.ndim != 2 or xyz.shape[1] != 3:
                raise InputError(f"array 'xyz' must be (N, 3), got shape {xyz.shape}", file=path, key="xyz")
            inten = np.asarray(z[inten_key]) if inten_key else None
            ring = np.asarray(z[ring_key]) if ring_key else None
            for name, a in ((inten_key, inten), (ring_key, ring)):
                if a is not None and a.reshape(-1).shape[0] != len(xyz):
                    raise InputError(f"array '{name}' has {a.size} values for {len(xyz)} points",
                                     file=path, key=name)
            return xyz, inten, ring, inten_key or "intensity"
        if "points" in keys:
            return _columns(np.asarray(z["points"]), path)
        raise InputError(f"expected arrays 'xyz' (+ intensity, laser_number) or 'points', found "
                         f"{sorted(keys)}", file=path)


def _read_open3d(path: Path, fmt: str):
    # open3d reads whatever a header promises (a .pcd saying 2000 points with 500 in it
    # comes back as 2000, the rest at the origin), so the header is checked against the
    # data first; the tensor reader keeps every field (the legacy one drops intensity)
    if fmt == "pcd":
        n, layout = _pcd_points(path)
        if layout["names"].count("_") > 1:  # open3d corrupts its memory on these (a binary file: _pcd_points)
            return _pcd_numpy(path, n, layout)
    else:
        n, layout = _ply_points(path)
        skipped = _ply_skipped(layout)
        if skipped:  # open3d drops these properties (a warning it prints, silenced below): read them here
            return _ply_numpy(path, layout, skipped)
    o3d = require("open3d")
    # open3d prints its warnings to stdout ("[Open3D WARNING] Read PCD failed: unable to parse header."), and
    # the library never prints: what they say is raised below
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.t.io.read_point_cloud(str(path), format=fmt)
    fields = {name: cloud.point[name].numpy() for name in cloud.point}
    xyz = fields.get("positions", np.zeros((0, 3)))
    if len(xyz) != n:
        why = " (open3d could not parse its header: keywords in capitals, as FIELDS, POINTS, DATA?)" \
            if not len(xyz) and fmt == "pcd" else ""
        raise InputError(f"open3d read {len(xyz)} points where the header declares {n}{why}", file=path)
    # an rgb/colors field is colour, not return intensity: it is not used
    return _with_named_fields(xyz, fields)


#: field names read as intensity / laser index (every format that names its fields), first match wins
_INTENSITY_FIELDS = ("intensity", "reflectance", "i")
_RING_FIELDS = ("ring", "laser_number")


def _with_named_fields(xyz: np.ndarray, cols) -> tuple:
    """(xyz, intensity, ring, the intensity's name) of a reader whose fields ``cols`` (name -> values) are named."""
    inten_key, ring_key = _field(cols, _INTENSITY_FIELDS), _field(cols, _RING_FIELDS)
    return xyz, cols.get(inten_key), cols.get(ring_key), inten_key or "intensity"


def _field(names, wanted: tuple[str, ...]) -> str | None:
    """The first of ``names`` (a file's fields, columns or arrays) that is one of ``wanted``, matched regardless
    of case and of CloudCompare's ``scalar_`` prefix: PDAL and LAS exports write ``Intensity``, CloudCompare
    ``scalar_Intensity``, and such a field was dropped as no intensity, silently (the BEV then has no paint)."""
    def plain(name: str) -> str:
        low = name.lower()
        return low[len("scalar_"):] if low.startswith("scalar_") else low

    names = list(names)
    for w in wanted:
        if w in names:  # an exact name first
            return w
        match = next((k for k in names if plain(k) == w), None)
        if match is not None:
            return match
    return None
_PCD_SIZES = {"F": (4, 8), "U": (1, 2, 4, 8), "I": (1, 2, 4, 8)}
_HEADER_MAX_BYTES = 1 << 16
#: the longest ascii data row read (a row of a few dozen numbers is a few hundred bytes)
_ASCII_LINE_MAX_BYTES = 1 << 16
#: the bytes of ascii numbers (digits, sign, point, exponent, nan, inf, infinity): a row holding others
#: has a token that is no number
_ASCII_NUMBER_BYTES = b"0123456789+-.eEnNaAiIfFtTyY"


def _header_lines(path: Path, last: bytes) -> tuple[list[tuple[int, str]], int]:
    """Numbered header lines up to and including the one starting with ``last``, and the
    byte offset where the data begins."""
    with open(path, "rb") as f:
        head = f.read(_HEADER_MAX_BYTES)
    lines, offset = [], 0
    for number, raw in enumerate(head.split(b"\n")[:-1], start=1):
        offset += len(raw) + 1
        text = raw.decode("ascii", errors="replace").strip()
        lines.append((number, text))
        if raw.lstrip().lower().startswith(last):
            return lines, offset
    raise InputError(f"no '{last.decode()}' line in the first {_HEADER_MAX_BYTES} bytes: not a valid "
                     f"header", file=path)


def _ascii_rows(f, first: int, path: Path, key: str):
    """(line number, bytes) of the ascii data rows of ``f`` from its position, each read up to
    ``_ASCII_LINE_MAX_BYTES``: binary bytes under an ascii header (no newline for gigabytes) were read whole."""
    for number, raw in enumerate(iter(lambda: f.readline(_ASCII_LINE_MAX_BYTES), b""), start=first):
        if len(raw) == _ASCII_LINE_MAX_BYTES and not raw.endswith(b"\n"):
            raise InputError(f"a data row longer than {_ASCII_LINE_MAX_BYTES} bytes: binary data under an ascii "
                             f"header?", file=path, line=number, key=key)
        yield number, raw


def _pcd_points(path: Path) -> tuple[int, dict]:
    """Points of a .pcd file after checking its header against its data (ascii, binary,
    binary_compressed), and its layout (``names``, ``sizes``, ``types``, ``counts``, the data's ``offset`` and
    ``kind``); raises InputError naming the field that disagrees."""
    lines, offset = _header_lines(path, b"data")
    head: dict[str, tuple[int, list[str]]] = {}
    for number, text in lines:
        if text and not text.startswith("#"):
            key, *vals = text.split()
            head[key.upper()] = (number, vals)

    def field(key: str, default=None) -> tuple[int, list[str]]:
        if key not in head:
            if default is None:
                raise InputError("missing from the .pcd header", file=path, key=key)
            return 0, default
        return head[key]

    line, names = field("FIELDS")
    for key in ("SIZE", "TYPE", "COUNT"):
        ln, vals = field(key, ["1"] * len(names) if key == "COUNT" else None)
        if len(vals) != len(names):
            raise InputError(f"{len(vals)} entries for {len(names)} FIELDS", file=path, line=ln, key=key)
    try:
        sizes = [int(v) for v in field("SIZE")[1]]
        counts = [int(v) for v in field("COUNT", ["1"] * len(names))[1]]
        ln, vals = field("POINTS")
        n = int(vals[0])
        ln_w, w = field("WIDTH")
        ln_h, h = field("HEIGHT", ["1"])
        width, height = int(w[0]), int(h[0])
    except (ValueError, IndexError):
        raise InputError("SIZE, COUNT, WIDTH, HEIGHT and POINTS must be whole numbers", file=path) from None
    _check_points(n, path, "POINTS", line=ln)  # before the data is read or counted
    _check_points(width * height, path, "WIDTH x HEIGHT", line=ln_w)
    for name, size, typ in zip(names, sizes, field("TYPE")[1]):
        if size not in _PCD_SIZES.get(typ.upper(), ()):
            raise InputError(f"field {name!r} has TYPE {typ} with SIZE {size}", file=path,
                             line=field("TYPE")[0], key="TYPE")
    if n < 0 or n != width * height:
        raise InputError(f"POINTS {n} is not WIDTH x HEIGHT = {width} x {height}", file=path,
                         line=ln, key="POINTS")
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise InputError(f"no {missing} in FIELDS {names}", file=path, line=line, key="FIELDS")
    # two padding fields "_" make open3d write past its buffers (a segfault or a heap corruption, no message),
    # also PCL's own layout (PointXYZI: "x y z _ intensity _", SIZE 1, COUNT the gap's bytes; "malloc(): unaligned
    # tcache chunk" on 500 points): a binary file is read with numpy instead (:func:`_pcd_numpy`)
    data_line, data = field("DATA")
    kind = data[0].lower() if data else ""
    if names.count("_") > 1 and kind != "binary":
        raise InputError(f"FIELDS {names} names PCL's padding '_' {names.count('_')} times, which open3d cannot "
                         f"read (the process dies) and bevclassic reads only from DATA binary: save the cloud as "
                         f"binary (pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)", file=path, line=line, key="FIELDS")
    twice = sorted({f for f in names if names.count(f) > 1 and f != "_"})  # one "_": PCL's padding, read fine
    if twice:  # open3d keeps the last of them: "x y z z" read the intensity column as z
        raise InputError(f"field(s) {twice} named twice in FIELDS {names}", file=path, line=line, key="FIELDS")
    _check_viewpoint(path, *field("VIEWPOINT", _IDENTITY_VIEWPOINT))
    record = sum(s * c for s, c in zip(sizes, counts))
    size = path.stat().st_size - offset
    if kind == "ascii":
        per_row = sum(counts)
        rows = 0
        with open(path, "rb") as f:
            f.seek(offset)
            for number, raw in _ascii_rows(f, data_line + 1, path, "DATA"):
                tokens = raw.split()
                if not tokens:
                    continue
                if len(tokens) != per_row:
                    raise InputError(f"{len(tokens)} values where FIELDS x COUNT gives {per_row}",
                                     file=path, line=number, key="DATA")
                if raw.translate(None, _ASCII_NUMBER_BYTES).strip():  # open3d reads "zz" as 0.0, silently
                    raise InputError(f"not a number in {raw.decode('ascii', errors='replace').strip()[:80]!r}",
                                     file=path, line=number, key="DATA")
                rows += 1
        got = f"{rows} rows"
    elif kind == "binary":
        # a few trailing bytes (a newline) are harmless; a missing or an extra record is not
        rows, got = size // record, f"{size} bytes ({size // record} records)"
    elif kind == "binary_compressed":
        with open(path, "rb") as f:
            f.seek(offset)
            sizes_le = np.frombuffer(f.read(8), "<u4")
        if len(sizes_le) < 2 or size < 8 + int(sizes_le[0]):
            raise InputError(f"compressed data is cut short ({size} bytes)", file=path, key="DATA")
        rows, got = int(sizes_le[1]) // record, f"{int(sizes_le[1])} uncompressed bytes"
    else:
        raise InputError(f"must be ascii, binary or binary_compressed, got {' '.join(data)!r}",
                         file=path, line=data_line, key="DATA")
    if rows != n:
        raise InputError(f"the header declares {n} points ({record} bytes each), the {kind} data holds "
                         f"{got}: truncated or corrupt file", file=path, line=ln, key="POINTS")
    return n, {"names": names, "sizes": sizes, "types": [t.upper() for t in field("TYPE")[1]], "counts": counts,
               "offset": offset, "kind": kind}


_PCD_NUMPY = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
              ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}


def _pcd_numpy(path: Path, n: int, layout: dict):
    """x, y, z, intensity and ring of a binary .pcd read with numpy from its header's layout (padding fields
    skipped), for the layouts open3d cannot read (:func:`_pcd_points`)."""
    fields, offset = [], 0
    for name, size, typ, count in zip(layout["names"], layout["sizes"], layout["types"], layout["counts"]):
        if name != "_":
            fields.append((name, _PCD_NUMPY[typ, size], offset, count))
        offset += size * count
    dt = np.dtype({"names": [f[0] for f in fields],
                   "formats": [f[1] if f[3] == 1 else (f[1], f[3]) for f in fields],
                   "offsets": [f[2] for f in fields], "itemsize": offset})
    rec = np.fromfile(path, dtype=dt, count=n, offset=layout["offset"])
    cols = {f[0]: rec[f[0]] for f in fields if f[3] == 1}
    return _with_named_fields(np.stack([cols["x"], cols["y"], cols["z"]], 1).astype(np.float64), cols)


#: PCL's default VIEWPOINT (tx ty tz qw qx qy qz): the sensor at the origin of the points' frame, unrotated
_IDENTITY_VIEWPOINT = ["0", "0", "0", "1", "0", "0", "0"]


def _check_viewpoint(path: Path, line: int, vals: list[str]) -> None:
    """Refuse a .pcd VIEWPOINT other than the identity. In PCL's format it is the sensor's pose in the points'
    frame, so the points are then not in the sensor's frame (where T_ego_lidar takes them from); writers also
    put the sensor's mounting there with the points already in the vehicle's frame. Neither reading can be told
    from the file, and open3d ignores the field: such a file was read as if in the sensor's frame, silently."""
    try:
        v = np.array([float(x) for x in vals], float)
    except ValueError:
        v = np.array([])
    if v.shape != (7,) or not np.isfinite(v).all():
        raise InputError(f"must be 7 numbers (tx ty tz qw qx qy qz), got {' '.join(vals)!r:.80}", file=path,
                         line=line, key="VIEWPOINT")
    q = v[3:] / (np.linalg.norm(v[3:]) or 1.0)
    if np.abs(v[:3]).max() <= 1e-9 and abs(abs(q[0]) - 1.0) <= 1e-9:
        return
    raise InputError(f"{' '.join(vals)} is not the identity (0 0 0 1 0 0 0): the points are not in the sensor's "
                     f"frame, where bevclassic reads them (T_ego_lidar moves them from there), and whether the "
                     f"viewpoint is the sensor's pose in their frame (PCL's meaning) or its mounting cannot be told "
                     f"from the file. Write the points in the sensor's frame with VIEWPOINT 0 0 0 1 0 0 0 (a "
                     f"mounting goes into T_ego_lidar)", file=path, line=line, key="VIEWPOINT")


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
              "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
              "double": 8, "float64": 8}


#: PLY property types open3d's tensor reader skips ("unsupported datatype"): a ``ushort intensity``, the PLY
#: specification's name that PCL, CloudCompare and Blender write, was read as no intensity, silently
_O3D_PLY_SKIPS = frozenset({"char", "int8", "short", "int16", "ushort", "uint", "uint32"})
_PLY_NUMPY = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2", "ushort": "u2", "int16": "i2",
              "uint16": "u2", "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4", "float": "f4",
              "float32": "f4", "double": "f8", "float64": "f8"}


def _ply_skipped(layout: dict) -> list[tuple]:
    """The vertex properties bevclassic uses (x, y, z, an intensity, a ring) whose type open3d skips."""
    props = [p for p in layout["props"] if p]
    names = [p[0] for p in props]
    used = {"x", "y", "z", _field(names, _INTENSITY_FIELDS), _field(names, _RING_FIELDS)}
    return [p for p in props if p[0] in used and p[2] in _O3D_PLY_SKIPS]


def _ply_numpy(path: Path, layout: dict, skipped: list[tuple]):
    """x, y, z, intensity and ring of a .ply read with numpy (the header gives every offset), for the properties
    open3d skips; a list property before or in the vertices (sizes vary) is refused naming the line and type."""
    if layout["lists"]:
        name, line, typ = skipped[0][0], skipped[0][3], skipped[0][2]
        raise InputError(f"vertex property {name!r} is of type {typ}, which open3d cannot read, and list properties "
                         f"up to the vertices leave its place unknown: write it as "
                         f"uint16 or float", file=path, line=line, key=name)
    props = layout["props"]
    order = ">" if layout["kind"] == "binary_big_endian" else "<"
    dt = np.dtype([(p[0], order + _PLY_NUMPY[p[2]]) for p in props])
    n = layout["n"]
    if layout["kind"] == "ascii":
        rows = np.loadtxt(path, dtype=np.float64, skiprows=layout["header_lines"] + layout["rows_before"],
                          max_rows=n, ndmin=2)
        if rows.shape != (n, len(props)):
            raise InputError(f"the vertex rows hold {rows.shape[1]} values where the header declares "
                             f"{len(props)} properties", file=path, line=layout["line"], key="element vertex")
        cols = {p[0]: rows[:, i] for i, p in enumerate(props)}
    else:
        rec = np.fromfile(path, dtype=dt, count=n, offset=layout["offset"] + layout["bytes_before"])
        cols = {k: rec[k] for k in dt.names}
    return _with_named_fields(np.stack([cols["x"], cols["y"], cols["z"]], 1), cols)


def _ply_points(path: Path) -> tuple[int, dict]:
    """Vertices of a .ply file after checking its header against its data, and the vertex layout (properties
    as (name, size, type, line), the data's offset, what comes before the vertices)."""
    lines, offset = _header_lines(path, b"end_header")
    if not lines or lines[0][1] != "ply":
        raise InputError("not a PLY file (no 'ply' first line)", file=path, line=1)
    kind, elements = None, []  # elements: [name, count, line, [property sizes, None for lists]]
    for number, text in lines[1:]:
        words = text.split()
        if not words:
            continue
        try:
            if words[0] == "format":
                kind = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), number, []])
            elif words[0] == "property" and elements:
                props = elements[-1][3]
                props.append(None if words[1] == "list" else (words[-1], _PLY_SIZES[words[1]], words[1], number))
        except (IndexError, ValueError, KeyError):
            raise InputError(f"cannot parse header line {text!r}", file=path, line=number) from None
    if kind not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"unknown PLY format {kind!r}", file=path, key="format")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError("no 'element vertex' in the header", file=path)
    v = names.index("vertex")
    _, n, line, props = elements[v]
    _check_points(n, path, "element vertex", line=line)
    pnames = [p[0] for p in props if p]
    missing = [c for c in "xyz" if c not in pnames]
    if missing:
        raise InputError(f"vertex has no {missing} property", file=path, line=line, key="element vertex")
    twice = sorted({q for q in pnames if pnames.count(q) > 1})  # as a .pcd's FIELDS: one column each
    if twice:
        raise InputError(f"vertex property(ies) {twice} named twice", file=path, line=line, key="element vertex")
    before = elements[:v + 1]
    lists = any(p is None for e in before for p in e[3])
    layout = {"n": n, "kind": kind, "props": props, "line": line, "lists": lists, "offset": offset,
              "header_lines": len(lines), "rows_before": sum(e[1] for e in before[:-1]),
              "bytes_before": 0 if lists else sum(e[1] * sum(p[1] for p in e[3]) for e in before[:-1])}
    if lists:
        return n, layout  # a list property before the vertices: sizes vary, nothing to check against
    size = path.stat().st_size - offset
    if kind == "ascii":
        rows = 0
        with open(path, "rb") as f:
            f.seek(offset)
            rows = sum(1 for _, raw in _ascii_rows(f, len(lines) + 1, path, "format") if raw.strip())
        need = sum(e[1] for e in before)
        short = rows < need
        got = f"{rows} data rows where the elements up to vertex need {need}"
    else:
        need = sum(e[1] * sum(p[1] for p in e[3]) for e in before)
        short = size < need
        got = f"{size} bytes of data where the elements up to vertex need {need}"
    if short:
        raise InputError(f"the header declares {n} vertices, {got}: truncated or corrupt file",
                         file=path, line=line, key="element vertex")
    return n, layout


def _check_feather_whole(path: Path) -> None:
    """Refuse an Arrow IPC file cut short: it starts and ends with ARROW1, and pyarrow's "Not an Arrow file" of
    one cut says neither what nor which."""
    with open(path, "rb") as f:
        head = f.read(6)
        f.seek(max(0, path.stat().st_size - 6))
        if head == b"ARROW1" and f.read() != b"ARROW1":
            raise InputError("an Arrow (feather v2) file without its closing ARROW1 marker: a truncated file (copy "
                             "cut short?)", file=path)


def read_feather_table(path: Path):
    """The pyarrow table of the feather file ``path`` (a sweep, an AV2 log's poses); a torn file, or one that
    is no feather, an InputError naming it."""
    feather = require("pyarrow.feather")
    _check_feather_whole(path)
    try:
        return feather.read_table(str(path))
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise InputError(f"cannot read as feather: {exc}", file=path) from None


def _read_feather(path: Path, fmt: str):
    require("pyarrow.feather")
    import pyarrow as pa

    _check_feather_whole(path)
    try:  # rows from the record batches' metadata (a feather v2 / Arrow IPC file), nothing read
        with pa.memory_map(str(path)) as src:
            rows = pa.ipc.open_file(src).count_rows()
    except (pa.ArrowException, OSError, AttributeError):  # feather v1, an older pyarrow: counted once read
        rows = None
    if rows is not None:
        _check_points(rows, path, "rows")
    table = read_feather_table(path)
    if rows is None:  # before the numpy copies (float64: 3 x 8 bytes a point)
        _check_points(table.num_rows, path, "rows")
    cols = set(table.column_names)
    missing = [c for c in ("x", "y", "z") if c not in cols]
    if missing:
        raise InputError(f"missing columns {missing} (found {sorted(cols)})", file=path)
    xyz = np.stack([table[c].to_numpy().astype(np.float64) for c in ("x", "y", "z")], 1)
    inten_key, ring_key = _field(table.column_names, _INTENSITY_FIELDS), _field(table.column_names, _RING_FIELDS)
    inten = table[inten_key].to_numpy().astype(np.float64) if inten_key else None
    ring = table[ring_key].to_numpy() if ring_key else None
    return xyz, inten, ring, inten_key or "intensity"
