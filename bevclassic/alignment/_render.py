"""Renderings of flat label rasters that image-based matchers can work with.

Label rasters are piecewise constant: corners and blob-like structure exist only
where class boundaries meet, and a descriptor sees flat patches. Each rendering
turns a (C, H, W) class stack into an 8-bit grey image:

* ``classes``: one grey level per class, painted in drawing order (areas first,
  markings on top), so every class boundary is an intensity edge;
* ``blur``: ``classes`` smoothed by a Gaussian (sigma ``blur_px``), which turns
  boundaries into ramps that SIFT's difference-of-Gaussians responds to;
* ``distance``: ``classes`` shaded by the distance to the nearest class boundary
  (a cosine band of period ``band_px``): flat areas get texture that encodes their
  shape, so descriptors differ between a wide and a narrow road;
* ``edges``: the class boundaries only (blurred), insensitive to which side is
  which class.

Unknown pixels are painted with the rendering's neutral grey and excluded by a
detection mask (eroded so that the border of the observed area, a corner-rich
edge the map does not have, gives no keypoints).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["RENDERINGS", "CLASS_GREY", "render", "detection_mask", "ecc_channels"]

RENDERINGS = ("classes", "blur", "distance", "edges")

# grey level per class, in drawing order (markings last so they stay on top)
CLASS_GREY: dict[str, int] = {
    "carpark_area": 70,
    "drivable_area": 120,
    "walkway": 170,
    "ped_crossing": 235,
    "stop_line": 255,
    "divider": 210,
}
_BACKGROUND = 20


def _classes_image(layers: np.ndarray, classes: Sequence[str]) -> np.ndarray:
    img = np.full(layers.shape[1:], _BACKGROUND, np.float32)
    for name, grey in CLASS_GREY.items():
        if name in classes:
            img[layers[classes.index(name)] >= 0.5] = grey
    # classes the palette does not know get evenly spaced levels
    extra = [c for c in classes if c not in CLASS_GREY]
    for k, name in enumerate(extra):
        img[layers[classes.index(name)] >= 0.5] = 40 + 200 * (k + 1) / (len(extra) + 1)
    return img


def render(layers: np.ndarray, classes: Sequence[str], valid: np.ndarray | None, *,
           mode: str = "blur", blur_px: float = 1.5, band_px: float = 8.0) -> np.ndarray:
    """(C, H, W) class stack -> (H, W) uint8 image for feature detection.

    Parameters
    ----------
    layers : (C, H, W) float or bool, class evidence (>= 0.5 = present)
    classes : names of the layers
    valid : (H, W) bool or None; unknown pixels become neutral grey
    mode : one of :data:`RENDERINGS`
    blur_px, band_px : see the module docstring
    """
    import cv2

    if mode not in RENDERINGS:
        raise ValueError(f"unknown rendering {mode!r}; expected one of {RENDERINGS}")
    base = _classes_image(layers, tuple(classes))
    if mode == "classes":
        img = base
    elif mode == "blur":
        img = cv2.GaussianBlur(base, (0, 0), blur_px) if blur_px > 0 else base
    else:
        u8 = base.astype(np.uint8)
        edges = cv2.Canny(u8, 10, 30) > 0
        if mode == "edges":
            img = edges.astype(np.float32) * 255.0
            img = cv2.GaussianBlur(img, (0, 0), max(blur_px, 0.5))
        else:  # distance
            dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)
            shade = 0.5 + 0.5 * np.cos(2 * np.pi * dist / band_px)
            img = base * (0.55 + 0.45 * shade)
            if blur_px > 0:
                img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if valid is not None:
        img = np.where(valid, img, 128.0)
    return np.clip(img, 0, 255).astype(np.uint8)


def detection_mask(valid: np.ndarray, erode_px: int) -> np.ndarray:
    """uint8 mask (255 = may hold keypoints): ``valid`` eroded by ``erode_px``."""
    import cv2

    m = valid.astype(np.uint8) * 255
    if erode_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1, 2 * erode_px + 1))
        # the canvas edge counts as unknown too
        m = cv2.erode(m, k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return m


def ecc_channels(layers: np.ndarray, classes: Sequence[str]) -> np.ndarray:
    """(H, W, 3) float32 for ECC: areas, walkways/carparks, markings (each in [0, 1])."""
    def get(name):
        return layers[list(classes).index(name)].astype(np.float32) if name in classes else \
            np.zeros(layers.shape[1:], np.float32)

    a = get("drivable_area")
    b = np.maximum(get("walkway"), 0.5 * get("carpark_area"))
    c = np.maximum.reduce([get("ped_crossing"), get("stop_line"), get("divider")])
    return np.ascontiguousarray(np.stack([a, b, c], -1))
