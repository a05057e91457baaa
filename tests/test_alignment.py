"""Fine aligners recover known SE(2) poses, decline foreign queries, and refuse bad options."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic import registry
from bevclassic.errors import ConfigError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D, wrap_angle
from bevclassic.grid import SearchGrid
from bevclassic.raster import BEVRaster, render_query
from bevclassic.stages import Aligner, Candidate

ALIGNERS = ["correlation", "ecc", "orb", "sift", "akaze"]


def _threshold(name: str) -> float:
    import sys

    return sys.modules[registry.get("aligner", name).cls.__module__].CONFIDENCE_THRESHOLD


@pytest.fixture(scope="module")
def town():
    from bevclassic.synth import make_town

    return make_town(41, size_m=600.0)


@pytest.fixture(scope="module")
def other_town():
    from bevclassic.synth import make_town

    return make_town(42, size_m=600.0)


def _rich_pose(town, seed: int) -> Pose2D:
    """A deterministic drive pose whose view holds markings and junction structure."""
    from bevclassic.synth import sample_drive_pose

    rng = np.random.default_rng(seed)
    for _ in range(200):
        p = sample_drive_pose(town, rng, margin_m=80.0)
        q = render_query(town.map, p)
        frac = q.layers.reshape(len(q.classes), -1).mean(axis=1)
        da, ped = frac[q.classes.index("drivable_area")], frac[q.classes.index("ped_crossing")]
        if da > 0.12 and ped > 0.002:
            return p
    raise AssertionError("no informative pose found in the test town")


def _window_around(town, pose: Pose2D, offset=(60.0, -80.0)):
    """A 500 m window (pixel-aligned) holding ``pose``, its centre offset from it."""
    x0 = min(max(round((pose.x + offset[0] - 250.0) * 2) / 2, town.bounds[0]), town.bounds[2] - 500.0)
    y0 = min(max(round((pose.y + offset[1] - 250.0) * 2) / 2, town.bounds[1]), town.bounds[3] - 500.0)
    win = (x0, y0, x0 + 500.0, y0 + 500.0)
    return town.map.crop(win), SearchGrid(win, 10)


@pytest.fixture(scope="module")
def scene(town):
    pose = _rich_pose(town, 7)
    window, grid = _window_around(town, pose)
    return pose, render_query(town.map, pose), window, grid


@pytest.mark.parametrize("name", ALIGNERS)
def test_recovers_known_pose_on_clean_raster(scene, name):
    pose, query, window, grid = scene
    aligner = registry.create("aligner", name)
    assert isinstance(aligner, Aligner)
    a = aligner.align(query, window, grid, Candidate(grid.cell_of(pose.xy), 1.0))
    assert a.ok, a.reason
    assert a.pose.distance(pose) < 0.5
    assert math.degrees(a.pose.yaw_error(pose)) < 0.5
    assert a.confidence >= _threshold(name)
    # the transform maps the query's ego origin onto the true position in window pixels
    centre_q = np.r_[query.frame.to_pixel(np.zeros(2)), 1.0]
    uv = a.transform @ centre_q
    true_uv = window.frame.to_pixel(pose.xy)
    np.testing.assert_allclose(uv[:2] / uv[2], true_uv, atol=1.0)  # 0.5 m at 0.5 m/px


def test_homography_model_recovers_pose(scene):
    pose, query, window, grid = scene
    a = registry.create("aligner", "sift", {"model": "homography"}).align(
        query, window, grid, Candidate(grid.cell_of(pose.xy), 1.0))
    assert a.ok, a.reason
    assert a.pose.distance(pose) < 0.5 and math.degrees(a.pose.yaw_error(pose)) < 0.5


def test_correlation_uses_a_coarse_pose_hypothesis(scene):
    pose, query, window, grid = scene
    hyp = Pose2D(pose.x + 3.0, pose.y - 2.0, wrap_angle(pose.yaw + math.radians(4.0)))
    a = registry.create("aligner", "correlation").align(
        query, window, grid, Candidate(grid.cell_of(pose.xy), 1.0, hyp))
    assert a.ok, a.reason
    assert a.pose.distance(pose) < 0.5 and math.degrees(a.pose.yaw_error(pose)) < 0.5
    # the sweep stayed around the seed heading instead of the full circle
    yaws = a.debug["level0_yaws_deg"]
    assert len(yaws) < 20
    assert np.all(np.abs((yaws - math.degrees(hyp.yaw) + 180) % 360 - 180) <= 9.0 + 1e-6)


def test_block_clipped_at_window_edge(town):
    """Truth in a corner cell: the 3x3 block is clipped to 2x2 cells, scale unchanged."""
    pose = _rich_pose(town, 11)
    size, cells = 250.0, 5  # 50 m cells, like the paper's grid, on a smaller window
    # per axis, put the truth 25 m inside whichever window edge keeps the window in the town
    x0 = pose.x - 25.0 if pose.x - 25.0 + size <= town.bounds[2] else pose.x + 25.0 - size
    y0 = pose.y - 25.0 if pose.y - 25.0 + size <= town.bounds[3] else pose.y + 25.0 - size
    x0, y0 = round(x0 * 2) / 2, round(y0 * 2) / 2
    win = (x0, y0, x0 + size, y0 + size)
    window, grid = town.map.crop(win), SearchGrid(win, cells)
    cell = grid.cell_of(pose.xy)
    assert cell[0] in (0, cells - 1) and cell[1] in (0, cells - 1)
    b = grid.block_bounds(*cell)
    assert (b[2] - b[0], b[3] - b[1]) == (100.0, 100.0)
    a = registry.create("aligner", "correlation").align(render_query(town.map, pose), window, grid,
                                                         Candidate(cell, 1.0))
    assert a.ok and a.pose.distance(pose) < 0.5
    assert grid.block_bounds(*cell) == a.debug["block"]


@pytest.mark.parametrize("name", ALIGNERS)
def test_foreign_query_is_not_a_confident_fix(scene, other_town, name):
    """Queries from another town: declined or below the documented confidence threshold."""
    _pose, _query, window, grid = scene
    from bevclassic.synth import sample_drive_pose

    rng = np.random.default_rng(3)
    aligner = registry.create("aligner", name)
    for _ in range(3):
        foreign = render_query(other_town.map, sample_drive_pose(other_town, rng, margin_m=60.0))
        a = aligner.align(foreign, window, grid, Candidate((4, 4), 1.0))
        assert (not a.ok) or a.confidence < _threshold(name), (a.pose, a.confidence)
        if not a.ok:
            assert a.reason


@pytest.mark.parametrize("name", ALIGNERS)
def test_unknown_config_key_raises(name):
    with pytest.raises(ConfigError, match="unknown key 'bogus'"):
        registry.create("aligner", name, {"bogus": 1})


@pytest.mark.parametrize("name,options,match", [
    ("correlation", {"resolutions": [2.0, 1.0], "heading_steps_deg": [3.0]}, "heading_steps_deg"),
    ("correlation", {"refine_variance": "sometimes"}, "refine_variance"),
    ("correlation", {"seed_margin": -0.1}, "seed_margin"),
    ("correlation", {"shared_window_m": -1.0}, "shared_window_m"),
    ("correlation", {"marking_reach": "far"}, "marking_reach"),
    ("correlation", {"marking_reach": "seen", "refine_variance": "exact"}, "marking_reach"),
    ("orb", {"model": "affine"}, "model"),
    ("sift", {"ratio": 1.5}, "ratio"),
    ("ecc", {"gauss_filter": 4}, "gauss_filter"),
    ("ecc", {"correlation": {"bogus": 1}}, "bogus"),
])
def test_bad_option_values_raise(name, options, match):
    with pytest.raises(ConfigError, match=match):
        registry.create("aligner", name, options)


@pytest.mark.parametrize("name", ALIGNERS)
def test_query_without_observed_pixels_fails_with_reason(scene, name):
    _pose, query, window, grid = scene
    blind = BEVRaster(query.layers, query.classes, query.frame, np.zeros(query.shape, bool))
    a = registry.create("aligner", name).align(blind, window, grid, Candidate((4, 4), 1.0))
    assert not a.ok and a.reason


def test_unknown_query_pixels_do_not_count(scene):
    """Garbage in the unknown part of a query must not move the answer."""
    pose, query, window, grid = scene
    rng = np.random.default_rng(0)
    valid = query.valid.copy()
    valid[:, :80] = False  # the left 40 m are unknown ...
    layers = query.layers.copy()
    layers[:, ~valid] = rng.random((len(query.classes), int((~valid).sum()))) > 0.5  # ... and noise
    q = BEVRaster(layers, query.classes, query.frame, valid)
    a = registry.create("aligner", "correlation").align(q, window, grid, Candidate(grid.cell_of(pose.xy), 1.0))
    assert a.ok and a.pose.distance(pose) < 0.5


def test_masked_ncc_matches_direct_formula():
    from bevclassic.ncc import MapSpectrum
    from bevclassic.ncc import joint_ncc as masked_ncc

    rng = np.random.default_rng(1)
    m = rng.random((3, 20, 22)).astype(np.float32)
    t = rng.random((2, 3, 7, 6)).astype(np.float32)
    mask = (rng.random((2, 7, 6)) > 0.3).astype(np.float32)
    t[:, 2] = 0.25  # constant class: zero once centred
    out = masked_ncc(MapSpectrum(m, (7, 6)), t, mask)
    assert out.shape == (2, 14, 17)
    for k, i, j in [(0, 0, 0), (1, 5, 9), (1, 13, 16)]:
        sel = mask[k] > 0
        q = t[k][:, sel]
        p = m[:, i:i + 7, j:j + 6][:, sel]
        q = q - q.mean(axis=1, keepdims=True)
        p = p - p.mean(axis=1, keepdims=True)
        assert out[k, i, j] == pytest.approx((q * p).sum() / math.sqrt((q * q).sum() * (p * p).sum()),
                                             abs=1e-4)


def test_transform_check_rejects_scale_and_shear():
    from bevclassic.alignment._search import pose_from_transform

    qf = EgoFrame.square(100.0, 0.5)
    mf = MapFrame((0.0, 0.0, 200.0, 200.0), 0.5)
    pose = Pose2D(100.0, 90.0, 0.3)
    from bevclassic.geometry import pixel_transform

    t = pixel_transform(mf.pixel_from_world(), pose, qf.pixel_from_ego())
    c = pose_from_transform(t, qf, mf)
    assert c.pose.distance(pose) < 1e-9 and abs(c.pose.yaw - 0.3) < 1e-9
    assert c.reason_not_rigid(max_scale_error=0.1, max_skew_deg=5) == ""
    scaled = t @ np.diag([1.3, 1.3, 1.0])
    assert "scale" in pose_from_transform(scaled, qf, mf).reason_not_rigid(max_scale_error=0.1,
                                                                             max_skew_deg=5)
    sheared = t @ np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    why = pose_from_transform(sheared, qf, mf).reason_not_rigid(max_scale_error=0.5, max_skew_deg=5)
    assert "shear" in why
    mirrored = t @ np.diag([-1.0, 1.0, 1.0])
    assert "mirror" in pose_from_transform(mirrored, qf, mf).reason_not_rigid(max_scale_error=0.5,
                                                                             max_skew_deg=5)


@pytest.mark.parametrize("name", ["correlation", "ecc"])
def test_map_coarser_than_the_finest_search_level(town, name):
    """A 1 m/px map (finer search levels than the map) still aligns: the canvas must be
    whole pixels at both resolutions."""
    from bevclassic.raster import MapRaster

    pose = _rich_pose(town, 7)
    coarse = MapRaster(town.map.layers[:, ::2, ::2], town.map.classes,
                       MapFrame(town.map.frame.bounds, 1.0))
    x0 = math.floor(pose.x - 230.0)
    y0 = math.floor(pose.y - 270.0)
    b = coarse.bounds
    win = (min(max(x0, b[0]), b[2] - 500.0), min(max(y0, b[1]), b[3] - 500.0))
    win = win + (win[0] + 500.0, win[1] + 500.0)
    window, grid = coarse.crop(win), SearchGrid(win, 10)
    query = render_query(coarse, pose, EgoFrame.square(100.0, 1.0))
    res = registry.create("aligner", name).align(query, window, grid,
                                                 Candidate(grid.cell_of(pose.xy), 1.0))
    assert res.ok, res.reason
    assert res.pose.distance(pose) < 1.0
    assert math.degrees(res.pose.yaw_error(pose)) < 1.0


def test_shared_variance_ncc_matches_masked_ncc_for_one_mask():
    """With every template under the same mask, the shared-variance NCC is the exact one."""
    from bevclassic.ncc import MapSpectrum, map_variance
    from bevclassic.ncc import joint_ncc as masked_ncc
    from bevclassic.ncc import joint_ncc_shared_var as masked_ncc_shared_var

    rng = np.random.default_rng(2)
    m = rng.random((3, 24, 21)).astype(np.float32)
    t = rng.random((3, 3, 8, 7)).astype(np.float32)
    t[:, 1] = 0.0  # a class the query never sees: its FFTs are skipped, its map variance is not
    mask = (rng.random((8, 7)) > 0.4).astype(np.float32)
    masks = np.repeat(mask[None], 3, axis=0)
    spec = MapSpectrum(m, (8, 7))
    exact = masked_ncc(spec, t, masks)
    shared = masked_ncc_shared_var(spec, t, masks, map_variance(spec, mask))
    np.testing.assert_allclose(shared, exact, atol=1e-4)


def test_coarse_pose_basin_is_kept_unless_beaten_by_the_margin():
    """The seed's basin (flag True) stays the answer against a flipped or slid state that
    scores higher by less than ``seed_margin``; a clear winner still replaces it."""
    from bevclassic.alignment.correlation import _alternatives, _answer

    seed = (10.0, np.array([100.0, 200.0]), 0.800, 0.90, True)
    flip = (190.0, np.array([101.0, 230.0]), 0.810, 0.91, False)
    slid = (10.5, np.array([100.0, 209.0]), 0.805, 0.89, False)
    same = (10.2, np.array([100.3, 200.2]), 0.799, 0.90, False)  # the seed's own basin again
    states = [flip, seed, slid, same]
    assert _answer(states, 0.0) is flip  # no margin: the best last-level score wins
    assert _answer(states, 0.02) is seed
    assert _answer(states, 0.005) is flip
    assert _answer([flip, slid], 0.02) is flip  # no seeded state: the best wins
    alts = _alternatives(states, seed)
    assert [round(s, 3) for _p, s, _s0 in alts] == [0.810, 0.805]  # best first, answer's basin dropped
    assert isinstance(alts[0][0], Pose2D) and alts[0][0].distance(Pose2D(101.0, 230.0, 0.0)) < 1e-9
    assert alts[0][2] == pytest.approx(0.91)


def test_alignment_reports_its_alternatives(scene):
    pose, query, window, grid = scene
    a = registry.create("aligner", "correlation").align(
        query, window, grid, Candidate(grid.cell_of(pose.xy), 1.0))
    alts = a.debug["alternatives"]
    assert all(isinstance(p, Pose2D) and -1 <= s <= 1 and -1 <= s0 <= 1 for p, s, s0 in alts)
    assert [s for _p, s, _ in alts] == sorted((s for _p, s, _ in alts), reverse=True)
    assert all(p.distance(a.pose) >= 1.0 or math.degrees(p.yaw_error(a.pose)) >= 3.0 for p, _s, _ in alts)
    for key in ("level0_best", "level0_second", "level0_states", "level0_best_surface", "level0_yaws_deg"):
        assert key in a.debug


def test_grouped_ncc_matches_direct_formula_with_a_marking_reach():
    """Marking classes centred and normalised under the mask within the reach, the others under
    the whole mask, one joint NCC: the grouped spectrum gives the direct formula."""
    from bevclassic.ncc import GroupedMapSpectrum as _GroupedSpectrum

    rng = np.random.default_rng(3)
    m = rng.random((4, 26, 25)).astype(np.float32)
    t = rng.random((2, 4, 10, 10)).astype(np.float32)
    mask = (rng.random((10, 10)) > 0.3).astype(np.float32)
    masks = np.repeat(mask[None], 2, axis=0)
    disc = np.zeros((10, 10), np.float32)
    disc[2:8, 3:8] = 1.0
    mark = np.array([1, 3])
    spec = _GroupedSpectrum(m, (10, 10), (mark, disc))
    out = spec.ncc(t, masks, spec.variance(mask))
    assert out.shape == (2, 17, 16)
    for k, i, j in [(0, 0, 0), (1, 7, 4), (0, 16, 15)]:
        num = qe = var = 0.0
        for c in range(4):
            sel = (mask * (disc if c in mark else 1.0)) > 0
            q = t[k, c][sel] - t[k, c][sel].mean()
            p = m[c, i:i + 10, j:j + 10][sel]
            p = p - p.mean()
            num, qe, var = num + (q * p).sum(), qe + (q * q).sum(), var + (p * p).sum()
        assert out[k, i, j] == pytest.approx(num / math.sqrt(qe * var), abs=1e-4)


def test_marking_reach_is_the_farthest_marking_the_query_saw(scene):
    from bevclassic.alignment.correlation import MARKING_REACH_MARGIN_M, marking_reach_m
    from bevclassic.raster import MARKING_CLASSES

    _pose, query, _window, _grid = scene
    h, w = query.shape
    ego = query.frame.to_ego(np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1).reshape(-1, 2))
    far = (np.hypot(ego[:, 0], ego[:, 1]) > 15.0).reshape(h, w)
    layers = query.layers.copy()
    for c in MARKING_CLASSES:  # a segmenter that sees markings up to 15 m only
        layers[query.classes.index(c), far] = 0.0
    near = BEVRaster(layers, query.classes, query.frame, query.valid)
    assert 12.0 < marking_reach_m(near, query.classes) <= 15.0 + MARKING_REACH_MARGIN_M + 0.5
    for c in MARKING_CLASSES:
        layers[query.classes.index(c)] = 0.0
    assert marking_reach_m(BEVRaster(layers, query.classes, query.frame, query.valid), query.classes) == 0.0


def test_flipped_coarse_heading_is_recovered_with_seed_flip(scene):
    """A coarse pose turned 180 deg: its seeds alone never sweep the true heading; with
    ``seed_flip`` level 0 also sweeps the reverse heading and the true pose wins."""
    pose, query, window, grid = scene
    hyp = Pose2D(pose.x + 3.0, pose.y - 2.0, wrap_angle(pose.yaw + math.radians(184.0)))
    cand = Candidate(grid.cell_of(pose.xy), 1.0, hyp)
    plain = registry.create("aligner", "correlation", {"seed_flip": False}).align(query, window, grid, cand)
    assert math.degrees(plain.pose.yaw_error(pose)) > 90.0
    a = registry.create("aligner", "correlation", {"seed_flip": True}).align(query, window, grid, cand)
    assert a.ok, a.reason
    assert a.pose.distance(pose) < 0.5 and math.degrees(a.pose.yaw_error(pose)) < 0.5
    yaws = a.debug["level0_yaws_deg"]
    assert len(yaws) < 20 * 2  # two spans of +-9 deg, not the full circle


def test_level0_counts_markings_only_within_the_reach_the_query_saw(scene):
    """A segmenter that sees paint only up to 15 m: the map's farther markings are no evidence
    against the true placement at level 0 either, so its level-0 score rises (the plain mask
    counts them as missed) and the answer stays on the known pose."""
    from bevclassic.raster import MARKING_CLASSES

    pose, query, window, grid = scene
    h, w = query.shape
    ego = query.frame.to_ego(np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1).reshape(-1, 2))
    far = (np.hypot(ego[:, 0], ego[:, 1]) > 15.0).reshape(h, w)
    layers = query.layers.copy()
    for c in MARKING_CLASSES:
        layers[query.classes.index(c), far] = 0.0
    near = BEVRaster(layers, query.classes, query.frame, query.valid)
    cand = Candidate(grid.cell_of(pose.xy), 1.0, pose=Pose2D(pose.x + 2.0, pose.y - 1.0, pose.yaw + 0.05))
    runs = {flag: registry.create("aligner", "correlation", {"level0_marking_reach": flag}).align(
        near, window, grid, cand) for flag in (False, True)}
    assert all(a.ok for a in runs.values())
    assert runs[True].debug["level0_best"] > runs[False].debug["level0_best"] + 0.01
    assert runs[True].pose.distance(pose) < 0.5
    assert math.degrees(runs[True].pose.yaw_error(pose)) < 1.0


def test_last_level_peak_near_refines_a_pose_to_the_known_one(scene):
    """Refined from 0.6 m and 0.6 deg off the known pose, the last level's local search lands on
    it with the score the full search gives its answer there."""
    from bevclassic.alignment.correlation import CorrelationAligner, last_level_peak_near

    pose, query, window, grid = scene
    cand = Candidate(grid.cell_of(pose.xy), 1.0, pose=pose)
    a = registry.create("aligner", "correlation").align(query, window, grid, cand)
    answer = max(a.debug["level2_states"], key=lambda st: st[2])
    off = Pose2D(pose.x + 0.5, pose.y - 0.33, pose.yaw + math.radians(0.6))
    peak = last_level_peak_near(query, window, grid, cand, off, CorrelationAligner.Config())
    assert peak.pose.distance(pose) < 0.3
    assert math.degrees(peak.pose.yaw_error(pose)) < 0.5
    assert peak.score == pytest.approx(answer[2], abs=5e-3)  # same basin; pixel phase of the canvas differs
    far = last_level_peak_near(query, window, grid, cand, Pose2D(pose.x + 6.0, pose.y + 4.0, pose.yaw),
                               CorrelationAligner.Config())
    assert far.pose.distance(pose) > 4.0 and far.score < peak.score  # 1.5 m reach: stays away


def test_last_level_along_road_finds_the_known_pose_from_a_slid_one(scene):
    """Started 12 m along the road from the known pose (a slid answer), the corridor search at the
    last level finds the known pose (within a pixel), above the slid pose's own basin; started 12 m along and turned
    round, it finds it at the reverse heading."""
    from bevclassic.alignment.correlation import CorrelationAligner, last_level_along_road, last_level_peak_near

    pose, query, window, grid = scene
    cfg = CorrelationAligner.Config()
    cand = Candidate(grid.cell_of(pose.xy), 1.0, pose=pose)
    u = np.array([math.cos(pose.yaw), math.sin(pose.yaw)])
    slid = Pose2D(pose.x + 12.0 * u[0], pose.y + 12.0 * u[1], pose.yaw)
    peaks = last_level_along_road(query, window, grid, cand, slid, cfg, reach_m=20.0)
    assert peaks[0].pose.distance(pose) < 0.5 and math.degrees(peaks[0].pose.yaw_error(pose)) < 0.5
    assert peaks[0].score > last_level_peak_near(query, window, grid, cand, slid, cfg).score + 0.05
    assert [p.score for p in peaks] == sorted((p.score for p in peaks), reverse=True)
    turned = Pose2D(slid.x, slid.y, pose.yaw + math.pi)
    best = last_level_along_road(query, window, grid, cand, turned, cfg, reach_m=20.0)[0]
    assert best.pose.distance(pose) < 0.5 and math.degrees(best.pose.yaw_error(pose)) < 0.5
    with pytest.raises(ValueError, match="cover the line"):
        last_level_along_road(query, window, grid, cand, slid, cfg, step_m=5.0, radius_m=2.0)


def test_bench_fine_corridor_counts_a_replacement_only_past_the_margin():
    """eval/bench_fine.py's corridor tally: misses whose corridor best is the truth and beats the answer
    by 0.0201 / 0.0199 are fixed at margins up to 0.02 / 0.01 (either side of 0.02, not at it: a gain
    equal to the margin would be decided by float rounding), a hit whose corridor best lies far off and
    beats it by 0.004 is broken at margin 0 only; a record without a probe keeps its answer."""
    from _eval_modules import load_eval

    bench = load_eval("bench_fine")
    recs = [{"final": {"err": 15.0}, "corridor": {"answer_score": 0.80, "best_score": 0.8201, "best_err": 0.2}},
            {"final": {"err": 12.0}, "corridor": {"answer_score": 0.80, "best_score": 0.8199, "best_err": 0.1}},
            {"final": {"err": 0.3}, "corridor": {"answer_score": 0.90, "best_score": 0.904, "best_err": 30.0}},
            {"final": {"err": 0.5}}, {"final": None}]
    got = {m: (h, f, b) for m, h, f, b in bench.corridor_counts(recs)}
    assert got[0.0] == (3, 2, 1) and got[0.005] == (4, 2, 0) and got[0.01] == (4, 2, 0)
    assert got[0.02] == (3, 1, 0) and got[0.03] == (2, 0, 0)


def test_bench_fine_tells_a_search_loss_from_a_score_loss(scene):
    """eval/bench_fine.py's probe on a right answer: refined from the known pose it finds the
    answer's own basin (a tie, within the canvas' pixel phase); refined from a pose 20 m away
    (a pretend truth the answer missed) it scores lower than the answer: a score loss."""
    from _eval_modules import load_eval

    from bevclassic.localizer import AlignedCandidate, Localizer
    from bevclassic.presets import resolve

    bench = load_eval("bench_fine")
    pose, query, window, grid = scene
    loc = Localizer(resolve("fast")[1])
    cand = Candidate(grid.cell_of(pose.xy), 1.0, pose=pose)
    aligned = AlignedCandidate(0, cand, loc.aligner.align(query, window, grid, cand), 0.0)
    same = bench.search_or_score(loc, query, window, grid, aligned, pose)
    assert same["truth_err"] < 0.3 and abs(same["truth_score"] - same["answer_score"]) < 5e-3
    away = Pose2D(pose.x + 20.0 * math.cos(pose.yaw), pose.y + 20.0 * math.sin(pose.yaw), pose.yaw)
    other = bench.search_or_score(loc, query, window, grid, aligned, away)
    assert other["kind"] == "score" and other["truth_score"] < other["answer_score"] - 0.05


def test_hypotheses_refined_on_one_canvas_keep_their_own_windows_and_peaks(scene):
    """Three hypotheses at one heading refined together (one canvas, one spectrum) land where each
    refined alone does, up to the FFT's rounding: the two whose windows hold the known pose find it,
    the one 13 m away stays inside its own window."""
    from bevclassic.alignment._search import search_region
    from bevclassic.alignment.correlation import (CorrelationAligner, _prepare_levels, _refine,
                                                  _refine_shared)

    pose, query, window, grid = scene
    cfg = CorrelationAligner.Config()
    classes, weights, levels = _prepare_levels(query, window, cfg)
    region = search_region(window, grid, Candidate(grid.cell_of(pose.xy), 1.0))
    yaw = round(math.degrees(pose.yaw) / 3.0) * 3.0  # a level-0 heading
    xys = [np.array([pose.x + 2.0, pose.y - 1.0]), np.array([pose.x - 2.5, pose.y + 3.0]),
           np.array([pose.x + 13.0, pose.y])]
    args = (1.0, 3.0, 8.0, cfg, "shared")
    alone = [_refine(window, classes, weights, levels[1], region, yaw, xy, *args) for xy in xys]
    shared = _refine_shared(window, classes, weights, levels[1], region, yaw, xys, *args)
    for (y0, p0, s0), (y1, p1, s1) in zip(alone, shared):
        assert abs(y1 - y0) < 1e-3 and np.hypot(*(p1 - p0)) < 1e-3 and abs(s1 - s0) < 1e-4
    for _yaw, p, _s in shared[:2]:
        assert np.hypot(p[0] - pose.x, p[1] - pose.y) < 1.0
    far = shared[2][1]
    assert np.hypot(*(far - xys[2])) <= 8.0 + 1e-6 and np.hypot(far[0] - pose.x, far[1] - pose.y) > 4.0


def test_same_heading_groups_join_states_at_one_heading_within_the_span():
    from bevclassic.alignment.correlation import _same_heading_groups

    states = [(30.0, np.array([0.0, 0.0])), (30.0, np.array([4.0, 3.0])), (33.0, np.array([1.0, 0.0])),
              (30.0, np.array([20.0, 0.0])), (30.0, np.array([-10.0, 5.0]))]
    assert _same_heading_groups(states, 16.0) == [[0, 1, 4], [2], [3]]
    assert _same_heading_groups(states, 10.0) == [[0, 1], [2], [3], [4]]
    assert _same_heading_groups(states, 0.0) == [[0], [1], [2], [3], [4]]


def _corridor_sample(tmp_path):
    """Tuning seed 9, sample 9 of the clean synthetic level: a perfect query of a corridor."""
    from bevclassic.dataset import Dataset
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=9, samples=10, level="clean")
    ds = Dataset(tmp_path / "d")
    return ds, {s.id: s for s in ds}


def _with_aligner(cfg: dict, **options) -> dict:
    return {**cfg, "aligner": {**cfg["aligner"], "options": {**cfg["aligner"].get("options", {}), **options}}}


def _answer_state(alignment):
    """(pose, score) of the last-level state the answer is (the evidence reads these)."""
    from bevclassic.integrity.features import _final_states

    return min(_final_states(alignment), key=lambda ps: ps[0].distance(alignment.pose))


def test_corridor_search_takes_back_a_slid_answer(tmp_path):
    """A perfect query of a corridor (tuning seed 9, sample 9 of the clean level): the coarser levels
    lose the truth's basin to a placement 13 m along the road, and the block search ends there, unsure
    (confidence 0); the last-level search along the answer's road finds the truth and replaces it. The
    replaced answer is one of the last level's states (what the p_2m evidence reads) with the corridor's
    score; the slid answer stays a runner-up. With the corridor off the answer stays slid; a sure answer
    that matches well is never searched again."""
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    ds, samples = _corridor_sample(tmp_path)
    sample = samples["synth9_00009"]
    cfg = resolve("fast")[1]
    on = Localizer(cfg).localize_sample(ds, sample)
    off = Localizer(_with_aligner(cfg, corridor_reach_m=0.0)).localize_sample(ds, sample)
    assert off.pose.distance(sample.pose) > 10.0 and off.alignment.confidence < 0.05
    assert on.pose.distance(sample.pose) < 0.5 and math.degrees(on.pose.yaw_error(sample.pose)) < 0.5
    corridor = on.alignment.debug["corridor"]
    assert corridor["replaced"] and corridor["best_score"] > corridor["answer_score"] + 0.005
    assert "corridor" not in off.alignment.debug
    pose, score = _answer_state(on.alignment)
    assert pose.distance(on.pose) < 0.01 and score == pytest.approx(corridor["best_score"])  # debug rounds to 1 cm
    assert any(p.distance(off.pose) < 1.0 for p, _s, _s0 in on.alignment.debug["alternatives"])
    sure = Localizer(cfg).localize_sample(ds, samples["synth9_00000"])
    assert sure.pose.distance(samples["synth9_00000"].pose) < 0.5
    assert sure.alignment.confidence >= 0.05 and _answer_state(sure.alignment)[1] >= 0.8  # the score gate passes
    assert "corridor" not in sure.alignment.debug


def test_corridor_search_turns_a_flipped_answer_round_across_the_road(tmp_path):
    """Tuning seed 2, sample 4 of the clean level: the coarse pose is turned round (no heading seed near
    the truth), and the block search ends 18 m along the road and 5 m across it, turned round (turned
    round, the road matches with the vehicle on its far side: twice its offset from the road's
    middle), unsure and scoring 0.77. The reverse heading searched on the road's own line (+-2 m)
    misses the truth; the lines beside it (``corridor_turn_across_m``) find it."""
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=2, samples=5, level="clean")
    ds = Dataset(tmp_path / "d")
    sample = {s.id: s for s in ds}["synth2_00004"]
    cfg = resolve("fast")[1]
    on = Localizer(cfg).localize_sample(ds, sample)
    line = Localizer(_with_aligner(cfg, corridor_turn_across_m=0.0)).localize_sample(ds, sample)
    assert "corridor" in line.alignment.debug
    assert line.pose.distance(sample.pose) > 10.0 and math.degrees(line.pose.yaw_error(sample.pose)) > 170.0
    across = abs(-math.sin(sample.pose.yaw) * (line.pose.x - sample.pose.x)
                 + math.cos(sample.pose.yaw) * (line.pose.y - sample.pose.y))
    assert across > 3.0  # beyond the road line's +-2 m
    corridor = on.alignment.debug["corridor"]
    assert corridor["replaced"] and corridor["answer_score"] < 0.8  # below the gate's old 0.8
    assert on.pose.distance(sample.pose) < 0.5 and math.degrees(on.pose.yaw_error(sample.pose)) < 0.5


def test_corridor_search_with_every_variance_mode_and_one_level(tmp_path):
    """The centre variance belongs to one window, so the corridor's points are searched one at a time
    there (they crashed as one shared canvas); a one-level search has no last level to search the
    corridor at and runs without it."""
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    ds, samples = _corridor_sample(tmp_path)
    sample = samples["synth9_00009"]
    cfg = resolve("fast")[1]
    for variance in ("last", "centre"):
        res = Localizer(_with_aligner(cfg, refine_variance=variance, marking_reach="valid")).localize_sample(ds, sample)
        assert res.ok and "corridor" in res.alignment.debug, variance
    one = Localizer(_with_aligner(cfg, resolutions=[2.0], heading_steps_deg=[3.0], refine_radius_m=[])
                    ).localize_sample(ds, sample)
    assert one.ok and "corridor" not in one.alignment.debug


def test_corridor_options_are_checked():
    """The corridor search's options have ranges."""
    from bevclassic.alignment.correlation import CorrelationAligner

    for key, value in (("corridor_reach_m", -1.0), ("corridor_below", 1.5), ("corridor_margin", -0.1),
                       ("corridor_min_score", 2.0)):
        with pytest.raises(ValueError, match=key):
            CorrelationAligner.Config(**{key: value})


