"""Session 23 (lead): the result types hold their own invariants; the localizer's map index, p_2m tables and
decisions."""
import numpy as np
import pytest


@pytest.fixture(scope="module")
def junction_raster():
    from conftest import junction_window

    return junction_window()

from bevclassic.geometry import Pose2D
from bevclassic.stages import Alignment, Candidate, InvalidResultError, Retrieval


def test_ok_alignment_needs_a_pose():
    with pytest.raises(InvalidResultError, match="needs a pose"):
        Alignment(None, True)
    assert Alignment(Pose2D(1.0, 2.0, 0.0), True).pose == Pose2D(1.0, 2.0, 0.0)


@pytest.mark.parametrize("reason", ["", "   ", None])
def test_failed_alignment_needs_a_reason(reason):
    with pytest.raises(InvalidResultError, match="needs a reason"):
        Alignment(None, False, reason)
    with pytest.raises(InvalidResultError, match="needs a reason"):
        Alignment.failed(reason)


def test_failed_alignment_keeps_its_pose_for_debugging():
    a = Alignment.failed("ambiguous", pose=Pose2D(3.0, 4.0, 0.5), confidence=0.1)
    assert not a.ok and a.pose == Pose2D(3.0, 4.0, 0.5) and a.reason == "ambiguous"


def test_ok_retrieval_needs_a_candidate():
    with pytest.raises(InvalidResultError, match="at least one candidate"):
        Retrieval((), np.zeros((3, 3)))
    r = Retrieval((Candidate((1, 1), 0.5),), np.zeros((3, 3)))
    assert r.ok and r.best.cell == (1, 1)


def test_failed_retrieval_needs_a_reason():
    with pytest.raises(InvalidResultError, match="needs a reason"):
        Retrieval.failed("", (2, 3))
    r = Retrieval.failed("query has no valid pixels", (2, 3))
    assert not r.ok and r.cell_scores.shape == (2, 3) and np.all(np.isneginf(r.cell_scores))


def test_a_localizer_holds_one_map_index_whichever_path_built_it(tmp_path):
    """localize_map kept its own index beside the store localize_sample uses, so a Localizer driven both ways
    held one map's index twice (review22b #8). Now the store holds one; the answers are as before, each path
    rebuilding or reloading the other's map when it changes hands, and a map kept in memory costs nothing."""
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer, load_inputs
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "ds", seed=32, samples=2, level="noisy", town_size_m=600.0)
    ds = Dataset(tmp_path / "ds")
    s, t = ds.samples
    loc = Localizer(resolve("fast")[1])
    first = loc.localize_sample(ds, s)
    held = loc._cache.maps.index
    inputs, history = load_inputs(ds, s)
    m = ds.load_map(s.map)
    by_map = loc.localize_map(inputs, m, ds.grid(s), history=history)
    assert by_map.pose == first.pose and by_map.p_2m == first.p_2m and by_map.timings["index"] > 0
    assert loc._cache.maps.index is not held and loc._cache.maps.key.startswith("raster:")
    assert loc._cache.window is None and loc._cache.index is None  # its view of the old index went too
    again = loc.localize_map(inputs, m, ds.grid(s), history=history)
    assert again.pose == first.pose and again.timings["index"] == 0  # kept
    second = loc.localize_sample(ds, t)
    assert not loc._cache.maps.key.startswith("raster:")  # the dataset's map took the store's one place
    assert second.pose == Localizer(resolve("fast")[1]).localize_sample(ds, t).pose
    back = loc.localize_map(inputs, m, ds.grid(s), history=history)
    assert back.pose == first.pose and back.timings["index"] > 0  # rebuilt: it was not kept beside
    loc.localize_sample(ds, t)
    fresh_window = loc.localize_sample(ds, t, reuse_window=False)  # as the debug bundle asks: the map's index stays
    assert fresh_window.timings["index"] == 0 and fresh_window.pose == second.pose


def test_auto_takes_a_sensor_bev_s_p_2m_from_the_lidar_family_s_table(tmp_path):
    """`fast` (segmenter auto) built a sample's BEV from its lidar and cameras, as `fusion` does, but read its p_2m
    from the query rasters' table: the same pose got another p_2m than under `fusion` (probe23: 340 m off at 0.50
    against 0.13). Now auto takes the table of the segmenter it chose; a query-raster sample keeps the fast one."""
    import json

    from bevclassic.dataset import Dataset
    from bevclassic.integrity import table_paths
    from bevclassic.localizer import Localizer, LocalizerConfig
    from bevclassic.presets import resolve
    from bevclassic.evaluation import p2m_tables
    from bevclassic.synth import write_dataset

    root = tmp_path / "sens"
    write_dataset(root, seed=5, samples=2, level="noisy", sensors=("lidar", "camera"))
    lines = (root / "samples.jsonl").read_text().splitlines()
    kept = []
    for line in lines:
        rec = json.loads(line)
        for k in ("query", "query_valid", "history"):
            rec.pop(k, None)
        kept.append(json.dumps(rec))
    (root / "samples.jsonl").write_text("\n".join(kept) + "\n")
    ds = Dataset(root)
    # fast against fast with its segmenter named: the same search (fast aligns up to five cells, fusion one)
    fast = Localizer(resolve("fast")[1])
    fusion = Localizer(resolve("fast", {"segmenter": {"name": "fusion", "options": {}}})[1])
    for s in ds.samples:
        a, b = fast.localize_sample(ds, s), fusion.localize_sample(ds, s)
        assert a.pose == b.pose and a.p_2m == b.p_2m, (s.id, a.p_2m, b.p_2m)
    cfg = LocalizerConfig.from_mapping(resolve("fast")[1])
    assert table_paths(cfg)[0].name == "fast.json" and table_paths(cfg, "fusion")[0].name == "lidar.json"
    assert {"p_2m table fast.json", "p_2m table lidar.json"} <= set(p2m_tables(resolve("fast")[1]))
    assert "p_2m table fast.json" not in p2m_tables(resolve("lidar")[1])


