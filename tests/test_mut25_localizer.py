"""Kill tests for the mut25 audit of localizer.py, stages.py and presets.py: which candidates are aligned and
which one wins, on stubbed aligners whose answers are known; ACCEPT at the threshold; the history frames fused;
the stage results' checks; and how a preset name, file or run folder is resolved."""
from __future__ import annotations

import json
from types import SimpleNamespace as NS

import numpy as np
import pytest

from bevclassic import localizer as L
from bevclassic.errors import ConfigError
from bevclassic.geometry import Pose2D
from bevclassic.stages import Alignment, Candidate, InvalidResultError, Retrieval


class _Aligner:
    """Answers each candidate cell with the confidence given for it (not ok where it is None)."""

    def __init__(self, conf: dict):
        self.conf, self.asked = conf, []

    def align(self, query, window, grid, cand):
        self.asked.append(cand.cell)
        c = self.conf[cand.cell]
        if c is None:
            return Alignment.failed("no fit")
        return Alignment(Pose2D(float(cand.cell[1]), float(cand.cell[0]), 0.0), True, confidence=c)


def _config(**kw):
    base = dict(top_k=3, top_k_margin=1.0, distinct_radius=0, select="confidence", select_min_gain=0.0,
                aligner=NS(name="stub"))
    return NS(**{**base, **kw})


def _retrieval(cells, margin=0.1):
    return NS(margin=margin, candidates=[Candidate(c, 1.0 - 0.1 * i) for i, c in enumerate(cells)])


def _run(conf, cells, **kw):
    al = _Aligner(conf)
    aligned, best = L.align_candidates(al, None, None, None, _retrieval(cells, kw.pop("margin", 0.1)), _config(**kw))
    return al.asked, aligned, best


def test_more_candidates_are_aligned_only_below_the_margin_and_at_most_top_k():
    conf = {(0, 0): 0.5, (0, 5): 0.6, (5, 5): 0.7}
    cells = [(0, 0), (0, 5), (5, 5)]
    assert _run(conf, cells, margin=0.3, top_k_margin=0.3)[0] == [(0, 0)]  # a margin at the bound: one
    assert _run(conf, cells, margin=0.2, top_k_margin=0.3)[0] == cells
    assert _run(conf, cells, top_k=2)[0] == [(0, 0), (0, 5)]


def test_a_candidate_next_to_an_aligned_one_is_skipped():
    asked, _, _ = _run({(0, 0): 0.5, (0, 1): 0.9, (5, 5): 0.6}, [(0, 0), (0, 1), (5, 5)], distinct_radius=1)
    assert asked == [(0, 0), (5, 5)]


def test_the_most_confident_wins_by_more_than_the_minimum_gain_over_the_first_ok_one():
    conf = {(0, 0): 0.6, (0, 5): 0.9, (5, 5): 0.5}
    assert _run(conf, [(0, 0), (0, 5), (5, 5)])[2] == 1
    two = {(0, 0): 0.5, (0, 5): 0.75}
    assert _run(two, [(0, 0), (0, 5)], select_min_gain=0.25)[2] == 0  # a gain of exactly 0.25 is not enough
    assert _run(two, [(0, 0), (0, 5)], select_min_gain=0.2)[2] == 1
    # the first ok one is the reference: the first candidate failed
    three = {(0, 0): None, (0, 5): 0.5, (5, 5): 0.75}
    assert _run(three, [(0, 0), (0, 5), (5, 5)], select_min_gain=0.25)[2] == 1
    assert _run({(0, 0): None}, [(0, 0)])[2] is None


def test_ncc_selection_compares_the_placement_scores(monkeypatch):
    monkeypatch.setattr(L, "_ncc_score", lambda q, w, a: {0.0: 0.2, 5.0: 0.4}[a.pose.x] if a.ok else -1.0)
    _, aligned, best = _run({(0, 0): 0.9, (0, 5): 0.5}, [(0, 0), (0, 5)], select="ncc")
    assert [a.score for a in aligned] == [0.2, 0.4] and best == 1
    monkeypatch.undo()
    assert L._ncc_score(None, None, Alignment.failed("x")) == -1.0


def test_accept_is_p_2m_at_least_the_threshold_with_a_pose_and_unrated_when_uncalibrated():
    from dataclasses import replace

    c = L.LocalizerConfig.from_mapping({})
    me = NS(config=c)
    at = NS(pose=Pose2D(0.0, 0.0, 0.0), p_2m=c.accept_p_2m)
    assert L.Localizer.decide(me, at) is True
    assert L.Localizer.decide(me, NS(pose=None, p_2m=1.0)) is False
    orb = NS(config=replace(c, aligner=replace(c.aligner, name="orb")))
    assert L.Localizer.decide(orb, at) is None


def test_a_result_s_score_is_its_confidence_once_a_candidate_is_chosen():
    best = NS(score=0.9)
    assert L.LocalizationResult.score.fget(NS(chosen=0, confidence=0.4, retrieval=NS(best=best))) == 0.4
    assert L.LocalizationResult.score.fget(NS(chosen=None, confidence=0.4, retrieval=NS(best=best))) == 0.9


