"""PNG plots of an eval run (matplotlib, imported lazily, Agg backend, no global style).

* ``error_cdf.png``: cumulative fraction of samples vs position error (failures never
  arrive, so the curve tops out at the success rate);
* ``error_hist.png``: histogram of position errors in 0-5 m;
* ``robustness.png``: median position error vs perturbation magnitude (distance of
  the truth from the window centre), the paper's robustness figure; failures count
  as infinite error, so a bin whose median is a failure is drawn at the top;
* ``score_heatmaps.png``: the coarse stage's best score per grid cell for a few
  samples, with the true cell (green) and the predicted top-1 cell (red).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .dataset import Prediction
from .metrics import SampleScore

__all__ = ["write_plots", "error_cdf", "error_histogram", "robustness", "score_heatmaps"]


def _pyplot():
    from ._optional import require

    mpl = require("matplotlib")
    mpl.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def error_cdf(path: Path, scores: Sequence[SampleScore]) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    n = len(scores)
    err = np.sort([s.error_m for s in scores if math.isfinite(s.error_m)])
    if n and err.size:
        ax.step(err, np.arange(1, err.size + 1) / n, where="post")
    for d in (1, 2, 5, 10):
        ax.axvline(d, color="0.8", lw=0.8, zorder=0)
    ax.set_xscale("log")
    ax.set_xlim(0.05, 300)
    ax.set_ylim(0, 1)
    ax.set_xlabel("position error (m, log)")
    ax.set_ylabel("fraction of all samples")
    ax.set_title(f"error CDF (n={n})")
    return _save(fig, path)


def error_histogram(path: Path, scores: Sequence[SampleScore]) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    err = np.array([s.error_m for s in scores if math.isfinite(s.error_m) and s.error_m <= 5.0])
    ax.hist(err, bins=np.linspace(0, 5, 26), color="tab:blue")
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("samples")
    ax.set_title(f"errors in 0-5 m ({err.size} of {len(scores)} samples)")
    return _save(fig, path)


def robustness(path: Path, scores: Sequence[SampleScore], *, bins: int = 8) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    off = np.array([s.offset_m for s in scores])
    err = np.array([s.error_m for s in scores])
    if off.size:
        edges = np.linspace(0, max(off.max(), 1e-6), bins + 1)
        xs, meds, counts = [], [], []
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (off >= a) & (off <= b) if b == edges[-1] else (off >= a) & (off < b)
            if sel.any():
                xs.append((a + b) / 2)
                meds.append(float(np.median(err[sel])))
                counts.append(int(sel.sum()))
        finite = [m for m in meds if math.isfinite(m)]
        top = max(finite + [1.0]) * 1.5
        ys = [m if math.isfinite(m) else top for m in meds]
        ax.plot(xs, ys, "o-")
        for x, y, m, c in zip(xs, ys, meds, counts):
            ax.annotate(("fail" if not math.isfinite(m) else "") + f" n={c}", (x, y), fontsize=7,
                        textcoords="offset points", xytext=(0, 5), ha="center")
        ax.set_ylim(0, top * 1.15)
        # the median hides failures: the recall per bin shows them
        r2 = []
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (off >= a) & (off <= b) if b == edges[-1] else (off >= a) & (off < b)
            if sel.any():
                r2.append(float(np.mean(err[sel] <= 2.0)))
        ax2 = ax.twinx()
        ax2.plot(xs, r2, "s--", color="tab:orange", ms=4)
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("Recall@2 m (orange)")
    ax.set_xlabel("perturbation: truth distance from window centre (m)")
    ax.set_ylabel("median position error (m)")
    ax.set_title("robustness to the prior's error")
    return _save(fig, path)


def score_heatmaps(path: Path, scores: Sequence[SampleScore], preds: Mapping[str, Prediction], *,
                   count: int = 4) -> Path | None:
    have = [s for s in scores if s.id in preds and preds[s.id].extra.get("cell_scores")]
    # show misses beside hits: a page of successes teaches nothing about failure modes
    misses = [s for s in have if not s.top1][:count // 2]
    chosen = sorted([s for s in have if s.top1][:count - len(misses)] + misses, key=have.index)
    if not chosen:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen), 3.4), squeeze=False)
    for ax, s in zip(axes[0], chosen):
        grid = np.array([[np.nan if v is None else v for v in row] for row in preds[s.id].extra["cell_scores"]],
                        float)
        grid[~np.isfinite(grid)] = np.nan
        im = ax.imshow(grid, cmap="viridis")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        if s.true_cell is not None:
            ax.add_patch(plt.Rectangle((s.true_cell[1] - 0.5, s.true_cell[0] - 0.5), 1, 1, fill=False,
                                       ec="lime", lw=2))
        if s.cell is not None:
            ax.add_patch(plt.Rectangle((s.cell[1] - 0.45, s.cell[0] - 0.45), 0.9, 0.9, fill=False,
                                       ec="red", lw=1.5, ls="--"))
        ax.set_title(f"{s.id}\n{'top-1 hit' if s.top1 else 'top-1 miss'}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("top-1 score per cell (green: truth, red: predicted)", fontsize=9)
    return _save(fig, path)


def write_plots(out: str | Path, scores: Sequence[SampleScore], preds: Mapping[str, Prediction]) -> list[Path]:
    """Write every plot into ``out``; returns the written paths."""
    out = Path(out)
    paths = [error_cdf(out / "error_cdf.png", scores), error_histogram(out / "error_hist.png", scores),
             robustness(out / "robustness.png", scores)]
    hm = score_heatmaps(out / "score_heatmaps.png", scores, preds)
    if hm is not None:
        paths.append(hm)
    return paths
