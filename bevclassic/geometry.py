"""The one geometry model: poses, and the metre <-> pixel conversions of every canvas.

Conventions (``docs`` of the dataset format, version 1):

* World frame: x east, y north, metres. Yaw counter-clockwise from +x (east), radians.
* Ego frame: x forward, y left.
* Continuous pixel coordinates ``(u, v)``: ``u`` along columns, ``v`` along rows,
  integers on pixel *corners*; pixel ``(row r, col c)`` spans ``u in [c, c+1)``,
  ``v in [r, r+1)`` and its centre is ``(c + 0.5, r + 0.5)``.
* A map canvas is north-up: row 0 is the north edge (``y_max``), column 0 the west
  edge (``x_min``): ``u = (x - x_min) / res``, ``v = (y_max - y) / res``.
* An ego (query) canvas is forward-up: the ego origin is at ``(W/2, H/2)``, ego +x
  points to row 0 and ego +y (left) to column 0: ``u = W/2 - y / res``,
  ``v = H/2 - x / res``.

OpenCV puts integer coordinates on pixel *centres*: :data:`CV_FROM_CONTINUOUS` converts a
pixel transform (:func:`warp_layers`, :func:`rotated_stack`), :func:`cv_from_continuous` points
(and the frames' ``to_cv`` / ``cv_fixed`` world or ego points, for drawing); no other code
subtracts the half pixel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from ._checks import finite_number, is_finite_number
from .errors import InputError

__all__ = [
    "Pose2D", "MapFrame", "EgoFrame", "wrap_angle", "angle_diff", "warp_layers",
    "pixel_transform", "CV_FROM_CONTINUOUS", "cv_from_continuous", "grid_steps", "SNAP_EPS", "rotated_stack",
    "rigid_transform_problem", "intrinsics_problem", "QUERY_M", "bounds_within",
]

# continuous (corner) pixel coordinates -> OpenCV (centre) pixel coordinates
CV_FROM_CONTINUOUS = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])


def cv_from_continuous(uv) -> np.ndarray:
    """Continuous pixel points (u, v) (..., 2) -> OpenCV's (integers on pixel centres), float."""
    return np.asarray(uv, dtype=float) - 0.5


#: the farthest a sensor sits from the ego origin, m (a vehicle is < 20 m long): a larger sensor -> ego
#: translation is in another unit or is a world pose
MAX_SENSOR_OFFSET_M = 50.0


def rigid_transform_problem(T) -> str | None:
    """Why ``T`` is not a 4x4 rigid transform (rotation and translation, last row [0, 0, 0, 1]), or
    None. A matrix written transposed (column-major) keeps a rotation in its 3x3 block but carries
    the translation in the last row, where applying it to points drops it without a word."""
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return f"must be a finite 4x4 matrix, got shape {T.shape}"
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=1e-6):
        return (f"last row is {[round(float(v), 6) for v in T[3]]}, not [0, 0, 0, 1]: a transposed matrix? "
                f"The translation goes in the last column")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        return "its 3x3 block is not a rotation (orthonormal, determinant +1): sensor -> ego is a rigid transform"
    d = float(np.linalg.norm(T[:3, 3]))
    if d > MAX_SENSOR_OFFSET_M:  # a mounting in millimetres ([900, 0, 1800]) put the camera 2 km up, silently
        return (f"places the sensor {d:g} m from the ego origin (translation {[round(float(v), 3) for v in T[:3, 3]]}),"
                f" more than {MAX_SENSOR_OFFSET_M:g} m: millimetres, or a map / world pose? A sensor -> ego "
                f"transform holds the mounting in metres")
    return None


def intrinsics_problem(K) -> str | None:
    """Why ``K`` is not a pinhole intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], or None
    (written transposed, cx and cy land in the last row, which projecting ignores)."""
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        return f"must be a finite 3x3 matrix, got shape {K.shape}"
    if not np.allclose(K[2], (0.0, 0.0, 1.0), atol=1e-9) or K[1, 0] != 0:
        return (f"is not [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (last row {[float(v) for v in K[2]]}): "
                f"a transposed matrix?")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return "focal lengths K[0][0] and K[1][1] must be positive"
    return None


