"""Temporal accumulation: several sweeps merged into the current ego frame.

The paper accumulates 2/4/8 frames; each earlier sweep is moved into the ego frame
of *now* with its relative pose (odometry), or, where there is none, with the pose ICP
finds for it (:mod:`.icp`). The merged cloud remembers which sweep
each point came from and where that sweep's sensor was, so the BEV front end can
ray-cast every sweep from its own origin (free space of an earlier sweep is free
space now).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from ..geometry import Pose2D
from .io import PointCloud

__all__ = ["accumulate", "relative_matrix"]


def relative_matrix(rel_pose) -> np.ndarray:
    """A 4x4 (earlier ego -> current ego) from a :class:`Pose2D` or a 4x4 / 3x3 array."""
    if isinstance(rel_pose, Pose2D):
        m = np.eye(4)
        m[:2, :2] = rel_pose.matrix()[:2, :2]
        m[:2, 3] = rel_pose.xy
        return m
    a = np.asarray(rel_pose, float)
    if a.shape == (4, 4):
        if not np.all(np.isfinite(a)):
            raise ValueError("relative pose matrix has NaN or inf entries")
        return a
    if a.shape == (3, 3):
        return relative_matrix(Pose2D.from_matrix(a))
    raise ValueError(f"relative pose must be a Pose2D or a 4x4/3x3 matrix, got shape {a.shape}")


def accumulate(clouds_with_rel_poses: Iterable[tuple[PointCloud, object]]) -> PointCloud:
    """Merge sweeps into the current ego frame.

    Parameters
    ----------
    clouds_with_rel_poses : iterable of (PointCloud, rel_pose)
        Each cloud in *its own* ego frame, with the pose of that ego frame in the
        current ego frame (``Pose2D`` or a 4x4 matrix; identity for the current
        sweep). Order is free; list the current sweep first by convention. A
        ``rel_pose`` of None (no odometry) is found by ICP
        (:func:`bevclassic.lidar.icp.place_sweeps`, optional extra ``lidar``): then the
        current sweep must come first and the earlier ones newest first, and a sweep
        ICP cannot place is left out.

    Returns
    -------
    PointCloud
        All points in the current ego frame, with ``sweep`` (index into the input
        order), ``origins`` (each sweep's sensor position in the current frame) and
        ``sweep_poses`` (each sweep's ego frame in the current frame, 4x4).
        Intensity / ring are kept when every sweep has them.
    """
    items = list(clouds_with_rel_poses)
    if not items:
        raise ValueError("accumulate needs at least one sweep")
    if any(rel is None for _, rel in items[1:]):
        from .icp import place_sweeps

        items, _ = place_sweeps(items)
    parts, origins, poses = [], [], []
    for k, (cloud, rel) in enumerate(items):
        m = relative_matrix(rel)
        poses.append(m)
        moved = cloud.transformed(m)
        org = moved.origins if moved.origins is not None else np.zeros((1, 3))
        origins.append(org[0])
        parts.append(PointCloud(moved.xyz, moved.intensity, moved.ring, cloud.n_dropped,
                                np.full(len(moved), k, np.int16), org[:1]))
    merged = PointCloud.concatenate(parts)
    sweep = np.concatenate([p.sweep for p in parts])
    return PointCloud(merged.xyz, merged.intensity, merged.ring, merged.n_dropped, sweep,
                      np.asarray(origins), np.asarray(poses))
