"""The synthetic generator against values known by construction (mut26's audit): each corruption step alone on
hand-made queries, the context levels, the search window at its edges, drive poses and histories on a hand-made
town (a straight road with a junction, a curved dead end), odometry without noise, the town's drawing helpers."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.raster import CLASSES, BEVRaster, MapRaster
from bevclassic.synth import town as tmod
from bevclassic.synth.corrupt import CLEAN, LEVELS, corrupt, for_context
from bevclassic.synth.poses import (OdometryNoise, _locate, odometry_rel_poses, sample_drive_pose,
                                    trajectory_back)
from bevclassic.synth.search_window import perturbed_window, sample_rng
from bevclassic.synth.town import Road, Town

QF = EgoFrame((100, 100), 0.5)  # +-25 m
EGO = QF.pixel_centers_ego()
DIST = np.hypot(EGO[..., 0], EGO[..., 1])
BEAR = np.arctan2(EGO[..., 1], EGO[..., 0])


def _query(frame=QF, fill=None):
    layers = np.zeros((len(CLASSES),) + frame.shape, np.float32)
    for name, m in (fill or {}).items():
        layers[CLASSES.index(name)] = m
    return BEVRaster(layers, CLASSES, frame, np.ones(frame.shape, bool))


def _level(**kw):
    return replace(CLEAN, name="t", **kw)


def _rng(seed=0):
    return np.random.default_rng(seed)


def _layer(out, name):
    return out.layers[CLASSES.index(name)] > 0.5


# ---------------------------------------------------------------- levels


def test_context_levels_by_hand():
    n = LEVELS["noisy"]
    night = for_context("noisy", night=True)
    assert night.marking_range_m == pytest.approx(0.75 * n.marking_range_m)
    assert night.marking_drop == pytest.approx(n.marking_drop + 0.10) and night.name == "noisy+night"
    rain = for_context("noisy", rain=True)
    assert rain.spurious_blobs == pytest.approx(1.5 * n.spurious_blobs)
    assert rain.jitter_px == pytest.approx(1.2 * n.jitter_px) and rain.range_m == pytest.approx(0.9 * n.range_m)
    both = for_context("hard", night=True, rain=True)
    assert both.name == "hard+night+rain" and both.range_m == pytest.approx(0.9 * LEVELS["hard"].range_m)
    assert for_context("clean", night=True, rain=True) is LEVELS["clean"]


def test_clean_binarises_at_one_half_and_blanks_the_unknown():
    layers = np.zeros((len(CLASSES),) + QF.shape, np.float32)
    layers[0, :, :50] = 0.5
    layers[0, :, 50:] = 0.49
    valid = np.ones(QF.shape, bool)
    valid[:10] = False
    out = corrupt(BEVRaster(layers, CLASSES, QF, valid), "clean", _rng())
    assert out.layers[0, 10:, :50].min() == 1.0 and out.layers[0, :, 50:].max() == 0.0
    assert out.layers[:, :10].max() == 0.0


# ---------------------------------------------------------------- one step at a time


def test_ego_footprint_and_unknown_pixels_blank():
    full = np.ones(QF.shape)
    out = corrupt(_query(fill={"drivable_area": full}), _level(ego_footprint=True), _rng())
    foot = (np.abs(EGO[..., 0]) < 2.4) & (np.abs(EGO[..., 1]) < 1.0)
    np.testing.assert_array_equal(out.valid, ~foot)
    assert out.layers[:, foot].max() == 0.0 and out.layers[0, ~foot].min() == 1.0


def test_range_disc_wobbles_with_the_bearing():
    out = corrupt(_query(), _level(range_m=20.0, range_wobble=0.1), _rng(1))
    assert np.all(DIST[out.valid] <= 22.0 + 1e-9) and out.valid[DIST <= 18.0].all()
    assert out.valid[DIST > 20.2].any() and not out.valid[DIST < 19.8].all()
    flat = corrupt(_query(), _level(range_m=20.0), _rng(1))
    np.testing.assert_array_equal(flat.valid, DIST <= 20.0)


def _circular_span(a):
    a = np.sort(np.mod(a, 2 * math.pi))
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * math.pi]))
    return 2 * math.pi - gaps.max()


def test_occlusion_sector_width_and_start():
    lv = _level(occlusion_sectors=(1, 1), occlusion_sector_deg=(90.0, 90.0), occlusion_start_m=(10.0, 10.0))
    for seed in range(12):
        out = corrupt(_query(), lv, _rng(seed))
        hidden = ~out.valid
        assert hidden.sum() > 300 and np.all(DIST[hidden] > 10.0)
        assert math.degrees(_circular_span(BEAR[hidden])) == pytest.approx(90.0, abs=3.0), seed


def test_markings_cleared_beyond_their_range_and_all_dropped():
    full = np.ones(QF.shape)
    out = corrupt(_query(fill={"divider": full}), _level(marking_range_m=10.0), _rng())
    np.testing.assert_array_equal(_layer(out, "divider"), DIST <= 10.0)
    out = corrupt(_query(fill={"divider": full, "ped_crossing": full}),
                  _level(marking_drop=1.0, marking_piece_m=8.0), _rng())
    assert not _layer(out, "divider").any() and not _layer(out, "ped_crossing").any()


def test_far_field_smear_is_lateral_beyond_15_m():
    line = np.zeros(QF.shape)
    line[:, 50] = 1  # one pixel wide, along the ego x axis
    out = corrupt(_query(fill={"drivable_area": line}), _level(smear_px=4), _rng())
    road = _layer(out, "drivable_area")
    row = lambda x: int(QF.rowcol(np.array([[x, 0.0]]))[0][0])
    assert road[row(20.0)].sum() == 9 and road[row(-20.0)].sum() == 9
    assert road[row(10.0)].sum() == 1 and road[row(14.0)].sum() == 1


def _square(frame, n):
    m = np.zeros(frame.shape)
    c = frame.shape[0] // 2
    m[c - n // 2:c - n // 2 + n, c - n // 2:c - n // 2 + n] = 1
    return m


def test_small_areas_dropped_by_their_size_at_the_query_resolution():
    # 150 px at 0.5 m/px is 37.5 m2: 600 px at 0.25 m/px
    fine = EgoFrame((100, 100), 0.25)
    lv = _level(small_area_px=150, small_area_drop=1.0)
    assert not _layer(corrupt(_query(fine, {"walkway": _square(fine, 20)}), lv, _rng()), "walkway").any()
    assert _layer(corrupt(_query(fine, {"walkway": _square(fine, 25)}), lv, _rng()), "walkway").sum() == 625
    exact = np.zeros(QF.shape)
    exact[10:20, 10:25] = 1  # exactly 150 px: not smaller than the threshold
    assert _layer(corrupt(_query(fill={"walkway": exact}), lv, _rng()), "walkway").sum() == 150


def test_morphology_radius_scaled_to_the_resolution():
    fine = EgoFrame((100, 100), 0.25)
    widths = set()
    for seed in range(25):
        out = corrupt(_query(fine, {"carpark_area": _square(fine, 20)}), _level(morph_px=1), _rng(seed))
        widths.add(int(_layer(out, "carpark_area").any(0).sum()))
    assert widths == {16, 18, 20, 22, 24}  # radius -2..2 px at 0.25 m/px


def test_jitter_loses_the_canvas_edge():
    out = corrupt(_query(), _level(jitter_px=2.0), _rng(2))
    assert not out.valid.all()
    inner = np.zeros(QF.shape, bool)
    inner[12:-12, 12:-12] = True
    assert out.valid[inner].all()


def test_erase_blobs_erase_every_class():
    full = {c: np.ones(QF.shape) for c in ("drivable_area", "walkway", "carpark_area")}
    out = corrupt(_query(fill=full), _level(erase_blobs=6.0), _rng(4))
    gone = out.layers[0] == 0
    assert gone.sum() > 20 and out.layers[:3, gone].max() == 0.0


def test_spurious_content_lands_inside_the_range():
    # blobs of 1 m radius within range_m 10: all of them are seen (drawn over 25 m, most would fall outside)
    out = corrupt(_query(), _level(spurious_blobs=20.0, spurious_radius_m=(1.0, 1.0), range_m=10.0), _rng(5))
    assert out.layers[:3].max(0).sum() > 150
    out = corrupt(_query(), _level(false_dashes=20.0, marking_range_m=10.0), _rng(6))
    assert _layer(out, "divider").sum() > 100


# ---------------------------------------------------------------- search window


class _Fixed:
    """A generator stand-in whose uniform draws are at a chosen share of their interval."""

    def __init__(self, share):
        self.share = share

    def uniform(self, lo, hi):
        return lo + self.share * (hi - lo)


def test_window_centre_and_edges():
    b = (0.0, 0.0, 1000.0, 1000.0)
    assert perturbed_window((500.0, 500.0), _Fixed(0.5), map_bounds=b) == (250.0, 250.0, 750.0, 750.0)
    assert perturbed_window((500.0, 500.0), _Fixed(0.0), map_bounds=b) == (50.0, 50.0, 550.0, 550.0)
    # near the high edge: shifted inside, never shrunk
    assert perturbed_window((990.0, 990.0), _Fixed(1.0), map_bounds=b) == (500.0, 500.0, 1000.0, 1000.0)
    # a centre 4.98 m off a 10 m window: the low edge snaps to 0.5 m, past the truth at 0.3, and steps back
    w = perturbed_window((0.3, 0.3), _Fixed(0.998), map_bounds=(0, 0, 100, 100), window_m=10.0, max_offset_m=4.99)
    assert w == (0.0, 0.0, 10.0, 10.0)
    with pytest.raises(ValueError, match="max_offset_m"):
        perturbed_window((50, 50), _rng(), map_bounds=(0, 0, 100, 100), window_m=10.0, max_offset_m=5.0)
    with pytest.raises(ValueError, match="outside"):
        perturbed_window((50, 150), _rng(), map_bounds=(0, 0, 100, 100), window_m=10.0, max_offset_m=4.0)


def test_sample_rng_streams_differ():
    assert sample_rng(1, 2, stream=0).random() != sample_rng(1, 2, stream=1).random()


# ---------------------------------------------------------------- a hand-made town


def _road(points, start, end, width=7.0, lanes=2):
    p = np.asarray(points, float)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    return Road(p, s, width, lanes, 2.0, "local", start, end)


def _town(roads, nodes, bounds=(0.0, 0.0, 200.0, 100.0), roundabouts=None):
    frame = MapFrame(bounds, 1.0)
    layers = np.zeros((len(CLASSES),) + frame.shape, bool)
    h, w = frame.shape
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    cx, cy = bounds[0] + xx + 0.5, bounds[3] - yy - 0.5  # north-up pixel centres
    pts = np.stack([cx.ravel(), cy.ravel()], -1)
    from scipy.spatial import cKDTree

    for r in roads:
        d, _ = cKDTree(r.points).query(pts)
        layers[CLASSES.index("drivable_area")] |= (d <= r.width / 2 + 0.5).reshape(h, w)
    z = np.zeros(frame.shape, np.float32)
    return Town(MapRaster(layers, CLASSES, frame), z, z.copy(), np.zeros(frame.shape, bool), frame, tuple(roads),
                np.asarray(nodes, float), roundabouts or {})


def _junction_town(**kw):
    west = _road([(x, 50.0) for x in range(0, 101)], 0, 1)
    east = _road([(x, 50.0) for x in range(100, 201)], 1, 2)
    north = _road([(100.0, y) for y in range(50, 101)], 1, 3)
    return _town([west, east, north], [(0, 50), (100, 50), (200, 50), (100, 100)], **kw)


def test_drive_poses_keep_right_and_head_along_the_road():
    town = _junction_town()
    seen = set()
    for seed in range(40):
        p = sample_drive_pose(town, _rng(seed), heading_noise_deg=0.0, lateral_noise_m=0.0)
        if abs(p.y - 50.0) < 1e-6 or abs(p.x - 100.0) < 1e-6:
            continue
        if p.x != pytest.approx(100.0, abs=2) and abs(math.sin(p.yaw)) < 1e-9:  # on the east-west road
            east = math.cos(p.yaw) > 0
            assert p.y == pytest.approx(48.25 if east else 51.75), (seed, p)
            seen.add(east)
    assert seen == {True, False}


def test_drive_poses_use_every_lane_and_respect_margins_and_rings():
    wide = _road([(x, 50.0) for x in range(0, 201)], 0, 1, width=14.0, lanes=4)
    town = _town([wide], [(0, 50), (200, 50)])
    offs = {round(abs(sample_drive_pose(town, _rng(s), heading_noise_deg=0, lateral_noise_m=0).y - 50), 2)
            for s in range(30)}
    assert offs == {1.75, 5.25}
    low = _road([(x, 10.0) for x in range(0, 201)], 0, 1)
    town = _town([low], [(0, 10), (200, 10)])
    for s in range(20):
        p = sample_drive_pose(town, _rng(s), lateral_noise_m=0.0, margin_m=9.0)
        assert p.y >= 9.0 and math.cos(p.yaw) < 0  # only the westbound lane (y 11.75) is 9 m inside
    town = _junction_town(roundabouts={1: (10.0, 5.0)})
    for s in range(60):
        p = sample_drive_pose(town, _rng(s))
        assert math.hypot(p.x - 100.0, p.y - 50.0) >= 7.0


def test_locate_prefers_an_aligned_road_and_signs_the_offset():
    town = _junction_town()
    assert _locate(town, Pose2D(103.0, 51.0, math.pi / 2))[0] == 2  # the northbound road, 3 m off
    rid, s, sign, lateral = _locate(town, Pose2D(150.0, 48.25, 0.0))
    assert (rid, sign) == (1, 1) and s == pytest.approx(50.0) and lateral == pytest.approx(-1.75)
    rid, s, sign, lateral = _locate(town, Pose2D(150.0, 51.75, math.pi))
    assert sign == -1 and lateral == pytest.approx(-1.75)


def test_history_goes_straight_back_oldest_first():
    town = _junction_town()
    straight = 0
    for seed in range(20):
        hist = trajectory_back(town, Pose2D(150.0, 48.25, 0.0), 8, 10.0, _rng(seed), heading_noise_deg=0.0)
        assert len(hist) == 8
        assert hist[-1].x == pytest.approx(140.0, abs=0.3) and hist[-1].y == pytest.approx(48.25, abs=0.3)
        assert all(abs(math.sin(h.yaw)) < 1e-6 and math.cos(h.yaw) > 0 for h in hist[-4:])  # east, 10-40 m back
        straight += hist[0].x < 100.0 and abs(hist[0].y - 50) < 3
    assert straight >= 15  # weights exp(3 cos): straight on 19 times in 20


def test_history_turns_round_at_a_curved_dead_end():
    arc = [(100 + 30 * math.cos(a), 50 + 30 * math.sin(a)) for a in np.linspace(math.pi, 0, 95)]
    town = _town([_road(arc, 0, 1)], [arc[0], arc[-1]])
    # 10 m along the arc from its start, driving away from it; 40 m of history reach the dead end and come back
    a = math.pi - 10.0 / 30.0
    t = np.array([math.sin(a), -math.cos(a)])  # the direction of travel (decreasing angle)
    pos = np.array([100 + 30 * math.cos(a), 50 + 30 * math.sin(a)]) + 1.75 * np.array([t[1], -t[0]])
    hist = trajectory_back(town, Pose2D(pos[0], pos[1], math.atan2(t[1], t[0])), 8, 5.0, _rng(), heading_noise_deg=0)
    for h in hist:
        assert abs(math.hypot(h.x - 100.0, h.y - 50.0) - 30.0) < 2.5, h


# ---------------------------------------------------------------- odometry


def test_odometry_without_noise_is_the_exact_relative_pose():
    cur = Pose2D(10.0, 5.0, 0.7)
    earlier = [Pose2D(0.0, 0.0, 0.1), Pose2D(3.0, 1.0, 0.3), Pose2D(7.0, 3.0, 0.5)]
    rel = odometry_rel_poses(cur, earlier, _rng(), OdometryNoise(0.0, 0.0))
    for e, r in zip(earlier, rel):
        want = cur.inverse() @ e
        assert (r.x, r.y) == pytest.approx((want.x, want.y), abs=1e-9) and r.yaw == pytest.approx(want.yaw)


def test_odometry_bound_by_hand():
    pos, yaw = OdometryNoise().bound(4, 5.0)
    assert yaw == pytest.approx(4 * math.radians(0.2) * 2)
    assert pos == pytest.approx(4 * 0.015 * 5 * math.sqrt(8) + yaw * 20)
    with pytest.raises(ValueError):
        trajectory_back(_junction_town(), Pose2D(150.0, 48.25, 0.0), 2, 0.0)


# ---------------------------------------------------------------- drawing helpers


def test_road_point_at_and_lane_offsets():
    bent = _road([(0, 0), (1, 0), (1, 1)], 0, 1)
    c, t = bent.point_at(0.5)
    assert tuple(c) == pytest.approx((0.5, 0.0)) and tuple(t) == pytest.approx((1.0, 0.0))
    assert tuple(bent.point_at(-1.0)[0]) == pytest.approx((0.0, 0.0))
    assert tuple(bent.point_at(5.0)[0]) == pytest.approx((1.0, 1.0))
    wide = _road([(0, 0), (10, 0)], 0, 1, width=14.0, lanes=4)
    assert [wide.lane_offset(k) for k in (0, 1, 5)] == pytest.approx([-1.75, -5.25, -5.25])
    assert _road([(0, 0), (10, 0)], 0, 1, lanes=1).lane_offset(0) == 0.0
    town = _junction_town()
    assert town.node_roads(1) == [0, 1, 2] and town.node_roads(0) == [0]


def test_polyline_helpers_by_hand():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    pts, s = tmod._resample(line, 1.0)
    assert len(pts) == 11 and s[1] == pytest.approx(1.0)
    np.testing.assert_allclose(tmod._offset(pts, 1.0)[:, 1], 1.0)
    sub = tmod._sub(pts, s, 2.0, 5.0)
    np.testing.assert_allclose(sub[:, 0], [2, 3, 4, 5])
    dashes = tmod._dashes(pts[:10], s[:10], 0.0, 9.3, 3.0, 6.0)
    assert len(dashes) == 1  # the 0.3 m stub after the first gap is no dash
    long_pts, long_s = tmod._resample(np.array([[0.0, 0.0], [30.0, 0.0]]), 1.0)
    starts = [d[0, 0] for d in tmod._dashes(long_pts, long_s, 0.0, 30.0, 3.0, 6.0)]
    assert starts == pytest.approx([0.0, 9.0, 18.0, 27.0])
    np.testing.assert_allclose(tmod._rect((0, 0), (1, 0), 10.0, 4.0),
                               [[-5, -2], [5, -2], [5, 2], [-5, 2]])


def test_zebra_stop_bar_and_dividers_by_hand():
    pts, s = tmod._resample(np.array([[0.0, 0.0], [40.0, 0.0]]), 1.0)
    road = Road(pts, s, 7.0, 2, 2.0, "local", 0, 1)
    stripes = tmod._zebra(road, 10.0, 14.0)
    assert [round(z[0, 1], 2) for z in stripes] == [-2.95, -1.85, -0.75, 0.35, 1.45, 2.55]
    assert stripes[0][0, 0] == pytest.approx(10.0) and stripes[0][1, 0] == pytest.approx(14.0)
    bar = tmod._stop_bar(road, 20.0, 1)  # traffic moving +x keeps right: the bar spans y -0.2 .. -3.2
    np.testing.assert_allclose(bar, [[20.0, -0.2], [20.0, -3.2]])
    one = Road(pts, s, 4.0, 1, 2.0, "lane", 0, 1)
    # one lane: the whole width
    np.testing.assert_allclose(tmod._stop_bar(one, 20.0, -1), [[20.0, -1.8], [20.0, 1.8]], atol=1e-12)
    assert len(tmod._dividers(road, "solid", 5.0, 35.0, _rng())) == 1
    double = tmod._dividers(road, "double", 5.0, 35.0, _rng())
    assert sorted(round(d[0, 1], 2) for d in double) == [-0.25, 0.25]
    dashed = tmod._dividers(road, "dashed", 5.0, 35.0, _rng())
    lengths = [d[-1, 0] - d[0, 0] for d in dashed]
    assert max(lengths) == pytest.approx(3.0) and len(dashed) >= 3
    four = Road(pts, s, 14.0, 4, 2.0, "arterial", 0, 1)
    lines = tmod._dividers(four, "solid", 5.0, 35.0, _rng())
    assert sorted({round(d[0, 1], 2) for d in lines}) == [-3.5, 0.0, 3.5]


# ---------------------------------------------------------------- the dataset writer


def test_dataset_history_is_rendered_at_the_odometry_pose(tmp_path):
    from bevclassic.dataset import Dataset
    from bevclassic.raster import render_query
    from bevclassic.synth import make_town, write_dataset

    town = make_town(5, size_m=450.0, resolution=1.0)  # the window must exceed twice the 200 m prior
    s = write_dataset(tmp_path / "d", seed=3, samples=6, level="clean", frames=3, town=town, window_m=450.0,
                      query_m=40.0, resolution=1.0, step_m=4.0)
    assert s.frames == 3 and s.night <= 4
    ds = Dataset(tmp_path / "d")
    m = ds.load_map(ds.samples[0].map)
    for smp in ds:
        cur = ds.load_query(smp)
        hist = list(ds.load_history(smp))
        # oldest first, 8 m then 4 m behind along the road (a chord of a bend is shorter; drift 1.5 % a step)
        d = [math.hypot(rel.x, rel.y) for _, rel in hist]
        assert 6.0 < d[0] < 8.3 and 3.0 < d[1] < 4.2, d
        for hq, rel in hist:
            at = render_query(m, smp.pose @ rel, hq.frame)
            v = hq.valid & at.valid
            differ = np.mean((hq.layers > 0.5)[:, v] != (at.layers > 0.5)[:, v])
            moved = np.mean((hq.layers > 0.5)[:, v] != (cur.layers > 0.5)[:, v])
            assert differ < 0.02 and differ < moved, (smp.id, differ, moved)


def test_a_sweep_with_rings_is_stored_as_nuscenes_bin(tmp_path):
    from types import SimpleNamespace

    from bevclassic.synth.dataset import _write_sweep

    xyz = np.arange(12, dtype=float).reshape(4, 3)
    with_ring = SimpleNamespace(xyz=xyz, intensity=np.ones(4), ring=np.array([0, 1, 2, 3]))
    rec = _write_sweep(tmp_path, "s/a.bin", with_ring)
    assert rec["lidar_format"] == "nuscenes_bin"
    stored = np.fromfile(tmp_path / "s/a.bin", "<f4").reshape(4, 5)
    np.testing.assert_array_equal(stored[:, 4], [0, 1, 2, 3])
    np.testing.assert_array_equal(stored[:, :3], xyz)
    rec = _write_sweep(tmp_path, "s/b.bin", SimpleNamespace(xyz=xyz, intensity=None, ring=None))
    assert rec["lidar_format"] == "kitti_bin" and np.fromfile(tmp_path / "s/b.bin", "<f4").size == 16
