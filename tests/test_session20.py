"""Session 20: the slide cap's constant is fitted with the p_2m table and read from it."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bevclassic import integrity
from bevclassic.errors import ConfigError
from _eval_modules import load_eval


def _rows(n: int, along_capped: float, capped_right: float, seed: int = 0):
    """Rows whose only evidence is along_m: most are uncapped (along 0.3 m, right 95 %), a fifth
    sit on a plateau of along_capped m, right with probability capped_right."""
    rng = np.random.default_rng(seed)
    X = np.zeros((n, len(integrity.FEATURES)))
    ia = integrity.FEATURES.index("along_m")
    capped = rng.random(n) < 0.2
    X[:, ia] = np.where(capped, along_capped, 0.3)
    y = np.where(capped, rng.random(n) < capped_right, rng.random(n) < 0.95).astype(float)
    p = np.where(capped, 0.9, 0.95)  # what an along-blind model would say
    return X, y, p


def test_fitted_cap_follows_how_often_plateau_answers_are_right():
    fit = load_eval("fit_p2m")
    # a 40 m plateau (along 11.5 m): the cap 4 / 40 = 0.1 ... 32 / 40 = 0.8
    X, y, p = _rows(4000, 40.0 / (2 * math.sqrt(3)), capped_right=0.1)
    strict, scores = fit.choose_slide_cap(p, y, X)
    assert strict == 4.0, scores
    X, y, p = _rows(4000, 40.0 / (2 * math.sqrt(3)), capped_right=0.6)
    mild, scores = fit.choose_slide_cap(p, y, X)
    # 0.6 of the plateau answers are right: the bound that gives them p near 0.6 is 24 m
    assert mild in (16.0, 24.0), scores
    # the same rows with no plateau at all: every constant ties, the strictest is kept
    X[:, integrity.FEATURES.index("along_m")] = 0.3
    tie, _ = fit.choose_slide_cap(p, y, X)
    assert tie == min(fit.SLIDE_CAP_GRID)


def test_table_carries_its_slide_cap_and_assess_uses_it():
    d = json.loads((integrity.CALIBRATION_DIR / "fast.json").read_text())
    m = integrity.P2MModel.from_dict(d)
    assert m.slide_cap_m == d["slide_cap_m"] == d["meta"]["cv"]["slide_cap_m"]
    feats = dict(zip(m.features, m.mean), along_m=20.0)  # a 69 m plateau
    assert integrity.slide_cap(feats, m.slide_cap_m) == pytest.approx(m.slide_cap_m / (2 * math.sqrt(3) * 20.0))
    # a table written before the constant was fitted keeps the old bound
    old = {k: v for k, v in d.items() if k != "slide_cap_m"}
    old["meta"] = dict(d["meta"], cv={k: v for k, v in d["meta"]["cv"].items() if k != "slide_cap_m"})
    assert integrity.P2MModel.from_dict(old).slide_cap_m == integrity.SLIDE_CAP_M
    round_trip = integrity.P2MModel.from_dict(json.loads(json.dumps(m.to_dict())))
    assert round_trip.slide_cap_m == m.slide_cap_m


@pytest.mark.parametrize("bad", [0, 0.1, -8, "eight", "8", True, float("nan"), float("inf"), None])
def test_bad_slide_cap_in_a_table_is_a_config_error(bad):
    d = json.loads((integrity.CALIBRATION_DIR / "fast.json").read_text())
    d["slide_cap_m"] = bad
    with pytest.raises(ConfigError, match=r"t\.json: slide_cap_m must be a number of metres >= 0\.5, got"):
        integrity.P2MModel.from_dict(d, where="t.json")


def test_localizer_bounds_p_2m_by_the_tables_own_slide_cap(tmp_path):
    """The same straight-road query scored with the committed table and with a copy whose only
    change is a strict slide cap: the copy's p_2m is held to that cap."""
    from test_trust import WINDOW, _localize, _straight_road_window

    from bevclassic.geometry import Pose2D

    window, pose = _straight_road_window(), Pose2D(262.0, 250.0, 0.0)
    _, r = _localize(window, pose)
    d = json.loads((integrity.CALIBRATION_DIR / "fast.json").read_text())
    d["slide_cap_m"] = d["meta"]["cv"]["slide_cap_m"] = 0.5
    strict = tmp_path / "strict.json"
    strict.write_text(json.dumps(d))
    _, s = _localize(window, pose, {"calibration": str(strict)})
    assert s.pose is not None and s.pose.distance(r.pose) < 1e-9  # the same answer
    bound = integrity.slide_cap(integrity.evidence(s, window).features, 0.5)
    assert bound < 0.1 < r.p_2m
    assert s.p_2m <= bound + 1e-9


@pytest.mark.parametrize("key", ["features", "mean", "coef", "intercept"])
def test_a_table_without_a_key_names_the_key(key):
    d = json.loads((integrity.CALIBRATION_DIR / "fast.json").read_text())
    del d[key]
    with pytest.raises(ConfigError, match=rf"t\.json: malformed p_2m table: no key '{key}'"):
        integrity.P2MModel.from_dict(d, where="t.json")


@pytest.mark.parametrize("value, ok", [(2.0, False), (-0.1, False), (1.0, True), (0.0, True)])
def test_camera_min_luminance_is_a_fraction(value, ok):
    """min_luminance is a mean RGB in [0, 1]: 2 made every camera pixel too dark, and the camera added
    nothing without a word (probe20)."""
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    over = {"segmenter": {"name": "camera", "options": {"ipm": {"min_luminance": value}}}}
    if ok:
        assert Localizer(resolve("fast", over)[1]).segmenter.config.ipm.min_luminance == value
    else:
        with pytest.raises(ConfigError, match="min_luminance"):
            resolve("fast", over)


def test_a_table_whose_slide_cap_disagrees_with_its_fit_record_is_refused():
    d = json.loads((integrity.CALIBRATION_DIR / "fast.json").read_text())
    d["slide_cap_m"] = d["meta"]["cv"]["slide_cap_m"] * 2  # edited by hand, the fit's record left
    with pytest.raises(ConfigError, match=r"t\.json: slide_cap_m 32 is not the fitted meta\.cv\.slide_cap_m 16"):
        integrity.P2MModel.from_dict(d, where="t.json")


def test_history_query_rasters_are_not_fused_into_a_bev_built_from_sensors(tmp_path):
    """A synthetic lidar dataset with history: its history frames are map-made query rasters. The query
    preset fuses them; the lidar preset, whose BEV comes from the sweep, must not (probe20: frames=3 lifted
    a lidar run from 66.7 to 100 % within 2 m by fusing them)."""
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=5, samples=1, level="clean", frames=3, sensors=("lidar",))
    ds = Dataset(tmp_path / "d")
    s = ds.samples[0]
    assert len(s.history) == 2 and s.sensors and s.sensors.get("lidar")
    fast = Localizer(resolve("fast", {"frames": 3})[1]).localize_sample(ds, s)
    lidar = Localizer(resolve("lidar", {"frames": 3})[1]).localize_sample(ds, s)
    assert fast.frames_used == 3
    # the lidar BEV is the same with frames 1 and 3: no history query raster went into it; the frames it
    # reports are its own sweeps (the sample's and its two sensors.lidar_history ones, session 21)
    single = Localizer(resolve("lidar")[1]).localize_sample(ds, s)
    np.testing.assert_array_equal(lidar.query.layers, single.query.layers)
    assert lidar.frames_used == single.frames_used == 3
