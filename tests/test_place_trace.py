"""The place search's trace (debug["place_search"]) and where it met or lost the truth."""
from __future__ import annotations

import math

import numpy as np

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval.place_search import PLACE_STAGES, place_search_verdict
from bevclassic.retrieval.pyramid import PyramidRetriever

from test_retrieval import toy_town

TOWN = (0.0, 0.0, 400.0, 400.0)
POSES = (Pose2D(203.0, 196.0, 0.7), Pose2D(120.0, 261.0, -2.0), Pose2D(301.0, 110.0, 2.5))


def _search(pose, **opts):
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, **opts))
    q = render_query(town, pose, EgoFrame((200, 200), 0.5))
    return r, r.retrieve(q, r.view(r.prepare_map(town), SearchGrid.of_cell_size(TOWN, 50.0)))


def test_the_trace_shows_the_truth_through_every_stage_of_a_found_query():
    pose = POSES[0]
    r, res = _search(pose)
    tr = res.debug["place_search"]
    # the toy town has ~260 places: the shortlist holds them all, fewer than place_candidates
    assert len(tr["shortlist_xy"]) == len(tr["distance"]) == len(tr["coarse_score"]) > 200
    assert np.all(np.diff(tr["distance"]) >= -1e-4)  # the shortlist in descriptor order
    # the first pass rescored place_rescore_pairs pairs, each at a 2 m pose within the reach of a
    # place's 4 m search, from fewer places (each offers its heading modes)
    assert tr["rescore"] and len(tr["pairs"]) == r.config.place_rescore_pairs
    assert r.config.place_rescore_pairs // r.config.headings_per_peak <= tr["places_sent"] < len(tr["shortlist_xy"])
    v = place_search_verdict(tr, pose, res.best.pose)
    assert v["stage"] == "found" and v["error_m"] < 1.0 and not v["second_pass"]
    assert v["shortlist_rank"] == 1 and v["order_rank"] == 0 and v["pair_rank"] == 0
    best = max(tr["pairs"], key=lambda p: p[0])
    assert math.hypot(best[1] - pose.x, best[2] - pose.y) < 1.5


def test_the_places_that_offer_pairs_are_the_first_of_the_searchs_order_with_its_prior():
    # every rescored pair lies within the rescore's reach of the best 4 m offset of one of the first
    # places_sent places in the order of best 4 m score less the prior (place_prior_weight), which
    # is not the order of the 4 m score alone
    r, res = _search(POSES[1])
    tr = res.debug["place_search"]
    order = np.argsort(-np.asarray(tr["rank_score"]), kind="stable")
    alone = np.argsort(-np.asarray(tr["coarse_score"]), kind="stable")
    sent = np.asarray(tr["best_xy"])[order[:tr["places_sent"]]]
    not_sent = np.asarray(tr["best_xy"])[order[tr["places_sent"]:]]
    reach = math.hypot(r.config.place_rescore_m, r.config.place_rescore_m) + 1e-6
    for _, x, y, _ in tr["pairs"]:
        assert np.hypot(*(sent - [x, y]).T).min() <= reach
    assert set(order[:tr["places_sent"]]) != set(alone[:tr["places_sent"]])
    assert len(not_sent) > 0


def test_the_verdict_names_the_stage_that_lost_the_truth():
    pose = POSES[0]
    _, res = _search(pose)
    tr = res.debug["place_search"]
    far = Pose2D(pose.x + 150.0, pose.y, pose.yaw)  # an answer 150 m off
    assert place_search_verdict(tr, pose, far)["stage"] == "refine/re-rank"
    assert place_search_verdict({**tr, "max_pairs": 0}, pose, far)["stage"] == "pair rank"
    off = [(0.9, pose.x + 40.0, pose.y, pose.yaw)]  # every pair away from the truth
    assert place_search_verdict({**tr, "pairs": off}, pose, far)["stage"] == "pair"
    assert place_search_verdict({**tr, "pairs": off, "places_sent": 0}, pose, far)["stage"] == "not sent"
    # the order is the search's (4 m score less the prior), not the 4 m score alone: the truth's
    # place last by rank score though first by 4 m score was not sent
    at = np.hypot(*(np.asarray(tr["best_xy"]) - [pose.x, pose.y]).T) <= 6.0
    demoted = np.where(at, -1e9, np.asarray(tr["rank_score"]))
    first_4m = np.where(at, 1e9, np.asarray(tr["coarse_score"]))
    v = place_search_verdict({**tr, "pairs": off, "rank_score": demoted, "coarse_score": first_4m}, pose, far)
    assert v["stage"] == "not sent" and v["order_rank"] >= len(demoted) - at.sum()
    moved = np.asarray(tr["best_xy"]) + 30.0  # no place's 4 m offset at the truth
    assert place_search_verdict({**tr, "pairs": off, "best_xy": moved}, pose, far)["stage"] == "4 m offset"
    v = place_search_verdict(tr, Pose2D(-500.0, -500.0, 0.0), far)
    assert v["stage"] == "shortlist" and v["shortlist_rank"] is None
    # a second pass's pair at the truth counts, ranked among the first pass's
    v = place_search_verdict({**tr, "pairs": off, "second_pairs": [(0.95, pose.x, pose.y, pose.yaw)]}, pose, far)
    assert v["stage"] == "refine/re-rank" and v["pair_rank"] == 0 and v["second_pass"]
    assert place_search_verdict(tr, pose, None)["stage"] == "refine/re-rank"  # no answer written
    assert {place_search_verdict(tr, pose, p)["stage"] for p in (far, pose)} <= set(PLACE_STAGES)


