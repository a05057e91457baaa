"""The place search's per-map caches (PlaceIndex.warm) are built with the whole-map view, not in the
first query, and change no result."""
from __future__ import annotations

import numpy as np

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval import places as P
from bevclassic.retrieval.pyramid import PyramidRetriever

from test_retrieval import toy_town


def _index(rng, n=2000, shape=(3, 5, 3)):
    xy = (rng.uniform(0, 400, size=(n, 2))).astype(np.float32)
    desc = rng.normal(size=(n,) + shape).astype(np.float32)
    coef = (rng.normal(size=(n,) + shape[:2] + (shape[2] - 1,))
            + 1j * rng.normal(size=(n,) + shape[:2] + (shape[2] - 1,))).astype(np.complex64)
    zeros = np.zeros(shape, np.float32)
    return P.PlaceIndex(xy, desc, zeros, zeros + 1, np.arange(shape[0]), coef, zeros + 1)


def test_warm_builds_every_ring_count_and_the_shortlist_is_unchanged():
    rng = np.random.default_rng(2)
    cold = _index(rng)
    warm = P.PlaceIndex(cold.xy, cold.desc, cold.mean, cold.std, cold.channels, cold.coef, cold.scale).warm()
    rings = cold.desc.shape[2]
    assert {("principal", r) for r in range(1, rings + 1)} <= set(warm._cache)
    assert "described" in warm._cache and "norms" in warm._cache
    built = set(warm._cache)
    for r in range(1, rings + 1):
        q = P.QueryDescriptor(rng.normal(size=cold.desc.shape[1:]).astype(np.float32), cold.coef[0], r)
        a, da = cold.best(q, 40, 24.0, phase_weight=0.5, pool=300, with_distances=True)
        b, db = warm.best(q, 40, 24.0, phase_weight=0.5, pool=300, with_distances=True)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(da, db)
    # the queries found everything they needed but the blocks (a query option's) already built
    assert {k for k in set(warm._cache) - built if k[0] != "blocks"} == set()


def test_whole_map_view_warms_the_maps_places_and_a_window_view_leaves_them():
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0))
    map_index = r.prepare_map(town)
    assert not map_index.places._cache  # building the map does not build the search's caches
    window = SearchGrid.of_cell_size((100.0, 100.0, 300.0, 300.0), 50.0)
    small = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=1.0))  # 0.04 km2: no places
    assert small.view(map_index, window).places is None
    assert not map_index.places._cache
    part = r.view(map_index, window).places  # a window's own subset: built as its queries need it
    assert part is not map_index.places and not part._cache and not map_index.places._cache
    whole = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    view = r.view(map_index, whole)
    assert view.places is map_index.places  # the map's own places, warmed once for every view
    assert ("principal", map_index.places.desc.shape[2]) in map_index.places._cache
    # and a query then finds the truth as before (the cached search is the same search)
    pose = Pose2D(203.0, 196.0, 0.7)
    res = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), view)
    best = res.best.pose
    assert np.hypot(best.x - pose.x, best.y - pose.y) < 2.0
