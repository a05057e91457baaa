"""The road sampler of the builders against roads drawn by hand (mut26's audit): the road axis by its principal
direction and by the longest chord, poses on lanes and on bare drivable areas, the path behind a pose, the map's
extent checks. Written against behaviour (tidy26 reorganises builders/* this session without changing it)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString

from bevclassic.builders.common import (MapStore, RoadSampler, check_drivable_area, check_inside, poses_back_along,
                                        road_heading, sample_road_pose)
from bevclassic.builders.from_map import MAX_FRAMES, build_from_map, check_cell_m
from bevclassic.dataset import DatasetWriter
from bevclassic.errors import InputError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.raster import CLASSES
from bevclassic.vector.model import VectorMap, make_area


def _band(frame, xy, deg, half_width, length=None):
    """Drivable pixels within ``half_width`` of the line through ``xy`` at ``deg`` (and ``length`` along it)."""
    h, w = frame.shape
    x0, _, _, y1 = frame.bounds
    r = frame.resolution
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    px, py = x0 + (xx + 0.5) * r - xy[0], y1 - (yy + 0.5) * r - xy[1]
    t = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
    along, across = px * t[0] + py * t[1], -px * t[1] + py * t[0]
    m = np.abs(across) <= half_width
    if length is not None:
        m &= (along >= 0) & (along <= length)
    return m


FRAME = MapFrame((0.0, 0.0, 200.0, 200.0), 0.5)
C = (100.0, 100.0)


def _deg(a):
    return math.degrees(a) % 180.0


def test_principal_axis_of_a_narrow_road():
    for deg in (30.0, 120.0):
        assert _deg(road_heading(_band(FRAME, C, deg, 4.0), FRAME, C)) == pytest.approx(deg, abs=1.0)


def test_longest_chord_takes_the_middle_of_the_best_angles():
    # a 20 m wide road: the rays within asin(10 / 60) = 9.6 deg of its axis reach 60 m both ways
    wide = _band(FRAME, C, 32.5, 10.0)
    assert _deg(road_heading(wide, FRAME, C, radius_m=5.0)) == pytest.approx(32.5)  # 25..40: between 30 and 35
    wrap = _band(FRAME, C, 177.5, 10.0)
    assert _deg(road_heading(wrap, FRAME, C, radius_m=5.0)) == pytest.approx(177.5)  # 170, 175, 0, 5
    odd = _band(FRAME, C, 30.0, 10.0)
    assert _deg(road_heading(odd, FRAME, C, radius_m=5.0)) == pytest.approx(30.0)


def test_chord_counts_both_ways_from_the_point():
    # a 40 m square plaza around the point and a 6 m road leaving it towards 200 deg: the chord at 20 deg
    # runs 60 m back along the road plus ~21 m forward, longer than any diagonal of the plaza
    plaza = np.zeros(FRAME.shape, bool)
    yy, xx = np.meshgrid(np.arange(FRAME.shape[0]), np.arange(FRAME.shape[1]), indexing="ij")
    px, py = (xx + 0.5) * 0.5 - C[0], 200.0 - (yy + 0.5) * 0.5 - C[1]
    plaza |= (np.abs(px) <= 20) & (np.abs(py) <= 20)
    plaza |= _band(FRAME, C, 200.0, 3.0, length=80.0)
    assert _deg(road_heading(plaza, FRAME, C)) == pytest.approx(20.0, abs=2.6)


def _rect(x0, y0, x1, y1):
    yy, xx = np.meshgrid(np.arange(FRAME.shape[0]), np.arange(FRAME.shape[1]), indexing="ij")
    px, py = (xx + 0.5) * 0.5, 200.0 - (yy + 0.5) * 0.5
    return (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)


def test_a_short_wide_crossing_road_does_not_turn_the_axis():
    # within 30 m: a 20 m wide road north-south over +-25 m outweighs a 4 m road east-west (eigenvalue ratio ~2,
    # not a clear road), while the longest chord runs east-west (60 m each way against 25)
    m = _rect(C[0] - 10, C[1] - 25, C[0] + 10, C[1] + 25) | _rect(0, C[1] - 2, 200, C[1] + 2)
    assert _deg(road_heading(m, FRAME, C)) == pytest.approx(0.0, abs=0.1)


def test_principal_axis_reads_the_disc_only():
    # a lot 39 m off diagonally lies inside the 30 m patch's square but outside its disc
    m = _rect(0, C[1] - 2, 200, C[1] + 2) | _rect(C[0] + 25, C[1] + 25, C[0] + 30, C[1] + 30)
    assert _deg(road_heading(m, FRAME, C)) == pytest.approx(0.0, abs=0.1)


# ---------------------------------------------------------------- samplers


def _strip(y0=95.0, y1=105.0, x0=0.0, x1=200.0, lanes=()):
    return VectorMap((make_area([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], id="r", cls="drivable_area"),),
                     source="m.json", lanes=tuple(lanes))


def test_drivable_area_of_less_than_a_pixel():
    tiny = VectorMap((make_area([(0, 0), (0.6, 0), (0.6, 0.6), (0, 0.6)], id="t", cls="drivable_area"),))
    check_drivable_area(tiny, 0.5)  # 0.36 m2: more than one 0.25 m2 pixel
    with pytest.raises(InputError, match="less than one"):
        check_drivable_area(tiny, 1.0)


def test_on_road_inside_the_bounds_only():
    s = RoadSampler(_strip(), bounds=(0.0, 0.0, 200.0, 100.0))
    assert s.on_road((50.0, 99.0)) and not s.on_road((50.0, 101.0)) and not s.on_road((50.0, 110.0))


def test_poses_on_a_bare_road_go_both_ways_along_it():
    s = RoadSampler(_strip())
    poses = [sample_road_pose(s, np.random.default_rng(k), heading_noise_deg=0.0) for k in range(12)]
    assert all(abs(math.sin(p.yaw)) < 0.01 for p in poses)  # the axis of the strip, within 0.5 deg near its ends
    inner = [p.yaw for p in poses if 30.0 < p.x < 170.0]  # where the axis is exactly 0 (mod pi)
    assert len(inner) >= 6 and {math.cos(y) > 0 for y in inner} == {True, False}


def test_poses_on_a_lane_follow_its_direction_with_lateral_noise():
    lane = LineString([(190.0, 100.0), (10.0, 100.0)])  # driven westwards
    s = RoadSampler(_strip(lanes=[lane]))
    poses = [sample_road_pose(s, np.random.default_rng(k), heading_noise_deg=0.0, lateral_noise_m=1.0)
             for k in range(12)]
    assert all(math.cos(p.yaw) == pytest.approx(-1.0) for p in poses)
    assert max(abs(p.y - 100.0) for p in poses) > 0.3 and all(10.0 <= p.x <= 190.0 for p in poses)


def test_path_behind_a_pose_oldest_first():
    s = RoadSampler(_strip())
    for yaw, dx in ((0.0, -5.0), (math.pi, 5.0)):
        back = poses_back_along(Pose2D(100.0, 100.0, yaw), 3, 5.0, s)
        assert [round(p.x, 6) for p in back] == pytest.approx([100 + 3 * dx, 100 + 2 * dx, 100 + dx])
        assert all(math.cos(p.yaw - yaw) == pytest.approx(1.0) for p in back)


def test_check_inside_each_side():
    b = (0.0, 0.0, 100.0, 50.0)
    check_inside(Pose2D(100.0, 50.0, 0.0), b, "pose", file="f", key="k", hint="h")
    for x, y, off in ((50.0, 53.0, "3 m"), (104.0, 10.0, "4 m"), (-3.0, -4.0, "5 m")):
        with pytest.raises(InputError, match=off):
            check_inside(Pose2D(x, y, 0.0), b, "pose", file="f", key="k", hint="h")


def test_shared_query_is_unknown_past_the_map_extent(tmp_path):
    vmap = _strip(y0=0.0, y1=60.0, x0=0.0, x1=120.0)
    with DatasetWriter(tmp_path / "ds", classes=CLASSES, grid_cells=10) as w:
        store = MapStore(w, vmap, name="m", resolution=0.5, window_m=100.0, mode="auto")
        assert store.mode == "shared"
        frame = EgoFrame.square(20.0, 0.5)
        q = store.query(Pose2D(115.0, 30.0, 0.0), frame)  # 5 m from the east edge, facing it
        ego = frame.pixel_centers_ego()
        np.testing.assert_array_equal(q.valid, ego[..., 0] + 115.0 <= 120.0)
        q = store.query(Pose2D(60.0, 55.0, math.pi / 2), frame)  # 5 m from the north edge, facing it
        np.testing.assert_array_equal(q.valid, ego[..., 0] + 55.0 <= 60.0)


def test_from_map_argument_checks():
    check_cell_m(50.0, 0.5)
    with pytest.raises(InputError, match="whole number"):
        check_cell_m(50.25, 0.5)
    with pytest.raises(InputError, match="per-sample"):
        check_cell_m(50.0, 0.5, "per-sample")
    with pytest.raises(ValueError, match="frames"):
        build_from_map(_strip(), "/nonexistent/never", samples=1, frames=MAX_FRAMES + 1)


def test_from_map_history_is_rendered_at_the_earlier_pose(tmp_path):
    from bevclassic.dataset import Dataset
    from bevclassic.vector.rasterize import render_vector_query

    feats = [make_area([(0, 95), (80, 95), (80, 105), (0, 105)], id="r", cls="drivable_area")]
    for k, (x0, x1) in enumerate(((5, 10), (20, 22), (31, 39), (47, 48), (60, 71))):  # irregular kerbside lots
        feats.append(make_area([(x0, 105), (x1, 105), (x1, 109), (x0, 109)], id=f"w{k}", cls="walkway"))
    vmap = VectorMap(tuple(feats), source="m.json")
    build_from_map(vmap, tmp_path / "d", samples=4, frames=3, step_m=5.0, window_m=60.0, max_offset_m=10.0,
                   query_m=20.0, resolution=0.5, seed=2)
    ds = Dataset(tmp_path / "d")
    for s in ds:
        cur = ds.load_query(s)
        for hq, rel in ds.load_history(s):
            at = render_vector_query(vmap, s.pose @ rel, hq.frame)
            v = hq.valid & at.valid
            differ = np.mean((hq.layers > 0.5)[:, v] != (at.layers > 0.5)[:, v])
            moved = np.mean((hq.layers > 0.5)[:, v] != (cur.layers > 0.5)[:, v])
            assert differ < 0.01 and moved > 2 * differ, (s.id, differ, moved)
