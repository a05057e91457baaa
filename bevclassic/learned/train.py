"""Training and scoring of the learned retriever on datasets in format v1 (torch).

Every sample with a ``query`` and a ``pose`` is a training example. Each epoch draws
``windows_per_sample`` search windows per sample by the paper's rule (window centre =
truth + uniform offset up to ``max_offset_m``), gives the query a random heading and
the world a random rotation by a multiple of 90 degrees / mirror (``augment``), so the
network cannot learn where the truth sits in the window or which way is north.

The library does not print: pass ``progress`` (e.g. ``tqdm``), ``on_epoch`` and ``on_note`` to see
what happens.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .._optional import require
from ..config import check_options, option
from ..dataset import Dataset
from ..errors import DatasetError
from ..grid import SearchGrid
from ..geometry import MapFrame
from .data import (Example, augment, cell_targets, classes_problem, downsample_map, map_input, query_input,
                   random_window)

torch = require("torch")

from .nets import CrossAttentionRetriever, ModelConfig, count_parameters, retrieval_loss  # noqa: E402

__all__ = ["TrainConfig", "TrainResult", "TrainingSet", "train", "evaluate", "MAX_OFFSET_M"]

#: the largest ``max_offset_m``: half a 20 km window (the paper's is 200 m for 500 m windows); 1e9 trained, every
#: random window clamped to a map corner, left the truth out and was replaced by the sample's own, without a word
MAX_OFFSET_M = 10_000.0


@dataclass(frozen=True)
class TrainConfig:
    """Options of :func:`train`.

    Attributes
    ----------
    model : the architecture (see :class:`~bevclassic.learned.nets.ModelConfig`)
    epochs, batch_size, lr, weight_decay : AdamW optimisation
    lambda_ce : weight of the soft-target cross-entropy term of the paper's loss
    sigma_d : metres, width of the Gaussian soft target over cell centres
    windows_per_sample : random search windows drawn per sample and epoch
    max_offset_m : the truth's offset from the window centre, per axis (paper: 200 m), at most
        :data:`MAX_OFFSET_M`; a draw further than half its window's edge leaves the truth out and is replaced
        by the sample's own window (said by :func:`train`: :meth:`TrainingSet.max_offset_note`)
    augment : random query heading and world rotation / mirror
    seed : data order and augmentation seed
    device : torch device to train on ("cpu", "cuda", ...)
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 10
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    lambda_ce: float = 1.0
    sigma_d: float = 25.0
    windows_per_sample: int = 4
    max_offset_m: float = option(200.0, ge=0, le=MAX_OFFSET_M)
    augment: bool = True
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self):
        # ranges by the option names' convention (lr > 0, epochs/batch_size >= 1 ...), also for a
        # TrainConfig built in code rather than from a mapping
        check_options(self, "TrainConfig")


@dataclass
class TrainResult:
    """The trained model and what happened.

    Attributes
    ----------
    model : CrossAttentionRetriever (eval mode)
    history : one dict per epoch: epoch, loss (mean training loss), seconds, and
        val_loss / val_top1 / val_top3x3 when a validation set was given.
    notes : what the run did otherwise than its options say (each also passed to ``train``'s ``on_note``)
    """

    model: CrossAttentionRetriever
    history: list[dict]
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class _Item:
    sample_id: str
    line: int | None  # of the sample in its samples.jsonl
    map_key: tuple[str, str]
    query: np.ndarray
    xy: tuple[float, float]
    window: tuple[float, float, float, float]
    cells: int | tuple[int, int]


