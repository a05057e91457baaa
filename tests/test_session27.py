"""Session 27, lead: each far look-alike hypothesis reads its own latest-frame gap (review26 #5)."""
from __future__ import annotations

import math
from types import SimpleNamespace as NS

import pytest

from bevclassic.geometry import Pose2D
from bevclassic.integrity import features as IF


def _stub(monkeypatch, rivals, peaks, latest_prep):
    monkeypatch.setattr(IF, "_coarse_rival_poses", lambda result, pose: rivals)
    monkeypatch.setattr(IF, "_peak_near", lambda prep, window, x, y, yaws, r: peaks[(prep, x, y)])
    monkeypatch.setattr(IF, "_prepared", lambda query, window, resolution=1.0: latest_prep)


def test_a_look_alike_that_is_not_the_best_rival_keeps_its_own_latest_frame_gap(monkeypatch):
    answer, a, b = Pose2D(0.0, 0.0, 0.0), Pose2D(100.0, 0.0, 0.0), Pose2D(-100.0, 0.0, 0.0)
    _stub(monkeypatch, [a, b], {
        ("Q", 100.0, 0.0): (0.78, a), ("Q", -100.0, 0.0): (0.75, b),
        ("L", 0.0, 0.0): (0.60, answer), ("L", 100.0, 0.0): (0.70, a), ("L", -100.0, 0.0): (0.50, b)}, "L")
    out, rivals = IF._rival_features(NS(latest="latest"), None, answer, "Q", 0.8)
    assert out["latest_gap"] == pytest.approx(-0.10)  # the answer against its best rival in the latest frame
    gaps = {p.x: g for p, _, _, g in rivals}
    # before, both read -out["latest_gap"] = +0.10: b looked as preferred by the latest frame as a
    assert gaps == {100.0: pytest.approx(0.10), -100.0: pytest.approx(-0.10)}


def test_with_one_frame_each_look_alike_s_latest_gap_is_its_own_coarse_gap(monkeypatch):
    answer, a, b = Pose2D(0.0, 0.0, 0.0), Pose2D(100.0, 0.0, 0.0), Pose2D(-100.0, 0.0, 0.0)
    _stub(monkeypatch, [a, b], {("Q", 100.0, 0.0): (0.78, a), ("Q", -100.0, 0.0): (0.75, b)}, None)
    out, rivals = IF._rival_features(NS(latest=None), None, answer, "Q", 0.8)
    assert out["latest_gap"] == out["coarse_gap"] == pytest.approx(0.02)
    assert {p.x: g for p, _, _, g in rivals} == {100.0: pytest.approx(-0.02), -100.0: pytest.approx(-0.05)}


def test_a_look_alike_the_latest_frame_did_not_score_reads_the_neutral_gap(monkeypatch):
    answer, a = Pose2D(0.0, 0.0, 0.0), Pose2D(100.0, 0.0, 0.0)
    _stub(monkeypatch, [a], {("Q", 100.0, 0.0): (0.78, a), ("L", 0.0, 0.0): (0.6, answer),
                             ("L", 100.0, 0.0): (float("nan"), a)}, "L")
    out, rivals = IF._rival_features(NS(latest="latest"), None, answer, "Q", 0.8)
    assert "latest_gap" not in out and rivals[0][3] is None


def test_a_history_behind_a_dead_end_drives_back_in_the_other_lane():
    """mut26: the frames before the U-turn kept the physical line, so they drove west in the eastbound lane."""
    import math
    import sys
    from pathlib import Path

    import numpy as np

    sys.path.insert(0, str(Path(__file__).parent))
    from test_mut26_synth import _road, _town

    from bevclassic.synth.poses import trajectory_back

    town = _town([_road([(x, 50.0) for x in range(0, 101)], 0, 1), _road([(x, 50.0) for x in range(100, 201)], 1, 2)],
                 [(0, 50), (100, 50), (200, 50)])
    # eastbound in its right-hand lane (south of the centre line), 20 m past the dead end at x = 0
    hist = trajectory_back(town, Pose2D(20.0, 48.25, 0.0), 8, 5.0, np.random.default_rng(0), heading_noise_deg=0)
    east = [h for h in hist if math.cos(h.yaw) > 0.5]
    west = [h for h in hist if math.cos(h.yaw) < -0.5]
    assert len(east) >= 3 and len(west) >= 3  # it came west down the road, turned round, drove east
    assert all(h.y == pytest.approx(48.25, abs=0.05) for h in east)
    assert all(h.y == pytest.approx(51.75, abs=0.05) for h in west)  # right of westward travel is north


