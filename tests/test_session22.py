"""Session 22: a query localized in a whole map's window gets eval's answer."""
from __future__ import annotations

import pytest

from bevclassic.localizer import Localizer, load_inputs
from bevclassic.presets import resolve


@pytest.fixture(scope="module")
def noisy_town(tmp_path_factory):
    from bevclassic.dataset import Dataset
    from bevclassic.synth import write_dataset

    root = tmp_path_factory.mktemp("s22") / "ds"
    write_dataset(root, seed=31, samples=5, level="noisy", town_size_m=700.0)
    return Dataset(root)


def test_localize_map_gives_eval_s_answer_where_a_window_index_does_not(noisy_town):
    """Localizer.localize_map (whole map, the window as a view of its index) equals localize_sample on every
    sample: pose, cell, margin and p_2m; the index is built once for the map. A window index of the crop
    (Localizer.localize without an index) does not see the map beyond the window and scores some cell margins
    differently, so the two paths are not the same computation."""
    ds = noisy_town
    loc, ref = Localizer(resolve("fast")[1]), Localizer(resolve("fast")[1])
    moved = 0
    for i, s in enumerate(ds.samples):
        want = ref.localize_sample(ds, s)
        inputs, history = load_inputs(ds, s)
        grid = ds.grid(s)
        got = loc.localize_map(inputs, ds.load_map(s.map), grid, history=history)
        assert got.pose is not None and want.pose is not None
        assert (got.pose.x, got.pose.y, got.pose.yaw) == (want.pose.x, want.pose.y, want.pose.yaw), s.id
        assert got.cell == want.cell and got.retrieval.margin == want.retrieval.margin and got.p_2m == want.p_2m
        assert (got.timings["index"] > 0) == (i == 0)  # one map: built on the first call, kept after
        window = ds.load_map(s.map).crop(grid.window)
        crop = loc.localize(inputs, window, grid, history=history)
        moved += abs(crop.retrieval.margin - want.retrieval.margin) > 1e-6
    assert moved >= 1, moved


def test_localizer_config_built_directly_checks_its_choices_and_ranges_as_a_mapping_does():
    """LocalizerConfig(select="bogus") was accepted and ran as "confidence"; frames=0 said another message than
    the mapping's (review22a)."""
    from bevclassic.errors import ConfigError
    from bevclassic.localizer import LocalizerConfig

    for kw, msg in ((dict(select="bogus"), r"localizer\.select: 'bogus' is not one of 'confidence', 'ncc'"),
                    (dict(fuse="sum"), r"localizer\.fuse: 'sum' is not one of 'mean', 'max'"),
                    (dict(frames=0), r"localizer\.frames: 0 is out of range"),
                    (dict(accept_p_2m=1.5), r"localizer\.accept_p_2m: 1\.5 is out of range")):
        with pytest.raises(ConfigError, match=msg):
            LocalizerConfig(**kw)
        key, value = next(iter(kw.items()))
        with pytest.raises(ConfigError, match=msg.split(":")[0]):
            LocalizerConfig.from_mapping({key: value})
    assert LocalizerConfig(select="ncc", fuse="max", frames=3).select == "ncc"


def test_accepted_is_localize_s_decision_and_unrated_where_p_2m_is_not_calibrated(noisy_town):
    """result.accepted: a pose with p_2m >= accept_p_2m; the threshold moves it; None under calibration none and
    for a feature aligner, whose p_2m no table was fitted for (the README's rule ``ok and p_2m >= 0.9`` accepted
    those)."""
    ds = noisy_town
    s = ds.samples[0]
    r = Localizer(resolve("fast")[1]).localize_sample(ds, s)
    assert r.pose is not None and r.accepted == (r.p_2m >= 0.9)
    low = Localizer(resolve("fast", {"accept_p_2m": 0.0})[1]).localize_sample(ds, s)
    high = Localizer(resolve("fast", {"accept_p_2m": 1.0})[1]).localize_sample(ds, s)
    assert low.accepted is True and high.accepted == (high.p_2m >= 1.0)
    assert Localizer(resolve("fast", {"calibration": "none"})[1]).localize_sample(ds, s).accepted is None
    assert Localizer(resolve("paper-orb")[1]).localize_sample(ds, s).accepted is None
    assert "accepted=" in repr(r)


def test_bc_localize_gives_eval_s_answer(noisy_town):
    """bc.localize with a dataset's map, query and window answers as eval does (it searched a window index of the
    crop before)."""
    import bevclassic as bc

    ds = noisy_town
    loc = bc.Localizer(resolve("fast")[1])
    ref = Localizer(resolve("fast")[1])
    for s in ds.samples[:3]:
        want = ref.localize_sample(ds, s)
        grid = ds.grid(s)
        got = bc.localize(ds.load_query(s), ds.load_map(s.map), window=grid.window, grid_cells=grid.cells,
                          localizer=loc)
        assert (got.pose.x, got.pose.y, got.pose.yaw, got.p_2m) == (want.pose.x, want.pose.y, want.pose.yaw,
                                                                    want.p_2m), s.id
        assert got.accepted == want.accepted


