"""Feature aligners ("orb", "sift", "akaze"): keypoints on rendered label rasters + RANSAC.

The paper's fine stage: detect keypoints in the BEV query and in the map of the
3x3 block, match descriptors (Lowe ratio test and a mutual nearest-neighbour
check), fit a transform with RANSAC, and read the pose off the transform by
projecting the query centre and its forward axis.

* ``model: homography`` -- the paper's choice (8 DoF, ``cv2.findHomography``);
* ``model: rigid`` (default) -- a similarity (``cv2.estimateAffinePartial2D``: rotation,
  translation and a scale that must stay near 1, since both rasters have a known
  resolution).

Both fits are :func:`.ransac.ransac_fit`.

Either way a transform far from a rigid motion at the known scale (scale error >
``max_scale_error``, shear > ``max_skew_deg``, mirroring) is declined with a reason.
Label rasters are flat, so they are first rendered for detection
(:mod:`._render`: ``classes``, ``blur``, ``distance``, ``edges``); unknown query
pixels are excluded from detection.

Confidence
----------
``confidence = (1 - exp(-(inliers - min_inliers + 1) / 8)) * min(1, inlier_ratio / 0.4)``,
0 for declined answers; ``CONFIDENCE_THRESHOLD`` is the level above which answers
are trusted (measured precision in ``eval/results/alignment.md``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..config import check_options, option
from ..geometry import CV_FROM_CONTINUOUS
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..registry import register
from ..stages import Alignment, Candidate
from ._render import detection_mask, render
from .ransac import ransac_fit
from ._search import class_canvas, common_classes, pose_from_transform, search_region

__all__ = ["FeatureAligner", "OrbAligner", "SiftAligner", "AkazeAligner", "CONFIDENCE_THRESHOLD"]

#: answers at or above this confidence are the trustworthy ones
CONFIDENCE_THRESHOLD = 0.5

# OpenCV keypoint coordinates put integers on pixel centres; ours on corners
_CONT_FROM_CV = np.linalg.inv(CV_FROM_CONTINUOUS)


def _to_continuous(pts_cv: np.ndarray, scale: float) -> np.ndarray:
    """(N, 2) OpenCV keypoint coordinates on an image resized by ``scale`` -> continuous
    pixel coordinates of the full-resolution raster."""
    uv = np.c_[pts_cv, np.ones(len(pts_cv))] @ _CONT_FROM_CV.T
    return uv[:, :2] / scale


@dataclass
class FeatureConfig:
    """Options shared by the keypoint aligners."""

    #: transform model fitted by RANSAC
    model: Literal["rigid", "homography"] = "rigid"
    #: how the label raster is rendered for detection (see ``_render``)
    rendering: Literal["classes", "blur", "distance", "edges"] = "blur"
    blur_px: float = 1.5
    band_px: float = 8.0
    #: image scales at which keypoints are detected (1 = the raster's resolution)
    scales: tuple[float, ...] = (1.0,)
    #: keypoints kept per image and scale (ORB / SIFT ``nfeatures``; 0 = no limit for SIFT)
    n_features: int = 3000
    #: Lowe ratio test (best / second-best descriptor distance)
    ratio: float = option(0.8, gt=0, le=1)
    #: keep only matches that are each other's nearest neighbour
    mutual: bool = True
    #: RANSAC inlier threshold, query pixels
    ransac_px: float = option(4.0, gt=0)
    ransac_iters: int = 4000
    #: decline with fewer inliers than this
    min_inliers: int = option(6, ge=3)
    #: decline transforms whose axis scale differs from 1 by more than this
    max_scale_error: float = option(0.15, ge=0)
    #: decline transforms that shear the query axes by more than this
    max_skew_deg: float = 6.0
    #: keypoints this close to unknown query pixels are dropped (the border is not on the map)
    erode_px: int = 4
    #: map around the block given to the detector (the query reaches ~71 m from the ego)
    map_margin_m: float = 60.0

    def __post_init__(self):
        check_options(self, "aligner[features]")  # the option() ranges also for Config(...) built directly
        if not self.scales or any(s <= 0 for s in self.scales):
            raise ValueError("scales must be positive numbers")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.min_inliers < 3 or self.ransac_px <= 0:
            raise ValueError("min_inliers must be >= 3 and ransac_px > 0")


def feature_confidence(inliers: int, matches: int, min_inliers: int) -> float:
    """See the module docstring."""
    if inliers < min_inliers or matches <= 0:
        return 0.0
    ratio = inliers / matches
    return float((1.0 - math.exp(-(inliers - min_inliers + 1) / 8.0)) * min(1.0, ratio / 0.4))


class FeatureAligner:
    """Base of the keypoint aligners; subclasses choose the detector and the norm."""

    Config = FeatureConfig
    #: cv2 norm for descriptor matching
    norm: int = 0

    def __init__(self, config: FeatureConfig):
        self.config = config
        self._detector = None

    # -- detector -----------------------------------------------------------------------
    def make_detector(self):  # pragma: no cover - overridden
        raise NotImplementedError

    @property
    def detector(self):
        if self._detector is None:
            self._detector = self.make_detector()
        return self._detector

    def __getstate__(self):  # cv2 detectors do not pickle; rebuild them in the worker
        return {"config": self.config, "_detector": None}

    def detect(self, image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Keypoints (N, 2) continuous full-resolution pixels and descriptors (N, D)."""
        import cv2

        pts, descs = [], []
        for s in self.config.scales:
            if abs(s - 1.0) > 1e-9:
                size = (max(1, int(round(image.shape[1] * s))), max(1, int(round(image.shape[0] * s))))
                img = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
                msk = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
            else:
                img, msk = image, mask
            kps, d = self.detector.detectAndCompute(img, msk)
            if d is None or not kps:
                continue
            pts.append(_to_continuous(np.array([k.pt for k in kps], float), s))
            descs.append(d)
        if not pts:
            return np.zeros((0, 2)), None
        return np.concatenate(pts), np.concatenate(descs)

    # -- matching -----------------------------------------------------------------------
    def match(self, dq: np.ndarray, dm: np.ndarray) -> np.ndarray:
        """(M, 2) index pairs (query, map) passing the ratio test and the mutual check."""
        import cv2

        bf = cv2.BFMatcher(self.norm)
        knn = bf.knnMatch(dq, dm, k=2)
        pairs = []
        for m in knn:
            if len(m) == 0:
                continue
            if len(m) == 1 or m[0].distance < self.config.ratio * m[1].distance:
                pairs.append((m[0].queryIdx, m[0].trainIdx))
        if not pairs:
            return np.zeros((0, 2), int)
        pairs = np.array(pairs, int)
        if self.config.mutual:
            back = bf.match(dm, dq)
            best_q = np.full(len(dm), -1, int)
            for b in back:
                best_q[b.queryIdx] = b.trainIdx
            pairs = pairs[best_q[pairs[:, 1]] == pairs[:, 0]]
        return pairs

    # -- the stage ------------------------------------------------------------------------
    def align(self, query: BEVRaster, window: MapRaster, grid: SearchGrid,
              candidate: Candidate) -> Alignment:
        cfg = self.config
        t0 = time.process_time()
        classes = common_classes(query, window)
        if not classes:
            return Alignment.failed(f"query classes {query.classes} share none with the map's "
                                    f"{window.classes}")
        region = search_region(window, grid, candidate)
        b = region.block
        m = cfg.map_margin_m
        map_layers, known, canvas = class_canvas(window, classes, (b[0] - m, b[1] - m, b[2] + m, b[3] + m),
                                               query.resolution)
        q = query.with_classes(classes)
        q_img = render(q.layers, classes, q.valid, mode=cfg.rendering, blur_px=cfg.blur_px,
                       band_px=cfg.band_px)
        m_img = render(map_layers, classes, known, mode=cfg.rendering, blur_px=cfg.blur_px,
                       band_px=cfg.band_px)
        pq, dq = self.detect(q_img, detection_mask(q.valid, cfg.erode_px))
        pm, dm = self.detect(m_img, detection_mask(known, 2))
        debug = {"query_keypoints": len(pq), "map_keypoints": len(pm), "block": b}
        if dq is None or dm is None or len(pq) < cfg.min_inliers or len(pm) < cfg.min_inliers:
            return Alignment.failed(f"too few keypoints (query {len(pq)}, map {len(pm)}; need "
                                    f"{cfg.min_inliers})", debug=debug)
        pairs = self.match(dq, dm)
        debug["matches"] = len(pairs)
        if len(pairs) < cfg.min_inliers:
            return Alignment.failed(f"{len(pairs)} matches pass the ratio/mutual tests (need "
                                    f"{cfg.min_inliers})", debug=debug)
        src = pq[pairs[:, 0]].astype(np.float32)
        dst = pm[pairs[:, 1]].astype(np.float32)
        # "rigid" fits a similarity: the scale is checked against 1 below, with a reason
        t, inl = ransac_fit(src, dst, model="similarity" if cfg.model == "rigid" else "homography",
                            threshold=cfg.ransac_px, iterations=cfg.ransac_iters)
        if t is None:
            return Alignment.failed(f"RANSAC ({cfg.model}) found no transform from {len(pairs)} matches",
                                    debug=debug)
        n_in = int(np.count_nonzero(inl))
        debug.update(inliers=n_in, inlier_ratio=n_in / len(pairs), inlier_pairs=np.c_[src, dst][inl])
        # query pixels -> window pixels
        transform = window.frame.pixel_from_world() @ np.linalg.inv(canvas.pixel_from_world()) @ t
        try:
            check = pose_from_transform(t, query.frame, canvas)
        except ValueError as e:
            return Alignment.failed(f"degenerate {cfg.model} transform: {e}", inliers=n_in,
                                    transform=transform, debug=debug)
        conf = feature_confidence(n_in, len(pairs), cfg.min_inliers)
        debug.update(scale=(check.scale_forward, check.scale_left), skew_deg=check.skew_deg,
                     process_time_s=time.process_time() - t0)
        kw = dict(pose=check.pose, inliers=n_in, transform=transform, debug=debug)
        if n_in < cfg.min_inliers:
            return Alignment.failed(f"{n_in} RANSAC inliers (< min_inliers {cfg.min_inliers})",
                                    confidence=0.0, **kw)
        why = check.reason_not_rigid(max_scale_error=cfg.max_scale_error, max_skew_deg=cfg.max_skew_deg)
        if why:
            return Alignment.failed(why, confidence=0.0, **kw)
        if not region.contains(check.pose.xy):
            return Alignment.failed(f"pose ({check.pose.x:.1f}, {check.pose.y:.1f}) lies outside the "
                                    f"block {tuple(round(v, 1) for v in b)}", confidence=0.0, **kw)
        return Alignment(check.pose, True, "", conf, n_in, transform, debug)


