"""The ``lidar`` segmenter: a sample's lidar sweep(s) -> BEV raster.

Reads ``sensors.lidar`` (format ``sensors.lidar_format``, moved into the ego frame with
``sensors.T_ego_lidar``) and, when present, the toolkit extension
``sensors.lidar_history``: earlier sweeps ``[{lidar, lidar_format, T_ego_lidar,
rel_pose}]`` (``rel_pose`` = that sweep's ego frame in the current one, as
``history[].rel_pose``; without it the sweep is placed by ICP, extra ``lidar``), which are
accumulated into the current ego frame before the BEV is built (the paper's multi-frame input). The front end is
:func:`bevclassic.lidar.lidar_bev`; its options are ``bev.*``.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import EgoFrame, Pose2D
from ..lidar.bev import LidarBEV, LidarBEVConfig, lidar_bev
from ..lidar.io import PointCloud, read_point_cloud
from ..raster import BEVRaster
from ..registry import register
from ..stages import SensorInput

__all__ = ["LidarSegmenter", "load_sweeps"]


def _matrix(value, key: str, file) -> np.ndarray:
    try:
        m = np.asarray(value, float)
    except (TypeError, ValueError):
        raise InputError(f"must be a 4x4 matrix of numbers, got {value!r}", file=file, key=key) from None
    from ..geometry import rigid_transform_problem

    problem = rigid_transform_problem(m)
    if problem:
        raise InputError(problem, file=file, key=key)
    return m


def load_sweeps(sensors: dict, root=None, *, max_history: int = 8) -> list[tuple[PointCloud, Pose2D | None]]:
    """The current sweep and up to ``max_history`` earlier ones, each with its relative pose.

    Parameters
    ----------
    sensors : dict
        A sample's ``sensors`` object (paths relative to ``root``).
    root : path-like, optional
        The dataset folder.

    Returns
    -------
    list of (PointCloud in its own ego frame, Pose2D relative to the current ego frame or
    None where the entry has no ``rel_pose``), current sweep first, then newest first.
    """
    root = Path(root) if root is not None else Path(".")
    if not isinstance(sensors, dict) or not isinstance(sensors.get("lidar"), str):
        raise InputError("the 'lidar' segmenter needs sensors.lidar (a path)", key="sensors.lidar")

    def one(rec: dict, key: str) -> PointCloud:
        path = root / rec["lidar"]
        T = _matrix(rec["T_ego_lidar"], f"{key}.T_ego_lidar", path) if "T_ego_lidar" in rec else None
        return read_point_cloud(path, rec.get("lidar_format"), T=T)

    out = [(one(sensors, "sensors"), Pose2D.identity())]
    hist = sensors.get("lidar_history") or []
    if not isinstance(hist, list):
        raise InputError("must be a list of {lidar, lidar_format, T_ego_lidar, rel_pose}",
                         key="sensors.lidar_history")
    # the most recent sweeps matter most: history is oldest first
    for j, rec in list(enumerate(hist))[::-1][:max_history]:
        key = f"sensors.lidar_history[{j}]"
        if not isinstance(rec, dict) or not isinstance(rec.get("lidar"), str):
            raise InputError("must be an object with a 'lidar' path", key=key)
        # no rel_pose (no odometry): accumulate places the sweep by ICP
        rel = Pose2D.from_dict(rec["rel_pose"], key=f"{key}.rel_pose") if "rel_pose" in rec else None
        out.append((one(rec, key), rel))
    return out


@register("segmenter", "lidar")
class LidarSegmenter:
    """Lidar sweep(s) -> BEV: ground surface, curbs, polar road march, intensity markings."""

    @dataclass
    class Config:
        """Options.

        bev : the front end's options (:class:`~bevclassic.lidar.bev.LidarBEVConfig`).
        size_m, resolution : the output canvas (forward-up, ego-centred square).
        max_history : earlier sweeps of ``sensors.lidar_history`` to accumulate (0 = none).
        """

        bev: LidarBEVConfig = field(default_factory=LidarBEVConfig)
        size_m: float = 100.0
        resolution: float = 0.5
        max_history: int = 8

    def __init__(self, config: "LidarSegmenter.Config"):
        self.config = config
        self.frame = EgoFrame.square(config.size_m, config.resolution)
        # inputs -> the sweeps :meth:`read` placed in its cloud (ICP leaves out a sweep it cannot place)
        self._placed: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        from ..raster import check_raster_size

        # per-cell statistics, masks and the float layers of the BEV at once
        check_raster_size(self.frame.shape, 16, 4.0, what=f"lidar BEV of {config.size_m:g} m at "
                          f"{config.resolution:g} m/px", key="segmenter.options.size_m")
        # the front end's own grids, allocated per sweep (n_azimuth=1e7, range_step_m=1e-4, ground
        # cell_m=0.001 and plane_iterations=1e9 asked numpy for 6-168 GiB: a MemoryError traceback in
        # `bev`, and whatever fits allocated)
        march, ground = config.bev.march, config.bev.ground
        n_range = int(math.ceil(march.max_range_m / march.range_step_m)) if march.range_step_m > 0 else 0
        check_raster_size((march.n_azimuth, n_range), 8, 8.0, key="segmenter.options.bev.march",
                          what=f"lidar polar march of {march.n_azimuth} azimuths x {n_range} range bins "
                               f"(max_range_m / range_step_m)")
        n_cells = int(math.ceil(2 * ground.extent_m / ground.cell_m)) if ground.cell_m > 0 else 0
        check_raster_size((n_cells, n_cells), 8, 8.0, key="segmenter.options.bev.ground",
                          what=f"lidar ground surface of {2 * ground.extent_m:g} m at {ground.cell_m:g} m cells")
        check_raster_size((ground.plane_iterations, 3), 4, 8.0, key="segmenter.options.bev.ground.plane_iterations",
                          what=f"ground-plane RANSAC of {ground.plane_iterations} iterations")

    def __getstate__(self):  # a weak mapping does not pickle (a stage sent to a worker process)
        return {k: v for k, v in self.__dict__.items() if k != "_placed"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._placed = weakref.WeakKeyDictionary()

    def frames_fused(self, inputs: SensorInput) -> int:
        """Sweeps in the cloud :meth:`read` accumulated for this sample (the localizer reports them as the
        frames the BEV fused): its own and those of up to ``max_history`` of its ``sensors.lidar_history``
        that have a ``rel_pose`` or that ICP placed (a sweep it cannot place is left out of the cloud). Before
        :meth:`read` of these inputs, the sweeps it would read."""
        placed = self._placed.get(inputs)
        if placed is not None:
            return placed
        hist = (inputs.sensors or {}).get("lidar_history") or []
        return 1 + min(len(hist) if isinstance(hist, list) else 0, self.config.max_history)

    def read(self, inputs: SensorInput) -> PointCloud:
        """The sample's sweep, with up to ``max_history`` earlier ones accumulated into its ego frame."""
        from ..lidar.accumulate import accumulate

        sweeps = load_sweeps(inputs.sensors, inputs.root, max_history=self.config.max_history)
        cloud = accumulate(sweeps) if len(sweeps) > 1 else sweeps[0][0]
        self._placed[inputs] = len(cloud.sweep_poses) if len(sweeps) > 1 else 1
        return cloud

    def build(self, inputs: SensorInput, *, cloud: PointCloud | None = None) -> LidarBEV:
        """The full front-end output (raster, per-cell statistics, ground, barriers), from
        ``cloud`` when the caller already read it (:meth:`read`)."""
        cloud = self.read(inputs) if cloud is None else cloud
        return lidar_bev(cloud, frame=self.frame, config=self.config.bev)

    def segment(self, inputs: SensorInput) -> BEVRaster:
        return self.build(inputs).raster
