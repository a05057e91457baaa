"""Raster and pose drawing primitives, shared by every picture the toolkit saves.

Class colours (:func:`colorize`), heat maps of 2D arrays (:func:`heat`), resizing to a
panel (:func:`fit`), captions (:func:`label`), poses and query footprints drawn on a map
picture (:func:`draw_arrow`, :func:`draw_footprint`, :func:`draw_text`), panels tiled
into one picture (:func:`tile`), and PNG writing (:func:`save_rgb`). The pictures built
from them live with their command: the localize bundle in :mod:`bevclassic.debug`, the
camera panels in :mod:`bevclassic.camera.debug`; the eval charts (matplotlib) in
:mod:`bevclassic.plots`.

Plain numpy + OpenCV (no matplotlib), so pictures are cheap to make anywhere.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .geometry import cv_from_continuous

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import EgoFrame, MapFrame, Pose2D

__all__ = ["CLASS_COLORS", "UNKNOWN_COLOR", "BACKGROUND_COLOR", "GREEN", "RED", "CYAN", "ORANGE", "WHITE",
           "YELLOW", "colorize", "to_rgb8", "heat", "fit", "label", "draw_arrow", "draw_footprint", "draw_text",
           "tile", "save_rgb"]

# BGR-free: all colours here are RGB, converted only when writing with OpenCV
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "drivable_area": (150, 150, 150),
    "carpark_area": (120, 100, 160),
    "walkway": (200, 170, 110),
    "ped_crossing": (250, 250, 250),
    "stop_line": (230, 40, 40),
    "divider": (250, 210, 30),
}
UNKNOWN_COLOR = (40, 40, 60)
BACKGROUND_COLOR = (20, 20, 20)
# annotation colours
GREEN = (40, 220, 60)
RED = (240, 40, 40)
CYAN = (40, 200, 240)
ORANGE = (255, 160, 20)
WHITE = (255, 255, 255)
YELLOW = (255, 255, 0)
# drawn in this order, so thin markings stay on top of areas
_DRAW_ORDER = ("drivable_area", "carpark_area", "walkway", "ped_crossing", "stop_line", "divider")


def colorize(layers: np.ndarray, classes: Sequence[str], valid: np.ndarray | None = None, *,
             threshold: float = 0.5) -> np.ndarray:
    """(C, H, W) class stack -> (H, W, 3) uint8 RGB picture; unknown pixels are dark blue."""
    h, w = layers.shape[1:]
    out = np.empty((h, w, 3), np.uint8)
    out[:] = BACKGROUND_COLOR
    order = [c for c in _DRAW_ORDER if c in classes] + [c for c in classes if c not in _DRAW_ORDER]
    rng = np.random.default_rng(0)
    for name in order:
        color = CLASS_COLORS.get(name) or tuple(int(v) for v in rng.integers(60, 255, 3))
        out[np.asarray(layers[list(classes).index(name)]) >= threshold] = color
    if valid is not None:
        out[~np.asarray(valid, bool)] = UNKNOWN_COLOR
    return out


def to_rgb8(img: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """A float picture in [0, 1] ((H, W, 3) RGB or (H, W) grey) -> (H, W, 3) uint8 RGB
    (values clipped); pixels outside ``valid`` take :data:`UNKNOWN_COLOR`."""
    out = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    if out.ndim == 2:
        out = np.repeat(out[..., None], 3, -1)
    if valid is not None:
        out[~np.asarray(valid, bool)] = UNKNOWN_COLOR
    return out


def fit(rgb: np.ndarray, size: int, *, interpolation: str | None = None) -> np.ndarray:
    """``rgb`` resized so its longer side is ``size`` pixels. ``interpolation`` "nearest" or
    "area"; by default area averaging when shrinking and nearest when enlarging (pixels stay
    crisp blocks)."""
    import cv2

    h, w = rgb.shape[:2]
    s = size / max(h, w)
    interp = interpolation or ("area" if s < 1 else "nearest")
    flag = {"area": cv2.INTER_AREA, "nearest": cv2.INTER_NEAREST}[interp]
    return cv2.resize(rgb, (max(1, int(round(w * s))), max(1, int(round(h * s)))), interpolation=flag)


def heat(a: np.ndarray, size: int = 360) -> np.ndarray:
    """A 2D array as a viridis picture (its finite range stretched over the colour map,
    non-finite values dark grey), enlarged or shrunk to ``size`` with crisp pixels."""
    import cv2

    a = np.asarray(a, float)
    fin = np.isfinite(a)
    img = np.zeros(a.shape, np.uint8)
    if fin.any():
        lo, hi = float(a[fin].min()), float(a[fin].max())
        img[fin] = np.clip(255 * (a[fin] - lo) / max(hi - lo, 1e-12), 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(img, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    rgb[~fin] = (30, 30, 30)
    return fit(rgb, size, interpolation="nearest")


def label(img: np.ndarray, text: str, *, above: bool = True) -> np.ndarray:
    """Caption a picture: white on a black bar above it (a new, 22 px taller picture; text
    cut to fit), or (``above=False``) in yellow over its top-left corner, in place."""
    import cv2

    if not above:
        img = np.ascontiguousarray(img)
        cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, YELLOW, 1, cv2.LINE_AA)
        return img
    bar = np.zeros((22, img.shape[1], 3), np.uint8)
    cv2.putText(bar, text[:max(8, img.shape[1] // 7)], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1,
                cv2.LINE_AA)
    return np.vstack([bar, img])


def draw_arrow(img: np.ndarray, frame: "MapFrame", pose: "Pose2D", color, length_m: float, scale: float) -> None:
    """A pose on a picture of ``frame`` enlarged by ``scale``: a dot at its position and an
    arrow ``length_m`` long along its heading."""
    import cv2

    tip = pose.transform(np.array([[length_m, 0.0]]))[0]
    # continuous pixels of the enlarged picture, then OpenCV's (integers on pixel centres)
    a = cv_from_continuous(frame.to_pixel(pose.xy) * scale)
    b = cv_from_continuous(frame.to_pixel(tip) * scale)
    cv2.arrowedLine(img, tuple(int(round(v)) for v in a), tuple(int(round(v)) for v in b), color, 2,
                    tipLength=0.3)
    cv2.circle(img, tuple(int(round(v)) for v in a), 4, color, -1)


def draw_footprint(img: np.ndarray, frame: "MapFrame", pose: "Pose2D", qframe: "EgoFrame", color,
                   scale: float) -> None:
    """The outline of an ego canvas ``qframe`` placed at ``pose``, on a picture of ``frame``."""
    import cv2

    fh, fw = qframe.extent_m
    corners = np.array([[fh / 2, fw / 2], [fh / 2, -fw / 2], [-fh / 2, -fw / 2], [-fh / 2, fw / 2]])
    px = cv_from_continuous(frame.to_pixel(pose.transform(corners)) * scale)
    cv2.polylines(img, [np.round(px).astype(np.int32)], True, color, 1)


def draw_text(img: np.ndarray, frame: "MapFrame", pose: "Pose2D", text: str, color, scale: float,
              row: int = 0) -> None:
    """``text`` beside ``pose``; ``row`` moves it down a line (labels of nearby poses)."""
    import cv2

    u, v = frame.to_pixel(pose.xy) * scale
    cv2.putText(img, text, (int(round(u)) + 6, int(round(v)) - 6 + 14 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                color, 1, cv2.LINE_AA)


def tile(images: list[np.ndarray], height: int = 440, per_row: int = 3) -> np.ndarray:
    """Panels scaled to one height, ``per_row`` to a row, rows stacked (padded right), with
    white 6 px gaps."""
    import cv2

    scaled = []
    for img in images:
        s = height / img.shape[0]
        scaled.append(cv2.resize(img, (max(1, round(img.shape[1] * s)), height), interpolation=cv2.INTER_AREA))
    rows = []
    for k in range(0, len(scaled), per_row):
        parts = []
        for i, r in enumerate(scaled[k:k + per_row]):
            parts += ([np.full((height, 6, 3), 255, np.uint8)] if i else []) + [r]
        rows.append(np.hstack(parts))
    width = max(r.shape[1] for r in rows)
    padded = []
    for i, r in enumerate(rows):
        if i:
            padded.append(np.full((6, width, 3), 255, np.uint8))
        padded.append(np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))))
    return np.vstack(padded)


def save_rgb(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 picture as PNG, whole or not at all (parent folders created; a full disk is
    an error naming the file and the reason: :func:`bevclassic.raster.write_image`)."""
    import cv2

    from .raster import write_image

    return write_image(path, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
