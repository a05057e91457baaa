"""Synthetic towns, poses, corruption and dataset writing: against ground truth."""
import dataclasses
import hashlib
import math

import numpy as np
import pytest

from bevclassic.dataset import Dataset, validate_dataset
from bevclassic.geometry import EgoFrame, Pose2D, angle_diff
from bevclassic.synth.search_window import perturbed_window, sample_rng
from bevclassic.raster import CLASSES, render_query
from bevclassic.synth import (LEVELS, CorruptionLevel, OdometryNoise, corrupt, make_town, odometry_rel_poses,
                              sample_drive_pose, trajectory_back, write_dataset)


@pytest.fixture(scope="module")
def town():
    return make_town(11, size_m=600.0)


@pytest.fixture(scope="module")
def grid_town():
    return make_town(11, size_m=600.0, style="grid")


def _digest(t):
    h = hashlib.sha256()
    for a in (t.map.layers, t.ground_height, t.obstacle_height, t.paint):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _road_tangents_near(town, xy, radius):
    """Unit tangents of every road whose centreline passes within ``radius`` of ``xy``."""
    out = []
    for r in town.roads:
        d = np.hypot(*(r.points - xy).T)
        i = int(d.argmin())
        if d[i] < radius:
            out.append(r.point_at(r.s[i])[1])
    return out


# --- towns -------------------------------------------------------------------------------
def test_town_is_reproducible_and_seed_dependent(town):
    assert _digest(make_town(11, size_m=600.0)) == _digest(town)
    assert _digest(make_town(12, size_m=600.0)) != _digest(town)


@pytest.mark.parametrize("fixture", ["town", "grid_town"])
def test_every_class_present_with_plausible_coverage(fixture, request):
    t = request.getfixturevalue(fixture)
    H, W = t.frame.shape
    assert t.map.classes == CLASSES and t.map.layers.shape == (6, H, W)
    cover = {c: t.map.layer(c).mean() for c in CLASSES}
    for c in CLASSES:
        assert cover[c] > 0, c
    assert 0.08 < cover["drivable_area"] < 0.5
    assert 0.03 < cover["walkway"] < 0.3
    # markings lie on the road; walkway never does
    for c in ("ped_crossing", "stop_line", "divider", "carpark_area"):
        assert not np.any(t.map.layer(c) & ~t.map.layer("drivable_area")), c
    assert not np.any(t.map.layer("walkway") & t.map.layer("drivable_area"))
    # sensor layers: sidewalks raised ~0.15 m above the adjacent road, obstacles present
    assert t.ground_height.shape == t.obstacle_height.shape == t.paint.shape == (H, W)
    from scipy.ndimage import binary_dilation
    road = t.map.layer("drivable_area")
    kerb = t.map.layer("walkway") & binary_dilation(road, iterations=2)
    edge = road & binary_dilation(t.map.layer("walkway"), iterations=2)
    step = np.median(t.ground_height[kerb]) - np.median(t.ground_height[edge])
    assert 0.08 < step < 0.25
    assert (t.obstacle_height > 4).mean() > 0.02            # buildings
    assert t.obstacle_height.max() <= 20.0
    assert np.all(t.paint[t.map.layer("divider")])


def test_organic_town_is_not_a_grid(town, grid_town):
    def heading_spread(t):
        ang = []
        for r in t.roads:
            d = r.points[-1] - r.points[0]
            ang.append(math.atan2(d[1], d[0]) % (math.pi / 2))
        return np.std(ang)

    assert heading_spread(grid_town) < 0.01
    assert heading_spread(town) > 0.3
    widths = {r.width for r in town.roads}
    assert min(widths) <= 4.5 and max(widths) >= 10.0
    # curved roads: centreline longer than the chord
    ratios = [r.length / np.hypot(*(r.points[-1] - r.points[0])) for r in town.roads if r.length > 50]
    assert max(ratios) > 1.015
    assert np.mean(np.array(ratios) > 1.003) > 0.1
    degrees = np.bincount([n for r in town.roads for n in (r.start, r.end)])
    assert {3, 4} <= set(degrees.tolist())


def test_make_town_rejects_bad_arguments():
    with pytest.raises(ValueError, match="style"):
        make_town(0, style="hex")
    with pytest.raises(ValueError, match="seed"):
        make_town(-1)


# --- poses -------------------------------------------------------------------------------
def test_drive_poses_on_road_heading_along_it(town):
    rng = np.random.default_rng(3)
    drivable = town.map.layer("drivable_area")
    for _ in range(40):
        p = sample_drive_pose(town, rng)
        r, c = town.frame.rowcol(p.xy)
        assert drivable[r, c]
        tangents = _road_tangents_near(town, p.xy, 8.0)
        assert tangents
        # along one of the roads there, either way, within lane-keeping noise
        err = min(abs(angle_diff(p.yaw, math.atan2(s * t[1], s * t[0]))) for t in tangents for s in (1, -1))
        assert err < math.radians(12)


