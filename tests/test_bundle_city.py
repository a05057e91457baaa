"""The localize bundle of a whole-map search: its place picture and verdict, and memory bounded
by the picture, not by the map."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from bevclassic.geometry import EgoFrame, MapFrame, Pose2D, grid_steps, pixel_transform, warp_layers
from bevclassic.raster import render_query

from test_retrieval import toy_town


def test_the_localize_bundle_draws_the_place_search_and_says_where_it_lost_the_truth(tmp_path):
    import json

    from bevclassic.dataset import Dataset
    from bevclassic.debug import write_bundle
    from bevclassic.localizer import Localizer
    from bevclassic.presets import preset

    from test_city import _dataset

    town = toy_town(seed=3, size_m=400.0)
    root = _dataset(tmp_path, town, {"cell_m": 50}, [{"id": "whole", "pose": (203.0, 196.0, 0.7)}])
    ds = Dataset(root)
    for name, opts, stage in (("found", {}, "found"),
                              ("lost", {"place_candidates": 1, "place_second_pairs": 0}, "shortlist")):
        cfg = preset("fast")
        cfg["retriever"]["options"] = {"place_search_min_km2": 0.0, **opts}
        b = write_bundle(ds, "whole", Localizer(cfg), tmp_path / name)
        assert b["place_search"]["stage"] == stage, b["place_search"]
        assert (tmp_path / name / b["files"]["places"]).is_file()
        on_disk = json.loads((tmp_path / name / "bundle.json").read_text())
        assert on_disk["place_search"] == b["place_search"]
    assert b["place_search"]["shortlisted"] == 1 and b["place_search"]["error_m"] > 100
    # a window search draws no place picture and has no verdict
    cfg = preset("fast")
    b = write_bundle(ds, "whole", Localizer(cfg), tmp_path / "window")
    assert b["place_search"] is None and "places" not in b["files"]


def _sub_frame(window, pose, half_m=75.0) -> MapFrame:
    r = window.resolution
    return MapFrame(tuple(grid_steps(v, 0.0, r, "nearest") * r for v in (pose.x - half_m, pose.y - half_m,
                                                                         pose.x + half_m, pose.y + half_m)), r)


def test_the_overlay_warps_the_map_around_the_pose_only(monkeypatch):
    import tracemalloc

    import bevclassic.debug as D
    from bevclassic.viz import colorize

    town = toy_town(seed=3, size_m=1000.0)  # 2000 x 2000 px: the whole map as float32 is 96 MB
    frame = EgoFrame((200, 200), 0.5)
    seen = []
    warp = D.warp_layers
    monkeypatch.setattr(D, "warp_layers", lambda layers, *a, **k: seen.append(layers.shape) or warp(layers, *a, **k))
    # inside, at a corner (the picture reaches past the map) and off the map
    for pose, on_map in ((Pose2D(503.0, 496.0, 0.7), True), (Pose2D(20.0, 985.0, -2.0), True),
                         (Pose2D(-400.0, 300.0, 0.0), False)):
        q = render_query(town, pose if on_map else Pose2D(500.0, 500.0, 0.0), frame)
        result = SimpleNamespace(pose=pose, query=q)
        seen.clear()
        tracemalloc.start()
        img = D._overlay(town, result, pose)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert img.shape == (600, 600, 3)
        assert peak < 20e6, peak  # the 150 m picture's own arrays, not the map's 96 MB
        if not on_map:
            continue
        assert seen[0][1] * seen[0][2] < 400 * 400  # the map cropped around the pose, not 2000 x 2000
        # outside the query's footprint the picture is the darkened map as a whole-raster warp gives it
        sub = _sub_frame(town, pose)
        whole = warp_layers(town.layers.astype(np.float32),
                            pixel_transform(sub.pixel_from_world(), Pose2D.identity(), town.frame.pixel_from_world()),
                            sub.shape, interpolation="nearest")
        qv = warp_layers(q.valid.astype(np.float32), pixel_transform(sub.pixel_from_world(), pose,
                                                                     q.frame.pixel_from_ego()),
                         sub.shape, interpolation="nearest") > 0.5
        want = np.clip(colorize(whole, town.classes).astype(np.float32) * 0.45, 0, 255).astype(np.uint8)
        np.testing.assert_array_equal(img[::2, ::2][~qv], want[~qv])
