"""Kill tests for the mut25 audit of integrity/{features,model,tables}.py: each feature of the p_2m evidence
computed from hand-made inputs whose value is known by hand, the table's model and fit on a few rows, and the
tables' choice, cache and area correction."""
from __future__ import annotations

import json
import math
from types import SimpleNamespace as NS

import numpy as np
import pytest

from bevclassic.geometry import Pose2D
from bevclassic.integrity import features as IF
from bevclassic.integrity import model as IM
from bevclassic.integrity import tables as IT


# --- query features ---------------------------------------------------------------------------------------
def _query():
    """10 x 10 pixels, the top 5 rows observed (n = 50): drivable everywhere, a walkway pixel at (1, 0), a
    half-probability walkway row 4 (not set: layers count above 0.5), two divider pixels at (2, 0..1) and one
    at (6, 0), which is not observed."""
    lay = np.zeros((3, 10, 10), np.float32)
    lay[0] = 1.0
    lay[1, 1, 0] = 1.0
    lay[1, 4, :] = 0.5
    lay[2, 2, 0:2] = 1.0
    lay[2, 6, 0] = 1.0
    valid = np.zeros((10, 10), bool)
    valid[:5] = True
    return NS(layers=lay, valid=valid, classes=("drivable_area", "walkway", "divider"))


def test_query_features_count_observed_structure_beside_the_drivable_area():
    f = IF._query_features(_query(), 4)
    assert f["valid_frac"] == 0.5
    # 3 of the 50 observed pixels hold a class other than drivable_area
    assert f["structure"] == pytest.approx(math.log1p(100.0 * 3 / 50))
    # drivable 1.0, walkway 1 / 50, divider 2 / 50 of the observed pixels: each above 0.2 %
    assert f["classes_seen"] == 3.0
    assert f["frames"] == pytest.approx(2.0)  # log2 of 4 frames
    assert IF._query_features(_query(), 1)["frames"] == 0.0


def test_a_class_under_a_fifth_of_a_percent_is_not_seen():
    # 1000 observed pixels: a divider pixel is 0.1 %, three walkway pixels 0.3 %
    lay = np.zeros((3, 20, 100), np.float32)
    lay[0] = 1.0
    lay[1, 0, 0:3] = 1.0
    lay[2, 0, 0] = 1.0
    valid = np.zeros((20, 100), bool)
    valid[:10] = True
    q = NS(layers=lay, valid=valid, classes=("drivable_area", "walkway", "divider"))
    assert IF._query_features(q, 1)["classes_seen"] == 2.0


def test_a_query_that_observed_nothing_has_zero_query_features():
    q = _query()
    q.valid[:] = False
    assert IF._query_features(q, 2) == {"valid_frac": 0.0, "structure": 0.0, "classes_seen": 0.0, "frames": 2.0}


# --- coarse features --------------------------------------------------------------------------------------
def _coarse_result(cell_scores, rank=0, shift=(0.0, 0.0)):
    cand = NS(pose=Pose2D(shift[0], shift[1], 0.0), cell=(0, 0))
    return NS(retrieval=NS(margin=0.25, cell_scores=np.array(cell_scores, float), best=(0, 0)),
              chosen=0, aligned=[NS(rank=rank, candidate=cand)])


def test_cell_separation_is_the_best_cell_above_the_median_in_standard_deviations():
    f = IF._coarse_features(_coarse_result([[0.9, 0.5, 0.1], [0.3, -np.inf, np.nan]]), Pose2D(0.0, 0.0, 0.0))
    # finite scores 0.9 0.5 0.1 0.3: median 0.4, population std sqrt(0.0875)
    assert f["cell_separation"] == pytest.approx(0.5 / math.sqrt(0.0875))
    assert f["coarse_margin"] == 0.25 and f["rank"] == 0.0


def test_cell_separation_needs_three_finite_cells_and_is_capped_at_ten():
    pose = Pose2D(0.0, 0.0, 0.0)
    assert "cell_separation" not in IF._coarse_features(_coarse_result([[0.9, 0.5]]), pose)
    one_high = [[1.0] + [0.0] * 36]  # 37 cells: (1 - 0) / (6 / 37) = 37 / 6
    assert IF._coarse_features(_coarse_result(one_high), pose)["cell_separation"] == pytest.approx(37 / 6)
    very_high = [[1.0] + [0.0] * 199]  # (1 - 0) / sqrt(199) * 200 = 14.2 -> 10
    assert IF._coarse_features(_coarse_result(very_high), pose)["cell_separation"] == 10.0