def test_trajectory_back_follows_the_road(town):
    rng = np.random.default_rng(4)
    drivable = town.map.layer("drivable_area")
    for _ in range(15):
        p = sample_drive_pose(town, rng)
        back = trajectory_back(town, p, 6, 5.0, rng)
        assert len(back) == 6
        chain = back + [p]
        for a, b in zip(chain, chain[1:]):
            step = a.distance(b)
            assert 2.0 < step < 5.5            # 5 m along the road (shorter chord in turns)
            # the vehicle moved forward (b ahead of a), except where it turned round at a
            # dead end
            rel = a.inverse() @ b
            assert rel.x > 0 or abs(angle_diff(a.yaw, b.yaw)) > 2.5
        for q in back:
            r, c = town.frame.rowcol(q.xy)
            if 0 <= r < drivable.shape[0] and 0 <= c < drivable.shape[1]:
                assert drivable[r, c]


def test_odometry_drift_within_documented_bound(town):
    noise = OdometryNoise()
    worst = []
    for i in range(30):
        rng = sample_rng(5, i)
        p = sample_drive_pose(town, rng)
        back = trajectory_back(town, p, 7, 5.0, rng)
        rel = odometry_rel_poses(p, back, rng, noise)
        for k, (q, rp) in enumerate(zip(back, rel)):
            steps = len(back) - k
            pos_bound, yaw_bound = noise.bound(steps, 5.0)
            est = p @ rp
            assert est.distance(q) <= pos_bound
            assert abs(angle_diff(est.yaw, q.yaw)) <= yaw_bound
            worst.append(est.distance(q))
    # the drift is really there (not an identity)
    assert 0.01 < np.mean(worst) < 0.5


# --- protocol ----------------------------------------------------------------------------
def test_perturbed_window_protocol():
    rng = np.random.default_rng(0)
    bounds = (0.0, 0.0, 1000.0, 1000.0)
    offsets = []
    for _ in range(2000):
        truth = rng.uniform(0, 1000, 2)
        w = perturbed_window(truth, rng, map_bounds=bounds)
        assert w[2] - w[0] == pytest.approx(500.0) and w[3] - w[1] == pytest.approx(500.0)
        assert bounds[0] <= w[0] and w[2] <= bounds[2] and bounds[1] <= w[1] and w[3] <= bounds[3]
        assert w[0] <= truth[0] <= w[2] and w[1] <= truth[1] <= w[3]
        assert w[0] / 0.5 == pytest.approx(round(w[0] / 0.5)) and w[1] / 0.5 == pytest.approx(round(w[1] / 0.5))
        centre = np.array([(w[0] + w[2]) / 2, (w[1] + w[3]) / 2])
        off = truth - centre
        if 450 <= truth[0] <= 550 and 450 <= truth[1] <= 550:  # never shifted: pure paper rule
            offsets.append(off)
            assert np.all(np.abs(off) <= 200.0 + 0.5)
    offsets = np.array(offsets)
    assert len(offsets) >= 5
    # uniform over +-200 m: standard deviation 400 / sqrt(12) = 115 m
    big = []
    for _ in range(3000):
        w = perturbed_window([500.0, 500.0], rng, map_bounds=(-1000.0, -1000.0, 2000.0, 2000.0))
        big.append((500.0 - (w[0] + w[2]) / 2, 500.0 - (w[1] + w[3]) / 2))
    big = np.array(big)
    assert np.abs(big).max() <= 200.5
    assert np.std(big[:, 0]) == pytest.approx(400 / math.sqrt(12), rel=0.08)
    assert np.std(big[:, 1]) == pytest.approx(400 / math.sqrt(12), rel=0.08)


def test_perturbed_window_rejects_bad_input():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="does not fit"):
        perturbed_window([100, 100], rng, map_bounds=(0, 0, 400, 400))
    with pytest.raises(ValueError, match="outside the map"):
        perturbed_window([900, 100], rng, map_bounds=(0, 0, 600, 600))
    with pytest.raises(ValueError, match="max_offset_m"):
        perturbed_window([100, 100], rng, map_bounds=(0, 0, 600, 600), max_offset_m=300.0)


def test_sample_rng_is_per_sample():
    a = sample_rng(1, 5).random(4)
    assert np.array_equal(a, sample_rng(1, 5).random(4))
    assert not np.array_equal(a, sample_rng(1, 6).random(4))
    assert not np.array_equal(a, sample_rng(1, 5, stream=1).random(4))


