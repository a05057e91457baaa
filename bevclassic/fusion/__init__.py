"""Sensor fusion: several sensors' BEVs -> one, beside :mod:`bevclassic.lidar` and :mod:`bevclassic.camera`.

* :mod:`.evidence` -- per-class evidence combined as measured log-likelihood ratios
  (:func:`fuse_evidence`, the tables :class:`ClassEvidence` / :class:`ContextEvidence`);
* :mod:`.lidar_camera` -- the lidar helps the camera (occupancy mask, road seed), then
  both count as evidence (:func:`fuse_lidar_camera`).

The ``fusion`` segmenter (:mod:`bevclassic.segmentation.fusion`) reads a sample's sensors
and calls :func:`fuse_lidar_camera`.
"""
from .evidence import (DEFAULT_TABLES, ClassEvidence, ContextEvidence, context_name, fuse_evidence,
                       likelihood_ratios)
from .lidar_camera import FusionConfig, FusionOutput, fuse_lidar_camera

__all__ = ["ClassEvidence", "ContextEvidence", "DEFAULT_TABLES", "fuse_evidence", "context_name",
           "likelihood_ratios", "FusionConfig", "FusionOutput", "fuse_lidar_camera"]