class TrainingSet:
    """The training examples of a dataset at the model's input resolution.

    Maps are block-averaged once; queries are prepared once; windows are cut from the
    prepared maps, so drawing many windows per sample is cheap.
    """

    def __init__(self, datasets: Dataset | Sequence[Dataset], cfg: ModelConfig, classes=None):
        datasets = [datasets] if isinstance(datasets, Dataset) else list(datasets)
        if not datasets:
            raise ValueError("no training dataset given")
        self.cfg = cfg
        self.classes = tuple(classes or datasets[0].classes)
        self.maps: dict[tuple[str, str], tuple[np.ndarray, MapFrame]] = {}
        self.items: list[_Item] = []
        for dataset in datasets:
            path = dataset.root / "samples.jsonl"
            _check_classes(dataset, self.classes)
            for s in dataset:
                if s.pose is None or s.query is None:
                    continue
                _check_grid(dataset, dataset.grid(s), cfg)
                key = (str(dataset.root), s.map)
                if key not in self.maps:
                    m = dataset.load_map(s.map, sample=s).with_classes(self.classes)
                    self.maps[key] = downsample_map(m, cfg.resolution)
                q = query_input(dataset.load_query(s), self.classes, resolution=cfg.resolution,
                                size_m=cfg.query_size_m)
                win = dataset.window_bounds(s)
                if not SearchGrid(win, cfg.cells).contains(s.pose.xy):
                    raise DatasetError("the true pose lies outside the sample's window", file=path,
                                       line=s.line, key="pose")
                self.items.append(_Item(s.id, s.line, key, q, (s.pose.x, s.pose.y), win, cfg.cells))
        if not self.items:
            raise DatasetError("no sample has both 'query' and 'pose': nothing to train on",
                               file=datasets[0].root / "samples.jsonl")

    def __len__(self) -> int:
        return len(self.items)

    def max_offset_note(self, max_offset_m: float) -> str | None:
        """What ``max_offset_m`` does to the smallest training window, when it is not below half its edge (else None).

        A window centred more than half its edge from the truth does not hold it: such a draw is replaced by the
        sample's own window, so fewer random windows are trained on than ``windows_per_sample`` says
        (:func:`~bevclassic.synth.search_window.perturbed_window` refuses such an offset outright).
        """
        def half_edge(item: _Item) -> float:
            return min(item.window[2] - item.window[0], item.window[3] - item.window[1]) / 2

        smallest = min(self.items, key=half_edge)  # the first of equals: the earliest sample
        half = half_edge(smallest)
        if max_offset_m < half:
            return None
        return (f"max_offset_m {max_offset_m:g} is not below half the smallest training window's edge, {half:g} m "
                f"(sample {smallest.sample_id}, {Path(smallest.map_key[0]) / 'samples.jsonl'}:{smallest.line}): a "
                f"random window drawn further from the truth does not hold it and is replaced by the sample's own "
                f"window")

    def example(self, item: _Item, window) -> Example | None:
        stack, frame = self.maps[item.map_key]
        rs, cs, crop = frame.crop_slices(_clip(window, frame))
        grid = SearchGrid(crop.bounds, item.cells)
        if not grid.contains(item.xy):
            return None
        cell, d2 = cell_targets(grid, item.xy)
        return Example(item.query, stack[:, rs, cs], cell, d2)

    def draw(self, rng: np.random.Generator, *, windows_per_sample: int, max_offset_m: float
             ) -> list[tuple[_Item, tuple[float, float, float, float]]]:
        """One epoch of (sample, window) pairs, shuffled; :meth:`example` makes each one."""
        out = []
        for item in self.items:
            frame = self.maps[item.map_key][1]
            size = (item.window[2] - item.window[0], item.window[3] - item.window[1])
            for j in range(windows_per_sample):
                win = None if j == 0 else random_window(item.xy, rng, frame=frame, size_m=size,
                                                        max_offset_m=max_offset_m)
                out.append((item, win if win is not None else item.window))
        order = rng.permutation(len(out))
        return [out[i] for i in order]

    def batch(self, pairs, rng: np.random.Generator, *, augment_: bool) -> list[Example]:
        """Examples of some (sample, window) pairs, augmented when ``augment_``."""
        out = []
        for item, win in pairs:
            ex = self.example(item, win)
            if ex is not None:
                out.append(augment(ex, rng) if augment_ else ex)
        return out


def _check_grid(dataset: Dataset, grid: SearchGrid, cfg: ModelConfig) -> None:
    if grid.shape != cfg.grid_shape:
        raise DatasetError(f"dataset grid {grid.rows} x {grid.cols} cells != model cells "
                           f"{cfg.grid_shape[0]} x {cfg.grid_shape[1]}", file=dataset.root / "dataset.json",
                           key="grid_cells")


def _check_classes(dataset: Dataset, model_classes) -> None:
    problem = classes_problem(model_classes, dataset.classes)
    if problem:
        raise DatasetError(problem, file=dataset.root / "dataset.json", key="classes")


def _clip(window, frame: MapFrame):
    b = frame.bounds
    return (max(window[0], b[0]), max(window[1], b[1]), min(window[2], b[2]), min(window[3], b[3]))


