"""ECC aligner ("ecc"): the correlation aligner, then Euclidean ECC refinement.

The correlation answer seeds ``cv2.findTransformECCWithMask`` (``MOTION_EUCLIDEAN``)
between the query (template, masked by its valid pixels) and the map around the
seed (masked where the window has data), on three class channels (areas,
walkways/carparks, markings). ECC maximises the correlation coefficient by
Gauss-Newton steps on a smoothed image, so it refines a nearby seed continuously
rather than on a grid. Its step is kept only if it stays within ``max_shift_m`` /
``max_rotation_deg`` of the seed (it may otherwise have slid along a road) and the
masked multi-class NCC at the ECC pose is not worse than at the seed by more than
``max_ncc_loss``; otherwise the correlation answer is returned unchanged
(``debug["ecc"]`` says why).

Confidence is the correlation aligner's (``CONFIDENCE_THRESHOLD`` is the same).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import check_options, option
from ..geometry import CV_FROM_CONTINUOUS, Pose2D, angle_diff, pixel_transform
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..registry import register
from ..ncc import ncc_at
from ..stages import Alignment, Candidate
from ._render import ecc_channels
from ._search import (class_canvas, common_classes, pose_from_transform,
                      query_to_window_transform)
from .correlation import CONFIDENCE_THRESHOLD, CorrelationAligner

__all__ = ["EccAligner", "CONFIDENCE_THRESHOLD"]


@register("aligner", "ecc")
class EccAligner:
    """Correlation aligner refined by Euclidean ECC (cv2.findTransformECCWithMask)."""

    @dataclass
    class Config:
        #: options of the seeding correlation aligner
        correlation: CorrelationAligner.Config = field(default_factory=CorrelationAligner.Config)
        #: ECC iterations and convergence threshold
        iterations: int = option(60, ge=1)
        epsilon: float = 1e-5
        #: Gaussian pre-filter of ECC, pixels (odd; 1 = none)
        gauss_filter: int = option(5, ge=1)
        #: reject an ECC step larger than this (the seed is kept)
        max_shift_m: float = 2.0
        max_rotation_deg: float = 2.0
        #: reject an ECC step that lowers the multi-class NCC by more than this (the NCC is in
        #: [-1, 1], so 2 never rejects)
        max_ncc_loss: float = option(0.0, ge=0.0, le=2.0)

        def __post_init__(self):
            check_options(self, "aligner[ecc]")  # the option() ranges also for Config(...) built directly
            if self.iterations < 1 or self.epsilon <= 0:
                raise ValueError("iterations must be >= 1 and epsilon > 0")
            if self.gauss_filter < 1 or self.gauss_filter % 2 == 0:
                raise ValueError(f"gauss_filter must be an odd number >= 1, got {self.gauss_filter}")

    def __init__(self, config: "EccAligner.Config"):
        self.config = config
        self.seed_aligner = CorrelationAligner(config.correlation)

    def align(self, query: BEVRaster, window: MapRaster, grid: SearchGrid,
              candidate: Candidate) -> Alignment:
        return self.refine_alignment(query, window, self.seed_aligner.align(query, window, grid, candidate))

    def refine_alignment(self, query: BEVRaster, window: MapRaster, seed: Alignment) -> Alignment:
        """ECC-refine an existing correlation answer (what :meth:`align` does after seeding)."""
        if not seed.ok or seed.pose is None:
            return seed
        pose, note = self.refine(query, window, seed.pose)
        debug = dict(seed.debug, ecc=note, seed_pose=seed.pose)
        return Alignment(pose, True, "", seed.confidence, 0,
                         query_to_window_transform(query, window, pose), debug)

    def refine(self, query: BEVRaster, window: MapRaster, seed: Pose2D) -> tuple[Pose2D, str]:
        """ECC from ``seed``; returns (pose, note). The note is "refined" or why not."""
        import cv2

        cfg = self.config
        classes = common_classes(query, window)
        half = 0.5 * math.hypot(*query.frame.extent_m) + cfg.max_shift_m + 2.0
        layers, known, frame = class_canvas(window, classes,
                                          (seed.x - half, seed.y - half, seed.x + half, seed.y + half),
                                          query.resolution)
        q = query.with_classes(classes)
        template = ecc_channels(q.layers * q.valid[None], classes)
        image = ecc_channels(layers, classes)
        t0 = pixel_transform(frame.pixel_from_world(), seed, query.frame.pixel_from_ego())
        w0 = (CV_FROM_CONTINUOUS @ t0 @ np.linalg.inv(CV_FROM_CONTINUOUS))[:2].astype(np.float32)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.iterations, cfg.epsilon)
        try:
            _cc, w = cv2.findTransformECCWithMask(
                template, image, q.valid.astype(np.uint8) * 255, known.astype(np.uint8) * 255,
                w0, cv2.MOTION_EUCLIDEAN, crit, cfg.gauss_filter)
        except cv2.error as e:
            return seed, f"ECC did not converge: {str(e).strip().splitlines()[-1][:120]}"
        t = np.linalg.inv(CV_FROM_CONTINUOUS) @ np.vstack([w, [0, 0, 1]]) @ CV_FROM_CONTINUOUS
        pose = pose_from_transform(t, query.frame, frame).pose
        if pose.distance(seed) > cfg.max_shift_m:
            return seed, f"ECC moved {pose.distance(seed):.2f} m (> max_shift_m {cfg.max_shift_m:g})"
        turn = math.degrees(abs(angle_diff(pose.yaw, seed.yaw)))
        if turn > cfg.max_rotation_deg:
            return seed, f"ECC turned {turn:.2f} deg (> max_rotation_deg {cfg.max_rotation_deg:g})"
        s0 = ncc_at(query, layers, frame, seed, classes)
        s1 = ncc_at(query, layers, frame, pose, classes)
        if s1 < s0 - cfg.max_ncc_loss:
            return seed, f"ECC lowered the NCC from {s0:.4f} to {s1:.4f}"
        return pose, "refined"