# --- review27 --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("select", ["confidence", "ncc"])
def test_an_undefined_confidence_is_not_chosen_while_a_defined_one_is_ok(select):
    """review27 F8: under select 'ncc' the NaN-confidence alignment ranked first won, and the query was declined."""
    from conftest import junction_window

    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.raster import render_query
    from bevclassic.stages import Alignment, SensorInput

    pose, window, grid = junction_window()
    inputs = SensorInput({}, {}, query=render_query(window, pose))

    class FirstUndefined:
        def __init__(self):
            self.n = 0

        def align(self, query, window, grid, candidate):
            self.n += 1
            return Alignment(pose, True, "", float("nan") if self.n == 1 else 0.9)

    cfg = resolve("fast", {"calibration": "none", "select": select, "top_k": 3, "top_k_margin": 1.0})[1]
    loc = Localizer(cfg)
    loc.aligner = FirstUndefined()
    r = loc.localize(inputs, window, grid)
    assert len(r.aligned) == 3 and math.isnan(r.aligned[0].alignment.confidence)
    assert r.ok and r.chosen == 1 and r.pose.distance(pose) < 1e-6


def test_numpy_numbers_are_held_as_python_ones_whichever_way_a_config_is_built(tmp_path):
    """review27 F6: a config built directly took np.int64 and wrote no JSON; from_mapping refused what it took."""
    import json

    import numpy as np

    from bevclassic.errors import ConfigError
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.retrieval.pyramid import PyramidRetriever

    direct = LocalizerConfig(frames=np.int64(2), min_confidence=np.float32(0.25))
    mapped = LocalizerConfig.from_mapping({"frames": np.int64(2), "min_confidence": np.float32(0.25)})
    for cfg in (direct, mapped):
        assert type(cfg.frames) is int and cfg.frames == 2
        assert type(cfg.min_confidence) is float and cfg.min_confidence == 0.25
        json.dumps(cfg.resolved())
    assert direct.resolved() == mapped.resolved()
    assert type(PyramidRetriever.Config(coarse_rotations=np.int64(36)).coarse_rotations) is int
    for bad in ({"frames": np.bool_(True)}, {"frames": True}, {"min_confidence": np.bool_(False)}):
        with pytest.raises(ConfigError):
            LocalizerConfig(**bad)
        with pytest.raises(ConfigError):
            LocalizerConfig.from_mapping(bad)


@pytest.mark.parametrize("cls_name, good", [("HypothesisCorrection", {"intercept": -1.0, "slope": 0.5}),
                                            ("AreaCorrection", {"slope": -0.2, "shift": -1.0})])
def test_a_correction_file_s_wrong_field_is_a_config_error_naming_file_and_key(cls_name, good):
    """review27 F5: a non-mapping meta escaped as a bare TypeError; true and "1.5" were taken as numbers."""
    from bevclassic.errors import ConfigError
    from bevclassic.integrity import tables

    cls = getattr(tables, cls_name)
    assert cls.from_dict({**good, "meta": {"n": 1}}, where="c.json").meta == {"n": 1}
    first = next(iter(good))
    for bad, key in (({**good, "meta": 5}, "meta"), ({**good, "meta": "x"}, "meta"), ({**good, "meta": [1]}, "meta"),
                     ({**good, first: True}, first), ({**good, first: "1.5"}, first)):
        with pytest.raises(ConfigError, match=rf"c\.json: key '{key}'"):
            cls.from_dict(bad, where="c.json")
    with pytest.raises(ConfigError, match=r"c\.json: .*JSON object"):
        cls.from_dict([1, 2], where="c.json")


