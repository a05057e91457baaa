"""Where a window search lost the truth (bevclassic.diagnosis), against poses whose answer is known."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from bevclassic.diagnosis import FINE_LOSSES, fine_loss, pose_errors, window_search_verdict
from bevclassic.geometry import Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.localizer import Localizer
from bevclassic.presets import resolve
from bevclassic.raster import render_query
from bevclassic.stages import SensorInput


def _seed_cfg(**kw):
    """The correlation aligner's Config with these seed options (what diagnosis reads)."""
    from bevclassic.alignment.correlation import CorrelationAligner

    return CorrelationAligner.Config(**kw)


@pytest.fixture(scope="module")
def junction():
    from conftest import junction_window

    p, window, grid = junction_window()
    loc = Localizer(resolve("fast")[1])
    query = render_query(window, p)
    result = loc.localize(SensorInput({}, {}, query=query), window, grid)
    assert result.ok and result.pose.distance(p) < 1.0
    return p, window, grid, loc, query, result


def test_pose_errors_split_along_and_across_the_true_heading():
    truth = Pose2D(10.0, 20.0, math.radians(90.0))  # facing north
    e = pose_errors(Pose2D(13.0, 24.0, math.radians(-90.0)), truth)
    assert e["err"] == pytest.approx(5.0)
    assert e["along"] == pytest.approx(4.0) and e["across"] == pytest.approx(-3.0)  # ahead, to the right
    assert e["yaw_err"] == pytest.approx(180.0) and e["flipped"]


def test_a_right_answer_is_found_with_its_error(junction):
    pose, window, grid, loc, query, result = junction
    v = window_search_verdict(result, pose, grid, aligner=loc.aligner, query=query, window=window)
    assert v["stage"] == "found" and v["in_top_cell"] and v["in_block"]
    assert v["error_m"] == pytest.approx(result.pose.distance(pose))
    assert v["true_cell"] == list(grid.cell_of(pose.xy)) and v["true_cell_rank"] == 1
    assert "probe" not in v and v["message"].startswith("found")


def test_a_truth_outside_the_window_is_said_so(junction):
    pose, window, grid, loc, query, result = junction
    away = Pose2D(grid.window[2] + 30.0, pose.y, pose.yaw)
    v = window_search_verdict(result, away, grid)
    assert v["stage"] == "outside" and "outside the search window" in v["message"]


def test_a_truth_in_another_block_is_a_coarse_loss_ranked_by_its_cell(junction):
    """A pretend truth 200 m from the answer (another block): the coarse stage lost it; its rank is the
    number of cells scoring above its own, plus one."""
    pose, window, grid, loc, query, result = junction
    cell = grid.cell_of(result.pose.xy)
    far_cell = (cell[0], cell[1] + 4) if cell[1] + 4 < grid.cols else (cell[0], cell[1] - 4)
    b = grid.cell_bounds(*far_cell)
    truth = Pose2D((b[0] + b[2]) / 2, (b[1] + b[3]) / 2, pose.yaw)
    v = window_search_verdict(result, truth, grid)
    scores = result.retrieval.cell_scores
    assert v["stage"] == "coarse" and not v["in_block"]
    assert v["true_cell"] == list(far_cell)
    assert v["true_cell_rank"] == int(np.sum(scores > scores[far_cell])) + 1 > 1
    assert f"ranked #{v['true_cell_rank']} of {grid.rows * grid.cols}" in v["message"]


def test_a_pretend_truth_along_the_road_is_a_fine_score_loss(junction):
    """The answer is right; a pretend truth 10 m ahead in the same block is lost by the fine stage, and
    the probe finds the answer scoring above it at the last level: a score loss."""
    pose, window, grid, loc, query, result = junction
    ahead = Pose2D(pose.x + 10.0 * math.cos(pose.yaw), pose.y + 10.0 * math.sin(pose.yaw), pose.yaw)
    v = window_search_verdict(result, ahead, grid, aligner=loc.aligner, query=query, window=window)
    assert v["stage"] == "fine" and v["in_block"] and v["loss"] in FINE_LOSSES
    assert v["error_m"] == pytest.approx(result.pose.distance(ahead))
    assert v["probe"]["kind"] == "score"
    assert v["probe"]["truth_score"] < v["probe"]["answer_score"] - 0.02
    assert "score loss" in v["message"]
    # without the query the verdict stops at the label
    bare = window_search_verdict(result, ahead, grid)
    assert bare["stage"] == "fine" and "probe" not in bare


