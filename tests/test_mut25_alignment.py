"""Kill tests for the mut25 audit of alignment/_render.py and alignment/ecc.py: the renderings' grey levels,
shading and masks by hand, the ECC channels, and ECC's refinement and its refusals on the junction."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.alignment._render import CLASS_GREY, detection_mask, ecc_channels, render
from bevclassic.geometry import Pose2D


def test_class_greys_are_painted_from_half_probability_and_extra_classes_are_spread():
    layers = np.zeros((3, 1, 4), np.float32)
    layers[0, 0, 0:2] = [0.5, 0.49]  # drivable_area
    layers[1, 0, 2] = 1.0            # an unknown class "a"
    layers[2, 0, 3] = 1.0            # and "b"
    img = render(layers, ("drivable_area", "a", "b"), None, mode="classes")
    # drivable at 0.5 is present, at 0.49 background (20); the two extras at 40 + 200 k / 3
    assert img[0].tolist() == [CLASS_GREY["drivable_area"], 20, int(40 + 200 / 3), int(40 + 400 / 3)]


def test_unknown_pixels_render_neutral_grey():
    layers = np.ones((1, 2, 2), np.float32)
    img = render(layers, ("walkway",), np.array([[True, False], [True, True]]), mode="classes")
    assert img.tolist() == [[170, 128], [170, 170]]


def test_the_distance_shading_is_a_cosine_band_of_the_distance_to_a_boundary():
    layers = np.zeros((1, 1, 40), np.float32)
    layers[0, 0, 20:] = 1.0  # one boundary between columns 19 and 20
    img = render(layers, ("drivable_area",), None, mode="distance", blur_px=0.0, band_px=8.0).astype(float)
    import cv2

    dist = cv2.distanceTransform((~(cv2.Canny(np.where(layers[0] > 0, 120, 20).astype(np.uint8), 10, 30) > 0))
                                 .astype(np.uint8), cv2.DIST_L2, 5)
    shade = 0.5 + 0.5 * np.cos(2 * np.pi * dist / 8.0)
    base = np.where(layers[0] > 0, 120.0, 20.0)
    np.testing.assert_allclose(img, np.floor(base * (0.55 + 0.45 * shade)), atol=1.0)
    half = (dist[0] == 4) & (layers[0, 0] > 0)  # half a band from the boundary: the darkest road
    assert half.any() and np.all(np.abs(img[0, half] - 120.0 * 0.55) <= 1.0)


def test_the_edges_rendering_is_blurred():
    layers = np.zeros((1, 20, 20), np.float32)
    layers[0, :, 10:] = 1.0
    img = render(layers, ("drivable_area",), None, mode="edges", blur_px=1.5)
    assert 0 < img[10, 7] < 255 and img[10, 2] == 0  # a ramp beside the edge, nothing far from it


def test_the_detection_mask_is_eroded_by_a_disc_and_the_canvas_border_counts_as_unknown():
    valid = np.ones((9, 9), bool)
    m = detection_mask(valid, 2)
    assert m[2:7, 2:7].all() and not m[:2].any() and not m[:, :2].any()
    assert m[4, 4] == 255 and m[2, 2] == 255 and m[1, 4] == 0


def test_ecc_channels_by_hand():
    classes = ("drivable_area", "walkway", "carpark_area", "ped_crossing", "stop_line", "divider")
    layers = np.zeros((6, 1, 4), np.float32)
    layers[0, 0, 0] = 1.0
    layers[2, 0, 1] = 1.0
    layers[5, 0, 2] = 1.0
    layers[4, 0, 3] = 1.0
    ch = ecc_channels(layers, classes)
    assert ch[0].tolist() == [[1, 0, 0], [0, 0.5, 0], [0, 0, 1], [0, 0, 1]]


# --- ECC on the junction ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    from conftest import junction_window

    from bevclassic.raster import render_query

    pose, window, _ = junction_window()
    return pose, window, render_query(window, pose)


def _ecc(**kw):
    from bevclassic.alignment.ecc import EccAligner

    return EccAligner(EccAligner.Config(**kw))


def test_ecc_refines_a_seed_a_metre_off_and_records_it(scene):
    from bevclassic.stages import Alignment

    pose, window, query = scene
    seed = Pose2D(pose.x + 0.8, pose.y - 0.6, pose.yaw + math.radians(1.0))
    got, note = _ecc().refine(query, window, seed)
    assert note == "refined" and got.distance(pose) < 0.3
    a = _ecc().refine_alignment(query, window, Alignment(seed, True, confidence=0.7))
    assert a.debug["seed_pose"] == seed and a.confidence == 0.7


def test_ecc_is_refused_a_step_past_its_bounds(scene):
    pose, window, query = scene
    seed = Pose2D(pose.x + 1.2, pose.y - 0.9, pose.yaw)  # 1.5 m off
    got, note = _ecc(max_shift_m=1.0).refine(query, window, seed)
    assert got == seed and note.startswith("ECC moved")
    turned = Pose2D(pose.x, pose.y, pose.yaw + math.radians(1.5))
    got, note = _ecc(max_rotation_deg=1.0).refine(query, window, turned)
    assert got == turned and note.startswith("ECC turned")


def test_an_even_gauss_filter_or_a_zero_epsilon_is_refused():
    with pytest.raises(ValueError, match="odd number"):
        _ecc(gauss_filter=4)
    with pytest.raises(ValueError, match="epsilon"):
        _ecc(epsilon=0.0)


# --- the correlation aligner's refinement (mut24's never-run COR mutants) ----------------------------------
@pytest.mark.parametrize("dx, dy, dyaw, seed_yaw", [(0.37, -0.23, 0.7, 4.0), (-0.61, 0.44, -1.6, 4.0),
                                                    (1.3, 2.1, 3.3, 4.0), (0.37, -0.23, 0.7, 12.0)])
def test_the_correlation_aligner_recovers_a_sub_pixel_sub_degree_truth(scene, dx, dy, dyaw, seed_yaw):
    from bevclassic import registry
    from bevclassic.raster import render_query
    from bevclassic.retrieval import _common as C
    from bevclassic.stages import Candidate

    pose, window, _ = scene
    from conftest import junction_window

    grid = junction_window()[2]
    truth = Pose2D(pose.x + dx, pose.y + dy, pose.yaw + math.radians(dyaw))
    # the coarse seed 3.6 m and seed_yaw degrees off
    seed = Pose2D(truth.x + 3.0, truth.y - 2.0, truth.yaw + math.radians(seed_yaw))
    cand = Candidate(C.cell_of_point(grid, (truth.x, truth.y)), 0.5, seed, ((seed.yaw, 0.5),))
    a = registry.create("aligner", "correlation").align(render_query(window, truth), window, grid, cand)
    assert a.ok and a.pose.distance(truth) < 0.1
    assert abs(math.degrees(math.remainder(a.pose.yaw - truth.yaw, 2 * math.pi))) < 0.15


def test_an_ecc_step_that_lowers_the_ncc_by_more_than_max_ncc_loss_is_refused(scene, monkeypatch):
    from bevclassic.alignment import ecc

    pose, window, query = scene
    seed = Pose2D(pose.x + 0.8, pose.y - 0.6, pose.yaw)
    # the placement NCC 0.9 at the seed and 0.5 anywhere else: the step costs 0.4
    monkeypatch.setattr(ecc, "ncc_at", lambda q, layers, frame, p, classes: 0.9 if p == seed else 0.5)
    got, note = _ecc().refine(query, window, seed)
    assert got == seed and note == "ECC lowered the NCC from 0.9000 to 0.5000"
    got, note = _ecc(max_ncc_loss=0.4).refine(query, window, seed)
    assert got != seed and note == "refined"

