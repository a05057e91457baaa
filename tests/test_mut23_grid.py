"""Kill tests for the grid and geometry mutants of the mut23 audit: each asserts a value known by hand
(a cell two rows off is no top-3x3 hit, a mirrored mounting is no rigid transform, a rectangular canvas
keeps its centre), which the mutant the audit names changes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import (EgoFrame, MapFrame, Pose2D, angle_diff, intrinsics_problem,
                                 rigid_transform_problem, wrap_angle)
from bevclassic.grid import GridSpecError, SearchGrid, grid_spec


# --- grid ---------------------------------------------------------------------------------------------
def test_top_3x3_is_one_row_and_one_column_at_most():
    """GRD13: the 3 x 3 block is Chebyshev distance 1, so two rows (or two columns) off is out, and a
    diagonal neighbour is in."""
    within = SearchGrid.cells_within
    assert within((1, 1), (0, 0)) and within((4, 5), (5, 4)) and within((3, 3), (3, 3))
    assert not within((0, 0), (2, 0)) and not within((5, 7), (5, 5))
    assert within((0, 0), (2, 2), 2) and not within((0, 0), (3, 0), 2)


def test_a_prediction_two_rows_off_the_truth_s_cell_scores_no_top_3x3_hit():
    """GRD13 through the scorer: top-3x3 is the paper's headline number."""
    from bevclassic.metrics import aggregate, score_sample
    from bevclassic.predictions import Prediction

    class _S:
        id, night, rain, pose = "a", False, False, Pose2D(125.0, 375.0, 0.0)  # cell (2, 2) of 50 m cells
        window = (0.0, 0.0, 500.0, 500.0)

    grid = SearchGrid((0.0, 0.0, 500.0, 500.0), 10)
    assert grid.cell_of(_S.pose.xy) == (2, 2)
    scores = [score_sample(_S(), grid, Prediction("a", cell, None, ok=False))
              for cell in ((4, 2), (2, 0), (3, 3), (1, 2))]
    assert [s.top3 for s in scores] == [False, False, True, True]
    assert aggregate(scores)["top3x3"] == 0.5


def test_non_square_cells_bound_and_centre_every_cell():
    """GRD07: 6 rows x 10 columns of a 1000 m x 300 m window are 100 m wide and 50 m high; the existing
    loop only ran on square cells."""
    g = SearchGrid((0.0, 0.0, 1000.0, 300.0), (6, 10))
    assert g.cell_size == (100.0, 50.0)
    assert g.cell_bounds(0, 0) == (0.0, 250.0, 100.0, 300.0)
    assert g.cell_bounds(1, 3) == (300.0, 200.0, 400.0, 250.0)
    assert g.cell_bounds(5, 9) == (900.0, 0.0, 1000.0, 50.0)
    assert g.block_bounds(1, 1) == (0.0, 150.0, 300.0, 300.0)
    for r, c in g.all_cells():
        assert g.cell_of(g.cell_center(r, c)) == (r, c)


def test_a_point_north_of_the_window_has_no_cell():
    """GRD05: only a point east of the window was tried."""
    g = SearchGrid((0.0, 0.0, 500.0, 500.0), 10)
    for xy in ((10.0, 600.0), (10.0, -1.0), (-1.0, 10.0), (501.0, 10.0)):
        with pytest.raises(ValueError, match="outside"):
            g.cell_of(xy)
    assert g.cell_of((10.0, 500.0)) == (0, 0) and g.cell_of((500.0, 0.0)) == (9, 9)


def test_cells_of_a_fixed_size_absorb_float_noise():
    """GRD14: 6.9 / 0.3 is 23.000000000000004 in floats (and 0.7 / 0.1 is 6.999999999999999); those are 23
    and 7 cells, not windows to refuse."""
    assert 6.9 / 0.3 > 23 and 0.7 / 0.1 < 7
    assert SearchGrid.of_cell_size((0.0, 0.0, 6.9, 6.9), 0.3).shape == (23, 23)
    assert SearchGrid.of_cell_size((0.0, 0.0, 0.7, 0.3), 0.1).shape == (3, 7)
    with pytest.raises(GridSpecError) as e:
        SearchGrid.of_cell_size((0.0, 0.0, 1.15, 1.1), 0.1)
    assert e.value.field == "window"