def _fake(level0, last, *, r0_pose, chosen_rank=0, seeds=(0.0,), cand_pose=None):
    """A result whose top cell's alignment recorded ``level0`` and last-level states (yaw_deg, (x, y), score,
    seeded); the chosen alignment is the one of ``chosen_rank``."""
    def aligned(rank, pose):
        cand = SimpleNamespace(pose=cand_pose or Pose2D(0.0, 0.0, seeds[0]), cell=(0, 0),
                               headings=tuple((s, 1.0) for s in seeds[1:]))
        debug = {"level0_states": level0, "level2_states": last} if level0 is not None else {}
        return SimpleNamespace(rank=rank, candidate=cand, alignment=SimpleNamespace(pose=pose, ok=True, debug=debug))
    items = [aligned(0, r0_pose)] + ([aligned(1, Pose2D(90.0, 0.0, 0.0))] if chosen_rank else [])
    return SimpleNamespace(aligned=tuple(items), chosen=chosen_rank)


def test_fine_loss_labels_each_way_the_fine_stage_loses_a_truth_it_had_in_its_block():
    truth = Pose2D(0.0, 0.0, 0.0)
    cfg = _seed_cfg(seed_span_deg=9.0, seed_flip=False, ignore_seeds=False)
    wrong = Pose2D(30.0, 0.0, 0.0)
    near0 = [(0.0, (2.0, 1.0), 0.9, False), (0.0, (30.0, 0.0), 0.95, True)]
    far0 = [(0.0, (12.0, 0.0), 0.9, False), (0.0, (30.0, 0.0), 0.95, True)]
    near_last = [(0.5, (0.3, 0.1), 0.81, False), (0.0, (30.0, 0.0), 0.83, True)]
    far_last = [(0.0, (6.0, 0.0), 0.81, False), (0.0, (30.0, 0.0), 0.83, True)]
    assert fine_loss(_fake(far0, far_last, r0_pose=wrong), truth, cfg) == "level0"
    assert fine_loss(_fake(near0, far_last, r0_pose=wrong), truth, cfg) == "pruned"
    assert fine_loss(_fake(near0, near_last, r0_pose=wrong), truth, cfg) == "final_pick"
    # seeds 20 deg and more off the true heading: the block search never swept it
    turned = _fake(near0, near_last, r0_pose=wrong, seeds=(math.radians(20.0), math.pi))
    assert fine_loss(turned, truth, cfg) == "seed_heading"
    assert fine_loss(turned, truth, _seed_cfg(seed_span_deg=9.0, seed_flip=False, ignore_seeds=True)) \
        == "final_pick"
    assert fine_loss(_fake(near0, near_last, r0_pose=Pose2D(0.5, 0.0, 0.0), chosen_rank=1), truth, cfg) == "reselect"
    assert fine_loss(_fake(near0, near_last, r0_pose=None), truth, cfg) == "failed"
    # an aligner that records no level states (ORB, SIFT): nothing to tell the search's steps apart
    assert fine_loss(_fake(None, None, r0_pose=wrong), truth, cfg) == "final_pick"


