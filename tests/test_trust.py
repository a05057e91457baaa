"""p_2m: the committed tables load and behave, the localizer fills p_2m and hypotheses on every
result (low with an along-road hypothesis on one straight road, high on a unique junction), and
broken evidence (NaN surface, empty query) is declined with p_2m 0."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bevclassic import integrity
from bevclassic.integrity import tables
from bevclassic.errors import ConfigError
from bevclassic.geometry import MapFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.localizer import Localizer, LocalizerConfig
from bevclassic.presets import resolve
from bevclassic.raster import CLASSES, MapRaster, render_query
from bevclassic.stages import Alignment, SensorInput


def _model(family: str) -> integrity.P2MModel:
    return tables._load(str(integrity.CALIBRATION_DIR / f"{family}.json"))


def _typical(model) -> dict:
    return dict(zip(model.features, model.mean))


@pytest.mark.parametrize("family", ["fast", "lidar"])
def test_table_loads_and_is_monotone_in_its_main_evidence(family):
    m = _model(family)
    assert m.features == integrity.FEATURES
    assert m.meta["command"].startswith("PYTHONPATH=. .venv/bin/python eval/fit_p2m.py")
    assert all(s["seed"] < 100 for s in m.meta["sets"])  # fitted on tuning seeds only
    base = _typical(m)
    # more margin against the runner-up along the road, against the flip and against other
    # refined hypotheses never lowers p_2m; a longer ridge along the heading never raises it
    for key, sign in (("slide_gap", 1), ("flip_gap", 1), ("rival_gap", 1), ("along_m", -1)):
        vals = np.linspace(base[key] - 2 * m.scale[m.features.index(key)],
                           base[key] + 2 * m.scale[m.features.index(key)], 9)
        ps = [m.p(dict(base, **{key: float(v)})) for v in vals]
        assert all(sign * (b - a) >= -1e-12 for a, b in zip(ps, ps[1:])), (key, ps)
    # a ridge along the road and ties everywhere (what one straight road gives) vs a unique peak
    lo = m.p(dict(base, slide_gap=0.0, flip_gap=0.0, rival_gap=0.0, level0_margin=0.0, coarse_margin=0.0,
                  along_m=12.0))
    hi = m.p(dict(base, slide_gap=0.3, flip_gap=0.5, rival_gap=0.2, level0_margin=0.4, coarse_margin=0.3,
                  along_m=0.3))
    assert lo < 0.5 < hi


def test_table_records_a_fit_that_reproduces():
    """Fitting the committed procedure on a fixed feature table gives the same model."""
    rng = np.random.default_rng(3)
    n = 400
    X = rng.normal(size=(n, len(integrity.FEATURES)))
    z = 2.5 * X[:, integrity.FEATURES.index("slide_gap")] - 1.5 * X[:, integrity.FEATURES.index("along_m")]
    y = (rng.random(n) < 1 / (1 + np.exp(-z))).astype(float)
    a = integrity.fit_model(X, y, l2=0.01)
    b = integrity.P2MModel.from_dict(json.loads(json.dumps(a.to_dict())))
    np.testing.assert_allclose(b.predict(X), a.predict(X))
    assert a.coef[integrity.FEATURES.index("slide_gap")] > 1.5
    assert a.coef[integrity.FEATURES.index("along_m")] < -0.8
    # cross-fitted isotonic recalibration: increasing, in [0, 1], calibrated in sample
    c = integrity.fit_model(X, y, l2=0.01, isotonic=a.predict(X))
    p = c.predict(X)
    assert np.all(np.diff(c.iso_y) >= 0) and p.min() >= 0 and p.max() <= 1
    assert abs(p.mean() - y.mean()) < 0.01


@pytest.mark.parametrize("family", ["fast", "lidar"])
def test_committed_table_is_the_fit_of_its_committed_rows(family):
    """eval/fit_p2m.py's model selection on the rows written beside the table gives the table."""
    from _eval_modules import load_eval

    fit = load_eval("fit_p2m")
    rows = json.loads((integrity.CALIBRATION_DIR / f"{family}_features.json").read_text())
    X, err = np.array(rows["rows"]), np.array(rows["errors_m"])
    committed = _model(family)
    refit, report = fit.select_and_fit(X, (err <= 2.0).astype(float), rows["groups"], {})
    assert report["l2"] == committed.meta["cv"]["l2"] and report["isotonic"] is committed.meta["cv"]["isotonic"]
    assert refit.slide_cap_m == committed.slide_cap_m == committed.meta["cv"]["slide_cap_m"]
    np.testing.assert_allclose(refit.coef, committed.coef, atol=1e-9)
    np.testing.assert_allclose(refit.predict(X), committed.predict(X), atol=1e-9)
    assert committed.meta["n"] == len(X)
    # and the table predicts as its JSON says, worked out here from the file alone: a refit and the committed
    # model that both skipped a step (the isotonic map, the clipping) would agree with each other
    d = json.loads((integrity.CALIBRATION_DIR / f"{family}.json").read_text())
    z = ((np.clip(X, d["range"]["lo"], d["range"]["hi"]) - d["mean"]) / d["scale"]) @ np.array(d["coef"]) \
        + d["intercept"]
    by_hand = 1.0 / (1.0 + np.exp(-z))
    if d["isotonic"] is not None:
        by_hand = np.interp(by_hand, d["isotonic"]["x"], d["isotonic"]["y"])
    np.testing.assert_allclose(committed.predict(X), by_hand, atol=1e-12)
    assert (d["isotonic"] is not None) == (family == "lidar")  # the lidar table's map is checked above


