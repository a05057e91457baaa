"""The ``query`` segmenter: the sample's own BEV query raster, plus multi-frame fusion.

A dataset that already carries BEV queries (ground-truth rasters, a perception
stack's output, the synthetic towns) needs no segmentation: this stage hands the
raster through. :func:`accumulate_frames` is the paper's temporal fusion (2/4/8
frames): earlier frames are warped into the current ego frame with their odometry
``rel_pose`` and fused with the current one. The :class:`~bevclassic.localizer.Localizer`
applies it after any segmenter, so lidar or camera BEVs can be fused the same way.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from ..errors import InputError
from ..geometry import Pose2D, pixel_transform, warp_layers
from ..raster import BEVRaster
from ..registry import register
from ..stages import SensorInput

__all__ = ["QuerySegmenter", "accumulate_frames", "reaches_canvas", "FUSE_MODES"]

FUSE_MODES = ("max", "mean")


@register("segmenter", "query")
class QuerySegmenter:
    """Use the sample's BEV query raster as is (no sensors needed)."""

    @dataclass(frozen=True)
    class Config:
        pass

    def __init__(self, config: "QuerySegmenter.Config"):
        self.config = config

    def segment(self, inputs: SensorInput) -> BEVRaster:
        if inputs.query is None:
            raise InputError("the 'query' segmenter needs a sample with a 'query' raster; this one "
                             "only has sensors (pick the lidar, camera or fusion segmenter)",
                             key="query")
        return inputs.query


def accumulate_frames(current: BEVRaster, history: Sequence[tuple[BEVRaster, Pose2D]], *,
                      fuse: Literal["max", "mean"] = "mean") -> BEVRaster:
    """Fuse earlier BEV frames into the current ego frame.

    Parameters
    ----------
    current : BEVRaster
        The frame of now; defines the output canvas, classes and resolution.
    history : sequence of (BEVRaster, Pose2D)
        Earlier frames, each with its pose relative to the current ego frame (the pose
        of the earlier ego frame expressed in the current one, as in ``samples.jsonl``
        ``history[].rel_pose``). Their classes are matched to ``current`` by name.
    fuse : {"max", "mean"}
        Per pixel and class, over the frames that *observed* the pixel (validity):
        ``"max"`` keeps the strongest evidence (fills gaps, also keeps every spurious
        blob); ``"mean"`` averages it (a class seen in most frames stays above 0.5,
        a one-frame false positive fades), which is what repeated noisy perception
        needs. Frames that did not observe a pixel do not vote there.

    Returns
    -------
    BEVRaster
        On ``current.frame``: layers (C, H, W) float32 in [0, 1]; ``valid`` = observed
        by at least one frame.
    """
    if fuse not in FUSE_MODES:
        raise ValueError(f"fuse must be one of {FUSE_MODES}, got {fuse!r}")
    if not history:
        return current
    frame = current.frame
    valid0 = current.valid.astype(np.float32)
    acc = current.layers * valid0[None]
    count = valid0.copy()
    for bev, rel_pose in history:
        bev = bev.with_classes(current.classes)
        cur_from_hist = pixel_transform(frame.pixel_from_ego(), rel_pose, bev.frame.pixel_from_ego())
        layers = warp_layers(bev.layers, cur_from_hist, frame.shape, interpolation="linear")
        # a pixel counts as observed only where the whole bilinear footprint was observed,
        # so the edge of the earlier frame's coverage does not bleed half-values in
        seen = warp_layers(bev.valid.astype(np.float32), cur_from_hist, frame.shape,
                           interpolation="linear") > 0.999
        seen_f = seen.astype(np.float32)
        if fuse == "max":
            acc = np.maximum(acc, layers * seen_f[None])
        else:
            acc += layers * seen_f[None]
        count += seen_f
    valid = count > 0
    if fuse == "mean":
        acc = np.divide(acc, np.maximum(count, 1.0)[None])
    return BEVRaster(np.clip(acc, 0.0, 1.0).astype(np.float32), current.classes, frame, valid)


def reaches_canvas(current: BEVRaster, earlier: BEVRaster, rel_pose: Pose2D) -> bool:
    """Whether the bounding box of ``earlier``'s observed pixels, placed by ``rel_pose`` (its ego frame in
    ``current``'s), overlaps ``current``'s canvas: False when the earlier frame cannot add evidence to it.
    The canvas, not what ``current`` observed: fusion fills the pixels the current frame missed too."""
    import cv2

    rows, cols = np.nonzero(earlier.valid)
    if not len(rows):
        return False
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    # corners in continuous pixels, (u = column, v = row) as EgoFrame.pixel_from_ego gives them
    theirs = np.array([[c0, r0], [c1, r0], [c1, r1], [c0, r1]], np.float64)
    h, w = current.frame.shape
    canvas = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
    t = pixel_transform(current.frame.pixel_from_ego(), rel_pose, earlier.frame.pixel_from_ego())
    placed = theirs @ t[:2, :2].T + t[:2, 2]
    area, _ = cv2.intersectConvexConvex(canvas, placed.astype(np.float32))
    return area > 0.0
