"""How far to believe each camera pixel of the BEV, measured from the images themselves.

The context label (day / night / rain) says what to expect; the images say what
this sample actually got. Two cues, both on the query canvas:

* signal-to-noise: the mosaic's brightness at a ground pixel over the sensor noise
  of the camera that saw it, times the exposure gain the mosaic applied to that
  camera (so the ratio does not depend on the gain). The noise is estimated per image (:func:`noise_sigma`,
  Immerkaer's Laplacian estimator made robust with the median), so a dark, noisy
  night frame scores low except in headlight and street-light pools, and a sunny
  frame scores high everywhere, whatever the label said;
* viewing distance: one image row spans ``d^2 / (h f)`` metres of road at ground
  distance ``d``, so far ground is sampled coarsely and a small pitch error moves
  it most. Quality is 1 up to ``full_range_m`` and falls linearly to ``far_weight``
  at the IPM's ``max_range_m``.

The fusion multiplies each camera pixel's trust by the product of the two.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import EgoFrame
from .ipm import IPMResult, block_reduce

__all__ = ["QualityConfig", "CameraQuality", "noise_sigma", "camera_quality"]

# the 3x3 kernel of Immerkaer (1996): zero response to any locally linear image;
# its coefficients' squares sum to 36, so on white noise of std s the response has std 6 s
_LAPLACE2 = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


@dataclass(frozen=True)
class QualityConfig:
    """Options of the per-pixel camera quality.

    Attributes
    ----------
    min_snr : brightness / noise at or below which a pixel carries no evidence.
    full_snr : ... and from which it is fully trusted (linear in between).
    noise_floor : lowest noise std assumed (0-1 scale): 8-bit quantisation alone is
        0.0011, and a perfect-looking frame should not make every pixel "infinitely good".
    full_range_m : ground distance up to which the viewing distance costs nothing.
    far_weight : quality at the IPM's ``max_range_m`` (linear from ``full_range_m``).
    """

    min_snr: float = 3.0
    full_snr: float = 8.0
    noise_floor: float = 0.002
    full_range_m: float = 20.0
    far_weight: float = 0.5

    def __post_init__(self):
        if not (0 <= self.min_snr < self.full_snr):
            raise ValueError(f"need 0 <= min_snr < full_snr, got {self.min_snr}, {self.full_snr}")
        # written as "not (ok)" so that NaN, which fails every comparison, is rejected too
        if not (0.0 <= self.far_weight <= 1.0 and self.full_range_m >= 0 and self.noise_floor > 0):
            raise ValueError("far_weight must be in [0, 1], full_range_m >= 0 and noise_floor > 0")


@dataclass(frozen=True, eq=False)
class CameraQuality:
    """Per-pixel camera quality on the query canvas.

    Attributes
    ----------
    quality : (H, W) float32 in [0, 1], ``snr_weight * range_weight`` (0 where unobserved).
    snr : (H, W) float32, brightness over the (gain-scaled) noise of the camera that saw the pixel.
    distance : (H, W) float32, ground distance to the nearest camera that saw it, metres.
    noise : (n_cameras,) float, each image's noise std (0-1 scale).
    """

    quality: np.ndarray
    snr: np.ndarray
    distance: np.ndarray
    noise: np.ndarray


def noise_sigma(image: np.ndarray) -> float:
    """Sensor noise std of one image (0-1 scale), robust to edges and texture.

    Parameters
    ----------
    image : (h, w, 3) uint8 RGB or (h, w) float in [0, 1]

    Returns
    -------
    float, the std of additive white noise that explains the image's fine residual:
    ``median |I * N| / (6 * 0.6745)`` over the grey image (Gaussian noise), so
    edges, which are a minority of the pixels, do not raise it.
    """
    import cv2

    img = np.asarray(image)
    g = img.astype(np.float32)
    if img.dtype == np.uint8:
        g = g / 255.0
    if g.ndim == 3:
        g = g.mean(axis=-1)
    if min(g.shape) < 3:
        raise ValueError(f"image too small for a noise estimate: {g.shape}")
    r = cv2.filter2D(np.ascontiguousarray(g), cv2.CV_32F, _LAPLACE2, borderType=cv2.BORDER_REFLECT)[1:-1, 1:-1]
    return float(np.median(np.abs(r)) / (6.0 * 0.6745))


def camera_quality(ipm: IPMResult, images, *, max_range_m: float,
                   config: QualityConfig = QualityConfig()) -> CameraQuality:
    """Quality of each query pixel of a camera mosaic (see the module docstring).

    Parameters
    ----------
    ipm : IPMResult, the mosaic (fine canvas) and its per-camera views.
    images : sequence of (h, w, 3) uint8 RGB, the input images in the order of ``ipm.views``.
    max_range_m : the IPM's range limit (where the distance weight reaches ``far_weight``).
    config : QualityConfig

    Returns
    -------
    CameraQuality on ``ipm.query_frame``.
    """
    fine: EgoFrame = ipm.frame
    f = fine.shape[0] // ipm.query_frame.shape[0]
    noise = np.array([max(noise_sigma(im), config.noise_floor) for im in images], float)
    if len(noise) != len(ipm.views):
        raise ValueError(f"{len(noise)} images for {len(ipm.views)} camera views")
    v = ipm.valid.astype(np.float32)
    # the mosaic's brightness carries each camera's exposure gain, and so does its noise
    noise_mosaic = noise * np.asarray(ipm.gains, float)
    sig = np.where(ipm.source >= 0, noise_mosaic[np.clip(ipm.source, 0, None)] if len(noise) else 1.0, 1.0)
    snr_fine = ipm.rgb.mean(axis=-1) / sig.astype(np.float32)
    dist_fine = np.full(fine.shape, np.inf, np.float32)
    for view in ipm.views:
        dist_fine = np.where(view.valid, np.minimum(dist_fine, view.distance), dist_fine)
    dist_fine = np.where(np.isfinite(dist_fine), dist_fine, 0.0)
    vq = block_reduce(v, f)
    den = np.maximum(vq, 1e-6)
    snr = block_reduce(snr_fine * v, f) / den
    dist = block_reduce(dist_fine * v, f) / den
    q_snr = np.clip((snr - config.min_snr) / (config.full_snr - config.min_snr), 0.0, 1.0)
    span = max(max_range_m - config.full_range_m, 1e-6)
    q_range = np.clip(1.0 - (1.0 - config.far_weight) * (dist - config.full_range_m) / span,
                      config.far_weight, 1.0)
    quality = np.where(vq > 0, q_snr * q_range, 0.0).astype(np.float32)
    return CameraQuality(quality, snr.astype(np.float32), dist.astype(np.float32), noise)
