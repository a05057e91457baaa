"""The library's one 2D RANSAC (OpenCV's), for the feature aligners and the learned matcher.

* ``"similarity"`` (rotation, translation, one scale): ``cv2.estimateAffinePartial2D``;
* ``"rigid"`` (rotation and translation, scale exactly 1): the similarity consensus picks
  the inliers, then the least-squares rigid fit on them (scikit-image's Umeyama
  ``EuclideanTransform``) and the inliers taken
  again from it, so the model is exactly rigid;
* ``"homography"``: ``cv2.findHomography``.

OpenCV works in float32: the rigid fit (world metres, e.g. UTM eastings of 500 km) hands
it coordinates relative to the points' centroids, which keeps them exact to well under a
millimetre; the other two take pixel coordinates as given.
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from .._checks import is_finite_number

__all__ = ["ransac_fit", "rigid_fit"]


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares rigid 3x3 transform ``dst ~ R src + t`` without reflection (Umeyama's
    method, scikit-image's ``EuclideanTransform``); None when the points do not determine it."""
    from skimage.transform import EuclideanTransform

    tf = EuclideanTransform.from_estimate(np.asarray(src, np.float64), np.asarray(dst, np.float64))
    return np.asarray(tf.params, np.float64) if tf else None


def ransac_fit(src: np.ndarray, dst: np.ndarray, *, model: Literal["similarity", "rigid", "homography"],
               threshold: float, iterations: int, confidence: float = 0.999
               ) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC fit of ``dst ~ T(src)`` from (N, 2) correspondences.

    Parameters
    ----------
    src, dst : (N, 2) arrays
    model : see the module docstring.
    threshold : inlier distance in the points' unit (OpenCV's ``ransacReprojThreshold``).
    iterations : most minimal samples drawn (``maxIters``).
    confidence : OpenCV stops drawing once a sample free of outliers has been drawn with this
        probability.

    Returns
    -------
    transform : (3, 3) float64, or None when OpenCV finds no model, or (rigid) when no two
        inliers lie farther apart than ``threshold`` (their rotation is not determined).
    inliers : (N,) bool
    """
    import cv2

    if not is_finite_number(threshold, positive=True):
        raise ValueError(f"threshold must be a positive distance, got {threshold!r}")
    if isinstance(iterations, bool) or int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a whole number >= 1, got {iterations!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    iterations = int(iterations)
    n = len(src)
    none = (None, np.zeros(n, bool))
    if n < 2 or (model == "homography" and n < 4):
        return none
    if model == "homography":
        t, inl = cv2.findHomography(src, dst, cv2.RANSAC, threshold, maxIters=iterations, confidence=confidence)
    elif model in ("similarity", "rigid"):
        a, b = src, dst
        if model == "rigid":
            a = np.asarray(src, np.float64).reshape(-1, 2)
            b = np.asarray(dst, np.float64).reshape(-1, 2)
            a, b = (a - a.mean(0)).astype(np.float32), (b - b.mean(0)).astype(np.float32)
        t, inl = cv2.estimateAffinePartial2D(a, b, method=cv2.RANSAC, ransacReprojThreshold=threshold,
                                             maxIters=iterations, confidence=confidence)
    else:
        raise ValueError(f"model must be 'similarity', 'rigid' or 'homography', got {model!r}")
    if t is None or inl is None:
        return none
    inliers = inl.ravel() > 0
    if model != "rigid":
        return (np.vstack([t, [0.0, 0.0, 1.0]]) if t.shape == (2, 3) else t), inliers
    src = np.asarray(src, np.float64).reshape(-1, 2)
    dst = np.asarray(dst, np.float64).reshape(-1, 2)
    if inliers.sum() < 2 or np.ptp(src[inliers], axis=0).max() <= threshold:
        return none
    # OpenCV's inliers are those of its similarity model: refit rigidly, take the inliers
    # of that, and refit once more on them
    for _ in range(2):
        m = rigid_fit(src[inliers], dst[inliers])
        if m is None:
            return none
        inliers = np.hypot(*(src @ m[:2, :2].T + m[:2, 2] - dst).T) <= threshold
        if inliers.sum() < 2:
            return none
    return m, inliers
