"""What the camera needs from a lidar: occupied cells (with heights) and flat ground.

The lidar package (:mod:`bevclassic.lidar`) computes richer per-cell statistics;
this module turns ego-frame points into the two masks the IPM and the road model
take, so the camera stage also works with any point cloud.

Heights are measured above the IPM's own ground plane (``z = ground_z_m``), not above
the lidar front end's ground surface (:mod:`bevclassic.lidar.ground`), on purpose: the
IPM projects every pixel onto that plane, so an obstacle's shadow is cast onto it and
ground is "flat" where it lies on it (where the IPM puts its pixels in the right
place). Measured on the 10 simulated samples of ``bevclassic synth --sensors
lidar,camera --samples 5 --frames 3 --town-size 800`` (seeds 0 and 3, default fusion),
heights above the lidar surface instead doubled the road seed (884 -> 1,738 px) with
ground off the IPM plane, and the camera's drivable IoU fell 0.430 -> 0.413 (fused
0.616 -> 0.611; walkway 0.385 -> 0.387, crossing 0.054 -> 0.059).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import EgoFrame

__all__ = ["GroundOccupancy", "ground_occupancy"]


@dataclass(frozen=True, eq=False)
class GroundOccupancy:
    """Per-cell lidar summary on an ego canvas.

    Attributes
    ----------
    obstacle_height : (H, W) float32, metres above the local ground of the tallest
        return below ``max_height_m``; 0 where the cell is free or unobserved.
    obstacle_bottom : (H, W) float32, height of the lowest return above the ground
        band of each occupied cell (a tree crown or an awning has a high bottom and
        hides no ground); 0 where free.
    occupied : (H, W) bool, ``obstacle_height >= min_obstacle_m``.
    ground : (H, W) bool, cells with returns that all lie within ``ground_tol_m`` of
        the ground (flat, observed, free).
    observed : (H, W) bool, cells with any return.
    """

    obstacle_height: np.ndarray
    obstacle_bottom: np.ndarray
    occupied: np.ndarray
    ground: np.ndarray
    observed: np.ndarray


def ground_occupancy(xyz_ego: np.ndarray, frame: EgoFrame, *, ground_z_m: float = 0.0,
                     min_obstacle_m: float = 0.35, max_height_m: float = 4.0,
                     ground_tol_m: float = 0.12, min_obstacle_returns: int = 2,
                     ego_box_m: tuple[float, float, float, float] | None = (-1.2, -1.1, 3.8, 1.1),
                     ) -> GroundOccupancy:
    """Occupied and flat-ground cells from ego-frame points.

    Parameters
    ----------
    xyz_ego : (N, 3) float, ego frame (z up, ground near ``ground_z_m``)
    frame : EgoFrame
    min_obstacle_m : a cell whose tallest return is this far above the ground is
        occupied (above curbs, ~0.15 m; below car bumpers).
    max_height_m : returns above this (tree crowns, overpasses) do not block the ground.
    ground_tol_m : flat ground: every return of the cell within this of ``ground_z_m``.
        Raised sidewalks (~0.15 m) fail this test on purpose.
    min_obstacle_returns : a cell is occupied only with at least this many returns above
        ``min_obstacle_m`` (below ``max_height_m``): a raindrop or a stray echo is one
        return floating in the air, a car, wall or pole gives several per cell. With 1,
        the simulated rain clutter (returns 1.5-12 m around the sensor) masked half of the
        camera's ground (the cell and its 1-pixel dilation), and with it the road seed.
    ego_box_m : (x_min, y_min, x_max, y_max) returns from the ego vehicle's own body
        inside this box are dropped (they would hide every camera's ground).

    Returns
    -------
    GroundOccupancy
    """
    pts = np.asarray(xyz_ego, float)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got {pts.shape}")
    h, w = frame.shape
    flat, ok = frame.flat_index(pts[:, :2])
    ok &= np.all(np.isfinite(pts[:, :3]), 1)
    if ego_box_m is not None:
        x0, y0, x1, y1 = ego_box_m
        ok &= ~((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1))
    idx = flat[ok]
    z = pts[ok, 2] - ground_z_m
    below = z <= max_height_m
    raised = below & (z >= min_obstacle_m)
    n_raised = np.bincount(idx[raised], minlength=h * w)
    # returns of cells with too few raised returns count as not raised (a stray echo)
    solid = below & (~raised | (n_raised[idx] >= min_obstacle_returns))
    top = np.full(h * w, -np.inf)
    np.maximum.at(top, idx[solid], z[solid])
    bottom = np.full(h * w, np.inf)
    np.minimum.at(bottom, idx, z)
    lifted = solid & (z > 2 * ground_tol_m)
    low = np.full(h * w, np.inf)
    np.minimum.at(low, idx[lifted], z[lifted])
    count = np.bincount(idx, minlength=h * w)
    observed = count > 0
    top = np.where(np.isfinite(top), top, 0.0)
    height = np.where(top >= min_obstacle_m, top, 0.0).astype(np.float32)
    ground = observed & (top <= ground_tol_m) & (np.abs(bottom) <= ground_tol_m)
    low = np.where((height > 0) & np.isfinite(low), low, 0.0).astype(np.float32)
    return GroundOccupancy(height.reshape(h, w), low.reshape(h, w), (height >= min_obstacle_m).reshape(h, w),
                           ground.reshape(h, w), observed.reshape(h, w))
