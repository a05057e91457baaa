"""Semantic rasters that carry their geometry: BEV queries and base maps.

A raster is a class stack ``layers`` of shape (C, H, W) plus its class names and
its canvas (:class:`~bevclassic.geometry.EgoFrame` for a BEV query,
:class:`~bevclassic.geometry.MapFrame` for a base map). BEV rasters also carry a
validity mask: pixels the sensors did not observe are *unknown*, not "no road".

The map beyond a window is unknown too, and the two kinds of canvas the search cuts from a
map say so in the way their consumer needs: the retrievers' feature canvas
(``retrieval._features.map_canvas``) holds zeros there plus a validity channel, which the
retrievers hand to the NCC kernels (:mod:`bevclassic.ncc`) as the map's known part; the
aligners' class canvas (``alignment._search.class_canvas``) holds each class's mean over the
known part, so OpenCV's unmasked correlations and ECC see no structure (no edge, no
variance) there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ._checks import is_finite_number
from .errors import InputError
from .geometry import QUERY_M, EgoFrame, MapFrame, Pose2D, pixel_transform, warp_layers
from .limits import Limit, positive_number

__all__ = [
    "CLASSES", "MARKING_CLASSES", "BEVRaster", "MapRaster", "encode_bitmask", "decode_bitmask",
    "read_bitmask_png", "read_bitmask_bits", "write_bitmask_png", "render_query", "project_query_to_map",
    "RasterTooLargeError", "check_raster_size", "max_raster_mb", "set_max_raster_mb", "MAX_RASTER_ENV",
    "DEFAULT_MAX_RASTER_MB", "positive_finite", "downsample", "DRAW_SHIFT", "fill_polygons", "draw_polylines",
    "fill_disc",
]

#: The paper's six classes, in the order of the dataset format's default header.
CLASSES: tuple[str, ...] = ("drivable_area", "ped_crossing", "walkway", "stop_line",
                            "carpark_area", "divider")
#: The classes painted on the road surface: thin, and seen by perception only near the sensor,
#: so corruption, retrieval and fusion treat them apart from the area classes.
MARKING_CLASSES: tuple[str, ...] = ("ped_crossing", "stop_line", "divider")


# --- the one raster-size guard --------------------------------------------------------------
#: environment variable holding the raster-size limit in MiB (``--max-raster-mb`` sets it per run)
MAX_RASTER_ENV = "BEVCLASSIC_MAX_RASTER_MB"
#: how the refusal says to raise the limit: the environment variable works for every command and
#: the library (only some commands have ``--max-raster-mb``; the CLI adds it where it exists)
RAISE_LIMIT_HINT = f"raise the limit with the environment variable {MAX_RASTER_ENV}=MiB"
#: default limit of one raster allocation, MiB. 2 GiB: a 6-class map rasterizes at ~3 bytes per
#: pixel and class, so this is ~110 Mpx (a 5 km x 5 km city at 0.5 m/px; every real map of the
#: project is under 25 Mpx) and leaves room on an 8-16 GB laptop; a window of 20 km x 20 km at
#: 0.5 m/px (1.6 Gpx, 18.8 GB measured) is refused before any memory is touched.
DEFAULT_MAX_RASTER_MB = 2048.0


class RasterTooLargeError(InputError):
    """A raster that the user's window / resolution / file asks for exceeds the size limit."""


def positive_finite(value, *, what: str, key: str | None = None) -> float:
    """``value`` as a positive finite float, else an :class:`InputError` naming ``key``
    ("{what} must be a positive number, got ..."). A bool or a string is no number (``True`` drew a 1 m
    cell, ``"0.5"`` passed as 0.5); a limit read from the environment is :func:`~bevclassic.limits.positive_number`."""
    if not is_finite_number(value, positive=True):
        raise InputError(f"{what} must be a positive number, got {value!r}", key=key)
    return float(value)


def _valid_limit(v, where: str) -> float:
    return positive_number(v, where, "the raster-size limit (MiB)")


_RASTER_LIMIT = Limit(MAX_RASTER_ENV, DEFAULT_MAX_RASTER_MB, _valid_limit)


def set_max_raster_mb(mb: float | None) -> None:
    """Set the raster-size limit of this process in MiB (None: back to the environment/default)."""
    _RASTER_LIMIT.set(mb, "--max-raster-mb")