@register("aligner", "orb")
class OrbAligner(FeatureAligner):
    """ORB keypoints on rendered rasters, ratio + mutual matching, RANSAC rigid/homography."""

    @dataclass
    class Config(FeatureConfig):
        pass

    norm = 6  # cv2.NORM_HAMMING

    def make_detector(self):
        import cv2

        return cv2.ORB_create(nfeatures=self.config.n_features, scaleFactor=1.2, nlevels=6,
                              edgeThreshold=19, patchSize=31, fastThreshold=8)


@register("aligner", "sift")
class SiftAligner(FeatureAligner):
    """SIFT keypoints on rendered rasters, ratio + mutual matching, RANSAC rigid/homography."""

    @dataclass
    class Config(FeatureConfig):
        pass

    norm = 4  # cv2.NORM_L2

    def make_detector(self):
        import cv2

        return cv2.SIFT_create(nfeatures=self.config.n_features, contrastThreshold=0.02,
                               edgeThreshold=12, sigma=1.6)


@register("aligner", "akaze")
class AkazeAligner(FeatureAligner):
    """AKAZE keypoints (nonlinear scale space) on rendered rasters, RANSAC rigid/homography."""

    @dataclass
    class Config(FeatureConfig):
        pass

    norm = 6  # cv2.NORM_HAMMING

    def make_detector(self):
        import cv2

        create = getattr(cv2, "AKAZE_create", None) or cv2.xfeatures2d.AKAZE_create
        return create(threshold=0.0005)
