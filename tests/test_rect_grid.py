"""Grids with rows != cols (6 x 10) through the learned retriever and the debug picture."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import CLASSES, MapRaster, render_query
from conftest import grid_roads

GRID = SearchGrid((100.0, 200.0, 200.0, 260.0), (6, 10))   # 10 m cells: 6 rows, 10 columns


def _town(seed: int = 3, size: float = 300.0) -> MapRaster:
    rng = np.random.default_rng(seed)
    frame = MapFrame((0.0, 0.0, size, size), 1.0)
    h, w = frame.shape
    layers = np.zeros((len(CLASSES), h, w), bool)
    for axis, pos, width in grid_roads(rng, h, 5, (6, 12), (15, 40)):
        if axis == 0:
            layers[0, pos:pos + width, :] = True
        else:
            layers[0, :, pos:pos + width] = True
    for _ in range(12):
        r, c = rng.integers(0, h - 20), rng.integers(0, w - 20)
        layers[4, r:r + int(rng.integers(5, 20)), c:c + int(rng.integers(5, 20))] = True
    layers[2] = ~layers[0] & np.roll(layers[0], 4, 0)
    return MapRaster(layers, CLASSES, frame)


def test_debug_window_picture_draws_every_cell_of_a_6x10_grid():
    from types import SimpleNamespace

    from bevclassic.debug import _map_base, _window_picture

    # an empty map: only the picture's own annotations are not background
    window = MapRaster(np.zeros((len(CLASSES), 60, 100), bool), CLASSES, MapFrame(GRID.window, 1.0))
    scores = np.arange(60, dtype=float).reshape(6, 10)
    result = SimpleNamespace(retrieval=SimpleNamespace(cell_scores=scores, candidates=()), query=None,
                             hypotheses=(), pose=None, alignment=None, p_2m=0.0)
    img = _window_picture(window, GRID, result, None, _map_base(window, 800))
    assert img.shape[:2] == (480, 800)                    # 100 x 60 m at 8 px per metre
    grey = np.all(img == 90, axis=-1)
    # every cell's outline: grey lines on the column and row boundaries (the far edges fall
    # just outside the picture), none through the middle of a cell
    for c in range(10):
        assert grey[:, c * 80].mean() > 0.9 and grey[:, c * 80 + 40].mean() < 0.1, c
    for row in range(6):
        assert grey[row * 80, :].mean() > 0.9 and grey[row * 80 + 40, :].mean() < 0.1, row
    # and every cell's score printed in its top-left corner, brighter for higher scores
    text = img.max(-1) > 100
    for r in range(6):
        for c in range(10):
            assert text[r * 80 + 3:r * 80 + 18, c * 80 + 3:c * 80 + 40].any(), (r, c)
    assert img[400:420, 720:760].max() > img[0:20, 0:40, :2].max()


def test_cell_targets_on_a_6x10_grid():
    from bevclassic.learned import data as ldata

    xy = (187.0, 204.0)           # column 8, row 5 (south edge row)
    cell, d2 = ldata.cell_targets(GRID, xy)
    assert cell == (5, 8) and d2.shape == (6, 10)
    assert np.unravel_index(np.argmin(d2), d2.shape) == cell
    assert d2[0, 0] == pytest.approx((105.0 - 187.0) ** 2 + (255.0 - 204.0) ** 2)


def test_augment_keeps_a_6x10_grid_6x10():
    from bevclassic.learned import data as ldata

    cell, d2 = ldata.cell_targets(GRID, (187.0, 204.0))
    mp = np.zeros((2, 60, 100), np.float32)
    mp[0, 56, 87] = 1.0                                   # the truth's pixel (1 m/px)
    q = np.zeros((2, 10, 10), np.float32)
    q[1] = 1.0
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(20):
        ex = ldata.augment(ldata.Example(q, mp, cell, d2), rng)
        assert ex.dist2.shape == (6, 10) and ex.map.shape == (2, 60, 100)
        r, c = np.argwhere(ex.map[0] > 0)[0]
        assert ex.cell == (r // 10, c // 10)              # the cell moves with the marker
        assert np.unravel_index(np.argmin(ex.dist2), (6, 10)) == ex.cell
        seen.add(ex.cell)
    assert len(seen) == 4                                 # identity, 180 degrees, two mirrors


def test_learned_model_and_retriever_on_a_6x10_grid(tmp_path):
    torch = pytest.importorskip("torch", reason="torch is not installed (pip install 'bevclassic[learned]')")
    from bevclassic import registry
    from bevclassic.config import from_mapping, to_mapping
    from bevclassic.dataset import Dataset, DatasetWriter, Sample
    from bevclassic.learned.nets import ModelConfig, save_model
    from bevclassic.learned.train import TrainConfig, evaluate, train

    torch.set_num_threads(1)
    cfg = ModelConfig(backbone="tiny", resolution=2.0, query_size_m=40.0, dim=32, heads=8, cells=(6, 10),
                      tiny_channels=16)
    assert cfg.grid_shape == (6, 10) and ModelConfig(cells=[7, 7]).cells == 7
    assert from_mapping(ModelConfig, json.loads(json.dumps(to_mapping(cfg)))) == cfg
    with pytest.raises(ValueError):
        ModelConfig(cells=(6, 0))
    # a dataset whose 100 x 60 m windows are cut into 10 m cells: 6 x 10
    m = _town()
    rng = np.random.default_rng(5)
    root = tmp_path / "ds"
    with DatasetWriter(root, grid_cells=10) as w:
        rel = w.add_map("town", m)
        for i in range(6):
            pose = Pose2D(*rng.uniform(60, 240, 2), rng.uniform(-math.pi, math.pi))
            x0, y0 = pose.x - rng.uniform(5, 95), pose.y - rng.uniform(5, 55)
            win = (float(round(x0)), float(round(y0)), float(round(x0)) + 100.0, float(round(y0)) + 60.0)
            qrel, vrel = w.write_query(f"s{i}", render_query(m, pose, EgoFrame.square(40.0, 1.0)))
            w.add_sample(Sample(f"s{i}", rel, win, pose, qrel, 1.0, query_valid=vrel))
    head = json.loads((root / "dataset.json").read_text())
    head.pop("grid_cells")
    head["cell_m"] = 10.0
    (root / "dataset.json").write_text(json.dumps(head))
    ds = Dataset(root)
    assert ds.grid(ds.samples[0]).shape == (6, 10)

    result = train(ds, config=TrainConfig(model=cfg, epochs=2, batch_size=4, lr=1e-2, windows_per_sample=2,
                                          augment=True, sigma_d=30.0))
    path = tmp_path / "model.pt"
    save_model(path, result.model)
    r = registry.create("retriever", "learned", {"model": str(path), "candidates": 60})
    s = ds.samples[0]
    window, grid = ds.load_window(s)
    out = r.retrieve(ds.load_query(s), r.prepare(window, grid))
    assert out.ok and out.cell_scores.shape == (6, 10)
    assert sorted(c.cell for c in out.candidates) == [(i, j) for i in range(6) for j in range(10)]
    for c in out.candidates[:5]:
        assert out.cell_scores[c.cell] == pytest.approx(c.score)
    assert out.best.cell == tuple(np.unravel_index(np.argmax(out.debug["logits"]), (6, 10)))
    ev = evaluate(result.model, ds)
    assert ev["n"] == 6 and 0.0 <= ev["top1"] <= ev["top3x3"] <= 1.0
    # chance of a 3x3 hit on a 6 x 10 grid, averaged over the samples' true cells
    cells = [ds.grid(x).cell_of(x.pose.xy) for x in ds.samples]
    want = np.mean([(min(6, a + 2) - max(0, a - 1)) * (min(10, b + 2) - max(0, b - 1)) / 60 for a, b in cells])
    assert ev["chance_top3x3"] == pytest.approx(want)
    with pytest.raises(Exception, match="6 x 10"):
        r.prepare(window, SearchGrid(grid.window, 10))


def test_a_failed_retrieval_has_the_grids_shape():
    from bevclassic.stages import Retrieval

    r = Retrieval.failed("no map here", (6, 10))
    assert r.cell_scores.shape == (6, 10) and not r.ok and r.reason == "no map here"
    assert Retrieval.failed("x", 10).cell_scores.shape == (10, 10)