@pytest.mark.parametrize("family", ["fast", "lidar"])
def test_the_committed_hypotheses_recalibration_was_fitted_on_the_committed_table(family):
    """review27 F4: eval/fit_p2m.py rewrites <family>.json and nothing tied the recalibration beside it to it."""
    import hashlib
    import json

    from bevclassic.integrity import CALIBRATION_DIR

    meta = json.loads((CALIBRATION_DIR / f"{family}_hypotheses.json").read_text("utf-8"))["meta"]
    assert meta["table"] == f"{family}.json"
    assert meta["table_sha1"] == hashlib.sha1((CALIBRATION_DIR / f"{family}.json").read_bytes()).hexdigest()


def test_a_recalibration_fitted_on_another_table_is_refused_naming_both_files(tmp_path, monkeypatch):
    import json
    import shutil

    from bevclassic.errors import ConfigError
    from bevclassic.integrity import CALIBRATION_DIR, load_hypothesis_correction, tables
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    for name in ("fast.json", "fast_area.json", "fast_hypotheses.json"):
        shutil.copy(CALIBRATION_DIR / name, tmp_path / name)
    monkeypatch.setattr(tables, "CALIBRATION_DIR", tmp_path)
    cfg = LocalizerConfig.from_mapping(resolve("fast")[1])
    assert load_hypothesis_correction(cfg) is not None
    table = json.loads((tmp_path / "fast.json").read_text("utf-8"))
    table["intercept"] = float(table.get("intercept", 0.0)) + 0.5  # a refitted table
    (tmp_path / "fast.json").write_text(json.dumps(table, indent=1) + "\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"fast_hypotheses\.json: .*another version of .*fast\.json"):
        load_hypothesis_correction(cfg)


def test_a_preset_file_s_bad_option_for_one_of_auto_s_sensor_segmenters_is_refused_naming_the_file(tmp_path):
    """review27 F9: it passed resolve and presets --show; eval then failed naming neither the file nor auto."""
    import json

    from bevclassic.errors import ConfigError
    from bevclassic.presets import resolve

    f = tmp_path / "p.json"
    f.write_text(json.dumps({"segmenter": {"name": "auto", "options": {"lidar": {"bogus": 1}}}}), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"p\.json: segmenter\[auto\]\.lidar: unknown key 'bogus'"):
        resolve(f)
    with pytest.raises(ConfigError, match=r"segmenter\[auto\]\.camera"):
        resolve("fast", {"segmenter.options.camera.bogus": 1})
    # good options stay as given (auto builds only the segmenters a sample needs)
    _, cfg = resolve("fast", {"segmenter.options.lidar.max_history": 2})
    assert cfg["segmenter"]["options"]["lidar"] == {"max_history": 2}


def test_a_run_record_with_narrowed_channels_is_rerun_with_other_channels_as_its_preset_would_be(tmp_path):
    """review27 F1: the record's written-out place_noise (derived from its channels) was taken as the user's."""
    import json

    from bevclassic.presets import resolve

    _, mid = resolve("fast", {"retriever.options.channels": {"drivable_area": 1.0, "walkway": 0.5}})
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"preset": "fast", "localizer": mid, "dataset": "x"}), "utf-8")
    for channels in ({"walkway": 0.5}, {"walkway": 0.5, "divider": 1.0}, {"divider": 1.0, "stop_line": 1.0}):
        _, direct = resolve("fast", {"retriever.options.channels": channels})
        _, again = resolve(run, {"retriever.options.channels": channels})
        assert again["retriever"] == direct["retriever"]
    # a noise table the user wrote stays theirs
    own = {**mid["retriever"]["options"]["place_noise"]}
    key = next(iter(own))
    own[key] = [[2.0 * v for v in row] for row in own[key]]
    _, mine = resolve("fast", {"retriever.options.channels": {"drivable_area": 1.0, "walkway": 0.5},
                               "retriever.options.place_noise": own})
    (run / "config.json").write_text(json.dumps({"preset": "fast", "localizer": mine, "dataset": "x"}), "utf-8")
    _, kept = resolve(run, {"retriever.options.channels": {"drivable_area": 1.0, "walkway": 0.7}})
    assert kept["retriever"]["options"]["place_noise"] == mine["retriever"]["options"]["place_noise"]


