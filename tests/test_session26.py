"""Session 26, lead: the benchmarks' processes set up as the command line sets up its own."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

EVAL = Path(__file__).resolve().parents[1] / "eval"


def test_every_eval_script_that_localizes_in_its_process_sets_it_up_like_the_command_line():
    # bench_speed's worker runs in trees older than bevclassic._malloc and sets the thresholds itself
    localizes = re.compile(r"\bevaluate\(|\bLocalizer\(|\.localize\(")
    missing = sorted(p.name for p in EVAL.glob("*.py")
                     if p.name not in ("_common.py", "bench_speed.py") and localizes.search(p.read_text("utf-8"))
                     and "setup_process()" not in p.read_text("utf-8"))
    assert missing == []


def test_setup_process_fixes_the_malloc_thresholds_and_one_opencv_thread():
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import _common, cv2, bevclassic._malloc as m; "
            "assert not m._set; _common.setup_process(); print(m._set, cv2.getNumThreads())")
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", code, str(EVAL)], capture_output=True, text=True, env=env,
                         check=True).stdout.split()
    assert out == ["True", "1"]


# --- the hypotheses' p_2m recalibrated (integrity.HypothesisCorrection) ------------------------------------------
def test_the_hypotheses_recalibration_is_a_monotone_logistic_of_the_tables_p():
    import math

    import pytest

    from bevclassic.integrity import HypothesisCorrection

    same = HypothesisCorrection(0.0, 1.0)
    assert same(0.2) == pytest.approx(0.2) and same(0.0) == 0.0
    down = HypothesisCorrection(-1.5, 0.8)
    # by hand: logit(0.2) = -1.3863; -1.5 + 0.8 * -1.3863 = -2.6090; sigmoid = 0.0685
    assert down(0.2) == pytest.approx(1.0 / (1.0 + math.exp(2.6090355)), abs=1e-6)
    ps = [0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.9, 1.0]
    qs = [down(p) for p in ps]
    assert qs == sorted(qs) and all(q < p for p, q in zip(ps, qs))


def test_a_hypotheses_recalibration_without_numbers_or_not_monotone_is_refused():
    import pytest

    from bevclassic.errors import ConfigError
    from bevclassic.integrity import HypothesisCorrection

    for bad, what in (({"intercept": 0.0}, "slope"), ({"intercept": "x", "slope": 1.0}, "intercept"),
                      ({"intercept": 0.0, "slope": -0.5}, "monotone"), ({"intercept": float("nan"), "slope": 1.0},
                                                                         "finite")):
        with pytest.raises(ConfigError, match=what):
            HypothesisCorrection.from_dict(bad, where="t.json")
    c = HypothesisCorrection.from_dict({"intercept": -1.0, "slope": 0.9, "meta": {"n": 3}})
    assert (c.intercept, c.slope, c.meta) == (-1.0, 0.9, {"n": 3})
    assert HypothesisCorrection.from_dict(c.to_dict()) == c


def test_assess_recalibrates_the_hypotheses_and_keeps_them_below_their_answer(monkeypatch):
    """The table says 0.6 for the answer and 0.5 and 0.3 for two look-alikes (neither ties it): the hypotheses
    are min(recalibrated p, the answer's), in their order; the answer is untouched."""
    from dataclasses import dataclass

    import pytest

    from bevclassic import integrity
    from bevclassic.geometry import Pose2D

    @dataclass(frozen=True)
    class Result:
        p_2m: float = 0.0
        hypotheses: tuple = ()

    ps = {"a": 0.5, "b": 0.3}
    model = type("M", (), {"p_bounded": lambda self, f: 0.6, "p": lambda self, f: ps[f["k"]]})()
    ev = integrity.Evidence({"x": 1.0}, ((Pose2D(200.0, 0.0, 0.0), "coarse", {"k": "a"}, -0.05),
                                         (Pose2D(0.0, 90.0, 0.0), "slide", {"k": "b"}, -0.08)), "")
    corr = integrity.HypothesisCorrection(-1.0, 0.8)
    monkeypatch.setattr(integrity, "load_model", lambda config, segmenter=None: model)
    monkeypatch.setattr(integrity, "evidence", lambda result, window: ev)
    monkeypatch.setattr(integrity, "best_pose", lambda result: Pose2D(0.0, 0.0, 0.0))
    monkeypatch.setattr(integrity, "load_area_correction", lambda config, segmenter=None: None)
    monkeypatch.setattr(integrity, "load_hypothesis_correction", lambda config, segmenter=None: corr)
    r = integrity.assess(Result(), None, None)
    assert r.p_2m == 0.6
    # _coherent: min(0.5, 0.6) and 0.3 sum to 0.8 > the 0.45 left: both scaled by 0.45 / 0.8, then recalibrated
    assert [h.p_2m for h in r.hypotheses] == pytest.approx([corr(0.5 * 0.45 / 0.8), corr(0.3 * 0.45 / 0.8)])
    assert r.hypotheses[0].p_2m > r.hypotheses[1].p_2m and r.hypotheses[0].p_2m < 0.6
    high = integrity.HypothesisCorrection(5.0, 1.0)  # one that would lift a hypothesis above its answer
    monkeypatch.setattr(integrity, "load_hypothesis_correction", lambda config, segmenter=None: high)
    assert [h.p_2m for h in integrity.assess(Result(), None, None).hypotheses] == [0.6, 0.6]


def test_the_committed_recalibrations_sit_beside_their_tables_and_a_table_by_path_has_none():
    from dataclasses import replace

    from bevclassic import integrity
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    cfg = LocalizerConfig.from_mapping(resolve("fast")[1])
    for seg, fam in ((None, "fast"), ("lidar", "lidar")):
        corr = integrity.load_hypothesis_correction(cfg, seg)
        assert corr is not None and corr.meta["family"] == fam and corr.meta["table"] == f"{fam}.json"
        assert corr(0.2) < 0.2  # the table rates a runner-up too likely, on every family's tuning data
        assert all(s["seed"] < 100 for s in corr.meta["sets"])  # tuning seeds only
    by_path = replace(cfg, calibration=str(integrity.CALIBRATION_DIR / "fast.json"))
    assert integrity.load_hypothesis_correction(by_path) is None


# --- review26 #1: a Localizer kept across datasets naming one relative map path ------------------------------------
def test_a_localizer_kept_across_datasets_with_one_map_name_localizes_in_each_ones_map(tmp_path):
    import shutil

    import cv2
    import numpy as np

    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "a", seed=7, samples=1, level="clean", town_size_m=500.0, window_m=500.0)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    png = tmp_path / "b" / "maps" / "town.png"
    bits = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(png), np.ascontiguousarray(bits[::-1, ::-1]))  # another map of the same size and name
    cfg = resolve("fast", {"calibration": "none"})[1]
    a, b = Dataset(tmp_path / "a"), Dataset(tmp_path / "b")
    kept = Localizer(cfg)
    ra = kept.localize_sample(a, a.samples[0])
    rb = kept.localize_sample(b, b.samples[0])
    fresh = Localizer(cfg).localize_sample(b, b.samples[0])
    assert ra.pose.distance(a.samples[0].pose) < 1.0
    assert rb.pose == fresh.pose and rb.score == fresh.score
    assert rb.pose.distance(ra.pose) > 50.0  # the turned map puts the same query elsewhere
    # and the first dataset's map rewritten in place (a folder regenerated): read again
    png_a = tmp_path / "a" / "maps" / "town.png"
    shutil.copyfile(png, png_a)
    again = kept.localize_sample(Dataset(tmp_path / "a"), a.samples[0])
    assert again.pose == fresh.pose