def _batches(examples: list, size: int) -> Iterable[list]:
    for i in range(0, len(examples), size):
        yield examples[i:i + size]


def _batch_loss(model, batch: list[Example], *, lambda_ce: float, sigma_d: float, device: str = "cpu"):
    """Mean loss over a batch; examples of different map shapes are stacked separately."""
    groups: dict[tuple, list[Example]] = {}
    for ex in batch:
        groups.setdefault(ex.map.shape, []).append(ex)
    total, logits_all = 0.0, []
    for exs in groups.values():
        q = torch.from_numpy(np.stack([e.query for e in exs])).to(device)
        m = torch.from_numpy(np.stack([e.map for e in exs])).to(device)
        cols = exs[0].dist2.shape[1]
        tgt = torch.tensor([e.cell[0] * cols + e.cell[1] for e in exs], device=device)
        d2 = torch.from_numpy(np.stack([e.dist2.reshape(-1) for e in exs])).to(device)
        logits = model(q, m)
        total = total + retrieval_loss(logits, tgt, d2, lambda_ce=lambda_ce, sigma_d=sigma_d) * len(exs)
        logits_all.append((logits.detach().cpu(), tgt.cpu()))
    return total / len(batch), logits_all


def train(dataset: Dataset | Sequence[Dataset], *, config: TrainConfig = TrainConfig(), val: Dataset | None = None,
          progress: Callable | None = None, on_epoch: Callable[[dict], None] | None = None,
          max_steps: int | None = None,
          checkpoint: Callable[[CrossAttentionRetriever, list[dict]], None] | None = None,
          on_note: Callable[[str], None] | None = None) -> TrainResult:
    """Train a :class:`CrossAttentionRetriever` on ``dataset``.

    Parameters
    ----------
    dataset : one or several datasets of training samples (each needs ``query`` and ``pose``).
    config : TrainConfig
    val : optional held-out dataset scored after every epoch (top-1x1, top-3x3, loss).
    progress : wraps each epoch's batch iterable, e.g. ``functools.partial(tqdm, desc=...)``;
        called as ``progress(iterable, total=n_batches, desc="epoch i")``.
    on_epoch : called with each epoch's history dict.
    max_steps : stop after this many optimiser steps in total (for tests).
    checkpoint : called after each epoch with the model and the history so far (e.g. to save it, so
        that an interrupted run keeps its finished epochs).
    on_note : called, before the first epoch, with each note of :attr:`TrainResult.notes` (e.g. an offset
        ``max_offset_m`` that leaves random windows without their truth).
    """
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 (or None), got {max_steps}")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    data = TrainingSet(dataset, config.model)
    note = data.max_offset_note(config.max_offset_m)
    notes = [note] if note else []
    if on_note is not None:
        for note in notes:
            on_note(note)
    model = CrossAttentionRetriever(config.model, data.classes).to(config.device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    per_epoch = math.ceil(len(data) * config.windows_per_sample / config.batch_size)
    total_steps = config.epochs * per_epoch if max_steps is None else min(max_steps, config.epochs * per_epoch)
    warm = max(1, total_steps // 20)

    def lr_factor(step: int) -> float:
        # short linear warm-up, then cosine decay to 5 % of the peak
        if step < warm:
            return (step + 1) / warm
        t = (step - warm) / max(1, total_steps - warm)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    history: list[dict] = []
    steps = 0
    trainable, total = count_parameters(model)
    for epoch in range(1, config.epochs + 1):
        t0 = time.perf_counter()
        model.train()
        pairs = data.draw(rng, windows_per_sample=config.windows_per_sample,
                          max_offset_m=config.max_offset_m)
        batches = list(_batches(pairs, config.batch_size))
        it = progress(batches, total=len(batches), desc=f"epoch {epoch}") if progress else batches
        losses, hits1, hits3, seen = [], 0, 0, 0
        for batch in it:
            if steps >= total_steps:
                break
            batch = data.batch(batch, rng, augment_=config.augment)
            if not batch:
                continue
            loss, outs = _batch_loss(model, batch, lambda_ce=config.lambda_ce, sigma_d=config.sigma_d,
                                     device=config.device)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            steps += 1
            losses.append(float(loss.detach()) * len(batch))
            seen += len(batch)
            for logits, tgt in outs:
                pred = logits.argmax(1)
                hits1 += int((pred == tgt).sum())
                hits3 += _hits3x3(pred, tgt, config.model.grid_shape[1])
        rec = {"epoch": epoch, "loss": sum(losses) / max(1, seen), "train_top1": hits1 / max(1, seen),
               "train_top3x3": hits3 / max(1, seen), "examples": seen, "steps": steps,
               "seconds": time.perf_counter() - t0, "trainable_parameters": trainable,
               "parameters": total}
        if val is not None:
            rec.update({f"val_{k}": v for k, v in evaluate(model, val, config=config).items()
                        if k in ("loss", "top1", "top3x3", "chance_top3x3", "centre_top3x3")})
        history.append(rec)
        if on_epoch is not None:
            on_epoch(rec)
        if checkpoint is not None:
            checkpoint(model, history)
        if steps >= total_steps:
            break
    model.eval()
    return TrainResult(model.cpu(), history, notes)


def evaluate(model: CrossAttentionRetriever, dataset: Dataset, *, config: TrainConfig | None = None,
             batch_size: int = 16, limit: int | None = None) -> dict:
    """Score a model on every sample's own window and query (no augmentation).

    Returns
    -------
    dict with n, top1 (top-1x1 accuracy), top3x3, chance_top3x3 (what a uniformly
    random cell would score on these samples), centre_top3x3 (what always answering the
    cell holding the window centre scores: the windows are drawn around the truth, so
    this prior beats uniform chance), loss, and ms_per_query (process time of the query
    half, the map half being shared per window).
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    lam = config.lambda_ce if config else 1.0
    sig = config.sigma_d if config else 25.0
    cfg = model.cfg
    _check_classes(dataset, model.classes)
    model.eval()
    device = next(model.parameters()).device
    rows = []
    for s in dataset:
        if s.pose is None or s.query is None:
            continue
        window, grid = dataset.load_window(s)
        _check_grid(dataset, grid, cfg)
        cell, d2 = cell_targets(grid, s.pose.xy)
        rows.append(Example(query_input(dataset.load_query(s), model.classes, resolution=cfg.resolution,
                                        size_m=cfg.query_size_m),
                            map_input(window, model.classes, resolution=cfg.resolution), cell, d2))
        if limit is not None and len(rows) >= limit:
            break
    if not rows:
        raise DatasetError("no sample has both 'query' and 'pose'", file=dataset.root / "samples.jsonl")
    n_rows, n_cols = cfg.grid_shape
    hit1 = hit3 = 0
    chance = 0.0
    centre_hits = 0
    loss_sum = 0.0
    q_time = 0.0
    with torch.inference_mode():
        for batch in _batches(rows, batch_size):
            groups: dict[tuple, list[Example]] = {}
            for ex in batch:
                groups.setdefault(ex.map.shape, []).append(ex)
            for exs in groups.values():
                grid_tok = model.encode_map(torch.from_numpy(np.stack([e.map for e in exs])).to(device))
                t0 = time.process_time()
                logits = model.score(torch.from_numpy(np.stack([e.query for e in exs])).to(device),
                                     grid_tok).cpu()
                q_time += time.process_time() - t0
                tgt = torch.tensor([e.cell[0] * n_cols + e.cell[1] for e in exs])
                d2 = torch.from_numpy(np.stack([e.dist2.reshape(-1) for e in exs]))
                loss_sum += float(retrieval_loss(logits, tgt, d2, lambda_ce=lam, sigma_d=sig)) * len(exs)
                pred = logits.argmax(1)
                hit1 += int((pred == tgt).sum())
                hit3 += _hits3x3(pred, tgt, n_cols)
                for e in exs:
                    r, c = e.cell
                    chance += ((min(n_rows, r + 2) - max(0, r - 1)) * (min(n_cols, c + 2) - max(0, c - 1))
                               / (n_rows * n_cols))
                    centre_hits += abs(r - n_rows // 2) <= 1 and abs(c - n_cols // 2) <= 1
    k = len(rows)
    return {"n": k, "top1": hit1 / k, "top3x3": hit3 / k, "chance_top3x3": chance / k,
            "centre_top3x3": centre_hits / k, "loss": loss_sum / k, "ms_per_query": 1000 * q_time / k}


def _hits3x3(pred, tgt, cols: int) -> int:
    """How many flat cell indices (row-major, ``cols`` per row) lie in the target's 3x3 block."""
    return int(((pred // cols - tgt // cols).abs().le(1) & (pred % cols - tgt % cols).abs().le(1)).sum())
