"""PNG plots of an eval run (matplotlib, imported lazily, Agg backend, no global style).

* ``error_cdf.png``: cumulative fraction of samples vs position error (failures never
  arrive, so the curve tops out at the success rate);
* ``error_hist.png``: histogram of position errors in 0-5 m;
* ``robustness.png``: median position error vs perturbation magnitude (distance of
  the truth from the window centre), the paper's robustness figure; failures count
  as infinite error, so a bin whose median is a failure is drawn at the top; samples searched
  over their whole map (no window, so no prior) are left out, and without a windowed one there is no plot;
* ``score_heatmaps.png``: the coarse stage's best score per grid cell for a few
  samples, with the true cell (green) and the predicted top-1 cell (red).

Where predictions carry ``p_2m`` (the integrity metrics):

* ``reliability.png``: the reliability diagram: fraction within 2 m against the mean
  ``p_2m`` in 10 equal-width bins (the diagonal is perfect calibration), with the
  count of samples per bin below;
* ``coverage_precision.png``: precision (within 2 m) against coverage as the ``p_2m``
  threshold sweeps, the format's thresholds 0.5 / 0.9 / 0.99 marked;
* ``hypotheses.png``: for the most instructive samples (sure and wrong first, then
  misses with hypotheses), the answer and its hypotheses around the truth, in metres,
  each labelled with its ``p_2m``.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .metrics import WITHIN_M, SampleScore
from .predictions import Prediction
from .report import number_text, pct

__all__ = ["write_plots", "error_cdf", "error_histogram", "robustness", "score_heatmaps",
           "reliability_diagram", "coverage_precision", "hypotheses_picture"]


def _pyplot():
    from ._optional import require

    mpl = require("matplotlib")
    mpl.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


#: an error (m) beyond which a plot draws at this distance: 1.5 x 1.15 of it stays a finite axis limit
_FAR_M = 1e300


def _save(fig, path: Path) -> Path:
    import io

    import matplotlib.pyplot as plt

    from ._io import atomic_write_bytes

    fig.tight_layout()
    buf = io.BytesIO()
    try:  # the format the path's suffix names, as savefig(path) chose it (an .svg was written as PNG bytes)
        fig.savefig(buf, format=Path(path).suffix.lstrip(".").lower() or "png", dpi=100)
    finally:
        plt.close(fig)
    # written whole or not at all, and an error names the picture (a full disk said only "File too large")
    atomic_write_bytes(path, buf.getvalue())
    return path


def error_cdf(path: Path, scores: Sequence[SampleScore]) -> Path | None:
    if not scores:  # no sample with a true pose (field data): empty axes said "n=0" in three pictures
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    n = len(scores)
    lo, hi = 0.05, 300.0
    err = np.sort([s.error_m for s in scores if math.isfinite(s.error_m)])
    if n and err.size:
        # from 0 at the left edge to the final fraction at the right one: a step curve ends at its last
        # error, so errors all alike (or all below the axis, 0 m on a log scale) drew nothing at all
        x = np.concatenate([[lo], np.clip(err, lo, hi), [hi]])
        y = np.concatenate([[0.0], np.arange(1, err.size + 1) / n, [err.size / n]])
        ax.step(x, y, where="post")
    else:  # the curve would lie on the axis, unseen: said
        ax.text(0.5, 0.5, f"no pose among the {n} samples", transform=ax.transAxes, ha="center", va="center")
    for d in (1, 2, 5, 10):
        ax.axvline(d, color="0.8", lw=0.8, zorder=0)
    ax.set_xscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(0, 1.04)  # a curve at 1.0 (every sample found) lay on the frame, unseen
    ax.set_xlabel("position error (m, log)")
    ax.set_ylabel("fraction of all samples")
    ax.set_title(f"error CDF (n={n})")
    return _save(fig, path)


def error_histogram(path: Path, scores: Sequence[SampleScore]) -> Path | None:
    if not scores:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    err = np.array([s.error_m for s in scores if math.isfinite(s.error_m) and s.error_m <= 5.0])
    ax.hist(err, bins=np.linspace(0, 5, 26), color="tab:blue")
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("samples")
    ax.set_title(f"errors in 0-5 m ({err.size} of {len(scores)} samples)")
    return _save(fig, path)


def robustness(path: Path, scores: Sequence[SampleScore], *, bins: int = 8) -> Path | None:
    # a sample searched over its whole map has no prior: its distance from the map's centre is no prior's error
    scores = [s for s in scores if s.windowed]
    if not scores:
        return None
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
        # another tool's pose at a sentinel such as 1.8e308 (DBL_MAX) is a finite error whose 1.5 x 1.15
        # overflowed: the axis limit was inf, a traceback after the run had been scored
        top = min(max(finite + [1.0]), _FAR_M) * 1.5
        ys = [min(m, top) if math.isfinite(m) else top for m in meds]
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
                r2.append(float(np.mean(err[sel] <= WITHIN_M)))
        ax2 = ax.twinx()
        ax2.plot(xs, r2, "s--", color="tab:orange", ms=4)
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("Recall@2 m (orange)")
    ax.set_xlabel("perturbation: truth distance from window centre (m)")
    ax.set_ylabel("median position error (m)")
    ax.set_title("robustness to the prior's error")
    return _save(fig, path)


def _score_grid(cells) -> np.ndarray | None:
    """A line's ``cell_scores`` as a (rows, cols) float array (NaN where null), or None when it is not a
    rectangle of numbers (another tool's line may use the key otherwise: a flat list, a string, which was a
    traceback after the run had been scored) or holds no finite score."""
    if not isinstance(cells, list) or not cells or not all(isinstance(r, list) and r for r in cells):
        return None
    if len({len(r) for r in cells}) != 1:
        return None
    if not all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for r in cells for v in r):
        return None
    grid = np.array([[np.nan if v is None else float(v) for v in r] for r in cells], float)
    grid[~np.isfinite(grid)] = np.nan
    # a query declined before retrieval scored no cell (all null): a blank grid beside a colour bar of -0.1-0.1
    return grid if np.isfinite(grid).any() else None


def score_heatmaps(path: Path, scores: Sequence[SampleScore], preds: Mapping[str, Prediction], *,
                   count: int = 4) -> Path | None:
    grids = {s.id: g for s in scores if s.id in preds
             and (g := _score_grid(preds[s.id].extra.get("cell_scores"))) is not None}
    have = [s for s in scores if s.id in grids]
    # show misses beside hits: a page of successes teaches nothing about failure modes
    misses = [s for s in have if not s.top1][:count // 2]
    chosen = sorted([s for s in have if s.top1][:count - len(misses)] + misses, key=have.index)
    if not chosen:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen), 3.4), squeeze=False)
    for ax, s in zip(axes[0], chosen):
        im = ax.imshow(grids[s.id], cmap="viridis")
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


def reliability_diagram(path: Path, scores: Sequence[SampleScore]) -> Path | None:
    from .metrics import ECE_BINS, integrity

    if not any(s.p_2m is not None for s in scores):
        return None
    it = integrity(scores)  # the same bins and ECE that metrics.json holds
    bins, ece, n_with_p = it["reliability"], it["ece"], it["n_with_p"]
    plt = _pyplot()
    fig, (ax, axn) = plt.subplots(2, 1, figsize=(4.6, 5.2), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    width = 1.0 / ECE_BINS
    full = [b for b in bins if b["n"]]
    ax.bar([b["lo"] for b in full], [b["hit_rate"] for b in full], width=width, align="edge",
           color="tab:blue", alpha=0.75, ec="k", lw=0.5, label="fraction within 2 m")
    ax.plot([b["mean_p"] for b in full], [b["hit_rate"] for b in full], "o", color="k", ms=3,
            label="bin mean p_2m")
    ax.plot([0, 1], [0, 1], "--", color="0.5", lw=1, label="perfect calibration")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_ylabel("fraction within 2 m")
    ax.set_title(f"reliability of p_2m (n={n_with_p}, ECE={ece:.3f})")
    ax.legend(fontsize=7, loc="upper left")
    axn.bar([b["lo"] for b in bins], [b["n"] for b in bins], width=width, align="edge", color="0.6",
            ec="k", lw=0.5)
    axn.set_yscale("symlog")
    axn.set_xlabel("p_2m")
    axn.set_ylabel("samples")
    return _save(fig, path)


def coverage_precision(path: Path, scores: Sequence[SampleScore]) -> Path | None:
    from .metrics import P_THRESHOLDS, coverage_precision_curve

    if not any(s.p_2m is not None for s in scores):
        return None
    ts, cov, prec = coverage_precision_curve(scores)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    ok = np.isfinite(prec)
    ax.step(cov[ok], prec[ok], where="post", color="tab:blue")
    for t, mk in zip(P_THRESHOLDS, ("o", "s", "^")):
        sel = ts >= t
        if sel.any() and np.isfinite(prec[sel][0]):
            i = int(np.argmax(sel))
            ax.plot(cov[i], prec[i], mk, color="tab:red", ms=6, label=f"p_2m >= {t:g}: "
                    f"coverage {pct(cov[i], 0)}, precision {pct(prec[i])}")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(max(0.0, float(np.nanmin(prec)) - 0.05) if ok.any() else 0, 1.01)
    ax.set_xlabel("coverage (fraction of all samples with p_2m >= t)")
    ax.set_ylabel("precision (within 2 m)")
    ax.set_title("precision vs coverage (p_2m threshold sweep)", fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="lower left")
    return _save(fig, path)


def _instructive(scores: Sequence[SampleScore], count: int) -> list[SampleScore]:
    """Sure-and-wrong samples first, then misses the hypotheses caught, then other ambiguous ones."""
    from .metrics import SURE_P

    cand = [s for s in scores if s.truth is not None and s.p_2m is not None and math.isfinite(s.pose_error_m)]
    def rank(s: SampleScore) -> int | None:
        if s.p_2m >= SURE_P and not s.within_2m:
            return 0
        if not s.within_2m and s.hypothesis_within_2m:
            return 1
        return 2 if s.hypotheses else None

    ranked = [(r, i) for i, s in enumerate(cand) if (r := rank(s)) is not None]
    return [cand[i] for _, i in sorted(ranked)[:count]]


#: hypotheses drawn per sample in ``hypotheses.png`` (the best ones)
HYPOTHESES_SHOWN = 10


def hypotheses_picture(path: Path, scores: Sequence[SampleScore], preds: Mapping[str, Prediction], *,
                       count: int = 4) -> Path | None:
    chosen = _instructive(scores, count)
    if not chosen:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.4 * len(chosen), 3.6), squeeze=False)
    for ax, s in zip(axes[0], chosen):
        t = s.truth
        pred = preds[s.id]
        # the best few (hypotheses come best first): another tool's line with 3000 of them took 9 s to draw, and
        # a picture of more labels than this reads as nothing
        shown = s.hypotheses[:HYPOTHESES_SHOWN]
        poses = [(pred.pose, pred.p_2m, "tab:red", "answer")] + [
            (h.pose, h.p_2m, "tab:orange", f"#{i + 1}") for i, h in enumerate(shown)]
        span = 10.0
        for pose, p, color, name in poses:
            # a pose at a sentinel such as DBL_MAX: drawn at the far edge (a span of 1.15 x 1.8e308 is inf)
            dx, dy = (min(max(d, -_FAR_M), _FAR_M) for d in (pose.x - t.x, pose.y - t.y))
            span = max(span, abs(dx) * 1.15, abs(dy) * 1.15)
            ax.arrow(dx, dy, 0.12 * span * math.cos(pose.yaw), 0.12 * span * math.sin(pose.yaw),
                     width=0.012 * span, color=color, length_includes_head=True)
            ax.annotate(f"{name} p={p:.2f}", (dx, dy), fontsize=7, color=color,
                        xytext=(3, 3), textcoords="offset points")
        ax.arrow(0, 0, 0.12 * span * math.cos(t.yaw), 0.12 * span * math.sin(t.yaw), width=0.012 * span,
                 color="tab:green", length_includes_head=True)
        ax.add_patch(plt.Circle((0, 0), 2.0, fill=False, ec="tab:green", lw=1, ls=":"))
        ax.set_xlim(-span, span)
        ax.set_ylim(-span, span)
        ax.set_aspect("equal")
        ax.set_xlabel("east of truth (m)", fontsize=7)
        ax.set_ylabel("north of truth (m)", fontsize=7)
        ax.tick_params(labelsize=7)
        more = f" (+{len(s.hypotheses) - len(shown)} more)" if len(s.hypotheses) > len(shown) else ""
        ax.set_title(f"{s.id}\nerror {number_text(s.pose_error_m, ' m', 1)}, p_2m {s.p_2m:.2f}{more}", fontsize=8)
    fig.suptitle("answer (red) and hypotheses (orange) around the truth (green, 2 m circle)", fontsize=9)
    return _save(fig, path)


#: every plot :func:`write_plots` may write: (file name, drawing function, whether it reads the
#: predictions too)
_PLOTS = (("error_cdf.png", error_cdf, False), ("error_hist.png", error_histogram, False),
          ("robustness.png", robustness, False), ("score_heatmaps.png", score_heatmaps, True),
          ("reliability.png", reliability_diagram, False), ("coverage_precision.png", coverage_precision, False),
          ("hypotheses.png", hypotheses_picture, True))
#: their file names (a run folder's plots that this call did not write are an earlier call's, of
#: other predictions: the eval removes them)
PLOT_FILES = tuple(name for name, _, _ in _PLOTS)


def write_plots(out: str | Path, scores: Sequence[SampleScore], preds: Mapping[str, Prediction]) -> list[Path]:
    """Write every plot of :data:`PLOT_FILES` into ``out`` (those with nothing to draw left out);
    returns the written paths."""
    out = Path(out)
    drawn = (draw(out / name, scores, preds) if with_preds else draw(out / name, scores)
             for name, draw, with_preds in _PLOTS)
    return [p for p in drawn if p is not None]