# --- review26 #6 / #13: a malformed p_2m table is refused when it is loaded ------------------------------------------
def test_a_p2m_table_with_numbers_that_cannot_give_a_probability_is_refused_naming_the_key():
    import copy
    import json

    import pytest

    from bevclassic.errors import ConfigError
    from bevclassic.integrity import CALIBRATION_DIR, P2MModel

    good = json.loads((CALIBRATION_DIR / "lidar.json").read_text())  # the one with an isotonic map
    P2MModel.from_dict(good)

    def edited(path, value):
        d = copy.deepcopy(good)
        *head, last = path
        node = d
        for part in head:
            node = node[part]
        node[last] = value(node[last]) if callable(value) else value
        return d

    cases = [((("coef", 0),), float("nan"), "coef"), ((("scale", 1),), 0.0, "scale"),
             ((("range", "lo"),), lambda v: v[:3], "range.lo"), ((("intercept",),), float("inf"), "intercept"),
             ((("features",),), lambda v: v[:-1] + v[:1], "twice"),
             ((("isotonic", "y"),), lambda v: v[:-1], "isotonic"),
             ((("isotonic", "y", -1),), 5.0, "isotonic"), ((("isotonic", "x"),), lambda v: v[::-1], "isotonic"),
             ((("missing", "rival_gap"),), 0.9, "missing.rival_gap")]
    for (path,), value, what in cases:
        d = edited(path, value)
        with pytest.raises(ConfigError, match=what.replace(".", r"\.")):
            P2MModel.from_dict(d, where="t.json")