def test_a_look_alike_twin_the_answer_took_is_a_coarse_loss_at_a_tie(junction):
    """The junction's neighbourhood copied into another block of the window: against the copy the
    answer did not take, the verdict is a coarse loss whose cell ties the best one's score."""
    from conftest import with_twin

    pose, window, grid, loc, query, result = junction
    twin, twins = with_twin(pose, window)
    one = Localizer(resolve("fast", {"top_k": 1})[1])  # the top cell's block only
    r = one.localize(SensorInput({}, {}, query=render_query(twins, pose)), twins, grid)
    answer, other = (pose, twin) if r.pose.distance(pose) < r.pose.distance(twin) else (twin, pose)
    assert window_search_verdict(r, answer, grid)["stage"] == "found"
    v = window_search_verdict(r, other, grid)
    assert v["stage"] == "coarse" and v["true_cell_rank"] <= 3
    assert v["true_cell_score"] == pytest.approx(v["best_cell_score"], abs=0.05)
    # fast aligns the next cells on so small a coarse margin: the twin's block was searched and found the
    # twin, but the tie kept the top cell's answer
    r = loc.localize(SensorInput({}, {}, query=render_query(twins, pose)), twins, grid)
    assert len(r.aligned) > 1
    answer, other = (pose, twin) if r.pose.distance(pose) < r.pose.distance(twin) else (twin, pose)
    assert window_search_verdict(r, answer, grid)["stage"] == "found"
    v = window_search_verdict(r, other, grid)
    assert (v["stage"], v.get("loss")) == ("fine", "reselect"), v


def test_tally_counts_stages_and_fine_losses_and_skips_samples_without_a_verdict():
    from bevclassic.diagnosis import brief, tally

    v = {"stage": "fine", "loss": "level0", "true_cell_rank": 1, "message": "...", "probe": {"kind": "score"}}
    assert brief(v) == {"stage": "fine", "loss": "level0", "true_cell_rank": 1}
    t = tally([brief(v), {"stage": "found"}, {"stage": "coarse", "true_cell_rank": 7}, None, {"stage": "bogus"},
               {"stage": "fine", "loss": "pruned"}, {"stage": "found"}])
    assert t["n"] == 5 and t["found"] == 2 and t["coarse"] == 1 and t["fine"] == 2 and t["outside"] == 0
    assert t["fine_losses"]["level0"] == 1 and t["fine_losses"]["pruned"] == 1 and t["fine_losses"]["reselect"] == 0


def test_level_states_reads_the_records_the_correlation_aligner_writes():
    from bevclassic.alignment.correlation import level_states

    debug = {"level0_states": [(90.0, (1.0, 2.0), 0.5, False)], "level2_states": [(-90.0, (3.0, 4.0), 0.8, True)],
             "level0_best_surface": np.zeros((3, 3)), "alternatives": []}
    (pose, score, seed), = level_states(debug)
    assert (pose.x, pose.y, score, seed) == (3.0, 4.0, 0.8, True) and pose.yaw == pytest.approx(-math.pi / 2)
    assert level_states(debug, 0)[0][0].yaw == pytest.approx(math.pi / 2)
    assert level_states(debug, 1) == [] and level_states({}) == [] and level_states(None) == []


def _result(aligned, chosen, *, ok, pose, cell_scores, best_cell):
    retrieval = SimpleNamespace(cell_scores=np.asarray(cell_scores, float), debug={},
                                best=SimpleNamespace(cell=best_cell))
    return SimpleNamespace(aligned=tuple(aligned), chosen=chosen, ok=ok, pose=pose, reason="" if ok else
                           "declined: confidence 0.100 < min_confidence 0.300", retrieval=retrieval)


def _aligned(rank, cell, pose, states=None):
    debug = {} if states is None else {"level0_states": states, "level2_states": states}
    return SimpleNamespace(rank=rank, candidate=SimpleNamespace(cell=cell, pose=pose, headings=()),
                           alignment=SimpleNamespace(pose=pose, ok=True, debug=debug))


