"""Kill tests for the retrieval mutants of the mut24 audit (/work/wt/mut24_findings.md): the pyramid
retriever's index and searches, the shared peak / cell helpers, on small synthetic maps with a known answer."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.geometry import MapFrame
from bevclassic.grid import SearchGrid
from bevclassic.raster import CLASSES, MapRaster


def _cross_map(size_m: float = 200.0, res: float = 0.5) -> MapRaster:
    """A road along x and one along y (20 m wide) on a ``size_m`` square map."""
    fr = MapFrame((0.0, 0.0, size_m, size_m), res)
    lay = np.zeros((len(CLASSES),) + fr.shape, bool)
    lay[0, 100:140, :] = True
    lay[0, :, 250:290] = True
    return MapRaster(lay, CLASSES, fr)


def test_the_coarse_map_beyond_the_raster_is_whitened_to_zero():
    """PYR02: the coarse canvas reaches half a template past the window; where it lies outside the map
    raster the map is unknown and its whitened channels are 0 (neither match nor mismatch). Without the
    validity mask the local normalisation gives the unknown rim the negative of its neighbours' mean."""
    from bevclassic.retrieval.pyramid import PyramidRetriever
    from bevclassic.retrieval.pyramid_index import inside_fraction

    m = _cross_map()
    idx = PyramidRetriever().prepare(m, SearchGrid(m.frame.bounds, 4))
    outside = inside_fraction(idx.coarse_frame, m.frame.bounds) == 0
    assert outside.sum() > 1000 and (~outside).sum() > 1000
    assert np.abs(idx.coarse[:, outside]).max() == 0.0
    assert np.abs(idx.coarse[:, ~outside]).max() > 1.0


def test_a_map_index_view_leaves_the_map_beyond_the_window_unknown_to_the_coarse_level():
    """PYR03: a window's view of a whole-map index scores the coarse level as a window of its own would:
    the map past the window's edge is zeroed (else cells on the window's rim out-score the true cell,
    eval/results/speed_merged.md). Here both roads run on past the window, so without the mask the rim
    holds their whitened channels."""
    from bevclassic.retrieval.pyramid import PyramidRetriever
    from bevclassic.retrieval.pyramid_index import inside_fraction

    fr = MapFrame((0.0, 0.0, 400.0, 400.0), 0.5)
    lay = np.zeros((len(CLASSES),) + fr.shape, bool)
    lay[0, 300:340, :] = True
    lay[0, :, 450:490] = True
    r = PyramidRetriever()
    grid = SearchGrid((100.0, 100.0, 300.0, 300.0), 4)
    view = r.view(r.prepare_map(MapRaster(lay, CLASSES, fr)), grid)
    beyond = inside_fraction(view.coarse_frame, grid.window) < 0.5
    assert beyond.sum() > 1000
    assert np.abs(view.coarse[:, beyond]).max() == 0.0
    assert np.abs(view.coarse[:, ~beyond]).max() > 1.0


def test_a_window_of_exactly_place_search_min_km2_is_searched_by_place():
    """PYR04: windows "of at least" ``place_search_min_km2`` take the place search; 200 m x 200 m is 0.04 km^2
    exactly in floats, and a window half a metre narrower stays exhaustive."""
    from bevclassic.retrieval.pyramid import PyramidRetriever

    fr = MapFrame((0.0, 0.0, 400.0, 400.0), 0.5)
    lay = np.zeros((len(CLASSES),) + fr.shape, bool)
    lay[0, 300:340, :] = True
    lay[0, :, 450:490] = True
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.04))
    index = r.prepare_map(MapRaster(lay, CLASSES, fr))
    assert r.view(index, SearchGrid((100.0, 100.0, 300.0, 300.0), 4)).places is not None
    assert r.view(index, SearchGrid((100.0, 100.0, 299.5, 300.0), 4)).places is None


