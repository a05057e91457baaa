"""Shared geometry of the fine search: the 3x3 block, level canvases, rotated queries.

Every aligner searches the ego position inside the 3x3 block of cells around the
candidate cell (``SearchGrid.block_bounds``, clipped at the window edge, never
rescaled). Map evidence comes from the window around the block; the parts of a
canvas that fall outside the window are *unknown* and are filled with the class
means of the known part, so they neither reward nor punish a placement.

Canvases used here are all north-up :class:`~bevclassic.geometry.MapFrame` s (a
rotated query canvas is a north-up frame centred on the ego), so a placement of a
rotated query on a map canvas is a pure pixel shift, and the metric <-> pixel
conversions stay in :mod:`bevclassic.geometry`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import EgoFrame, MapFrame, Pose2D, grid_steps, pixel_transform
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..stages import Candidate

__all__ = ["SearchRegion", "search_region", "seed_headings", "query_at", "class_canvas",
           "rotated_canvas_frame", "valid_radius_m", "rotate_queries", "stacked_query", "live_planes",
           "rotate_stacked_query", "rotate_masks", "area_resize", "query_to_window_transform",
           "common_classes", "TransformCheck", "pose_from_transform"]


@dataclass(frozen=True)
class SearchRegion:
    """Where the ego may be: the clipped block, in world metres, and the window it lies in."""

    block: tuple[float, float, float, float]
    window: MapFrame

    def contains(self, xy, tol: float = 1e-6) -> np.ndarray:
        xy = np.asarray(xy, float)
        x0, y0, x1, y1 = self.block
        return ((xy[..., 0] >= x0 - tol) & (xy[..., 0] <= x1 + tol)
                & (xy[..., 1] >= y0 - tol) & (xy[..., 1] <= y1 + tol))


def search_region(window: MapRaster, grid: SearchGrid, candidate: Candidate) -> SearchRegion:
    """The 3x3 block around ``candidate.cell`` (clipped at the window edge)."""
    row, col = candidate.cell
    block = grid.block_bounds(int(row), int(col), radius=1)
    wb = window.frame.bounds
    # the grid may be a little larger than the map crop (crop snaps outwards); stay inside
    block = (max(block[0], wb[0]), max(block[1], wb[1]), min(block[2], wb[2]), min(block[3], wb[3]))
    if not (block[2] > block[0] and block[3] > block[1]):
        raise ValueError(f"block of cell {candidate.cell} {block} does not overlap the window {wb}")
    return SearchRegion(block, window.frame)


def seed_headings(candidate: Candidate) -> list[float]:
    """Heading seeds (radians) from a candidate: its pose yaw, then its alternatives."""
    seeds: list[float] = []
    if candidate.pose is not None:
        seeds.append(float(candidate.pose.yaw))
    for yaw, _score in candidate.headings:
        yaw = float(yaw)
        if all(abs(math.remainder(yaw - s, 2 * math.pi)) > math.radians(1.0) for s in seeds):
            seeds.append(yaw)
    return seeds


def common_classes(query: BEVRaster, window: MapRaster) -> tuple[str, ...]:
    """Classes present in both rasters, in the map's order."""
    return tuple(c for c in window.classes if c in query.classes)