# --- corruption --------------------------------------------------------------------------
def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_clean_is_exact_render(town):
    p = sample_drive_pose(town, np.random.default_rng(1))
    q = render_query(town.map, p)
    c = corrupt(q, "clean", np.random.default_rng(0))
    assert np.array_equal(c.layers >= 0.5, (q.layers >= 0.5) & q.valid[None])
    assert np.array_equal(c.valid, q.valid)
    # the cropped fast render is the full-map render, also at and beyond the map edge
    for pose in (p, Pose2D(3.0, 590.0, 0.7), Pose2D(-20.0, 300.0, 2.0), Pose2D(300.0, 300.0, -1.1)):
        full, fast = render_query(town.map, pose), town.render(pose)
        assert np.array_equal(full.layers, fast.layers) and np.array_equal(full.valid, fast.valid)


def test_noisy_and_hard_differ_by_a_controlled_amount(town):
    rng = np.random.default_rng(2)
    from scipy.ndimage import binary_dilation

    stats = {"noisy": [], "hard": []}
    recall = {}
    ego = EgoFrame.square(100.0, 0.5).pixel_centers_ego()
    dist = np.hypot(ego[..., 0], ego[..., 1])
    for _ in range(16):
        p = sample_drive_pose(town, rng)
        q = render_query(town.map, p)
        for name in stats:
            c = corrupt(q, name, rng)
            lv = LEVELS[name]
            # unknown stays unknown, and unknown pixels carry no class
            assert not np.any(c.valid & ~q.valid)
            assert not np.any(c.layers[:, ~c.valid])
            assert not np.any(c.valid & (dist > lv.range_m * (1 + lv.range_wobble) + 0.5))
            far = dist > lv.marking_range_m
            for m in ("ped_crossing", "stop_line", "divider"):
                assert not np.any(c.layer(m)[far])
            v = c.valid & q.valid
            # markings within range that survive (up to the jitter): recall against truth
            near_truth = (q.layer("divider") > 0.5) & (dist <= lv.marking_range_m) & v
            seen = binary_dilation(c.layer("divider") > 0.5, iterations=2)
            if near_truth.sum() > 30:
                recall.setdefault(name, []).append(seen[near_truth].mean())
            stats[name].append((_iou(c.layer("drivable_area")[v] > 0.5, q.layer("drivable_area")[v] > 0.5),
                                c.valid.mean()))
    noisy, hard = np.array(stats["noisy"]), np.array(stats["hard"])
    assert 0.75 < noisy[:, 0].mean() < 0.97
    assert 0.45 < hard[:, 0].mean() < noisy[:, 0].mean()
    assert 0.35 < noisy[:, 1].mean() < 0.75 and hard[:, 1].mean() < noisy[:, 1].mean()
    # roughly a quarter of the markings within range lost in noisy, about half in hard
    assert len(recall["noisy"]) >= 4 and len(recall["hard"]) >= 4
    assert 0.55 < np.mean(recall["noisy"]) < 0.9
    assert 0.15 < np.mean(recall["hard"]) < np.mean(recall["noisy"])


def test_corrupt_is_seeded_and_levels_are_customizable(town):
    p = sample_drive_pose(town, np.random.default_rng(9))
    q = render_query(town.map, p)
    a = corrupt(q, "noisy", np.random.default_rng(5))
    b = corrupt(q, "noisy", np.random.default_rng(5))
    assert np.array_equal(a.layers, b.layers) and np.array_equal(a.valid, b.valid)
    wide = dataclasses.replace(LEVELS["noisy"], name="wide", range_m=30.0, occlusion_sectors=(0, 0),
                               occlusion_blobs=0.0)
    c = corrupt(q, wide, np.random.default_rng(5))
    assert c.valid.mean() < a.valid.mean()
    with pytest.raises(ValueError, match="marking_drop"):
        CorruptionLevel("bad", marking_drop=1.5)
    with pytest.raises(ValueError, match="unknown corruption level"):
        corrupt(q, "medium", np.random.default_rng(0))


# --- datasets ----------------------------------------------------------------------------
def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_write_dataset_valid_and_reproducible(tmp_path, town):
    a = write_dataset(tmp_path / "a", seed=11, samples=6, level="noisy", frames=3, town_size_m=600.0, town=town)
    write_dataset(tmp_path / "b", seed=11, samples=6, level="noisy", frames=3, town_size_m=600.0)
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    ds, errors, summary = validate_dataset(tmp_path / "a")
    assert errors == []
    assert summary["samples"] == 6
    assert summary["optional_fields"]["history"] == 6 and summary["optional_fields"]["query_valid"] == 6
    for s in ds:
        assert len(s.history) == 2
        grid = ds.grid(s)
        assert grid.contains(s.pose.xy)
        q = ds.load_query(s)
        assert q.shape == (200, 200) and 0.2 < q.valid.mean() < 0.9
        assert set(s.context) == {"night", "rain"}
    assert a.samples == 6