def test_the_rank_is_capped_at_3_and_the_coarse_shift_is_log1p_metres():
    f = IF._coarse_features(_coarse_result([[0.9, 0.5, 0.1]], rank=5, shift=(3.0, 4.0)), Pose2D(0.0, 0.0, 0.0))
    assert f["rank"] == 3.0
    assert f["coarse_shift_m"] == pytest.approx(math.log1p(5.0))


# --- fine features ----------------------------------------------------------------------------------------
def _states(*rows):
    """``level1_states`` records: (yaw_deg, xy, score, seed)."""
    return [(yaw, (x, y), s, False) for yaw, x, y, s in rows]


def _fine_result(level0_best=0.8, level0_second=0.2):
    dbg = {"level0_best": level0_best, "level0_second": level0_second,
           # best first after sorting: a rival 10 m off (0.7), the answer's own (0.6), a flip (0.5)
           "level1_states": _states((0.0, 0.5, 0.0, 0.6), (180.0, 0.0, 0.0, 0.5), (0.0, 10.0, 0.0, 0.7))}
    al = NS(debug=dbg, ok=True, pose=Pose2D(0.0, 0.0, 0.0))
    other = NS(alignment=NS(ok=True, pose=Pose2D(30.0, 0.0, 0.0), debug={}), score=0.65,
               candidate=NS(cell=(1, 1)))
    declined = NS(alignment=NS(ok=False, pose=Pose2D(40.0, 0.0, 0.0), debug={}), score=0.95,
                  candidate=NS(cell=(2, 2)))
    return NS(alignment=al, chosen=0, aligned=[NS(alignment=al, score=0.6, candidate=NS(cell=(0, 0))), other,
                                               declined])


def test_the_final_states_are_best_first():
    assert [s for _, s in IF._final_states(_fine_result().alignment)] == [0.7, 0.6, 0.5]


def test_fine_features_score_the_answer_s_own_state_against_the_best_other_pose():
    out, rivals = IF._fine_features(_fine_result(), Pose2D(0.0, 0.0, 0.0))
    assert out["level0_margin"] == pytest.approx(0.75)
    # the best state is 10 m off: the answer's own state (0.5 m off) gives the final score
    assert out["final_score"] == 0.6
    assert out["rival_gap"] == pytest.approx(0.6 - 0.7)
    # the other cell's ok alignment competes, the declined one and the chosen cell's own do not
    got = [(round(p.x, 3), round(math.degrees(p.yaw)) % 360, s, src) for p, s, src in rivals]
    assert got == [(10.0, 0, 0.7, "refined"), (30.0, 0, 0.65, "cell (1, 1)"), (0.0, 180, 0.5, "refined")]


def test_level0_margin_needs_a_positive_best():
    out, _ = IF._fine_features(_fine_result(level0_best=0.0), Pose2D(0.0, 0.0, 0.0))
    assert "level0_margin" not in out


def test_a_rival_above_the_answer_gives_a_negative_rival_gap_and_one_below_a_positive_one():
    r = _fine_result()
    r.alignment.debug["level1_states"] = _states((0.0, 0.0, 0.0, 0.8), (0.0, 10.0, 0.0, 0.7))
    out, rivals = IF._fine_features(r, Pose2D(0.0, 0.0, 0.0))
    assert out["final_score"] == 0.8 and out["rival_gap"] == pytest.approx(0.1)
    assert [s for _, s, _ in rivals] == [0.7, 0.65]


# --- local features ---------------------------------------------------------------------------------------
def _surface(same_at, flip_at, half=30):
    """A LocalSurface on a 1 m lattice from -half to +half m around the origin; ``same_at`` / ``flip_at``:
    {(x, y): score}, every other placement 0."""
    ax = np.arange(-half, half + 1, dtype=float)
    xx, yy = np.meshgrid(ax, ax[::-1])
    same = np.zeros(xx.shape)
    flip = np.zeros(xx.shape)
    for grid, at in ((same, same_at), (flip, flip_at)):
        for (x, y), s in at.items():
            grid[half - int(y), half + int(x)] = s
    return IF.LocalSurface(same, flip, np.stack([xx, yy], -1))


