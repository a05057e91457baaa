"""Real maps against real sensor data (skipped when ../shared/data is absent).

Thresholds are the values measured by eval/bench_realmaps.py (see
eval/results/realmaps.md) minus a margin, so a regression in a reader, the
projection or the rasterizer fails here."""
from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import real_data

from bevclassic.builders import build_av2
from bevclassic.dataset import validate_dataset
from bevclassic.geometry import Pose2D
from bevclassic.raster import CLASSES
from bevclassic.vector import map_frame_for, rasterize, read_vector_map
from bevclassic.vector.checks import av2_ground_points, fraction_on_class, nuscenes_ground_points

pytestmark = pytest.mark.realdata

AV2_MAP = "map/log_map_archive_7fab2350-7eaf-3b7e-a39d-6937a4c1bede____PIT_city_47896.json"
SWEEPS = (315966265259836000, 315966265360032000)


def _moved(xy, T, err: Pose2D):
    pose = Pose2D.from_matrix(T)
    return (pose @ err).transform(pose.inverse().transform(xy))


@pytest.fixture(scope="module")
def av2_map():
    return read_vector_map(real_data("av2-pit-7fab2350", AV2_MAP), "av2")


@pytest.mark.parametrize("ts", SWEEPS)
def test_av2_ground_points_fall_on_the_drivable_area(av2_map, ts):
    log = real_data("av2-pit-7fab2350")
    xy, T, how = av2_ground_points(log, ts)
    assert len(xy) > 10_000
    at_gt = fraction_on_class(xy, av2_map)
    assert at_gt > 0.57                                            # measured 0.615-0.619
    assert at_gt > fraction_on_class(_moved(xy, T, Pose2D(0, 0, math.pi / 2)), av2_map) + 0.12  # 0.445
    assert at_gt > fraction_on_class(_moved(xy, T, Pose2D(0, -3, 0)), av2_map) + 0.01          # 0.589


def test_av2_ground_surface_agrees_with_the_ground_labels():
    log = real_data("av2-pit-7fab2350")
    a, _, how_a = av2_ground_points(log, SWEEPS[0], use_labels=True)
    b, _, how_b = av2_ground_points(log, SWEEPS[0], use_labels=False)
    assert (how_a, how_b) == ("is_ground", "ground-height surface")
    assert abs(len(a) - len(b)) < 0.02 * len(a)


def test_nuscenes_keyframe_ground_points_fall_on_the_drivable_area():
    vm = read_vector_map(real_data("nuscenes-onenorth-0061", "maps", "onenorth_drivable_area.json"))
    assert vm.classes_present() == ("drivable_area",)
    xy, E = nuscenes_ground_points(real_data("nuscenes-onenorth-0061", "sample"))
    assert len(xy) > 8000
    at_gt = fraction_on_class(xy, vm)
    assert at_gt > 0.88                                            # measured 0.923
    assert at_gt > fraction_on_class(_moved(xy, E, Pose2D(0, 3, 0)), vm) + 0.15                # 0.650
    assert at_gt > fraction_on_class(_moved(xy, E, Pose2D(0, 0, math.pi / 2)), vm) + 0.15      # 0.688


def test_lanelet2_every_class_comes_out_non_empty():
    vm = read_vector_map(real_data("lanelet2-karlsruhe", "mapping_example.osm"))
    counts = vm.count()
    # the numbers of the data README: road+highway lanelets, stop lines, parking multipolygons
    assert counts["drivable_area"] == 337 + 8 and counts["stop_line"] == 28 and counts["carpark_area"] == 19
    r = rasterize(vm, map_frame_for(vm.bounds, 0.5))
    px = dict(zip(r.classes, r.layers.reshape(len(CLASSES), -1).sum(1)))
    assert all(px[c] > 0 for c in CLASSES), px
    assert 3300 < vm.bounds[2] - vm.bounds[0] < 3450 and 1000 < vm.bounds[3] - vm.bounds[1] < 1100


def test_av2_builder_on_the_real_log(tmp_path):
    s = build_av2(real_data("av2-pit-7fab2350"), tmp_path / "ds", lidar="derived")
    ds, errors, _ = validate_dataset(tmp_path / "ds")
    assert errors == [] and s.samples == 2
    first = ds.samples[0]
    assert first.pose.x == pytest.approx(5223.81, abs=0.01) and first.pose.y == pytest.approx(2385.37, abs=0.01)
    assert math.degrees(first.pose.yaw) == pytest.approx(-32.45, abs=0.01)
    assert np.load(ds.path(first.sensors["lidar"]))["xyz"].shape[1] == 3