def test_a_fine_patch_past_the_map_edge_ignores_what_the_query_shows_beyond_it():
    """PYR11: a fine-level patch that reaches past the map raster is scored by the map-masked NCC, so the
    query's pixels over unknown map neither match nor mismatch: two queries alike over the map and opposite
    more than 12 m past its east edge (beyond the edge softening's reach) score the same at the true pose.
    Scored as if the map were known everywhere (0 = no road), the inverted query scored 0.45 against 0.73."""
    from bevclassic.raster import BEVRaster, render_query
    from bevclassic.retrieval import _features as F
    from bevclassic.retrieval.pyramid import PyramidRetriever
    from bevclassic.synth import make_town

    from conftest import junction_window

    town = make_town(41, size_m=600.0)
    p, _, grid = junction_window()
    crop = tuple(round(v * 2) / 2 for v in (p.x + 30 - 400, grid.window[1], p.x + 30, grid.window[3]))
    q1 = render_query(town.map, p)
    world = p.transform(q1.frame.pixel_centers_ego().reshape(-1, 2)).reshape(q1.frame.shape + (2,))
    far = world[..., 0] > crop[2] + 12.0
    assert far.sum() > 1000
    lay = q1.layers.copy()
    lay[:, far] = 1.0 - lay[:, far]
    q2 = BEVRaster(lay, q1.classes, q1.frame, q1.valid)
    r = PyramidRetriever()
    cfg = r.config
    index = r.prepare(town.map.crop(crop), SearchGrid(crop, 8))
    pf = index.positions("fine")
    support = r._support(q1)
    weights = np.array([s.weight for s in r.specs])
    scores = []
    for q in (q1, q2):
        (qf,) = F.query_pyramid(q, r.specs, edge_sigma_m=cfg.edge_sigma_m, resolutions=[cfg.fine_resolution])
        (hyp,) = r._local_search(qf, index.fine, pf, [pf.index_of(p.xy)], [p.yaw], weights,
                                 np.ones(len(r.specs), bool), support, resolution=cfg.fine_resolution,
                                 search_m=0.0, span_deg=0.0, step_deg=cfg.fine_step_deg)
        scores.append(hyp[0])
    assert scores[0] > 0.5
    assert scores[1] == pytest.approx(scores[0], abs=1e-5)


def _paraboloid(t: int, di: float, dj: float, dk: float) -> np.ndarray:
    """(1 centre, 3 headings, 2t + 1, 2t + 1) scores of a paraboloid whose peak is (di, dj) positions and dk
    heading steps off the centre: the parabola fit recovers such a peak exactly."""
    a = np.arange(-t, t + 1)
    k = np.arange(-1, 2)
    s = (1.0 - 0.1 * (a[:, None] - di) ** 2 - 0.1 * (a[None, :] - dj) ** 2)[None, None]
    return (s - 0.05 * ((k - dk) ** 2)[None, :, None, None]).astype(np.float32)


def test_a_local_search_peak_is_placed_sub_pixel_and_sub_step_where_the_scores_put_it():
    """PYR12-PYR14, COM05: the refine's sub-pixel peak of a paraboloid 0.3 rows south and 0.2 columns west of
    its centre and a quarter heading step on: 2 m positions from (0, 100), so x = 30 * 2 - 0.4 and
    y = 100 - 20.3 * 2, heading 1 rad + 0.25 x 2.5 deg. A flipped sub-pixel sign is 0.8 m off."""
    import math

    from bevclassic.retrieval import _common as C
    from bevclassic.retrieval.pyramid import PyramidRetriever

    pos = C.Positions.of(SearchGrid((0.0, 0.0, 100.0, 100.0), 4), 2.0)
    offs = np.radians([-2.5, 0.0, 2.5])
    (got,) = PyramidRetriever._local_peaks(_paraboloid(2, 0.3, -0.2, 0.25), pos, [(20, 30)], [1.0], offs, 2,
                                           math.radians(2.5))
    score, cell, x, y, yaw = got
    assert (x, y) == pytest.approx((59.6, 59.4), abs=1e-5)
    assert yaw == pytest.approx(1.0 + math.radians(0.25 * 2.5), abs=1e-7)
    assert cell == (1, 2) and score == pytest.approx(1.0 - 0.1 * (0.09 + 0.04) - 0.05 * 0.0625, abs=0.02)
    # the peak on the edge of the offsets: no parabola there (its far neighbour is not sampled)
    (edge,) = PyramidRetriever._local_peaks(_paraboloid(2, -2.0, 0.0, 0.0), pos, [(20, 30)], [0.0], offs, 2,
                                            math.radians(2.5))
    assert edge[2:4] == pytest.approx((60.0, 100.0 - 18 * 2.0), abs=1e-6)


