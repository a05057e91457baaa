"""The place search's second pass (PyramidRetriever place_second_pairs / place_second_margin): an unsure
first pass reaches the pairs past its rescore budget, a sure one is left as it is."""
from __future__ import annotations

import math

import pytest

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval.pyramid import PyramidRetriever

from test_retrieval import toy_town

GRID = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
#: with place_rescore_pairs 2 and no descriptor prior a look-alike 306 m away is the only place the
#: first pass rescores for this pose (test_places: the prior's test)
HIDDEN = Pose2D(80.0, 90.0, 1.2)
FOUND = Pose2D(203.0, 196.0, 0.7)


@pytest.fixture(scope="module")
def town():
    return toy_town(seed=3, size_m=400.0)


@pytest.fixture(scope="module")
def map_index(town):
    return PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0)).prepare_map(town)


def _retrieve(town, map_index, pose, **opts):
    # the first pass alone unless the options ask for the second
    opts = {"place_second_pairs": 0, **opts}
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_rescore_pairs=2,
                                                 place_prior_weight=0.0, **opts))
    rescore, calls = r._rescore_pairs, []
    r._rescore_pairs = lambda *a, **k: calls.append(rescore(*a, **k)) or calls[-1]
    res = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), r.view(map_index, GRID))
    return res, calls


def _err(res, pose):
    return math.hypot(res.best.pose.x - pose.x, res.best.pose.y - pose.y)


def test_second_pass_finds_the_truth_the_first_pass_budget_cannot_reach(town, map_index):
    first, calls = _retrieve(town, map_index, HIDDEN)
    assert _err(first, HIDDEN) > 100.0 and len(calls) == 1 and len(calls[0]) <= 2
    assert "place_second_pass" not in first.debug
    assert first.margin < 0.5  # the look-alike is no sure answer
    # the first shortlist's own places only (its rest holds the truth)
    res, calls = _retrieve(town, map_index, HIDDEN, place_second_pairs=20, place_second_margin=0.5,
                           place_second_candidates=0)
    second = res.debug["place_second_pass"]
    assert second == {"margin": first.margin, "extra_pairs": len(calls[1]), "refined": True}
    assert len(calls) == 2 and 0 < len(calls[1]) <= 20
    # the extra pairs are other places' (none is one of the first pass's two)
    assert not set(calls[1]) & set(calls[0])
    assert _err(res, HIDDEN) < 1.0


def test_second_pass_is_taken_exactly_below_its_margin(town, map_index):
    first, _ = _retrieve(town, map_index, HIDDEN)
    for margin, taken in ((first.margin, False), (min(1.0, first.margin + 1e-6), True), (0.0, False)):
        res, calls = _retrieve(town, map_index, HIDDEN, place_second_pairs=20, place_second_margin=margin)
        assert ("place_second_pass" in res.debug) == taken == (len(calls) == 2), margin
        if not taken:  # the first pass's answer, bit for bit
            assert res.best.pose == first.best.pose and res.margin == first.margin
            assert res.debug["fine_hypotheses"] == first.debug["fine_hypotheses"]


def test_off_and_sure_queries_keep_the_first_pass(town, map_index):
    # off (0 pairs) at any margin, and a query found with a margin above the threshold: the same
    # pairs, hypotheses and pose as without the options
    for pose in (HIDDEN, FOUND):
        base, calls0 = _retrieve(town, map_index, pose)
        off, calls = _retrieve(town, map_index, pose, place_second_pairs=0, place_second_margin=1.0)
        assert calls == calls0 and len(calls) == 1
        assert off.best.pose == base.best.pose and off.debug["pair_poses"] == base.debug["pair_poses"]
        assert off.debug["fine_hypotheses"] == base.debug["fine_hypotheses"]
    sure, _ = _retrieve(town, map_index, FOUND)
    assert _err(sure, FOUND) < 1.0
    res, calls = _retrieve(town, map_index, FOUND, place_second_pairs=20, place_second_margin=sure.margin)
    assert len(calls) == 1 and res.best.pose == sure.best.pose and "place_second_pass" not in res.debug


def test_deeper_shortlist_adds_places_the_first_shortlist_lacks(town, map_index):
    # with a shortlist of 2 places the first pass has no pairs left past its budget: the second pass
    # alone adds none, with place_second_candidates it rescores pairs of other places (> a place
    # separation from both shortlisted places), and the truth it had still wins
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_candidates=2, place_second_pairs=0))
    view = r.view(map_index, GRID)
    q = render_query(town, FOUND, EgoFrame((200, 200), 0.5))
    first = r.retrieve(q, view)
    assert _err(first, FOUND) < 1.0 and first.margin < 1.0
    got = {}
    for deep in (0, 60):
        r2 = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_candidates=2,
                                                      place_second_pairs=20, place_second_margin=1.0,
                                                      place_second_candidates=deep))
        rescore, calls = r2._rescore_pairs, []
        r2._rescore_pairs = lambda *a, **k: calls.append(rescore(*a, **k)) or calls[-1]
        res = r2.retrieve(q, view)
        got[deep] = (res, calls)
        assert _err(res, FOUND) < 1.0
    assert got[0][0].debug["place_second_pass"]["extra_pairs"] == 0 and len(got[0][1][1]) == 0
    res, calls = got[60]
    assert res.debug["place_second_pass"]["extra_pairs"] == len(calls[1]) == 20
    pc = view.positions("coarse")
    first_xy = pc.world([p[1] for p in calls[0]], [p[2] for p in calls[0]])
    extra_xy = pc.world([p[1] for p in calls[1]], [p[2] for p in calls[1]])
    far = [min(math.hypot(x - a, y - b) for a, b in first_xy) for x, y in extra_xy]
    assert min(far) > r.config.place_separation_m / 2, far


