"""Sweep-to-sweeps registration: where an earlier sweep's ego frame lies in the current one.

A sample's ``sensors.lidar_history`` entry without ``rel_pose`` (no odometry) is placed by
point-to-plane ICP (open3d ``registration_icp``, optional extra ``lidar``) against the
sweeps already placed, newest first, like a scan-to-local-map odometry (kiss-icp): the
first earlier sweep starts from a few guesses straight behind (the best overlap after the
coarsest round goes on), every further one from a constant-velocity guess. Coarse to
fine: the correspondence distance shrinks over ``max_distances_m`` on clouds thinned to
``voxel_m``. The 6-DoF result is reduced to the planar pose (x, y, yaw) the accumulation
uses.

Where odometry is given it is kept. On simulated drives (``eval/results/icp.md``) ICP
started from the odometry places sweeps 4-5x closer to the truth than the odometry, but
localization is no better for it (retrieval limits it, not 0.1 m of drift), while each
registration costs ~0.2 s and needs open3d; ``place_sweeps(refine=True)`` does it on request.

A registration with too little overlap (``min_fitness``) or that ends more than
``max_step_m`` from its starting guess is a failed value with a reason; the sweep is then
left out of the accumulation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .._checks import is_finite_number
from .._optional import require
from ..geometry import Pose2D, wrap_angle
from .accumulate import accumulate
from .io import PointCloud

__all__ = ["IcpConfig", "Registration", "register_sweep", "place_sweeps"]

#: starting guesses (metres straight behind) for a sweep with no motion known yet
_START_BEHIND_M = (0.0, 3.0, 6.0, 9.0)


@dataclass(frozen=True)
class IcpConfig:
    """Options of :func:`register_sweep`.

    voxel_m : both clouds are thinned to one point per voxel of this size, metres.
    normal_radius_m, normal_max_nn : neighbourhood of the target's normal estimate.
    max_distances_m : correspondence distance of each coarse-to-fine round, metres.
    iterations : ICP iterations per round.
    max_range_m : points farther than this from their sensor are left out (sparse rings).
    min_fitness : fewest source points with a correspondence at the last round (fraction).
    max_step_m : a result farther than this from the starting guess is refused, metres.
    """

    voxel_m: float = 0.4
    normal_radius_m: float = 1.2
    normal_max_nn: int = 30
    max_distances_m: tuple[float, ...] = (3.0, 1.0, 0.4)
    iterations: int = 30
    max_range_m: float = 60.0
    min_fitness: float = 0.3
    max_step_m: float = 15.0

    def __post_init__(self):
        for name in ("voxel_m", "normal_radius_m", "max_range_m", "max_step_m"):
            v = getattr(self, name)
            if not is_finite_number(v, positive=True):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not self.max_distances_m or not all(is_finite_number(d, positive=True) for d in self.max_distances_m):
            raise ValueError(f"max_distances_m must be positive distances, got {self.max_distances_m!r}")
        if not 0.0 <= self.min_fitness <= 1.0:
            raise ValueError(f"min_fitness must be in [0, 1], got {self.min_fitness!r}")
        if self.iterations < 1 or self.normal_max_nn < 3:
            raise ValueError("iterations must be >= 1 and normal_max_nn >= 3")


@dataclass(frozen=True)
class Registration:
    """Pose of the source sweep's ego frame in the target's frame, or why there is none."""

    pose: Pose2D | None
    fitness: float = 0.0
    rmse_m: float = math.inf
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.pose is not None


def _o3d_cloud(o3d, xyz: np.ndarray, config: IcpConfig):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))
    return pc.voxel_down_sample(config.voxel_m)


def _near(cloud: PointCloud, max_range_m: float) -> np.ndarray:
    org = cloud.origins[0] if cloud.origins is not None and len(cloud.origins) else np.zeros(3)
    d = np.linalg.norm(cloud.xyz[:, :2] - org[:2], axis=1)
    return cloud.xyz[d <= max_range_m]


def _planar(m: np.ndarray) -> Pose2D:
    return Pose2D(float(m[0, 3]), float(m[1, 3]), wrap_angle(math.atan2(m[1, 0], m[0, 0])))


def _matrix(p: Pose2D) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = p.matrix()[:2, :2]
    m[:2, 3] = p.xy
    return m


def register_sweep(source: PointCloud, target: PointCloud, init: Pose2D | Sequence[Pose2D] | None = None,
                   config: IcpConfig | None = None) -> Registration:
    """Point-to-plane ICP of ``source`` (its own ego frame) onto ``target``.

    Parameters
    ----------
    source, target : PointCloud
        ``target`` may be several sweeps already merged into one frame.
    init : Pose2D or sequence of Pose2D, optional
        Starting guess(es) of the source frame in the target frame (identity if omitted);
        of several, the one with the best overlap after the first (coarsest) round goes on.

    Returns
    -------
    Registration
        ``pose`` = the source ego frame in the target frame (planar part of the 6-DoF fit).
    """
    o3d = require("open3d")
    config = config or IcpConfig()
    reg = o3d.pipelines.registration
    src = _o3d_cloud(o3d, _near(source, config.max_range_m), config)
    tgt = _o3d_cloud(o3d, target.xyz, config)
    if len(src.points) < 50 or len(tgt.points) < 50:
        return Registration(None, reason=f"too few points to register ({len(src.points)} source, "
                                         f"{len(tgt.points)} target after thinning)")
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_m,
                                                              max_nn=config.normal_max_nn))
    guesses = [Pose2D.identity()] if init is None else [init] if isinstance(init, Pose2D) else list(init)
    criteria = reg.ICPConvergenceCriteria(max_iteration=config.iterations)
    plane = reg.TransformationEstimationPointToPlane()
    first, *finer = config.max_distances_m
    tries = [reg.registration_icp(src, tgt, first, _matrix(g), plane, criteria) for g in guesses]
    k = max(range(len(tries)), key=lambda i: (tries[i].fitness, -tries[i].inlier_rmse))
    start, result = guesses[k], tries[k]
    for dist in finer:
        result = reg.registration_icp(src, tgt, dist, result.transformation, plane, criteria)
    pose = _planar(np.asarray(result.transformation))
    fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    if fitness < config.min_fitness:
        return Registration(None, fitness, rmse, f"ICP overlap {fitness:.2f} < min_fitness {config.min_fitness}")
    moved = start.inverse() @ pose
    if math.hypot(moved.x, moved.y) > config.max_step_m:
        return Registration(None, fitness, rmse, f"ICP moved the sweep {math.hypot(moved.x, moved.y):.1f} m "
                                                 f"from its starting guess (> max_step_m {config.max_step_m})")
    return Registration(pose, fitness, rmse)


def place_sweeps(sweeps: list[tuple[PointCloud, Pose2D | None]], config: IcpConfig | None = None, *,
                 refine: bool = False) -> tuple[list[tuple[PointCloud, Pose2D]], list[Registration | None]]:
    """Give every sweep without a relative pose one by ICP.

    Parameters
    ----------
    sweeps : list of (PointCloud in its own ego frame, Pose2D in the current frame or None)
        Current sweep first (its pose is the identity), then earlier ones, newest first.
    refine : bool
        Also register the sweeps that have a pose, starting from it (the given pose is
        kept where that registration fails).

    Returns
    -------
    placed : the sweeps that have a pose (given or registered), same order
    registrations : per input sweep, the :class:`Registration` made for it (None where
        the pose was given); a failed one's sweep is not in ``placed``.
    """
    if not sweeps:
        raise ValueError("place_sweeps needs at least the current sweep")
    placed: list[tuple[PointCloud, Pose2D]] = []
    regs: list[Registration | None] = []
    for k, (cloud, rel) in enumerate(sweeps):
        if k == 0:
            placed.append((cloud, rel if rel is not None else Pose2D.identity()))
            regs.append(None)
            continue
        if rel is not None and not refine:
            placed.append((cloud, rel))
            regs.append(None)
            continue
        if rel is not None:
            guesses = [rel]
        elif len(placed) >= 2:  # constant velocity: the last step again
            last = placed[-1][1]
            guesses = [last @ (placed[-2][1].inverse() @ last)]
        else:  # no motion known yet: start at rest and a few steps behind, keep the best overlap
            guesses = [placed[-1][1] @ Pose2D(-d, 0.0, 0.0) for d in _START_BEHIND_M]
        r = register_sweep(cloud, accumulate(placed), guesses, config)
        regs.append(r)
        if r.ok or rel is not None:
            placed.append((cloud, r.pose if r.ok else rel))
    return placed, regs