def max_raster_mb() -> float:
    """The limit in force: :func:`set_max_raster_mb`, else ``$BEVCLASSIC_MAX_RASTER_MB``, else
    :data:`DEFAULT_MAX_RASTER_MB`."""
    return _RASTER_LIMIT.get()


def check_raster_size(shape: Sequence[int], channels: int = 1, bytes_per_value: float = 1.0, *,
                      what: str = "raster", file=None, line: int | None = None, key: str | None = None) -> int:
    """Estimate the bytes of a raster before it is allocated and refuse it above the limit.

    Parameters
    ----------
    shape : (H, W) pixels.
    channels : layers (classes) allocated at once.
    bytes_per_value : bytes per pixel and channel at the allocation's peak (temporary copies
        included, e.g. 3 for rasterization: uint8 canvas, bool copy, stacked result).
    what, file, line, key : named in the message (e.g. "map window [0, 0, 20000, 20000] at 0.5 m/px").

    Returns
    -------
    The estimated bytes.

    Raises
    ------
    RasterTooLargeError
        Above :func:`max_raster_mb`; the message gives the size, the limit and how to raise it.
    """
    h, w = (int(v) for v in shape)
    if h <= 0 or w <= 0:
        raise InputError(f"{what}: empty raster ({h} x {w} px)", file=file, line=line, key=key)
    n = float(h) * float(w) * max(int(channels), 1) * float(bytes_per_value)
    limit = max_raster_mb()
    if n > limit * 2 ** 20:
        size = (f"{n / 2 ** 30:.3g} GiB" if n >= 2 ** 40 else f"{n / 2 ** 30:.2f} GiB" if n >= 2 ** 30
                else f"{n / 2 ** 20:.1f} MiB")
        size = size if math.isfinite(n) else "far more than any memory holds"
        # --res 1e-300 wrote two 300-digit pixel counts and "about inf GiB"
        px = " x ".join(str(v) if v < 10 ** 9 else f"{float(v):.3g}" for v in (w, h))
        raise RasterTooLargeError(
            f"{what} would be {px} px x {channels} layer(s), about {size}, above the "
            f"{limit:g} MiB raster limit; use a smaller window or a coarser resolution, or "
            f"{RAISE_LIMIT_HINT}", file=file, line=line, key=key)
    return int(n)


def _check_classes(classes: Sequence[str], n_layers: int) -> tuple[str, ...]:
    classes = tuple(str(c) for c in classes)
    if len(classes) != n_layers:
        raise ValueError(f"{n_layers} layers but {len(classes)} class names {classes}")
    if len(set(classes)) != len(classes):
        raise ValueError(f"duplicate class names in {classes}")
    return classes


