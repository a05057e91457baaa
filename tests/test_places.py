"""City-scale candidate places (bevclassic.retrieval.places): the shortlist is exact and finds the truth,
and the harmonics' phases give the heading back."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval import _common as C
from bevclassic.retrieval import _features as F
from bevclassic.retrieval import places as P
from bevclassic.retrieval.pyramid import PyramidRetriever

from test_retrieval import toy_town


def _lattice_index(rng, n_side=30, stride=8.0, shape=(3, 4, 3)):
    g = np.arange(n_side) * stride
    xy = np.stack(np.meshgrid(g + 100.0, g - 50.0, indexing="xy"), -1).reshape(-1, 2).astype(np.float32)
    desc = rng.normal(size=(len(xy),) + shape).astype(np.float32)
    coef = (rng.normal(size=(len(xy),) + shape[:2] + (shape[2] - 1,))
            + 1j * rng.normal(size=(len(xy),) + shape[:2] + (shape[2] - 1,))).astype(np.complex64)
    zeros = np.zeros(shape, np.float32)
    return P.PlaceIndex(xy, desc, zeros, zeros + 1, np.arange(shape[0]), coef, zeros + 1)


def _query(rng, pi, rings):
    mag = rng.normal(size=pi.desc.shape[1:]).astype(np.float32)
    coef = (rng.normal(size=pi.coef.shape[1:]) + 1j * rng.normal(size=pi.coef.shape[1:])).astype(np.complex64)
    coef[:, rings:] = 0
    return P.QueryDescriptor(mag, coef, rings)


def _block_best(pi, score, block, n):
    b = np.floor((pi.xy - pi.xy.min(0)) / block).astype(int)
    per_block = {}
    for i in np.argsort(score, kind="stable"):
        per_block.setdefault(tuple(b[i]), i)
    return sorted(per_block.values(), key=lambda i: score[i])[:n], b


def test_best_places_are_the_exact_nearest_one_per_block():
    rng = np.random.default_rng(0)
    pi = _lattice_index(rng)
    for rings, n, block in ((4, 25, 24.0), (2, 7, 40.0), (1, 10_000, 24.0)):
        q = _query(rng, pi, rings)
        d2 = ((pi.desc[:, :, :rings] - q.mag[None, :, :rings]) ** 2).sum((1, 2, 3))
        np.testing.assert_allclose(pi.distances(q.mag, rings), d2, rtol=1e-4, atol=1e-3)
        # brute force: the best place of every block, blocks ranked by it
        want, b = _block_best(pi, d2, block, n)
        got = pi.best(q, n, block)
        assert list(got) == want
        assert len({tuple(b[i]) for i in got}) == len(got)  # one per block
    assert len(pi.best(_query(rng, pi, 4), 10_000, 24.0)) == 10 * 10  # 240 m square, 24 m blocks: every block once


def test_distances_skip_the_undescribed_dimensions_exactly():
    # dimensions with scale 0 are 0 at every place; the product reads only the others, and the
    # distances are still the full ones (also where the query is not 0 there)
    rng = np.random.default_rng(4)
    pi = _lattice_index(rng)
    scale = np.ones(pi.desc.shape[1:], np.float32)
    scale[1, 2:] = 0
    scale[2, 3, 1:] = 0
    pi = P.PlaceIndex(pi.xy, pi.desc * scale, pi.mean, pi.std, pi.channels, pi.coef, scale)
    for rings in (4, 3, 1):
        q = _query(rng, pi, rings)
        d2 = ((pi.desc[:, :, :rings].astype(np.float64) - q.mag[None, :, :rings]) ** 2).sum((1, 2, 3))
        np.testing.assert_allclose(pi.distances(q.mag, rings), d2, rtol=1e-5, atol=1e-3)
    cols, flat = pi._cache["described"]
    assert flat.shape == (len(pi.xy), int((scale != 0).sum())) and flat.flags.c_contiguous
    np.testing.assert_array_equal(flat, pi.desc.reshape(len(pi.xy), -1)[:, scale.reshape(-1) != 0])


def test_pool_pruned_by_the_principal_bound_is_the_exact_nearest():
    # the pool's places by a lower bound in a few principal directions, then measured exactly:
    # the same set as the brute-force nearest (correlated dimensions, a few far outliers)
    rng = np.random.default_rng(6)
    pi = _lattice_index(rng, n_side=60)
    mix = rng.normal(size=(36, 36)).astype(np.float32) * np.linspace(1.0, 0.05, 36, dtype=np.float32)[:, None]
    desc = (pi.desc.reshape(len(pi.xy), -1) @ mix).reshape(pi.desc.shape)
    desc[::97] *= 30
    pi = P.PlaceIndex(pi.xy, desc, pi.mean, pi.std, pi.channels, pi.coef, pi.scale)
    for rings in (4, 2):
        for k in (1, 50, 700, 1800, 3599):
            for at in (5, 97, 1000):
                q = P.QueryDescriptor(desc[at] + rng.normal(size=desc.shape[1:]).astype(np.float32), pi.coef[0], rings)
                d2 = ((desc[:, :, :rings].astype(np.float64) - q.mag[:, :rings]) ** 2).sum((1, 2, 3))
                idx, dist = pi._nearest(q, k)
                assert len(idx) == k
                assert set(idx.tolist()) == set(np.argsort(d2, kind="stable")[:k].tolist()), (rings, k, at)
                full = pi.distances(q.mag, rings)  # the same float32 sums, up to their order
                np.testing.assert_allclose(dist, full[idx], rtol=1e-5, atol=1e-5 * float(np.abs(full).max()))
        assert pi._cache[("principal", rings)][2].shape == (len(pi.xy), P.PRUNE_DIMS)


def test_phase_distance_is_what_the_magnitudes_miss():
    rng = np.random.default_rng(1)
    pi = _lattice_index(rng)
    q = _query(rng, pi, 3)
    k = np.arange(1, pi.coef.shape[-1] + 1)
    # a query that is place 7 turned by 40 deg has the place's magnitudes and no phase distance;
    # brute force over a fine heading lattice for the others
    turned = pi.coef[7] * np.exp(1j * k * math.radians(40.0))
    turned[:, 3:] = 0
    q7 = P.QueryDescriptor(q.mag, turned.astype(np.complex64), 3)
    idx = np.arange(50)
    d = pi.phase_distances(q7, idx)
    assert d[7] < 1e-3 * d.mean()
    yaws = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    a = pi.coef[idx][:, :, :3]
    for qq, got in ((q7, d), (q, pi.phase_distances(q, idx))):
        qc = qq.coef[:, :3]
        full = np.array([(np.abs(a - np.exp(-1j * k * y) * qc) ** 2).sum((1, 2, 3)) for y in yaws]).min(0)
        mags = ((np.abs(a) - np.abs(qc)) ** 2).sum((1, 2, 3))
        np.testing.assert_allclose(got, full - mags, rtol=0.02, atol=0.05 * float(np.median(full - mags)))
    # the shortlist with phases: magnitudes + weight x phase distance over the pool, one per block
    w, pool = 0.5, 300
    d2 = pi.distances(q.mag, 3)
    part = np.argsort(d2, kind="stable")[:pool]
    score = np.full(len(d2), np.inf)
    score[part] = d2[part] + w * pi.phase_distances(q, part)
    want, _ = _block_best(pi, score, 24.0, 20)
    assert list(pi.best(q, 20, 24.0, phase_weight=w, pool=pool)) == want
    assert list(pi.best(q, 20, 24.0, phase_weight=w, pool=pool)) != list(pi.best(q, 20, 24.0))


def test_heading_indices_are_the_best_maxima_and_their_neighbours():
    yaws = np.arange(36) * (2 * np.pi / 36)
    prof = np.stack([np.cos(yaws - yaws[5]) + 0.5 * np.cos(2 * (yaws - yaws[5])),  # maxima at 5 and 23
                     np.cos(yaws - yaws[35])])  # one maximum, at 35
    h = P.heading_indices(prof, 2, 1)
    assert h.shape == (2, 6)
    assert list(h[0]) == [4, 5, 6, 22, 23, 24]
    assert list(h[1]) == [34, 35, 0, 34, 35, 0]  # a single maximum is repeated
    # the matched filter is the direct sum (a channel the query did not observe has a zero
    # template and is left out), and restricted to those headings the full one's subset
    rng = np.random.default_rng(2)
    templates = rng.normal(size=(36, 3, 5, 5)).astype(np.float32)
    templates[:, 1] = 0
    coarse = rng.normal(size=(3, 20, 20)).astype(np.float32)
    corners = [(0, 0), (3, 7)]
    full = P.local_matched_filter(templates, coarse, corners, 3)
    some = P.local_matched_filter(templates, coarse, corners, 3, h)
    for p, (r0, c0) in enumerate(corners):
        direct = np.array([[[(coarse[:, r0 + a:r0 + a + 5, c0 + b:c0 + b + 5] * t).sum() for b in range(3)]
                            for a in range(3)] for t in templates])
        np.testing.assert_allclose(full[p], direct, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(some[p], full[p][h[p]], rtol=1e-5, atol=1e-5)


def test_places_rank_the_true_place_among_the_best_blocks_of_a_town():
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0))
    cfg = r.config
    index = r.view(r.prepare_map(town), SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0))
    blocks = len(np.unique(index.places.blocks(cfg.place_separation_m)))
    poses = [Pose2D(203.0, 196.0, 0.7), Pose2D(120.0, 260.0, -2.0), Pose2D(300.0, 110.0, 2.5),
             Pose2D(80.0, 90.0, 1.2), Pose2D(250.0, 320.0, -0.4), Pose2D(150.0, 150.0, 3.0)]
    ranks, errs = [], []
    for pose in poses:
        (qc,) = F.query_pyramid(render_query(town, pose, EgoFrame((200, 200), 0.5)), r.specs,
                                edge_sigma_m=cfg.coarse_edge_sigma_m, resolutions=[cfg.coarse_resolution])
        qd = P.query_descriptor(qc, index.places, r.specs, radius_m=cfg.radius_m,
                                min_coverage=cfg.place_min_coverage)
        assert qd.rings == cfg.place_rings  # a full disc of map: every ring observed
        best = index.places.best(qd, blocks, cfg.place_separation_m, phase_weight=cfg.place_phase_weight,
                                 pool=cfg.place_phase_pool)
        near = np.hypot(*(index.places.xy[best] - [pose.x, pose.y]).T) <= cfg.place_separation_m / 2
        ranks.append(int(np.flatnonzero(near)[0]))
        # the phases give the heading back: at the place nearest the truth one of the two best
        # modes of the heading profile is the true heading (the other is often its reverse)
        at = np.argmin(np.hypot(*(index.places.xy - [pose.x, pose.y]).T))[None]
        yaws = np.arange(360) * (np.pi / 180)
        modes = P.heading_indices(index.places.heading_profiles(qd, at, yaws), 2, 0)[0]
        errs.append(min(abs(math.remainder(yaws[m] - pose.yaw, 2 * np.pi)) for m in modes))
    # of the ~290 blocks of the town (a random ranking puts the truth's ~145th), the truth's
    # block is the best for most poses and among the best 8 for all (the search's shortlist:
    # magnitudes, then phases)
    assert blocks > 250 and sum(k == 0 for k in ranks) >= 5 and max(ranks) < 8, ranks
    assert max(errs) < math.radians(10), np.degrees(errs)


def test_best_places_with_distances_are_the_distances_that_ranked_them():
    rng = np.random.default_rng(4)
    pi = _lattice_index(rng)
    q = _query(rng, pi, 3)
    for kw in ({}, {"phase_weight": 0.5, "pool": 300}):
        idx, dist = pi.best(q, 30, 24.0, with_distances=True, **kw)
        assert list(idx) == list(pi.best(q, 30, 24.0, **kw))
        want = pi.distances(q.mag, 3)[idx]
        if kw:
            want = want + 0.5 * pi.phase_distances(q, idx)
        np.testing.assert_allclose(dist, want, rtol=1e-5, atol=1e-4)
        assert np.all(np.diff(dist) >= 0)  # most similar first


def test_descriptor_prior_sends_the_true_place_when_one_place_is_rescored():
    # with place_rescore_pairs 2 only the best-ranked place (its two heading modes) is rescored: by
    # its 4 m score alone a look-alike 306 m away outranks the truth of pose (80, 90), by that
    # score minus 0.3 x its descriptor distance / the shortlist's median the truth's place wins,
    # and every pose is found to < 1 m; the other poses are found either way
    town = toy_town(seed=3, size_m=400.0)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    poses = [Pose2D(203.0, 196.0, 0.7), Pose2D(120.0, 260.0, -2.0), Pose2D(300.0, 110.0, 2.5),
             Pose2D(80.0, 90.0, 1.2), Pose2D(250.0, 320.0, -0.4), Pose2D(150.0, 150.0, 3.0)]
    mi = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0)).prepare_map(town)
    errs = {}
    for w in (0.0, 0.3):
        # (the first pass alone: the second pass reaches the truth without the prior too)
        r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_rescore_pairs=2,
                                                     place_prior_weight=w, place_second_pairs=0))
        view = r.view(mi, grid)
        for pose in poses:
            res = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), view)
            errs[w, pose] = math.hypot(res.best.pose.x - pose.x, res.best.pose.y - pose.y)
    assert errs[0.0, poses[3]] > 100.0
    assert all(errs[0.3, p] < 1.0 for p in poses), errs
    assert all(errs[0.0, p] < 1.0 for p in poses if p != poses[3]), errs
    assert PyramidRetriever.Config().place_prior_weight == 0.3


def test_rescored_place_pairs_start_the_refine_at_the_fine_pose():
    # the rescore replaces the coarse order and the 4 m lattice pose by the fine level's NCC and its
    # refined pose: the best pair is the truth to under half a coarse pixel and a coarse heading step
    town = toy_town(seed=3, size_m=400.0)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    on = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0))
    off = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_rescore_pairs=0))
    mi = on.prepare_map(town)
    poses = [Pose2D(203.0, 196.0, 0.7), Pose2D(120.0, 261.0, -2.0), Pose2D(301.0, 110.0, 2.5)]
    for pose in poses:
        q = render_query(town, pose, EgoFrame((200, 200), 0.5))
        res_on, res_off = (r.retrieve(q, r.view(mi, grid)) for r in (on, off))
        x, y, yaw = res_on.debug["pair_poses"][0]
        assert math.hypot(x - pose.x, y - pose.y) < 1.5 and abs(math.remainder(yaw - pose.yaw, 2 * np.pi)) < 0.05
        assert res_on.debug["pairs"] <= on.config.max_pairs
        # without it the pairs sit on the coarse lattice (multiples of 4 m from its origin)
        xo, yo, _ = res_off.debug["pair_poses"][0]
        lattice = np.array(res_off.debug["pair_poses"])[:, :2] - [xo, yo]
        np.testing.assert_allclose(np.remainder(lattice + 1.0, 4.0), 1.0, atol=1e-6)
        assert math.hypot(res_on.best.pose.x - pose.x, res_on.best.pose.y - pose.y) < 1.0


def test_turned_templates_are_the_rendered_ones(monkeypatch):
    # the rescore renders one of headings 90, 180 or 270 deg apart and turns it for the others: the
    # same templates as rendering every heading, in the headings' order, to the rotation's rounding
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0))
    q = render_query(town, Pose2D(203.0, 196.0, 0.7), EgoFrame((200, 200), 0.5))
    (qf,) = F.query_pyramid(q, r.specs, edge_sigma_m=r.config.edge_sigma_m,
                            resolutions=[r.config.fine_resolution / r.config.supersample])
    size = F.template_size(r.config.fine_resolution, r.config.radius_m)
    h = np.pi / 2
    yaws = np.array([0.3, 1.0, 0.3 + np.pi, -2.0, 1.0 - np.pi, 2.5, 0.3 - np.pi + 2 * np.pi, 0.3 + h, 1.0 - h,
                     -2.0 + 3 * h, 0.0, h, 2 * h, -h, 1.0 + 2 * np.pi])
    # and headings a hair either side of a multiple of 90 deg (their remainders round apart)
    near = np.array([1e-12, -1e-12, h - 1e-12, h + 1e-12, -h - 1e-10, np.pi + 3e-10, -np.pi - 3e-10])
    render = F.templates
    rendered = []
    monkeypatch.setattr(F, "templates", lambda q, y, **k: rendered.append(len(y)) or render(q, y, **k))
    for ys in (yaws, near):
        want = render(qf, ys, resolution=r.config.fine_resolution, size=size, radius_m=r.config.radius_m)
        got = r._turned_templates(qf, ys, resolution=r.config.fine_resolution, size=size)
        for a, b in zip(got, want):
            assert a.shape == b.shape and np.abs(b).max() > 0.1
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    # one rendered per family (0.3, 1.0, 2.5 - 90 deg, -2.0 + 180 deg and 0), and the coarse grid's
    # 36 headings 10 deg apart are 9 rendered
    assert rendered[0] == 5
    r._turned_templates(qf, C.yaw_grid(36), resolution=r.config.fine_resolution, size=size)
    assert rendered[-1] == 9


def test_place_rescore_reach_is_bounded_by_the_fine_search():
    import pytest

    from bevclassic.config import from_mapping
    from bevclassic.errors import ConfigError

    with pytest.raises(ValueError, match="place_rescore_m"):
        PyramidRetriever.Config(place_rescore_m=6.0)
    with pytest.raises(ValueError, match="place_refine_search_m"):
        PyramidRetriever.Config(place_refine_search_m=6.0)
    PyramidRetriever.Config(place_rescore_m=6.0, fine_wide_pairs=2, fine_wide_search_m=6.0)
    with pytest.raises(ConfigError, match="place_rescore_pairs"):
        from_mapping(PyramidRetriever.Config, {"place_rescore_pairs": -1})
    with pytest.raises(ConfigError, match="place_prior_weight"):
        from_mapping(PyramidRetriever.Config, {"place_prior_weight": -0.1})
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="place_prior_weight"):
            PyramidRetriever.Config(place_prior_weight=bad)


def test_rescored_place_pairs_are_refined_within_their_own_reach():
    # the refine searches a rescored pair over +-place_refine_search_m: with 0 each refined pose is
    # its pair's pose rounded to the fine lattice (half a 2 m pixel), with 2 it moves up to
    # 2 m + the rounding + the sub-pixel step; the exhaustive search's pairs keep +-fine_search_m
    town = toy_town(seed=3, size_m=400.0)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    pose = Pose2D(203.0, 196.0, 0.7)
    q = render_query(town, pose, EgoFrame((200, 200), 0.5))
    for reach in (0.0, 2.0):
        r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_refine_search_m=reach))
        res = r.retrieve(q, r.view(r.prepare_map(town), grid))
        d = res.debug
        searched = d["searched_pairs"]
        moves = [max(abs(h[2] - p[0]), abs(h[3] - p[1]))
                 for h, p in zip(d["fine_hypotheses"][:searched], d["pair_poses"][:searched])]
        assert len(moves) == searched > 0
        res_m = r.config.fine_resolution
        assert max(moves) <= reach + res_m + 1e-6, (reach, moves)
        if reach == 0.0:
            assert max(moves) <= res_m / 2 + 1e-6, moves
        assert math.hypot(res.best.pose.x - pose.x, res.best.pose.y - pose.y) < 1.0


def test_rescored_pairs_below_the_refine_ratio_are_not_searched():
    # after the rescore the refine searches only the pairs whose 2 m NCC is at least
    # place_refine_min_ratio of the best; the others keep their rescore (the answer stays)
    town = toy_town(seed=3, size_m=400.0)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    pose = Pose2D(203.0, 196.0, 0.7)
    q = render_query(town, pose, EgoFrame((200, 200), 0.5))
    out = {}
    for ratio in (0.0, 0.9):
        r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_refine_min_ratio=ratio))
        rescore, rescored = r._rescore_pairs, []
        r._rescore_pairs = lambda *a, **k: rescored.append(rescore(*a, **k)) or rescored[-1]
        res = r.retrieve(q, r.view(r.prepare_map(town), grid))
        d = res.debug
        out[ratio] = (d["searched_pairs"], d["pairs"], res, rescored[0])
        assert math.hypot(res.best.pose.x - pose.x, res.best.pose.y - pose.y) < 1.0
    assert out[0.0][0] == out[0.0][1]
    assert out[0.9][0] < out[0.9][1] == out[0.0][1]
    # the pairs not searched keep their rescored pose and score, in the cell of that pose (as a
    # searched hypothesis is put in the cell of its sub-pixel pose)
    d, rescored = out[0.9][2].debug, sorted(out[0.9][3], key=lambda p: -p[0])
    rest = d["fine_hypotheses"][d["searched_pairs"]:]
    assert len(rest) == d["pairs"] - d["searched_pairs"] > 0
    for h, p, s in zip(rest, d["pair_poses"][d["searched_pairs"]:], rescored[d["searched_pairs"]:]):
        assert (h[2], h[3], h[4]) == pytest.approx(p, abs=1e-6)
        assert h[0] == s[0] < 0.9 * rescored[0][0]
        assert h[1] == tuple(grid.cells_of([h[2], h[3]]).tolist())
    with pytest.raises(ValueError, match="place_refine_min_ratio"):
        PyramidRetriever.Config(place_refine_min_ratio=1.0)


def _town_places(town, **opts):
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, **opts))
    return r, r.prepare_map(town)


def test_query_at_a_place_has_that_places_descriptor_marking_channels_too():
    # a full-disc query rendered exactly at a place, at any heading, has (up to the resampling of a
    # turned 0.5 m raster into 4 m pixels) the place's rotation-invariant descriptor, for the area
    # channels and for the marking channels' inner rings; other places are much farther
    town = toy_town(seed=3, size_m=400.0)
    r, mi = _town_places(town)
    cfg, pi = r.config, mi.places
    names = [r.specs[c].name for c in pi.channels]
    assert "ped_crossing+stop_line" in names and "divider" in names
    mark = np.array([n in ("ped_crossing+stop_line", "divider") for n in names])
    assert (pi.scale[mark][:, cfg.place_marking_rings:] == 0).all() and (pi.scale[mark][:, :2] > 0).all()
    rng = np.random.default_rng(5)
    # places with paint near them (the most marking in their inner ring), well inside the town
    inner = ((pi.xy >= 80) & (pi.xy <= 320)).all(1)
    paint = np.where(inner, np.abs(pi.desc[:, mark, 0, 0]).sum(1), -np.inf)
    chosen = []
    for i in np.argsort(-paint):
        if all(np.hypot(*(pi.xy[i] - pi.xy[j])) > 60 for j in chosen):
            chosen.append(i)
        if len(chosen) == 3:
            break
    for at in chosen:
        x, y = (float(v) for v in pi.xy[at])
        dists = []
        for yaw in (0.0, 1.1, -2.4):
            q = render_query(town, Pose2D(x, y, yaw), EgoFrame((200, 200), 0.5))
            (qc,) = F.query_pyramid(q, r.specs, edge_sigma_m=cfg.coarse_edge_sigma_m,
                                    resolutions=[cfg.coarse_resolution])
            qd = P.query_descriptor(qc, pi, r.specs, radius_m=cfg.radius_m, min_coverage=cfg.place_min_coverage)
            assert qd.rings == cfg.place_rings
            d = (qd.mag - pi.desc[at]) ** 2
            dists.append(float(d.sum()))
            # the marking dimensions alone: close to the place's, far from random places'
            others = rng.choice(len(pi.xy), 200, replace=False)
            d_mark = float(d[mark].sum())
            d_other = np.sort(((pi.desc[others][:, mark] - qd.mag[mark]) ** 2).sum((1, 2, 3)))
            assert d_mark < d_other[10], (d_mark, d_other[:12])
        full = pi.distances(qd.mag, qd.rings)
        assert max(dists) < np.quantile(full, 0.01), (dists, np.quantile(full, 0.01))


def test_place_index_arrays_round_trip_and_the_weights_scale_the_descriptor():
    town = toy_town(seed=3, size_m=300.0)
    r, mi = _town_places(town)
    back = P.PlaceIndex.from_arrays(mi.places.arrays())
    for name, a in mi.places.arrays().items():
        np.testing.assert_array_equal(back.arrays()[name], a)
    # an index without its phases or its scale is refused, not searched another way
    for name in ("places_coef", "places_scale"):
        with pytest.raises(KeyError, match=name):
            P.PlaceIndex.from_arrays({k: v for k, v in mi.places.arrays().items() if k != name})
    # the noise weights multiply the unweighted descriptor's squared distances, dimension by dimension
    _, plain = _town_places(town, place_noise={})
    wts = P.noise_weights(r.specs, r.config.place_noise, r.config.place_noise_floor, 5, 2, True)
    np.testing.assert_allclose(mi.places.desc, plain.places.desc * np.sqrt(wts).astype(np.float32), rtol=1e-5,
                               atol=1e-5)
    assert wts[0, 0, 2] < 0.3 < 1 < wts[0, 1, 0]  # the inner ring's harmonic 2 is noisier than the map
    # with neither markings nor weights the descriptor is the one before either (area channels only)
    _, bare = _town_places(town, place_noise={}, place_marking_rings=0)
    area = [i for i, c in enumerate(plain.places.channels) if c in bare.places.channels]
    np.testing.assert_array_equal(bare.places.desc, plain.places.desc[:, area])
    assert len(bare.places.channels) == len(plain.places.channels) - 2


def test_bad_place_descriptor_options_raise():
    import pytest

    from bevclassic.config import from_mapping
    from bevclassic.errors import ConfigError

    with pytest.raises(ValueError, match="place_marking_rings"):
        PyramidRetriever.Config(place_marking_rings=6)
    with pytest.raises(ConfigError, match="place_marking_rings"):
        from_mapping(PyramidRetriever.Config, {"place_marking_rings": -1})
    with pytest.raises(ConfigError, match="place_noise_floor"):
        from_mapping(PyramidRetriever.Config, {"place_noise_floor": 0.0})
    # the fitted noise is for 5 rings x harmonics 0-2: other shapes must say so, {} turns it off
    with pytest.raises(ValueError, match="needs place_rings = 4 rings"):
        PyramidRetriever.Config(place_rings=4)
    PyramidRetriever.Config(place_rings=4, place_noise={})
    for bad in ({"walkway": [[0.1, 0.2]] * 5}, {"walkway": [[0.1, -0.2, 0.3]] * 5}, {"walkway": "x"},
                # not lists at all: a clear error naming the channel, not "'int' object is not iterable"
                {"walkway": 1}, {"walkway": [1, 2, 3, 4, 5]}):
        with pytest.raises(ValueError, match=r"place_noise\['walkway'\]"):
            PyramidRetriever.Config(place_noise=bad)
    # built directly, a config still keeps its options' ranges (-5 pairs took every place but five)
    # headings beyond 720 only cost memory (3600 took 1.4 GB on a 500 m window)
    with pytest.raises(ValueError, match=r"coarse_rotations: 3600 is out of range \(allowed: in \[4, 720\]\)"):
        PyramidRetriever.Config(coarse_rotations=3600)
    assert PyramidRetriever.Config(coarse_rotations=720).coarse_rotations == 720
    # a local sweep's headings per pair are bounded too (fine_step_deg 0.01: 1001 headings, 3 GB on one
    # sample); 181 are allowed, whichever of span and step makes them
    with pytest.raises(ValueError, match=r"fine_span_deg / fine_step_deg sweep 1001 headings per pair, more than 181"):
        PyramidRetriever.Config(fine_step_deg=0.01)
    with pytest.raises(ValueError, match=r"final_span_deg / final_step_deg sweep 401 headings"):
        PyramidRetriever.Config(final_step_deg=0.01)
    # a step so small the ratio is inf: refused the same way, not an OverflowError traceback
    with pytest.raises(ValueError, match=r"fine_span_deg / fine_step_deg sweep inf headings"):
        PyramidRetriever.Config(fine_step_deg=1e-320)
    assert PyramidRetriever.Config(fine_span_deg=90.0, fine_step_deg=1.0).fine_span_deg == 90.0
    for bad in ({"place_rescore_pairs": -5}, {"place_headings": -1}, {"place_candidates": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            PyramidRetriever.Config(**bad)
    # a name that is no channel (misspelt, renamed) must not silently keep weight 1
    with pytest.raises(ValueError, match=r"place_noise names no channel \['walkways'\]"):
        PyramidRetriever.Config(place_noise={"walkways": [[0.1, 0.2, 0.3]] * 5})
    with pytest.raises(ConfigError, match=r"place_noise names no channel \['walkways'\]"):
        from_mapping(PyramidRetriever.Config, {"place_noise": {"walkways": [[0.1, 0.2, 0.3]] * 5}})
    town = toy_town(seed=3, size_m=200.0)
    r = PyramidRetriever()
    canvas = F.map_canvas(town, town.frame.bounds, r.specs, resolution=4.0, pad=13, edge_sigma_m=3.0)
    kw = dict(radius_m=50.0, rings=5, harmonics=2, stride_m=8.0, map_bounds=town.frame.bounds)
    with pytest.raises(ValueError, match="marking_rings"):
        P.build_places(canvas, r.specs, marking_rings=6, **kw)
    with pytest.raises(ValueError, match="broadcast"):
        P.build_places(canvas, r.specs, weights=np.ones((3, 5, 3)), **kw)
    with pytest.raises(ValueError, match=">= 0"):
        P.build_places(canvas, r.specs, weights=-np.ones(3), **kw)


def test_a_partial_noise_table_changes_its_channels_only():
    # the fitted table stays for every channel a user's table does not name (a --set of one
    # channel's row must not unweight the other five), a channel is found however its classes are
    # written, None drops a row, {} turns the weighting off
    from bevclassic.presets import resolve

    default = PyramidRetriever.Config()
    row = [[0.3, 0.3, 1.0]] * 5
    one = PyramidRetriever.Config(place_noise={"carpark_area": row})
    assert one.place_noise == {**default.place_noise, "carpark_area": row}
    from bevclassic.config import parse_overrides

    _, cfg = resolve("fast", parse_overrides([f"retriever.options.place_noise.carpark_area={json.dumps(row)}"]))
    assert cfg["retriever"]["options"]["place_noise"] == one.place_noise  # resolved: every channel's row
    from bevclassic.config import from_mapping

    r = from_mapping(PyramidRetriever.Config, cfg["retriever"]["options"])
    assert r.place_noise == one.place_noise
    spelt = PyramidRetriever.Config(channels={"drivable_area": 1.0, "stop_line + ped_crossing": 1.0},
                                    place_noise={"ped_crossing+stop_line": row[:5]})
    assert spelt.place_noise == {"drivable_area": default.place_noise["drivable_area"],
                                 "stop_line + ped_crossing": row}
    # the default table on fewer channels: theirs, by the retriever's spelling
    few = PyramidRetriever.Config(channels={"drivable_area": 1.0, "stop_line+ped_crossing": 0.5})
    assert few.place_noise == {"drivable_area": default.place_noise["drivable_area"],
                               "stop_line+ped_crossing": default.place_noise["ped_crossing+stop_line"]}
    dropped = PyramidRetriever.Config(place_noise={"walkway": None})
    assert "walkway" not in dropped.place_noise and len(dropped.place_noise) == len(default.place_noise) - 1
    assert PyramidRetriever.Config(place_noise={}).place_noise == {}
    specs = PyramidRetriever(one).specs
    w1 = P.noise_weights(specs, one.place_noise, 0.1, 5, 2, True)
    w0 = P.noise_weights(specs, default.place_noise, 0.1, 5, 2, True)
    carpark = [i for i, c in enumerate(P.place_channels(specs, True)) if specs[c].name == "carpark_area"]
    others = [i for i in range(len(w0)) if i not in carpark]
    np.testing.assert_array_equal(w1[others], w0[others])
    assert w1[carpark].max() < w0[carpark].max()


def test_refine_ratio_zero_searches_every_rescored_pair_also_below_zero():
    # ratio 0 means every pair is searched: a rescored pair whose 2 m NCC is below 0 too (it was
    # left out: score >= 0 x best)
    town = toy_town(seed=3, size_m=400.0)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    q = render_query(town, Pose2D(203.0, 196.0, 0.7), EgoFrame((200, 200), 0.5))
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0, place_refine_min_ratio=0.0,
                                                 place_second_pairs=0))
    rescore = r._rescore_pairs

    def with_a_negative(*a, **k):  # the best three rescored pairs, the third scoring below 0
        pairs = sorted(rescore(*a, **k), key=lambda p: -p[0])[:3]
        return pairs[:2] + [(-0.05,) + tuple(pairs[2][1:])]

    r._rescore_pairs = with_a_negative
    d = r.retrieve(q, r.view(r.prepare_map(town), grid)).debug
    assert d["pairs"] == 3 and d["searched_pairs"] == 3
    # the negative pair was searched: its refined score is the +-4 m search's, not the -0.05 kept
    assert d["fine_hypotheses"][-1][0] > -0.05
