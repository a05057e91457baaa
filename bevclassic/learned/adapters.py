"""Adapters that put learned models behind the classical stage protocols.

- :class:`TorchSegmenterAdapter` (a :class:`~bevclassic.stages.Segmenter`): wraps any
  ``torch.nn.Module`` that maps a stacked sensor tensor (1, K, H, W) to BEV class
  logits (1, C, H, W), optionally with one more channel of validity logits.
- :class:`LearnedMatcherAligner` (an :class:`~bevclassic.stages.Aligner`): wraps any
  *matcher* callable that returns point correspondences between two grey images
  (e.g. kornia's LoFTR with local weights, :func:`loftr_matcher`), then fits a rigid
  pose with RANSAC like the classical feature aligners.

Neither imports torch or kornia until used. To use one from a config, register a
subclass with a ``Config`` in a plugin (see ``README.md`` beside this file).
"""
from __future__ import annotations

import math
from typing import Callable, Protocol, Sequence

import numpy as np

from .._optional import require
from ..alignment.ransac import ransac_fit
from ..geometry import EgoFrame, Pose2D, pixel_transform, wrap_angle
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..stages import Alignment, Candidate, SensorInput

__all__ = ["TorchSegmenterAdapter", "Matcher", "LearnedMatcherAligner",
           "grey_image", "loftr_matcher"]


class TorchSegmenterAdapter:
    """A learned BEV segmenter behind the :class:`~bevclassic.stages.Segmenter` protocol.

    Parameters
    ----------
    module : torch.nn.Module
        ``module(x)`` with ``x`` of shape (1, K, H, W) float32 returns logits of shape
        (1, C, H, W) — or (1, C + 1, H, W) when ``valid_channel`` — on the ego canvas
        ``frame`` (forward up, ego origin at the centre, see :class:`~bevclassic.geometry.EgoFrame`).
    classes : the C class names, in the order of the output channels.
    frame : EgoFrame of the output.
    to_tensor : callable ``SensorInput -> ndarray (K, H_in, W_in) float32`` that stacks the
        sensors (e.g. a lidar height / density grid and IPM camera images); subclasses may
        override :meth:`inputs` instead.
    valid_channel : the last output channel is a validity logit (else all pixels valid).
    threshold : probability above which a class / a pixel's validity is kept as evidence;
        layers are the sigmoid probabilities, validity is thresholded.
    device : torch device.
    """

    def __init__(self, module, *, classes: Sequence[str], frame: EgoFrame,
                 to_tensor: Callable[[SensorInput], np.ndarray] | None = None,
                 valid_channel: bool = False, threshold: float = 0.5, device: str = "cpu"):
        self._torch = require("torch")
        self.module = module.to(device).eval()
        self.classes = tuple(classes)
        self.frame = frame
        self._to_tensor = to_tensor
        self.valid_channel = valid_channel
        self.threshold = threshold
        self.device = device

    def inputs(self, inputs: SensorInput) -> np.ndarray:
        """The stacked sensor tensor (K, H_in, W_in) float32 for one sample."""
        if self._to_tensor is None:
            raise NotImplementedError("pass to_tensor= or override TorchSegmenterAdapter.inputs")
        return self._to_tensor(inputs)

    def segment(self, inputs: SensorInput) -> BEVRaster:
        torch = self._torch
        x = np.asarray(self.inputs(inputs), np.float32)
        if x.ndim != 3 or not np.all(np.isfinite(x)):
            raise ValueError(f"sensor tensor must be a finite (K, H, W) array, got shape {x.shape}")
        with torch.inference_mode():
            out = self.module(torch.from_numpy(np.ascontiguousarray(x))[None].to(self.device))
        out = out[0].float().cpu().numpy()
        c = len(self.classes) + (1 if self.valid_channel else 0)
        if out.shape != (c,) + self.frame.shape:
            raise ValueError(f"segmenter module returned {out.shape}, expected {(c,) + self.frame.shape} "
                             f"({len(self.classes)} classes{' + validity' if self.valid_channel else ''} "
                             f"on a {self.frame.shape} canvas)")
        prob = 1.0 / (1.0 + np.exp(-np.clip(out, -30, 30)))
        valid = prob[-1] >= self.threshold if self.valid_channel else None
        layers = prob[: len(self.classes)].astype(np.float32)
        return BEVRaster(layers, self.classes, self.frame, valid)


