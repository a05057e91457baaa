"""Localizer, multi-frame fusion, eval runs: resumable, nothing dropped, strict config.

The eval tests plug in test-only stages ("test-planted" retriever and aligner) whose
answers are planted per sample, so every outcome (exact hit, 1.5 m off, wrong cell,
declined, raising) is known in advance and the pipeline's bookkeeping can be checked
exactly. The real stages are exercised by the benchmarks under eval/.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from bevclassic.dataset import Dataset, DatasetWriter, Sample, read_predictions
from bevclassic.errors import ConfigError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import CLASSES, BEVRaster, MapRaster, render_query
from bevclassic.registry import register
from bevclassic.stages import Alignment, Candidate, Retrieval

# --- planted test-only stages -----------------------------------------------------------
PLANTED: dict[str, dict] = {}   # query digest -> planned outcome
CALLS: list[str] = []           # digests the aligner was asked about (to detect re-work)


def digest(layers: np.ndarray) -> str:
    return hashlib.sha1((np.asarray(layers) >= 0.5).tobytes()).hexdigest()


@register("retriever", "test-planted")
class PlantedRetriever:
    """Test only: answers the cell planted for this query."""

    @dataclass(frozen=True)
    class Config:
        pass

    def __init__(self, config):
        self.config = config

    def prepare(self, window, grid):
        return grid

    def retrieve(self, query, index):
        plan = PLANTED[digest(query.layers)]
        n = index.cells
        scores = np.full((n, n), 0.1)
        if plan.get("retrieval_fails"):
            return Retrieval.failed("query has no valid pixels", n)
        cell = tuple(plan["cell"])
        scores[cell] = 0.9
        cands = (Candidate(cell, 0.9),) + tuple(Candidate(tuple(c), 0.5) for c in plan.get("more", []))
        return Retrieval(cands, scores, 0.4, True, "", {"surface": scores})


@register("aligner", "test-planted")
class PlantedAligner:
    """Test only: answers the pose planted for this query and candidate cell."""

    @dataclass(frozen=True)
    class Config:
        pass

    def __init__(self, config):
        self.config = config

    def align(self, query, window, grid, candidate):
        key = digest(query.layers)
        CALLS.append(key)
        plan = PLANTED[key]
        if plan.get("raise"):
            raise RuntimeError("planted failure inside the aligner")
        per_cell = plan.get("poses", {})
        pose, conf = per_cell.get(tuple(candidate.cell), (plan.get("pose"), plan.get("conf", 0.8)))
        if pose is None:
            return Alignment.failed("too few inliers", confidence=0.05)
        return Alignment(pose, True, "", conf, 12)


TEST_CONFIG = {"retriever": {"name": "test-planted"}, "aligner": {"name": "test-planted"}}


# --- a small dataset with planted outcomes --------------------------------------------------
def _map(size_m=600.0, res=0.5, seed=0) -> MapRaster:
    frame = MapFrame((1000.0, 2000.0, 1000.0 + size_m, 2000.0 + size_m), res)
    rng = np.random.default_rng(seed)
    h, w = frame.shape
    layers = np.zeros((len(CLASSES), h, w), bool)
    for _ in range(60):
        c = rng.integers(0, len(CLASSES))
        r0, c0 = rng.integers(0, h - 40), rng.integers(0, w - 40)
        layers[c, r0:r0 + rng.integers(5, 40), c0:c0 + rng.integers(5, 40)] = True
    return MapRaster(layers, CLASSES, frame)


def make_planted_dataset(root: Path, n: int = 16, seed: int = 1) -> list[dict]:
    """Samples with planned outcomes; returns the plans in sample order."""
    rng = np.random.default_rng(seed)
    m = _map()
    w = DatasetWriter(root)
    map_rel = w.add_map("town", m)
    plans = []
    qframe = EgoFrame((32, 32), 0.5)
    for i in range(n):
        # two samples share each window (index reuse); windows differ between pairs
        wx = 1000.0 + 20.0 * (i // 2 % 5)
        wy = 2000.0 + 10.0 * (i // 2 % 7)
        window = (wx, wy, wx + 500.0, wy + 500.0)
        grid = SearchGrid(window, 10)
        if i == 3:  # truth exactly on the window's east edge: belongs to the last column
            truth = Pose2D(window[2], wy + 123.0, 0.3)
        else:
            truth = Pose2D(float(rng.uniform(wx + 5, wx + 495)), float(rng.uniform(wy + 5, wy + 495)),
                           float(rng.uniform(-math.pi, math.pi)))
        tc = grid.cell_of(truth.xy)
        kind = i % 8
        dpos = [0.0, 1.5, 0.999, 6.0, 40.0, 0.2, 0.0, 3.0][kind]
        dyaw = math.radians([0.5, 2.9, 6.0, 0.0, 10.0, 1.0, 0.0, 4.9][kind])
        ang = rng.uniform(0, 2 * math.pi)
        pose = Pose2D(truth.x + dpos * math.cos(ang), truth.y + dpos * math.sin(ang), truth.yaw + dyaw)
        cell = tc if kind in (0, 1, 2, 5) else (min(9, tc[0] + 1), tc[1]) if kind in (3, 7) else (
            (tc[0] + 5) % 10, (tc[1] + 5) % 10)
        plan = {"cell": cell, "pose": pose}
        if kind == 6:
            plan = {"cell": cell, "pose": None}            # alignment declines
        if i == 9:
            plan = {"cell": cell, "retrieval_fails": True}  # retrieval fails
        if i == 12:
            plan = {"cell": cell, "raise": True}            # exception inside a stage
        layers = rng.random((len(CLASSES),) + qframe.shape) < 0.3
        q = BEVRaster(layers.astype(np.float32), CLASSES, qframe)
        qrel, _ = w.write_query(f"s{i:03d}", q)
        PLANTED[digest(layers)] = plan
        ctx = {"night": bool(i % 3 == 0), "rain": bool(i % 4 == 1)}
        w.add_sample(Sample(f"s{i:03d}", map_rel, window, truth, qrel, 0.5, context=ctx))
        plans.append(plan)
    w.close()
    return plans


@pytest.fixture
def planted(tmp_path):
    ds = tmp_path / "ds"
    plans = make_planted_dataset(ds)
    return ds, plans


# --- tests ------------------------------------------------------------------------------
def test_eval_writes_every_sample_and_failures_as_ok_false(planted, tmp_path):
    from bevclassic.evaluation import evaluate

    ds, plans = planted
    run = evaluate(ds, tmp_path / "run", TEST_CONFIG, label="test", plots=False)
    preds = read_predictions(tmp_path / "run" / "predictions.jsonl")
    assert run.new == 16 and len(preds) == 16
    assert preds["s012"].ok is False and "planted failure inside the aligner" in preds["s012"].extra["reason"]
    assert preds["s009"].ok is False and preds["s009"].extra["reason"].startswith("retrieval:")
    assert preds["s006"].ok is False and "too few inliers" in preds["s006"].extra["reason"]
    assert preds["s006"].cell == tuple(plans[6]["cell"])  # the coarse answer is kept
    assert preds["s000"].ok and preds["s000"].pose.distance(plans[0]["pose"]) < 1e-6
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["localizer"]["retriever"] == {"name": "test-planted", "options": {}}
    assert cfg["localizer"]["frames"] == 1


def test_resume_loses_nothing_and_duplicates_nothing(planted, tmp_path):
    from bevclassic.evaluation import evaluate

    ds, _ = planted
    out = tmp_path / "run"
    evaluate(ds, out, TEST_CONFIG, limit=5, plots=False)
    path = out / "predictions.jsonl"
    before = path.read_bytes()
    assert len(before.splitlines()) == 5
    # a run killed while writing line 6 leaves a torn line without its newline
    with open(path, "ab") as f:
        f.write(b'{"id": "s005", "cell": [1, ')
    CALLS.clear()
    run = evaluate(ds, out, TEST_CONFIG, plots=False)
    after = path.read_bytes()
    assert after.startswith(before)  # finished lines untouched
    ids = [json.loads(line)["id"] for line in after.splitlines()]
    assert sorted(ids) == [f"s{i:03d}" for i in range(16)]  # torn line redone, no duplicates
    assert run.skipped == 5 and run.new == 11
    done_first = {digest_of_sample(ds, f"s{i:03d}") for i in range(5)}
    assert not done_first & set(CALLS)  # finished samples were not localized again
    # a third call re-tries only the sample whose run raised (s012, planted); every other line stays
    CALLS.clear()
    again = evaluate(ds, out, TEST_CONFIG, plots=False)
    assert again.retried == 1 and again.new == 1 and len(CALLS) == 1
    lines = {json.loads(line)["id"]: line for line in path.read_bytes().splitlines()}
    assert sorted(lines) == sorted(ids)  # still one line per sample
    assert {k: v for k, v in lines.items() if k != "s012"} == {
        json.loads(line)["id"]: line for line in after.splitlines() if json.loads(line)["id"] != "s012"}


def digest_of_sample(root: Path, sid: str) -> str:
    d = Dataset(root)
    return digest(d.load_query(d[sid]).layers)


def test_resume_with_another_config_refuses(planted, tmp_path):
    from bevclassic.evaluation import evaluate

    ds, _ = planted
    evaluate(ds, tmp_path / "run", TEST_CONFIG, limit=2, plots=False)
    with pytest.raises(ConfigError, match="different dataset or localizer config"):
        evaluate(ds, tmp_path / "run", dict(TEST_CONFIG, top_k=2), plots=False)


def test_unknown_config_keys_raise():
    from bevclassic.localizer import Localizer, LocalizerConfig
    from bevclassic.presets import resolve

    with pytest.raises(ConfigError, match="frmaes.*did you mean 'frames'"):
        LocalizerConfig.from_mapping({"frmaes": 2})
    with pytest.raises(ConfigError, match="optionz"):
        LocalizerConfig.from_mapping({"retriever": {"name": "x", "optionz": {}}})
    with pytest.raises(ConfigError, match="unknown key 'bogus'"):
        Localizer(dict(TEST_CONFIG, aligner={"name": "test-planted", "options": {"bogus": 1}}))
    with pytest.raises(ConfigError, match="unknown retriever 'no-such-stage'"):
        Localizer({"retriever": {"name": "no-such-stage"}, "aligner": {"name": "test-planted"}})
    with pytest.raises(ConfigError, match="unknown preset 'fsat'.*did you mean 'fast'"):
        resolve("fsat")
    with pytest.raises(ConfigError, match="top_k"):
        resolve("fast", {"top_k": 0})
    with pytest.raises(ConfigError, match="fuse"):
        resolve("fast", {"fuse": "median"})


def test_top_k_keeps_the_most_confident_distinct_candidate(tmp_path):
    from bevclassic.localizer import Localizer

    m = _map()
    grid = SearchGrid((1000.0, 2000.0, 1500.0, 2500.0), 10)
    window = m.crop(grid.window)
    layers = np.zeros((len(CLASSES), 32, 32), bool)
    layers[0, 3:9, 4:20] = True
    q = BEVRaster(layers.astype(np.float32), CLASSES, EgoFrame((32, 32), 0.5))
    good = Pose2D(1260.0, 2240.0, 0.1)
    PLANTED[digest(layers)] = {"cell": (0, 0), "more": [(0, 1), (5, 5)],
                               "poses": {(0, 0): (Pose2D(1010.0, 2490.0, 0.0), 0.3),
                                         (5, 5): (good, 0.9)}}
    from bevclassic.stages import SensorInput

    inputs = SensorInput({}, {}, None, q)
    loc = Localizer(dict(TEST_CONFIG, top_k=2))
    r = loc.localize(inputs, window, grid)
    # (0, 1) is skipped: its 3x3 block overlaps (0, 0)'s, so the second aligned is (5, 5)
    assert [a.candidate.cell for a in r.aligned] == [(0, 0), (5, 5)]
    assert r.ok and r.pose == good and r.cell == (0, 0) and r.confidence == pytest.approx(0.9)
    assert set(r.timings) >= {"segment", "fuse", "prepare", "retrieve", "align", "total"}
    one = Localizer(dict(TEST_CONFIG, top_k=1)).localize(inputs, window, grid)
    assert one.pose == Pose2D(1010.0, 2490.0, 0.0)
    declined = Localizer(dict(TEST_CONFIG, top_k=1, min_confidence=0.5)).localize(inputs, window, grid)
    assert not declined.ok and declined.pose is None and "min_confidence" in declined.reason


def test_history_frame_lands_on_the_right_ego_pixels():
    from bevclassic.segmentation.query import accumulate_frames

    frame = EgoFrame((80, 80), 0.5)
    # history frame: one 2 x 2 m blob at ego (x=6, y=-4) of the earlier ego frame
    hist = np.zeros((len(CLASSES),) + frame.shape, np.float32)
    rc = frame.rowcol(np.array([6.0, -4.0]))
    hist[1, rc[0] - 2:rc[0] + 2, rc[1] - 2:rc[1] + 2] = 1.0
    rel = Pose2D(-5.0, 1.5, math.radians(30))  # the earlier frame, seen from now
    current = BEVRaster(np.zeros_like(hist), CLASSES, frame, np.zeros(frame.shape, bool))
    fused = accumulate_frames(current, [(BEVRaster(hist, CLASSES, frame), rel)], fuse="max")
    expect = rel.transform(np.array([[6.0, -4.0]]))[0]
    ys, xs = np.nonzero(fused.layers[1] > 0.5)
    centre = frame.to_ego(np.array([xs.mean() + 0.5, ys.mean() + 0.5]))
    assert np.linalg.norm(centre - expect) < 0.3  # within a pixel of the composed position
    # where the current frame saw nothing, validity comes from the warped history frame only
    assert fused.valid[frame.rowcol(expect)[0], frame.rowcol(expect)[1]]
    assert not fused.valid[0, 79]  # that corner is outside the rotated, shifted history frame


@pytest.mark.parametrize("fuse", ["max", "mean"])
def test_accumulated_history_matches_rendering_at_the_current_pose(fuse):
    """Round trip through the map: render at the earlier pose, fuse into now, compare."""
    from bevclassic.segmentation.query import accumulate_frames

    m = _map(seed=3)
    frame = EgoFrame((120, 120), 0.5)
    now = Pose2D(1300.0, 2300.0, 0.7)
    rel = Pose2D(-8.0, 2.0, -0.2)
    earlier = now @ rel
    cur = render_query(m, now, frame)
    old = render_query(m, earlier, frame)
    blind = BEVRaster(np.zeros_like(cur.layers), CLASSES, frame, np.zeros(frame.shape, bool))
    fused = accumulate_frames(blind, [(old, rel)], fuse=fuse)
    both = fused.valid
    assert both.mean() > 0.6
    agree = ((fused.layers >= 0.5) == (cur.layers >= 0.5))[:, both].mean()
    assert agree > 0.985  # nearest-neighbour rendering differs only on class boundaries
    # fusing with a truthful current frame keeps the current content where both saw it
    fused2 = accumulate_frames(cur, [(old, rel)], fuse=fuse)
    assert ((fused2.layers >= 0.5) == (cur.layers >= 0.5))[:, cur.valid].mean() > 0.985


def test_mean_fusion_fades_a_one_frame_false_positive():
    from bevclassic.segmentation.query import accumulate_frames

    frame = EgoFrame((40, 40), 0.5)
    base = np.zeros((len(CLASSES),) + frame.shape, np.float32)
    base[0, 10:30, 15:25] = 1.0
    spurious = base.copy()
    spurious[5, 2:6, 2:6] = 1.0
    frames = [(BEVRaster(base, CLASSES, frame), Pose2D.identity()) for _ in range(3)]
    mean = accumulate_frames(BEVRaster(spurious, CLASSES, frame), frames, fuse="mean")
    mx = accumulate_frames(BEVRaster(spurious, CLASSES, frame), frames, fuse="max")
    assert mean.layers[5, 3, 3] == pytest.approx(0.25) and mx.layers[5, 3, 3] == pytest.approx(1.0)
    assert mean.layers[0, 20, 20] == pytest.approx(1.0)


def test_frames_config_uses_the_most_recent_history(tmp_path):
    from bevclassic.localizer import load_inputs

    m = _map()
    w = DatasetWriter(tmp_path / "ds")
    rel_map = w.add_map("town", m)
    frame = EgoFrame((16, 16), 0.5)
    hist = []
    for j in range(3):
        layers = np.zeros((len(CLASSES),) + frame.shape, bool)
        layers[j, :, :] = True
        qrel, _ = w.write_query(f"h{j}", BEVRaster(layers.astype(np.float32), CLASSES, frame))
        hist.append({"query": qrel, "rel_pose": {"x": -2.0 * (3 - j), "y": 0.0, "yaw": 0.0}})
    qrel, _ = w.write_query("now", BEVRaster(np.zeros((6, 16, 16), np.float32), CLASSES, frame))
    w.add_sample({"id": "a", "map": rel_map, "pose": {"x": 1100.0, "y": 2100.0, "yaw": 0.0},
                  "query": qrel, "history": hist})
    w.close()
    d = Dataset(tmp_path / "ds")
    _, h1 = load_inputs(d, d["a"], frames=1)
    _, h3 = load_inputs(d, d["a"], frames=3)
    assert h1 == [] and [p.x for _, p in h3] == [-4.0, -2.0]  # oldest first, the two most recent
    assert h3[-1][0].layers[2].all()


def test_ncc_selection_compares_blocks_by_one_score_and_margin_gates_the_second_cell():
    """A confident wrong answer in the top cell loses to the right pose of the second cell
    under ``select: ncc`` (the query's NCC at each pose), not under ``select: confidence``;
    with a coarse margin above ``top_k_margin`` the second cell is not aligned at all."""
    from bevclassic.localizer import Localizer
    from bevclassic.stages import SensorInput

    m = _map(seed=3)
    grid = SearchGrid((1000.0, 2000.0, 1500.0, 2500.0), 10)
    window = m.crop(grid.window)
    good = Pose2D(1275.0, 2230.0, 0.4)
    wrong = Pose2D(1030.0, 2470.0, -1.0)
    q = render_query(m, good)
    PLANTED[digest(q.layers)] = {"cell": (0, 0), "more": [(5, 5)],
                                 "poses": {(0, 0): (wrong, 0.9), (5, 5): (good, 0.3)}}
    inputs = SensorInput({}, {}, None, q)
    by_conf = Localizer(dict(TEST_CONFIG, top_k=2)).localize(inputs, window, grid)
    assert by_conf.pose == wrong
    by_ncc = Localizer(dict(TEST_CONFIG, top_k=2, select="ncc")).localize(inputs, window, grid)
    assert by_ncc.pose == good and by_ncc.cell == (0, 0)
    assert by_ncc.aligned[1].score > 0.98  # the rendering itself, re-sampled once
    assert by_ncc.aligned[0].score < 0.5
    # the planted retrieval's margin is 0.4: above top_k_margin 0.3, only the top cell is aligned
    gated = Localizer(dict(TEST_CONFIG, top_k=2, select="ncc", top_k_margin=0.3)).localize(
        inputs, window, grid)
    assert [a.candidate.cell for a in gated.aligned] == [(0, 0)] and gated.pose == wrong
    # a gain below select_min_gain does not overturn the coarse rank
    gain = by_ncc.aligned[1].score - by_ncc.aligned[0].score
    for min_gain, expect in ((gain + 1e-3, wrong), (gain - 1e-3, good)):
        r = Localizer(dict(TEST_CONFIG, top_k=2, select="ncc", select_min_gain=min_gain)).localize(
            inputs, window, grid)
        assert len(r.aligned) == 2 and r.pose == expect
    with pytest.raises(ConfigError, match="top_k_margin"):
        Localizer(dict(TEST_CONFIG, top_k_margin=1.5))


#: the accuracy gate (issue 17): 20 noisy queries of a 500 m synthetic town (seed 7, a tuning
#: seed; one window, so the coarse index is built once) localized with ``fast``. Measured at
#: this commit: 19/20 within 2 m and 19/20 within 1 m; with the refinement levels removed
#: (``resolutions=[2.0]``: 2 m/px level 0 only) 19/20 within 2 m but only 13/20 within 1 m, so
#: both floors are asserted (each the measurement minus a margin for platform noise).
GATE_MIN_R2M, GATE_MIN_R1M = 17, 16


def test_accuracy_gate_fast_on_noisy_queries(tmp_path):
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "gate", seed=7, samples=20, level="noisy", town_size_m=500.0, window_m=500.0)
    ds = Dataset(tmp_path / "gate")
    loc = Localizer(resolve("fast")[1])
    errors = []
    for s in ds:
        r = loc.localize_sample(ds, s)
        errors.append(r.pose.distance(s.pose) if r.ok else math.inf)
    within2, within1 = sum(e <= 2.0 for e in errors), sum(e <= 1.0 for e in errors)
    assert within2 >= GATE_MIN_R2M and within1 >= GATE_MIN_R1M, (
        f"fine stage regressed: {within2}/20 within 2 m (floor {GATE_MIN_R2M}), {within1}/20 within 1 m "
        f"(floor {GATE_MIN_R1M}); errors {[round(e, 1) for e in errors]}")
