"""Dataset builders on tiny hand-made inputs: a nuScenes-format fixture, a vector map,
an Argoverse-2-style log. Every dataset written must validate and its truths must be
recoverable from the inputs."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bevclassic.builders import build_av2, build_from_map, build_nuscenes
from bevclassic.cli import main as cli_main
from bevclassic.dataset import Dataset, validate_dataset
from bevclassic.errors import InputError
from bevclassic.raster import render_query
from bevclassic.vector import VectorMap, make_area, make_line

# --- a tiny nuScenes -----------------------------------------------------------------------
ROAD = [(0, 240), (700, 240), (700, 260), (0, 260)]           # 700 m x 20 m east-west road
XING = [(300, 240), (305, 240), (305, 260), (300, 260)]


def _quat_yaw(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def write_nuscenes_fixture(root, *, description="Rain, night, turn left"):
    """Two scenes (one val: scene-0003, one train: scene-0001) on one map; 3 + 2 keyframes."""
    v = root / "v1.0-trainval"
    v.mkdir(parents=True)
    nodes, polys = [], []
    for pname, ring in (("p_road", ROAD), ("p_x", XING)):
        toks = []
        for i, (x, y) in enumerate(ring):
            t = f"{pname}_n{i}"
            nodes.append({"token": t, "x": x, "y": y})
            toks.append(t)
        polys.append({"token": pname, "exterior_node_tokens": toks, "holes": []})
    nodes += [{"token": "d0", "x": 0, "y": 250}, {"token": "d1", "x": 700, "y": 250}]
    mp = {"version": "1.3", "node": nodes, "polygon": polys, "line": [{"token": "l0", "node_tokens": ["d0", "d1"]}],
          "drivable_area": [{"token": "da", "polygon_tokens": ["p_road"]}],
          "ped_crossing": [{"token": "pc", "polygon_token": "p_x"}],
          "lane_divider": [{"token": "ld", "line_token": "l0", "lane_divider_segments": []}]}
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "expansion" / "test-town.json").write_text(json.dumps(mp))
    sensors = [{"token": "s_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
               {"token": "s_cam", "channel": "CAM_FRONT", "modality": "camera"}]
    calib = [{"token": "c_lidar", "sensor_token": "s_lidar", "translation": [0.9, 0.0, 1.8],
              "rotation": _quat_yaw(-math.pi / 2), "camera_intrinsic": []},
             {"token": "c_cam", "sensor_token": "s_cam", "translation": [1.7, 0.0, 1.5],
              "rotation": [0.5, -0.5, 0.5, -0.5],
              "camera_intrinsic": [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]}]
    scenes, samples, sds, egos = [], [], [], []
    truths = {}
    for sc, (name, n, x0) in enumerate((("scene-0003", 3, 100.0), ("scene-0001", 2, 400.0))):
        toks = [f"{name}_s{k}" for k in range(n)]
        scenes.append({"token": f"sc{sc}", "name": name, "log_token": "log0", "nbr_samples": n,
                       "first_sample_token": toks[0], "last_sample_token": toks[-1],
                       "description": description if sc == 0 else "Day, parked cars"})
        for k, t in enumerate(toks):
            samples.append({"token": t, "timestamp": k, "scene_token": f"sc{sc}",
                            "prev": toks[k - 1] if k else "", "next": toks[k + 1] if k + 1 < n else ""})
            x, y, yaw = x0 + 8.0 * k, 250.0 + 0.5 * k, 0.05 * k
            truths[t] = (x, y, yaw)
            egos.append({"token": f"ego_{t}", "translation": [x, y, 0.0], "rotation": _quat_yaw(yaw)})
            for ch, cs in (("LIDAR_TOP", "c_lidar"), ("CAM_FRONT", "c_cam")):
                fn = f"samples/{ch}/{t}.{'pcd.bin' if ch == 'LIDAR_TOP' else 'jpg'}"
                (root / fn).parent.mkdir(parents=True, exist_ok=True)
                (root / fn).write_bytes(b"\0" * 20)
                sds.append({"token": f"sd_{ch}_{t}", "sample_token": t, "ego_pose_token": f"ego_{t}",
                            "calibrated_sensor_token": cs, "filename": fn, "is_key_frame": True})
            # a non-keyframe sweep that must be ignored
            sds.append({"token": f"sd_sweep_{t}", "sample_token": t, "ego_pose_token": f"ego_{t}",
                        "calibrated_sensor_token": "c_lidar", "filename": "nope.bin", "is_key_frame": False})
    tables = {"scene": scenes, "sample": samples, "sample_data": sds, "ego_pose": egos,
              "calibrated_sensor": calib, "sensor": sensors,
              "log": [{"token": "log0", "location": "test-town", "logfile": "n000"}],
              "map": [{"token": "m0", "log_tokens": ["log0"], "filename": "maps/x.png", "category": "semantic_prior"}]}
    for k, rows in tables.items():
        (v / f"{k}.json").write_text(json.dumps(rows))
    return truths


def test_nuscenes_builder_follows_the_paper_protocol(tmp_path):
    truths = write_nuscenes_fixture(tmp_path / "nus")
    s = build_nuscenes(tmp_path / "nus", tmp_path / "ds", split="val", seed=3, history=2)
    assert s.samples == 3                                          # only the val scene
    ds, errors, summary = validate_dataset(tmp_path / "ds")
    assert errors == [] and summary["contexts"] == {"night": 3, "rain": 3}
    for k, smp in enumerate(ds):
        x, y, yaw = truths[f"scene-0003_s{k}"]
        assert (smp.pose.x, smp.pose.y) == pytest.approx((x, y)) and smp.pose.yaw == pytest.approx(yaw)
        x0, y0, x1, y1 = smp.window
        assert (x1 - x0, y1 - y0) == (500.0, 500.0)
        assert x0 <= x <= x1 and y0 <= y <= y1
        assert len(smp.history) == min(k, 2)
        if smp.history:                                            # previous keyframe 8 m behind
            prev = smp.history[-1].rel_pose
            assert prev.x == pytest.approx(-8.0 * math.cos(yaw) - 0.5 * math.sin(yaw), abs=1e-6)
        lidar = smp.sensors["lidar"]
        assert lidar.endswith(f"scene-0003_s{k}.pcd.bin") and smp.sensors["lidar_format"] == "nuscenes_bin"
        T = np.asarray(smp.sensors["T_ego_lidar"])
        assert np.allclose(T[:3, 3], [0.9, 0.0, 1.8]) and np.allclose(T[:2, :2], [[0, 1], [-1, 0]], atol=1e-9)
        cam = smp.sensors["cameras"][0]
        assert cam["name"] == "CAM_FRONT" and np.allclose(cam["K"][0][0], 1266.4)
        # per-sample 500 m crop: the GT query is the map seen at the truth
        crop, grid = ds.load_window(smp)
        assert crop.frame.bounds == tuple(smp.window)
        q = ds.load_query(smp)
        gt = render_query(crop, smp.pose, q.frame)
        agree = (q.layers[0] > 0.5) == (gt.layers[0] > 0.5)
        assert agree[q.valid & gt.valid].mean() > 0.99
    # windows are the paper's rule: offsets spread over +-200 m, not all zero
    offs = [np.array(s_.window[:2]) + 250 - np.array([s_.pose.x, s_.pose.y]) for s_ in ds]
    assert max(np.abs(o).max() for o in offs) > 5.0


def test_nuscenes_builder_seed_is_reproducible_and_train_split(tmp_path):
    write_nuscenes_fixture(tmp_path / "nus")
    a = build_nuscenes(tmp_path / "nus", tmp_path / "a", split="val", seed=1, cameras=False)
    b = build_nuscenes(tmp_path / "nus", tmp_path / "b", split="val", seed=1, cameras=False)
    assert a.samples == b.samples == 3
    wa = [s.window for s in Dataset(tmp_path / "a")]
    assert wa == [s.window for s in Dataset(tmp_path / "b")]
    t = build_nuscenes(tmp_path / "nus", tmp_path / "t", split="train", history=0, gt_query=False)
    ds = Dataset(tmp_path / "t")
    assert t.samples == 2 and all(s.query is None and s.sensors for s in ds)
    assert not any(s.night or s.rain for s in ds)


def test_nuscenes_builder_errors_name_the_table(tmp_path):
    write_nuscenes_fixture(tmp_path / "nus")
    (tmp_path / "nus" / "v1.0-trainval" / "ego_pose.json").write_text("[]")
    with pytest.raises(InputError, match="ego_pose token 'ego_scene-0003_s0' does not exist"):
        build_nuscenes(tmp_path / "nus", tmp_path / "ds")
    (tmp_path / "nus" / "maps" / "expansion" / "test-town.json").unlink()
    with pytest.raises(InputError, match="test-town.json.*map expansion"):
        build_nuscenes(tmp_path / "nus", tmp_path / "ds2")
    with pytest.raises(InputError, match="tables folder not found"):
        build_nuscenes(tmp_path / "nus", tmp_path / "ds3", version="v1.0-mini")


def test_nuscenes_cli(tmp_path, capsys):
    write_nuscenes_fixture(tmp_path / "nus")
    rc = cli_main(["dataset", "nuscenes", "--dataroot", str(tmp_path / "nus"), "--version", "v1.0-trainval",
                   "--split", "val", "--out", str(tmp_path / "ds")])
    assert rc == 0 and "wrote 3 samples" in capsys.readouterr().out
    assert validate_dataset(tmp_path / "ds")[1] == []


# --- from-map --------------------------------------------------------------------------------
def _town() -> VectorMap:
    feats = [make_area([(0, 280), (800, 280), (800, 300), (0, 300)], id="ew", cls="drivable_area"),
             make_area([(390, 0), (410, 0), (410, 600), (390, 600)], id="ns", cls="drivable_area"),
             make_area([(0, 300), (800, 300), (800, 305), (0, 305)], id="sw", cls="walkway"),
             make_area([(360, 280), (365, 280), (365, 300), (360, 300)], id="x", cls="ped_crossing"),
             make_line([(0, 290), (800, 290)], id="d", cls="divider", dash_m=(3, 6))]
    return VectorMap(tuple(feats), source="town.json")


@pytest.mark.parametrize("map_mode", ["shared", "per-sample"])
def test_from_map_poses_on_road_and_queries_match_the_map(tmp_path, map_mode):
    vm = _town()
    s = build_from_map(vm, tmp_path / "ds", samples=12, level="clean", seed=5, frames=2, map_mode=map_mode)
    assert s.map_mode == map_mode and s.maps == (1 if map_mode == "shared" else 12)
    ds, errors, _ = validate_dataset(tmp_path / "ds")
    assert errors == []
    for smp in ds:
        crop, grid = ds.load_window(smp)
        assert grid.contains((smp.pose.x, smp.pose.y))
        r, c = crop.frame.rowcol(np.array([smp.pose.x, smp.pose.y]))
        assert crop.layer("drivable_area")[r, c]                   # the truth is on the road
        # heading along one of the two roads (0, 90, 180, 270 deg) within the lane-keeping noise
        assert min(abs(math.remainder(smp.pose.yaw - k * math.pi / 2, 2 * math.pi)) for k in range(4)) < 0.2
        q = ds.load_query(smp)
        gt = render_query(crop, smp.pose, q.frame)
        both = q.valid & gt.valid
        assert both.mean() > 0.3
        assert ((q.layers[0] > 0.5) == (gt.layers[0] > 0.5))[both].mean() > 0.99
        assert len(smp.history) == 1


def test_from_map_noisy_level_corrupts(tmp_path):
    vm = _town()
    build_from_map(vm, tmp_path / "c", samples=3, level="clean", seed=2)
    build_from_map(vm, tmp_path / "n", samples=3, level="noisy", seed=2)
    c, n = Dataset(tmp_path / "c"), Dataset(tmp_path / "n")
    for a, b in zip(c, n):
        assert a.pose == b.pose and a.window == b.window          # same protocol draw
        qa, qb = c.load_query(a), n.load_query(b)
        assert qb.valid.sum() < qa.valid.sum()                     # limited range / occlusion


def test_from_map_cli_on_a_geojson(tmp_path, capsys):
    ring = [[0, 0], [600, 0], [600, 20], [0, 20], [0, 0]]
    p = tmp_path / "strip_drivable_area.json"
    p.write_text(json.dumps({"type": "MultiPolygon", "coordinates": [[ring]]}))
    rc = cli_main(["dataset", "from-map", str(p), "--format", "geojson", "--samples", "4", "--level", "clean",
                   "--out", str(tmp_path / "ds")])
    assert rc == 0
    ds = Dataset(tmp_path / "ds")
    assert len(ds) == 4 and all(0 <= s.pose.y <= 20 for s in ds)
    # no lanes in a bare drivable-area file: the heading comes from the road's long axis
    assert all(min(abs(math.remainder(s.pose.yaw, math.pi)), abs(math.remainder(s.pose.yaw - math.pi, math.pi)))
               < 0.2 for s in ds)
    rc = cli_main(["dataset", "from-map", str(tmp_path / "missing.json"), "--samples", "2", "--out",
                   str(tmp_path / "x")])
    assert rc == 1 and "missing.json" in capsys.readouterr().err


# --- Argoverse 2 -------------------------------------------------------------------------------
def _av2_log(root, n: int = 2, xyz=lambda k: np.zeros((3, 3))):
    """A log of ``n`` sweeps 5 m apart along a 400 m road, turning 0.1 rad each (derived npz sweeps of the points
    ``xyz(k)``); tests/test_probe24.py uses it too."""
    (root / "sensors" / "lidar").mkdir(parents=True)
    (root / "map").mkdir()
    (root / "derived").mkdir()
    pt = lambda x, y: {"x": x, "y": y, "z": 0.0}  # noqa: E731
    (root / "map" / "log_map_archive_abc.json").write_text(json.dumps({
        "drivable_areas": {"1": {"id": 1, "area_boundary": [pt(1000, 1000), pt(1400, 1000), pt(1400, 1012),
                                                            pt(1000, 1012)]}},
        "lane_segments": {}, "pedestrian_crossings": {}}).replace('"lane_segments": {}, ', ""))
    sweeps = {}
    for k in range(n):
        ts = 1000 + 100 * k
        T = np.eye(4)
        yaw = 0.1 * k
        T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        T[:3, 3] = [1100 + 5 * k, 1006, 0]
        sweeps[str(ts)] = {"city_SE3_egovehicle": T.tolist()}
        (root / "sensors" / "lidar" / f"{ts}.feather").write_bytes(b"x")
        np.savez(root / "derived" / f"{ts}.npz", xyz=np.asarray(xyz(k), np.float32))
    (root / "derived" / "sweep_poses.json").write_text(json.dumps({"sweeps": sweeps}))


def test_av2_builder_from_a_log(tmp_path):
    _av2_log(tmp_path / "log1")
    s = build_av2(tmp_path / "log1", tmp_path / "ds", lidar="derived", history=1)
    assert s.samples == 2 and s.maps == 1
    ds, errors, _ = validate_dataset(tmp_path / "ds")
    assert errors == []
    a, b = list(ds)
    assert (b.pose.x, b.pose.y, b.pose.yaw) == pytest.approx((1105, 1006, 0.1))
    assert b.sensors["lidar_format"] == "npz" and b.sensors["lidar"].endswith("1100.npz")
    assert b.history[0].rel_pose.x == pytest.approx(-5 * math.cos(0.1), abs=1e-9)
    frame = ds.map_frame(b.map)
    assert frame.bounds[2] - frame.bounds[0] >= 500 and frame.bounds[3] - frame.bounds[1] >= 500