def test_localize_bundle_says_where_the_search_lost_the_truth(noisy_town, tmp_path):
    """The bundle's window_search verdict: found for a right answer (its error the bundle's); for a pretend truth
    200 m off, the same result is a coarse loss; the decision is the result's own (accepted)."""
    from bevclassic.debug import write_bundle
    from bevclassic.diagnosis import window_search_verdict
    from bevclassic.geometry import Pose2D

    ds = noisy_town
    loc = Localizer(resolve("fast")[1])
    s = ds.samples[0]
    b = write_bundle(ds, s.id, loc, tmp_path / "b")
    v = b["window_search"]
    assert v["stage"] in ("found", "coarse", "fine") and v["message"]
    if b["error"]["position_m"] <= 2.0:
        assert v["stage"] == "found" and v["error_m"] == pytest.approx(b["error"]["position_m"])
    r = loc.localize_sample(ds, s)
    assert b["accept"] == r.accepted
    _, grid = ds.load_window(s)
    far = Pose2D(r.pose.x + 200.0 if r.pose.x + 200.0 < grid.window[2] else r.pose.x - 200.0, r.pose.y, r.pose.yaw)
    assert window_search_verdict(r, far, grid)["stage"] == "coarse"


def test_eval_counts_where_the_misses_were_lost(noisy_town, tmp_path):
    """Each prediction line carries its verdict's stage; metrics.json counts them, and the samples found are those
    within 2 m; report.md has the table."""
    import json

    import bevclassic as bc
    from bevclassic.dataset import read_predictions
    from bevclassic.metrics import score_sample

    ds = noisy_town
    run = bc.evaluate(ds.root, tmp_path / "run", plots=False)
    d = run.metrics["diagnosis"]
    preds = read_predictions(tmp_path / "run" / "predictions.jsonl")
    within = sum(score_sample(s, ds.grid(s), preds[s.id]).pose_error_m <= 2.0 for s in ds.samples)
    assert d["n"] == len(ds.samples) and d["found"] == within
    assert sum(d[k] for k in ("found", "outside", "declined", "coarse", "fine")) == d["n"]
    assert all(p.extra["diagnosis"]["stage"] in ("found", "outside", "declined", "coarse", "fine")
               for p in preds.values())
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["diagnosis"] == d
    assert "## Where the misses were lost" in (tmp_path / "run" / "report.md").read_text()


def test_a_prediction_line_keeps_p_2m_unrounded_so_thresholds_decide_as_the_localizer_did():
    """p_2m 0.89996 was written as 0.9: covered at 0.9 in metrics.json while localize said REJECT (probe22)."""
    from types import SimpleNamespace

    from bevclassic.evaluation import to_prediction
    from bevclassic.geometry import Pose2D

    retrieval = SimpleNamespace(margin=0.1, cell_scores=[[0.5]], best=None, candidates=())
    result = SimpleNamespace(ok=True, reason="", confidence=0.5, retrieval=retrieval, frames_used=1, chosen=None,
                             timings={}, pose=Pose2D(1.0, 2.0, 0.0), cell=(0, 0), score=0.5, p_2m=0.89996,
                             hypotheses=())
    line = to_prediction("s", result, time_s=0.1, cpu_s=0.1)
    assert line.p_2m == 0.89996 and not line.p_2m >= 0.9


def test_an_option_set_to_its_default_is_no_change_from_the_preset():
    """`--set retriever.options.place_search_min_km2=1` (the default) was listed as a change from `fast`
    (review22b)."""
    from bevclassic.evaluation import preset_changes

    assert preset_changes(*resolve("fast", {"retriever.options.place_search_min_km2": 1})) == []
    assert preset_changes(*resolve("fast", {"aligner.options.corridor_reach_m": 60})) == [
        "aligner.options.corridor_reach_m=60.0"]


def test_another_tool_s_lines_stay_marked_when_the_first_eval_stops_on_one_of_them(noisy_town, tmp_path):
    """The folder's first eval wrote config.json, then stopped on a bad line of the other tool's file before it
    recorded the mark: every later call scored those lines as the preset's without a word (review22b)."""
    import json

    import bevclassic as bc
    from bevclassic.errors import BevError

    ds = noisy_town
    out = tmp_path / "fr"
    out.mkdir()
    s0, s1 = ds.samples[:2]
    good = {"id": s0.id, "pose": s0.pose.to_dict(), "ok": True}
    bad = {"id": s1.id, "pose": {"x": "oops", "y": 1, "yaw": 0}, "ok": True}
    (out / "predictions.jsonl").write_text(json.dumps(good) + "\n" + json.dumps(bad) + "\n")
    with pytest.raises(BevError):
        bc.evaluate(ds.root, out, plots=False)
    fixed = dict(bad, pose=s1.pose.to_dict())
    (out / "predictions.jsonl").write_text(json.dumps(good) + "\n" + json.dumps(fixed) + "\n")
    run = bc.evaluate(ds.root, out, plots=False)
    assert run.metrics["foreign_lines"] == 2
    assert "another tool" in (out / "report.md").read_text()