def test_second_pass_leaves_the_window_search_alone(town):
    # a window below place_search_min_km2 is searched exhaustively: no second pass at any margin
    q = render_query(town, HIDDEN, EgoFrame((200, 200), 0.5))
    out = []
    for opts in ({}, {"place_second_pairs": 250, "place_second_margin": 1.0}):
        r = PyramidRetriever(PyramidRetriever.Config(**opts))
        res = r.retrieve(q, r.prepare(town, GRID))
        assert "place_second_pass" not in res.debug
        out.append(res)
    assert out[0].best.pose == out[1].best.pose and out[0].debug["fine_hypotheses"] == out[1].debug["fine_hypotheses"]


@pytest.mark.parametrize("opts, name", [({"place_second_pairs": -1}, "place_second_pairs"),
                                        ({"place_second_margin": -0.1}, "place_second_margin"),
                                        ({"place_second_margin": 1.5}, "place_second_margin"),
                                        ({"place_second_candidates": -1}, "place_second_candidates")])
def test_bad_second_pass_options_raise(opts, name):
    with pytest.raises(ValueError, match=name):
        PyramidRetriever.Config(**opts)


def test_unknown_or_out_of_range_option_raises_through_the_config():
    from bevclassic.config import from_mapping
    from bevclassic.errors import ConfigError

    with pytest.raises(ConfigError, match="did you mean 'place_second_pairs'"):
        from_mapping(PyramidRetriever.Config, {"place_second_pair": 100})
    with pytest.raises(ConfigError, match="place_second_margin"):
        from_mapping(PyramidRetriever.Config, {"place_second_margin": 2.0})
    cfg = from_mapping(PyramidRetriever.Config, {"place_second_pairs": 100, "place_second_margin": 0.1})
    assert (cfg.place_second_pairs, cfg.place_second_margin) == (100, 0.1)
    # query-only: changing them does not rebuild a city's map index
    assert {"place_second_pairs", "place_second_margin"} <= PyramidRetriever.QUERY_OPTIONS
    cfg = PyramidRetriever.Config()  # on by default, the tuned setting
    assert (cfg.place_second_pairs, cfg.place_second_margin, cfg.place_second_candidates) == (500, 0.02, 1600)


def test_second_refine_reuses_the_first_pass_searches_at_the_same_result(town, map_index):
    """The second pass's refine and re-rank search only hypotheses the first pass did not: the
    answer is that of a second pass searching every pair afresh (up to the rounding of another
    batch), and the truth is found. Every pair refined (ratio 0): the first pass's are among the second's."""
    opts = dict(place_search_min_km2=0.0, place_rescore_pairs=2, place_prior_weight=0.0, place_second_pairs=20,
                place_second_margin=0.5, place_second_candidates=0, place_refine_min_ratio=0.0)
    q = render_query(town, HIDDEN, EgoFrame((200, 200), 0.5))
    results, searched = [], []
    for reuse in (True, False):
        r = PyramidRetriever(PyramidRetriever.Config(**opts))
        search, local, seen = r._search_hypotheses, r._local_search, []

        def no_memo(*a, search=search, **k):
            return search(*a, **{**k, "memo": None})

        def counted(q_, canvas, pos, centres, *a, local=local, seen=seen, **k):
            if k.get("kernel", "local") == "local":  # the refine's and re-rank's searches, not the rescore's
                seen.append(len(centres))
            return local(q_, canvas, pos, centres, *a, **k)

        if not reuse:
            r._search_hypotheses = no_memo
        r._local_search = counted
        results.append(r.retrieve(q, r.view(map_index, GRID)))
        searched.append(sum(seen))
    fresh, again = results[1], results[0]
    assert again.debug["place_second_pass"] == fresh.debug["place_second_pass"]
    assert again.debug["place_second_pass"]["refined"]
    assert searched[0] < searched[1]  # the first pass's hypotheses were not searched twice
    assert _err(again, HIDDEN) < 1.0
    assert math.hypot(again.best.pose.x - fresh.best.pose.x, again.best.pose.y - fresh.best.pose.y) < 1e-4
    assert abs(math.remainder(again.best.pose.yaw - fresh.best.pose.yaw, 2 * math.pi)) < 1e-5
    assert again.best.score == pytest.approx(fresh.best.score, abs=1e-5)
    assert again.margin == pytest.approx(fresh.margin, abs=1e-5)
