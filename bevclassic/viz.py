"""Colour renderings of semantic rasters, shared by every picture the toolkit saves.

Plain numpy + OpenCV (no matplotlib), so pictures are cheap to make anywhere.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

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


def save_rgb(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 picture as PNG (parent folders created)."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path
