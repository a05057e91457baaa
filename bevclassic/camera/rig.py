"""Pinhole cameras of a vehicle rig: intrinsics, ego-from-camera extrinsics, image I/O.

Conventions
-----------
* Camera frame: OpenCV optical frame, x right, y down, z forward (nuScenes, KITTI).
* ``K`` maps camera points to image pixels in OpenCV's convention: integer pixel
  coordinates are pixel *centres* (``(0, 0)`` is the centre of the top-left pixel).
* ``T_ego_cam`` (4 x 4) maps points of the camera frame into the ego frame
  (x forward, y left, z up, origin on the ground), as in the dataset format.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .._checks import is_finite_number
from .._io import SMALL_JSON_BYTES, load_json
from ..errors import InputError

__all__ = ["Camera", "read_image", "cameras_from_sensors", "nuscenes_rig", "NUSCENES_CAMERAS", "mounting_problem",
           "principal_point_problem", "PRINCIPAL_POINT_WARN"]

#: nuScenes surround cameras, in a clockwise order starting at the front.
NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
                    "CAM_FRONT_LEFT")


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated pinhole camera.

    Attributes
    ----------
    name : str
    K : (3, 3) float ndarray
        Intrinsics (OpenCV pixel-centre convention).
    T_ego_cam : (4, 4) float ndarray
        Camera -> ego rigid transform.
    size : (width, height)
        Image size in pixels.
    """

    name: str
    K: np.ndarray
    T_ego_cam: np.ndarray
    size: tuple[int, int]

    def __post_init__(self):
        K = np.asarray(self.K, float)
        T = np.asarray(self.T_ego_cam, float)
        from ..geometry import intrinsics_problem, rigid_transform_problem

        problem = intrinsics_problem(K)
        if problem:
            raise ValueError(f"camera {self.name}: K {problem}")
        problem = rigid_transform_problem(T)
        if problem:
            raise ValueError(f"camera {self.name}: T_ego_cam {problem}")
        w, h = (int(v) for v in self.size)
        if w <= 0 or h <= 0:
            raise ValueError(f"camera {self.name}: image size must be positive, got {self.size}")
        cx, cy = float(K[0, 2]), float(K[1, 2])
        # a principal point sits near the middle of the width (nuScenes 0.51, KITTI 0.49): one outside the
        # middle half is a K of another image size (an image resized, its K kept). Its height may lie anywhere
        # inside the image: BEV pipelines crop the sky off (nuScenes' lower half puts cy at 41 of 450)
        if not 0.25 * w < cx < 0.75 * w:
            raise ValueError(f"camera {self.name}: K's principal point ({cx:g}, {cy:g}) lies outside the middle of "
                             f"the {w} x {h} image: a K of another image size (a resized image)?")
        if not 0.0 < cy < h:
            raise ValueError(f"camera {self.name}: K's principal point ({cx:g}, {cy:g}) lies outside the {w} x {h} "
                             f"image: a K of another image size (a resized or cropped image)?")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_ego_cam", T)
        object.__setattr__(self, "size", (w, h))

    @property
    def T_cam_ego(self) -> np.ndarray:
        """(4, 4) ego -> camera."""
        return np.linalg.inv(self.T_ego_cam)

    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in the ego frame, metres."""
        return self.T_ego_cam[:3, 3].copy()

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit optical axis in the ego frame."""
        return self.T_ego_cam[:3, 2].copy()

    @property
    def yaw(self) -> float:
        """Heading of the optical axis in the ego frame, radians (0 = forward, + = left)."""
        a = self.axis
        return math.atan2(a[1], a[0])

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project ego points into the image.

        Parameters
        ----------
        points_ego : (..., 3) float
            Points in the ego frame, metres.

        Returns
        -------
        uv : (..., 2) float64
            Image pixel coordinates (OpenCV convention); meaningless where ``depth <= 0``.
        depth : (...,) float64
            Camera z (distance along the optical axis), metres.
        """
        p = np.asarray(points_ego, float)
        T = self.T_cam_ego
        pc = p @ T[:3, :3].T + T[:3, 3]
        depth = pc[..., 2]
        z = np.where(depth > 1e-9, depth, 1e-9)
        uvw = pc @ self.K.T
        uv = uvw[..., :2] / z[..., None]
        return uv, depth

    def in_image(self, uv: np.ndarray, depth: np.ndarray, *, border_px: float = 0.0) -> np.ndarray:
        """Bool mask of projections in front of the camera and inside the image."""
        w, h = self.size
        return ((depth > 0) & (uv[..., 0] >= -0.5 + border_px) & (uv[..., 0] <= w - 0.5 - border_px)
                & (uv[..., 1] >= -0.5 + border_px) & (uv[..., 1] <= h - 0.5 - border_px))

    def scaled(self, factor: float) -> "Camera":
        """The same camera with the image resized by ``factor`` (intrinsics rescaled).

        Pixel centres map as ``u' + 0.5 = factor * (u + 0.5)``.
        """
        S = np.array([[factor, 0.0, 0.5 * factor - 0.5], [0.0, factor, 0.5 * factor - 0.5], [0, 0, 1]])
        w, h = self.size
        return Camera(self.name, S @ self.K, self.T_ego_cam,
                      (int(round(w * factor)), int(round(h * factor))))


#: EXIF orientation values (tag 0x0112) -> what a viewer does to the stored pixels
_ORIENTATION = {2: "mirror", 3: "turn 180 degrees", 4: "mirror upside down", 5: "mirror and turn 90 degrees",
                6: "turn 90 degrees clockwise", 7: "mirror and turn 270 degrees", 8: "turn 90 degrees anticlockwise"}


def _image_header(path: Path) -> tuple[tuple[int, int] | None, int | None]:
    """((width, height), EXIF orientation) from a PNG's or JPEG's header without decoding it; None for
    what the header does not say (a size: not a PNG / JPEG). A JPEG's segments are skipped by their
    lengths up to the frame header, so a large EXIF, ICC or XMP block before it costs nothing."""
    from ..raster import png_ihdr

    ihdr = png_ihdr(path)
    if ihdr is not None:
        return ihdr[:2], None
    with open(path, "rb") as f:
        if f.read(2) != b"\xff\xd8":
            return None, None
        at, orientation = 2, None
        while True:
            f.seek(at)
            seg = f.read(9)
            if len(seg) < 4 or seg[0] != 0xFF:
                return None, orientation
            marker, size = seg[1], int.from_bytes(seg[2:4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOF0-15 but DHT, JPG, DAC
                wh = (int.from_bytes(seg[7:9], "big"), int.from_bytes(seg[5:7], "big")) if len(seg) == 9 else None
                return wh, orientation
            if marker == 0xE1 and orientation is None:  # APP1: EXIF sits before the frame
                f.seek(at + 4)
                body = f.read(max(0, size - 2))
                if body[:6] == b"Exif\0\0":
                    orientation = _tiff_orientation(body[6:])
            at += 2 + size


def _tiff_orientation(t: bytes) -> int | None:
    """The orientation tag (0x0112) of an EXIF TIFF block (byte order, magic, offset of IFD0), or None."""
    order = {b"II": "little", b"MM": "big"}.get(t[:2])
    if order is None or len(t) < 8:
        return None
    ifd = int.from_bytes(t[4:8], order)
    n = int.from_bytes(t[ifd:ifd + 2], order) if ifd + 2 <= len(t) else 0
    for e in range(ifd + 2, min(ifd + 2 + 12 * n, len(t) - 11), 12):
        if int.from_bytes(t[e:e + 2], order) == 0x0112:
            return int.from_bytes(t[e + 8:e + 10], order)
    return None


def _decoded_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of an image OpenCV decodes; None when it cannot (only a camera preset reads the
    pixels, so validate does not refuse such a file for that alone)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if img is None else (int(img.shape[1]), int(img.shape[0]))


def _truncated(path: Path) -> str | None:
    """Why a PNG or JPEG is cut short (no IEND chunk / no end-of-image marker after its scan), or None.
    OpenCV decodes a truncated JPEG without an error, the missing rows grey (and libjpeg prints
    "Premature end of JPEG file" to the terminal), so such an image was projected into the BEV. The tail
    is read first; a JPEG that does not end at its marker (data appended: a motion photo's video) is
    scanned from its first scan segment."""
    from .._io import byte_windows

    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(0, 2)
        size = f.tell()
        f.seek(max(0, size - 4096))
        tail = f.read()
    if head == b"\x89PNG\r\n\x1a\n":
        from ..raster import png_truncated

        return "a PNG without its IEND chunk: a truncated file (copy cut short?)" if png_truncated(path) else None
    if head[:2] != b"\xff\xd8" or tail.rstrip(b"\0\r\n ").endswith(b"\xff\xd9"):
        return None
    start = _first_scan(path)
    if start is not None:
        for window in byte_windows(path, overlap=1):  # entropy-coded data holds no FF D9: the first is the end
            if b"\xff\xd9" in window[start:]:
                return None
            start = 0
    return "a JPEG without its end-of-image marker: a truncated file (copy cut short?)"


def _first_scan(path: Path) -> int | None:
    """The byte offset of a JPEG's first start-of-scan segment (its segments walked by their lengths)."""
    with open(path, "rb") as f:
        at = 2
        while True:
            f.seek(at)
            seg = f.read(4)
            if len(seg) < 4 or seg[0] != 0xFF:
                return None
            if seg[1] == 0xDA:
                return at
            at += 2 + int.from_bytes(seg[2:4], "big")


def _checked_header(path: Path, where: dict) -> tuple[int, int] | None:
    """(width, height) of a camera image from its header (None when not a PNG / JPEG), after the checks
    that need no decoding: the file exists, the raster limit, no EXIF orientation."""
    from ..raster import check_raster_size

    if not path.is_file():
        raise InputError(f"image file not found: {path}", **where)
    size, orientation = _image_header(path)
    cut = _truncated(path) if size is not None else None
    if cut:
        raise InputError(f"camera image {path.name} is {cut}", **where)
    if size is not None:  # BGR decode and the RGB copy: 6 bytes a pixel
        check_raster_size((size[1], size[0]), 3, 2.0, what=f"camera image {path.name}", **where)
    if orientation in _ORIENTATION:
        # OpenCV turns the pixels as the tag says (a 1600 x 900 image read as 900 x 1600), while K and T_ego_cam
        # describe one pixel grid: which one is the user's to say, not ours to guess
        raise InputError(f"camera image {path.name} carries EXIF orientation {orientation} "
                         f"({_ORIENTATION[orientation]} when shown); K and T_ego_cam describe one pixel grid: "
                         f"if it is the stored one, remove the tag (exiftool -Orientation= FILE), if it is the "
                         f"shown one, turn the pixels and remove the tag (PIL ImageOps.exif_transpose)", **where)
    return size


def read_image(path: str | Path, *, key: str | None = None, file_for_errors=None,
               line: int | None = None) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 RGB; errors name the referencing file/key. A PNG or
    JPEG is checked against the raster limit from its header first (a 30000 x 30000 JPEG of 1 MB
    decoded to 2.7 GB, then copied to RGB)."""
    import cv2

    path = Path(path)
    where = dict(file=file_for_errors or path, line=line, key=key)
    _checked_header(path, where)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot decode image {path}", **where)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=img)  # in place: a copy doubled the image's memory


def mounting_problem(T_ego_cam: np.ndarray) -> str | None:
    """What a camera's mounting says of its axes convention, or None. ``T_ego_cam`` takes OpenCV camera axes (x
    right, y down, z forward) into the ego frame (z up); a camera frame of another convention is still a rigid
    transform, so nothing refuses it, while the IPM then projects the wrong rays: the sky onto the ground."""
    T = np.asarray(T_ego_cam, float)
    down_z, axis_z = float(T[2, 1]), float(T[2, 2])
    if down_z > 0.5:
        return (f"the image's downward axis (camera +y) points up in the ego frame (z component {down_z:+.2f}): an "
                f"upside-down camera, or a frame of another convention (OpenGL / Blender: y up, looking along -z)? "
                f"T_ego_cam maps OpenCV camera axes (x right, y down, z forward) into the ego frame")
    if axis_z > 0.9:
        return (f"the optical axis (camera +z) points {math.degrees(math.asin(min(axis_z, 1.0))):.0f} deg above the "
                f"horizon: it sees no ground. A frame of another convention (CARLA / ROS: x forward, z up)? "
                f"T_ego_cam maps OpenCV camera axes (x right, y down, z forward) into the ego frame")
    height = float(T[2, 3])
    if height <= 0.0:
        # the inverse (ego -> camera) of a real mounting keeps a plausible rotation but puts the camera under the
        # road (nuScenes' CAM_FRONT: 1.69 m below), and the IPM then reads the image as seen from there
        return (f"the camera sits {-height:.2f} m below the ground (the ego frame's z = 0 is the ground): a "
                f"T_ego_cam given the other way round (ego -> camera)? It maps camera points into the ego frame")
    return None


#: how far (a share of the width) a principal point may sit from the image's middle before validate asks about it:
#: real cameras' lie within 2 % (nuScenes 0.51, KITTI 0.49); a K kept for an image resized moves it with the scale
PRINCIPAL_POINT_WARN = 0.10


def principal_point_problem(camera: "Camera") -> str | None:
    """A principal point far (more than :data:`PRINCIPAL_POINT_WARN` of the width) from the middle of its image,
    or None: a K of another image size that :class:`Camera` still takes (it refuses one outside the middle half)."""
    w, h = camera.size
    cx = float(camera.K[0, 2])
    off = cx - 0.5 * w
    if abs(off) <= PRINCIPAL_POINT_WARN * w:
        return None
    return (f"K's principal point cx {cx:g} is {abs(off):.0f} px {'right' if off > 0 else 'left'} of the {w} x {h} "
            f"image's middle ({100 * cx / w:.0f} % of its width; real cameras' lie near 50 %): a K of another image "
            f"size (an image resized, its K kept)?")


def cameras_from_sensors(sensors: Mapping, root: str | Path | None = None, *,
                         file_for_errors=None, line: int | None = None,
                         load_images: bool = True) -> list[tuple[Camera, np.ndarray | None]]:
    """Cameras (and their images) of a sample's ``sensors`` entry (dataset format v1).

    Parameters
    ----------
    sensors : mapping
        The sample's ``sensors`` object; ``cameras`` is a list of
        ``{"name", "image", "K", "T_ego_cam"}``.
    root : path, optional
        Dataset folder that image paths are relative to.
    load_images : bool
        Read the images (the camera size comes from the image); when False only their
        headers are read (the checks that need no decoding, and the size; for a file that
        is no PNG / JPEG the optional ``width``/``height`` keys, default 1600 x 900).

    Returns
    -------
    list of (Camera, (H, W, 3) uint8 RGB image or None)
    """
    from ..dataset import check_camera_records

    cams = check_camera_records(sensors.get("cameras", []) if isinstance(sensors, Mapping) else None,
                                file=file_for_errors, line=line)
    root = Path(root) if root is not None else Path(".")
    out = []
    for j, c in enumerate(cams):
        k = f"sensors.cameras[{j}]"

        def camera(size) -> Camera:
            try:
                return Camera(str(c["name"]), np.asarray(c["K"], float), np.asarray(c["T_ego_cam"], float), size)
            except (ValueError, TypeError) as e:  # without a samples.jsonl to name (a segmenter's), the image
                raise InputError(str(e), file=file_for_errors or root / c["image"], line=line, key=k) from None

        # the header's size first: a K that does not fit the image is said before its pixels are decoded (a
        # 16000 x 16000 JPEG took 1.6 GB to be refused so)
        size = _checked_header(root / c["image"], dict(file=file_for_errors, line=line, key=f"{k}.image"))
        img = None
        if load_images:
            if size is not None:
                camera(size)
            img = read_image(root / c["image"], key=f"{k}.image", file_for_errors=file_for_errors, line=line)
            size = (img.shape[1], img.shape[0])
        elif size is None:  # validate's deep pass, of a file that is no PNG / JPEG (a BMP, a TIFF): decoded, as a
            # camera preset would read it
            size = _decoded_size(root / c["image"]) or (int(c.get("width", 1600)), int(c.get("height", 900)))
        out.append((camera(size), img))
    return out


def nuscenes_rig(calib_path: str | Path, *, names: Sequence[str] = NUSCENES_CAMERAS) -> dict:
    """Read a nuScenes keyframe's ``calib_pose.json`` (mmdetection3d info layout).

    Returns
    -------
    dict with ``cameras`` (name -> Camera), ``files`` (name -> image path),
    ``lidar2cam`` (name -> (4, 4)), ``lidar2ego`` (4, 4), ``ego2global`` (4, 4),
    ``lidar_file`` (path).

    Raises
    ------
    InputError
        Naming the file and the dotted key of a missing, non-numeric or non-finite field.
    """
    path = Path(calib_path)
    d = load_json(path, what="calibration file", max_bytes=SMALL_JSON_BYTES)

    def obj(v, key):
        if not isinstance(v, Mapping):
            raise InputError(f"must be a JSON object, got {type(v).__name__}", file=path, key=key)
        return v

    def field(m, k, key):
        if k not in m:
            raise InputError("missing required key", file=path, key=f"{key}.{k}" if key else k)
        return m[k]

    def matrix(m, k, key, n):  # n x n finite numbers (booleans and numeric strings are not numbers)
        v, where = field(m, k, key), f"{key}.{k}" if key else k
        try:
            a = np.asarray(v)
            ok = a.dtype.kind in "iuf" and a.ndim == 2 and a.shape[0] >= n and a.shape[1] >= n
        except ValueError:  # ragged
            ok = False
        if not ok or not np.all(np.isfinite(a.astype(float)[:n, :n])):
            raise InputError(f"must be a finite {n}x{n} matrix of numbers", file=path, key=where)
        return a.astype(float)[:n, :n]

    def size(m, k, key):
        v = field(m, k, key)
        if not is_finite_number(v, positive=True) or v != int(v):
            raise InputError(f"must be a positive whole number of pixels, got {v!r}", file=path, key=f"{key}.{k}")
        return int(v)

    obj(d, None)
    all_cams = obj(field(d, "cameras", None), "cameras")
    lidar = obj(field(d, "lidar", None), "lidar")
    cams, files, l2c = {}, {}, {}
    for name in names:
        key = f"cameras.{name}"
        if name not in all_cams:
            raise InputError("camera missing", file=path, key=key)
        c = obj(all_cams[name], key)
        K = matrix(c, "cam2img", key, 3)
        T = matrix(c, "cam2ego", key, 4)
        wh = (size(c, "width", key), size(c, "height", key))
        image = field(c, "file", key)
        if not isinstance(image, str) or not image:
            raise InputError(f"must be a file name, got {image!r}", file=path, key=f"{key}.file")
        l2c[name] = matrix(c, "lidar2cam", key, 4)
        try:
            cams[name] = Camera(name, K, T, wh)
        except ValueError as e:  # focal lengths, a rotation that is none
            raise InputError(str(e), file=path, key=key) from None
        files[name] = path.parent / image
    lidar_file = field(lidar, "file", "lidar")
    if not isinstance(lidar_file, str) or not lidar_file:
        raise InputError(f"must be a file name, got {lidar_file!r}", file=path, key="lidar.file")
    return {"cameras": cams, "files": files, "lidar2cam": l2c,
            "lidar2ego": matrix(lidar, "lidar2ego", "lidar", 4),
            "ego2global": matrix(d, "ego2global", None, 4),
            "lidar_file": path.parent / lidar_file}
