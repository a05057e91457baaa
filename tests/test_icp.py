"""ICP placement of lidar sweeps that come without a relative pose (no odometry)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import Pose2D
from bevclassic.lidar.io import PointCloud

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def drive():
    """A simulated sweep now and two earlier ones 4 m apart along the road behind it."""
    from bevclassic.lidar.simulate import simulate_sweep
    from bevclassic.synth import make_town
    from bevclassic.synth.poses import sample_drive_pose, trajectory_back

    town = make_town(3, size_m=400.0)
    rng = np.random.default_rng(5)
    pose = sample_drive_pose(town, rng)
    earlier = trajectory_back(town, pose, 2, 4.0, rng)[::-1]  # newest first
    clouds = [simulate_sweep(town, p, rng=rng) for p in [pose] + earlier]
    return clouds, [pose.inverse() @ e for e in earlier]


def test_icp_places_sweeps_without_odometry(drive):
    from bevclassic.lidar.icp import place_sweeps

    clouds, truth = drive
    placed, regs = place_sweeps([(clouds[0], None)] + [(c, None) for c in clouds[1:]])
    assert len(placed) == 3 and regs[0] is None
    for (_, pose), t, r in zip(placed[1:], truth, regs[1:]):
        assert r.ok and r.fitness > 0.3
        assert pose.distance(t) < 0.15 and math.degrees(abs(pose.yaw_error(t))) < 0.3
        assert math.hypot(t.x, t.y) > 3.5  # a real step, not the starting guess


def test_a_sweep_icp_cannot_place_is_left_out(drive):
    from bevclassic.lidar.icp import place_sweeps

    clouds, _ = drive
    rng = np.random.default_rng(0)
    junk = PointCloud(rng.uniform(-50, 50, (2000, 3)))  # no surface anywhere
    placed, regs = place_sweeps([(clouds[0], None), (junk, None), (clouds[1], None)])
    assert not regs[1].ok and "overlap" in regs[1].reason
    assert [c for c, _ in placed] == [clouds[0], clouds[1]] and regs[2].ok


def test_lidar_history_without_rel_pose_is_accumulated_by_icp(tmp_path, drive):
    """Before: InputError 'missing required key sensors.lidar_history[0].rel_pose'."""
    from bevclassic.lidar.accumulate import accumulate
    from bevclassic.lidar.simulate import write_sensor_files
    from bevclassic.segmentation.lidar import load_sweeps  # what LidarSegmenter.build accumulates

    clouds, truth = drive
    # history is stored oldest first
    sensors = write_sensor_files(tmp_path, "s0", clouds[0], history=list(zip(clouds[1:], truth))[::-1])
    for rec in sensors["lidar_history"]:
        del rec["rel_pose"]
    sweeps = load_sweeps(sensors, tmp_path)
    assert [rel is None for _, rel in sweeps] == [False, True, True]
    merged = accumulate(sweeps)
    assert len(merged.sweep_poses) == 3
    for m, t in zip(merged.sweep_poses[1:], truth):
        assert Pose2D.from_matrix(m).distance(t) < 0.15