def test_a_user_class_under_a_built_in_name_is_refused_at_its_register_however_early():
    """review27 F7: registered before the registry was first read, it replaced the built-in from the second look-up,
    and the first look-up's error told the user to rename the built-in."""
    import subprocess
    import sys

    code = '''
from bevclassic import registry
try:
    @registry.register("retriever", "pyramid")
    class Mine:
        from dataclasses import dataclass as _d
        @_d(frozen=True)
        class Config:
            pass
        def __init__(self, config):
            pass
    print("registered")
except ValueError as e:
    print("refused:", e)
for _ in range(2):
    print(registry.get("retriever", "pyramid").cls.__qualname__)
'''
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out[0].startswith("refused: retriever 'pyramid' is taken by bevclassic.retrieval.pyramid.PyramidRetriever")
    assert out[0].endswith("register __main__.Mine under another name")
    assert out[1:] == ["PyramidRetriever", "PyramidRetriever"]


def test_the_same_channels_in_another_order_are_another_index_not_one_refused(tmp_path):
    """review27 F2: the cache key sorted the channels, the index keeps their order: B was served A's index and
    every sample ended in 'index was built for channels ...'."""
    import json

    import bevclassic as bc
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=7, samples=3, level="noisy")
    _, a = resolve("fast", {"calibration": "none"})
    b = json.loads(json.dumps(a))
    b["retriever"]["options"]["channels"] = dict(reversed(list(a["retriever"]["options"]["channels"].items())))
    first = bc.evaluate(d, tmp_path / "a", config=a)
    second = bc.evaluate(d, tmp_path / "b", config=b)

    def poses(run):
        lines = (run / "predictions.jsonl").read_text("utf-8").splitlines()
        return {r["id"]: (r["ok"], r["pose"]) for r in map(json.loads, lines)}

    got_a, got_b = poses(tmp_path / "a"), poses(tmp_path / "b")
    assert all(ok for ok, _ in got_b.values()), got_b
    assert got_a.keys() == got_b.keys()
    for k in got_a:
        pa, pb = got_a[k][1], got_b[k][1]
        assert abs(pa["x"] - pb["x"]) < 1e-3 and abs(pa["y"] - pb["y"]) < 1e-3
    assert first.metrics and second.metrics


def _cameras_only_dataset(folder) -> str:
    """A one-sample synthetic dataset whose sample carries its cameras alone (``auto`` reads them); its id."""
    import json

    from bevclassic.synth import write_dataset

    write_dataset(folder, seed=8, samples=1, level="noisy", sensors=("camera",), town_size_m=500.0, window_m=500.0)
    path = folder / "samples.jsonl"
    lines = [json.loads(x) for x in path.read_text("utf-8").splitlines()]
    for x in lines:
        x.pop("query", None), x.pop("query_valid", None), x.pop("history", None)
    path.write_text("".join(json.dumps(x) + "\n" for x in lines), encoding="utf-8")
    return lines[0]["id"]


def test_localize_says_why_a_cameras_only_sample_is_unrated(tmp_path):
    """review27 F10: the line said UNRATED under auto, and the note that says why was missing."""
    import subprocess
    import sys

    sid = _cameras_only_dataset(tmp_path / "d")
    run = subprocess.run([sys.executable, "-m", "bevclassic", "localize", str(tmp_path / "d"), "--id", sid,
                          "--out", str(tmp_path / "b"), "-q"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "UNRATED" in run.stdout
    assert "note:" in run.stderr and "camera BEVs" in run.stderr


@pytest.mark.parametrize("script, args, words", [
    ("bench_retrieval.py", ["--seeds", "5-3", "--queries", "2", "--out", "-"], "empty range"),
    ("bench_retrieval.py", ["--seeds", "abc", "--out", "-"], "expected seeds"),
    ("bench_retrieval.py", ["--seeds", "1", "--queries", "0", "--out", "-"], "at least 1"),
    ("bench_speed.py", ["--dataset", "/nonexistent/d"], "bench_speed: "),
])
def test_a_bench_s_usage_error_is_a_message_not_a_table_or_a_traceback(script, args, words, tmp_path):
    """probe27 (found and left): an empty seed range wrote a table of the paper's rows; a typo was a traceback."""
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, str(here / "eval" / script), *args], capture_output=True, text=True,
                         cwd=tmp_path, env={**__import__("os").environ, "PYTHONPATH": str(here)})
    assert run.returncode != 0 and words in run.stderr and "Traceback" not in run.stderr, run.stderr


