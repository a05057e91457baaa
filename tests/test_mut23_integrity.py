"""Kill tests for the integrity mutants of the mut23 audit: a 180 deg flip at the answer's place is a
different pose, the hypotheses share only what the answer leaves, the lidar table's isotonic map is applied,
a far look-alike scoring below the answer gives a positive ``coarse_gap``, the area correction only lowers
and lowers the hypotheses too, and weak runners-up are not listed."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from bevclassic import integrity
from bevclassic.integrity import tables
from bevclassic.geometry import Pose2D
from bevclassic.integrity import SUM_TOLERANCE, _coherent
from bevclassic.integrity.features import _differs


def test_a_flip_at_the_answer_s_place_is_a_different_pose():
    """INT19: a road that reads the same driven both ways; the 180 deg runner-up at the same place must be
    listed and must cap the answer when it ties."""
    assert _differs(Pose2D(0.0, 0.0, 0.0), Pose2D(0.0, 0.0, math.pi))
    assert _differs(Pose2D(0.0, 0.0, 0.0), Pose2D(0.5, 0.0, math.radians(25.0)))
    assert not _differs(Pose2D(0.0, 0.0, 0.0), Pose2D(1.0, 0.5, math.radians(10.0)))
    assert _differs(Pose2D(0.0, 0.0, 0.0), Pose2D(2.5, 0.0, 0.0))
    p, hyps = _coherent(Pose2D(0.0, 0.0, 0.0), 0.9, [(Pose2D(0.0, 0.0, math.pi), 0.9, 0.0)])
    assert p == pytest.approx(0.5) and len(hyps) == 1 and hyps[0].pose.yaw == pytest.approx(math.pi)


def test_hypotheses_share_what_the_answer_leaves():
    """INT03: two look-alikes at 0.8 beside an answer at 0.9 are scaled to the 0.15 left (with the 0.05
    tolerance), not to 1.05 of their own."""
    p, hyps = _coherent(Pose2D(0.0, 0.0, 0.0), 0.9, [(Pose2D(50.0, 0.0, 0.0), 0.8, -0.05),
                                                      (Pose2D(-50.0, 0.0, 0.0), 0.8, -0.05)])
    assert p == 0.9 and [h.p_2m for h in hyps] == pytest.approx([0.075, 0.075])
    assert p + sum(h.p_2m for h in hyps) <= 1.0 + SUM_TOLERANCE + 1e-9


def test_near_duplicate_hypotheses_are_listed_once():
    """INT04: two runners-up 0.5 m apart are one place; the better one is kept."""
    p, hyps = _coherent(Pose2D(0.0, 0.0, 0.0), 0.6, [(Pose2D(50.0, 0.0, 0.0), 0.3, -0.05),
                                                      (Pose2D(50.5, 0.0, 0.0), 0.29, -0.05)])
    assert len(hyps) == 1 and hyps[0].pose.x == 50.0 and hyps[0].p_2m == pytest.approx(0.3)


def _table_by_hand(d: dict, X: np.ndarray) -> np.ndarray:
    """A committed table's prediction computed from its JSON alone: clip to the range, standardise, the
    logistic, then the isotonic map when there is one."""
    X = np.clip(X, d["range"]["lo"], d["range"]["hi"]) if d.get("range") else X
    z = ((X - np.array(d["mean"])) / np.array(d["scale"])) @ np.array(d["coef"]) + d["intercept"]
    p = 1.0 / (1.0 + np.exp(-z))
    if d.get("isotonic"):
        p = np.interp(p, d["isotonic"]["x"], d["isotonic"]["y"])
    return np.clip(p, 0.0, 1.0)


def test_the_lidar_table_predicts_through_its_isotonic_map():
    """INT10: only the committed lidar table has an isotonic map; skipped, every lidar and fusion p_2m is the
    raw logistic. Its tuning rows, predicted by the model and by hand from the JSON."""
    import json

    d = json.loads((integrity.CALIBRATION_DIR / "lidar.json").read_text())
    rows = json.loads((integrity.CALIBRATION_DIR / "lidar_features.json").read_text())
    X = np.array(rows["rows"], float)
    m = tables._load(str(integrity.CALIBRATION_DIR / "lidar.json"))
    assert m.iso_x is not None
    np.testing.assert_allclose(m.predict(X), _table_by_hand(d, X), atol=1e-12)
    raw = _table_by_hand(dict(d, isotonic=None), X)
    assert np.max(np.abs(m.predict(X) - raw)) > 0.05  # the map matters: the check above is not vacuous
    feats = dict(zip(m.features, X[0]))
    assert m.p(feats) == pytest.approx(_table_by_hand(d, X[:1])[0], abs=1e-12)


def test_a_positive_area_shift_never_raises_p_2m():
    """INT11: "it only ever lowers p_2m" must hold for any fit, not only the committed one's sign."""
    up = integrity.AreaCorrection(0.0, 1.0)
    assert up(0.5, 1.0) == 0.5 and up(0.9, 2.0) == 0.9
    down = integrity.AreaCorrection(0.0, -1.0)
    assert down(0.5, 1.0) == pytest.approx(1.0 / (1.0 + math.e))