def test_a_local_search_never_places_the_ego_past_the_window():
    """PYR15: offsets past the last position row score -inf: with the paraboloid's peak one row past the
    window's south edge (row 51 of 51 rows), the answer is the best position inside, on row 50 (y = 0)."""
    import math

    from bevclassic.retrieval import _common as C
    from bevclassic.retrieval.pyramid import PyramidRetriever

    pos = C.Positions.of(SearchGrid((0.0, 0.0, 100.0, 100.0), 4), 2.0)
    assert pos.shape == (51, 51)
    (got,) = PyramidRetriever._local_peaks(_paraboloid(2, 1.0, 0.0, 0.0), pos, [(50, 30)], [0.0],
                                           np.radians([-2.5, 0.0, 2.5]), 2, math.radians(2.5))
    assert got[3] >= 0.0 and got[1] == (3, 2)


def test_a_half_probability_area_has_a_boundary_in_the_edge_channel():
    """FT02: a class layer is "there" from 0.5 on (the dataset writer's rule), so a camera BEV's 0.5 block
    has its boundary band in an ``edge:`` channel: the 3 x 3 dilation minus erosion, two pixels wide."""
    from bevclassic.retrieval._features import _soft_edge

    a = np.zeros((12, 12), np.float32)
    a[3:9, 3:9] = 0.5
    band = _soft_edge(a, None, 0.0)
    want = np.zeros((12, 12), np.float32)
    want[2:10, 2:10] = 1.0
    want[4:8, 4:8] = 0.0
    np.testing.assert_array_equal(band, want)


def test_the_edge_of_the_observed_area_is_no_class_boundary():
    """FT03: a road filling the observed part of a query (unknown pixels carry 0 evidence) has no boundary
    where the observation ends: the band is kept only a pixel inside the valid area (its erosion)."""
    from bevclassic.retrieval._features import _soft_edge

    valid = np.zeros((12, 12), bool)
    valid[:, :8] = True
    a = valid.astype(np.float32)
    assert _soft_edge(a, None, 0.0)[:, 7].all()  # without the mask the cut is a boundary
    np.testing.assert_array_equal(_soft_edge(a, valid, 0.0), np.zeros((12, 12), np.float32))
    a[:, 2] = 0.0  # a real boundary inside the observed area stays
    assert _soft_edge(a, valid, 0.0)[:, 1:4].all()


def test_a_template_is_the_smallest_even_square_holding_the_disc():
    """FT05: 50 m at 2 m/px is 50 px, at 4 m/px 26 px (12.5 px rounded up, doubled); a template larger than
    that only costs (every canvas's pad is half of it)."""
    from bevclassic.retrieval._features import template_size

    assert [template_size(r, 50.0) for r in (1.0, 2.0, 4.0, 3.0)] == [100, 50, 26, 34]


def test_a_cell_never_refined_scores_below_every_refined_cell():
    """PYR16: cells without a refined hypothesis get their coarse score mapped onto the fine scale by the
    line through the refined cells, kept below the lowest refined score: here the line maps coarse 2.0 to
    2.1, above both refined cells, and the cell must stay just below 0.3 (they ranked lower)."""
    import math

    from bevclassic.retrieval.pyramid import PyramidRetriever

    coarse = np.array([[1.0, 0.5], [2.0, -np.inf]])
    hyps = [(0.9, (0, 0), 10.0, 10.0, 0.0), (0.3, (0, 1), 60.0, 10.0, 0.0)]
    cells, entries = PyramidRetriever()._cells(hyps, coarse, math.radians(30.0), coarse_scale=True)
    assert cells[0, 0] == 0.9 and cells[0, 1] == 0.3
    assert cells[1, 0] == pytest.approx(0.3 - 1e-6, abs=1e-9) and cells[1, 1] == -np.inf
    assert [e[0] for e in entries] == [(0, 0), (0, 1)]


def test_a_map_canvas_snaps_its_origin_to_the_nearest_map_pixel():
    """FT07: a window corner 0.2 m east of a 0.5 m map pixel edge starts its canvas on that edge (100.0, the
    nearest), not the next one (100.5): the canvas's pixels are whole map pixels, the nearest ones."""
    from bevclassic.retrieval._features import map_canvas, parse_channels

    m = _cross_map()
    c = map_canvas(m, (100.2, 50.2, 150.2, 100.2), parse_channels({"drivable_area": 1.0}), resolution=2.0, pad=0,
                   edge_sigma_m=0.0)
    assert c.frame.bounds == pytest.approx((100.0, 50.0, 150.0, 100.0))
    assert c.channels.shape == (1, 25, 25) and c.valid.min() == 1.0


