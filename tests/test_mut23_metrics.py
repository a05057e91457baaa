"""Kill tests for the metrics mutants of the mut23 audit: the integrity table at its thresholds, Brier,
sure-and-wrong on a declined pose, the median heading error, the boundaries of within-2 m and scaled
recall, the coverage curve and the reliability bins, each against numbers worked out by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.metrics import (SCALE, SampleScore, aggregate, coverage_precision_curve, integrity,
                                reliability_bins, score_sample)
from bevclassic.predictions import Hypothesis, Prediction


def _scored(ps, errs, *, yaws=None, ok=True):
    """SampleScores with p_2m ``ps``, position errors ``errs`` (of an ok pose) and heading errors ``yaws``."""
    yaws = yaws or [0.0] * len(errs)
    return [SampleScore(f"s{i}", False, False, (0, 0), (0, 0), ok, e, y, 0.0, 0.0, p, e)
            for i, (p, e, y) in enumerate(zip(ps, errs, yaws))]


class _Sample:
    """A minimal sample: what score_sample reads."""

    def __init__(self, x=10.0, y=10.0, yaw=0.0):
        self.id, self.night, self.rain, self.pose = "a", False, False, Pose2D(x, y, yaw)
        self.window = (0.0, 0.0, 100.0, 100.0)  # a windowed sample (metrics record whether it had one)


GRID = SearchGrid((0.0, 0.0, 100.0, 100.0), 10)


def test_coverage_and_precision_count_p_2m_exactly_at_a_threshold():
    """MET16: ACCEPT is p_2m >= threshold, and a tie caps p_2m at exactly 0.5."""
    it = aggregate(_scored([0.9, 0.5, 0.2], [0.1, 0.1, 9.0]))["integrity"]
    assert it["at"]["0.9"] == {"n": 1, "coverage": pytest.approx(1 / 3), "precision": 1.0}
    assert it["at"]["0.5"] == {"n": 2, "coverage": pytest.approx(2 / 3), "precision": 1.0}
    assert it["at"]["0.99"] == {"n": 0, "coverage": 0.0, "precision": None}


def test_brier_is_the_mean_squared_gap_between_p_2m_and_the_outcome():
    """MET19: the test_metrics hand-computed set, whose Brier nothing read."""
    ps = [0.95] * 4 + [0.55] * 2 + [0.1] * 3 + [None]
    errs = [0.3, 0.5, 1.9, 50.0, 1.0, 3.0, 20.0, 30.0, 40.0, 0.2]
    it = aggregate(_scored(ps, errs))["integrity"]
    assert it["brier"] == pytest.approx((3 * 0.05 ** 2 + 0.95 ** 2 + 0.45 ** 2 + 0.55 ** 2 + 3 * 0.1 ** 2) / 9)
    assert integrity(_scored([1.0, 0.0], [0.5, 30.0]))["brier"] == 0.0
    assert integrity(_scored([0.0, 1.0], [0.5, 30.0]))["brier"] == 1.0


def test_a_declined_pose_near_the_truth_is_not_sure_and_wrong():
    """MET18: a declined line is judged on its pose (the format), not on the paper's inf error."""
    near = score_sample(_Sample(), GRID, Prediction("a", (0, 0), Pose2D(11.0, 10.0, 0.0), ok=False, p_2m=0.95))
    assert not near.ok and near.error_m == math.inf and near.pose_error_m == pytest.approx(1.0)
    assert integrity([near])["sure_and_wrong"] == 0
    far = score_sample(_Sample(), GRID, Prediction("a", (0, 0), Pose2D(60.0, 10.0, 0.0), p_2m=0.95))
    assert integrity([far])["sure_and_wrong"] == 1
    declined_far = score_sample(_Sample(), GRID, Prediction("a", (0, 0), Pose2D(60.0, 10.0, 0.0), ok=False,
                                                            p_2m=0.95))
    assert integrity([near, declined_far])["sure_and_wrong"] == 1