@dataclass(frozen=True)
class _Result:
    p_2m: float = 0.0
    hypotheses: tuple = ()


def test_a_whole_map_search_lowers_the_hypotheses_with_their_answer(monkeypatch):
    """INT15: the area correction lowered the answer only, so a hypothesis could read above its answer. assess
    with a table saying 0.6 for the answer and 0.5 for a look-alike, over a searched area of scale 1."""
    model = type("M", (), {"p_bounded": lambda self, f: 0.6, "p": lambda self, f: 0.5})()
    look_alike = Pose2D(200.0, 0.0, 0.0)
    ev = integrity.Evidence({"x": 1.0}, ((look_alike, "coarse", {"x": 0.5}, -0.05),), "")
    corr = integrity.AreaCorrection(0.0, -2.0)
    monkeypatch.setattr(integrity, "load_model", lambda config, segmenter=None: model)
    monkeypatch.setattr(integrity, "evidence", lambda result, window: ev)
    monkeypatch.setattr(integrity, "best_pose", lambda result: Pose2D(0.0, 0.0, 0.0))
    monkeypatch.setattr(integrity, "load_area_correction", lambda config, segmenter=None: corr)
    monkeypatch.setattr(integrity, "load_hypothesis_correction", lambda config, segmenter=None: None)
    monkeypatch.setattr(integrity, "search_scale", lambda window: 1.0)
    r = integrity.assess(_Result(), None, None)
    # the answer 0.6 -> sigmoid(logit(0.6) - 2); the hypothesis min(0.5, 0.6) scaled to the 0.45 left, then
    # lowered the same way
    assert r.p_2m == pytest.approx(corr(0.6, 1.0)) and r.p_2m < 0.2
    (h,) = r.hypotheses
    assert h.p_2m == pytest.approx(corr(0.45, 1.0)) and h.p_2m <= r.p_2m


# --- on localized scenes ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def junction():
    from conftest import junction_window

    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.raster import render_query
    from bevclassic.stages import SensorInput

    pose, window, grid = junction_window()
    r = Localizer(resolve("fast")[1]).localize(SensorInput({}, {}, query=render_query(window, pose)), window, grid)
    assert r.ok and r.pose.distance(pose) < 1.0
    return pose, window, grid, r


def test_runners_up_far_below_the_answer_are_not_hypotheses(junction):
    """INT20: at the unique junction the local surface's slide runner-up scores ~0.29 below the answer and the
    flip ~0.77 below: more than HYPOTHESIS_GAP, so neither is listed."""
    from bevclassic.integrity.features import _local_features, local_surface

    pose, window, grid, r = junction
    ev = integrity.evidence(r, window)
    best = integrity.best_pose(r)
    _, local = _local_features(local_surface(r.query, window, best), best)
    gaps = {src: score - ev.features["local_peak"] for _, score, src in local}
    assert -0.5 < gaps["slide"] < -integrity.HYPOTHESIS_GAP  # a runner-up there is, and it is weak
    assert all(gap >= -integrity.HYPOTHESIS_GAP for *_, gap in ev.hypotheses)
    assert not any(src in ("slide", "flip") for _, src, _, _ in ev.hypotheses)


def test_a_far_look_alike_scoring_below_the_answer_gives_a_positive_coarse_gap(junction):
    """INT21: the lidar table weighs coarse_gap +0.44; its sign inverted, a look-alike scoring below the answer
    lowered p_2m. The junction's neighbourhood copied into the window without its walkways near the pose: the
    copy is still a coarse candidate within RIVAL_COARSE_GAP of the best, and it scores ~0.045 below."""
    from conftest import with_twin

    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.raster import CLASSES, MapRaster, render_query
    from bevclassic.stages import SensorInput

    pose, window, grid, _ = junction
    twin, twins = with_twin(pose, window)
    lay = twins.layers.copy()
    rc, cc = twins.frame.rowcol(np.array([[twin.x, twin.y]]))[0]
    lay[CLASSES.index("walkway"), rc - 40:rc + 40, cc - 40:cc + 40] = False
    poorer = MapRaster(lay, twins.classes, twins.frame)
    r = Localizer(resolve("fast", {"top_k": 1})[1]).localize(SensorInput({}, {}, query=render_query(poorer, pose)),
                                                            poorer, grid)
    assert r.pose.distance(pose) < 1.0
    ev = integrity.evidence(r, poorer)
    (coarse,) = [h for h in ev.hypotheses if h[1] == "coarse"]
    assert coarse[0].distance(twin) < 2.0
    assert ev.features["coarse_gap"] > 0.02
    assert ev.features["coarse_gap"] == pytest.approx(-coarse[3])


@pytest.mark.parametrize("preset, family", [("fusion", "lidar"), ("lidar", "lidar"), ("fast", "fast")])
def test_each_sensor_segmenter_takes_its_family_s_table(preset, family):
    """INT17 (closed at HEAD by test_session23; kept beside its kin): fusion's p_2m comes from the lidar table."""
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    assert integrity.family_of(LocalizerConfig.from_mapping(resolve(preset)[1])) == family
