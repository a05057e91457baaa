"""Segmenter choice, multi-frame fusion, lidar sweeps and the stage registry against hand-made inputs (mut26's
audit): which segmenter serves which sample, fused values per pixel by hand, a shifted history frame landing where
its pose puts it, the sweeps read newest first, plugin loading with fake entry points."""
from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from bevclassic import registry
from bevclassic._plugins import import_stage_modules
from bevclassic.errors import ConfigError
from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.raster import BEVRaster
from bevclassic.registry import create, get, map_resolutions, query_resolutions
from bevclassic.segmentation.auto import choose, made_by, plan
from bevclassic.segmentation.lidar import LidarSegmenter, load_sweeps
from bevclassic.segmentation.query import accumulate_frames, reaches_canvas
from bevclassic.stages import SensorInput

CAMS = [{"name": "c"}]


def _s(query=False, **sensors):
    return SimpleNamespace(query=object() if query else None, sensors=sensors or None)


def test_choose_by_content():
    assert choose(True, {"lidar": "a.bin", "cameras": CAMS}) == "query"
    assert choose(False, {"lidar": "a.bin", "cameras": CAMS}) == "fusion"
    assert choose(False, {"lidar": "a.bin"}) == "lidar" and choose(False, {"cameras": CAMS}) == "camera"
    assert choose(False, {"lidar": 5}) is None and choose(False, None) is None
    assert made_by("lidar", True, {}) == "lidar" and made_by("auto", True, {}) == "query"
    assert made_by("auto", False, {}) == "auto"


def test_plan_counts_the_segmenter_each_sample_gets():
    samples = [_s(True), _s(lidar="a.bin"), _s(cameras=CAMS), _s()]
    counts, lacking, _ = plan("auto", samples)
    assert counts == {"query": 1, "lidar": 1, "camera": 1} and lacking == [samples[3]]
    counts, lacking, needs = plan("fusion", samples)
    assert counts == {"fusion": 2} and lacking == [samples[0], samples[3]] and "and/or" in needs
    assert plan("someplugin", samples) == ({"someplugin": 4}, [], "its inputs")


def test_auto_counts_the_lidar_frames():
    auto = create("segmenter", "auto")
    inputs = SensorInput({"lidar": "a.bin", "lidar_history": [{"lidar": "b.bin"}, {"lidar": "c.bin"}]}, {})
    assert auto.frames_fused(inputs) == 3
    assert auto.frames_fused(SensorInput({}, {}, query=object())) == 1


def test_fusion_without_a_lidar_fuses_one_frame():
    fusion = create("segmenter", "fusion")
    assert fusion.frames_fused(SensorInput({"cameras": CAMS, "lidar_history": [{}, {}]}, {})) == 1
    assert LidarSegmenter(LidarSegmenter.Config(max_history=1)).frames_fused(
        SensorInput({"lidar": "a", "lidar_history": [{}, {}, {}]}, {})) == 2


# ---------------------------------------------------------------- multi-frame fusion

F = EgoFrame((20, 20), 0.5)  # +-5 m


def _bev(value, valid):
    return BEVRaster(np.full((1, 20, 20), value, np.float32), ("drivable_area",), F, valid)


def test_mean_fusion_by_hand():
    half = np.zeros(F.shape, bool)
    half[:, :10] = True
    cur = _bev(0.8, half)  # the current frame sees the left half (0.8 is also written where it did not see)
    hist = _bev(0.2, np.ones(F.shape, bool))
    out = accumulate_frames(cur, [(hist, Pose2D.identity())])
    np.testing.assert_allclose(out.layers[0][:, :10], 0.5)  # (0.8 + 0.2) / 2
    np.testing.assert_allclose(out.layers[0][:, 10:], 0.2)  # the history alone
    assert out.valid.all()
    none = accumulate_frames(_bev(0.8, np.zeros(F.shape, bool)), [(_bev(0.6, half), Pose2D.identity())])
    np.testing.assert_array_equal(none.valid, half)
    np.testing.assert_allclose(none.layers[0][half], 0.6)
    np.testing.assert_allclose(none.layers[0][~half], 0.0)


def test_max_fusion_ignores_what_history_did_not_see():
    half = np.zeros(F.shape, bool)
    half[:, :10] = True
    out = accumulate_frames(_bev(0.3, np.ones(F.shape, bool)), [(_bev(0.9, half), Pose2D.identity())], fuse="max")
    np.testing.assert_allclose(out.layers[0][:, :10], 0.9)
    np.testing.assert_allclose(out.layers[0][:, 10:], 0.3)


def test_history_frame_lands_where_its_pose_puts_it():
    layers = np.zeros((1, 20, 20), np.float32)
    r = int(F.rowcol(np.array([[3.25, 0.25]]))[0][0])
    layers[0, r] = 1.0  # a line across the earlier frame 3.25 m ahead of it
    earlier = BEVRaster(layers, ("drivable_area",), F, np.ones(F.shape, bool))
    cur = _bev(0.0, np.zeros(F.shape, bool))
    out = accumulate_frames(cur, [(earlier, Pose2D(-2.0, 0.0, 0.0))])  # it was 2 m behind: now 1.25 m ahead
    row = int(F.rowcol(np.array([[1.25, 0.25]]))[0][0])
    np.testing.assert_allclose(out.layers[0][row], 1.0)
    assert out.layers[0].sum() == pytest.approx(20.0)
    # 0.2 m sideways: the column at the coverage edge has 60 % of its footprint seen, not all of it
    shifted = accumulate_frames(cur, [(_bev(1.0, np.ones(F.shape, bool)), Pose2D(0.0, 0.2, 0.0))])
    assert shifted.valid.sum() == 20 * 19


