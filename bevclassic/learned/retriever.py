"""Retriever ``learned``: the paper's cross-attention coarse stage, as a registered plugin.

Importing this module is cheap (no torch); building a :class:`LearnedRetriever`
needs torch (``pip install 'bevclassic[learned]'``) and a model file written by
``bevclassic train-retriever``.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .._optional import require
from ..config import option
from ..errors import ConfigError, InputError
from ..grid import SearchGrid
from ..raster import BEVRaster, MapRaster
from ..registry import register
from ..retrieval._common import margin_of
from ..stages import Candidate, Retrieval

#: most torch CPU threads (here and ``train-retriever --threads``): 10000 threads on 2 cores took one epoch
#: 76 s where 1 thread takes 0.05 s
MAX_THREADS = 256

__all__ = ["LearnedRetriever", "LearnedIndex"]


@dataclass(frozen=True, eq=False)
class LearnedIndex:
    """A prepared map window: its grid and the network's grid tokens.

    Attributes
    ----------
    grid : SearchGrid
    tokens : torch.Tensor, (1, rows * cols, D) float32, row-major from the north-west cell
    """

    grid: SearchGrid
    tokens: Any


@register("retriever", "learned")
class LearnedRetriever:
    """Cross-attention over a 10 x 10 grid of map tokens (BEVMapMatch), from a trained model file.

    ``cell_scores`` are softmax probabilities over the cells; candidates are ranked
    by logit and carry the cell centre only (``pose`` is None: the heading is left to
    the aligner's rotation search).
    """

    @dataclass(frozen=True)
    class Config:
        """Options.

        model : path of a model file from ``bevclassic train-retriever`` (required).
        backbone_weights : DINOv2 checkpoint path, overriding the one saved in the model
            (for a model trained on another machine); unused by the tiny backbone.
        device : torch device, "cpu" by default.
        candidates : how many ranked cells to return.
        threads : torch CPU threads while the retriever computes (0 = leave torch's own count).
        """

        model: str = ""
        backbone_weights: str = ""
        device: str = "cpu"
        candidates: int = 10
        threads: int = option(0, ge=0, le=MAX_THREADS)

    def __init__(self, config: "LearnedRetriever.Config"):
        self.config = config
        torch = require("torch")
        if not config.model:
            raise ConfigError("retriever 'learned' needs option 'model': the path of a model file "
                              "(train one with: bevclassic train-retriever DATASET --out MODEL)")
        if config.candidates < 1:
            raise ConfigError(f"retriever[learned].candidates must be >= 1, got {config.candidates}")
        from .nets import load_model

        self.model = load_model(config.model, backbone_weights=config.backbone_weights,
                                device=config.device)
        backbone = self.model.cfg.backbone
        if config.backbone_weights and backbone != "dinov2":  # a path nothing reads (even a missing one) ran
            raise ConfigError(f"retriever[learned].backbone_weights applies to a model of the dinov2 backbone; "
                              f"{config.model} has the {backbone} backbone, which has no weights file")
        self._torch = torch

    @property
    def classes(self) -> tuple[str, ...]:
        return self.model.classes

    @contextmanager
    def _threads(self):
        """torch's CPU threads set to ``threads`` while this retriever computes, the caller's count restored
        after: ``torch.set_num_threads`` is process-wide, and setting it once at construction changed the
        threads of the caller's own torch code (probe16). A pair of calls costs about 2 us."""
        n = self.config.threads
        before = self._torch.get_num_threads() if n > 0 else None
        if before is not None and before != n:
            self._torch.set_num_threads(n)
        try:
            yield
        finally:
            if before is not None and before != n:
                self._torch.set_num_threads(before)

    def _tensor(self, array: np.ndarray):
        return self._torch.from_numpy(np.ascontiguousarray(array))[None].to(self.config.device)

    def grid_problem(self, grid: SearchGrid) -> str | None:
        """Why the model cannot score ``grid`` (its cells are fixed when trained), or None. eval and ``validate
        --preset`` ask it of every sample before any work: each sample was an error row, the run all misses."""
        rows, cols = self.model.cfg.grid_shape
        if grid.shape == (rows, cols):
            return None
        return (f"the model predicts a {rows} x {cols} grid but the dataset asks for {grid.rows} x {grid.cols} "
                f"(grid_cells / cell_m)")

    def classes_problem(self, classes: Sequence[str]) -> str | None:
        """Why the model cannot read data of ``classes`` (it reads the classes it was trained on, by name), or
        None. eval and ``validate --preset`` ask it once before any work: each sample was an error row."""
        from .data import classes_problem

        return classes_problem(self.model.classes, classes, model=self.config.model)

    def prepare(self, window: MapRaster, grid: SearchGrid) -> LearnedIndex:
        """Grid tokens of one map window (computed once, reused for every query)."""
        from .data import classes_problem, map_input

        cfg = self.model.cfg
        problem = self.grid_problem(grid)
        if problem:
            raise InputError(problem, key="grid_cells")
        problem = classes_problem(self.model.classes, window.classes)
        if problem:
            raise InputError(problem, file=self.config.model, key="classes")
        x = map_input(window, self.model.classes, resolution=cfg.resolution)
        with self._threads(), self._torch.inference_mode():
            tokens = self.model.encode_map(self._tensor(x))
        return LearnedIndex(grid, tokens)

    def logits(self, query: BEVRaster, index: LearnedIndex) -> np.ndarray:
        """(rows, cols) float32 logits, row 0 north."""
        from .data import query_input

        cfg = self.model.cfg
        q = query_input(query, self.model.classes, resolution=cfg.resolution, size_m=cfg.query_size_m)
        with self._threads(), self._torch.inference_mode():
            out = self.model.score(self._tensor(q), index.tokens)
        return out[0].float().cpu().numpy().reshape(cfg.grid_shape)

    def retrieve(self, query: BEVRaster, index: LearnedIndex) -> Retrieval:
        grid = index.grid
        if not query.valid.any():
            return Retrieval.failed("query has no valid pixels", grid.shape)
        logits = self.logits(query, index)
        z = logits - logits.max()
        probs = np.exp(z) / np.exp(z).sum()
        order = np.argsort(-logits, axis=None, kind="stable")[: self.config.candidates]
        cands = tuple(Candidate((int(i // grid.cols), int(i % grid.cols)), float(probs.flat[i])) for i in order)
        best = cands[0].cell
        # the margin every retriever reports (Retrieval.margin), relative to the best cell's probability
        return Retrieval(cands, probs.astype(np.float64), margin_of(probs, best), True, "",
                         {"logits": logits})