def test_the_rerank_moves_the_other_places_by_the_finalists_change():
    """PYR17, PYR18: after the re-rank the finalist takes its final score (0.9, up 0.1 from the fine 0.8) and every
    other refined place moves by that same change (0.7 -> 0.8, 0.5 -> 0.6), kept below the finalist; moved
    the other way the runner-up would lose 0.2 and the margin grow."""
    import math

    from bevclassic.retrieval import _common as C
    from bevclassic.retrieval.pyramid import PyramidRetriever

    grid = SearchGrid((0.0, 0.0, 100.0, 100.0), 4)
    pos = C.Positions.of(grid, 1.0)

    class _Index:
        final = None

        @staticmethod
        def positions(level):
            return pos

    class _R(PyramidRetriever):
        def _search_hypotheses(self, q, canvas, p, centres, yaws, reaches, *a, **k):
            return [(0.9, (0, 0), 12.0, 88.0, 0.0), (0.6, (2, 2), 62.0, 38.0, 0.0)][:len(centres)]

    r = _R()
    sep = math.radians(30.0)
    fine = [(0.8, (0, 0), 12.0, 88.0, 0.0), (0.7, (2, 2), 62.0, 38.0, 0.0), (0.5, (3, 0), 12.0, 12.0, 0.0)]
    coarse = np.full(grid.shape, 0.1)
    cells, entries = r._cells(fine, coarse, sep, coarse_scale=True)
    cells, entries, finals = r._rerank(None, object(), _Index(), fine, cells, entries, coarse, None, None, None,
                                       sep, places=1)
    assert finals == [(0.9, (0, 0), 12.0, 88.0, 0.0)]
    assert cells[0, 0] == pytest.approx(0.9) and cells[2, 2] == pytest.approx(0.8)
    assert cells[3, 0] == pytest.approx(0.6)
    assert C.margin_of(cells, (0, 0)) == pytest.approx(0.1 / 0.9)
    # PYR18: two finalists (0.8 -> 0.9, 0.75 -> 0.6: median change -0.025); the third place, 0.7 - 0.025,
    # stays below the lower finalist, 0.6
    fine = [(0.8, (0, 0), 12.0, 88.0, 0.0), (0.75, (2, 2), 62.0, 38.0, 0.0), (0.7, (3, 0), 12.0, 12.0, 0.0)]
    cells, entries = r._cells(fine, coarse, sep, coarse_scale=True)
    cells, entries, finals = r._rerank(None, object(), _Index(), fine, cells, entries, coarse, None, None, None,
                                       sep, places=2)
    assert len(finals) == 2 and cells[0, 0] == pytest.approx(0.9) and cells[2, 2] == pytest.approx(0.6)
    assert cells[3, 0] == pytest.approx(0.6 - 1e-6, abs=1e-9)


def test_a_map_canvas_marks_the_columns_past_the_map_unknown():
    """FT08: a canvas reaching 20 m past the map's east edge holds validity 0 there (and no channel), 1 over
    the map."""
    from bevclassic.retrieval._features import map_canvas, parse_channels

    m = _cross_map()
    c = map_canvas(m, (150.0, 120.0, 220.0, 170.0), parse_channels({"drivable_area": 1.0}), resolution=2.0, pad=0,
                   edge_sigma_m=0.0)
    assert c.frame.bounds == pytest.approx((150.0, 120.0, 220.0, 170.0))
    assert c.valid[:, :25].min() == 1.0 and c.valid[:, 25:].max() == 0.0
    assert c.channels[:, :, 25:].max() == 0.0 and c.channels[:, :, :25].max() == 1.0


def test_the_rerank_searches_every_finalist_only_when_the_answer_is_unsure():
    """PYR19: a confident answer (margin 0.56 >= final_skip_margin 0.15) re-searches only its best place, to
    sharpen its pose; two identical places (margin 0) re-search all ``final_places`` finalists, which is what
    decides between look-alikes."""
    from bevclassic.raster import render_query
    from bevclassic.retrieval.pyramid import PyramidRetriever

    from conftest import junction_window, with_twin

    p, win, grid = junction_window()
    r = PyramidRetriever()
    sure = r.retrieve(render_query(win, p), r.prepare(win, grid))
    assert sure.margin >= r.config.final_skip_margin and sure.debug["final_places"] == 1
    _, twins = with_twin(p, win)
    unsure = r.retrieve(render_query(twins, p), r.prepare(twins, grid))
    assert unsure.margin < r.config.final_skip_margin and unsure.debug["final_places"] == r.config.final_places