def wrap_angle(a):
    """Wrap angle(s) in radians to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi if np.ndim(a) else \
        (float(a) + math.pi) % (2 * math.pi) - math.pi


def angle_diff(a, b):
    """Signed smallest difference ``a - b`` in radians, in ``[-pi, pi)``."""
    return wrap_angle(np.asarray(a) - np.asarray(b)) if np.ndim(a) or np.ndim(b) else \
        wrap_angle(float(a) - float(b))


@dataclass(frozen=True)
class Pose2D:
    """A rigid 2D pose: the ego frame expressed in a parent frame.

    ``p_parent = R(yaw) @ p_ego + (x, y)``. Immutable; all fields must be finite.
    """

    x: float
    y: float
    yaw: float

    def __post_init__(self):
        for name in ("x", "y", "yaw"):
            v = getattr(self, name)
            if not is_finite_number(v):  # True is no coordinate; an int past float range no error of its own
                raise ValueError(f"Pose2D.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))

    # -- construction -------------------------------------------------------------
    @classmethod
    def identity(cls) -> "Pose2D":
        return cls(0.0, 0.0, 0.0)

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> "Pose2D":
        """From a 3x3 homogeneous rigid transform (a 4x4 is reduced to its x-y-yaw part)."""
        m = np.asarray(m, dtype=float)
        if m.shape == (4, 4):
            return cls(m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0]))
        if m.shape not in ((3, 3), (2, 3)):
            raise ValueError(f"expected a 3x3, 2x3 or 4x4 matrix, got shape {m.shape}")
        return cls(m[0, 2], m[1, 2], math.atan2(m[1, 0], m[0, 0]))

    @classmethod
    def from_dict(cls, d: Mapping, *, file=None, line=None, key: str = "pose") -> "Pose2D":
        """Parse ``{"x": .., "y": .., "yaw": ..}``; errors name the file, line and key."""
        if not isinstance(d, Mapping):
            raise InputError(f"expected an object with x, y, yaw, got {type(d).__name__}",
                             file=file, line=line, key=key)
        vals = []
        for name in ("x", "y", "yaw"):
            if name not in d:
                raise InputError("missing required key", file=file, line=line, key=f"{key}.{name}")
            vals.append(finite_number(d[name], file=file, line=line, key=f"{key}.{name}"))
        return cls(*vals)

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "yaw": self.yaw}

    # -- algebra --------------------------------------------------------------------
    def matrix(self) -> np.ndarray:
        """3x3 homogeneous matrix mapping ego points to parent points."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    def compose(self, other: "Pose2D") -> "Pose2D":
        """``self ∘ other``: ``other`` is expressed in the frame of ``self``."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(self.x + c * other.x - s * other.y, self.y + s * other.x + c * other.y,
                      wrap_angle(self.yaw + other.yaw))

    __matmul__ = compose

    def inverse(self) -> "Pose2D":
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(-(c * self.x + s * self.y), s * self.x - c * self.y, wrap_angle(-self.yaw))

    def transform(self, points: np.ndarray) -> np.ndarray:
        """Map (N, 2) ego points to the parent frame."""
        p = np.asarray(points, dtype=float)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array([[c, -s], [s, c]])
        return p @ rot.T + np.array([self.x, self.y])

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])

    def distance(self, other: "Pose2D") -> float:
        return math.hypot(self.x - other.x, self.y - other.y)

    def yaw_error(self, other: "Pose2D") -> float:
        """Absolute heading difference in radians, in ``[0, pi]``."""
        return abs(angle_diff(self.yaw, other.yaw))


def four_numbers(v, what: str) -> tuple[float, float, float, float]:
    """``v`` (x_min, y_min, x_max, y_max) as four finite floats, else ValueError naming ``what``. A string was
    read one character at a time: ``"0,0,500,500"`` failed with "could not convert string to float: ','" and
    ``"1289"`` passed as (1, 2, 8, 9)."""
    items = None
    if not isinstance(v, (str, bytes, Mapping)) and isinstance(v, Iterable):
        items = list(v)
    if (items is None or len(items) != 4
            or not all(is_finite_number(x) for x in items)):
        raise ValueError(f"{what} must be 4 finite numbers (x_min, y_min, x_max, y_max), got {v!r:.80}")
    return tuple(float(x) for x in items)


def _check_res(resolution: float) -> float:
    # numpy's float32 / int64 too; a string ("0.5") or a bool is no resolution
    if not is_finite_number(resolution, positive=True):
        raise ValueError(f"resolution must be a positive finite number, got {resolution!r}")
    return float(resolution)


def _shape_of(extent_m: float, resolution: float, what: str) -> int:
    n = extent_m / resolution
    r = round(n)
    if r <= 0 or abs(n - r) > 1e-6 * max(1.0, abs(n)):
        raise ValueError(f"{what} extent {extent_m} m is not a whole number of {resolution} m pixels")
    return int(r)


#: a value within this many pixels of a grid line counts as on it when snapping, so
#: float noise (``0.1 * 3``) never grows a canvas by a whole pixel
SNAP_EPS = 1e-6

_ROUNDING = {"down": lambda f: math.floor(f + SNAP_EPS), "up": lambda f: math.ceil(f - SNAP_EPS),
             "nearest": round}


def bounds_within(inner: Iterable[float], outer: Iterable[float], tol: float = 1e-6) -> bool:
    """Whether the box ``inner`` (x_min, y_min, x_max, y_max) lies inside ``outer``, up to ``tol`` metres (a
    window read from a file as 499.99999999 of a 500 m map is inside it). The one inside-the-map test: a frame's
    (:meth:`MapFrame.contains`) and an index's, which holds its map's bounds but no pixel size."""
    a, b = tuple(outer), tuple(inner)
    return b[0] >= a[0] - tol and b[1] >= a[1] - tol and b[2] <= a[2] + tol and b[3] <= a[3] + tol


def grid_steps(value: float, origin: float, resolution: float, how: str) -> int:
    """Whole pixels of ``resolution`` from ``origin`` to ``value`` along one axis.

    ``how`` is ``"down"`` (floor) or ``"up"`` (ceil), each treating a value within
    :data:`SNAP_EPS` pixels of a grid line as on it, or ``"nearest"`` (Python's ``round``:
    halves go to the even neighbour). Every pixel-grid snap of the library is this
    count; ``origin + steps * resolution`` is the snapped coordinate.
    """
    if how not in _ROUNDING:
        raise ValueError(f"how must be one of {sorted(_ROUNDING)}, got {how!r}")
    return int(_ROUNDING[how]((value - origin) / resolution))


class _PixelGrid:
    """Point -> pixel lookups shared by :class:`MapFrame` (world points) and :class:`EgoFrame` (ego
    points): each frame gives ``to_pixel`` and ``shape``."""

    def rowcol(self, xy) -> np.ndarray:
        """Integer (row, col) (..., 2) of the pixel holding each point (..., 2)."""
        uv = self.to_pixel(xy)
        return np.stack([np.floor(uv[..., 1]), np.floor(uv[..., 0])], -1).astype(int)

    def to_cv(self, xy) -> np.ndarray:
        """Points (..., 2) -> OpenCV pixel coordinates (..., 2) float (see :func:`cv_from_continuous`)."""
        return cv_from_continuous(self.to_pixel(xy))

    def cv_fixed(self, xy, shift: int, offset: float = 0.0) -> np.ndarray:
        """Points (..., 2) -> OpenCV fixed-point coordinates int32 with ``shift`` fractional bits (cv2's
        drawing ``shift``), on a canvas padded by ``offset`` pixels on the top and left."""
        uv = self.to_cv(xy)
        if offset:
            uv = uv + offset
        return np.round(uv * (1 << shift)).astype(np.int32)

    def flat_index(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """(flat pixel index ``row * W + col``, inside the canvas) of each point (..., 2); the index of
        a point off the canvas is meaningless (mask it with ``inside``)."""
        rc = self.rowcol(xy)
        h, w = self.shape
        r, c = rc[..., 0], rc[..., 1]
        return r * w + c, (r >= 0) & (r < h) & (c >= 0) & (c < w)

    def lookup(self, grid: np.ndarray, xy, fill=0) -> np.ndarray:
        """``grid`` (H, W) on this frame at the pixel holding each point (..., 2) (nearest), ``fill``
        off the canvas; the result has ``grid``'s dtype."""
        grid = np.asarray(grid)
        if grid.shape != self.shape:
            raise ValueError(f"grid shape {grid.shape} != frame shape {self.shape}")
        flat, inside = self.flat_index(xy)
        out = np.full(inside.shape, fill, grid.dtype)
        out[inside] = grid.reshape(-1)[flat[inside]]
        return out