def test_a_preset_file_that_is_not_json_is_named_as_such(tmp_path):
    """probe27 (found and left): presets --show p.yaml said "unknown preset 'p.yaml'" of a file that exists."""
    from bevclassic.errors import ConfigError
    from bevclassic.presets import resolve

    f = tmp_path / "p.yaml"
    f.write_text("frames: 2\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"p\.yaml: a preset file is a JSON object .*\*\.json"):
        resolve(f)
    with pytest.raises(ConfigError, match="unknown preset 'fsat'.*did you mean"):
        resolve("fsat")


# --- review27 F12: fixes of session 26 that no test guarded ----------------------------------------------------
def test_assess_reads_the_hypotheses_recalibration_of_the_segmenter_that_made_the_bev(monkeypatch):
    """M1: without its segmenter a lidar BEV under auto got fast's recalibration."""
    from conftest import junction_window

    from bevclassic import integrity
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.raster import render_query
    from bevclassic.stages import SensorInput

    pose, window, grid = junction_window()
    loc = Localizer(resolve("fast")[1])
    r = loc.localize(SensorInput({}, {}, query=render_query(window, pose)), window, grid)
    asked = []
    real = integrity.load_hypothesis_correction
    monkeypatch.setattr(integrity, "load_hypothesis_correction",
                        lambda config, segmenter=None: asked.append(segmenter) or real(config, segmenter))
    integrity.assess(r, window, loc.config, "lidar")
    assert asked == ["lidar"]


def test_eval_says_how_many_samples_a_table_was_never_fitted_on(tmp_path):
    """M4: eval's 'N of M samples' note of camera BEVs rated by no table."""
    import json

    import bevclassic as bc

    _cameras_only_dataset(tmp_path / "d")
    run = bc.evaluate(tmp_path / "d", tmp_path / "r")
    note = json.loads((tmp_path / "r" / "metrics.json").read_text("utf-8"))["p_2m_uncalibrated"]
    assert note.startswith("1 of 1 sample") and "camera BEVs" in note, note
    assert run.metrics["p_2m_uncalibrated"] == note


def test_a_kept_window_is_read_again_when_only_the_map_s_sidecar_changed(tmp_path):
    """M5: the kept window's key holds the sidecar's signature: a map moved by its sidecar alone is the new map."""
    import json
    import os

    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=7, samples=1, level="clean", window_m=500.0)
    loc = Localizer(resolve("fast", {"calibration": "none"})[1])
    before = loc.localize_sample(Dataset(tmp_path / "d"), Dataset(tmp_path / "d").samples[0])
    side = next((tmp_path / "d" / "maps").glob("*.json"))
    meta = json.loads(side.read_text("utf-8"))
    x0, y0, x1, y1 = meta["bounds"]
    meta["bounds"] = [x0 - 10.0, y0, x1 - 10.0, y1]  # the same raster 10 m further west
    side.write_text(json.dumps(meta), encoding="utf-8")
    st = side.stat()
    os.utime(side, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    ds = Dataset(tmp_path / "d")
    after = loc.localize_sample(ds, ds.samples[0])
    assert before.ok and after.ok
    assert after.pose.x - before.pose.x == pytest.approx(-10.0, abs=0.6)
    assert after.pose.y == pytest.approx(before.pose.y, abs=0.6)


def test_a_bool_option_built_directly_takes_a_bool_only():
    """M9: a stage's bool field took anything."""
    from bevclassic.errors import ConfigError
    from bevclassic.retrieval.pyramid import PyramidRetriever

    for bad in (1, 0.0, "yes", None):
        with pytest.raises(ConfigError, match="coarse_subpixel"):
            PyramidRetriever.Config(coarse_subpixel=bad)
    assert PyramidRetriever.Config(coarse_subpixel=True).coarse_subpixel is True


def test_the_hypotheses_fit_scores_a_set_anew_when_the_table_changed(tmp_path, monkeypatch):
    """M11: a cached set is reused only for the same table (and code, spec and scripts)."""
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
    import fit_p2m_hypotheses as F

    from bevclassic import integrity
    from bevclassic.integrity import tables

    spec = ("noisy_s70", "synth", "noisy", 70, 40, 1)
    work = tmp_path / "w"
    calls = []
    monkeypatch.setattr(F, "build", lambda spec, data, work: calls.append(spec) or (_ for _ in ()).throw(
        RuntimeError("built")))
    # a cache written by this code for this table: served as it is
    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "fast.json").write_bytes((tables.CALIBRATION_DIR / "fast.json").read_bytes())
    monkeypatch.setattr(tables, "CALIBRATION_DIR", tmp_path / "cal")
    monkeypatch.setattr(integrity, "CALIBRATION_DIR", tmp_path / "cal")
    with pytest.raises(RuntimeError, match="built"):
        F._collect((spec, "fast", tmp_path, work))
    assert len(calls) == 1
    import hashlib

    table = (tmp_path / "cal" / "fast.json").read_bytes()
    here = Path(F.__file__).resolve().parent
    scripts = b"".join((here / n).read_bytes() for n in ("fit_p2m_hypotheses.py", "fit_p2m.py"))
    code = ":".join((F._code_hash(), hashlib.sha1(table).hexdigest()[:12],
                     hashlib.sha1(scripts + json.dumps(list(spec)).encode()).hexdigest()[:12]))
    cache = work / "hypotheses" / "fast_noisy_s70.json"
    cache.parent.mkdir(parents=True)
    cache.write_text(json.dumps({"set": "noisy_s70", "code": code, "hypotheses": [], "samples": 40}))
    assert F._collect((spec, "fast", tmp_path, work))["samples"] == 40 and len(calls) == 1
    # the table refitted: scored anew
    (tmp_path / "cal" / "fast.json").write_bytes(table.replace(b"\n", b"\n ", 1))
    with pytest.raises(RuntimeError, match="built"):
        F._collect((spec, "fast", tmp_path, work))
    # another spec of the set: scored anew
    (tmp_path / "cal" / "fast.json").write_bytes(table)
    with pytest.raises(RuntimeError, match="built"):
        F._collect(((*spec[:4], 80, 1), "fast", tmp_path, work))
    assert len(calls) == 3


