"""The whole-map place search's options at their edges (the first three were bugs found in review)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval.pyramid import PyramidRetriever
from test_places import _block_best, _lattice_index, _query
from test_retrieval import toy_town


def test_phase_rerank_applies_when_the_pool_holds_every_place():
    rng = np.random.default_rng(1)
    pi = _lattice_index(rng)
    q = _query(rng, pi, 3)
    m = len(pi.xy)
    score = pi.distances(q.mag, 3) + 0.5 * pi.phase_distances(q, np.arange(m))
    want, _ = _block_best(pi, score, 24.0, 20)
    assert list(pi.best(q, 20, 24.0, phase_weight=0.5, pool=m - 1)) != list(pi.best(q, 20, 24.0))
    # a pool of every place (or more: the default 20,000 on a small map) ranks every place by phase too
    for pool in (m, 20_000):
        assert list(pi.best(q, 20, 24.0, phase_weight=0.5, pool=pool)) == want


def test_more_heading_modes_than_coarse_headings_is_a_config_error():
    with pytest.raises(ValueError, match="place_headings"):
        PyramidRetriever.Config(coarse_rotations=36, place_headings=40)


def test_place_search_with_coarse_subpixel_retrieves():
    town = toy_town(seed=3, size_m=400.0)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, coarse_subpixel=True))
    pose = Pose2D(203.0, 196.0, 0.7)
    res = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), r.view(r.prepare_map(town), grid))
    assert np.hypot(res.best.pose.x - pose.x, res.best.pose.y - pose.y) < 1.0



@pytest.fixture(scope="module")
def town_index():
    town = toy_town(seed=3, size_m=400.0)
    return town, PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0)).prepare_map(town)


@pytest.mark.parametrize("options", [{"place_headings": 0}, {"place_phase_weight": 0.0}, {"place_phase_pool": 100},
                                     {"place_rescore_pairs": 0}, {"place_rescore_m": 0.0},
                                     {"place_rescore_span_deg": 0.0}])
def test_place_search_options_off_or_at_zero_still_find_the_truth(options, town_index):
    # every heading instead of the phase modes, magnitudes only, a phase pool smaller than the map
    # (the re-rank's path: the default pool holds this town's 2,500 places), no rescore, a rescore
    # at the pair's own position or heading only
    town, map_index = town_index
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, **options))
    index = r.view(map_index, grid)  # these options do not change the map index
    assert index.places is not None  # the place search, not the exhaustive one
    for pose in (Pose2D(203.0, 196.0, 0.7), Pose2D(120.0, 261.0, -2.0)):
        best = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), index).best.pose
        assert np.hypot(best.x - pose.x, best.y - pose.y) < 0.5
        assert abs(np.remainder(best.yaw - pose.yaw + np.pi, 2 * np.pi) - np.pi) < np.radians(2.0)


@pytest.mark.parametrize("rescore", [100, 0])
def test_a_query_without_an_observed_inner_ring_fails_with_a_reason(rescore, town_index):
    # the ring descriptor is the prefix of rings a query observed: with the inner 15 m unknown it
    # has none, so no place can be ranked; the retrieval says so instead of searching blind
    town, map_index = town_index
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_rescore_pairs=rescore))
    q = render_query(town, Pose2D(203.0, 196.0, 0.7), EgoFrame((200, 200), 0.5))
    yy, xx = np.mgrid[:200, :200]
    q = dataclasses.replace(q, valid=q.valid & (np.hypot(yy - 99.5, xx - 99.5) * 0.5 > 15.0))
    res = r.retrieve(q, r.view(map_index, grid))
    assert not res.ok and res.reason == "no candidate position scored" and not res.candidates
    assert "place_search" not in res.debug and res.debug["pairs"] == 0
    # the same query with its centre observed is found: the failure is the missing ring, not the query
    full = render_query(town, Pose2D(203.0, 196.0, 0.7), EgoFrame((200, 200), 0.5))
    found = r.retrieve(full, r.view(map_index, grid))
    assert found.ok and np.hypot(found.best.pose.x - 203.0, found.best.pose.y - 196.0) < 1.0