def test_reaches_canvas_edges():
    one = np.zeros(F.shape, bool)
    one[0, 19] = True  # ego x 4.5..5, y -5..-4.5
    earlier = BEVRaster(np.zeros((1, 20, 20), np.float32), ("drivable_area",), F, one)
    cur = _bev(0.0, np.ones(F.shape, bool))
    assert reaches_canvas(cur, earlier, Pose2D.identity())
    assert not reaches_canvas(cur, earlier, Pose2D(0.5, 0.0, 0.0))  # only touching the canvas' edge
    assert not reaches_canvas(cur, earlier, Pose2D(0.0, -0.6, 0.0))
    assert reaches_canvas(cur, earlier, Pose2D(0.0, 9.0, 0.0))  # across to the other side, still inside
    assert not reaches_canvas(cur, BEVRaster(np.zeros((1, 20, 20), np.float32), ("drivable_area",), F,
                                             np.zeros(F.shape, bool)), Pose2D.identity())


# ---------------------------------------------------------------- lidar sweeps


def _sweep(path, x):
    np.tile(np.array([[x, 0.0, 0.0, 1.0]], "<f4"), (60, 1)).tofile(path)  # a reader wants 50 points
    return path.name


def test_sweeps_newest_first_with_their_poses(tmp_path):
    names = [_sweep(tmp_path / f"s{k}.bin", float(k)) for k in range(4)]
    sensors = {"lidar": names[3], "lidar_format": "kitti_bin", "T_ego_lidar": [[1, 0, 0, 2], [0, 1, 0, 0],
                                                                               [0, 0, 1, 0], [0, 0, 0, 1]],
               "lidar_history": [{"lidar": names[0], "lidar_format": "kitti_bin", "rel_pose": {"x": -10, "y": 0,
                                                                                            "yaw": 0}},
                                 {"lidar": names[1], "lidar_format": "kitti_bin"},
                                 {"lidar": names[2], "lidar_format": "kitti_bin", "rel_pose": {"x": -5, "y": 0,
                                                                                            "yaw": 0}}]}
    sweeps = load_sweeps(sensors, tmp_path, max_history=2)
    assert len(sweeps) == 3
    assert sweeps[0][0].xyz[0, 0] == pytest.approx(5.0)  # 3 m, moved 2 m forward by T_ego_lidar
    assert sweeps[1][0].xyz[0, 0] == pytest.approx(2.0) and sweeps[1][1].x == pytest.approx(-5.0)
    assert sweeps[2][0].xyz[0, 0] == pytest.approx(1.0) and sweeps[2][1] is None  # no odometry: placed by ICP


# ---------------------------------------------------------------- registry


def test_registered_class_keeps_its_module_as_source():
    @dataclass
    class _Cfg:
        pass

    class Thing:
        """A test aligner."""
        Config = _Cfg

        def __init__(self, config):
            self.config = config

    try:
        registry.register("aligner", "mut26-thing")(Thing)
        e = get("aligner", "mut26-thing")
        assert e.source == __name__ and e.summary == "A test aligner."
    finally:
        registry._registry["aligner"].pop("mut26-thing", None)


def test_unknown_stage_suggests_the_close_name():
    with pytest.raises(ConfigError, match="did you mean 'correlation'"):
        get("aligner", "corelation")


def test_plugins_load_once_and_classes_are_not_called(monkeypatch):
    calls = []

    class Plugin:
        def __init__(self):
            calls.append("class")

    def hook():
        calls.append("hook")

    eps = [SimpleNamespace(name="a", load=lambda: Plugin), SimpleNamespace(name="b", load=lambda: hook)]
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: eps)
    monkeypatch.setattr(registry, "_plugins_loaded", False)
    monkeypatch.setattr(registry, "_plugin_errors", {})
    registry.load_plugins()
    registry.load_plugins()
    assert calls == ["hook"]
    registry.load_plugins(force=True)
    assert calls == ["hook", "hook"]


def test_resolutions_of_the_pyramid_retriever():
    cfg = {"segmenter": {"name": "auto"}, "retriever": {"name": "pyramid", "options": {"supersample": 2}}}
    assert map_resolutions(cfg) == (1.0, 2.0, 4.0)
    assert query_resolutions(cfg) == (0.5, 1.0, 2.0)
    assert query_resolutions({**cfg, "segmenter": {"name": "lidar"}}) == ()


def test_a_stage_module_that_fails_to_import_is_an_error(tmp_path, monkeypatch):
    pkg = tmp_path / "mut26pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "good.py").write_text("X = 1\n")
    (pkg / "bad.py").write_text("import mut26_no_such_module\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert import_stage_modules("mut26pkg", ["good", "absent"]) == ["good"]
    with pytest.raises(ModuleNotFoundError, match="mut26_no_such_module"):
        import_stage_modules("mut26pkg", ["bad"])
