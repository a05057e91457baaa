"""Kill tests for the diagnosis mutants of the mut23 audit: the labels of a loss off the junction fixture (a
result declined before the fine stage, a wrong heading at the right place, a basin 6 m off, reversed seeds,
a window whose x and y ranges differ), each against a verdict worked out by hand."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from test_diagnosis import _aligned, _fake, _result

from bevclassic.diagnosis import fine_loss, pose_errors, searched, seeds_hold, window_search_verdict
from bevclassic.geometry import Pose2D
from bevclassic.grid import SearchGrid


def _seed_cfg(**kw):
    """The correlation aligner's Config with these seed options (what diagnosis reads)."""
    from bevclassic.alignment.correlation import CorrelationAligner

    return CorrelationAligner.Config(**kw)


CFG = _seed_cfg(seed_span_deg=9.0, seed_flip=False, ignore_seeds=False)
TRUTH = Pose2D(0.0, 0.0, 0.0)
WRONG = Pose2D(30.0, 0.0, 0.0)
NEAR0 = [(0.0, (2.0, 1.0), 0.9, False), (0.0, (30.0, 0.0), 0.95, True)]
NEAR_LAST = [(0.5, (0.3, 0.1), 0.81, False), (0.0, (30.0, 0.0), 0.83, True)]


def _scores(*cells):
    s = np.zeros((10, 10))
    for k, c in enumerate(cells):
        s[c] = 1.0 - 0.1 * k
    return s


def test_a_result_with_no_candidate_aligned_is_declined_before_the_fine_stage():
    """DIA16: it was reported as a fine-stage loss of the block it never aligned."""
    grid = SearchGrid((0.0, 0.0, 500.0, 500.0), 10)
    r = _result([], None, ok=False, pose=None, cell_scores=_scores((2, 2)), best_cell=(2, 2))
    v = window_search_verdict(r, Pose2D(125.0, 375.0, 0.0), grid)
    assert v["stage"] == "declined" and "before the fine stage" in v["message"] and "loss" not in v
    assert v["in_block"] and v["error_m"] is None


def test_the_chosen_block_is_the_searched_one_when_two_hold_the_truth():
    """DIA06: with top_k > 1 the chosen alignment's level states are the ones to read."""
    right, off = Pose2D(125.0, 375.0, 0.0), Pose2D(140.0, 375.0, 0.0)
    r = _result([_aligned(0, (2, 2), off), _aligned(1, (2, 3), right)], 1, ok=True, pose=right,
                cell_scores=_scores((2, 2), (2, 3)), best_cell=(2, 2))
    assert searched(r, (2, 2)) is r.aligned[1]
    r0 = _result([_aligned(0, (2, 2), off), _aligned(1, (2, 3), right)], None, ok=False, pose=None,
                 cell_scores=_scores((2, 2), (2, 3)), best_cell=(2, 2))
    assert searched(r0, (2, 2)) is r0.aligned[0]  # none chosen: the best-ranked holding it


def test_a_basin_needs_the_right_heading_as_well_as_the_right_place():
    """DIA08: a level-0 state 0.5 m from the truth but turned 90 deg is not the truth's basin; DIA09: a last-level
    state 0.3 m off but 10 deg turned is not found."""
    assert fine_loss(_fake([(90.0, (0.5, 0.0), 0.9, False)], NEAR_LAST, r0_pose=WRONG), TRUTH, CFG) == "level0"
    assert fine_loss(_fake(NEAR0, [(10.0, (0.3, 0.1), 0.8, False)], r0_pose=WRONG), TRUTH, CFG) == "pruned"
    assert fine_loss(_fake(NEAR0, [(2.0, (0.3, 0.1), 0.8, False)], r0_pose=WRONG), TRUTH, CFG) == "final_pick"


def test_a_level_0_state_6_m_off_is_not_the_truth_s_basin():
    """DIA10: the basin is 4 m (the existing test's 'far' state is 12 m off)."""
    assert fine_loss(_fake([(0.0, (6.0, 0.0), 0.9, False)], NEAR_LAST, r0_pose=WRONG), TRUTH, CFG) == "level0"
    assert fine_loss(_fake([(0.0, (3.5, 0.0), 0.9, False)], NEAR_LAST, r0_pose=WRONG), TRUTH, CFG) == "final_pick"


def test_seed_flip_adds_the_reverse_heading_and_no_seed_sweeps_every_heading():
    """DIA03 (seed_flip adds pi, not pi / 2) and DIA05 (a candidate without seeds holds any heading)."""
    cand = SimpleNamespace(pose=Pose2D(0.0, 0.0, 0.0), headings=())
    back = Pose2D(0.0, 0.0, math.pi)
    assert seeds_hold(cand, back, _seed_cfg(seed_span_deg=9.0, seed_flip=True, ignore_seeds=False))
    assert not seeds_hold(cand, back, CFG)
    assert not seeds_hold(cand, Pose2D(0.0, 0.0, math.pi / 2),
                          _seed_cfg(seed_span_deg=9.0, seed_flip=True, ignore_seeds=False))
    assert seeds_hold(SimpleNamespace(pose=None, headings=()), back, CFG)


def test_a_heading_is_turned_round_beyond_150_degrees():
    """DIA01: the existing case is 180 deg only."""
    assert pose_errors(Pose2D(0.0, 0.0, math.radians(160.0)), TRUTH)["flipped"]
    assert not pose_errors(Pose2D(0.0, 0.0, math.radians(140.0)), TRUTH)["flipped"]


def test_a_window_whose_x_and_y_ranges_differ_finds_the_truth_in_it():
    """DIA19 (killed at HEAD only by an eval test): (x, y) swapped puts the truth outside the window."""
    grid = SearchGrid((0.0, 1000.0, 500.0, 1500.0), 10)
    truth, right = Pose2D(250.0, 1250.0, 0.0), Pose2D(250.5, 1250.0, 0.0)
    cell = grid.cell_of(truth.xy)
    r = _result([_aligned(0, cell, right)], 0, ok=True, pose=right, cell_scores=_scores(cell), best_cell=cell)
    v = window_search_verdict(r, truth, grid)
    assert v["stage"] == "found" and v["true_cell"] == [5, 5] and v["true_cell_rank"] == 1