def test_a_shortlist_too_short_for_the_truth_loses_it_there_and_says_so():
    # in this town the descriptor ranks the truth's place second: a shortlist of one place answers
    # 150 m off and the verdict blames the shortlist; one of three finds it
    pose = POSES[0]
    _, one = _search(pose, place_candidates=1, place_second_pairs=0)
    v = place_search_verdict(one.debug["place_search"], pose, one.best.pose)
    assert v["stage"] == "shortlist" and v["shortlist_rank"] is None and v["error_m"] > 100.0
    _, three = _search(pose, place_candidates=3, place_second_pairs=0)
    v = place_search_verdict(three.debug["place_search"], pose, three.best.pose)
    assert v["stage"] == "found" and v["shortlist_rank"] == 1 and v["error_m"] < 1.0


def test_without_the_rescore_the_pairs_are_the_4m_ones_the_refine_takes():
    r, res = _search(POSES[2], place_rescore_pairs=0)
    tr = res.debug["place_search"]
    # the best max_pairs places offer all their heading modes, and the refine takes the best max_pairs
    assert not tr["rescore"] and tr["places_sent"] == r.config.max_pairs
    assert len(tr["pairs"]) >= r.config.max_pairs
    assert max(p[0] for p in tr["pairs"]) == max(tr["coarse_score"])  # 4 m scores, not 2 m ones
    v = place_search_verdict(tr, POSES[2], res.best.pose)
    assert v["stage"] == "found" and not v["rescore"] and v["pair_rank"] < r.config.max_pairs


def test_window_mode_has_no_place_trace():
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever()  # 0.16 km2 is below place_search_min_km2: the exhaustive window search
    q = render_query(town, POSES[0], EgoFrame((200, 200), 0.5))
    res = r.retrieve(q, r.prepare(town, SearchGrid.of_cell_size(TOWN, 50.0)))
    assert "place_search" not in res.debug


def test_a_second_pass_records_its_deeper_shortlist_and_the_verdict_reads_it():
    pose = POSES[0]
    r, res = _search(pose, place_candidates=3, place_second_candidates=50, place_second_margin=1.0)
    tr = res.debug["place_search"]
    assert "place_second_pass" in res.debug and "second_pairs" in tr
    first, deep = np.asarray(tr["shortlist_xy"]), np.asarray(tr["second_shortlist_xy"])
    assert 0 < len(deep) <= 50 - 3
    # the deeper places lie in blocks the first shortlist does not hold
    sep = r.config.place_separation_m
    lo = r.prepare_map(toy_town(seed=3, size_m=400.0)).places.xy.min(0)  # the origin of PlaceIndex.blocks
    fb = {tuple(b) for b in np.floor((first - lo) / sep).astype(int)}
    assert not fb & {tuple(b) for b in np.floor((deep - lo) / sep).astype(int)}
    # a truth only the deeper shortlist holds, whose pair did not compete: lost after the shortlist
    far = Pose2D(pose.x + 150.0, pose.y, pose.yaw)
    at = deep[5]
    truth = Pose2D(float(at[0]) + 1.0, float(at[1]), 0.0)
    v = place_search_verdict({**tr, "pairs": [], "second_pairs": []}, truth, far)
    assert v["stage"] == "not sent" and v["shortlist_rank"] is None and v["second_shortlist_rank"] is not None
    v = place_search_verdict({**tr, "pairs": [], "second_pairs": [], "second_shortlist_xy": deep[:0]}, truth, far)
    assert v["stage"] == "shortlist" and v["second_shortlist_rank"] is None