def test_the_composite_s_title_carries_localize_s_decision(tmp_path):
    """composite.png's title said "OK" where localize printed REJECT (probe23); it now carries the decision, and
    the bundle holds the title whole. Under calibration none it is UNRATED with no p_2m."""
    from bevclassic.dataset import Dataset
    from bevclassic.debug import write_bundle
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "ds", seed=33, samples=1, level="noisy", town_size_m=600.0)
    ds = Dataset(tmp_path / "ds")
    sid = ds.samples[0].id
    strict = write_bundle(ds, sid, Localizer(resolve("fast", {"accept_p_2m": 1.0})[1]), tmp_path / "a")
    assert strict["ok"] and strict["accept"] is False
    assert strict["title"][0].startswith(f"{sid}: REJECT (ok)") and " OK" not in strict["title"][0]
    loose = write_bundle(ds, sid, Localizer(resolve("fast", {"accept_p_2m": 0.0})[1]), tmp_path / "b")
    assert loose["title"][0].startswith(f"{sid}: ACCEPT (ok)") and "p_2m " in loose["title"][0]
    off = write_bundle(ds, sid, Localizer(resolve("fast", {"calibration": "none"})[1]), tmp_path / "c")
    assert off["title"][0].startswith(f"{sid}: UNRATED (ok)") and "no p_2m" in off["title"][0]
    assert "(truth (" in off["title"][0]


def test_a_run_resumed_after_auto_started_reading_the_lidar_table_says_so(tmp_path):
    """A folder started before auto's sensor BEVs read lidar.json recorded fast's tables only; resumed now, its
    later lines may read lidar.json, which the note compared only for keys both records held (review23)."""
    import json

    import bevclassic as bc
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "ds", seed=34, samples=2, level="noisy", town_size_m=600.0)
    bc.evaluate(tmp_path / "ds", tmp_path / "r", plots=False, limit=1)
    path = tmp_path / "r" / "config.json"
    rec = json.loads(path.read_text())
    assert {"p_2m table fast.json", "p_2m table lidar.json"} <= set(rec["versions"])
    rec["versions"] = {k: v for k, v in rec["versions"].items() if "lidar" not in k}  # as written before
    path.write_text(json.dumps(rec))
    run = bc.evaluate(tmp_path / "ds", tmp_path / "r", plots=False)
    assert run.new == 1 and any("p_2m table lidar.json (not read before)" in n for n in run.notes), run.notes
    assert not bc.evaluate(tmp_path / "ds", tmp_path / "r", plots=False).notes


def test_a_plugin_s_invalid_result_names_its_stage(junction_raster):
    """A plugin aligner returning a failed Alignment without a reason stopped the sample with "Alignment(ok=False)
    needs a reason saying why", naming no stage (review23); the localizer now says whose result it was."""
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.registry import register
    from bevclassic.stages import SensorInput
    from bevclassic.raster import render_query

    @register("aligner", "test-reasonless-s23")
    class Reasonless:
        from dataclasses import dataclass as _dc

        @_dc(frozen=True)
        class Config:
            pass

        def __init__(self, config):
            self.config = config

        def align(self, query, window, grid, candidate):
            return Alignment(None, False, "")

    pose, window, grid = junction_raster
    loc = Localizer(resolve("fast", {"aligner": {"name": "test-reasonless-s23", "options": {}},
                                     "calibration": "none"})[1])
    with pytest.raises(InvalidResultError, match=r"aligner 'test-reasonless-s23': Alignment\(ok=False\) needs a reason"):
        loc.localize(SensorInput({}, {}, query=render_query(window, pose)), window, grid)


def test_every_table_auto_may_read_is_checked_before_any_work(tmp_path, monkeypatch):
    """Under auto a malformed lidar.json was found on the first sensor sample, not when the Localizer was built
    (review23); fusion's Localizer did fail at once."""
    import shutil

    from bevclassic.errors import ConfigError
    from bevclassic.integrity import tables
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    for name in ("fast.json", "fast_area.json"):
        shutil.copy(tables.CALIBRATION_DIR / name, tmp_path / name)
    (tmp_path / "lidar.json").write_text("{not json")
    monkeypatch.setattr(tables, "CALIBRATION_DIR", tmp_path)
    with pytest.raises(ConfigError, match="lidar.json"):
        Localizer(resolve("fast")[1])
    Localizer(resolve("fast", {"segmenter": {"name": "query", "options": {}}})[1])  # reads fast.json only


def test_to_prediction_writes_no_p_2m_for_a_result_that_has_none(junction_raster):
    """to_prediction's default (calibrated=True) did float(None) for a calibration-none result (review23)."""
    from bevclassic.evaluation import to_prediction
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.raster import render_query
    from bevclassic.stages import SensorInput

    pose, window, grid = junction_raster
    r = Localizer(resolve("fast", {"calibration": "none"})[1]).localize(
        SensorInput({}, {}, query=render_query(window, pose)), window, grid)
    assert r.ok and r.p_2m is None
    pred = to_prediction("s", r, time_s=0.1, cpu_s=0.1)
    assert pred.p_2m is None and "p_2m" not in pred.to_dict() and pred.pose == r.pose