def test_median_heading_error_is_the_median_of_the_heading_errors():
    """MET10: no test asserted median_yaw_error_deg at all."""
    agg = aggregate(_scored([None] * 3, [1.0, 2.0, 3.0], yaws=[10.0, 30.0, 20.0]))
    assert agg["median_error_m"] == 2.0 and agg["median_yaw_error_deg"] == 20.0


def test_a_cell_outside_a_rectangular_grid_is_refused_and_one_inside_is_scored():
    """MET04: the column is checked against the columns (rows != cols on city-scale grids)."""
    from bevclassic.errors import InputError

    s = _Sample(100.0, 100.0)
    tall = SearchGrid((0.0, 0.0, 600.0, 1000.0), (10, 6))
    with pytest.raises(InputError) as e:
        score_sample(s, tall, Prediction("a", (0, 7), Pose2D(100.0, 100.0, 0.0)))
    assert e.value.key == "cell"
    wide = SearchGrid((0.0, 0.0, 1000.0, 600.0), (6, 10))
    got = score_sample(s, wide, Prediction("a", (0, 8), Pose2D(100.0, 100.0, 0.0)))
    assert got.cell == (0, 8) and got.true_cell == (5, 1) and not got.top3


def test_the_offset_is_measured_from_the_window_centre():
    """MET05: a window not square at the origin; the truth at its centre is 0 m off it."""
    g = SearchGrid((100.0, 200.0, 600.0, 700.0), 10)
    assert score_sample(_Sample(350.0, 450.0), g, None).offset_m == 0.0
    assert score_sample(_Sample(350.0, 480.0), g, None).offset_m == pytest.approx(30.0)


def test_a_hypothesis_counts_for_the_truth_within_2_m_only():
    """MET02: one 3 m off the truth is no hypothesis of it; 1.9 m is."""
    def miss_with_hypothesis_at(dx):
        pred = Prediction("a", (0, 0), Pose2D(70.0, 10.0, 0.0), p_2m=0.3,
                          hypotheses=(Hypothesis(Pose2D(10.0 + dx, 10.0, 0.0), 0.2),))
        return score_sample(_Sample(), GRID, pred)

    assert integrity([miss_with_hypothesis_at(3.0)])["misses_in_hypotheses"] == 0
    assert integrity([miss_with_hypothesis_at(1.9)])["misses_in_hypotheses"] == 1
    assert integrity([miss_with_hypothesis_at(3.0)])["with_hypotheses"] == 1


def test_within_2_m_and_recall_include_their_boundary():
    """MET01 (a pose exactly 2 m off is within 2 m) and MET08 (scaled recall is <=, like Recall@d)."""
    s = score_sample(_Sample(), GRID, Prediction("a", (8, 1), Pose2D(12.0, 10.0, 0.0), p_2m=0.95))
    assert s.pose_error_m == 2.0 and s.within_2m
    agg = aggregate([s])
    assert agg["recall_m"]["2"] == 1.0 and agg["integrity"]["at"]["0.9"]["precision"] == 1.0
    assert aggregate(_scored([None], [2.0 * SCALE]))["scaled_recall_m"]["2"] == 1.0
    assert aggregate(_scored([None], [2.0 * SCALE + 1e-9]))["scaled_recall_m"]["2"] == 0.0


def test_the_coverage_curve_agrees_with_the_integrity_table():
    """MET20 (>= at each threshold) and MET21 (coverage over all scored samples, with or without p_2m)."""
    s = _scored([0.9, None], [0.5, 0.5])
    ts, cov, prec = coverage_precision_curve(s)
    i = list(ts).index(0.9)
    assert cov[i] == 0.5 and prec[i] == 1.0
    assert cov[i] == integrity(s)["at"]["0.9"]["coverage"]
    assert cov[list(ts).index(1.0)] == 0.0 and np.isnan(prec[list(ts).index(1.0)])