def test_the_marking_disc_reaches_the_farthest_observed_marking_plus_the_margin():
    """FT10, FT11: a query's only marking 30 m to the left of the ego (pixel row 100, column 40 of a 100 m query at
    0.5 m/px: ego (-0.25, 29.75)) makes the marking channels' disc hypot(-0.25, 29.75) + 4 m; the full disc
    stays 50 m, and the marking-only channels are group 1."""
    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import BEVRaster
    from bevclassic.retrieval._features import parse_channels, support_groups
    from bevclassic.retrieval.correlation import default_channels

    lay = np.zeros((len(CLASSES), 200, 200), np.float32)
    lay[CLASSES.index("stop_line"), 100, 40] = 1.0
    specs = parse_channels(default_channels())
    radii, groups = support_groups(specs, BEVRaster(lay, CLASSES, EgoFrame((200, 200), 0.5)), radius_m=50.0,
                                   margin_m=4.0)
    assert radii == pytest.approx([50.0, np.hypot(0.25, 29.75) + 4.0])
    marking = [all(c in ("ped_crossing", "stop_line", "divider") for c in s.classes) for s in specs]
    assert groups.tolist() == [int(m) for m in marking] and any(marking)
    # FT11: a marking 1.75 m ahead gives 5.75 m, raised to the 10 m floor
    lay[:] = 0.0
    lay[CLASSES.index("stop_line"), 96, 100] = 1.0
    radii, _ = support_groups(specs, BEVRaster(lay, CLASSES, EgoFrame((200, 200), 0.5)), radius_m=50.0, margin_m=4.0)
    assert radii == pytest.approx([50.0, 10.0])


def test_a_channel_with_exactly_the_minimum_structure_takes_part():
    """FT12-FT14: "at least ``min_channel_area_m2``": a 10 x 10 m query at 0.5 m/px half road has p (1 - p) A =
    0.25 x 100 m^2 = 25 m^2 of structure exactly (in m^2, not pixels), and takes part at a minimum of 25 m^2, not
    at 25.5."""
    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import BEVRaster
    from bevclassic.retrieval._features import active_channels, channel_structure_m2, parse_channels, query_pyramid

    lay = np.zeros((len(CLASSES), 20, 20), np.float32)
    lay[0, :10] = 1.0
    q = BEVRaster(lay, CLASSES, EgoFrame((20, 20), 0.5))
    specs = parse_channels({"drivable_area": 1.0, "walkway": 1.0})
    (full,) = query_pyramid(q, specs, edge_sigma_m=0.0, resolutions=[0.5])
    assert channel_structure_m2(full).tolist() == [25.0, 0.0]
    assert active_channels(q, specs, min_area_m2=25.0, edge_sigma_m=0.0, level=full).tolist() == [True, False]
    assert active_channels(q, specs, min_area_m2=25.5, edge_sigma_m=0.0, level=full).tolist() == [False, False]


def test_a_template_holds_no_value_outside_its_disc():
    """FT15: templates are premultiplied by their weight, which is 0 outside the ``radius_m`` disc: a query
    that is road everywhere gives values 0 in the template's corners, as its weights."""
    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import BEVRaster
    from bevclassic.retrieval._features import disc_mask, parse_channels, query_pyramid, templates

    lay = np.zeros((len(CLASSES), 200, 200), np.float32)
    lay[0] = 1.0
    specs = parse_channels({"drivable_area": 1.0})
    (q,) = query_pyramid(BEVRaster(lay, CLASSES, EgoFrame((200, 200), 0.5)), specs, edge_sigma_m=0.0,
                         resolutions=[2.0])
    vals, wts = templates(q, [0.3], resolution=2.0, size=50, radius_m=40.0)
    outside = disc_mask(50, 2.0, 40.0) == 0
    assert outside.sum() > 500
    assert vals[0, 0][outside].max() == 0.0 and wts[0][outside].max() == 0.0
    assert vals[0, 0][~outside].min() > 0.9