# --- review26 #8: an aligner's confidence ---------------------------------------------------------------------------
def _one_road_case():
    from conftest import junction_window

    from bevclassic.raster import render_query
    from bevclassic.stages import SensorInput

    pose, window, grid = junction_window()
    return pose, window, grid, SensorInput({}, {}, query=render_query(window, pose))


class _FixedAligner:
    def __init__(self, confidence):
        self.confidence = confidence

    def align(self, query, window, grid, candidate):
        from bevclassic.geometry import Pose2D
        from bevclassic.stages import Alignment

        return Alignment(Pose2D(300.0, 800.0, 0.0), True, "", self.confidence)


def test_an_aligner_confidence_outside_0_1_is_refused_naming_the_aligner_and_nan_is_declined():
    import pytest

    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.stages import InvalidResultError

    pose, window, grid, inputs = _one_road_case()
    loc = Localizer(resolve("fast", {"min_confidence": 0.5, "calibration": "none"})[1])
    for bad in (7.5, -0.1, float("inf"), "0.9", True):
        loc.aligner = _FixedAligner(bad)
        with pytest.raises(InvalidResultError, match="aligner 'correlation': Alignment.confidence"):
            loc.localize(inputs, window, grid)
    loc.aligner = _FixedAligner(float("nan"))  # was an ok pose whatever min_confidence said
    r = loc.localize(inputs, window, grid)
    assert not r.ok and r.pose is None and "confidence is undefined (NaN)" in r.reason
    loc.aligner = _FixedAligner(0.75)
    r = loc.localize(inputs, window, grid)
    assert r.ok and r.confidence == 0.75


# --- review26 #12, #28: the calibration path a run records; a falsy non-mapping config ------------------------------
def test_a_table_given_by_a_relative_path_is_recorded_absolute(tmp_path, monkeypatch):
    import json

    from bevclassic.integrity import CALIBRATION_DIR
    from bevclassic.localizer import LocalizerConfig

    (tmp_path / "mytable.json").write_text((CALIBRATION_DIR / "fast.json").read_text())
    monkeypatch.chdir(tmp_path)
    cfg = LocalizerConfig.from_mapping({"calibration": "mytable.json"})
    assert cfg.calibration == str(tmp_path / "mytable.json")
    monkeypatch.chdir("/")
    again = LocalizerConfig.from_mapping(json.loads(json.dumps(cfg.to_mapping())))  # a run's record, elsewhere
    assert again.calibration == str(tmp_path / "mytable.json")
    assert LocalizerConfig.from_mapping({"calibration": "none"}).calibration == "none"


def test_a_localizer_config_that_is_not_a_mapping_is_refused_even_when_empty():
    import pytest

    from bevclassic.errors import ConfigError
    from bevclassic.localizer import LocalizerConfig

    for bad in ([], 0, False, ()):
        with pytest.raises(ConfigError, match="expected a mapping"):
            LocalizerConfig.from_mapping(bad)
    assert LocalizerConfig.from_mapping(None) == LocalizerConfig()


# --- a camera simulation keyed by id(town): a freed town's id taken by the next (flaky IndexError under xdist) ------
def test_a_towns_camera_appearance_is_never_served_to_another_town_that_took_its_id(monkeypatch):
    from bevclassic.camera import simulate
    from bevclassic.synth import make_town

    cfg = simulate.SimCameraConfig()
    big, small = make_town(41, size_m=600.0), make_town(42, size_m=300.0)
    monkeypatch.setattr(simulate, "_CACHE", {})
    monkeypatch.setattr(simulate, "id", lambda obj: 7, raising=False)  # what CPython does with a freed object's id
    assert simulate._appearance(big, cfg)["albedo"].shape[:2] == big.frame.shape
    assert simulate._appearance(small, cfg)["albedo"].shape[:2] == small.frame.shape
    assert simulate._appearance(small, cfg) is simulate._appearance(small, cfg)  # still cached for one town