def test_reliability_bins_have_their_edges():
    """MET12: no test read the bins' edges."""
    bins = reliability_bins(np.array([0.05, 0.95, 1.0]), np.array([True, False, True]))
    assert [b["hi"] for b in bins] == pytest.approx([0.1 * k for k in range(1, 11)])
    assert [b["lo"] for b in bins] == pytest.approx([0.1 * k for k in range(10)])
    assert bins[0] == {"lo": 0.0, "hi": 0.1, "n": 1, "mean_p": 0.05, "hit_rate": 1.0}
    assert bins[9]["n"] == 2 and bins[9]["hit_rate"] == 0.5  # the last bin is closed


def test_a_truth_outside_its_window_is_scored_as_a_miss():
    """MET25: it raised from scoring, after everything was localized."""
    s = score_sample(_Sample(130.0, 50.0), GRID, Prediction("a", (5, 9), Pose2D(130.0, 50.0, 0.0)))
    assert s.true_cell is None and not s.top1 and not s.top3
    assert s.ok and s.error_m == 0.0  # the pose is still judged


def test_n_predicted_counts_the_scored_ids_only(tmp_path):
    """MET24: a --limit run scores the samples it was asked for; lines of other ids are not 'predicted'."""
    from test_pipeline import make_planted_dataset

    from bevclassic.dataset import Dataset
    from bevclassic.metrics import score

    make_planted_dataset(tmp_path / "ds", n=4, seed=3)
    d = Dataset(tmp_path / "ds")
    preds = {s.id: Prediction(s.id, None, s.pose) for s in d}
    m, per = score(d, preds, ids=[d.samples[0].id])
    assert m["n_samples"] == 1 and m["n_predicted"] == 1 and [s.id for s in per] == [d.samples[0].id]
    m, _ = score(d, {k: preds[k] for k in list(preds)[:3]})
    assert m["n_samples"] == 4 and m["n_predicted"] == 3


def test_the_independent_scorer_agrees_on_the_cases_that_tell_the_rules_apart(tmp_path):
    """test_metrics' independent scorer, on predictions made to sit where the rules differ (its planted run never
    does): cells two rows or two columns off the truth's, diagonal neighbours, poses exactly 1, 2, 5 and 10 m off,
    headings exactly at the recall thresholds, a declined line with a pose."""
    import json

    from test_metrics import independent_scores
    from test_pipeline import make_planted_dataset

    from bevclassic.dataset import Dataset
    from bevclassic.metrics import score_files

    make_planted_dataset(tmp_path / "ds", n=8, seed=5)
    d = Dataset(tmp_path / "ds")
    shifts = [(2, 0), (0, 2), (-2, 0), (1, 1), (1, -1), (0, -2), (0, 0), (2, 2)]
    dists = [1.0, 2.0, 5.0, 10.0, 2.0, 0.0, 1.0, 2.0]
    lines = []
    for s, (dr, dc), dist in zip(d.samples, shifts, dists):
        g, t = d.grid(s), s.pose
        r, c = g.cell_of(t.xy)
        r, c = min(max(r + dr, 0), g.rows - 1), min(max(c + dc, 0), g.cols - 1)
        # a pose exactly dist m east or west of the truth in floats (x + d - x is not always d)
        x = next((t.x + sign * dist for sign in (1.0, -1.0) if abs((t.x + sign * dist) - t.x) == dist), None)
        assert x is not None
        yaw = t.yaw + math.radians(dist / 2.0)
        lines.append({"id": s.id, "cell": [r, c], "pose": {"x": x, "y": t.y, "yaw": yaw}, "ok": s.id != "s005"})
    (tmp_path / "p.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    ours = score_files(tmp_path / "ds", tmp_path / "p.jsonl")["splits"]
    theirs = independent_scores(tmp_path / "ds", tmp_path / "p.jsonl")
    for split, want in theirs.items():
        for key, value in want.items():
            assert ours[split][key] == (pytest.approx(value) if isinstance(value, float) else value), (split, key)
    o = ours["overall"]
    assert 0.0 < o["top3x3"] < 1.0 and o["recall_m"]["2"] > o["recall_m"]["1"] > 0.0