@dataclass(frozen=True, eq=False)
class BEVRaster:
    """An ego-centred, forward-up semantic raster (a BEV query).

    Attributes
    ----------
    layers : ndarray, (C, H, W) float32 in [0, 1]
        Per-class evidence (1 = the class is there).
    classes : tuple of str
        Name of each layer.
    frame : EgoFrame
        Canvas geometry (shape, resolution; ego origin at the centre).
    valid : ndarray, (H, W) bool
        True where the sensors observed the ground; False = unknown.
    """

    layers: np.ndarray
    classes: tuple[str, ...]
    frame: EgoFrame
    valid: np.ndarray = field(default=None)

    def __post_init__(self):
        layers = np.asarray(self.layers)
        if layers.ndim != 3:
            raise ValueError(f"layers must be (C, H, W), got shape {layers.shape}")
        if layers.shape[1:] != self.frame.shape:
            raise ValueError(f"layers shape {layers.shape[1:]} != frame shape {self.frame.shape}")
        layers = layers.astype(np.float32, copy=False)
        if not np.all(np.isfinite(layers)):
            raise ValueError("layers contain NaN or inf")
        object.__setattr__(self, "layers", layers)
        object.__setattr__(self, "classes", _check_classes(self.classes, layers.shape[0]))
        given = None if self.valid is None else np.asarray(self.valid)
        if given is not None and given.dtype.kind in "fc" and not np.all(np.isfinite(given)):
            # NaN is true as a bool: a float mask with NaN for "not seen" counted those pixels as observed
            raise ValueError("valid mask holds NaN or inf; it is True where the ground was observed, False where "
                             "not (a float raster's NaN pixels: valid=np.isfinite(raster))")
        valid = np.ones(self.frame.shape, bool) if given is None else given.astype(bool, copy=False)
        if valid.shape != self.frame.shape:
            raise ValueError(f"valid mask shape {valid.shape} != frame shape {self.frame.shape}")
        object.__setattr__(self, "valid", valid)

    @property
    def resolution(self) -> float:
        return self.frame.resolution

    @property
    def shape(self) -> tuple[int, int]:
        return self.frame.shape

    def layer(self, name: str) -> np.ndarray:
        return self.layers[self.classes.index(name)]

    def with_classes(self, classes: Sequence[str]) -> "BEVRaster":
        """Reorder / subset / extend layers to ``classes`` (missing ones are empty)."""
        out = np.zeros((len(classes),) + self.shape, np.float32)
        for i, c in enumerate(classes):
            if c in self.classes:
                out[i] = self.layers[self.classes.index(c)]
        return BEVRaster(out, tuple(classes), self.frame, self.valid)

    def resampled(self, resolution: float, shape: tuple[int, int] | None = None) -> "BEVRaster":
        """The same ego area at another resolution (linear for layers; a pixel more than half observed is valid),
        or, with ``shape``, the ego-centred ``shape`` at ``resolution``. ValueError when ``shape`` is
        not given and the extent is not a whole number of ``resolution`` pixels (see ``EgoFrame.at``)."""
        if shape is None:
            shape = self.frame.at(resolution).shape
        check_raster_size(shape, len(self.classes) + 1, 8.0, what=f"BEV query resampled to {resolution} m/px")
        dst = EgoFrame(shape, resolution)
        m = pixel_transform(dst.pixel_from_ego(), Pose2D.identity(), self.frame.pixel_from_ego())
        layers = warp_layers(self.layers, m, dst.shape, interpolation="linear")
        valid = warp_layers(self.valid.astype(np.float32), m, dst.shape, interpolation="linear") > 0.5
        return BEVRaster(layers, self.classes, dst, valid)

    def to_bitmask(self, threshold: float = 0.5) -> np.ndarray:
        """(H, W) uint8 bitmask; unknown pixels are 0 (the format has no 'unknown')."""
        return encode_bitmask((self.layers >= threshold) & self.valid[None])


@dataclass(frozen=True, eq=False)
class MapRaster:
    """A north-up base map raster with its world bounds.

    Attributes
    ----------
    layers : ndarray, (C, H, W) bool
    classes : tuple of str
    frame : MapFrame
    """

    layers: np.ndarray
    classes: tuple[str, ...]
    frame: MapFrame

    def __post_init__(self):
        layers = np.asarray(self.layers)
        if layers.ndim != 3:
            raise ValueError(f"layers must be (C, H, W), got shape {layers.shape}")
        if layers.shape[1:] != self.frame.shape:
            (h, w), (fh, fw) = layers.shape[1:], self.frame.shape
            x0, y0, x1, y1 = self.frame.bounds
            # the sizes in 6 digits: a resolution of 1e-300 printed a frame shape of two 300-digit numbers
            square = w and h and math.isclose((x1 - x0) / w, (y1 - y0) / h)
            fits = f" (they fit those bounds at {(x1 - x0) / w:g} m/px)" if square else ""
            raise ValueError(f"layers are {h} x {w} px, but bounds {self.frame.bounds} at "
                             f"{self.frame.resolution:g} m/px make {fh:.6g} x {fw:.6g} px{fits}")
        object.__setattr__(self, "layers", layers.astype(bool, copy=False))
        object.__setattr__(self, "classes", _check_classes(self.classes, layers.shape[0]))

    @property
    def resolution(self) -> float:
        return self.frame.resolution

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self.frame.bounds

    def layer(self, name: str) -> np.ndarray:
        return self.layers[self.classes.index(name)]

    def crop(self, bounds) -> "MapRaster":
        """The part covering ``bounds`` (snapped outwards to whole pixels)."""
        rs, cs, frame = self.frame.crop_slices(bounds)
        return MapRaster(self.layers[:, rs, cs], self.classes, frame)

    def with_classes(self, classes: Sequence[str]) -> "MapRaster":
        out = np.zeros((len(classes),) + self.frame.shape, bool)
        for i, c in enumerate(classes):
            if c in self.classes:
                out[i] = self.layers[self.classes.index(c)]
        return MapRaster(out, tuple(classes), self.frame)

    def to_bitmask(self) -> np.ndarray:
        return encode_bitmask(self.layers)


