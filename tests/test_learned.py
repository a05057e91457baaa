"""The learned cross-attention retriever: inputs, loss, base grid, training, model files.

Needs torch (the ``learned`` extra); skipped with the reason when it is not installed.
The torch-absent behaviour is tested in ``test_learned_extra.py``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is not installed (pip install 'bevclassic[learned]')")

from bevclassic import registry  # noqa: E402
from bevclassic.dataset import Dataset, DatasetWriter, Sample  # noqa: E402
from bevclassic.errors import ConfigError, InputError  # noqa: E402
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D  # noqa: E402
from bevclassic.grid import SearchGrid  # noqa: E402
from bevclassic.learned import data as ldata  # noqa: E402
from bevclassic.learned.nets import (CrossAttentionRetriever, ModelConfig, load_model,  # noqa: E402
                                     retrieval_loss, save_model, soft_target)
from bevclassic.raster import CLASSES, BEVRaster, MapRaster, render_query  # noqa: E402
from conftest import grid_roads  # noqa: E402

torch.set_num_threads(1)

# a small model for fast tests: 4 m pixels, 40 m queries, a 4 x 4 grid
SMALL = ModelConfig(backbone="tiny", resolution=4.0, query_size_m=40.0, dim=32, heads=8, cells=4,
                    tiny_channels=16)


def _town(seed: int, size: float = 200.0, res: float = 1.0) -> MapRaster:
    """Roads on a grid with random spacing, walkways along them, crossings and car parks."""
    rng = np.random.default_rng(seed)
    frame = MapFrame((0.0, 0.0, size, size), res)
    h, w = frame.shape
    layers = np.zeros((len(CLASSES), h, w), bool)
    for axis, pos, width in grid_roads(rng, h, 10, (6, 14), (20, 70)):
        sl = slice(pos, pos + width)
        walk = slice(max(0, pos - 3), min(h, pos + width + 3))
        if axis == 0:
            layers[2, walk, :] = True
            layers[0, sl, :] = True
        else:
            layers[2, :, walk] = True
            layers[0, :, sl] = True
    for _ in range(6):
        r, c = rng.integers(0, h - 25), rng.integers(0, w - 25)
        layers[4, r:r + int(rng.integers(8, 25)), c:c + int(rng.integers(8, 25))] = True
    layers[2] &= ~layers[0]
    return MapRaster(layers, CLASSES, frame)


def _dataset(root: Path, seed: int, n: int, res: float = 1.0) -> Dataset:
    m = _town(seed, res=res)
    rng = np.random.default_rng(seed + 100)
    with DatasetWriter(root, grid_cells=4) as w:
        rel = w.add_map("town", m)
        for i in range(n):
            pose = Pose2D(*rng.uniform(10, 190, 2), rng.uniform(-math.pi, math.pi))
            q = render_query(m, pose, EgoFrame.square(40.0, res))
            qrel, vrel = w.write_query(f"s{i}", q)
            w.add_sample(Sample(f"s{i}", rel, None, pose, qrel, res, query_valid=vrel))
    return Dataset(root)


# -- inputs -----------------------------------------------------------------------------
def test_query_input_keeps_the_ego_origin_at_the_centre_and_marks_padding_unobserved():
    frame = EgoFrame.square(20.0, 0.5)
    layers = np.zeros((len(CLASSES),) + frame.shape, np.float32)
    # a 2 x 2 m patch of drivable area 6..8 m ahead of the ego, 0..2 m to its left
    # (40 x 40 px canvas, ego at pixel corner (20, 20): rows 4..7, columns 16..19)
    layers[0, 4:8, 16:20] = 1.0
    q = BEVRaster(layers, CLASSES, frame)
    x = ldata.query_input(q, CLASSES, resolution=2.0, size_m=40.0)
    assert x.shape == (len(CLASSES) + 1, 20, 20)
    # 40 m canvas at 2 m/px: ego at pixel corner (10, 10); 6..8 m ahead = rows 6..7 -> row 6
    # (7 m ahead), 0..2 m left = column 9
    assert x[0].max() == pytest.approx(1.0)
    assert tuple(np.argwhere(x[0] > 0.5)[0]) == (6, 9)
    assert x[-1, 10, 10] == 1.0 and x[-1, 0, 0] == 0.0  # the 20 m query is padded as unobserved
    assert x[-1].sum() == pytest.approx(100.0)


def test_map_input_is_a_block_mean_with_a_validity_channel():
    m = _town(1)
    x = ldata.map_input(m, CLASSES, resolution=4.0)
    assert x.shape == (len(CLASSES) + 1, 50, 50)
    np.testing.assert_allclose(x[0, 3, 7], m.layers[0, 12:16, 28:32].mean())
    assert np.all(x[-1] == 1.0)


def test_augmentation_keeps_targets_consistent_with_the_map():
    # a map with one bright marker pixel: wherever rotations / mirrors move it, the true
    # cell must move with it, and the distance targets must stay centred on it
    grid = SearchGrid((0.0, 0.0, 40.0, 40.0), 4)
    xy = (13.0, 31.0)
    cell, d2 = ldata.cell_targets(grid, xy)
    assert cell == (0, 1)
    mp = np.zeros((2, 40, 40), np.float32)
    mp[0, 9, 13] = 1.0  # row 9 = y 30..31, col 13 = x 13..14
    q = np.zeros((2, 10, 10), np.float32)
    q[1] = 1.0
    rng = np.random.default_rng(0)
    for _ in range(12):
        ex = ldata.augment(ldata.Example(q, mp, cell, d2), rng)
        r, c = np.argwhere(ex.map[0] > 0.5)[0]
        assert ex.cell == (r // 10, c // 10)
        assert np.unravel_index(np.argmin(ex.dist2), ex.dist2.shape) == ex.cell


def test_random_window_follows_the_perturbation_rule_inside_the_map():
    frame = MapFrame((0.0, 0.0, 1000.0, 1000.0), 2.0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        xy = rng.uniform(0, 1000, 2)
        win = ldata.random_window(xy, rng, frame=frame, size_m=(500.0, 500.0), max_offset_m=200.0)
        assert win is not None
        assert win[2] - win[0] == pytest.approx(500.0) and win[3] - win[1] == pytest.approx(500.0)
        assert frame.contains(win)
        assert win[0] <= xy[0] <= win[2] and win[1] <= xy[1] <= win[3]
        assert (win[0] / 2.0) == pytest.approx(round(win[0] / 2.0))  # on whole model pixels


# -- loss and base grid ----------------------------------------------------------------------
def test_loss_is_the_papers_bce_plus_lambda_soft_cross_entropy():
    k = 16
    logits = torch.zeros(1, k)
    d2 = torch.arange(k, dtype=torch.float32)[None] * 100.0
    target = torch.tensor([0])
    for lam in (0.0, 0.5):
        got = float(retrieval_loss(logits, target, d2, lambda_ce=lam, sigma_d=10.0))
        # zero logits: BCE = log 2 for every cell, soft CE = log K whatever the target
        assert got == pytest.approx(math.log(2) + lam * math.log(k), rel=1e-6)
    st = soft_target(d2, 10.0)
    assert float(st.sum()) == pytest.approx(1.0)
    assert float(st[0, 1] / st[0, 0]) == pytest.approx(math.exp(-100.0 / 200.0), rel=1e-5)
    # a confident right answer costs less than a confident wrong one
    good = torch.full((1, k), -5.0)
    good[0, 0] = 5.0
    bad = torch.full((1, k), -5.0)
    bad[0, 9] = 5.0
    assert float(retrieval_loss(good, target, d2)) < float(retrieval_loss(bad, target, d2))


@pytest.mark.parametrize("cells,shape,cell", [(10, (10, 10), (4, 6)), ((6, 10), (6, 10), (4, 7))])
def test_grid_tokens_describe_each_cell_by_its_3x3_neighbourhood(cells, shape, cell):
    cfg = ModelConfig(backbone="tiny", resolution=2.0, dim=32, heads=8, cells=cells, tiny_channels=16)
    net = CrossAttentionRetriever(cfg, CLASSES).eval()
    rows, cols = shape
    base = np.zeros((len(CLASSES) + 1, 25 * rows, 25 * cols), np.float32)
    base[-1] = 1.0
    changed = base.copy()
    # paint the middle of one cell only (cells are 25 px); the CNN's receptive field
    # (17 px) keeps the change inside that cell. Grid tokens are row-major.
    r, c = cell
    changed[0, r * 25 + 11:r * 25 + 14, c * 25 + 11:c * 25 + 14] = 1.0
    with torch.no_grad():
        a = net.encode_map(torch.from_numpy(base)[None])[0]
        b = net.encode_map(torch.from_numpy(changed)[None])[0]
    diff = (a - b).abs().amax(1).reshape(rows, cols).numpy() > 1e-6
    expect = np.zeros(shape, bool)
    expect[r - 1:r + 2, c - 1:c + 2] = True
    np.testing.assert_array_equal(diff, expect)


def test_pool_backbone_is_box_averages_at_stride_4():
    from bevclassic.learned.nets import PoolBackbone

    b = PoolBackbone(2)
    x = torch.zeros(1, 2, 40, 40)
    x[0, 0, 16:20, 16:20] = 1.0  # one 4 x 4 block = output pixel (4, 4) at stride 4
    f = b(x)[0]
    assert f.shape == (2 * 2 * 3, 10, 10)
    assert float(f[0, 4, 4]) == pytest.approx(1.0) and float(f[0, 4, 5]) == 0.0   # 4 px box
    # 8 px box around output (4, 5) spans columns 18..25: half the block
    assert float(f[2, 4, 4]) == pytest.approx(16 / 64) and float(f[2, 4, 5]) == pytest.approx(8 / 64)
    assert float(f[4, 4, 4]) == pytest.approx(16 / 256)                           # 16 px box
    assert float(f[6, 4, 4]) == pytest.approx(math.log(1.01))                     # log features


# -- training, model file, the registered retriever --------------------------------------------
def test_training_decreases_the_loss_and_the_model_file_serves_the_retriever(tmp_path):
    from bevclassic.learned.train import TrainConfig, evaluate, train

    ds = _dataset(tmp_path / "train", seed=1, n=8)
    cfg = TrainConfig(model=SMALL, epochs=15, batch_size=8, lr=1e-2, windows_per_sample=1,
                      augment=False, sigma_d=30.0)
    history = []
    result = train(ds, config=cfg, on_epoch=history.append)
    losses = [h["loss"] for h in history]
    assert len(losses) == 15
    assert losses[-1] < 0.85 * losses[0], losses

    path = tmp_path / "model.pt"
    save_model(path, result.model, meta={"note": "test"})
    again = load_model(path)
    assert again.meta == {"note": "test"}
    assert again.cfg == SMALL

    r = registry.create("retriever", "learned", {"model": str(path), "candidates": 5})
    s = ds.samples[0]
    window, grid = ds.load_window(s)
    index = r.prepare(window, grid)
    out = r.retrieve(ds.load_query(s), index)
    assert out.ok and len(out.candidates) == 5
    assert out.cell_scores.shape == (4, 4)
    assert float(out.cell_scores.sum()) == pytest.approx(1.0, rel=1e-5)
    scores = [c.score for c in out.candidates]
    assert scores == sorted(scores, reverse=True)
    assert out.best.cell == tuple(np.unravel_index(np.argmax(out.debug["logits"]), (4, 4)))
    assert 0.0 <= out.margin <= 1.0
    # the retriever computes exactly what the training code scores
    with torch.no_grad():
        x_q = torch.from_numpy(ldata.query_input(ds.load_query(s), CLASSES, resolution=4.0, size_m=40.0))
        x_m = torch.from_numpy(ldata.map_input(window, CLASSES, resolution=4.0))
        direct = result.model(x_q[None], x_m[None])[0].numpy().reshape(4, 4)
    np.testing.assert_allclose(out.debug["logits"], direct, rtol=1e-4, atol=1e-5)
    assert evaluate(again, ds)["n"] == 8

    empty = BEVRaster(np.zeros((len(CLASSES), 40, 40), np.float32), CLASSES, EgoFrame.square(40.0, 1.0),
                      np.zeros((40, 40), bool))
    failed = r.retrieve(empty, index)
    assert not failed.ok and "no valid pixels" in failed.reason

    wrong_grid = SearchGrid(grid.window, 10)
    with pytest.raises(InputError, match="grid_cells"):
        r.prepare(window, wrong_grid)


def test_learned_retriever_config_errors_name_what_is_missing(tmp_path):
    with pytest.raises(ConfigError, match="needs option 'model'.*train-retriever"):
        registry.create("retriever", "learned", {})
    with pytest.raises(InputError, match="model file not found") as e:
        registry.create("retriever", "learned", {"model": str(tmp_path / "nope.pt")})
    assert "nope.pt" in str(e.value)
    bogus = tmp_path / "bogus.pt"
    torch.save({"hello": 1}, bogus)
    with pytest.raises(InputError, match="not a bevclassic learned-retriever model"):
        registry.create("retriever", "learned", {"model": str(bogus)})
    with pytest.raises(ConfigError, match="unknown key 'modle'"):
        registry.create("retriever", "learned", {"modle": "x"})
    # a model file whose weights no longer fit the architecture names the file
    good = tmp_path / "good.pt"
    save_model(good, CrossAttentionRetriever(SMALL, CLASSES))
    ckpt = torch.load(good, weights_only=True)
    ckpt["state_dict"]["head.weight"] = torch.zeros(16, 3)
    torch.save(ckpt, tmp_path / "old.pt")
    with pytest.raises(InputError, match="old.pt.*do not fit this version's architecture"):
        registry.create("retriever", "learned", {"model": str(tmp_path / "old.pt")})


# -- DINOv2 backbone from a local checkpoint ----------------------------------------------------
def test_dinov2_backbone_loads_a_local_checkpoint_and_is_not_copied_into_the_model(tmp_path):
    from bevclassic.learned.dinov2 import DinoV2, load_dinov2

    torch.manual_seed(0)
    vit = DinoV2(dim=64, depth=2, heads=1, mlp_hidden=128, pos_grid=4).eval()
    with torch.no_grad():
        for p in vit.parameters():
            p.normal_(0, 0.05)
    ckpt = tmp_path / "dinov2_tiny.pth"
    torch.save(vit.state_dict(), ckpt)
    loaded = load_dinov2(ckpt)
    assert len(loaded.blocks) == 2 and loaded.blocks[0].attn.heads == 1  # heads = dim / 64
    x = torch.randn(1, 3, 70, 42)
    with torch.no_grad():
        np.testing.assert_allclose(loaded(x).numpy(), vit(x).numpy(), rtol=1e-5, atol=1e-6)
    assert loaded(x).shape == (1, 64, 5, 3)

    with pytest.raises(InputError, match="checkpoint not found.*nothing is downloaded"):
        load_dinov2(tmp_path / "missing.pth")
    torch.save({"foo": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(InputError, match="not a DINOv2"):
        load_dinov2(tmp_path / "other.pth")

    cfg = ModelConfig(backbone="dinov2", backbone_weights=str(ckpt), resolution=4.0, query_size_m=56.0,
                      dim=32, heads=8, cells=4)
    net = CrossAttentionRetriever(cfg, CLASSES).eval()
    assert not any(p.requires_grad for p in net.backbone.parameters())
    q = torch.zeros(1, len(CLASSES) + 1, 14, 14)
    m = torch.zeros(1, len(CLASSES) + 1, 50, 50)
    with torch.no_grad():
        logits = net(q, m)
    assert logits.shape == (1, 16)
    path = tmp_path / "dino_model.pt"
    save_model(path, net)
    saved = torch.load(path, weights_only=True)
    assert not any(k.startswith("backbone.") for k in saved["state_dict"])
    with torch.no_grad():
        np.testing.assert_allclose(load_model(path)(q, m).numpy(), logits.numpy(), rtol=1e-5, atol=1e-6)
    moved = tmp_path / "moved.pth"
    ckpt.rename(moved)
    with pytest.raises(InputError, match="checkpoint not found"):
        load_model(path)
    assert load_model(path, backbone_weights=str(moved)).cfg.backbone_weights == str(moved)


def test_train_retriever_cli_prints_the_loss_per_epoch_and_saves_a_usable_model(tmp_path, capsys):
    from bevclassic.cli import main

    _dataset(tmp_path / "train", seed=2, n=6)
    _dataset(tmp_path / "val", seed=3, n=4)
    model = tmp_path / "m.pt"
    code = main(["train-retriever", str(tmp_path / "train"), "--out", str(model), "--epochs", "2",
                 "--val", str(tmp_path / "val"), "--quiet", "--set", "model.resolution=4",
                 "--set", "model.query_size_m=40", "--set", "model.cells=4", "--set", "model.dim=32"])
    out = capsys.readouterr().out
    assert code == 0
    assert out.count("loss ") >= 2 and "epoch   2" in out and "val loss" in out
    assert f"--set retriever.options.model={model}" in out
    loaded = load_model(model)
    assert loaded.cfg.cells == 4 and len(loaded.meta["history"]) == 2
    assert main(["train-retriever", str(tmp_path / "train"), "--out", str(model), "--set", "model.dimm=3"]) == 2
    assert "unknown key 'dimm'" in capsys.readouterr().err


def test_eval_preset_learned_runs_a_trained_model_end_to_end(tmp_path, capsys):
    import json

    from bevclassic.cli import main
    from bevclassic.learned.train import TrainConfig, train

    ds = _dataset(tmp_path / "data", seed=4, n=3, res=0.5)
    result = train(ds, config=TrainConfig(model=SMALL, epochs=1, batch_size=4, windows_per_sample=1))
    model = tmp_path / "m.pt"
    save_model(model, result.model)
    run = tmp_path / "run"
    code = main(["eval", str(tmp_path / "data"), "--out", str(run), "--preset", "learned", "--quiet",
                 "--no-plots", "--set", f"retriever.options.model={model}", "--set", "retriever.options.threads=1"])
    assert code == 0, capsys.readouterr().err
    preds = [json.loads(line) for line in (run / "predictions.jsonl").read_text().splitlines()]
    assert len(preds) == 3
    # every prediction's cell is the learned retriever's top cell for that sample
    r = registry.create("retriever", "learned", {"model": str(model)})
    for p in preds:
        s = ds[p["id"]]
        window, grid = ds.load_window(s)
        assert tuple(p["cell"]) == r.retrieve(ds.load_query(s), r.prepare(window, grid)).best.cell