class Matcher(Protocol):
    """Correspondences between a query image and a map image.

    Called as ``matcher(query_image, map_image)`` with two (H, W) float32 grey images
    in [0, 1]; returns ``(query_xy, map_xy, confidence)``: (N, 2) float arrays of
    (column, row) positions in array-index convention (pixel (r, c) has its centre at
    (c, r), as OpenCV, kornia and most matchers report them) and (N,) scores.
    """

    def __call__(self, query_image: np.ndarray, map_image: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


#: grey level of each class in :func:`grey_image` (markings brightest, drivable area mid)
GREY_LEVELS = {"drivable_area": 0.45, "carpark_area": 0.3, "walkway": 0.65, "ped_crossing": 0.9,
               "stop_line": 1.0, "divider": 0.8}


def grey_image(layers: np.ndarray, classes: Sequence[str], valid: np.ndarray | None = None) -> np.ndarray:
    """(C, H, W) class evidence -> (H, W) float32 grey image: each pixel takes the level of
    its brightest present class (:data:`GREY_LEVELS`), 0 elsewhere and where unknown."""
    out = np.zeros(layers.shape[1:], np.float32)
    for i, c in enumerate(classes):
        level = GREY_LEVELS.get(c, 0.5)
        out = np.maximum(out, np.where(layers[i] >= 0.5, level, 0.0).astype(np.float32))
    if valid is not None:
        out[~np.asarray(valid, bool)] = 0.0
    return out


class LearnedMatcherAligner:
    """A learned matcher behind the :class:`~bevclassic.stages.Aligner` protocol.

    The query (resampled to the map's resolution) and the map around the candidate's
    3x3 block (plus half the query's extent, so every placement can be seen) become grey
    images (:func:`grey_image`); the matcher's correspondences are lifted to ego and
    world metres and a rigid pose is fitted with RANSAC
    (:func:`~bevclassic.alignment.ransac.ransac_fit`). The pose is declined when too few
    inliers support it or its position leaves the block.

    Parameters
    ----------
    matcher : Matcher
    min_inliers : fewest RANSAC inliers for ``ok``.
    threshold_m : RANSAC inlier distance, metres.
    iterations : RANSAC iterations.
    """

    def __init__(self, matcher: Matcher, *, min_inliers: int = 12, threshold_m: float = 1.5,
                 iterations: int = 500):
        if not (threshold_m > 0 and threshold_m < float("inf")):
            raise ValueError(f"threshold_m must be a positive distance, got {threshold_m!r}")
        for name, v in (("min_inliers", min_inliers), ("iterations", iterations)):
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {v!r}")
        self.matcher = matcher
        self.min_inliers = int(min_inliers)
        self.threshold_m = float(threshold_m)
        self.iterations = int(iterations)

    def align(self, query: BEVRaster, window: MapRaster, grid: SearchGrid,
              candidate: Candidate) -> Alignment:
        if not query.valid.any():
            return Alignment.failed("query has no valid pixels")
        res = window.resolution
        if abs(query.resolution - res) > 1e-9:
            # the map's pixels, nearest to the query's extent: features need no exact extent
            fh, fl = query.frame.extent_m
            query = query.resampled(res, (int(round(fh / res)), int(round(fl / res))))
        classes = [c for c in window.classes if c in query.classes]
        q = query.with_classes(classes)
        block = grid.block_bounds(*candidate.cell)
        half = max(query.frame.extent_m) / 2
        wb = window.bounds
        area = (max(wb[0], block[0] - half), max(wb[1], block[1] - half),
                min(wb[2], block[2] + half), min(wb[3], block[3] + half))
        crop = window.crop(area).with_classes(classes)
        q_img = grey_image(q.layers, classes, q.valid)
        m_img = grey_image(crop.layers.astype(np.float32), classes)
        q_xy, m_xy, _conf = self.matcher(q_img, m_img)
        q_xy, m_xy = np.asarray(q_xy, float).reshape(-1, 2), np.asarray(m_xy, float).reshape(-1, 2)
        if len(q_xy) != len(m_xy):
            raise ValueError(f"matcher returned {len(q_xy)} query points but {len(m_xy)} map points")
        # array-index -> continuous pixel convention (+0.5), then metres via the frames
        ego = q.frame.to_ego(q_xy + 0.5)
        world = crop.frame.to_world(m_xy + 0.5)
        m, inl = ransac_fit(ego, world, model="rigid", threshold=self.threshold_m, iterations=self.iterations)
        debug = {"matches": len(q_xy), "query_xy": q_xy, "map_xy": m_xy, "inlier_mask": inl}
        if m is None:
            why = (f"only {len(q_xy)} correspondences" if len(q_xy) < 2 else
                   f"RANSAC found no rigid model among {len(q_xy)} matches (0 inliers)")
            return Alignment.failed(why, inliers=0, debug=debug)
        pose = Pose2D(m[0, 2], m[1, 2], wrap_angle(math.atan2(m[1, 0], m[0, 0])))
        transform = pixel_transform(window.frame.pixel_from_world(), pose, query.frame.pixel_from_ego())
        n_in = int(inl.sum())
        conf = float(n_in / max(1, len(q_xy))) * min(1.0, n_in / (2.0 * self.min_inliers))
        kw = dict(pose=pose, confidence=conf, inliers=n_in, transform=transform, debug=debug)
        if n_in < self.min_inliers:
            return Alignment.failed(f"{n_in} RANSAC inliers < min_inliers {self.min_inliers}", **kw)
        x0, y0, x1, y1 = block
        if not (x0 <= pose.x <= x1 and y0 <= pose.y <= y1):
            return Alignment.failed("fitted position lies outside the candidate's 3x3 block", **kw)
        return Alignment(pose, True, "", conf, n_in, transform, debug)


def loftr_matcher(weights: str, *, device: str = "cpu", min_confidence: float = 0.5) -> Matcher:
    """kornia's LoFTR as a :class:`Matcher`, with weights from a local file (no download).

    Needs ``kornia`` (``pip install 'bevclassic[learned]' kornia``). ``weights`` is a
    LoFTR state dict (e.g. ``loftr_outdoor.ckpt``; a Lightning checkpoint's ``state_dict``
    is unwrapped).
    """
    from pathlib import Path

    from ..errors import InputError

    torch = require("torch")
    kornia_feature = require("kornia.feature")
    path = Path(weights)
    if not path.is_file():
        raise InputError("LoFTR weights not found (nothing is downloaded)", file=path, key="weights")
    net = kornia_feature.LoFTR(pretrained=None)
    sd = torch.load(path, map_location="cpu", weights_only=True)
    sd = sd.get("state_dict", sd) if isinstance(sd, dict) else sd
    net.load_state_dict({k.removeprefix("matcher."): v for k, v in sd.items()})
    net = net.to(device).eval()

    def match(query_image: np.ndarray, map_image: np.ndarray):
        def t(img):
            return torch.from_numpy(np.ascontiguousarray(img, np.float32))[None, None].to(device)

        with torch.inference_mode():
            out = net({"image0": t(query_image), "image1": t(map_image)})
        keep = out["confidence"] >= min_confidence
        return (out["keypoints0"][keep].cpu().numpy(), out["keypoints1"][keep].cpu().numpy(),
                out["confidence"][keep].cpu().numpy())

    return match
