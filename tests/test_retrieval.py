"""Coarse retrievers on a small hand-drawn town: known poses must come back in their cell."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from bevclassic.config import from_mapping
from bevclassic.errors import ConfigError, InputError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import CLASSES, BEVRaster, MapRaster, render_query
from bevclassic.retrieval.correlation import CorrelationRetriever
from bevclassic.retrieval.descriptors import DescriptorRetriever
from bevclassic.retrieval.pyramid import PyramidRetriever

RETRIEVERS = {"pyramid": PyramidRetriever, "correlation": CorrelationRetriever,
              "descriptors": DescriptorRetriever}


def toy_town(seed: int = 3, size_m: float = 400.0, res: float = 0.5) -> MapRaster:
    """A jittered street grid with irregular widths, kerbs, markings and carparks (cv2)."""
    import cv2

    rng = np.random.default_rng(seed)
    n = int(size_m / res)
    px = lambda m: int(round(m / res))  # noqa: E731
    nodes = {(i, j): np.array([30 + 75 * i, 30 + 75 * j], float) + rng.uniform(-22, 22, 2)
             for i in range(6) for j in range(6)}
    edges = [((i, j), (i + di, j + dj)) for (i, j) in nodes for di, dj in ((1, 0), (0, 1))
             if (i + di, j + dj) in nodes and rng.random() < 0.72]
    L = {c: np.zeros((n, n), np.uint8) for c in CLASSES}
    widths = [float(rng.choice([6.0, 7.0, 9.0, 12.0])) for _ in edges]
    to_px = lambda p: (int(round(p[0] / res)), int(round((size_m - p[1]) / res)))  # noqa: E731
    for (a, b), w in zip(edges, widths):
        cv2.line(L["walkway"], to_px(nodes[a]), to_px(nodes[b]), 1, px(w + 6))
    for (a, b), w in zip(edges, widths):
        pa, pb = nodes[a], nodes[b]
        cv2.line(L["drivable_area"], to_px(pa), to_px(pb), 1, px(w))
        d = (pb - pa) / np.linalg.norm(pb - pa)
        if w >= 9:  # dashed centre line
            length = np.linalg.norm(pb - pa)
            for s in np.arange(8, length - 8, 9.0):
                cv2.line(L["divider"], to_px(pa + d * s), to_px(pa + d * (s + 3)), 1, 1)
        if rng.random() < 0.5:  # a zebra crossing near one end
            c = pa + d * 10
            nrm = np.array([-d[1], d[0]])
            cv2.line(L["ped_crossing"], to_px(c - nrm * w / 2), to_px(c + nrm * w / 2), 1, px(3))
            cv2.line(L["stop_line"], to_px(c + d * 3 - nrm * w / 2), to_px(c + d * 3), 1, 1)
    for _ in range(7):
        c = rng.uniform(20, size_m - 60, 2)
        wh = rng.uniform(20, 45, 2)
        cv2.rectangle(L["carpark_area"], to_px(c), to_px(c + wh), 1, -1)
    for c in ("ped_crossing", "stop_line", "divider"):
        L[c] &= L["drivable_area"]
    L["walkway"] &= 1 - L["drivable_area"]
    L["carpark_area"] &= 1 - L["drivable_area"] & 1 - L["walkway"]
    layers = np.stack([L[c] for c in CLASSES]).astype(bool)
    return MapRaster(layers, CLASSES, MapFrame((0.0, 0.0, size_m, size_m), res))


@pytest.fixture(scope="module")
def town() -> MapRaster:
    return toy_town()


@pytest.fixture(scope="module")
def grid() -> SearchGrid:
    return SearchGrid((50.0, 50.0, 350.0, 350.0), 6)


def drive_poses(town: MapRaster, grid: SearchGrid, n: int, seed: int, inset: float = 25.0) -> list[Pose2D]:
    """Random poses on drivable area at least ``inset`` m inside the window, random headings.

    (The paper's protocol keeps the truth >= 50 m from the window edge; closer than the
    query radius, half the query sees map outside the window, see the edge test.)
    """
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = grid.window
    out = []
    while len(out) < n:
        xy = rng.uniform([x0 + inset, y0 + inset], [x1 - inset, y1 - inset])
        r, c = town.frame.rowcol(xy)
        if town.layer("drivable_area")[r, c]:
            out.append(Pose2D(xy[0], xy[1], rng.uniform(-math.pi, math.pi)))
    return out


@pytest.fixture(scope="module")
def indexes(town, grid):
    window = town.crop(grid.window)
    out = {}
    for name, cls in RETRIEVERS.items():
        r = cls(cls.Config())
        out[name] = (r, r.prepare(window, grid))
    return out


@pytest.mark.parametrize("name", list(RETRIEVERS))
def test_query_cropped_from_map_is_retrieved_in_its_cell(name, town, grid, indexes):
    r, index = indexes[name]
    poses = drive_poses(town, grid, 8, seed=11)
    hits, pose_ok = 0, 0
    for pose in poses:
        q = render_query(town, pose, EgoFrame.square(100.0, 0.5), interpolation="linear")
        res = r.retrieve(q, index)
        assert res.ok, res.reason
        assert res.cell_scores.shape == (6, 6)
        best = res.best
        assert best.score == pytest.approx(float(res.cell_scores[best.cell]))
        assert [c.score for c in res.candidates] == sorted((c.score for c in res.candidates), reverse=True)
        hits += best.cell == grid.cell_of(pose.xy)
        near_heading = min(abs(math.remainder(h - pose.yaw, 2 * math.pi)) for h, _ in best.headings)
        pose_ok += best.pose.distance(pose) <= 3.0 and near_heading <= math.radians(5)
    need = 8 if name != "descriptors" else 6
    assert hits >= need, f"{name}: {hits}/8 queries in the right cell"
    if name != "descriptors":
        assert pose_ok >= 7, f"{name}: {pose_ok}/8 pose hypotheses within 3 m / 5 deg"


@pytest.mark.parametrize("name", list(RETRIEVERS))
def test_all_unknown_query_declines(name, indexes):
    r, index = indexes[name]
    frame = EgoFrame.square(100.0, 0.5)
    q = BEVRaster(np.zeros((len(CLASSES),) + frame.shape, np.float32), CLASSES, frame,
                  np.zeros(frame.shape, bool))
    res = r.retrieve(q, index)
    assert not res.ok and res.candidates == () and "valid" in res.reason
    # observed but featureless (e.g. sensors saw only unmapped ground): no confident answer
    q2 = BEVRaster(q.layers, CLASSES, frame, np.ones(frame.shape, bool))
    res2 = r.retrieve(q2, index)
    assert (not res2.ok) or res2.margin < 0.05


@pytest.mark.parametrize("name", ["pyramid", "correlation"])
def test_unknown_pixels_do_not_count_as_no_road(name, town, grid, indexes):
    r, index = indexes[name]
    pose = drive_poses(town, grid, 1, seed=5)[0]
    q = render_query(town, pose, EgoFrame.square(100.0, 0.5), interpolation="linear")
    # the sensors saw only the half-disc ahead (a front camera); the rest is unknown
    ego = q.frame.pixel_centers_ego()
    seen = (np.abs(np.arctan2(ego[..., 1], ego[..., 0])) < math.radians(90)) & (np.hypot(ego[..., 0], ego[..., 1]) < 45)
    masked = BEVRaster(q.layers * seen, CLASSES, q.frame, seen)
    res = r.retrieve(masked, index)
    assert res.ok and res.best.cell == grid.cell_of(pose.xy)
    assert res.best.pose.distance(pose) < 5.0
    # the same pixels declared observed-empty instead of unknown must fit the truth worse
    blind = BEVRaster(masked.layers, CLASSES, q.frame, np.ones(q.shape, bool))
    assert r.retrieve(blind, index).best.score < res.best.score


@pytest.mark.parametrize("name", ["pyramid", "correlation"])
def test_query_at_the_window_edge_uses_map_beyond_the_window(name, town, grid):
    cls = RETRIEVERS[name]
    r = cls(cls.Config())
    x0, y0, x1, y1 = grid.window
    pose = Pose2D(344.65, 96.76, 2.5)  # 5 m from the east edge, on a road of the toy town
    assert town.layer("drivable_area")[tuple(town.frame.rowcol(pose.xy))]
    q = render_query(town, pose, EgoFrame.square(100.0, 0.5), interpolation="linear")
    # the map crop may extend past the search window: positions stay inside the window,
    # the correlation sees the map around them
    index = r.prepare(town.crop((x0 - 50, y0 - 50, x1 + 50, y1 + 50)), grid)
    res = r.retrieve(q, index)
    assert res.best.cell == grid.cell_of(pose.xy) and res.best.pose.distance(pose) < 3.0


@pytest.mark.parametrize("name", ["pyramid", "correlation", "descriptors"])
def test_index_pickle_round_trip(name, town, grid, indexes):
    # a window index keeps in a pickle what retrieve reads (a map index is a file: mapindex.save_index)
    r, index = indexes[name]
    again = pickle.loads(pickle.dumps(index))
    q = render_query(town, drive_poses(town, grid, 1, seed=2)[0], EgoFrame.square(100.0, 0.5))
    a, c = r.retrieve(q, index), r.retrieve(q, again)
    assert [x.cell for x in a.candidates] == [x.cell for x in c.candidates]
    assert [x.pose for x in a.candidates] == [x.pose for x in c.candidates]
    np.testing.assert_array_equal(a.cell_scores, c.cell_scores)


def test_pyramid_rerank_sharpens_the_pose(town, grid, indexes):
    """The 1 m/px re-rank stage moves clean hypotheses closer to the truth than the 2 m stage."""
    r_on, index = indexes["pyramid"]
    assert r_on.config.final_places > 0  # the default re-ranks
    r_off = PyramidRetriever(PyramidRetriever.Config(final_places=0))
    err = {"on": [], "off": []}
    for pose in drive_poses(town, grid, 8, seed=21):
        q = render_query(town, pose, EgoFrame.square(100.0, 0.5), interpolation="linear")
        for key, r in (("on", r_on), ("off", r_off)):
            res = r.retrieve(q, index)
            err[key].append((res.best.pose.distance(pose), math.degrees(res.best.pose.yaw_error(pose))))
        assert res.best.cell == grid.cell_of(pose.xy)
    on, off = np.median(err["on"], 0), np.median(err["off"], 0)
    assert on[0] <= 0.35 and on[1] <= 0.5, f"re-ranked median error {on[0]:.2f} m / {on[1]:.2f} deg"
    assert on[0] < off[0], f"re-rank {on[0]:.2f} m vs 2 m stage {off[0]:.2f} m"


def test_pyramid_index_built_for_a_smaller_search_is_refused(town, grid):
    small = PyramidRetriever(PyramidRetriever.Config(final_places=2, final_search_m=1.0))
    index = small.prepare(town.crop(grid.window), grid)
    wide = PyramidRetriever(PyramidRetriever.Config(final_places=2, final_search_m=3.0,
                                                    final_places_confident=2))  # the final search runs
    q = render_query(town, drive_poses(town, grid, 1, seed=8)[0], EgoFrame.square(100.0, 0.5))
    with pytest.raises(InputError, match="rebuild"):
        wide.retrieve(q, index)


@pytest.mark.parametrize("name", list(RETRIEVERS))
def test_unknown_config_keys_raise(name):
    cls = RETRIEVERS[name]
    with pytest.raises(ConfigError, match="unknown key 'radius'"):
        from_mapping(cls.Config, {"radius": 3.0})
    with pytest.raises(ConfigError, match="unknown class 'road'"):
        cls(from_mapping(cls.Config, {"channels": {"road": 1.0}}))


def test_registered_by_name():
    from bevclassic.registry import _registry
    import bevclassic.retrieval  # noqa: F401

    for name, cls in RETRIEVERS.items():
        assert _registry["retriever"][name].cls is cls


def _fine_level(r, town, pose):
    """A clean query at ``pose`` and what the pyramid's fine search takes of it: (query, its
    fine level, the channel weights, the active channels)."""
    from bevclassic.retrieval import _features as F

    cfg = r.config
    q = render_query(town, pose, EgoFrame.square(100.0, 0.5), interpolation="linear")
    (qf,) = F.query_pyramid(q, r.specs, edge_sigma_m=cfg.edge_sigma_m, resolutions=[cfg.fine_resolution])
    weights = np.array([s.weight for s in r.specs])
    active = F.active_channels(q, r.specs, min_area_m2=cfg.min_channel_area_m2,
                               edge_sigma_m=cfg.edge_sigma_m, level=qf)
    return q, qf, weights, active


def test_pyramid_wide_fine_search_reaches_a_truth_7m_from_its_seed(town, grid):
    """A fine search seeded 7 m off the truth finds it with +-8 m, not with the default +-4 m."""
    r = PyramidRetriever(PyramidRetriever.Config(fine_wide_pairs=1, fine_wide_search_m=8.0))
    index = r.prepare(town.crop(grid.window), grid)
    cfg = r.config
    pose = drive_poses(town, grid, 1, seed=5, inset=40.0)[0]
    q, qf, weights, active = _fine_level(r, town, pose)
    pf = index.positions("fine")
    seed = pf.index_of((pose.x + 7.0, pose.y - 1.0))
    errors = {}
    for reach in (cfg.fine_search_m, cfg.fine_wide_search_m):
        (h,) = r._local_search(qf, index.fine, pf, [seed], [pose.yaw], weights, active, r._support(q),
                                  resolution=cfg.fine_resolution, search_m=reach, span_deg=cfg.fine_span_deg,
                                  step_deg=cfg.fine_step_deg)
        errors[reach] = math.hypot(h[2] - pose.x, h[3] - pose.y)
    assert errors[8.0] <= 1.0, f"+-8 m search ended {errors[8.0]:.2f} m from the truth"
    assert errors[4.0] >= 2.5, f"+-4 m search cannot reach 7 m, ended {errors[4.0]:.2f} m away"


def test_pyramid_coarse_ratio_prunes_pairs_not_the_answer(town, grid, indexes):
    """Pairs far below the best coarse score are not searched; the answer stays in its cell and
    the margin stays on the refined scale (no cell is left pinned just below the best)."""
    _, index = indexes["pyramid"]
    r = PyramidRetriever(PyramidRetriever.Config(fine_min_coarse_ratio=0.75))
    r_all = PyramidRetriever(PyramidRetriever.Config(fine_min_coarse_ratio=0.0))
    for pose in drive_poses(town, grid, 4, seed=13):
        q = render_query(town, pose, EgoFrame.square(100.0, 0.5), interpolation="linear")
        pruned, full = r.retrieve(q, index), r_all.retrieve(q, index)
        assert pruned.best.cell == grid.cell_of(pose.xy)
        assert pruned.debug["searched_pairs"] < pruned.debug["pairs"] == full.debug["pairs"]
        assert full.debug["searched_pairs"] == full.debug["pairs"]
        assert pruned.margin == pytest.approx(full.margin, abs=0.1)
        assert pruned.margin > 0.05


def straight_road_with_a_stop_line() -> MapRaster:
    """An 8 m road along y = 225 m with walkways and one 0.5 m x 4 m stop line at x = 175 m:
    every place along the road looks the same except for the stop line."""
    size, res = 400.0, 0.5
    n = int(size / res)
    row = lambda y: int(round((size - y) / res))  # noqa: E731
    col = lambda x: int(round(x / res))  # noqa: E731
    L = {c: np.zeros((n, n), bool) for c in CLASSES}
    L["drivable_area"][row(229):row(221), :] = True
    L["walkway"][row(232):row(229), :] = True
    L["walkway"][row(221):row(218), :] = True
    L["stop_line"][row(225):row(221), col(174.5):col(175.0)] = True
    return MapRaster(np.stack([L[c] for c in CLASSES]), CLASSES, MapFrame((0.0, 0.0, size, size), res))


def test_pyramid_a_lone_stop_line_counts():
    """A stop line is 0.05 % of the query disc: it must still take part in the score, since
    it is the only thing that tells this place from the rest of the road."""
    from bevclassic.retrieval import _features as F

    town = straight_road_with_a_stop_line()
    grid = SearchGrid((50.0, 50.0, 350.0, 350.0), 6)
    marks = next(i for i, s in enumerate(PyramidRetriever().specs) if "stop_line" in s.classes)
    for area, expect_used in ((1.0, True), (-1.0, False)):  # the default; the old per-pixel variance test
        r = PyramidRetriever(PyramidRetriever.Config(min_channel_area_m2=area))
        index = r.prepare(town.crop(grid.window), grid)
        for x in (160.0, 190.0):  # 15 m before and after the stop line
            pose = Pose2D(x, 223.0, 0.03)
            q = render_query(town, pose, EgoFrame.square(100.0, 0.5), interpolation="linear")
            (qf,) = F.query_pyramid(q, r.specs, edge_sigma_m=r.config.edge_sigma_m,
                                    resolutions=[r.config.fine_resolution])
            active = F.active_channels(q, r.specs, min_area_m2=area, edge_sigma_m=r.config.edge_sigma_m,
                                       level=qf)
            assert bool(active[marks]) is expect_used
            res = r.retrieve(q, index)
            if expect_used:
                assert res.best.cell == grid.cell_of(pose.xy) and res.best.pose.distance(pose) < 1.0
                assert res.margin > 0.1
            else:  # without it the road is the same everywhere: no confident answer
                assert res.margin < 0.05