def test_a_right_pose_the_localizer_declined_is_declined_not_found():
    """Recall@2 m counts it a miss, so the verdict may not call it found (review22b)."""
    grid = SearchGrid((0.0, 0.0, 500.0, 500.0), 10)
    truth = Pose2D(125.0, 375.0, 0.0)
    right = Pose2D(125.5, 375.0, 0.0)
    scores = np.zeros((10, 10))
    scores[2, 2] = 1.0
    r = _result([_aligned(0, (2, 2), right)], 0, ok=False, pose=None, cell_scores=scores, best_cell=(2, 2))
    v = window_search_verdict(r, truth, grid)
    assert v["stage"] == "declined" and v["error_m"] == pytest.approx(0.5) and "min_confidence" in v["message"]
    ok = _result([_aligned(0, (2, 2), right)], 0, ok=True, pose=right, cell_scores=scores, best_cell=(2, 2))
    assert window_search_verdict(ok, truth, grid)["stage"] == "found"


def test_with_top_k_the_block_of_any_aligned_candidate_counts_as_searched():
    """top_k 3: the truth in the second candidate's block, whose alignment ended 9 m off, is the fine stage's loss,
    not the coarse stage's (review22b)."""
    grid = SearchGrid((0.0, 0.0, 500.0, 500.0), 10)
    truth = Pose2D(375.0, 125.0, 0.0)  # cell (7, 7)
    scores = np.zeros((10, 10))
    scores[2, 2], scores[7, 7] = 1.0, 0.9
    off = Pose2D(384.0, 125.0, 0.0)
    states = [(0.0, (384.0, 125.0), 0.9, True)]
    far = Pose2D(125.0, 375.0, 0.0)
    r = _result([_aligned(0, (2, 2), far), _aligned(1, (7, 7), off, states)], 1, ok=True, pose=off,
                cell_scores=scores, best_cell=(2, 2))
    v = window_search_verdict(r, truth, grid)
    assert v["stage"] == "fine" and v["in_block"] and not v["in_top_cell"]
    assert v["loss"] == "level0"  # the block's only level-0 state lies 9 m off, beyond the 4 m basin
    near0 = _aligned(1, (7, 7), off)
    near0.alignment.debug = {"level0_states": [(0.0, (377.0, 125.0), 0.9, True)], "level2_states": states}
    r2 = _result([_aligned(0, (2, 2), far), near0], 1, ok=True, pose=off, cell_scores=scores, best_cell=(2, 2))
    cfg = _seed_cfg(seed_span_deg=9.0, seed_flip=False, ignore_seeds=False)
    assert fine_loss(r2, truth, cfg, r2.aligned[1]) == "pruned"  # level 0 had it (2 m), the last level slid


def test_a_feature_aligner_s_refused_pose_is_declined_or_failed_not_a_final_pick(junction):
    """SIFT found the truth (0.22 m off) and refused it for one inlier too few; the verdict said "another scored
    higher" and eval counted it a final_pick loss (probe23). A refused pose at the truth is now "declined" naming
    the refusal; a refused pose elsewhere is a "failed" fine-stage loss with the aligner's reason."""
    from dataclasses import replace

    from bevclassic.stages import Alignment

    truth, window, grid, loc, query, result = junction
    why = "5 RANSAC inliers (< min_inliers 6)"
    a0 = result.aligned[0]

    def refused(pose):
        a = replace(a0, alignment=Alignment.failed(why, pose=pose))
        return replace(result, ok=False, pose=None, reason=f"alignment: #0 {why}", aligned=(a,), chosen=None)

    near = window_search_verdict(refused(Pose2D(truth.x + 0.22, truth.y, truth.yaw)), truth, grid)
    assert near["stage"] == "declined" and near["error_m"] == pytest.approx(0.22)
    assert why in near["message"] and "0.22 m off" in near["message"]
    far = window_search_verdict(refused(Pose2D(truth.x + 30.0, truth.y, truth.yaw)), truth, grid)
    assert far["stage"] == "fine" and far["loss"] == "failed" and why in far["message"], far
    assert far["error_m"] == pytest.approx(30.0)
    assert fine_loss(refused(Pose2D(truth.x + 30.0, truth.y, truth.yaw)), truth) == "failed"