def test_a_dataset_kept_across_its_map_regenerated_in_place_reads_the_new_map(tmp_path):
    """review27 F15: the Dataset served its old decoded map, and the index built from it was saved under the new
    files' key, so every later run in any process loaded the wrong index."""
    import cv2
    import numpy as np

    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "a", seed=7, samples=2, level="clean", town_size_m=500.0, window_m=500.0)
    cfg = resolve("fast", {"calibration": "none"})[1]
    ds = Dataset(tmp_path / "a")
    loc = Localizer(cfg)
    s = ds.samples[0]
    loc.localize_sample(ds, s)
    png = tmp_path / "a" / "maps" / "town.png"
    bits = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(png), np.ascontiguousarray(bits[::-1, ::-1]))  # regenerated in place, turned round
    again = loc.localize_sample(ds, s)  # the same Dataset object
    assert np.array_equal(ds.load_map(s.map).layers, Dataset(tmp_path / "a").load_map(s.map).layers)
    for cache in (tmp_path / "a").rglob("*.npz"):  # the index saved under the new key is the new map's
        cache.unlink()
    fresh = Localizer(cfg).localize_sample(Dataset(tmp_path / "a"), s)
    assert again.pose.distance(fresh.pose) < 1e-6 and again.score == pytest.approx(fresh.score, abs=1e-9)