def test_the_coarse_peak_s_sub_pixel_offset_is_row_then_column():
    """PYR24: with ``coarse_subpixel`` the fine search starts at the coarse peak refined by parabola: a
    paraboloid peaking 0.3 rows and -0.2 columns off (3, 4) gives (3.3, 3.8)."""
    from bevclassic.retrieval.pyramid import PyramidRetriever

    a = np.arange(8.0)
    surf = 1.0 - 0.1 * (a[:, None] - 3.3) ** 2 - 0.1 * (a[None, :] - 3.8) ** 2
    r = PyramidRetriever(PyramidRetriever.Config(coarse_subpixel=True))
    assert r._peak_at(surf, 3, 4) == pytest.approx((3.3, 3.8))
    assert PyramidRetriever()._peak_at(surf, 3, 4) == (3, 4)


def test_query_channels_carry_nothing_where_the_query_saw_nothing():
    """FT16: channels are premultiplied by the validity: an in-memory query (a camera BEV) with evidence 1
    everywhere but observed only in its west half holds values (and weight) 0 in the east half."""
    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import BEVRaster
    from bevclassic.retrieval._features import parse_channels, query_pyramid

    lay = np.ones((len(CLASSES), 20, 20), np.float32)
    valid = np.zeros((20, 20), bool)
    valid[:, :10] = True
    (q,) = query_pyramid(BEVRaster(lay, CLASSES, EgoFrame((20, 20), 0.5), valid),
                         parse_channels({"drivable_area": 1.0}), edge_sigma_m=0.0, resolutions=[1.0])
    np.testing.assert_array_equal(q.weight[:, 5:], 0.0)
    np.testing.assert_array_equal(q.values[0][:, 5:], 0.0)
    np.testing.assert_array_equal(q.values[0][:, :5], 1.0)


def test_the_place_search_s_rescore_reach_may_not_exceed_the_fine_search():
    """PYR26: ``place_rescore_m`` and ``place_refine_search_m`` reach at most the fine level's search (its
    canvas margin): 4.5 m against the default 4 m is refused when built."""
    from bevclassic.retrieval.pyramid import PyramidRetriever

    assert PyramidRetriever.Config(place_rescore_m=4.0).place_rescore_m == 4.0
    for name in ("place_rescore_m", "place_refine_search_m"):
        with pytest.raises(ValueError, match=f"{name} must not exceed the fine level's search"):
            PyramidRetriever.Config(**{name: 4.5})


def test_the_margin_leaves_out_the_best_cell_s_whole_3x3_block():
    """COM01, COM02, COM13: margin = (best - best outside its 3 x 3 block) / |best|: the neighbour just south
    (0.9) is inside the block, so the rival is 0.5 and the margin 0.5; with no cell outside the block the margin
    is 1, and a best score <= 0 has none (0)."""
    from bevclassic.retrieval._common import margin_of

    cells = np.full((5, 5), -np.inf)
    cells[2, 2], cells[3, 2], cells[1, 3], cells[0, 0] = 1.0, 0.9, 0.8, 0.5
    assert margin_of(cells, (2, 2)) == pytest.approx(0.5)
    cells[0, 0] = -np.inf
    assert margin_of(cells, (2, 2)) == 1.0
    assert margin_of(np.array([[-0.2, -0.5], [-0.9, -0.9]]), (0, 0)) == 0.0


def test_inside_fraction_is_each_pixel_s_share_of_the_bounds():
    """PI01, PI02: 2 m pixels of a frame (0, 0)-(10, 10) against bounds (1, 0, 10, 9): the west column is half
    inside, the north row half inside, their corner a quarter."""
    from bevclassic.retrieval.pyramid_index import inside_fraction

    f = inside_fraction(MapFrame((0.0, 0.0, 10.0, 10.0), 2.0), (1.0, 0.0, 10.0, 9.0))
    assert f.shape == (5, 5)
    assert f[0, 0] == 0.25 and f[0, 1] == 0.5 and f[1, 0] == 0.5 and f[1:, 1:].min() == 1.0