# --- review26 #24: bc.localize with a preset that builds its BEV from sensors ---------------------------------------
def test_localizing_a_query_raster_with_a_sensor_segmenter_is_refused_before_the_maps_index(monkeypatch):
    import pytest

    import bevclassic.mapindex as MI
    from bevclassic.errors import InputError
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    pose, window, grid, inputs = _one_road_case()
    built = []
    monkeypatch.setattr(MI, "build_index", lambda *a, **k: built.append(1))
    for preset in ("lidar", "fusion"):
        loc = Localizer(resolve(preset)[1])
        with pytest.raises(InputError, match=f"the '{loc.config.segmenter.name}' segmenter needs sensors.lidar.*"
                                             "these inputs give a query raster"):
            loc.localize_map(inputs, window, grid)
    assert built == []  # was 5 s of a map index on the demo town, then the error


# --- review26 #4, #27: the resolved config a run records holds every stage option -----------------------------------
def test_a_resolved_config_writes_out_every_stage_option_and_reads_back_the_same():
    from bevclassic import registry
    from bevclassic.config import to_mapping
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    _, cfg = resolve("fast")
    for kind in ("retriever", "aligner"):
        defaults = to_mapping(registry.get(kind, cfg[kind]["name"]).cls.Config())
        assert cfg[kind]["options"] == defaults and len(defaults) > 10
    assert cfg["aligner"]["options"]["seed_margin"] == 0.03
    assert LocalizerConfig.from_mapping(cfg).resolved() == cfg


def test_a_stage_renamed_by_an_override_starts_from_its_own_defaults_whether_or_not_the_base_named_it():
    from bevclassic.presets import resolve

    named = {"retriever": {"name": "pyramid", "options": {"edge_sigma_m": 3.0}}}
    unnamed = {"retriever": {"options": {"edge_sigma_m": 3.0}}}  # read as pyramid, the default
    a = resolve(named, {"retriever.name": "correlation"})[1]
    b = resolve(unnamed, {"retriever.name": "correlation"})[1]
    assert a == b and a["retriever"]["options"]["edge_sigma_m"] != 3.0  # correlation's own default


def test_a_run_folder_made_under_another_default_is_not_resumed_and_an_old_record_is_with_a_note(tmp_path):
    import json

    import pytest

    import bevclassic as bc
    from bevclassic.errors import ConfigError
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=7, samples=2, level="clean", town_size_m=500.0, window_m=500.0)
    out = tmp_path / "r"
    bc.evaluate(tmp_path / "d", out, plots=False, limit=1)
    path = out / "config.json"
    rec = json.loads(path.read_text())
    # the same folder as if a later commit had changed the aligner's seed_margin default from 0.5 to 0.03
    rec["localizer"]["aligner"]["options"]["seed_margin"] = 0.5
    path.write_text(json.dumps(rec))
    with pytest.raises(ConfigError, match="different dataset or localizer config"):
        bc.evaluate(tmp_path / "d", out, plots=False)
    # a resolved record that lacks an option a later commit added: refused, not taken for an old record
    rec["localizer"]["aligner"]["options"]["seed_margin"] = 0.03
    del rec["localizer"]["aligner"]["options"]["corridor_reach_m"]
    path.write_text(json.dumps(rec))
    with pytest.raises(ConfigError, match="different dataset or localizer config"):
        bc.evaluate(tmp_path / "d", out, plots=False)
    # a record written before every option was (options as given, no options_resolved): resumed, with a note
    for kind in ("segmenter", "retriever", "aligner"):
        rec["localizer"][kind]["options"] = {}
    del rec["options_resolved"]
    path.write_text(json.dumps(rec))
    notes = []
    run = bc.evaluate(tmp_path / "d", out, plots=False, on_note=notes.append)
    said = notes + list(run.notes)
    assert run.skipped == 1 and any("before bevclassic recorded every stage option" in n for n in said)
    assert json.loads(path.read_text())["localizer"]["aligner"]["options"]["seed_margin"] == 0.03