def test_malformed_table_is_a_config_error(tmp_path):
    bad = tmp_path / "t.json"
    bad.write_text('{"features": ["nope"], "mean": [0], "scale": [1], "coef": [1], "intercept": 0}')
    with pytest.raises(ConfigError, match="unknown features"):
        Localizer({"calibration": str(bad)})
    with pytest.raises(ConfigError, match="not found"):
        Localizer({"calibration": str(tmp_path / "missing.json")})
    with pytest.raises(ConfigError):
        LocalizerConfig.from_mapping({"accept_p_2m": 1.5})


# -- scenes --------------------------------------------------------------------------------
WINDOW = (0.0, 0.0, 500.0, 500.0)


def _straight_road_window() -> MapRaster:
    """One straight east-west road (drivable area, a solid divider) across the window."""
    frame = MapFrame(WINDOW, 0.5)
    layers = np.zeros((len(CLASSES),) + frame.shape, bool)
    h = frame.shape[0]
    rows = slice(h // 2 - 12, h // 2 + 12)  # 12 m wide
    layers[CLASSES.index("drivable_area"), rows] = True
    layers[CLASSES.index("divider"), h // 2 - 1:h // 2 + 1] = True
    return MapRaster(layers, CLASSES, frame)


def _localize(window, pose, config=None):
    loc = Localizer(resolve("fast", config or {})[1])
    q = render_query(window, pose)
    return loc, loc.localize(SensorInput({}, {}, query=q), window, SearchGrid(WINDOW, 10))


def test_straight_road_gets_low_p_2m_and_an_along_road_hypothesis():
    window = _straight_road_window()
    pose = Pose2D(262.0, 250.0, 0.0)
    _, r = _localize(window, pose)
    assert r.pose is not None
    assert r.p_2m < 0.3
    along = [h for h in r.hypotheses
             if abs(math.sin(h.pose.yaw - r.pose.yaw)) < 0.2 and abs(h.pose.y - r.pose.y) < 2.0
             and abs(h.pose.x - r.pose.x) > 2.0]
    assert along, r.hypotheses
    assert r.p_2m + sum(h.p_2m for h in r.hypotheses) <= 1.0 + integrity.SUM_TOLERANCE + 1e-3


@pytest.fixture(scope="module")
def junction():
    from conftest import junction_window

    return junction_window()


def test_unique_junction_gets_high_p_2m(junction):
    pose, window, grid = junction
    loc = Localizer(resolve("fast")[1])
    r = loc.localize(SensorInput({}, {}, query=render_query(window, pose)), window, grid)
    assert r.ok and r.pose.distance(pose) < 1.0
    assert r.p_2m >= 0.9
    assert 0.0 <= r.p_2m <= 1.0 and all(0.0 <= h.p_2m <= 1.0 for h in r.hypotheses)
    assert "integrity" in r.timings


# -- bad input ------------------------------------------------------------------------------
def test_empty_query_is_declined_with_p_2m_zero():
    window = _straight_road_window()
    q = render_query(window, Pose2D(250.0, 250.0, 0.0))
    empty = type(q)(np.zeros_like(q.layers), q.classes, q.frame, np.zeros(q.frame.shape, bool))
    loc = Localizer(resolve("fast")[1])
    r = loc.localize(SensorInput({}, {}, query=empty), window, SearchGrid(WINDOW, 10))
    assert not r.ok and r.reason and r.p_2m == 0.0 and r.hypotheses == ()


class _NaNAligner:
    """An aligner whose score surface came out NaN (a broken map or kernel)."""

    def align(self, query, window, grid, candidate):
        surf = np.full((10, 10), np.nan)
        return Alignment(Pose2D(250.0, 250.0, 0.0), True, "", 0.9, 0, None,
                         {"level0_best_surface": surf, "level0_best": float("nan"), "level0_second": 0.1})


def test_nan_score_surface_is_declined_with_p_2m_zero():
    window = _straight_road_window()
    loc = Localizer(resolve("fast")[1])
    loc.aligner = _NaNAligner()
    r = loc.localize(SensorInput({}, {}, query=render_query(window, Pose2D(250.0, 250.0, 0.0))),
                     window, SearchGrid(WINDOW, 10))
    assert not r.ok and r.pose is None and "NaN" in r.reason and r.p_2m == 0.0


def test_lidar_like_straight_road_is_not_a_confident_single_pose():
    """A range-limited (lidar-like) view of one straight road, scored with the lidar table."""
    window = _straight_road_window()
    pose = Pose2D(262.0, 250.0, 0.0)
    q = render_query(window, pose)
    rr, cc = np.mgrid[:q.frame.shape[0], :q.frame.shape[1]]
    centre = (q.frame.shape[0] - 1) / 2
    seen = np.hypot(rr - centre, cc - centre) * q.frame.resolution <= 35.0
    q = type(q)(q.layers * seen[None], q.classes, q.frame, seen)
    cfg = resolve("fast", {"calibration": str(integrity.CALIBRATION_DIR / "lidar.json")})[1]
    r = Localizer(cfg).localize(SensorInput({}, {}, query=q), window, SearchGrid(WINDOW, 10))
    assert r.pose is not None and r.p_2m < 0.5
    assert any(abs(h.pose.y - r.pose.y) < 2.0 and abs(h.pose.x - r.pose.x) > 2.0 for h in r.hypotheses)


def test_localize_prints_accept_or_reject_at_the_preset_threshold(tmp_path, capsys):
    from bevclassic.cli import main
    from test_pipeline import make_planted_dataset

    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=2, seed=11)
    # the planted retriever, the correlation aligner; the fast table by path (the user's own claim that it
    # holds: auto would call a retriever the tables never saw unrated)
    planted = ["--set", "retriever.name=test-planted", "--set", "aligner.name=correlation",
               "--set", f"calibration={integrity.CALIBRATION_DIR / 'fast.json'}"]
    for threshold, word in ((0.0, "ACCEPT"), (1.0, "REJECT")):
        out = tmp_path / f"b{threshold}"
        assert main(["localize", str(ds), "--id", "s000", "--out", str(out), *planted,
                     "--set", f"accept_p_2m={threshold}"]) == 0
        printed = capsys.readouterr().out
        b = json.loads((out / "bundle.json").read_text())
        assert 0.0 <= b["p_2m"] < 1.0 and b["accept"] is (word == "ACCEPT")
        assert f"  {word}    p_2m {b['p_2m']:.3f}" in printed and "best hypothesis" in printed
        assert isinstance(b["hypotheses"], list) and (out / "composite.png").is_file()


def test_localize_without_a_p_2m_says_so(tmp_path, capsys):
    """calibration none estimates no p_2m: localize prints UNRATED, not "REJECT p_2m 0.000" (a confident
    rejection); an aligner the tables were not fitted for (ORB, here the planted one) is UNRATED too, with
    its p_2m marked not calibrated and the reason (no threshold on such a p_2m means anything)."""
    from bevclassic.cli import main
    from test_pipeline import make_planted_dataset

    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=2, seed=11)
    planted = ["--set", "retriever.name=test-planted", "--set", "aligner.name=test-planted"]
    assert main(["localize", str(ds), "--id", "s000", "--out", str(tmp_path / "a"), *planted,
                 "--set", "calibration=none", "-q"]) == 0
    assert capsys.readouterr().out.strip() == "s000: UNRATED no p_2m (calibration none)"
    b = json.loads((tmp_path / "a" / "bundle.json").read_text())
    assert b["p_2m"] is None and b["accept"] is None  # not 0.0 / false: nothing was estimated
    assert main(["localize", str(ds), "--id", "s000", "--out", str(tmp_path / "b"), *planted]) == 0
    printed = capsys.readouterr().out
    assert "UNRATED" in printed and "ACCEPT" not in printed and "REJECT" not in printed
    assert "(not calibrated)" in printed and "aligner 'test-planted'" in printed
    b = json.loads((tmp_path / "b" / "bundle.json").read_text())
    assert isinstance(b["p_2m"], float) and b["accept"] is None  # written, but no decision on it
    assert main(["localize", str(ds), "--id", "s000", "--out", str(tmp_path / "c"), *planted, "-q"]) == 0
    cap = capsys.readouterr()  # the grep-able line stays one line; the note goes to stderr
    assert cap.out.count("\n") == 1 and "aligner 'test-planted'" in cap.err
    assert cap.out.startswith("s000: UNRATED p_2m ") and cap.out.strip().endswith("(not calibrated)")