def test_plugins_says_why_a_stage_lists_no_options():
    """review27 F13: a stage whose Config needs an option was listed as one without options, no word why."""
    import subprocess
    import sys

    code = '''
from dataclasses import dataclass
from bevclassic import registry
from bevclassic.cli import main

@registry.register("aligner", "needs-model")
class NeedsModel:
    """An aligner that needs its model file."""
    @dataclass(frozen=True)
    class Config:
        model_path: str
    def __init__(self, config):
        self.config = config
    def align(self, query, window, grid, candidate):
        raise NotImplementedError

main(["plugins"])
'''
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    lines = out.stdout.splitlines()
    i = next(k for k, line in enumerate(lines) if "needs-model" in line)
    assert "cannot be built without options" in lines[i + 1] and "model_path" in lines[i + 1], out.stdout


def test_the_descriptors_retriever_s_config_checks_its_channels_when_it_is_made():
    """tidy27 (found and left): an unknown channel failed only when the stage was built."""
    from bevclassic.errors import ConfigError
    from bevclassic.retrieval.descriptors import DescriptorRetriever

    for bad, words in (({"drivable": 1.0}, "drivable"), ({"drivable_area": -1.0}, "drivable_area"),
                       ({"drivable_area": 0.0}, "channels")):
        with pytest.raises(ConfigError, match=words):
            DescriptorRetriever.Config(channels=bad)
    with pytest.raises(ConfigError, match="stride_m"):
        DescriptorRetriever.Config(stride_m=1.3)


@pytest.mark.parametrize("quote", ["'", '"'])
def test_an_osm_file_with_an_editor_s_negative_ids_is_refused_naming_the_line(tmp_path, quote):
    """probe27 (found and left): JOSM's new elements (negative ids) were dropped without a word ("outside the
    extract"), or the file refused with libosmium's "Way IDs out of order"."""
    from bevclassic.errors import InputError
    from bevclassic.vector.osm import read_osm

    q = quote
    text = (f"<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6' generator='JOSM'>\n"
            f"  <node id={q}1{q} version='1' lat='60.17' lon='24.94' />\n"
            f"  <node id={q}2{q} version='1' lat='60.17' lon='24.945' />\n"
            f"  <node id={q}-1{q} action='modify' visible='true' lat='60.171' lon='24.94' />\n"
            f"  <node id={q}-2{q} action='modify' visible='true' lat='60.171' lon='24.945' />\n"
            f"  <way id={q}3{q} version='1'><nd ref='1' /><nd ref='2' /><tag k='highway' v='primary' /></way>\n"
            f"  <way id={q}-3{q} action='modify'><nd ref='-1' /><nd ref='-2' /><tag k='highway' v='primary' /></way>\n"
            "</osm>\n")
    f = tmp_path / "edited.osm"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match="negative id") as e:
        read_osm(f)
    assert e.value.line == 5 and e.value.key == "node -1"
    f.write_text(text.replace("-1", "11").replace("-2", "12").replace("-3", "13"), encoding="utf-8")
    assert len(read_osm(f).features) > 0  # the same file with the ids given positive is read


def test_synth_overwrite_removes_the_replaced_dataset_s_files_only(tmp_path):
    """probe27 (found and left): `synth --out d --overwrite` with fewer samples kept the old ones' query PNGs."""
    import os

    from bevclassic.dataset import Dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=7, samples=6, level="noisy", frames=2)
    mine = d / "queries" / "notes.txt"  # a file the old samples did not name: not the writer's to remove
    mine.write_text("mine", encoding="utf-8")
    outside = tmp_path / "source.png"
    outside.write_bytes(b"x")
    old = Dataset(d).samples[5].query  # named by the old samples, a link into the source data
    (d / old).unlink()
    os.symlink(outside, d / old)
    write_dataset(d, seed=1, samples=2, level="noisy", overwrite=True)
    ds = Dataset(d)
    named = {s.query for s in ds} | {s.query_valid for s in ds if s.query_valid} | {s.map for s in ds}
    left = {str(p.relative_to(d)) for p in (d / "queries").iterdir()} | {str(p.relative_to(d))
                                                                           for p in (d / "maps").iterdir()}
    assert left - named == {"queries/notes.txt", old, "maps/town.json"}
    assert outside.exists() and mine.read_text("utf-8") == "mine"
