"""City scale: grids of fixed-size cells (rows != cols), samples without a window."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.dataset import Dataset, DatasetWriter, Sample
from bevclassic.errors import DatasetError
from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval.pyramid import PyramidRetriever

from test_retrieval import toy_town


def test_grid_with_fixed_cells_has_rows_and_cols():
    g = SearchGrid.of_cell_size((100.0, 0.0, 500.0, 150.0), 50.0)
    assert (g.rows, g.cols, g.shape) == (3, 8, (3, 8)) and g.cells == (3, 8)
    assert g.cell_size == (50.0, 50.0)
    assert g.cell_of((120.0, 140.0)) == (0, 0) and g.cell_of((499.0, 1.0)) == (2, 7)
    assert g.cell_bounds(2, 7) == (450.0, 0.0, 500.0, 50.0)
    assert len(g.all_cells()) == 24 and g.cell_index(2, 7) == 23
    assert g.block_bounds(0, 7) == (400.0, 50.0, 500.0, 150.0)
    assert SearchGrid((0, 0, 10, 10), (4, 4)).cells == 4  # a square (n, n) is n
    with pytest.raises(ValueError, match="outside a 3 x 8 grid"):
        g.cell_bounds(3, 0)
    with pytest.raises(ValueError, match="not a whole multiple"):
        SearchGrid.of_cell_size((0.0, 0.0, 500.0, 130.0), 50.0)


def _dataset(tmp_path, town, header: dict, samples: list[dict]):
    with DatasetWriter(tmp_path / "ds", classes=town.classes) as w:
        rel = w.add_map("town", town)
        for s in samples:
            pose = Pose2D(*s["pose"])
            q, _ = w.write_query(s["id"], render_query(town, pose, EgoFrame((200, 200), 0.5)))
            w.add_sample(Sample(id=s["id"], map=rel, window=s.get("window"), pose=pose, query=q))
    d = {"format": "bevclassic-dataset", "version": 1, "classes": list(town.classes), **header}
    (tmp_path / "ds" / "dataset.json").write_text(json.dumps(d))
    return tmp_path / "ds"


def test_cell_m_cuts_any_window_and_whole_maps(tmp_path):
    town = toy_town(seed=3, size_m=400.0)
    root = _dataset(tmp_path, town, {"cell_m": 50},
                    [{"id": "a", "pose": (203.0, 196.0, 0.7), "window": (0.0, 100.0, 400.0, 300.0)},
                     {"id": "whole", "pose": (203.0, 196.0, 0.7)}])
    ds = Dataset(root)
    assert ds.grid(ds["a"]).shape == (4, 8)
    assert ds.grid(ds["whole"]).shape == (8, 8) and ds.grid(ds["whole"]).window == (0.0, 0.0, 400.0, 400.0)
    assert ds.header.to_dict()["cell_m"] == 50.0 and "grid_cells" not in ds.header.to_dict()

    # the retriever answers on the 4 x 8 grid, the right cell
    r = PyramidRetriever()
    grid = ds.grid(ds["a"])
    res = r.retrieve(ds.load_query(ds["a"]), r.view(r.prepare_map(ds.load_map("maps/town.png")), grid))
    assert res.cell_scores.shape == (4, 8)
    assert res.best.cell == grid.cell_of((203.0, 196.0))


def test_cell_m_that_does_not_divide_a_window_is_a_clear_error(tmp_path):
    town = toy_town(seed=3, size_m=400.0)
    root = _dataset(tmp_path, town, {"cell_m": 60},
                    [{"id": "a", "pose": (203.0, 196.0, 0.7), "window": (0.0, 100.0, 360.0, 280.0)},
                     {"id": "whole", "pose": (203.0, 196.0, 0.7)}])
    ds = Dataset(root)
    assert ds.grid(ds["a"]).shape == (3, 6)
    with pytest.raises(DatasetError, match=r"town.json.*bounds.*not a whole multiple of cell_m 60"):
        ds.grid(ds["whole"])
    (root / "dataset.json").write_text(json.dumps({"format": "bevclassic-dataset", "version": 1,
                                                   "classes": list(town.classes), "cell_m": 50,
                                                   "grid_cells": 10}))
    with pytest.raises(DatasetError, match="cell_m.*not both"):
        Dataset(root)
    (root / "dataset.json").write_text(json.dumps({"format": "bevclassic-dataset", "version": 1,
                                                   "classes": list(town.classes), "cell_m": -5}))
    with pytest.raises(DatasetError, match="cell_m.*positive"):
        Dataset(root)


def test_windowless_sample_is_localized_on_its_whole_map(tmp_path):
    from bevclassic.localizer import Localizer
    from bevclassic.presets import preset

    town = toy_town(seed=3, size_m=400.0)
    root = _dataset(tmp_path, town, {"cell_m": 50}, [{"id": "whole", "pose": (203.0, 196.0, 0.7)}])
    ds = Dataset(root)
    res = Localizer(preset("fast")).localize_sample(ds, ds["whole"])
    assert res.ok and res.retrieval.cell_scores.shape == (8, 8)
    assert res.cell == ds.grid(ds["whole"]).cell_of((203.0, 196.0))
    assert np.hypot(res.pose.x - 203.0, res.pose.y - 196.0) < 1.0


def test_place_search_finds_known_poses_without_exhaustive_correlation():
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0))
    mi = r.prepare_map(town)
    grid = SearchGrid.of_cell_size((0.0, 0.0, 400.0, 400.0), 50.0)
    index = r.view(mi, grid)
    assert index.places is not None and index.coarse_spec_quarter == ()
    assert len(index.places.xy) == 51 * 51  # every 8 m, both edges
    hits = 0
    poses = [Pose2D(203.0, 196.0, 0.7), Pose2D(120.0, 260.0, -2.0), Pose2D(300.0, 110.0, 2.5)]
    for pose in poses:
        res = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), index)
        hits += np.hypot(res.best.pose.x - pose.x, res.best.pose.y - pose.y) < 1.5
    assert hits == len(poses)
    # by default, a window below place_search_min_km2 keeps the exhaustive search
    assert PyramidRetriever().view(mi, grid).places is None