def test_the_most_recent_history_frames_are_fused_and_counted(monkeypatch):
    from bevclassic.segmentation import query as Q

    monkeypatch.setattr(Q, "reaches_canvas", lambda current, raster, pose: True)
    monkeypatch.setattr(Q, "accumulate_frames", lambda current, recent, fuse: ("fused", [r for r, _ in recent]))
    hist = [("old", Pose2D(-2.0, 0.0, 0.0)), ("new", Pose2D(-1.0, 0.0, 0.0))]
    me = NS(config=NS(frames=2, fuse="mean"))
    assert L.Localizer.fuse_history(me, "now", hist) == (("fused", ["new"]), 2)
    one = NS(config=NS(frames=1, fuse="mean"))
    assert L.Localizer.fuse_history(one, "now", hist) == ("now", 1)


@pytest.fixture
def stub_localizer(monkeypatch):
    """A localizer whose stages answer by hand on a 2 x 2 map (integrity left out)."""
    from bevclassic.geometry import EgoFrame, MapFrame
    from bevclassic.raster import BEVRaster, MapRaster

    cls = ("drivable_area",)
    query = BEVRaster(np.ones((1, 2, 2), np.float32), cls, EgoFrame((2, 2), 1.0), np.ones((2, 2), bool))
    window = MapRaster(np.ones((1, 2, 2), bool), cls, MapFrame((0.0, 0.0, 2.0, 2.0), 1.0))
    loc = L.Localizer({"min_confidence": 0.3})
    from dataclasses import replace

    monkeypatch.setattr(L.integrity, "assess", lambda result, window, config, made_by: replace(result, p_2m=0.5))
    loc.segmenter = NS(segment=lambda inputs: query)
    loc.retriever = NS(retrieve=lambda q, index: Retrieval((Candidate((0, 0), 0.8),), np.zeros((1, 1)), 0.5, True))
    loc.aligner = NS(align=lambda q, w, g, c: Alignment(Pose2D(1.0, 1.0, 0.0), True, confidence=0.3))
    return loc, query, window


def test_a_confidence_exactly_at_min_confidence_is_kept(stub_localizer):
    from bevclassic.stages import SensorInput

    loc, query, window = stub_localizer
    r = loc.localize(SensorInput({}, {}, query=query), window, None, index="built")
    assert r.ok and r.pose == Pose2D(1.0, 1.0, 0.0) and r.latest is None


def test_the_latest_frame_is_kept_beside_a_fused_query(stub_localizer, monkeypatch):
    from bevclassic.stages import SensorInput

    loc, query, window = stub_localizer
    fused = query.with_classes(query.classes)
    monkeypatch.setattr(loc, "fuse_history", lambda current, history: (fused, 2))
    r = loc.localize(SensorInput({}, {}, query=query), window, None, index="built")
    assert r.frames_used == 2 and r.latest is query and r.query is fused


# --- stage results ----------------------------------------------------------------------------------------
def test_stage_results_check_what_they_promise():
    with pytest.raises(InvalidResultError, match="at least one candidate"):
        Retrieval((), np.zeros((1, 1)), 0.0, True)
    with pytest.raises(InvalidResultError, match="needs a reason"):
        Retrieval((), np.zeros((1, 1)), 0.0, False, "   ")
    with pytest.raises(InvalidResultError, match="needs a pose"):
        Alignment(None, True)
    with pytest.raises(InvalidResultError, match="needs a reason"):
        Alignment(None, False, " ")
    p = Pose2D(1.0, 2.0, 0.0)
    assert Alignment.failed("low", pose=p, confidence=0.1).pose == p
    r = Retrieval((Candidate((0, 0), 0.9), Candidate((1, 1), 0.5)), np.zeros((2, 2)), 0.1, True)
    assert r.best.cell == (0, 0)
    f = Retrieval.failed("nothing", 3)
    assert f.cell_scores.shape == (3, 3) and np.isneginf(f.cell_scores).all() and f.best is None


# --- presets ----------------------------------------------------------------------------------------------
def test_a_preset_is_a_deep_copy():
    from bevclassic.presets import preset

    p = preset("fast")
    p["segmenter"]["name"] = "changed"
    assert preset("fast")["segmenter"]["name"] == "auto"


def test_a_builtin_name_wins_over_a_folder_of_that_name_and_empty_is_the_default(tmp_path, monkeypatch):
    from bevclassic.presets import DEFAULT_PRESET, resolve

    monkeypatch.chdir(tmp_path)
    (tmp_path / "fast").mkdir()
    assert resolve("fast")[0] == "fast"
    assert resolve("")[0] == DEFAULT_PRESET


def test_a_preset_file_is_labelled_by_its_stem_and_a_run_s_config_by_its_preset(tmp_path):
    from bevclassic.presets import preset, resolve

    f = tmp_path / "mine.json"
    f.write_text(json.dumps(preset("accurate")))
    label, cfg = resolve(str(f))
    assert label == "mine" and cfg["retriever"]["name"] == "correlation"
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"preset": "accurate", "localizer": preset("accurate"),
                                                 "dataset": "somewhere"}))
    assert resolve(str(run))[0] == "accurate"


def test_the_mirror_keeps_an_edited_file_or_a_folder_in_the_way(tmp_path):
    from bevclassic.presets import PRESETS, write_mirror

    out = tmp_path / "mirror"
    assert len(write_mirror(out)) == len(PRESETS)
    assert len(write_mirror(out)) == len(PRESETS)  # the same files: nothing to keep
    (out / "fast.json").write_text("{}")
    with pytest.raises(ConfigError, match="fast.json already there"):
        write_mirror(out)
    assert (out / "fast.json").read_text() == "{}"
    (out / "fast.json").unlink()
    (out / "fast.json").mkdir()
    with pytest.raises(ConfigError, match="fast.json already there"):
        write_mirror(out)
