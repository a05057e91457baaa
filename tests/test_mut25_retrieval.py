"""Kill tests for the mut25 audit of retrieval/{place_search,places,descriptors,_matched,correlation}.py: the
place search's verdict on hand-made traces, and the retrieval helpers on inputs whose answer is known by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import Pose2D
from bevclassic.retrieval.place_search import place_search_verdict

TRUTH = Pose2D(100.0, 0.0, 0.0)


def _trace(pairs=(), second=None, shortlist=((100.0, 0.0),), best=((100.0, 0.0),), rank=(0.5,), sent=1, max_pairs=2,
           second_shortlist=None):
    t = {"shortlist_xy": np.array(shortlist, float).reshape(-1, 2), "best_xy": np.array(best, float).reshape(-1, 2),
         "rank_score": np.array(rank, float), "pairs": list(pairs), "places_sent": sent, "max_pairs": max_pairs,
         "rescore": True}
    if second is not None:
        t["second_pairs"] = list(second)
    if second_shortlist is not None:
        t["second_shortlist_xy"] = np.array(second_shortlist, float).reshape(-1, 2)
    return t


def test_an_answer_exactly_found_m_off_is_found():
    v = place_search_verdict(_trace(), TRUTH, Pose2D(102.0, 0.0, 0.0))
    assert v["stage"] == "found" and v["error_m"] == 2.0
    assert place_search_verdict(_trace(), TRUTH, Pose2D(102.5, 0.0, 0.0))["stage"] != "found"


def test_a_pair_at_the_truth_is_ranked_by_score_among_both_passes():
    pairs = [(0.7, 100.0, 0.0, 0.0), (0.9, 0.0, 0.0, 0.0), (0.8, 50.0, 0.0, 0.0)]
    v = place_search_verdict(_trace(pairs), TRUTH)
    assert (v["stage"], v["pair_rank"], v["pairs"]) == ("pair rank", 2, 3)  # third by score, 2 refined
    assert place_search_verdict(_trace(pairs, max_pairs=3), TRUTH)["stage"] == "refine/re-rank"
    # only the second pass found the truth's pair
    v = place_search_verdict(_trace(pairs[1:], second=pairs[:1], max_pairs=3), TRUTH)
    assert (v["stage"], v["pair_rank"], v["second_pass"]) == ("refine/re-rank", 2, True)


def test_a_pair_s_heading_is_compared_the_short_way_round_and_its_position_within_pair_m():
    truth = Pose2D(100.0, 0.0, math.pi - 0.01)
    v = place_search_verdict(_trace([(0.9, 100.0, 0.0, -math.pi + 0.01)]), truth)
    assert v["pair_rank"] == 0
    v = place_search_verdict(_trace([(0.9, 108.0, 0.0, 0.0)]), TRUTH)  # 8 m off: no pair at the truth
    assert v["pair_rank"] is None


def test_where_a_truth_without_a_pair_was_lost():
    # the shortlist's place 12 m from the truth is near it
    v = place_search_verdict(_trace(shortlist=((112.0, 0.0),), best=((300.0, 0.0),)), TRUTH)
    assert (v["stage"], v["shortlist_rank"]) == ("4 m offset", 0)
    # no place near the truth in the first shortlist, one in the deeper one
    v = place_search_verdict(_trace(shortlist=((500.0, 0.0),), second_shortlist=((100.0, 5.0),)), TRUTH)
    assert (v["stage"], v["second_shortlist_rank"]) == ("not sent", 0)
    assert place_search_verdict(_trace(shortlist=((500.0, 0.0),)), TRUTH)["stage"] == "shortlist"
    # the place at the truth ranks second by its key; one place offered its pairs
    lost = dict(shortlist=((100.0, 0.0), (500.0, 0.0)), best=((100.0, 0.0), (500.0, 0.0)), rank=(0.5, 0.9))
    v = place_search_verdict(_trace(sent=1, **lost), TRUTH)
    assert (v["stage"], v["order_rank"]) == ("not sent", 1)
    assert place_search_verdict(_trace(sent=2, **lost), TRUTH)["stage"] == "pair"


# --- the place index on five hand-made places -------------------------------------------------------------
def _places():
    """One channel, two rings, harmonics 0 and 1. Ring 0's magnitude: 1 at (0, 0), 0.9 at (6, 0) (the first's
    10 m block), 1.5 at (15, 0), 0 at (50, 0), 2 at (0, 50); ring 1: 5 at the second place, else 0."""
    from bevclassic.retrieval.places import PlaceIndex

    xy = np.array([[0.0, 0.0], [6.0, 0.0], [15.0, 0.0], [50.0, 0.0], [0.0, 50.0]], np.float32)
    desc = np.zeros((5, 1, 2, 2), np.float32)
    desc[:, 0, 0, 0] = [1.0, 0.9, 1.5, 0.0, 2.0]
    desc[1, 0, 1, 0] = 5.0
    coef = np.zeros((5, 1, 2, 1), np.complex64)
    coef[0, 0, 0, 0] = 1.0
    ones = np.ones((1, 2, 2), np.float32)
    return PlaceIndex(xy, desc, 0 * ones, ones, np.array([0]), coef, ones)


def _query(rings=1, ring1=3.0, phase=0.0):
    from bevclassic.retrieval.places import QueryDescriptor

    mag = np.zeros((1, 2, 2), np.float32)
    mag[0, 0, 0] = 1.0
    mag[0, 1, 0] = ring1  # beyond the observed rings: never compared
    c = np.zeros((1, 2, 1), np.complex64)
    c[0, 0, 0] = np.exp(-1j * phase)
    return QueryDescriptor(mag, c, rings)


def test_place_distances_are_squared_over_the_observed_rings_only():
    d = _places().distances(_query().mag, 1)
    np.testing.assert_allclose(d, [0.0, 0.01, 0.25, 1.0, 1.0], atol=1e-6)


def test_the_best_places_are_one_per_block_most_similar_first():
    idx, d = _places().best(_query(), 4, 10.0, with_distances=True)
    # (6, 0) shares the 10 m block of (0, 0); (50, 0) and (0, 50) tie at 1, the lower index first
    assert idx.tolist() == [0, 2, 3, 4]
    np.testing.assert_allclose(d, [0.0, 0.25, 1.0, 1.0], atol=1e-6)


def test_places_inside_a_window_include_its_edges():
    assert _places().inside((0.0, 0.0, 15.0, 50.0)).xy.tolist() == [[0, 0], [6, 0], [15, 0], [0, 50]]


def test_a_heading_profile_peaks_where_the_phases_line_up():
    # the query's first harmonic turned by -90 deg against the place's: Re(e^{i (yaw - 90 deg)})
    places, q = _places(), _query(phase=-math.pi / 2)
    yaws = np.arange(8) * (math.pi / 4)
    np.testing.assert_allclose(places.heading_profiles(q, np.array([0]), yaws)[0], np.cos(yaws - math.pi / 2),
                               atol=1e-6)
    np.testing.assert_allclose(places.phase_distances(q, np.array([0])), [0.0], atol=1e-6)


def test_heading_indices_take_plateaus_and_repeat_the_best_when_short_of_maxima():
    from bevclassic.retrieval.places import heading_indices

    assert heading_indices(np.array([[1.0, 1.0, 0.0, -1.0, -2.0, -1.0]]), 2, 0).tolist() == [[0, 1]]
    # one local maximum (3 at index 1) for two modes: the best twice, one step either side, circularly
    got = heading_indices(np.array([[0.0, 3.0, 0.0, -1.0, -2.0, -1.0]]), 2, 1).tolist()
    assert got == [[0, 1, 2, 0, 1, 2]]
    assert heading_indices(np.array([[3.0, 0.0, -1.0, -2.0, -1.0, 0.0]]), 1, 1).tolist() == [[5, 0, 1]]


# --- descriptors ------------------------------------------------------------------------------------------
def test_ring_kernels_by_hand():
    from bevclassic.retrieval.descriptors import ring_kernels

    k = ring_kernels(4, 1.0, 2.0, 1, 1)
    # 12 of the 16 pixel centres lie within 2 m (the corners at 2.12 m do not): unit mass
    assert np.abs(k[0, 0]).sum() == pytest.approx(1.0)
    assert k[0, 0, 0, 0] == 0 and k[0, 0, 0, 1] == pytest.approx(1 / 12)
    # pixel (row 0, column 2) sits 0.5 m east and 1.5 m north of the centre
    assert complex(k[0, 1, 0, 2]) == pytest.approx(np.exp(-1j * math.atan2(1.5, 0.5)) / 12, abs=1e-7)


def test_a_descriptor_index_of_a_constant_map_has_a_floored_spread():
    from bevclassic.retrieval.descriptors import DescriptorIndex

    idx = DescriptorIndex.build(None, ["drivable_area"], np.ones((1, 1, 1, 3, 3), np.complex64), None)
    assert idx.mean.ravel().tolist() == [1.0] and idx.std.ravel().tolist() == [pytest.approx(1e-6)]


# --- the coarse matched filter ----------------------------------------------------------------------------
def test_local_normalize_by_hand():
    from bevclassic.retrieval._matched import local_normalize

    rng = np.random.default_rng(3)
    c = rng.random((9, 9)).astype(np.float32)
    disc = np.ones((3, 3))
    out = local_normalize(c[None], disc, floor=1e-3)[0]
    block = c[3:6, 3:6].astype(float)
    assert out[4, 4] == pytest.approx((c[4, 4] - block.mean()) / block.std(), rel=1e-4)
    # a spread under the floor is the floor: 0.3 alone in a block of zeros, floor 0.5
    one = np.zeros((1, 9, 9), np.float32)
    one[0, 4, 4] = 0.3
    assert local_normalize(one, disc, floor=0.5)[0, 4, 4] == pytest.approx((0.3 - 0.3 / 9) / 0.5, rel=1e-4)


def test_matched_templates_are_zero_mean_and_weighted_over_their_support():
    from bevclassic.retrieval._matched import _matched_templates

    rng = np.random.default_rng(5)
    w = np.zeros((1, 6, 6), np.float32)
    w[0, 1:5, 1:4] = 1.0  # 12 pixels
    vals = (rng.random((1, 3, 6, 6)) * w[:, None]).astype(np.float32)
    q = _matched_templates(vals, w, np.array([1.0, 3.0, 5.0]), np.array([True, True, False]), None)
    np.testing.assert_allclose(q.sum((2, 3)), 0.0, atol=1e-6)
    # the active weights 1 and 3 normalised to 1/4 and 3/4; sum of squares (weight)^2 / n
    np.testing.assert_allclose((q ** 2).sum((2, 3))[0], [(1 / 4) ** 2 / 12, (3 / 4) ** 2 / 12, 0.0], rtol=1e-4)
    assert not q[..., w[0] == 0].any()


def test_matched_templates_take_each_channel_s_own_support_group():
    from bevclassic.retrieval._matched import _matched_templates

    w = np.zeros((1, 2, 4, 4), np.float32)
    w[0, 0, :2] = 1.0  # group 0: the top half
    w[0, 1, 2:] = 1.0  # group 1: the bottom half
    vals = np.zeros((1, 1, 4, 4), np.float32)
    vals[0, 0, 3, 0] = 1.0
    vals = vals * w[:, 1:2]
    q = _matched_templates(vals, w, np.array([1.0]), np.array([True]), np.array([1]))
    assert not q[0, 0, :2].any() and q[0, 0, 2:].any()


# --- the exhaustive retriever's candidates ----------------------------------------------------------------
def test_candidates_are_the_best_few_with_their_headings_wrapped():
    from bevclassic.retrieval.correlation import build_candidates

    cells = np.array([[0.9, 0.1, 0.1, 0.5], [0.1, 0.1, 0.1, 0.1]])
    entries = [((0, 3), 0.5, 30.0, 10.0, 0.0, [(0.0, 0.5)]),
               ((0, 0), 0.9, 0.0, 10.0, 1.5 * math.pi, [(1.5 * math.pi, 0.9), (0.5, 0.7)]),
               ((1, 1), 0.1, 10.0, 0.0, 0.0, [(0.0, 0.1)])]
    r = build_candidates(entries, cells, max_candidates=2, debug={})
    assert [c.cell for c in r.candidates] == [(0, 0), (0, 3)]
    assert r.candidates[0].pose.yaw == pytest.approx(-0.5 * math.pi)
    np.testing.assert_allclose(r.candidates[0].headings, [(-0.5 * math.pi, 0.9), (0.5, 0.7)])
    assert r.margin == pytest.approx((0.9 - 0.5) / 0.9)


# --- the exhaustive retriever on the junction -------------------------------------------------------------
@pytest.fixture(scope="module")
def exhaustive():
    """The junction in a 200 m window around it (4 x 4 cells of 50 m), the exhaustive retriever at 10 deg
    headings and its index: (pose, window, retriever, index, grid)."""
    from conftest import junction_window

    from bevclassic.grid import SearchGrid
    from bevclassic.retrieval.correlation import CorrelationRetriever

    pose, big, _ = junction_window()
    x0, y0 = round((pose.x - 90.0) * 2) / 2, round((pose.y - 110.0) * 2) / 2
    win = (x0, y0, x0 + 200.0, y0 + 200.0)
    r = CorrelationRetriever(CorrelationRetriever.Config(rotations=36))  # 10 deg headings
    grid = SearchGrid(win, 4)
    window = big.crop(win)
    return pose, window, r, r.prepare(window, grid), grid


@pytest.mark.parametrize("dx, dy, dyaw", [(0.7, -0.6, 3.0), (0.7, -0.6, -4.0), (0.6, 0.0, 3.0), (0.0, 0.7, -4.0)])
def test_the_exhaustive_heading_is_refined_between_lattice_headings(exhaustive, dx, dy, dyaw):
    from bevclassic.raster import render_query

    pose, window, r, idx, _ = exhaustive
    truth = Pose2D(pose.x + dx, pose.y + dy, pose.yaw + math.radians(dyaw))
    best = r.retrieve(render_query(window, truth), idx).candidates[0]
    err = abs(math.degrees(math.remainder(best.pose.yaw - truth.yaw, 2 * math.pi)))
    lattice = abs(math.remainder(math.degrees(truth.yaw), 10.0))  # the nearest 10 deg heading's error
    assert err < lattice - 0.1  # nearer the truth than the nearest lattice heading
    assert best.pose.distance(truth) < 0.5  # a quarter of the 2 m lattice
    assert best.headings[0][0] == best.pose.yaw  # the refined heading leads the candidate's headings


def test_a_query_without_structure_or_observation_is_declined(exhaustive):
    from bevclassic.raster import BEVRaster, render_query

    pose, window, r, idx, grid = exhaustive
    q = render_query(window, pose)
    flat = np.zeros_like(q.layers)
    flat[q.classes.index("drivable_area")] = 1.0
    res = r.retrieve(BEVRaster(flat, q.classes, q.frame, q.valid), idx)
    assert not res.ok and "no structure" in res.reason
    res = r.retrieve(BEVRaster(q.layers, q.classes, q.frame, np.zeros_like(q.valid)), idx)
    assert not res.ok and "no valid pixels" in res.reason


def test_supersampling_rotates_the_query_from_finer_pixels(exhaustive):
    from bevclassic.raster import render_query
    from bevclassic.retrieval.correlation import CorrelationRetriever

    pose, window, r, idx, grid = exhaustive
    q = render_query(window, pose)
    fine = CorrelationRetriever(CorrelationRetriever.Config(rotations=36, supersample=2))
    v1, _ = r.score_volume(q, idx)
    v2, _ = fine.score_volume(q, idx)
    # the same peak (within a pixel), other values: the templates were drawn from the query at 1 m, not at 2 m
    p1, p2 = np.unravel_index(np.argmax(v1), v1.shape), np.unravel_index(np.argmax(v2), v2.shape)
    assert np.abs(np.subtract(p1, p2)).max() <= 1
    assert np.abs(v1 - v2).max() > 1e-3


def test_every_candidate_s_pose_lies_in_its_own_cell(exhaustive):
    from bevclassic.raster import render_query
    from bevclassic.retrieval import _common as C

    pose, window, r, idx, grid = exhaustive
    x0, cw = grid.window[0], grid.cell_size[0]
    edge = x0 + round((pose.x - x0) / cw) * cw
    # the truth 0.3 m east of a cell edge: the western cell's best placement is at its edge, and its sub-pixel
    # peak lies across it
    res = r.retrieve(render_query(window, Pose2D(edge + 0.3, pose.y, pose.yaw)), idx)
    assert len(res.candidates) >= 3
    assert [C.cell_of_point(grid, (c.pose.x, c.pose.y)) for c in res.candidates] == [c.cell for c in res.candidates]


def test_query_ring_coefficients_average_over_the_observed_part_of_each_ring():
    from types import SimpleNamespace as NS

    from bevclassic.geometry import EgoFrame
    from bevclassic.retrieval.descriptors import _query_coefficients

    weight = np.zeros((4, 4), np.float32)
    weight[:, :2] = 1.0  # the left half: 6 of the 12 pixel centres within 2 m
    q = NS(frame=EgoFrame((4, 4), 1.0), values=weight[None].copy(), weight=weight)
    coef, cover = _query_coefficients(q, 2.0, 1, 0)
    assert cover.tolist() == [0.5] and coef[0, 0, 0] == pytest.approx(1.0)


def test_a_ring_observed_exactly_min_ring_coverage_takes_part(exhaustive):
    from bevclassic.raster import BEVRaster, render_query
    from bevclassic.retrieval.descriptors import DescriptorRetriever

    pose, window, _, _, grid = exhaustive
    r = DescriptorRetriever(DescriptorRetriever.Config(mode="cells", rings=1, harmonics=1, min_ring_coverage=0.5))
    q = render_query(window, pose)
    left = q.frame.pixel_centers_ego()[..., 1] > 0  # the left half of the query, symmetric about its axis
    res = r.retrieve(BEVRaster(q.layers, q.classes, q.frame, left), r.prepare(window, grid))
    assert res.ok
    with pytest.raises(ValueError, match="multiple of resolution"):
        DescriptorRetriever.Config(stride_m=3.0, resolution=2.0)


def test_the_descriptor_retriever_finds_the_junction_and_its_heading(exhaustive):
    from bevclassic.raster import render_query
    from bevclassic.retrieval import _common as C
    from bevclassic.retrieval.descriptors import DescriptorRetriever

    pose, window, _, _, grid = exhaustive
    r = DescriptorRetriever()
    res = r.retrieve(render_query(window, pose), r.prepare(window, grid))
    best = res.candidates[0]
    assert best.cell == C.cell_of_point(grid, (pose.x, pose.y)) and best.pose.distance(pose) < 4.0  # 4 m stride
    assert abs(math.degrees(math.remainder(best.pose.yaw - pose.yaw, 2 * math.pi))) < 6.0
    # a cosine similarity, and the best heading of a candidate carries the candidate's score
    assert -1.0 <= float(res.debug["surface"].min()) and float(res.debug["surface"].max()) <= 1.0 + 1e-6
    assert all(c.headings[0][1] == pytest.approx(c.score) for c in res.candidates)


def test_cell_centre_descriptors_sit_at_the_cell_centres_of_a_rectangular_grid(exhaustive):
    from bevclassic.grid import SearchGrid
    from bevclassic.raster import render_query
    from bevclassic.retrieval.descriptors import DescriptorRetriever, _cell_centre_positions

    pose, window, _, _, grid = exhaustive
    square = grid
    grid = SearchGrid(square.window, (4, 2))  # 50 m x 100 m cells
    r = DescriptorRetriever(DescriptorRetriever.Config(mode="cells"))
    res = r.retrieve(render_query(window, pose), r.prepare(window, grid))
    for c in res.candidates:
        assert (c.pose.x, c.pose.y) == pytest.approx(grid.cell_center(*c.cell))
    assert tuple(_cell_centre_positions(square, None).world(0, 0)) == pytest.approx(square.cell_center(0, 0))


# --- the place search's ordering, on stubbed places -------------------------------------------------------
def test_places_are_ranked_by_their_best_score_less_the_descriptor_prior():
    from types import SimpleNamespace as NS

    from bevclassic.retrieval.place_search import PlaceSearch

    best = np.array([[0.1, 0.8], [0.5, 0.2]])
    me = NS(config=NS(place_prior_weight=0.5), median=2.0)
    np.testing.assert_allclose(PlaceSearch._ranked(me, best, np.array([1.0, 4.0])), [0.8 - 0.25, 0.5 - 1.0])
    me.median = 0.0  # every distance 0: no prior
    np.testing.assert_allclose(PlaceSearch._ranked(me, best, np.array([0.0, 0.0])), [0.8, 0.5])


def _rows(pairs_of):
    """A ``_mode_rows`` stub: each place of ``top`` with the pairs ``pairs_of[part][place]``."""
    return lambda part, top: iter([(int(p), list(pairs_of[part][int(p)])) for p in top])


def test_mode_pairs_stop_at_the_place_that_fills_the_budget():
    from types import SimpleNamespace as NS

    from bevclassic.retrieval.place_search import PlaceSearch

    me = NS(_mode_rows=_rows({"A": [["a", "b"], ["c"], ["d", "e"]]}))
    assert PlaceSearch._mode_pairs(me, "A", np.arange(3), 3) == (["a", "b", "c"], 2)
    assert PlaceSearch._mode_pairs(me, "A", np.arange(3), math.inf) == (["a", "b", "c", "d", "e"], 3)


def test_merged_pairs_follow_the_places_keys_an_earlier_part_first_on_ties():
    from types import SimpleNamespace as NS

    from bevclassic.retrieval.place_search import PlaceSearch

    me = NS(_mode_rows=_rows({"A": [["a0"], ["a1"], ["a2"]], "B": [["b0", "b0'"], ["b1"]]}))
    parts = [("A", np.array([0, 1, 2]), np.array([0.9, 0.7, 0.5])), ("B", np.array([0, 1]), np.array([0.7, 0.6]))]
    assert PlaceSearch._merged_pairs(me, parts, 10) == ["a0", "a1", "b0", "b0'", "b1", "a2"]
    assert PlaceSearch._merged_pairs(me, parts, 3) == ["a0", "a1", "b0"]


def test_a_second_pass_the_first_pass_s_leftovers_fill_is_rescored_from_them_alone():
    from types import SimpleNamespace as NS

    from bevclassic.retrieval.place_search import PlaceSearch

    me = NS(config=NS(place_rescore_pairs=2), by_coarse=["p1", "p2", "p3", "p4"],
            _rescore=lambda pairs, limit: (pairs, limit))
    assert PlaceSearch._deeper(me, 2) == (["p3", "p4"], 2)


def test_pairs_are_written_as_world_positions_row_then_column():
    from types import SimpleNamespace as NS

    from bevclassic.retrieval.place_search import _world_pairs

    # a lattice of 2 m from (100, 500): column -> east, row -> south
    pc = NS(world=lambda r, c: np.stack([100.0 + 2.0 * np.asarray(c, float), 500.0 - 2.0 * np.asarray(r, float)], -1))
    assert _world_pairs(pc, [(0.5, 1, 4, 0.25)]) == [(0.5, 108.0, 498.0, 0.25)]


def test_the_phase_distance_is_added_to_the_magnitude_distance():
    places = _places()
    q = _query(phase=math.radians(5.0))  # 5 deg off the 10 deg lattice of the phase headings
    ph = 2.0 * (1.0 - math.cos(math.radians(5.0)))
    np.testing.assert_allclose(places.phase_distances(q, np.array([0])), [ph], rtol=1e-4)
    # weight 10: the first place's 0 + 10 ph = 0.076 passes the second's 0.01, which now stands for their block
    idx, d = places.best(q, 4, 10.0, phase_weight=10.0, pool=5, with_distances=True)
    assert idx.tolist() == [1, 2, 3, 4]
    np.testing.assert_allclose(d, [0.01, 0.25, 1.0, 1.0], atol=1e-5)


def _ring_query(weight, values):
    from types import SimpleNamespace as NS

    from bevclassic.geometry import EgoFrame

    return NS(frame=EgoFrame((4, 4), 1.0), values=values[None].astype(np.float32), weight=weight.astype(np.float32))


def test_a_query_descriptor_keeps_the_rings_observed_from_the_centre_out():
    from bevclassic.retrieval.places import query_descriptor

    places = _places()
    # 4 x 4 pixels of 1 m, rings 0-1 m (the 4 centre pixels) and 1-2 m (8 more); the ring 1-2 m half observed
    centre = np.zeros((4, 4), bool)
    centre[1:3, 1:3] = True
    half = np.zeros((4, 4), bool)
    half[:, :2] = True
    w = (centre | half).astype(float)
    ahead = np.zeros((4, 4))
    ahead[:2] = 1.0  # something ahead: a first harmonic
    q = query_descriptor(_ring_query(w, w * ahead), places, None, radius_m=2.0, min_coverage=0.5)
    assert q.rings == 2 and np.abs(q.coef[0, 1]).max() > 0
    q = query_descriptor(_ring_query(w, w * ahead), places, None, radius_m=2.0, min_coverage=0.6)
    assert q.rings == 1 and not q.coef[0, 1].any() and np.abs(q.coef[0, 0]).max() > 0
    outer = (~centre).astype(float)  # the centre unobserved: no ring counts, however well the rest is seen
    assert query_descriptor(_ring_query(outer, outer * ahead), places, None, radius_m=2.0,
                            min_coverage=0.5).rings == 0


def test_marking_channels_are_described_over_their_first_marking_rings_only():
    from test_retrieval import toy_town

    from bevclassic.retrieval import _features as F
    from bevclassic.retrieval import places as P
    from bevclassic.retrieval.pyramid import PyramidRetriever

    town = toy_town(seed=3, size_m=200.0)
    r = PyramidRetriever()
    canvas = F.map_canvas(town, town.frame.bounds, r.specs, resolution=4.0, pad=13, edge_sigma_m=3.0)
    kw = dict(radius_m=50.0, rings=5, harmonics=2, stride_m=8.0, map_bounds=town.frame.bounds)
    pi = P.build_places(canvas, r.specs, marking_rings=2, **kw)
    marking = [k for k, c in enumerate(pi.channels) if all(x in P.MARKING_CLASSES for x in r.specs[c].classes)]
    assert marking and (pi.scale[marking, :2] > 0).all() and not pi.scale[marking, 2:].any()
    assert P.build_places(canvas, r.specs, marking_rings=5, **kw).scale[marking].all()  # every ring


def test_the_local_matched_filter_needs_runs_that_divide_the_headings():
    from bevclassic.retrieval.places import local_matched_filter

    t = np.ones((4, 1, 2, 2), np.float32)
    with pytest.raises(ValueError, match="run must be >= 1 and divide the 3 headings"):
        local_matched_filter(t, np.ones((1, 6, 6), np.float32), [(0, 0)], 2, np.array([[0, 1, 2]]), run=2)


def test_a_place_search_records_each_place_s_best_offset_and_rescores_its_budget():
    from test_retrieval import toy_town

    from bevclassic.geometry import EgoFrame
    from bevclassic.grid import SearchGrid
    from bevclassic.raster import render_query
    from bevclassic.retrieval.pyramid import PyramidRetriever

    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0))
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    truth = Pose2D(203.0, 196.0, 0.7)
    res = r.retrieve(render_query(town, truth, EgoFrame((200, 200), 0.5)), r.view(r.prepare_map(town), grid))
    assert res.best.pose.distance(truth) < 1.0
    tr = res.debug["place_search"]
    sxy, bxy = np.asarray(tr["shortlist_xy"]), np.asarray(tr["best_xy"])
    near = int(np.argmin(np.hypot(sxy[:, 0] - truth.x, sxy[:, 1] - truth.y)))
    # the place nearest the truth finds its best 4 m offset at the truth
    assert math.hypot(bxy[near, 0] - truth.x, bxy[near, 1] - truth.y) <= 2.0
    # the first pass sends its places' pairs until the rescore's budget is filled, and rescores that many
    assert len(tr["pairs"]) == r.config.place_rescore_pairs
    v = place_search_verdict(tr, truth, res.best.pose)
    assert v["stage"] == "found" and v["order_rank"] < tr["places_sent"]


def test_a_deeper_shortlist_adds_only_places_of_blocks_the_first_did_not_hold():
    from types import SimpleNamespace as NS

    from bevclassic.retrieval.place_search import PlaceSearch

    def search(second):
        places = NS(best=lambda d, n, sep, phase_weight, pool, with_distances: (np.array([0, 1, 2]),
                                                                                   np.array([0.1, 0.2, 0.3])),
                    blocks=lambda sep: np.array([7, 8, 7]), xy=np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]))
        cfg = NS(place_rescore_pairs=1, place_second_candidates=second, place_candidates=2, place_phase_pool=4,
                 place_separation_m=10.0, place_phase_weight=0.5)
        return NS(config=cfg, by_coarse=["p1"], places_sent=1, order=np.array([0, 1]), shortlist_filter="first",
                  rank=np.array([0.9, 0.5]), shortlist=np.array([0]), index=NS(places=places), descriptor="d",
                  trace={}, _filtered=lambda deep: NS(best=np.ones((len(deep), 1))), _ranked=lambda best, d: -d,
                  _merged_pairs=lambda parts, need: [f"{len(parts)} parts"], _rescore=lambda pairs, limit: pairs)
    me = search(4)
    assert PlaceSearch._deeper(me, 3) == ["2 parts"]
    assert me.trace["second_shortlist_xy"].tolist() == [[10.0, 0.0]]  # place 2 shares place 0's block
    me = search(2)  # no deeper than the first: the first pass's order alone
    assert PlaceSearch._deeper(me, 3) == ["1 parts"] and "second_shortlist_xy" not in me.trace