def test_the_stages_optional_capabilities_are_declared_protocols():
    """The pipeline asks a stage for an optional capability with isinstance on a Protocol of bevclassic.stages
    (it probed hasattr for names a plugin author could not find declared anywhere; review22a)."""
    from bevclassic import registry
    from bevclassic.mapindex import supports_map_index
    from bevclassic.stages import ChoosesPerSample, CountsFrames, FixedGrid, MapIndexedRetriever, ReadsOwnClasses

    lidar, auto, query = (registry.create("segmenter", n) for n in ("lidar", "auto", "query"))
    assert isinstance(lidar, CountsFrames) and isinstance(auto, CountsFrames) and not isinstance(query, CountsFrames)
    assert isinstance(auto, ChoosesPerSample) and not isinstance(lidar, ChoosesPerSample)
    pyramid, exhaustive = registry.create("retriever", "pyramid"), registry.create("retriever", "correlation")
    assert isinstance(pyramid, MapIndexedRetriever) and supports_map_index(pyramid)
    assert not isinstance(exhaustive, MapIndexedRetriever) and not supports_map_index(exhaustive)
    assert not isinstance(pyramid, ReadsOwnClasses) and not isinstance(pyramid, FixedGrid)

    class Plugin:  # a third-party retriever with a fixed grid declares it by the method alone
        def prepare(self, window, grid): ...

        def retrieve(self, query, index): ...

        def grid_problem(self, grid):
            return None

    assert isinstance(Plugin(), FixedGrid) and not isinstance(Plugin(), MapIndexedRetriever)


def test_a_map_whose_pixel_does_not_divide_the_retriever_s_levels_stops_eval_before_any_work(tmp_path):
    """A 0.3 m/px map was "valid", then every sample an error row naming no file (probe22). Now the preflight
    names the map's sidecar and its resolution_m; 0.25, 0.5 and 1 m/px maps pass."""
    from types import SimpleNamespace

    from bevclassic.errors import DatasetError
    from bevclassic.evaluation import _check_map_resolutions
    from bevclassic.geometry import MapFrame

    def ds_at(res):
        return SimpleNamespace(root=tmp_path, map_frame=lambda rel, sample=None: MapFrame((0, 0, 600, 600), res))

    samples = [SimpleNamespace(map="maps/town.png", line=1, id="a"), SimpleNamespace(map="maps/town.png", line=2,
                                                                                        id="b")]
    cfg = resolve("fast")[1]
    for ok in (0.25, 0.5, 1.0):
        _check_map_resolutions(ds_at(ok), samples, cfg, "nothing was localized")
    with pytest.raises(DatasetError, match=r"0\.3 m/px, which does not divide the 1, 2, 4 m/px") as e:
        _check_map_resolutions(ds_at(0.3), samples, cfg, "nothing was localized")
    assert "town.json" in str(e.value) and "resolution_m" in str(e.value)


def test_a_mapping_option_changed_is_one_change_as_the_run_spelled_it():
    """`--set retriever.options.channels=...` listed every dropped key as null and the place_noise derived from
    channels (9 lines; review22c): a mapping option is compared whole."""
    from bevclassic.evaluation import preset_changes

    assert preset_changes(*resolve("fast", {"retriever.options.channels": {"drivable_area": 1.0}})) == [
        'retriever.options.channels={"drivable_area": 1.0}']
    assert preset_changes(*resolve("fast", {"aligner.options.resolutions": [2, 1, 0.5]})) == []


def test_no_hypothesis_outranks_its_answer_once_written():
    """The answer's p_2m is written unrounded; a hypothesis rounded to 4 places could read above it (0.49996
    against 0.5; review22c)."""
    from bevclassic import integrity
    from bevclassic.geometry import Pose2D

    p, hyps = integrity._coherent(Pose2D(0.0, 0.0, 0.0), 0.49996, [(Pose2D(50.0, 0.0, 0.0), 0.9, -0.5)])
    assert p == 0.49996 and hyps and all(h.p_2m <= p for h in hyps)


def test_a_folder_of_bevclassic_s_own_lines_is_not_marked_foreign(noisy_town, tmp_path):
    """config.json deleted from a finished run: its lines all carry bevclassic's digest, so the next eval does not
    call them another tool's (review22c)."""
    import json

    import bevclassic as bc

    ds = noisy_town
    out = tmp_path / "own"
    bc.evaluate(ds.root, out, plots=False)
    (out / "config.json").unlink()
    run = bc.evaluate(ds.root, out, plots=False)
    assert not json.loads((out / "config.json").read_text()).get("foreign_lines")
    assert "foreign_lines" not in run.metrics