# -- far look-alikes and the latest frame ---------------------------------------------------
@pytest.fixture(scope="module")
def twin_junction(junction):
    """The junction's window with its neighbourhood copied 170-230 m away: two identical places."""
    from conftest import with_twin

    pose, window, grid = junction
    twin, twins = with_twin(pose, window)
    return pose, twin, twins, grid


def test_a_far_look_alike_caps_p_2m_whether_or_not_its_block_was_aligned(twin_junction):
    """top_k 1 aligns one block; the coarse candidates' twin, scored like the answer, ties it. With fast's
    top_k (the twin's block aligned as well, on a coarse margin this small) the tie holds the same way."""
    pose, twin, window, grid = twin_junction
    assert render_query(window, twin).layers.tobytes() == render_query(window, pose).layers.tobytes()
    for overrides, aligned in (({"top_k": 1}, 1), ({}, 2)):
        loc = Localizer(resolve("fast", overrides)[1])
        r = loc.localize(SensorInput({}, {}, query=render_query(window, pose)), window, grid)
        assert r.ok and len(r.aligned) >= aligned and (len(r.aligned) == 1) == (aligned == 1)
        _twin_caps(r, pose, twin, window)


def _twin_caps(r, pose, twin, window):
    answer, other = (pose, twin) if r.pose.distance(pose) < r.pose.distance(twin) else (twin, pose)
    assert r.pose.distance(answer) < 1.0
    feats = integrity.evidence(r, window).features
    assert abs(feats["coarse_gap"]) <= integrity.TIE_GAP
    assert r.p_2m <= 0.5 + 1e-9
    assert any(h.pose.distance(other) < 2.0 for h in r.hypotheses), (other, r.hypotheses)