def test_local_features_read_the_peak_the_slide_and_the_flip_by_their_radii():
    # the peak within 1.5 m is 0.9; 0.95 at 2 m is neither peak nor slide (inside FAR_M); the slide is the
    # 0.6 at 4 m; the flip's 0.99 at 28 m lies outside the 24 m surface, its 0.7 at (1, 1) counts
    surf = _surface({(0, 0): 0.9, (2, 0): 0.95, (4, 0): 0.6, (26, 0): 0.99}, {(1, 1): 0.7, (28, 0): 0.99})
    out, rivals = IF._local_features(surf, Pose2D(0.0, 0.0, 0.0))
    assert out["local_peak"] == 0.9
    assert out["slide_gap"] == pytest.approx(0.3)
    assert out["flip_gap"] == pytest.approx(0.2)
    (slide, s_slide, src1), (flip, s_flip, src2) = rivals
    assert (src1, src2) == ("slide", "flip") and (s_slide, s_flip) == (0.6, 0.7)
    assert (slide.x, slide.y, slide.yaw) == (4.0, 0.0, 0.0)
    assert (flip.x, flip.y) == (1.0, 1.0) and abs(flip.yaw) == pytest.approx(math.pi)
    # placements within 0.03 of the peak, weighted by how far above peak - 0.03: 0.03 at 0 m, 0.08 at 2 m
    # along the heading (east), nothing across it
    assert out["along_m"] == pytest.approx(math.sqrt(0.08 * 4 / 0.11))
    assert out["across_m"] == pytest.approx(0.0)


def test_along_and_across_are_measured_in_the_pose_s_heading():
    # heading 45 deg: a placement at (1, 1) lies sqrt(2) m straight ahead
    surf = _surface({(0, 0): 0.9, (1, 1): 0.9}, {})
    out, _ = IF._local_features(surf, Pose2D(0.0, 0.0, math.radians(45.0)))
    assert out["along_m"] == pytest.approx(1.0)  # sqrt((0.03 * 0 + 0.03 * 2) / 0.06)
    assert out["across_m"] == pytest.approx(0.0, abs=1e-7)


# --- coarse rivals ----------------------------------------------------------------------------------------
def _cands(*rows):
    return NS(retrieval=NS(candidates=[NS(score=s, pose=None if x is None else Pose2D(x, 0.0, math.radians(yaw)))
                                       for s, x, yaw in rows]))


def test_coarse_rivals_are_the_look_alikes_the_local_surface_misses():
    result = _cands(
        (1.0, 0.0, 0.0),      # the answer itself
        (0.99, 22.0, 0.0),    # 22 m off: past 24 - 4 m, the local surface cannot see its peak
        (0.985, None, 0.0),   # no pose
        (0.98, 5.0, 90.0),    # near but turned 90 deg
        (0.97, 3.0, 170.0),   # near and within 20 deg of the flip: the local surface's flip covers it
        (0.96, 27.0, 0.0),    # 5 m from the 22 m one at its heading: their discs climb to one peak
        (0.955, -40.0, 0.0),  # the third
        (0.951, 60.0, 0.0))   # a fourth: at most COARSE_RIVALS
    got = [(p.x, round(math.degrees(p.yaw))) for p in IF._coarse_rival_poses(result, Pose2D(0.0, 0.0, 0.0))]
    assert got == [(22.0, 0), (5.0, 90), (-40.0, 0)]


def test_a_coarse_candidate_far_below_the_best_is_no_rival():
    result = _cands((1.0, 0.0, 0.0), (0.9, 100.0, 0.0))
    assert IF._coarse_rival_poses(result, Pose2D(0.0, 0.0, 0.0)) == []
    assert len(IF._coarse_rival_poses(_cands((1.0, 0.0, 0.0), (0.96, 100.0, 0.0)), Pose2D(0.0, 0.0, 0.0))) == 1


def test_a_rival_exactly_rival_m_away_is_the_same_answer():
    assert not IF._differs(Pose2D(0.0, 0.0, 0.0), Pose2D(2.0, 0.0, 0.0))
    assert IF._differs(Pose2D(0.0, 0.0, 0.0), Pose2D(2.001, 0.0, 0.0))


def test_the_coarse_rivals_are_searched_a_heading_step_either_side():
    step = math.radians(IF.RIVAL_YAW_STEP_DEG)
    assert IF._yaws_around(1.0) == pytest.approx((1.0 - step, 1.0, 1.0 + step))


