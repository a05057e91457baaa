"""The place search's trace (debug["place_search"]) and where it met or lost the truth."""
from __future__ import annotations

import math

import numpy as np

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval.pyramid import PLACE_STAGES, PyramidRetriever, place_search_verdict

from test_retrieval import toy_town

TOWN = (0.0, 0.0, 400.0, 400.0)


def _search(pose, **opts):
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, **opts))
    q = render_query(town, pose, EgoFrame((200, 200), 0.5))
    return r, r.retrieve(q, r.view(r.prepare_map(town), SearchGrid.of_cell_size(TOWN, 50.0)))


def test_the_trace_shows_the_truth_through_every_stage_of_a_found_query():
    pose = Pose2D(203.0, 196.0, 0.7)
    r, res = _search(pose)
    tr = res.debug["place_search"]
    cfg = r.config
    n = len(tr["shortlist_xy"])
    assert n == min(cfg.place_candidates, n) and len(tr["distance"]) == len(tr["coarse_score"]) == n
    assert np.all(np.diff(tr["distance"]) >= -1e-4)  # the shortlist in descriptor order
    assert 0 < tr["places_sent"] <= n and 0 < tr["rescored_pairs"] <= cfg.place_rescore_pairs
    v = place_search_verdict(tr, pose, res.best.pose)
    assert v["stage"] == "found" and v["error_m"] < 1.0
    # the truth's place is shortlisted near the top, sent, and its pair is the best rescored one
    assert v["shortlist_rank"] is not None and v["shortlist_rank"] < 20
    assert v["order_rank"] is not None and v["order_rank"] < v["places_sent"]
    assert v["rescored_rank"] == 0
    best = max(tr["rescored"], key=lambda p: p[0])
    assert math.hypot(best[1] - pose.x, best[2] - pose.y) < 1.5


def test_the_verdict_names_the_stage_that_lost_the_truth():
    pose = Pose2D(203.0, 196.0, 0.7)
    _, res = _search(pose)
    tr = res.debug["place_search"]
    far = Pose2D(pose.x + 150.0, pose.y, pose.yaw)  # an answer 150 m off
    assert place_search_verdict(tr, pose, far)["stage"] == "refine/re-rank"
    # the truth's pair ranked past what the refine takes
    assert place_search_verdict({**tr, "max_pairs": 0}, pose, far)["stage"] == "rescore rank"
    # the rescore moved every pair off the truth
    assert place_search_verdict({**tr, "rescored": [(0.9, pose.x + 40.0, pose.y, pose.yaw)]}, pose,
                                far)["stage"] == "rescore"
    # its place ranked after the places whose pairs were sent
    assert place_search_verdict({**tr, "places_sent": 0}, pose, far)["stage"] == "not sent"
    # a truth no shortlisted place is near
    elsewhere = Pose2D(-500.0, -500.0, 0.0)
    v = place_search_verdict(tr, elsewhere, far)
    assert v["stage"] == "shortlist" and v["shortlist_rank"] is None
    assert set(PLACE_STAGES) >= {place_search_verdict(tr, pose, p)["stage"] for p in (far, pose)}


def test_a_shortlist_too_short_for_the_truth_loses_it_there_and_says_so():
    # in this town the descriptor ranks the truth's place second: a shortlist of one place answers
    # 150 m off and the verdict blames the shortlist; one of three finds it
    pose = Pose2D(203.0, 196.0, 0.7)
    _, one = _search(pose, place_candidates=1, place_second_pairs=0)
    v = place_search_verdict(one.debug["place_search"], pose, one.best.pose)
    assert v["stage"] == "shortlist" and v["shortlist_rank"] is None and v["error_m"] > 100.0
    _, three = _search(pose, place_candidates=3, place_second_pairs=0)
    v = place_search_verdict(three.debug["place_search"], pose, three.best.pose)
    assert v["stage"] == "found" and v["shortlist_rank"] == 1 and v["error_m"] < 1.0


def test_window_mode_has_no_place_trace():
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever()  # 0.16 km2 is below place_search_min_km2: the exhaustive window search
    q = render_query(town, Pose2D(203.0, 196.0, 0.7), EgoFrame((200, 200), 0.5))
    res = r.retrieve(q, r.prepare(town, SearchGrid.of_cell_size(TOWN, 50.0)))
    assert "place_search" not in res.debug