def test_latest_frame_is_kept_and_its_disagreement_is_measured(junction):
    """With history fused, ``latest`` is the current frame; scored at the answer it agrees
    (latest_drop ~ 0); a current frame seen 30 m away does not, and p_2m falls."""
    from dataclasses import replace as dc_replace

    pose, window, grid = junction
    q = render_query(window, pose)
    loc = Localizer(resolve("fast", {"frames": 2})[1])
    r = loc.localize(SensorInput({}, {}, query=q), window, grid, history=[(q, Pose2D(0.0, 0.0, 0.0))])
    assert r.frames_used == 2 and r.latest is not None and r.pose.distance(pose) < 1.0
    agree = integrity.evidence(r, window).features
    assert abs(agree["latest_drop"]) < 0.05
    moved = dc_replace(r, latest=render_query(window, Pose2D(pose.x + 30.0, pose.y, pose.yaw)))
    disagree = integrity.evidence(moved, window).features
    assert disagree["latest_drop"] > agree["latest_drop"] + 0.2
    model = integrity.load_model(loc.config)
    assert model.p(disagree) < model.p(agree)
    # one frame: the latest frame is the query, so it agrees by definition
    one = Localizer(resolve("fast")[1]).localize(SensorInput({}, {}, query=q), window, grid)
    f1 = integrity.evidence(one, window).features
    same = integrity.evidence(dc_replace(one, latest=one.query), window).features
    assert one.latest is None and abs(same["latest_drop"]) < 0.05
    assert abs(f1["latest_drop"] - same["latest_drop"]) < 0.05


