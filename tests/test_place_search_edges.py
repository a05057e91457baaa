"""Edge cases of the whole-map place search found in review. Each is a known bug of
retrieval/places.py or retrieval/pyramid.py, marked ``xfail(strict=True)`` until it is fixed:
the fix makes the test pass, and the strict marker then fails so that it is removed."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval.pyramid import PyramidRetriever
from test_places import _block_best, _lattice_index, _query
from test_retrieval import toy_town


@pytest.mark.xfail(strict=True, reason="PlaceIndex.best skips the phase re-rank when pool >= the number of "
                                       "places (places.py best: `0 < pool < m`)")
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


@pytest.mark.xfail(strict=True, reason="place_headings > coarse_rotations is accepted by the config and "
                                       "breaks heading_indices with a broadcast error")
def test_more_heading_modes_than_coarse_headings_is_a_config_error():
    with pytest.raises(ValueError, match="place_headings"):
        PyramidRetriever.Config(coarse_rotations=36, place_headings=40)


@pytest.mark.xfail(strict=True, raises=IndexError,
                   reason="with coarse_subpixel the refine's _peak_at indexes the coarse surface with the "
                          "rescored pairs' fractional indices (pyramid.py _refine / _rescore_pairs)")
def test_place_search_with_coarse_subpixel_retrieves():
    town = toy_town(seed=3, size_m=400.0)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, coarse_subpixel=True))
    pose = Pose2D(203.0, 196.0, 0.7)
    res = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), r.view(r.prepare_map(town), grid))
    assert np.hypot(res.best.pose.x - pose.x, res.best.pose.y - pose.y) < 1.0

