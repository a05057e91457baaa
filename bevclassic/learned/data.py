"""Rasters -> network inputs, and the training examples of the learned retriever (numpy only).

Both the BEV query and the map window become a (C + 1, H, W) float32 stack at the
model's input resolution: one channel per class (area-averaged, so a channel holds
the fraction of each input pixel covered by the class) plus a validity channel
(fraction of the pixel observed; all ones for a map window, which is fully known).
Query class evidence is zeroed where the query is unobserved.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..geometry import EgoFrame, MapFrame, Pose2D, grid_steps, pixel_transform, warp_layers
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..retrieval._features import block_factor

__all__ = ["query_input", "map_input", "downsample_map", "cell_targets", "Example",
           "random_window", "augment", "classes_problem"]


def _area_resize(stack: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(C, H, W) float32 -> (C, h, w) by area averaging (exact block mean for integer factors)."""
    c, h, w = stack.shape
    th, tw = shape
    if (th, tw) == (h, w):
        return stack.astype(np.float32, copy=False)
    if h % th == 0 and w % tw == 0:
        # not raster.downsample: its strided adds sum in another order (up to 2e-7 apart on soft queries),
        # and the trained models were fitted on these inputs
        return stack.reshape(c, th, h // th, tw, w // tw).mean(axis=(2, 4), dtype=np.float32)
    import cv2

    return np.stack([cv2.resize(stack[i], (tw, th), interpolation=cv2.INTER_AREA) for i in range(c)])


def query_input(query: BEVRaster, classes: Sequence[str], *, resolution: float,
                size_m: float) -> np.ndarray:
    """A BEV query as the network's (C + 1, N, N) float32 input.

    Parameters
    ----------
    query : BEVRaster
        Any resolution and size; classes are matched by name (missing ones are empty).
    classes : class names the model was trained with, in order.
    resolution : model input resolution, metres per pixel.
    size_m : side of the square ego area the model sees; a larger query is cropped
        around the ego origin, a smaller one padded as unobserved.

    Returns
    -------
    (len(classes) + 1, N, N) float32, N = round(size_m / resolution); the last channel
    is the observed fraction of each pixel.
    """
    q = query.with_classes(classes) if tuple(query.classes) != tuple(classes) else query
    valid = q.valid.astype(np.float32)
    stack = np.concatenate([q.layers * valid[None], valid[None]], axis=0)
    h, w = q.shape
    th = int(round(h * q.resolution / resolution))
    tw = int(round(w * q.resolution / resolution))
    if th < 1 or tw < 1:
        raise InputError(f"query of {h} x {w} px at {q.resolution} m/px is smaller than one "
                         f"{resolution} m model pixel")
    small = _area_resize(stack, (th, tw))
    n = int(round(size_m / resolution))
    out = np.zeros((stack.shape[0], n, n), np.float32)
    # centre-aligned crop / pad: the ego origin stays at the canvas centre
    r0, c0 = (th - n) // 2, (tw - n) // 2
    src_r = slice(max(0, r0), max(0, r0) + min(n, th))
    src_c = slice(max(0, c0), max(0, c0) + min(n, tw))
    dst_r0, dst_c0 = max(0, -r0), max(0, -c0)
    block = small[:, src_r, src_c]
    out[:, dst_r0:dst_r0 + block.shape[1], dst_c0:dst_c0 + block.shape[2]] = block
    return out


def downsample_map(window: MapRaster, resolution: float) -> tuple[np.ndarray, MapFrame]:
    """A map raster as exact block means at ``resolution`` with the frame of the result.

    ``resolution`` must be a whole multiple of the map's; the result covers the map
    minus less than one model pixel at the south / east edges (the frame says which).

    Returns
    -------
    stack : (len(classes) + 1, h, w) float32; last channel all ones (maps are fully known).
    frame : the MapFrame of ``stack``.
    """
    k = block_factor(resolution, window.resolution, "model resolution (over the map's)")
    H, W = window.frame.shape
    h, w = H // k, W // k
    if h < 1 or w < 1:
        raise InputError(f"map of {H} x {W} px is smaller than one {resolution} m model pixel")
    x0, _, _, y1 = window.bounds
    stack = _area_resize(window.layers[:, :h * k, :w * k].astype(np.float32), (h, w))
    frame = MapFrame((x0, y1 - h * resolution, x0 + w * resolution, y1), resolution)
    return np.concatenate([stack, np.ones((1, h, w), np.float32)]), frame


def classes_problem(model_classes: Sequence[str], classes: Sequence[str], *, model: str = "") -> str | None:
    """Why inputs of ``classes`` do not fit a model of ``model_classes`` (the model file ``model``, named when
    given), or None.

    Inputs are matched to the model's classes by name: a model class the data lacks would be an empty input
    channel (a model trained with ``divider`` scored ``lane_line`` data without a word, probe20).
    """
    missing = [c for c in model_classes if c not in classes]
    if not missing:
        return None
    unread = [c for c in classes if c not in model_classes]
    named = f" {model}" if model else ""
    return (f"the model{named} was trained on classes {', '.join(model_classes)}; the data has no "
            f"{', '.join(repr(c) for c in missing)} (its classes: {', '.join(classes)}"
            + (f"; the model does not read {', '.join(repr(c) for c in unread)}" if unread else "")
            + "): train a model on this data's classes")


def map_input(window: MapRaster, classes: Sequence[str], *, resolution: float) -> np.ndarray:
    """A map window as the network's (C + 1, h, w) float32 input (classes matched by name).

    ``h, w`` = the window's extent over ``resolution``, rounded; pixels are area
    averages of the map's (exact block means when the factor is whole).
    """
    m = window.with_classes(classes) if tuple(window.classes) != tuple(classes) else window
    H, W = m.frame.shape
    h = max(1, int(round(H * m.resolution / resolution)))
    w = max(1, int(round(W * m.resolution / resolution)))
    stack = _area_resize(m.layers.astype(np.float32), (h, w))
    return np.concatenate([stack, np.ones((1, h, w), np.float32)])


def cell_targets(grid: SearchGrid, xy) -> tuple[tuple[int, int], np.ndarray]:
    """The cell holding the true position and squared distances to every cell centre.

    Returns
    -------
    cell : (row, col)
    dist2 : (rows, cols) float32, squared metres from ``xy`` to each cell centre (row 0 north).
    """
    cell = grid.cell_of(xy)
    centres = np.array([[grid.cell_center(r, c) for c in range(grid.cols)] for r in range(grid.rows)])
    d2 = ((centres - np.asarray(xy, float)[None, None]) ** 2).sum(-1)
    return cell, d2.astype(np.float32)


@dataclass(frozen=True, eq=False)
class Example:
    """One training example.

    Attributes
    ----------
    query : (C + 1, N, N) float32, see :func:`query_input`
    map : (C + 1, h, w) float32, see :func:`map_input`
    cell : (row, col) of the true position in the window's grid
    dist2 : (rows, cols) float32 squared metres from the truth to each cell centre
    """

    query: np.ndarray
    map: np.ndarray
    cell: tuple[int, int]
    dist2: np.ndarray


def random_window(xy, rng: np.random.Generator, *, frame: MapFrame, size_m: tuple[float, float],
                  max_offset_m: float) -> tuple[float, float, float, float] | None:
    """A window of ``size_m`` (width, height) on whole pixels of ``frame`` holding ``xy``.

    Its centre is the truth plus a uniform offset of up to ``max_offset_m`` per axis,
    then shifted inside the frame's bounds (the paper's perturbation rule). Returns
    None when the frame is smaller than the window.
    """
    bx0, by0, bx1, by1 = frame.bounds
    wm, hm = size_m
    if wm > bx1 - bx0 + 1e-6 or hm > by1 - by0 + 1e-6:
        return None
    res = frame.resolution
    cx = xy[0] + rng.uniform(-max_offset_m, max_offset_m)
    cy = xy[1] + rng.uniform(-max_offset_m, max_offset_m)
    x0 = min(max(cx - wm / 2, bx0), bx1 - wm)
    y1 = max(min(cy + hm / 2, by1), by0 + hm)
    # snap to the frame's pixel grid so the crop is exact
    x0 = bx0 + grid_steps(x0, bx0, res, "down") * res
    y1 = by1 - grid_steps(by1, y1, res, "down") * res
    x0 = min(x0, bx1 - wm)
    y1 = max(y1, by0 + hm)
    win = (x0, y1 - hm, x0 + wm, y1)
    if not (win[0] <= xy[0] <= win[2] and win[1] <= xy[1] <= win[3]):
        return None
    return win


def rotate_query(query: np.ndarray, angle: float) -> np.ndarray:
    """Rotate a (C + 1, N, N) query input about the ego origin by ``angle`` radians.

    Equivalent to the same place seen with a heading changed by ``-angle``; pixels
    rotated in from outside are unobserved (all channels 0).
    """
    n = query.shape[1:]
    frame = EgoFrame(n, 1.0)
    m = pixel_transform(frame.pixel_from_ego(), Pose2D(0.0, 0.0, angle), frame.pixel_from_ego())
    return warp_layers(query, m, n, interpolation="linear", fill=0.0)


def augment(ex: Example, rng: np.random.Generator, *, rotate: bool = True,
            dihedral: bool = True) -> Example:
    """Random query heading, and a random rotation by a multiple of 90 degrees (180 for a
    grid that is not square) / mirror of the whole world (map, targets, and for a mirror
    also the query)."""
    q, m, d2 = ex.query, ex.map, ex.dist2
    target = np.zeros(d2.shape, bool)
    target[ex.cell] = True
    if rotate:
        q = rotate_query(q, float(rng.uniform(-math.pi, math.pi)))
    if dihedral:
        if rng.random() < 0.5:
            # a mirrored world seen by a mirrored vehicle: flip west-east and ego left-right
            m, d2, target, q = m[:, :, ::-1], d2[:, ::-1], target[:, ::-1], q[:, :, ::-1]
        # a quarter turn would swap the rows and columns of a grid that is not square
        k = int(rng.integers(4)) if d2.shape[0] == d2.shape[1] else 2 * int(rng.integers(2))
        if k:
            # rotating the world leaves what the vehicle sees unchanged
            m, d2, target = np.rot90(m, k, (1, 2)), np.rot90(d2, k), np.rot90(target, k)
    cell = tuple(int(v) for v in np.argwhere(target)[0])
    return Example(np.ascontiguousarray(q), np.ascontiguousarray(m), cell, np.ascontiguousarray(d2))