# -- whole-map searches: the area correction ------------------------------------------------
def test_area_correction_keeps_windows_and_only_lowers_p_over_a_city():
    corr = tables._load_area(str(integrity.CALIBRATION_DIR / "fast_area.json"))
    assert corr is not None and corr.meta.get("n", 0) >= 100  # fitted on whole-map tuning queries
    window = MapRaster(np.zeros((len(CLASSES), 8, 8), bool), CLASSES, MapFrame(WINDOW, 62.5))
    city = MapRaster(np.zeros((len(CLASSES), 8, 8), bool), CLASSES, MapFrame((0.0, 0.0, 5000.0, 5000.0), 625.0))
    assert integrity.search_scale(window) == 0.0
    assert integrity.search_scale(city) == pytest.approx(math.log10(25.0 / 0.5))
    ps = np.linspace(0.0, 1.0, 101)
    lowered = [corr(float(p), integrity.search_scale(city)) for p in ps]
    assert [corr(float(p), 0.0) for p in ps] == list(ps)  # a window keeps the table's p_2m
    assert all(a <= p + 1e-12 for a, p in zip(lowered, ps))  # never raised
    # never raised by any fit: the committed shift is negative, so the line above holds by its sign alone
    raising = integrity.AreaCorrection(corr.slope, abs(corr.shift) + 1.0)
    assert raising(0.5, integrity.search_scale(city)) == 0.5  # its sigmoid there is above 0.5: the min holds it
    assert all(raising(float(p), integrity.search_scale(city)) <= p + 1e-12 for p in ps)
    assert all(b >= a - 1e-12 for a, b in zip(lowered, lowered[1:]))  # monotone: hypotheses stay below
    # a city-wide search of a fix the table calls sure is less sure: a 25 km2 map holds look-alikes
    # a 500 m window does not
    assert corr(0.99, integrity.search_scale(city)) < 0.99
    # the committed fit did what it is for on its own tuning rows: better calibrated, and no more
    # sure-and-wrong poses than the window table alone gave them (a weaker or stale correction fails)
    before, after = corr.meta["tuning_before"], corr.meta["tuning_after"]
    assert after["ece"] < before["ece"] and after["sure_wrong"] <= before["sure_wrong"]
    assert after["prec90"] >= before["prec90"]