# --- the model --------------------------------------------------------------------------------------------
def _model(features=("local_peak", "along_m"), coef=(1.0, 0.0), **kw):
    k = len(features)
    return IM.P2MModel(tuple(features), np.ones(k), np.full(k, 2.0), np.array(coef, float), 0.0, **kw)


def test_the_model_standardises_before_the_logistic():
    m = _model()
    # (3 - 1) / 2 = 1 -> sigmoid(1)
    assert m.p({"local_peak": 3.0, "along_m": 1.0}) == pytest.approx(1.0 / (1.0 + math.exp(-1.0)))


def test_bounded_caps_each_row_by_its_along_m_slide():
    m = _model(coef=(10.0, 0.0))  # p ~ 1 for local_peak 3
    rows = np.array([[3.0, 10.0], [3.0, 0.1]])
    cap = 8.0 / (2.0 * math.sqrt(3.0) * 10.0)
    np.testing.assert_allclose(m.bounded(rows), [cap, m.predict(rows[1:])[0]])
    assert m.p_bounded({"local_peak": 3.0, "along_m": 10.0}) == pytest.approx(cap)


def test_slide_cap_is_at_most_one_and_an_unmeasured_along_m_does_not_cap():
    assert IM.slide_cap({"along_m": 0.1}) == 1.0
    assert IM.slide_cap({}, 1.0) == 1.0
    assert IM.slide_cap({"along_m": 1.0}, 1.0) == pytest.approx(1.0 / (2.0 * math.sqrt(3.0)))


def test_a_table_round_trips_its_slide_cap_and_lists_the_missing_values():
    m = _model(slide_cap_m=3.0)
    d = json.loads(json.dumps(m.to_dict()))
    assert d["missing"] == {}  # neither local_peak nor along_m has a MISSING value
    assert _model(("coarse_gap",), (1.0,)).to_dict()["missing"] == {"coarse_gap": IF.MISSING["coarse_gap"]}
    assert IM.P2MModel.from_dict(d).slide_cap_m == 3.0


def test_a_table_with_a_bad_slide_cap_unknown_feature_or_too_few_values_is_refused():
    from bevclassic.errors import ConfigError

    d = _model().to_dict()
    assert IM.P2MModel.from_dict(dict(d, slide_cap_m=0.5)).slide_cap_m == 0.5
    with pytest.raises(ConfigError, match="slide_cap_m must be"):
        IM.P2MModel.from_dict(dict(d, slide_cap_m=0.4))
    with pytest.raises(ConfigError, match="unknown features"):
        IM.P2MModel.from_dict(dict(d, features=["local_peak", "nonsense"]))
    with pytest.raises(ConfigError, match="mean needs 2 values"):
        IM.P2MModel.from_dict(dict(d, mean=[1.0], scale=[2.0], coef=[1.0]))


