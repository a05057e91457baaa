"""Synthetic towns, poses, perception corruption and dataset writing.

* :mod:`.town`: :func:`make_town` -> :class:`Town` (road network rasterized in the six
  classes, plus ground height, obstacle height and paint for sensor simulators);
* :mod:`.poses`: :func:`sample_drive_pose`, :func:`trajectory_back`, odometry drift;
* :mod:`.corrupt`: :func:`corrupt` with the levels ``clean``, ``noisy``, ``hard``;
* :mod:`.search_window`: the paper's evaluation protocol, :func:`perturbed_window` (where the
  search window lies around the truth) and :func:`sample_rng` (a random stream per sample),
  also used by the real-data builders;
* :mod:`.dataset`: :func:`write_dataset` (format v1).
"""
from .corrupt import LEVELS, CorruptionLevel, corrupt, for_context
from .dataset import SynthSummary, write_dataset
from .poses import OdometryNoise, odometry_rel_poses, sample_drive_pose, trajectory_back
from .town import STYLES, Road, Town, make_town

__all__ = ["Town", "Road", "make_town", "STYLES", "sample_drive_pose", "trajectory_back",
           "OdometryNoise", "odometry_rel_poses", "CorruptionLevel", "LEVELS", "corrupt", "for_context",
           "write_dataset", "SynthSummary"]