# --- bitmask codec ---------------------------------------------------------------------
def encode_bitmask(layers: np.ndarray) -> np.ndarray:
    """(C, H, W) bool -> (H, W) uint8 with bit ``1 << i`` set where class ``i`` is present."""
    layers = np.asarray(layers, bool)
    if layers.shape[0] > 8:
        raise ValueError(f"a bitmask holds at most 8 classes, got {layers.shape[0]}")
    out = np.zeros(layers.shape[1:], np.uint8)
    for i in range(layers.shape[0]):
        out |= (layers[i].astype(np.uint8) << i)
    return out


def decode_bitmask(mask: np.ndarray, n_classes: int) -> np.ndarray:
    """(H, W) uint8 -> (C, H, W) bool."""
    mask = np.asarray(mask)
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise ValueError(f"bitmask must be a 2D uint8 array, got {mask.dtype} {mask.shape}")
    out = np.empty((n_classes,) + mask.shape, bool)  # written layer by layer: a uint8 stack first took twice
    for i in range(n_classes):
        np.not_equal(mask & np.uint8(1 << i), 0, out=out[i])
    return out


def read_bitmask_png(path: str | Path, n_classes: int, *, key: str | None = None,
                     file_for_errors: str | Path | None = None, line: int | None = None) -> np.ndarray:
    """Read a single-channel 8-bit PNG bitmask and decode it to (C, H, W) bool.

    Errors name the referencing file, line and key when given, and the PNG itself.
    """
    return decode_bitmask(read_bitmask_bits(path, n_classes, key=key, file_for_errors=file_for_errors, line=line),
                          n_classes)


def read_bitmask_bits(path: str | Path, n_classes: int, *, key: str | None = None,
                      file_for_errors: str | Path | None = None, line: int | None = None) -> np.ndarray:
    """:func:`read_bitmask_png` before decoding: the (H, W) uint8 bitmask, one byte a pixel (the decoded
    stack takes ``n_classes``), checked the same way."""
    import cv2

    path = Path(path)
    where = dict(file=file_for_errors or path, line=line, key=key)
    if not path.is_file():
        raise InputError(f"raster file not found: {path}", **where)
    ihdr = png_ihdr(path)
    if ihdr is not None:
        w, h, depth, color = ihdr
        problem = bitmask_header_problem(depth, color)
        if problem:
            raise InputError(f"{path} {problem}", **where)
        check_raster_size((h, w), n_classes + 1, 1.0, what=f"bitmask {path}", **where)
        if png_truncated(path):  # was "cannot decode image ... (not a PNG?)", after libpng's print
            raise InputError(f"{path} is a PNG without its IEND chunk: a truncated file (copy cut short?)", **where)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode image {path} (not a PNG?)", **where)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise InputError(f"{path} must be a single-channel 8-bit PNG, got "
                         f"{img.dtype} with shape {img.shape}", **where)
    if n_classes < 8 and np.any(img >> n_classes):
        raise InputError(f"{path} sets bits above the {n_classes} declared classes", **where)
    return img


#: PNG colour types by number (the IHDR chunk's byte 25)
PNG_COLOR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale+alpha", 6: "RGBA"}


def png_ihdr(path: str | Path) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk without decoding it; None when the
    file does not start as a PNG."""
    with open(path, "rb") as f:
        head = f.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big"), head[24], head[25]


def png_truncated(path: str | Path) -> bool:
    """True when a PNG lacks its closing IEND chunk in its last 4 KiB: a file cut short, which the decoder
    refuses only after libpng printed "libpng error: Read Error" to the terminal (a JPEG it even decodes)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 4096))
        return b"IEND" not in f.read()


def bitmask_header_problem(depth: int, color: int) -> str | None:
    """Why a PNG of this bit depth and colour type cannot hold a bitmask (None: it can). The decoder scales
    a 1/2/4-bit grey value up to 8 bits (4-bit 1 -> 17 = bits 0 and 4) and turns a palette into colour, so
    the header decides, not the decoded pixels."""
    if depth == 8 and color == 0:
        return None
    return (f"must be a single-channel 8-bit PNG bitmask, got "
            f"{PNG_COLOR_TYPES.get(color, f'colour type {color}')} at {depth} bit")