@pytest.mark.parametrize("bad", [0, 0.0, -1.0, float("inf"), True, "5"])
def test_a_cell_edge_that_is_not_a_positive_number_is_refused_naming_cell_m(bad):
    """GRD18: cell_m 0 gave a ZeroDivisionError."""
    with pytest.raises(GridSpecError) as e:
        grid_spec(cell_m=bad)
    assert e.value.field == "cell_m"


def test_a_square_pair_is_stored_as_one_number():
    """GRD19: the docstring promises one number for a square grid (dataset.json writes it so)."""
    assert grid_spec(grid_cells=(10, 10)) == (10, None)
    assert grid_spec(grid_cells=[4, 4]) == (4, None)
    assert grid_spec(grid_cells=(6, 10)) == ((6, 10), None)
    assert grid_spec(cell_m=25) == (None, 25.0)


# --- geometry: sensor matrices --------------------------------------------------------------------------
def test_a_mirrored_mounting_is_no_rigid_transform():
    """GEO12: a left-handed frame (one axis negated) has an orthonormal 3x3 block of determinant -1."""
    for diag in ((1.0, -1.0, 1.0, 1.0), (-1.0, 1.0, 1.0, 1.0), (1.0, 1.0, -1.0, 1.0)):
        assert "not a rotation" in rigid_transform_problem(np.diag(diag))
    turned = np.eye(4)
    turned[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    turned[:3, 3] = (1.5, 0.0, 1.8)
    assert rigid_transform_problem(turned) is None


def test_a_mirrored_camera_mounting_in_samples_jsonl_names_file_line_and_key():
    """GEO12 where a user meets it: the dataset reader's camera record check."""
    from bevclassic.dataset.model import check_camera_records
    from bevclassic.errors import DatasetError

    good = {"name": "front", "image": "cam/front.png", "K": [[1000, 0, 640], [0, 1000, 360], [0, 0, 1]],
            "T_ego_cam": np.eye(4).tolist()}
    assert check_camera_records([good], file="samples.jsonl", line=3) == [good]
    mirrored = dict(good, T_ego_cam=np.diag([1.0, -1.0, 1.0, 1.0]).tolist())
    with pytest.raises(DatasetError) as e:
        check_camera_records([good, mirrored], file="samples.jsonl", line=3)
    assert e.value.key == "sensors.cameras[1].T_ego_cam" and e.value.line == 3
    assert "samples.jsonl" in str(e.value) and "not a rotation" in str(e.value)


def test_a_scaled_homogeneous_row_is_no_rigid_transform():
    """GEO11: [0, 0, 0, 2] in the last row scales every point."""
    assert rigid_transform_problem(np.diag([1.0, 1.0, 1.0, 2.0])) is not None
    assert rigid_transform_problem(np.eye(4)) is None


def test_intrinsics_need_positive_focal_lengths_and_no_lower_shear():
    """GEO14 (fy <= 0: the image y flipped) and GEO15 (K[1][0] != 0)."""
    assert intrinsics_problem([[1000, 0, 500], [0, 1000, 400], [0, 0, 1]]) is None
    assert "focal lengths" in intrinsics_problem([[1000, 0, 500], [0, -1000, 400], [0, 0, 1]])
    assert "focal lengths" in intrinsics_problem([[-1000, 0, 500], [0, 1000, 400], [0, 0, 1]])
    assert intrinsics_problem([[1000, 0, 500], [5, 1000, 400], [0, 0, 1]]) is not None


# --- geometry: angles and poses ---------------------------------------------------------------------------
def test_yaw_error_wraps_across_plus_minus_pi():
    """GEO10: 0.02 rad, not 2 pi - 0.02."""
    a, b = Pose2D(0.0, 0.0, math.pi - 0.01), Pose2D(0.0, 0.0, -math.pi + 0.01)
    assert a.yaw_error(b) == pytest.approx(0.02) and b.yaw_error(a) == pytest.approx(0.02)


def test_composed_yaw_is_wrapped():
    """GEO09: 3 + 3 rad is 6 - 2 pi."""
    assert (Pose2D(0.0, 0.0, 3.0) @ Pose2D(0.0, 0.0, 3.0)).yaw == pytest.approx(6.0 - 2 * math.pi)


def test_array_angles_wrap_like_scalars():
    """GEO01, GEO04: the array paths of wrap_angle and angle_diff."""
    np.testing.assert_allclose(wrap_angle(np.array([3 * np.pi, 0.5, -4.0])), [-np.pi, 0.5, 2 * np.pi - 4.0])
    np.testing.assert_allclose(angle_diff(np.array([0.1]), np.array([2 * np.pi - 0.1])), [0.2])


def test_a_boolean_pose_field_is_refused_naming_its_key():
    """GEO07: JSON true is no number of metres."""
    from bevclassic.errors import InputError

    with pytest.raises(InputError) as e:
        Pose2D.from_dict({"x": True, "y": 0, "yaw": 0})
    assert e.value.key == "pose.x"


# --- geometry: frames -----------------------------------------------------------------------------------
def test_a_rectangular_ego_canvas_keeps_its_centre_and_round_trips():
    """GEO26, GEO27: every ego canvas tested was square. 200 rows (forward) x 100 columns (lateral) at
    0.5 m: the ego origin is at column 50, row 100; x forward is up, y left is to the left."""
    f = EgoFrame((200, 100), 0.5)
    np.testing.assert_allclose(f.to_pixel([0.0, 0.0]), [50.0, 100.0])
    np.testing.assert_allclose(f.to_pixel([10.0, 5.0]), [40.0, 80.0])
    pts = np.array([[0.0, 0.0], [10.0, 5.0], [-20.0, 12.5], [3.0, -7.0]])
    M = f.pixel_from_ego()
    for xy in pts:
        np.testing.assert_allclose(M @ [*xy, 1.0], [*f.to_pixel(xy), 1.0])
    np.testing.assert_allclose(f.to_ego(f.to_pixel(pts)), pts)
    np.testing.assert_allclose(f.to_ego([50.0, 100.0]), [0.0, 0.0])


def test_map_frame_contains_checks_the_north_edge():
    """GEO24: bounds past the map's north edge are not inside it, and cropping them is refused."""
    m = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    assert m.contains((0.0, 0.0, 50.0, 100.0))
    for b in ((0.0, 0.0, 50.0, 150.0), (0.0, -10.0, 50.0, 50.0), (-1.0, 0.0, 50.0, 50.0), (0.0, 0.0, 101.0, 50.0)):
        assert not m.contains(b)
    with pytest.raises(ValueError, match="not inside"):
        m.crop_slices((0.0, 0.0, 50.0, 150.0))


def test_an_extent_slightly_off_whole_pixels_is_refused():
    """GEO16: 10.01 m is 20.02 pixels of 0.5 m (the test tried 10.25 only)."""
    with pytest.raises(ValueError, match="whole number"):
        MapFrame((0.0, 0.0, 10.01, 10.0), 0.5)
    assert MapFrame((0.0, 0.0, 10.0, 10.0), 0.5).shape == (20, 20)


def test_the_inverse_of_a_pose_facing_west_keeps_its_yaw_in_range():
    """GEO08 (the audit's "differs only at yaw = -pi exactly"): yaws lie in [-pi, pi), and -(-pi) is pi."""
    assert Pose2D(0.0, 0.0, -math.pi).inverse().yaw == -math.pi
    assert Pose2D(3.0, 4.0, 0.5).inverse().yaw == pytest.approx(-0.5)