def area_resize(stack: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Area-average a (C, H, W) or (H, W) float (or bool) stack to ``shape``, as float32.

    ``cv2.resize`` maps canvas corners to corners, so a canvas of the same metric
    extent at a coarser resolution keeps its geometry exactly.
    """
    import cv2

    h, w = int(shape[0]), int(shape[1])
    if stack.shape[-2:] == (h, w):
        return stack.astype(np.float32, copy=False)
    if stack.ndim == 2:
        return cv2.resize(stack.astype(np.float32, copy=False), (w, h), interpolation=cv2.INTER_AREA)
    return np.stack([cv2.resize(s.astype(np.float32, copy=False), (w, h), interpolation=cv2.INTER_AREA)
                     for s in stack])


def query_at(query: BEVRaster, classes: tuple[str, ...], resolution: float
             ) -> tuple[np.ndarray, np.ndarray, EgoFrame]:
    """The query's layers and validity at ``resolution`` (area-averaged).

    Returns
    -------
    layers : (C, h, w) float32, class evidence averaged over the *valid* part of each
        coarse pixel (0 where nothing is valid).
    valid : (h, w) float32, the valid fraction of each coarse pixel.
    frame : EgoFrame of the same metric extent at ``resolution``.
    """
    frame = query.frame.at(resolution)  # ValueError: the extent is not whole pixels of ``resolution``
    shape = frame.shape
    v = query.valid.astype(np.float32)
    src = query.layers[[query.classes.index(c) for c in classes]]
    lv = area_resize(src * v[None], shape)
    vv = area_resize(v, shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        layers = np.where(vv[None] > 1e-6, lv / np.maximum(vv[None], 1e-6), 0.0).astype(np.float32)
    return layers, vv, frame


def class_canvas(window: MapRaster, classes: tuple[str, ...], bounds, resolution: float
                 ) -> tuple[np.ndarray, np.ndarray, MapFrame]:
    """The map's class layers on a north-up canvas covering ``bounds`` at ``resolution`` (the aligners').

    ``bounds`` is snapped outwards to the window's pixel grid at ``resolution``
    (anchored at the window's south-west corner). Parts outside the window are
    unknown: each class' mean over the known part (see "The map beyond a window" in
    :mod:`bevclassic.raster`).

    Returns
    -------
    layers : (C, H, W) float32 in [0, 1]
    known : (H, W) bool, inside the window
    frame : MapFrame of the canvas
    """
    wf = window.frame
    origin = (wf.bounds[0], wf.bounds[1])
    # The canvas must be whole pixels both at ``resolution`` and at the window's own
    # resolution (it is filled from the window first): snap to the coarser of the two.
    bounds = MapFrame.snap_bounds(bounds, max(resolution, wf.resolution), origin)
    frame = MapFrame(bounds, resolution)
    # the same canvas at the window's own resolution, filled from the window crop
    base = MapFrame(bounds, wf.resolution)
    inter = (max(bounds[0], wf.bounds[0]), max(bounds[1], wf.bounds[1]),
             min(bounds[2], wf.bounds[2]), min(bounds[3], wf.bounds[3]))
    from ..raster import check_raster_size

    # a search canvas grows with the grid's cells (cell_m / grid_cells of the dataset)
    check_raster_size(frame.shape, len(classes) + 1, 8.0, what=f"search canvas {bounds} at {resolution:g} m/px")
    layers = known = None
    if inter[2] > inter[0] and inter[3] > inter[1]:
        rs, cs, crop_frame = wf.crop_slices(inter)
        idx = [window.classes.index(c) for c in classes]
        src = window.layers[idx, rs, cs]
        # where the crop sits inside the canvas (whole pixels: both share the window grid)
        uv = base.to_pixel(np.array([[crop_frame.bounds[0], crop_frame.bounds[3]]]))[0]
        c0, r0 = int(round(uv[0])), int(round(uv[1]))
        h, w = src.shape[1:]
        f = int(round(resolution / wf.resolution))
        if abs(f * wf.resolution - resolution) < 1e-9 and not (h % f or w % f or r0 % f or c0 % f):
            # the crop covers whole canvas pixels: averaging the crop alone gives the same pixels as
            # averaging the whole zero-filled canvas at the window's resolution, without it (the
            # window's layers go to float32 one channel at a time inside area_resize)
            block = area_resize(src, (h // f, w // f))
            rect = (slice(r0 // f, (r0 + h) // f), slice(c0 // f, (c0 + w) // f))
            known = np.zeros(frame.shape, np.float32)
            known[rect] = 1.0
            if block.shape[1:] == frame.shape:
                layers = block
            else:
                # the unknown rest holds each class' mean over the known part, as below: the block's
                # pixels in the order the masked gather below takes them, so the same sums, without
                # the gather and the two canvas-sized temporaries of the blend
                means = block.reshape(len(classes), -1).mean(axis=1)
                layers = np.empty((len(classes),) + frame.shape, np.float32)
                layers[:] = means[:, None, None]
                layers[(slice(None),) + rect] = block
                return layers, known > 0.5, frame
        else:
            layers_base = np.zeros((len(classes),) + base.shape, np.float32)
            known_base = np.zeros(base.shape, np.float32)
            layers_base[:, r0:r0 + h, c0:c0 + w] = src
            known_base[r0:r0 + h, c0:c0 + w] = 1.0
            layers, known = area_resize(layers_base, frame.shape), area_resize(known_base, frame.shape)
    if layers is None:  # the canvas lies outside the window
        layers = np.zeros((len(classes),) + frame.shape, np.float32)
        known = np.zeros(frame.shape, np.float32)
    if np.any(known < 1.0):
        inside = known > 0.5
        means = (layers[:, inside].mean(axis=1) if np.any(inside)
                 else np.zeros(len(classes), np.float32))
        layers = layers + (1.0 - known)[None] * means[:, None, None]
    return layers.astype(np.float32, copy=False), known > 0.5, frame  # a fresh array already


def valid_radius_m(valid: np.ndarray, qframe: EgoFrame) -> float:
    """Largest distance from the ego origin to the far corner of a valid pixel, metres."""
    valid = np.asarray(valid) > 0
    rows = np.flatnonzero(valid.any(axis=1))
    if not len(rows):
        return 0.0
    h, w = qframe.shape
    r = qframe.resolution
    # in each row the farthest valid pixel is its first or its last one: only those are measured
    sub = valid[rows]
    first = np.argmax(sub, axis=1)
    last = sub.shape[1] - 1 - np.argmax(sub[:, ::-1], axis=1)
    cols = np.concatenate([first, last])
    rows = np.concatenate([rows, rows])
    # far corner of each pixel from the ego origin at (w/2, h/2)
    du = np.maximum(np.abs(cols - w / 2), np.abs(cols + 1 - w / 2))
    dv = np.maximum(np.abs(rows - h / 2), np.abs(rows + 1 - h / 2))
    return float(np.sqrt(du * du + dv * dv).max() * r)


def rotated_canvas_frame(qframe: EgoFrame, radius_m: float | None = None) -> MapFrame:
    """A north-up canvas centred on the ego that holds the query at any heading.

    ``radius_m`` bounds the observed part of the query (default: the whole query
    canvas' half diagonal); a range-limited query gets a smaller, cheaper canvas.
    Its side is an even number of pixels, so the ego sits on a pixel corner.
    """
    h, w = qframe.shape
    full = 0.5 * math.hypot(h, w) * qframe.resolution
    radius = full if radius_m is None else min(float(radius_m), full)
    half_px = max(1, grid_steps(radius, 0.0, qframe.resolution, "up"))
    half = half_px * qframe.resolution
    return MapFrame((-half, -half, half, half), qframe.resolution)


def rotate_queries(layers: np.ndarray, valid: np.ndarray, qframe: EgoFrame, yaws,
                   canvas: MapFrame) -> tuple[np.ndarray, np.ndarray]:
    """The query drawn north-up at each heading of ``yaws`` on an ego-centred canvas.

    Returns
    -------
    layers : (R, C, D, D) float32
    masks : (R, D, D) float32, 1 where the query observed the ground, else 0
    """
    return rotate_stacked_query(stacked_query(layers, valid), qframe, yaws, canvas)


def stacked_query(layers: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(C + 1, h, w) float32: the layers weighted by the validity, then the validity: what
    :func:`rotate_stacked_query` warps (built once for all the headings of a query)."""
    return np.concatenate([layers * valid[None], valid[None]]).astype(np.float32, copy=False)


def live_planes(stack: np.ndarray) -> tuple[int, ...]:
    """The planes of a :func:`stacked_query` that are not zero everywhere (the others' warps are
    zero): found once for all the headings it is warped at."""
    return tuple(k for k in range(len(stack)) if stack[k].any())


def rotate_stacked_query(stack: np.ndarray, qframe: EgoFrame, yaws, canvas: MapFrame,
                         live: tuple[int, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`rotate_queries` of a :func:`stacked_query`; the layers returned are a view of the
    warp buffer (divided in place there: no second buffer of that size). ``live``: its
    :func:`live_planes`, when the caller has them."""
    from ..geometry import rotated_stack

    live = live_planes(stack) if live is None else live
    out = rotated_stack(stack, yaws, dst_pixel_from_world=canvas.pixel_from_world(),
                        src_pixel_from_ego=qframe.pixel_from_ego(), dst_shape=canvas.shape, per_call=1, live=live)
    n = len(stack) - 1
    v = out[:, -1]
    mask = (v > 0.5).astype(np.float32)
    v_safe = np.maximum(v, np.float32(1e-6))
    for k in range(n):
        if k in live:  # a class the query never saw stays 0 (rotated_stack skips its warp)
            # divided everywhere, then zeroed outside the mask: the same quotients as a masked
            # ``np.divide(where=)``, which runs element by element, ten times slower
            np.divide(out[:, k], v_safe, out=out[:, k])
            out[:, k] *= mask
    return out[:, :n], mask


def rotate_masks(valid: np.ndarray, qframe: EgoFrame, yaws, canvas: MapFrame) -> np.ndarray:
    """The (R, D, D) masks of :func:`rotate_queries` alone: its warps are one channel each, so
    the validity's warp is the same without the class layers'."""
    from ..geometry import rotated_stack

    out = rotated_stack(np.asarray(valid, np.float32)[None], yaws, dst_pixel_from_world=canvas.pixel_from_world(),
                        src_pixel_from_ego=qframe.pixel_from_ego(), dst_shape=canvas.shape, per_call=1)
    return (out[:, 0] > 0.5).astype(np.float32)


def query_to_window_transform(query: BEVRaster, window: MapRaster, pose: Pose2D) -> np.ndarray:
    """3x3 transform: query continuous pixels -> window continuous pixels, for ``pose``."""
    return pixel_transform(window.frame.pixel_from_world(), pose, query.frame.pixel_from_ego())


@dataclass(frozen=True)
class TransformCheck:
    """How far a fitted query -> map transform is from a rigid motion at the query's scale."""

    pose: Pose2D
    #: lengths of the projected forward and left axes over their true length
    scale_forward: float
    scale_left: float
    #: signed angle from the projected forward axis to the projected left axis, minus 90 deg
    skew_deg: float

    def reason_not_rigid(self, *, max_scale_error: float, max_skew_deg: float) -> str:
        """Empty if rigid enough, else why not."""
        if abs(self.skew_deg) > 90.0:
            return "transform mirrors the query"
        for name, s in (("forward", self.scale_forward), ("left", self.scale_left)):
            if abs(s - 1.0) > max_scale_error:
                return (f"transform scales the query's {name} axis by {s:.3f} (scale is known: "
                        f"|scale - 1| must be <= {max_scale_error:g})")
        if abs(self.skew_deg) > max_skew_deg:
            return f"transform shears the query by {self.skew_deg:.1f} deg (> {max_skew_deg:g})"
        return ""


def pose_from_transform(transform: np.ndarray, query_frame: EgoFrame, map_frame: MapFrame, *,
                        axis_m: float = 10.0) -> TransformCheck:
    """World pose from a query -> map continuous-pixel transform (affine or homography).

    The ego origin and the tips of its forward and left axes (``axis_m`` long) are
    projected through the transform; the origin gives the position, the forward
    axis the heading, and the axes' lengths and angle tell how rigid the transform is.
    """
    t = np.asarray(transform, float)
    if t.shape == (2, 3):
        t = np.vstack([t, [0.0, 0.0, 1.0]])
    ego = np.array([[0.0, 0.0], [axis_m, 0.0], [0.0, axis_m]])
    uv = np.c_[query_frame.to_pixel(ego), np.ones(3)] @ t.T
    if np.any(np.abs(uv[:, 2]) < 1e-9):
        raise ValueError("transform sends the query centre to infinity")
    world = map_frame.to_world(uv[:, :2] / uv[:, 2:3])
    f, l = world[1] - world[0], world[2] - world[0]
    yaw = math.atan2(f[1], f[0])
    skew = math.degrees(math.atan2(f[0] * l[1] - f[1] * l[0], f @ l)) - 90.0
    return TransformCheck(Pose2D(float(world[0, 0]), float(world[0, 1]), yaw),
                          float(np.hypot(*f) / axis_m), float(np.hypot(*l) / axis_m), float(skew))