def write_image(path: str | Path, image: np.ndarray, params: Sequence[int] = ()) -> Path:
    """Write ``image`` (as ``cv2.imwrite`` takes it) in the format of ``path``'s suffix, whole or not at
    all (parent folders created). cv2.imwrite said only False on a full disk ("could not write ...",
    no reason; an unchecked call left a torn file): an error names the file and the reason."""
    import cv2

    from ._io import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode(path.suffix, image, list(params))
    if not ok:
        raise ValueError(f"could not encode {path}: OpenCV writes no {path.suffix!r} image of "
                         f"{image.dtype} {image.shape}")
    atomic_write_bytes(path, encoded.tobytes(), sync=False)
    return path


def write_bitmask_png(path: str | Path, layers: np.ndarray) -> None:
    """Write (C, H, W) bool as a lossless single-channel PNG (atomically)."""
    write_image(path, encode_bitmask(layers))


# --- the one block-mean downsampler ----------------------------------------------------------
def downsample(a: np.ndarray, f) -> np.ndarray:
    """Mean over ``f x f`` blocks (or ``(fy, fx)``) of the last two axes, float32; their sizes must divide by
    the factor. (The aligners' ``alignment._search.area_resize`` resamples to any shape, cv2's INTER_AREA.)"""
    fy, fx = (f, f) if isinstance(f, (int, np.integer)) else (int(f[0]), int(f[1]))
    a = np.asarray(a, np.float32)
    if fy == fx == 1:
        return a
    h, w = a.shape[-2:]
    if h % fy or w % fx:
        raise ValueError(f"shape {(h, w)} does not divide by {(fy, fx) if fy != fx else fy}")
    out = np.zeros(a.shape[:-2] + (h // fy, w // fx), np.float32)
    # fy*fx strided adds are several times faster than reshape(...).mean(axis=(-3, -1))
    for di in range(fy):
        for dj in range(fx):
            out += a[..., di::fy, dj::fx]
    out *= 1.0 / (fy * fx)
    return out


# --- world shapes drawn on a canvas (the synthetic town and the vector-map rasterizer) --------
#: fractional bits of the drawn vertices (cv2's ``shift``): 1/16 px, so sub-pixel positions survive
DRAW_SHIFT = 4


def _fixed(frame: MapFrame, shapes, pad: float, corner: tuple[int, int]) -> list[np.ndarray]:
    pts = [frame.cv_fixed(np.asarray(s, float), DRAW_SHIFT, pad) for s in shapes]
    if corner != (0, 0):  # a whole-pixel move: exact in fixed point
        d = np.array(corner) * (1 << DRAW_SHIFT)
        pts = [(p - d).astype(np.int32) for p in pts]
    return pts


def fill_polygons(img: np.ndarray, frame: MapFrame, rings, value=1, *, pad: float = 0.0,
                  corner: tuple[int, int] = (0, 0)) -> None:
    """Fill world polygons (a list of (N, 2) rings; one call, so a polygon's holes, given after its outline,
    stay empty) on ``img``, the canvas of ``frame`` padded by ``pad`` pixels on the top and left, or, with
    ``corner`` = (col, row), the crop of it whose top-left pixel that is. cv2 sets every pixel the outline
    touches (8-connected): a polygon grows by half a pixel per side."""
    import cv2

    if len(rings):
        cv2.fillPoly(img, _fixed(frame, rings, pad, corner), value, lineType=cv2.LINE_8, shift=DRAW_SHIFT)


def draw_polylines(img: np.ndarray, frame: MapFrame, lines, value=1, *, thickness: int = 1,
                   pad: float = 0.0) -> None:
    """Draw open world polylines (a list of (N, 2)) ``thickness`` pixels wide (8-connected) on the canvas of
    ``frame`` padded by ``pad`` pixels (see :func:`fill_polygons`)."""
    import cv2

    if len(lines):
        cv2.polylines(img, _fixed(frame, lines, pad, (0, 0)), False, value, thickness=thickness,
                      lineType=cv2.LINE_8, shift=DRAW_SHIFT)


def fill_disc(img: np.ndarray, frame: MapFrame, xy, radius_m: float, value=1) -> None:
    """Fill the disc of ``radius_m`` round the world point ``xy`` on the canvas of ``frame``."""
    import cv2

    c = frame.cv_fixed(np.asarray(xy, float)[None], DRAW_SHIFT)[0]
    cv2.circle(img, (int(c[0]), int(c[1])), int(round(radius_m / frame.resolution * (1 << DRAW_SHIFT))), value,
               thickness=-1, lineType=cv2.LINE_8, shift=DRAW_SHIFT)


# --- map <-> query ---------------------------------------------------------------------
def render_query(map_raster: MapRaster, pose: Pose2D, frame: EgoFrame | None = None, *,
                 interpolation: str = "nearest") -> BEVRaster:
    """Render the ground-truth BEV query seen by an ego vehicle at ``pose`` on the map.

    Pixels that fall outside the map are marked invalid.
    """
    # a tuple pose or a bitmask array failed deep inside ("'tuple' object has no attribute 'matrix'")
    if not isinstance(map_raster, MapRaster):
        raise TypeError(f"map must be a bc.MapRaster, got {type(map_raster).__name__}: build it with "
                        "bc.as_map(bits, resolution=..., bounds=...)")
    if not isinstance(pose, Pose2D):
        raise TypeError(f"pose must be a bc.Pose2D(x, y, yaw), got {type(pose).__name__} {pose!r:.60}")
    frame = frame or EgoFrame.square(QUERY_M, map_raster.resolution)
    # float32 layers, their warp and the validity mask
    check_raster_size(frame.shape, len(map_raster.classes) + 1, 8.0, what="BEV query")
    # query pixel -> map pixel
    map_from_query = pixel_transform(map_raster.frame.pixel_from_world(), pose, frame.pixel_from_ego())
    # Only the map pixels under the query's footprint are converted and warped: a city map
    # is far larger than one query.
    h, w = frame.shape
    corners = map_from_query @ np.array([[0, w, w, 0], [0, 0, h, h], [1, 1, 1, 1]], float)
    mh, mw = map_raster.frame.shape
    c0 = int(np.clip(np.floor(corners[0].min()) - 2, 0, mw))
    c1 = int(np.clip(np.ceil(corners[0].max()) + 2, 0, mw))
    r0 = int(np.clip(np.floor(corners[1].min()) - 2, 0, mh))
    r1 = int(np.clip(np.ceil(corners[1].max()) + 2, 0, mh))
    if c1 <= c0 or r1 <= r0:  # the query lies wholly outside the map
        return BEVRaster(np.zeros((len(map_raster.classes),) + frame.shape, np.float32),
                         map_raster.classes, frame, np.zeros(frame.shape, bool))
    crop_from_map = np.array([[1.0, 0.0, -c0], [0.0, 1.0, -r0], [0.0, 0.0, 1.0]])
    query_from_crop = np.linalg.inv(crop_from_map @ map_from_query)
    crop = map_raster.layers[:, r0:r1, c0:c1]
    layers = warp_layers(crop.astype(np.float32), query_from_crop, frame.shape,
                         interpolation=interpolation)
    inside = warp_layers(np.ones(crop.shape[1:], np.float32), query_from_crop, frame.shape,
                         interpolation="nearest", fill=0.0) > 0.5
    return BEVRaster(np.clip(layers, 0, 1), map_raster.classes, frame, inside)


def project_query_to_map(query: BEVRaster, pose: Pose2D, map_frame: MapFrame, *,
                         interpolation: str = "nearest") -> tuple[np.ndarray, np.ndarray]:
    """Project a BEV query onto a map canvas at ``pose``.

    Returns
    -------
    layers : (C, H, W) float32 on ``map_frame``
    valid : (H, W) bool, where the query had observed pixels.
    """
    map_from_query = pixel_transform(map_frame.pixel_from_world(), pose, query.frame.pixel_from_ego())
    layers = warp_layers(query.layers, map_from_query, map_frame.shape, interpolation=interpolation)
    valid = warp_layers(query.valid.astype(np.float32), map_from_query, map_frame.shape,
                        interpolation="nearest") > 0.5
    return layers, valid