def _refine_shared_full_canvas(window, classes, weights, level, region, yaw_deg, xys, step, prev_step, radius, cfg):
    """The finer levels' search as it was before windows were cut out of the canvas (c04ff75): each
    hypothesis' window masked out of the whole canvas. The reference the sliced search must equal."""
    from bevclassic.alignment import correlation as C
    from bevclassic.alignment._search import rotate_masks
    from bevclassic.retrieval._common import parabola, peak_offset

    n = int(C._half_sweep(prev_step, step))
    pts = np.asarray(xys, float).reshape(-1, 2)
    spec, frame = C._search_canvas(window, classes, weights, level, (pts[:, 0].min() - radius, pts[:, 1].min() - radius,
                                                                    pts[:, 0].max() + radius, pts[:, 1].max() + radius),
                                   grouped=True)
    var = spec.variance(rotate_masks(level.valid, level.qframe, np.radians([yaw_deg]), level.canvas)[0])
    oh, ow = spec.out_shape
    rr, cc = np.meshgrid(np.arange(oh), np.arange(ow), indexing="ij")
    pos = C._ego_world(frame, level, rr, cc)
    outside = ~region.contains(pos)
    out, cache = [], {}
    for xy in pts:
        center = yaw_deg
        bad = outside | (np.hypot(pos[..., 0] - xy[0], pos[..., 1] - xy[1]) > radius + 1e-6)
        for _attempt in range(2):
            yaws = np.round(center + step * np.arange(-n, n + 1), 6)
            todo = np.array([y for y in yaws if y not in cache])
            if len(todo):  # batched as the search batches them (the FFTs' rounding depends on it)
                for y, surface in zip(todo, C._surfaces(level, np.radians(todo), spec, cfg.batch, None, var)):
                    cache[float(y)] = surface
            vol = np.where(bad[None], -np.inf, np.stack([cache[float(y)] for y in yaws]))
            k, r, c = np.unravel_index(int(np.argmax(vol)), vol.shape)
            if 0 < k < len(yaws) - 1:
                break
            center = float(yaws[k])
        per_yaw = vol.reshape(len(yaws), -1).max(axis=1)
        dk = parabola(per_yaw[k - 1], per_yaw[k], per_yaw[k + 1]) if 0 < k < len(yaws) - 1 else 0.0
        surf = np.where(np.isfinite(vol[k]), vol[k], np.nanmin(np.where(np.isfinite(vol[k]), vol[k], np.inf)))
        dr, dc = peak_offset(surf, int(r), int(c))
        out.append((float(yaws[k] + dk * step), C._ego_world(frame, level, int(r) + dr, int(c) + dc), float(vol[k, r, c])))
    return out