def test_isotonic_knots_by_hand():
    # with the pseudo-hit at 0 and pseudo-miss at 1: y 1 0 0 1 1 0 pools to 1/3 and 2/3, knots at each end
    x, v = IM.isotonic_fit(np.array([0.2, 0.4, 0.6, 0.8]), np.array([0.0, 0.0, 1.0, 1.0]))
    np.testing.assert_allclose(x, [0.0, 0.4, 0.6, 1.0])
    np.testing.assert_allclose(v, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    x, v = IM.isotonic_fit(np.array([0.5]), np.array([1.0]))
    np.testing.assert_allclose(x, [0.0, 1.0])
    np.testing.assert_allclose(v, [2 / 3, 2 / 3])


def test_the_fit_holds_each_monotone_coefficient_to_its_sign():
    y = np.array([1.0, 0.0] * 8)
    anti = np.array([0.0, 1.0] * 8)  # more "gap" goes with misses: the sign rule holds the weight at 0
    m = IM.fit_model(anti[:, None], y, features=("slide_gap",))
    assert m.coef[0] == 0.0
    m = IM.fit_model((1.0 - anti)[:, None], y, features=("along_m",))
    assert m.coef[0] == 0.0
    free = IM.fit_model(anti[:, None], y, features=("final_score",))  # no rule: a negative weight
    assert free.coef[0] < -0.5


def test_the_fit_records_the_tuning_range_and_clips_to_it():
    X = np.array([[0.0], [1.0], [2.0], [3.0]])
    m = IM.fit_model(X, np.array([0.0, 0.0, 1.0, 1.0]), features=("final_score",))
    assert m.lo.tolist() == [0.0] and m.hi.tolist() == [3.0]
    assert m.p({"final_score": 30.0}) == m.p({"final_score": 3.0})


def test_logistic_fit_minimises_the_regularised_loss():
    # Z -1 / +1 with y 0 / 1 and l2 1: b = 0 by symmetry and theta solves theta = 1 - sigmoid(theta)
    theta, b = IM.logistic_fit(np.array([[-1.0], [1.0]]), np.array([0.0, 1.0]), np.ones(2), 1.0)
    t = 0.5
    for _ in range(100):
        t = 1.0 - 1.0 / (1.0 + math.exp(-t))
    assert theta[0] == pytest.approx(t, abs=1e-4) and b == pytest.approx(0.0, abs=1e-4)


# --- tables -----------------------------------------------------------------------------------------------
def _config(preset="fast", **over):
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    return LocalizerConfig.from_mapping(resolve(preset, over)[1])


def test_which_tables_a_configuration_reads():
    assert IT.table_segmenters(_config("fast")) == (None, "lidar")  # fast's segmenter is auto
    assert IT.table_segmenters(_config("accurate")) == (None,)
    fast = _config()
    assert IT.table_paths(fast) == (IT.CALIBRATION_DIR / "fast.json", IT.CALIBRATION_DIR / "fast_area.json",
                                    IT.CALIBRATION_DIR / "fast_hypotheses.json")
    assert IT.estimates_p_2m({}) and not IT.estimates_p_2m({"calibration": "none"})


def test_ecc_carries_the_correlation_evidence_and_a_table_by_path_is_taken_as_it_is(tmp_path):
    from dataclasses import replace

    c = _config()
    assert IT.uncalibrated_reason(replace(c, aligner=replace(c.aligner, name="ecc"))) is None
    assert "not calibrated" in IT.uncalibrated_reason(replace(c, aligner=replace(c.aligner, name="orb")))
    by_path = replace(c, calibration=str(tmp_path / "t.json"), aligner=replace(c.aligner, name="orb"))
    assert IT.uncalibrated_reason(by_path) is None


def test_a_table_rewritten_under_its_name_is_read_again(tmp_path):
    from dataclasses import replace

    path = tmp_path / "t.json"
    path.write_text(json.dumps(_model().to_dict()))
    cfg = replace(_config(), calibration=str(path))
    assert IT.load_model(cfg).intercept == 0.0
    path.write_text(json.dumps(dict(_model().to_dict(), intercept=0.25)))  # another size, another time
    assert IT.load_model(cfg).intercept == 0.25


def test_an_area_correction_rewritten_under_its_name_is_read_again(tmp_path, monkeypatch):
    monkeypatch.setattr(IT, "CALIBRATION_DIR", tmp_path)
    cfg = _config()
    area = tmp_path / "fast_area.json"
    area.write_text(json.dumps({"slope": 0.0, "shift": -1.0}))
    assert IT.load_area_correction(cfg).shift == -1.0
    area.write_text(json.dumps({"slope": 0.0, "shift": -2.25}))
    assert IT.load_area_correction(cfg).shift == -2.25


def test_a_window_under_twice_the_tuning_area_is_not_scaled():
    win = NS(frame=NS(bounds=(0.0, 0.0, 500.0, 500.0)))
    assert IT.search_scale(win) == 0.0
    assert IT.search_scale(NS(frame=NS(bounds=(0.0, 0.0, 5000.0, 1000.0)))) == pytest.approx(1.0)


def test_the_area_correction_by_hand():
    from bevclassic.errors import ConfigError

    # slope -2 at scale 1 flattens the logit to 0: at most 0.5
    assert IT.AreaCorrection(-2.0, 0.0)(0.9, 1.0) == 0.5
    assert IT.AreaCorrection(0.0, -1.0)(0.5, 2.0) == pytest.approx(1.0 / (1.0 + math.exp(2.0)))
    # p below 1e-6 is taken as 1e-6 inside the logit
    z = math.log(1e-6 / (1 - 1e-6)) - 10.0
    assert IT.AreaCorrection(0.0, -10.0)(1e-9, 1.0) == pytest.approx(1.0 / (1.0 + math.exp(-z)), rel=1e-9)
    assert IT.AreaCorrection(0.5, -1.0)(1.0, 0.0) == 1.0  # a window is left as it is
    with pytest.raises(ConfigError, match="finite"):
        IT.AreaCorrection.from_dict({"slope": "nan", "shift": 0.0})


# --- far rivals and the latest frame, with the surfaces stubbed -------------------------------------------
def _stub_peaks(monkeypatch, peaks, latest_prep="L"):
    """``_peak_near`` answering from ``peaks``: {(prep, x, y): (score, pose)}; ``_prepared`` of the latest
    frame gives ``latest_prep``."""
    monkeypatch.setattr(IF, "_peak_near", lambda prep, window, x, y, yaws, r: peaks[(prep, x, y)])
    monkeypatch.setattr(IF, "_prepared", lambda query, window, resolution=1.0: latest_prep)


def test_far_rivals_give_the_coarse_and_the_latest_frame_s_gaps(monkeypatch):
    answer = Pose2D(0.0, 0.0, 0.0)
    far, near = Pose2D(100.0, 0.0, 0.0), Pose2D(-100.0, 0.0, 0.0)
    monkeypatch.setattr(IF, "_coarse_rival_poses", lambda result, pose: [far, near])
    _stub_peaks(monkeypatch, {
        ("Q", 100.0, 0.0): (0.7, Pose2D(101.0, 0.0, 0.0)),  # a look-alike 0.1 below the answer's 0.8
        ("Q", -100.0, 0.0): (0.95, Pose2D(0.5, 0.0, 0.0)),  # climbed back to the answer: not a rival
        ("L", 0.0, 0.0): (0.6, answer),                     # the latest frame alone at the answer
        ("L", 101.0, 0.0): (0.65, far)})                    # and at the look-alike
    out, rivals = IF._rival_features(NS(latest="latest query"), None, answer, "Q", 0.8)
    assert out["coarse_gap"] == pytest.approx(0.1)
    assert out["latest_drop"] == pytest.approx(0.2)
    assert out["latest_gap"] == pytest.approx(-0.05)
    # the look-alike's own latest-frame gap, seen from it: its 0.65 against the answer's 0.6
    assert [(p.x, s, src, pytest.approx(g)) for p, s, src, g in rivals] == [(101.0, 0.7, "coarse", 0.05)]


def test_with_one_frame_the_latest_gap_is_the_coarse_gap(monkeypatch):
    far = Pose2D(100.0, 0.0, 0.0)
    monkeypatch.setattr(IF, "_coarse_rival_poses", lambda result, pose: [far])
    _stub_peaks(monkeypatch, {("Q", 100.0, 0.0): (0.9, far)})
    out, rivals = IF._rival_features(NS(latest=None), None, Pose2D(0.0, 0.0, 0.0), "Q", 0.8)
    assert out == {"coarse_gap": pytest.approx(-0.1), "latest_gap": pytest.approx(-0.1)}
    assert [(s, pytest.approx(g)) for _, s, _, g in rivals] == [(0.9, 0.1)]  # the rival's own gap, seen from it


def _stub_evidence(monkeypatch, *, local=None, local_rivals=(), far=None, far_rivals=(), fine=None, rivals=()):
    """``evidence`` on stubbed parts: every feature 0 but the ones given."""
    base = {k: 0.0 for k in IF.FEATURES}
    monkeypatch.setattr(IF, "_query_features", lambda q, n: {})
    monkeypatch.setattr(IF, "_coarse_features", lambda r, p: {})
    monkeypatch.setattr(IF, "MISSING", base)
    monkeypatch.setattr(IF, "_fine_features", lambda r, p: (dict(fine or {}), list(rivals)))
    monkeypatch.setattr(IF, "_prepared", lambda q, w, resolution=1.0: "prep")
    monkeypatch.setattr(IF, "local_surface", lambda q, w, pose, prep=None: "surface")
    monkeypatch.setattr(IF, "_local_features", lambda s, p: (dict(local or {}), list(local_rivals)))
    monkeypatch.setattr(IF, "_rival_features", lambda r, w, p, prep, peak: (dict(far or {}), list(far_rivals)))
    q = NS(valid=np.ones((2, 2), bool))
    return NS(pose=Pose2D(0.0, 0.0, 0.0), query=q, alignment=None, frames_used=1)


def test_each_runner_up_becomes_a_hypothesis_seen_from_itself(monkeypatch):
    slide, flip, weak = Pose2D(5.0, 0.0, 0.0), Pose2D(0.0, 0.0, math.pi), Pose2D(9.0, 0.0, 0.0)
    look, low = Pose2D(200.0, 0.0, 0.0), Pose2D(-200.0, 0.0, 0.0)
    cell, poor = Pose2D(0.0, 300.0, 0.0), Pose2D(0.0, -300.0, 0.0)
    result = _stub_evidence(
        monkeypatch, local={"local_peak": 0.8, "slide_gap": 0.05, "flip_gap": 0.03},
        local_rivals=[(slide, 0.75, "slide"), (flip, 0.77, "flip"), (weak, 0.7, "slide")],
        far={"coarse_gap": 0.06, "latest_gap": 0.04},
        far_rivals=[(look, 0.74, "coarse", 0.03), (low, 0.7, "coarse", None)],
        fine={"final_score": 0.6, "rival_gap": 0.05}, rivals=[(cell, 0.55, "cell (1, 2)"), (poor, 0.5, "refined")])
    ev = IF.evidence(result, None)
    assert ev.problem == ""
    got = {src: (p, f, round(gap, 9)) for p, src, f, gap in ev.hypotheses}
    assert set(got) == {"slide", "flip", "coarse", "cell (1, 2)"}  # the ones 0.1 below left out (> 0.08)
    p, f, gap = got["slide"]
    assert p == slide and gap == -0.05 and f["local_peak"] == 0.75
    assert f["slide_gap"] == pytest.approx(-0.05) and f["flip_gap"] == 0.03
    p, f, gap = got["flip"]
    assert p == flip and gap == -0.03 and f["flip_gap"] == pytest.approx(-0.03) and f["slide_gap"] == 0.05
    p, f, gap = got["coarse"]
    assert p == look and gap == -0.06 and f["local_peak"] == 0.74
    assert f["coarse_gap"] == pytest.approx(-0.06) and f["latest_gap"] == 0.03  # its own latest-frame gap
    p, f, gap = got["cell (1, 2)"]
    assert p == cell and gap == -0.05 and f["final_score"] == 0.55 and f["rival_gap"] == pytest.approx(-0.05)
    assert f["local_peak"] == pytest.approx(0.75)  # the answer's local peak moved by the rival's gap


def test_a_broken_fine_surface_and_no_local_surface_are_reported(monkeypatch):
    result = _stub_evidence(monkeypatch)
    result.alignment = NS(debug={"level0_best_surface": np.array([[0.5, np.nan]])}, pose=None)
    assert IF.evidence(result, None).problem == "integrity: the fine stage's score surface holds NaN"
    result = _stub_evidence(monkeypatch)
    monkeypatch.setattr(IF, "local_surface", lambda q, w, pose, prep=None: None)
    ev = IF.evidence(result, None)
    assert ev.features["local_peak"] == -1.0 and ev.features["along_m"] == IF.LOCAL_RADIUS_M


# --- the surfaces on a rendered scene ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    from conftest import junction_window

    from bevclassic.raster import render_query

    pose, window, _ = junction_window()
    return pose, window, render_query(window, pose)


def test_the_local_surface_places_each_score_at_its_world_position(scene):
    pose, window, query = scene
    off = Pose2D(pose.x + 3.0, pose.y - 5.0, pose.yaw)  # the truth 3 m west and 5 m north of the centre
    surf = IF.local_surface(query, window, off)
    d = np.hypot(surf.xy[..., 0] - off.x, surf.xy[..., 1] - off.y)
    i, j = np.unravel_index(int(np.argmax(np.where(d <= IF.LOCAL_RADIUS_M, surf.same, -np.inf))), d.shape)
    assert math.hypot(surf.xy[i, j, 0] - pose.x, surf.xy[i, j, 1] - pose.y) <= 1.0


def test_a_rival_s_peak_is_searched_within_its_radius_only(scene):
    pose, window, query = scene
    prep = IF._prepared(query, window)
    # the truth lies 4.95 m from this centre, inside the 4 m search's square but outside its disc
    cx, cy = pose.x + 3.5, pose.y + 3.5
    score, at = IF._peak_near(prep, window, cx, cy, (pose.yaw,), 4.0)
    assert math.hypot(at.x - cx, at.y - cy) <= 4.0
    best, _ = IF._peak_near(prep, window, pose.x, pose.y, (pose.yaw,), 1.0)
    assert best > score + 0.05