def test_whole_map_search_lowers_p_2m_and_a_window_does_not(junction):
    from bevclassic.synth import make_town

    pose, window, grid = junction
    table = str(integrity.CALIBRATION_DIR / "fast.json")  # a table by path: no area correction
    q = SensorInput({}, {}, query=render_query(window, pose))
    auto, plain = (Localizer(resolve("fast", {"calibration": c})[1]) for c in ("auto", table))
    assert auto.localize(q, window, grid).p_2m == plain.localize(q, window, grid).p_2m
    town = make_town(41, size_m=600.0).map  # the junction's town, 0.36 km2: still window-sized
    big = MapRaster(np.pad(town.layers, ((0, 0), (0, 1000), (0, 1000))), town.classes,
                    MapFrame((town.frame.bounds[0], town.frame.bounds[1] - 500.0, town.frame.bounds[2] + 500.0,
                              town.frame.bounds[3]), town.frame.resolution))
    whole = SearchGrid(big.frame.bounds, 20)
    r_auto, r_plain = auto.localize(q, big, whole), plain.localize(q, big, whole)
    assert r_auto.pose.distance(pose) < 1.0 and r_plain.pose.distance(pose) < 1.0
    assert r_plain.p_2m >= 0.9 and r_auto.p_2m < r_plain.p_2m
    assert all(0.0 <= h.p_2m <= r_auto.p_2m for h in r_auto.hypotheses)


def test_malformed_area_correction_is_a_config_error(tmp_path):
    for text in ('{"slope": "x", "shift": 0}', '{"shift": 0}', '{"slope": NaN, "shift": 0}', '{"slope": 0,'):
        bad = tmp_path / "a.json"
        bad.write_text(text)
        tables._load_area.cache_clear()
        with pytest.raises(ConfigError):
            tables._load_area(str(bad))
    tables._load_area.cache_clear()
    assert tables._load_area(str(tmp_path / "missing.json")) is None


def test_eval_says_when_its_p_2m_is_not_calibrated(tmp_path):
    """The committed tables are fitted on the correlation aligner's evidence: a run of the paper's
    ORB baseline writes p_2m from the coarse and query features alone, so metrics.json and report.md
    say its integrity metrics describe an uncalibrated score; a `fast` run says nothing of the kind."""
    from bevclassic.evaluation import evaluate, run_summary
    from bevclassic.presets import resolve
    from bevclassic.report import compare_notes
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=7, samples=3, level="noisy", town_size_m=500.0)
    for preset, flagged in (("paper-orb", True), ("fast", False)):
        out = tmp_path / preset
        evaluate(tmp_path / "d", out, resolve(preset)[1], label=preset, plots=False)
        metrics = json.loads((out / "metrics.json").read_text())
        report = (out / "report.md").read_text()
        assert metrics["splits"]["overall"]["integrity"]
        assert ("p_2m_uncalibrated" in metrics) is flagged, preset
        assert ("not calibrated for this aligner" in report) is flagged and ("aligner 'orb'" in report) is flagged
        # the terminal table, eval --json's results and eval-compare say it too (review18b)
        rows = dict(run_summary(metrics))
        assert rows["p_2m ECE"].endswith("(not calibrated)") is flagged
    notes = compare_notes([(p, json.loads((tmp_path / p / "metrics.json").read_text()), {"dataset": "d"})
                           for p in ("paper-orb", "fast")])
    assert len(notes) == 1 and "p_2m of paper-orb is not calibrated" in notes[0]