def test_clean_dataset_queries_are_renders_and_history_lines_up(tmp_path, town):
    write_dataset(tmp_path / "c", seed=11, samples=5, level="clean", frames=3, town=town, town_size_m=600.0)
    ds = Dataset(tmp_path / "c")
    m = ds.load_map(ds.samples[0].map)
    assert np.array_equal(m.layers, town.map.layers)
    for s in ds:
        q = ds.load_query(s)
        truth = render_query(m, s.pose, q.frame)
        assert np.array_equal(q.layers > 0.5, (truth.layers > 0.5) & truth.valid[None])
        for hq, rel in ds.load_history(s):
            # the history raster is the render at the odometry pose, up to the drift
            drifted = render_query(m, s.pose @ rel, hq.frame)
            v = hq.valid & drifted.valid
            road = hq.layer("drivable_area") > 0.5
            assert _iou(road[v], drifted.layer("drivable_area")[v] > 0.5) > 0.8


def test_write_dataset_rejects_bad_arguments(tmp_path, town):
    with pytest.raises(ValueError, match="level"):
        write_dataset(tmp_path / "x", seed=0, samples=1, level="medium", town=town)
    with pytest.raises(ValueError, match="sensors"):
        write_dataset(tmp_path / "x", seed=0, samples=1, sensors=("radar",), town=town)


def test_context_probabilities(tmp_path, town):
    s = write_dataset(tmp_path / "ctx", seed=2, samples=40, level="clean", town=town, town_size_m=600.0)
    assert 1 <= s.night <= 18 and 1 <= s.rain <= 18


def test_cli_synth_then_validate(tmp_path, capsys):
    from bevclassic.cli import main

    out = tmp_path / "cli"
    assert main(["synth", "--out", str(out), "--seed", "3", "--samples", "3", "--level", "hard",
                 "--town-size", "500", "--frames", "2"]) == 0
    assert "wrote 3 samples" in capsys.readouterr().out
    assert (out / "town.png").is_file()
    assert main(["validate", str(out)]) == 0
    assert main(["synth", "--out", str(out), "--samples", "1", "--town-size", "500"]) == 2
    assert "already holds a dataset" in capsys.readouterr().err


def test_lidar_sensor_hook_writes_readable_sweeps(tmp_path, town):
    pytest.importorskip("bevclassic.lidar.simulate")
    from bevclassic.lidar import read_point_cloud

    write_dataset(tmp_path / "l", seed=4, samples=1, level="noisy", sensors=("lidar",), town=town)
    ds, errors, _ = validate_dataset(tmp_path / "l")
    assert errors == []
    s = ds.samples[0]
    cloud = read_point_cloud(ds.sensor_path(s.sensors["lidar"]), s.sensors["lidar_format"])
    # ego frame: most returns within the lidar range around the vehicle, ground near z = 0
    r = np.hypot(cloud.xyz[:, 0], cloud.xyz[:, 1])
    assert len(cloud.xyz) > 1000 and np.median(r) < 60.0


def test_cli_level_file(tmp_path, capsys):
    import json

    from bevclassic.cli import main

    good = tmp_path / "foggy.json"
    good.write_text(json.dumps({"base": "noisy", "range_m": 25.0, "occlusion_sectors": [0, 0]}))
    assert main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--town-size", "500",
                 "--no-picture", "--level", str(good)]) == 0
    meta = json.loads((tmp_path / "d" / "synth.json").read_text())
    assert meta["level"]["name"] == "foggy" and meta["level"]["range_m"] == 25.0
    ds = Dataset(tmp_path / "d")
    ego = EgoFrame.square(100.0, 0.5).pixel_centers_ego()
    for s in ds:
        q = ds.load_query(s)
        assert not np.any(q.valid & (np.hypot(ego[..., 0], ego[..., 1]) > 25.0 * 1.09))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"base": "noisy", "rnage_m": 25.0}))
    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", str(tmp_path / "e"), "--level", str(bad)])
    assert e.value.code == 2
    assert "rnage_m" in capsys.readouterr().err


def test_sample_i_does_not_depend_on_the_sample_count(tmp_path, town):
    write_dataset(tmp_path / "two", seed=8, samples=2, level="hard", frames=2, town=town)
    write_dataset(tmp_path / "four", seed=8, samples=4, level="hard", frames=2, town=town)
    two = (tmp_path / "two" / "samples.jsonl").read_text().splitlines()
    four = (tmp_path / "four" / "samples.jsonl").read_text().splitlines()
    assert four[:2] == two
    for rel, data in _files(tmp_path / "two").items():
        if rel.startswith("queries/"):
            assert (tmp_path / "four" / rel).read_bytes() == data