# --- review26 #29: diagnosis reads ecc's correlation seed ----------------------------------------------------------
def test_a_seed_heading_loss_is_seen_for_ecc_as_for_the_correlation_aligner():
    import math

    from bevclassic import registry
    from bevclassic.diagnosis import seeds_hold
    from bevclassic.geometry import Pose2D
    from bevclassic.stages import Candidate

    truth = Pose2D(0.0, 0.0, 0.0)
    off = Candidate((0, 0), 1.0, pose=Pose2D(0.0, 0.0, math.radians(90)))  # seeded 90 deg off the truth
    near = Candidate((0, 0), 1.0, pose=Pose2D(0.0, 0.0, math.radians(5)))
    for name in ("correlation", "ecc"):
        cfg = registry.create("aligner", name).config
        assert not seeds_hold(off, truth, cfg) and seeds_hold(near, truth, cfg), name  # ecc said True: 180 deg
    assert seeds_hold(off, truth, registry.create("aligner", "orb").config)  # a feature aligner seeds nothing


# --- review26 #2: what the committed tables were not fitted on is not called calibrated ------------------------------
def test_a_camera_bev_and_a_retriever_the_tables_never_saw_are_unrated():
    from dataclasses import replace

    from bevclassic.integrity import uncalibrated_reason
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    fast = LocalizerConfig.from_mapping(resolve("fast")[1])
    assert uncalibrated_reason(fast) is None and uncalibrated_reason(fast, "query") is None
    assert uncalibrated_reason(fast, "lidar") is None and uncalibrated_reason(fast, "fusion") is None
    assert "camera BEVs" in uncalibrated_reason(fast, "camera")  # auto's choice for a cameras-only sample
    camera = replace(fast, segmenter=replace(fast.segmenter, name="camera", options={}))
    assert "camera BEVs" in uncalibrated_reason(camera)
    for name in ("descriptors", "learned"):
        other = replace(fast, retriever=replace(fast.retriever, name=name, options={}))
        assert f"retriever '{name}'" in uncalibrated_reason(other)
    accurate = LocalizerConfig.from_mapping(resolve("accurate")[1])  # measured calibrated (trust.md, session 22)
    assert uncalibrated_reason(accurate) is None
    assert uncalibrated_reason(replace(camera, calibration="none")) is None