def test_finer_level_windows_cut_from_the_canvas_equal_the_whole_canvas_masked(scene):
    """The finer levels search each hypothesis' window on its slice of the shared canvas (plus a pixel for
    the sub-pixel fit); the peak, its sub-pixel fit and its score equal the whole canvas masked to that
    window, for windows on the known pose, slid along the road, off the road, and at the search region's
    edge (where the region clips the window), at both finer levels and a tiny radius."""
    from bevclassic.alignment import correlation as C

    pose, query, window, grid = scene
    cfg = C.CorrelationAligner.Config()
    cand = Candidate(grid.cell_of(pose.xy), 1.0, pose=pose)
    classes, weights, levels = C._prepare_levels(query, window, cfg)
    region = C.search_region(window, grid, cand)
    x0, y0, x1, y1 = region.block
    u = np.array([math.cos(pose.yaw), math.sin(pose.yaw)])
    pts = [pose.xy, pose.xy + 12.0 * u, pose.xy + np.array([-u[1], u[0]]) * 9.0, np.array([x0 + 1.0, y1 - 1.0])]
    yaw = math.degrees(pose.yaw)
    for li, radius in ((1, 8.0), (2, 8.0), (2, 0.3)):
        steps = cfg.heading_steps_deg
        got = C._refine_shared(window, classes, weights, levels[li], region, yaw, pts, steps[li], steps[li - 1],
                               radius, cfg, "shared")
        want = _refine_shared_full_canvas(window, classes, weights, levels[li], region, yaw, pts, steps[li],
                                          steps[li - 1], radius, cfg)
        for (gy, gxy, gs), (wy, wxy, ws) in zip(got, want):
            assert gy == wy and gs == ws and np.array_equal(np.asarray(gxy), np.asarray(wxy)), (li, radius)