@dataclass(frozen=True)
class MapFrame(_PixelGrid):
    """A north-up world canvas: world bounds plus resolution.

    Parameters
    ----------
    bounds : (x_min, y_min, x_max, y_max)
        World metres. The extent must be a whole number of pixels.
    resolution : float
        Metres per pixel.
    """

    bounds: tuple[float, float, float, float]
    resolution: float

    def __post_init__(self):
        b = four_numbers(self.bounds, "bounds")
        if not (b[2] > b[0] and b[3] > b[1]):
            raise ValueError(f"bounds must satisfy x_max > x_min and y_max > y_min, got {b}")
        object.__setattr__(self, "bounds", b)
        object.__setattr__(self, "resolution", _check_res(self.resolution))
        _shape_of(b[2] - b[0], self.resolution, "x")
        _shape_of(b[3] - b[1], self.resolution, "y")

    @staticmethod
    def snap_bounds(bounds: Iterable[float], resolution: float, origin: tuple[float, float] = (0.0, 0.0)
                    ) -> tuple[float, float, float, float]:
        """``bounds`` grown outwards to the pixel grid of ``resolution`` through ``origin``.

        Each corner becomes ``origin + grid_steps(...) * resolution`` (down for the
        minima, up for the maxima; see :func:`grid_steps` for the tolerance). Empty
        bounds on a grid line stay empty: the caller decides whether that is an error.
        """
        x0, y0, x1, y1 = (float(v) for v in bounds)
        ox, oy = float(origin[0]), float(origin[1])
        r = resolution
        return (ox + grid_steps(x0, ox, r, "down") * r, oy + grid_steps(y0, oy, r, "down") * r,
                ox + grid_steps(x1, ox, r, "up") * r, oy + grid_steps(y1, oy, r, "up") * r)

    @classmethod
    def snapped(cls, bounds: Iterable[float], resolution: float, origin: tuple[float, float] = (0.0, 0.0)
                ) -> "MapFrame":
        """The frame of :meth:`snap_bounds` (``bounds`` must span at least a pixel once snapped)."""
        return cls(cls.snap_bounds(bounds, resolution, origin), resolution)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        x0, y0, x1, y1 = self.bounds
        return (_shape_of(y1 - y0, self.resolution, "y"), _shape_of(x1 - x0, self.resolution, "x"))

    @property
    def center(self) -> np.ndarray:
        x0, y0, x1, y1 = self.bounds
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    def pixel_from_world(self) -> np.ndarray:
        """3x3 matrix: world (x, y, 1) -> continuous pixel (u, v, 1)."""
        x0, _, _, y1 = self.bounds
        r = self.resolution
        return np.array([[1 / r, 0.0, -x0 / r], [0.0, -1 / r, y1 / r], [0.0, 0.0, 1.0]])

    def to_pixel(self, xy) -> np.ndarray:
        """World (..., 2) -> continuous pixel (u, v) (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        x0, _, _, y1 = self.bounds
        return np.stack([(xy[..., 0] - x0) / self.resolution, (y1 - xy[..., 1]) / self.resolution], -1)

    def to_world(self, uv) -> np.ndarray:
        """Continuous pixel (u, v) (..., 2) -> world (..., 2)."""
        uv = np.asarray(uv, dtype=float)
        x0, _, _, y1 = self.bounds
        return np.stack([x0 + uv[..., 0] * self.resolution, y1 - uv[..., 1] * self.resolution], -1)

    def pixel_center(self, row, col) -> np.ndarray:
        return self.to_world(np.stack([np.asarray(col) + 0.5, np.asarray(row) + 0.5], -1))

    def contains(self, bounds: Iterable[float], tol: float = 1e-6) -> bool:
        return bounds_within(bounds, self.bounds, tol)

    def crop_slices(self, bounds) -> tuple[slice, slice, "MapFrame"]:
        """Row/col slices of the pixels covering ``bounds`` and the frame of that crop.

        The crop is snapped outwards to this frame's pixel grid, so its bounds may
        exceed ``bounds`` by less than one pixel; the crop frame tells the exact ones.
        """
        if not self.contains(bounds):
            raise ValueError(f"bounds {tuple(bounds)} are not inside the map bounds {self.bounds}")
        x0, y0, x1, y1 = bounds
        H, W = self.shape
        r = self.resolution
        c0 = max(0, grid_steps(x0, self.bounds[0], r, "down"))
        c1 = min(W, grid_steps(x1, self.bounds[0], r, "up"))
        # rows count down from the north edge
        r0 = max(0, grid_steps(self.bounds[3], y1, r, "down"))
        r1 = min(H, grid_steps(self.bounds[3], y0, r, "up"))
        frame = MapFrame((self.bounds[0] + c0 * r, self.bounds[3] - r1 * r,
                          self.bounds[0] + c1 * r, self.bounds[3] - r0 * r), r)
        return slice(r0, r1), slice(c0, c1), frame


#: the edge of the paper's BEV query, metres (100 m x 100 m around the vehicle): the builders' and
#: renderers' default canvas
QUERY_M = 100.0


@dataclass(frozen=True)
class EgoFrame(_PixelGrid):
    """A forward-up, ego-centred canvas (the BEV query).

    Parameters
    ----------
    shape : (H, W)
        Pixels; the paper uses 200 x 200 at 0.5 m/px (100 m x 100 m).
    resolution : float
        Metres per pixel.
    """

    shape: tuple[int, int]
    resolution: float

    def __post_init__(self):
        h, w = (int(v) for v in self.shape)
        if h <= 0 or w <= 0:
            raise ValueError(f"shape must be positive, got {self.shape}")
        object.__setattr__(self, "shape", (h, w))
        object.__setattr__(self, "resolution", _check_res(self.resolution))

    @classmethod
    def square(cls, size_m: float = 100.0, resolution: float = 0.5) -> "EgoFrame":
        n = _shape_of(size_m, resolution, "query")
        return cls((n, n), resolution)

    @property
    def extent_m(self) -> tuple[float, float]:
        """(forward extent, lateral extent) in metres."""
        return (self.shape[0] * self.resolution, self.shape[1] * self.resolution)

    def at(self, resolution: float) -> "EgoFrame":
        """The same ego area at ``resolution``; ValueError when an extent is not a whole number of its
        pixels (a 100 m query at 0.3 m/px would be 99.9 m or 100.2 m, a different area)."""
        r = _check_res(resolution)
        fh, fl = self.extent_m
        return EgoFrame((_shape_of(fh, r, "forward"), _shape_of(fl, r, "lateral")), r)

    def pixel_from_ego(self) -> np.ndarray:
        """3x3 matrix: ego (x fwd, y left, 1) -> continuous pixel (u, v, 1)."""
        h, w = self.shape
        r = self.resolution
        return np.array([[0.0, -1 / r, w / 2], [-1 / r, 0.0, h / 2], [0.0, 0.0, 1.0]])

    def to_pixel(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        h, w = self.shape
        return np.stack([w / 2 - xy[..., 1] / self.resolution, h / 2 - xy[..., 0] / self.resolution], -1)

    def to_ego(self, uv) -> np.ndarray:
        uv = np.asarray(uv, dtype=float)
        h, w = self.shape
        return np.stack([(h / 2 - uv[..., 1]) * self.resolution, (w / 2 - uv[..., 0]) * self.resolution], -1)

    def pixel_centers_ego(self) -> np.ndarray:
        """(H, W, 2) ego coordinates of every pixel centre."""
        h, w = self.shape
        vv, uu = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
        return self.to_ego(np.stack([uu, vv], -1))


def pixel_transform(dst_pixel_from_metric: np.ndarray, pose: Pose2D,
                    src_pixel_from_metric: np.ndarray) -> np.ndarray:
    """3x3 continuous-pixel transform from a source canvas to a destination canvas.

    ``pose`` expresses the source canvas' metric frame in the destination's metric
    frame (e.g. the ego pose in the world when the source is a query and the
    destination a map).
    """
    return dst_pixel_from_metric @ pose.matrix() @ np.linalg.inv(src_pixel_from_metric)


def warp_layers(layers: np.ndarray, dst_from_src: np.ndarray, dst_shape: tuple[int, int], *,
                interpolation: str = "linear", fill: float = 0.0) -> np.ndarray:
    """Resample a (C, H, W) or (H, W) stack into another canvas.

    Parameters
    ----------
    layers : ndarray, (C, H, W) or (H, W)
        Source stack (bool, uint8 or float). Bool input is warped as float.
    dst_from_src : (3, 3) ndarray
        Continuous-pixel transform source -> destination (see :func:`pixel_transform`).
    dst_shape : (H, W)
        Destination size.
    interpolation : {"linear", "nearest"}
    fill : float
        Value outside the source.

    Returns
    -------
    ndarray, (C, H, W) or (H, W), float32 (bool input with "nearest" stays bool).
    """
    import cv2

    squeeze = layers.ndim == 2
    stack = layers[None] if squeeze else layers
    was_bool = stack.dtype == bool
    src = stack.astype(np.float32) if stack.dtype != np.float32 else stack
    m = CV_FROM_CONTINUOUS @ np.asarray(dst_from_src, float) @ np.linalg.inv(CV_FROM_CONTINUOUS)
    flags = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}[interpolation]
    h, w = int(dst_shape[0]), int(dst_shape[1])
    out = np.empty((src.shape[0], h, w), np.float32)
    # cv2 handles at most 4 channels per call reliably for remap; warp layer by layer
    for i in range(src.shape[0]):
        out[i] = cv2.warpAffine(src[i], m[:2], (w, h), flags=flags,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=float(fill))
    if was_bool and interpolation == "nearest":
        out = out > 0.5
    return out[0] if squeeze else out


def rotated_stack(stack: np.ndarray, yaws: Sequence[float], *, dst_pixel_from_world: np.ndarray,
                  src_pixel_from_ego: np.ndarray, dst_shape: tuple[int, int], per_call: int = 4,
                  live: Sequence[int] | None = None) -> np.ndarray:
    """A (C, H, W) ego-frame stack drawn on a north-up canvas at each heading (bilinear).

    The ego sits at the canvas' world origin with heading ``yaw``; the same warp as
    :func:`warp_layers` of ``pixel_transform(dst, Pose2D(0, 0, yaw), src)``.
    ``per_call`` channels go through one ``cv2.warpAffine`` call: 4 (its most) is fastest on
    small canvases, where the per-call cost dominates; 1 gives exactly ``warp_layers``' values
    (cv2's multi-channel path differs from its one-channel path by float rounding) and skips
    channels that are zero everywhere (their warp is zero); ``live``: those that are not, when the
    caller knows them already (a stack warped at many headings, batch by batch).

    Returns
    -------
    (R, C, h, w) float32
    """
    import cv2

    if per_call not in (1, 4):
        raise ValueError(f"per_call must be 1 or 4, got {per_call}")
    stack = np.asarray(stack, np.float32)
    c = stack.shape[0]
    h, w = int(dst_shape[0]), int(dst_shape[1])
    if per_call == 1:
        live = [k for k in range(c) if stack[k].any()] if live is None else list(live)
        out = np.zeros((len(yaws), c, h, w), np.float32)
    else:
        # channels last, in groups of 4 (each group transposed from the stack: one copy, not two)
        groups = [(g, np.ascontiguousarray(stack[g:g + 4].transpose(1, 2, 0))) for g in range(0, c, 4)]
        out = np.empty((len(yaws), c, h, w), np.float32)
    src_from_pixel = np.linalg.inv(src_pixel_from_ego)
    kw = dict(flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    for i, yaw in enumerate(yaws):
        cs, sn = math.cos(float(yaw)), math.sin(float(yaw))
        rot = np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]])  # Pose2D(0, 0, yaw).matrix()
        m = (CV_FROM_CONTINUOUS @ (dst_pixel_from_world @ rot @ src_from_pixel) @ _CONTINUOUS_FROM_CV)[:2]
        if per_call == 1:
            for k in live:
                cv2.warpAffine(stack[k], m, (w, h), dst=out[i, k], **kw)
            continue
        for g, src in groups:
            part = cv2.warpAffine(src, m, (w, h), **kw)
            # planes written one group at a time (a channels-last buffer transposed at the end
            # costs more than the warps)
            out[i, g:g + 4] = part.transpose(2, 0, 1) if part.ndim == 3 else part
    return out


_CONTINUOUS_FROM_CV = np.linalg.inv(CV_FROM_CONTINUOUS)