def test_a_window_reaching_past_a_map_index_s_border_is_refused():
    """PI03: a view's canvas must lie inside the whole-map canvas on every side: one reaching past the east or
    south border was sliced short (numpy clips) and scored against the wrong positions."""
    from bevclassic.errors import InputError
    from bevclassic.retrieval.pyramid_index import LocalCanvas, window_slice

    level = LocalCanvas(np.zeros((1, 10, 10), np.float32), np.ones((10, 10), np.float32),
                        MapFrame((0.0, 0.0, 10.0, 10.0), 1.0), 0, 0)
    view, pad = window_slice(level, SearchGrid((2.0, 2.0, 8.0, 8.0), 2), 1, 0)
    assert pad == 1 and view.frame.bounds == (1.0, 1.0, 9.0, 9.0) and view.channels.shape == (1, 8, 8)
    for window in ((4.0, 2.0, 10.0, 8.0), (2.0, 0.0, 8.0, 6.0)):
        with pytest.raises(InputError, match="reaches past the map index's border"):
            window_slice(level, SearchGrid(window, 2), 1, 0)


def test_coarse_peaks_are_at_least_the_nms_radius_apart():
    """COM03: "at least ``radius`` px apart": a second peak exactly 3 px from the first (the default 12 m at 4 m)
    is suppressed, the one 4 px away is the next peak."""
    from bevclassic.retrieval._common import nms_peaks

    s = np.zeros((11, 11))
    s[5, 5], s[5, 8], s[5, 9] = 1.0, 0.9, 0.5
    assert nms_peaks(s, 2, 3.0) == [(5, 5), (5, 9)]


def test_the_shared_peak_and_position_helpers_by_hand():
    """COM04, COM06-COM12: the one parabola fit (peak of (-1, 0.9), (0, 1), (1, 0.8) at -1/6), no fit on a
    surface's edge, the headings lattice from 0, k heading modes, and the positions of a rectangular window:
    (h, w) = (3, 5) positions 2 m apart from (10, 20), nearest position by rounding, cells pooled and ranked
    row by row."""
    import math

    from bevclassic.retrieval import _common as C

    assert C.parabola(0.9, 1.0, 0.8) == pytest.approx(-1 / 6)
    surf = np.array([[1.0, 0.5], [0.9, 0.2], [0.1, 0.0]])
    assert C.peak_offset(surf, 0, 0) == (0.0, 0.0)
    assert C.yaw_grid(4) == pytest.approx([0.0, math.pi / 2, math.pi, 3 * math.pi / 2])
    modes = C.heading_modes(np.array([0.1, 0.9, 0.2, 0.1, 0.8, 0.3, 0.1, 0.7]), C.yaw_grid(8), 2,
                            min_separation=math.radians(30))
    assert [round(s, 6) for _, s in modes] == [0.9, 0.8]
    grid = SearchGrid((10.0, 14.0, 20.0, 20.0), (2, 3))
    pos = C.Positions.at(grid, (10.0, 20.0), 2.0, (3, 5), np.array([0, 0, 1]), np.array([0, 0, 1, 1, 2]))
    assert pos.frame.bounds == (10.0, 14.0, 20.0, 20.0) and pos.shape == (3, 5)
    assert pos.indices_of([(11.3, 18.7), (10.9, 19.1)]) == [(1, 1), (0, 0)]
    surface = np.arange(15.0).reshape(3, 5)
    cells = C.cell_pool(surface, pos)
    np.testing.assert_array_equal(cells, [[6.0, 8.0, 9.0], [11.0, 13.0, 14.0]])
    assert list(C.top_cells(cells, surface, pos, 2)) == [((1, 2), (2, 4)), ((1, 1), (2, 3))]


def test_the_combined_score_is_the_weighted_mean_of_the_active_channels():
    """NC07: channels the query did not observe are left out of the mean (their NCC is not computed, left 0):
    0.8 on the one active channel of two is 0.8, not 0.4; weights 3 and 1 on two active ones give 0.65."""
    from bevclassic.ncc import combine

    ncc = np.array([0.8, 0.0, 0.2], np.float32).reshape(1, 3, 1, 1)
    assert combine(ncc, np.array([1.0, 1.0, 0.0]), np.array([True, False, False]))[0, 0, 0] == pytest.approx(0.8)
    assert combine(ncc, np.array([3.0, 2.0, 1.0]), np.array([True, False, True]))[0, 0, 0] == pytest.approx(0.65)
    assert combine(ncc, np.ones(3), np.zeros(3, bool)).shape == (1, 1, 1)