def test_a_cameras_only_sample_under_auto_is_unrated(tmp_path):
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=8, samples=1, level="noisy", sensors=("camera",), town_size_m=500.0,
                  window_m=500.0)
    ds = Dataset(tmp_path / "d")
    s = ds.samples[0]
    if s.query is not None:  # the camera sample also carries a query raster: auto would read that
        import json

        lines = [json.loads(x) for x in (tmp_path / "d" / "samples.jsonl").read_text().splitlines()]
        for x in lines:
            x.pop("query", None), x.pop("query_valid", None), x.pop("history", None)
        (tmp_path / "d" / "samples.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
        ds = Dataset(tmp_path / "d")
        s = ds.samples[0]
    r = Localizer(resolve("fast")[1]).localize_sample(ds, s)
    assert r.p_2m is not None and r.accepted is None  # was ACCEPT / REJECT on a table never fitted on cameras


# --- probe26's left-overs: a preset file's bad option names the file; a dataset map's east-edge line -----------------
def test_a_preset_files_bad_option_names_the_file(tmp_path):
    import json

    import pytest

    from bevclassic.errors import ConfigError
    from bevclassic.presets import resolve

    for body, what in (({"frames": 0}, "frames: 0 is out of range"), ({"base": 1}, "unknown key 'base'"),
                       ({"aligner": {"name": "correlation", "options": {"seed_margn": 0.1}}},
                        "unknown key 'seed_margn'"),
                       ({"retriever": {"name": "pyramidd"}}, "unknown retriever 'pyramidd'")):
        path = tmp_path / "p1.json"
        path.write_text(json.dumps(body))
        with pytest.raises(ConfigError, match=rf"^{path}: .*{what}"):
            resolve(str(path))
    with pytest.raises(ConfigError, match=r"^localizer\.frames"):  # an override's own error is the override's
        resolve("fast", {"frames": 0})


def test_a_dataset_map_draws_a_stop_line_along_its_east_edge(tmp_path):
    import json

    import cv2
    import numpy as np

    from bevclassic.builders import build_from_map
    from bevclassic.vector import read_vector_map

    square = [[0, 0], [600, 0], [600, 600], [0, 600], [0, 0]]
    feats = [{"type": "Feature", "properties": {"layer": "drivable_area"},
              "geometry": {"type": "Polygon", "coordinates": [square]}}]
    for x in (0.0, 600.0):  # stop lines along the west and the east edge
        feats.append({"type": "Feature", "properties": {"layer": "stop_line", "width_m": 0.5},
                      "geometry": {"type": "LineString", "coordinates": [[x, 200.0], [x, 400.0]]}})
    src = tmp_path / "big.geojson"
    src.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    build_from_map(read_vector_map(src), tmp_path / "d", samples=1, seed=3, level="clean")
    pngs = sorted((tmp_path / "d" / "maps").glob("*.png"))
    frame = json.loads(pngs[0].with_suffix(".json").read_text())
    bits = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    assert frame["bounds"][2] > 600.0  # grown a pixel east for the line on x = 600
    classes = json.loads((tmp_path / "d" / "dataset.json").read_text())["classes"]
    stop = (bits >> classes.index("stop_line")) & 1 if bits.ndim == 2 else None
    cols = np.flatnonzero(stop.any(axis=0))
    assert cols.min() == 0 and cols.max() == stop.shape[1] - 1  # both edges' lines drawn


# --- review26 #3, #11: a config built directly; the index timing of every localize_map ------------------------------
def test_a_localizer_config_built_directly_with_a_wrong_type_is_refused_naming_the_field():
    import numpy as np
    import pytest

    from bevclassic.errors import ConfigError
    from bevclassic.localizer import LocalizerConfig, StageConfig

    for kw, what in (({"frames": 2.5}, "localizer.frames: expected int"), ({"frames": True}, "localizer.frames"),
                     ({"top_k": 1.5}, "localizer.top_k"), ({"segmenter": {"name": "query"}}, "localizer.segmenter"),
                     ({"min_confidence": "0.5"}, "localizer.min_confidence")):
        with pytest.raises(ConfigError, match=what):
            LocalizerConfig(**kw)
    with pytest.raises(ConfigError, match="a stage is a name"):
        StageConfig(7)
    assert LocalizerConfig(frames=np.int64(2), min_confidence=1).frames == 2  # numpy ints, ints for floats


def test_localize_map_reports_the_index_time_for_a_retriever_without_a_map_index():
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    pose, window, grid, inputs = _one_road_case()
    r = Localizer(resolve("fast", {"retriever.name": "descriptors", "calibration": "none"})[1]).localize_map(
        inputs, window, grid)
    assert r.timings["index"] == 0.0 and "total" in r.timings


# --- review26 #9, #14: a registered stage that cannot be listed or is no stage of its kind ---------------------------
def test_a_registered_stage_missing_its_method_is_refused_when_built_and_one_needing_an_option_is_still_listed(
        monkeypatch):
    from dataclasses import dataclass

    import pytest

    from bevclassic import registry
    from bevclassic.errors import ConfigError

    monkeypatch.setattr(registry, "_registry", {k: dict(v) for k, v in registry._registry.items()})

    @registry.register("aligner", "test-typo", source="tests")
    class Typo:
        @dataclass(frozen=True)
        class Config:
            x: int = 1

        def __init__(self, config):
            self.config = config

        def aling(self, query, window, grid, candidate):  # misnamed
            raise AssertionError

    @registry.register("aligner", "test-needs-model", source="tests")
    class NeedsModel:
        @dataclass(frozen=True)
        class Config:
            model_path: str

        def __init__(self, config):
            self.config = config

        def align(self, query, window, grid, candidate):
            raise AssertionError

    with pytest.raises(ConfigError, match="aligner 'test-typo' .* lacks the method.s. align of the aligner protocol"):
        registry.create("aligner", "test-typo")
    listed = {d["name"]: d for d in registry.describe("aligner")}
    assert "correlation" in listed and "cannot be built without options" in listed["test-needs-model"]["config_error"]


# --- mut26: write_dataset refuses a window it cannot draw before it writes anything --------------------------------
def test_write_dataset_refuses_a_window_it_cannot_draw_before_writing(tmp_path):
    import pytest

    from bevclassic.synth import write_dataset

    for window, what in ((400.0, "wider than twice the position error"), (600.0, "larger than the town"),
                         (450.3, "pixel"), (float("nan"), "positive number")):
        out = tmp_path / f"w{window}"
        with pytest.raises(ValueError, match=what):
            write_dataset(out, seed=3, samples=1, town_size_m=500.0, window_m=window)
        assert not out.exists()  # was dataset.json, the map and samples.jsonl.part, then max_offset_m's error


# --- probe26: a Lanelet2 element giving one tag key twice ----------------------------------------------------------
def test_a_lanelet2_tag_given_twice_is_refused_naming_its_second_line(tmp_path):
    import pytest

    from bevclassic.errors import InputError
    from bevclassic.vector.lanelet2 import read_lanelet2

    osm = tmp_path / "dup.osm"
    osm.write_text("""<?xml version="1.0"?>
<osm version="0.6">
  <node id="1" lat="49.0" lon="8.4"/>
  <node id="2" lat="49.0001" lon="8.4"/>
  <way id="10">
    <nd ref="1"/>
    <nd ref="2"/>
    <tag k="type" v="line_thin"/>
    <tag k="subtype" v="dashed"/>
    <tag k="subtype" v="solid"/>
  </way>
</osm>
""")
    with pytest.raises(InputError, match=r"dup\.osm:10, key 'way 10\.subtype': tag 'subtype' given twice "
                                         r"\('dashed', 'solid'\)"):
        read_lanelet2(osm)


# --- eval/fit_p2m_hypotheses.py: the fit recovers a known recalibration ------------------------------------------
def test_the_hypotheses_fit_recovers_a_known_recalibration_and_keeps_it_only_where_it_helps():
    import numpy as np
    from _eval_modules import load_eval

    fit = load_eval("fit_p2m_hypotheses")
    rng = np.random.default_rng(0)
    p = rng.uniform(0.01, 0.5, 20000)
    truth = fit.platt(p, -1.5, 0.6)  # a table three to five times too sure of its hypotheses
    y = (rng.random(p.size) < truth).astype(float)
    a, b = fit.fit_platt(p, y)
    assert abs(a + 1.5) < 0.2 and abs(b - 0.6) < 0.1  # (20,000 draws: a few hundredths either way)
    sets = [f"s{i}" for i in range(10)]
    tables = [{"set": s, "hypotheses": [{"p": float(pi), "p_answer": 1.0, "error_m": 0.5 if yi else 50.0}
                                        for pi, yi in zip(p[i::10], y[i::10])]} for i, s in enumerate(sets)]
    got = fit.fit_family(tables)
    assert got["keep"] and got["cv_recalibrated"]["log_loss"] < got["cv_table"]["log_loss"]
    assert abs(got["cv_recalibrated"]["mean_p"] - y.mean()) < 0.01
    honest = [{"set": t["set"], "hypotheses": [dict(h, error_m=0.5 if rng.random() < h["p"] else 50.0)
                                               for h in t["hypotheses"]]} for t in tables]
    assert abs(fit.fit_family(honest)["slope"] - 1.0) < 0.1  # a calibrated table: the map is near the identity
    folds = fit.folds_of(["a", "b", "a", "c", "b"])
    assert folds[0] == folds[2] and folds[1] == folds[4]


# --- review26b #11: one --set means one thing on a preset and on a run folder recorded from it ----------------------
def test_a_mapping_option_set_on_a_run_record_is_replaced_whole_as_on_its_preset():
    from bevclassic.presets import resolve

    record = resolve("fast")[1]  # what a run folder's config.json holds: every option written out
    for over in ({"retriever.options.channels.walkway": 0.5}, {"retriever.options.coarse_rotations": 72},
                 {"retriever.options.place_noise.carpark_area": [[0.3, 0.3, 1.0]] * 5}):
        assert resolve(record, over)[1] == resolve("fast", over)[1], over
    assert resolve(record, {"retriever.options.channels.walkway": 0.5})[1]["retriever"]["options"]["channels"] == {
        "walkway": 0.5}  # README: the mapping is replaced whole (it kept five channels merged into the record)
