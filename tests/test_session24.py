"""Session 24: the reference pipeline of eval/reference_pipeline.py finds a clean query where the truth is."""
from __future__ import annotations

import math

import pytest

from bevclassic.dataset import Dataset
from bevclassic.geometry import Pose2D
from bevclassic.synth import write_dataset

from _eval_modules import load_eval


@pytest.fixture(scope="module")
def clean_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref") / "clean"
    write_dataset(d, seed=3, samples=2, level="clean")
    return Dataset(d)


def test_reference_places_a_clean_query_at_its_truth(clean_set):
    ref = load_eval("reference_pipeline")
    s = clean_set.samples[0]
    window, grid = clean_set.load_window(s)
    pose, cell, score = ref.localize_reference(clean_set.load_query(s), window, grid)
    assert pose.distance(s.pose) < 1.0
    assert math.degrees(abs(pose.yaw_error(s.pose))) < 2.0
    assert cell == grid.cell_of((s.pose.x, s.pose.y))
    assert 0.5 < score <= 1.0


@pytest.mark.parametrize("dx, dy, dyaw_deg", [(3.0, -2.0, 4.0), (-5.0, 4.0, -7.0)])
def test_reference_refines_back_to_the_truth_from_a_shifted_turned_pose(clean_set, dx, dy, dyaw_deg):
    # x, y and the heading's sign each move the start a different way: a swapped axis or a flipped y
    # would refine away from the truth
    ref = load_eval("reference_pipeline")
    s = clean_set.samples[1]
    window, _ = clean_set.load_window(s)
    start = Pose2D(s.pose.x + dx, s.pose.y + dy, s.pose.yaw + math.radians(dyaw_deg))
    pose, score = ref.refine_locally(clean_set.load_query(s), window, start)
    assert pose.distance(s.pose) < 0.15  # 0.05 m here; a parabola of the wrong sign lands 0.2-0.4 m off
    assert math.degrees(abs(pose.yaw_error(s.pose))) < 1.0
    assert score > 0.8
