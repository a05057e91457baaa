"""A simple reference pipeline beside ``fast``, on the same samples, in one run -> eval/results/reference.md.

Issue #18 measures ``fast`` against "a simple reference implementation of the same pipeline
(pyramid coarse, then correlation refined locally from the coarse pose, one thread)", and
issue #14 against its accuracy; that implementation is not in the repository. This is one
written to that description, from OpenCV's ``matchTemplate`` and nothing of bevclassic's
search (bevclassic only reads the dataset and converts pixels to metres):

* the query is turned to each heading and placed north-up on a canvas around the ego
  origin; its unobserved pixels are the template's mask;
* score = the mean of two masked NCCs (``TM_CCOEFF_NORMED``): the area classes
  (drivable_area, walkway, carpark_area) and the marking classes (ped_crossing,
  stop_line, divider), each a 3-channel image (OpenCV's limit is 4); a group the query
  did not see is left out;
* the query and the window are block-averaged to each level's resolution (``bevclassic.raster.downsample``)
  before the query is turned;
* coarse: the whole window at 4 m/px, every 10 deg; the best 8 placements at least 20 m apart
  are re-scored at 2 m/px over +-8 m and +-10 deg, and the best one's cell is the retrieval answer;
* fine, locally from the coarse pose: 1 m/px over +-8 m and +-10 deg (2.5 deg steps), then
  0.5 m/px over +-1.5 m and +-1.5 deg (0.5 deg steps), a parabola through the peak in x and y.

The window is padded with empty map by half the query's diagonal, so a vehicle near the window's
edge can be placed; the padding reads as "no class here", as a map without data would.

Both pipelines run in this process, one core (OpenCV and BLAS single-threaded), CPU time
(``time.process_time``), alternating in chunks of ``--chunk`` samples so load drift hits both.
The tables are the paper's metrics (``bevclassic.metrics``) of each pipeline's predictions and
the per-query CPU ratio ``fast / reference``, median over the samples. The reference writes no
p_2m.

Usage::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python eval/reference_pipeline.py DATASET [DATASET ...] \\
        --limit 40 --out eval/results/reference.md
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
GROUPS = (("drivable_area", "walkway", "carpark_area"), ("ped_crossing", "stop_line", "divider"))
#: weight of each group in the score (the markings at half or a quarter, or twice, placed no more of tuning seed 1's
#: first ten noisy queries)
GROUP_WEIGHTS = (1.0, 1.0)
COARSE_RES_M, COARSE_STEP_DEG = 4.0, 10.0
#: the best distinct coarse placements (at least this far apart) re-scored at 2 m, +-8 m, +-10 deg
COARSE_PEAKS, COARSE_PEAK_SPACING_M = 8, 20.0
COARSE_REFINE = (2.0, 8.0, 10.0, 2.5)
#: (resolution m/px, +- position m, +- heading deg, heading step deg) of the local refinements
FINE = ((1.0, 8.0, 10.0, 2.5), (0.5, 1.5, 1.5, 0.5))


def _block_means(layers: np.ndarray, factor: int) -> np.ndarray:
    """(C, H, W) -> means over ``factor`` x ``factor`` blocks, H and W cut to multiples of it
    (:func:`bevclassic.raster.downsample`)."""
    from bevclassic.raster import downsample

    h, w = (n // factor * factor for n in layers.shape[-2:])
    return downsample(layers[..., :h, :w], factor)


class _Window:
    """The window's two class groups at one resolution, as HxWx3 float32 images, padded with empty map beyond the
    window's edge; ``around`` ((x, y, half-width m)) keeps only that square of it (cut to the window)."""

    def __init__(self, window, res: float, pad_m: float, around: tuple[float, float, float] | None = None):
        from bevclassic.geometry import MapFrame

        f = window.frame
        factor = max(1, int(round(res / f.resolution)))
        x0, y0, x1, y1 = f.bounds
        rows, cols = f.shape[0] // factor, f.shape[1] // factor  # whole pixels of ``res`` from the north-west corner
        r0, r1, c0, c1 = 0, rows, 0, cols
        if around is not None:
            x, y, half = around
            c0, c1 = max(0, math.floor((x - half - x0) / res)), min(cols, math.ceil((x + half - x0) / res))
            r0, r1 = max(0, math.floor((y1 - y - half) / res)), min(rows, math.ceil((y1 - y + half) / res))
        lay = _block_means(window.layers[:, r0 * factor:r1 * factor, c0 * factor:c1 * factor], factor)
        self.pad = int(math.ceil(pad_m / res))
        p = self.pad * res
        self.frame = MapFrame((x0 + c0 * res - p, y1 - r1 * res - p, x0 + c1 * res + p, y1 - r0 * res + p), res)
        self.images = _group_images(lay, window.classes, pad=self.pad)


def _group_images(layers: np.ndarray, classes, pad: int = 0) -> list[np.ndarray]:
    """(C, H, W) layers of ``classes`` -> one (H + 2 pad) x (W + 2 pad) x 3 float32 image per class group
    (``GROUPS``), ``pad`` pixels of nothing around; a class the layers lack is left empty."""
    idx = {c: i for i, c in enumerate(classes)}
    h, w = layers.shape[1:]
    images = []
    for group in GROUPS:
        img = np.zeros((h + 2 * pad, w + 2 * pad, 3), np.float32)
        for k, c in enumerate(group):
            if c in idx:
                img[pad:pad + h, pad:pad + w, k] = layers[idx[c]]
        images.append(img)
    return images


class _Query:
    """The query's block means at each resolution, made once: a thin marking warped from 0.5 m to 4 m without
    them would show at some headings and vanish at others."""

    def __init__(self, query):
        self.query = query
        self.classes = query.classes
        self._at: dict[float, tuple] = {}

    def at(self, res: float):
        """(layers, valid fraction, EgoFrame) at ``res``."""
        from bevclassic.geometry import EgoFrame

        if res not in self._at:
            q = self.query
            factor = max(1, int(round(res / q.frame.resolution)))
            lay = _block_means(q.layers, factor)
            valid = _block_means(q.valid[None], factor)[0]
            self._at[res] = (lay, valid, EgoFrame(lay.shape[1:], q.frame.resolution * factor))
        return self._at[res]


def _template(query: _Query, yaw: float, res: float, size: int):
    """The query turned to ``yaw``, north-up, ego origin at the canvas centre: two HxWx3 group images and
    their masks (None for a group with nothing observed)."""
    from bevclassic.geometry import Pose2D, pixel_transform, warp_layers

    lay, valid, frame = query.at(res)
    dst = np.array([[1 / res, 0.0, size / 2], [0.0, -1 / res, size / 2], [0.0, 0.0, 1.0]])
    m = pixel_transform(dst, Pose2D(0.0, 0.0, yaw), frame.pixel_from_ego())
    lay = warp_layers(lay, m, (size, size))
    valid = warp_layers(valid, m, (size, size)) > 0.5
    mask = None  # the same for every group: made once
    out = []
    for img in _group_images(lay * valid, query.classes):
        seen = img[valid].max(axis=0) > 0 if valid.any() else np.zeros(3, bool)
        if not seen.any():
            out.append(None)
            continue
        if mask is None:
            mask = np.repeat(valid[..., None], 3, axis=2).astype(np.float32)
        out.append((img, mask))
    return out


def _scores(win: _Window, tmpl, region: tuple[slice, slice] | None = None) -> np.ndarray:
    """Weighted mean (``GROUP_WEIGHTS``) masked NCC of the groups at every placement of ``tmpl`` in ``win`` (or in a
    crop of it)."""
    import cv2

    acc, n = None, 0.0
    for img, t, wt in zip(win.images, tmpl, GROUP_WEIGHTS):
        if t is None or wt == 0:
            continue
        src = img if region is None else img[region]
        r = cv2.matchTemplate(src, t[0], cv2.TM_CCOEFF_NORMED, mask=t[1])
        r = wt * np.nan_to_num(r, nan=-1.0, posinf=-1.0, neginf=-1.0)
        acc = r if acc is None else acc + r
        n += wt
    return acc / max(n, 1e-9)


def _size(query, res: float) -> int:
    h, w = query.frame.shape
    diag = math.hypot(h, w) * query.frame.resolution
    return int(math.ceil(diag / res)) | 1


def refine_locally(query, window, pose):
    """The reference's fine stage from ``pose``: (Pose2D, last score)."""
    return _refine(_Query(query), window, pose, _pad_m(query))


def _pad_m(query) -> float:
    return math.hypot(*query.frame.extent_m) / 2 + 2 * COARSE_RES_M


def _refine(q: _Query, window, pose, pad_m: float):
    from bevclassic.geometry import Pose2D

    x, y, yaw_deg, score = pose.x, pose.y, math.degrees(pose.yaw), 0.0
    for res, reach_m, span_deg, step_deg in FINE:
        # only the map the local search can reach: the template's half-diagonal, the reach and a pixel of play
        around = (x, y, _size(q.query, res) * res / 2 + reach_m + 2 * res)
        score, x, y, yaw_deg = _local(q, _Window(window, res, pad_m, around), res, x, y, yaw_deg, reach_m, span_deg,
                                      step_deg)
    return Pose2D(float(x), float(y), math.radians(yaw_deg)), score


def localize_reference(query, window, grid):
    """(Pose2D, cell, coarse score) of ``query`` in ``window``: the reference pipeline."""
    from bevclassic.geometry import Pose2D

    pad_m = _pad_m(query)
    q = _Query(query)
    # coarse: the whole window, every heading; the best distinct placements re-scored at 2 m
    win = _Window(window, COARSE_RES_M, pad_m)
    size = _size(query, COARSE_RES_M)
    best_s, best_yaw = None, None
    for yaw_deg in np.arange(0.0, 360.0, COARSE_STEP_DEG):
        tmpl = _template(q, math.radians(yaw_deg), COARSE_RES_M, size)
        if all(t is None for t in tmpl):
            return None, None, 0.0
        s = _scores(win, tmpl)
        if best_s is None:
            best_s, best_yaw = s, np.full(s.shape, yaw_deg)
        else:
            better = s > best_s
            best_s, best_yaw = np.where(better, s, best_s), np.where(better, yaw_deg, best_yaw)
    x0, y0, x1, y1 = window.frame.bounds
    peaks = []
    flat = best_s.copy()
    sep = int(math.ceil(COARSE_PEAK_SPACING_M / COARSE_RES_M)) - 1  # the next peak at least the spacing away
    while len(peaks) < COARSE_PEAKS and np.isfinite(flat).any():
        i, j = np.unravel_index(int(np.argmax(flat)), flat.shape)
        x, y = win.frame.to_world(np.array([j + size / 2, i + size / 2]))
        # a vehicle position inside the window (the padding is not the map)
        peaks.append((min(max(x, x0), x1 - 1e-6), min(max(y, y0), y1 - 1e-6), float(best_yaw[i, j])))
        flat[max(i - sep, 0):i + sep + 1, max(j - sep, 0):j + sep + 1] = -np.inf
    res, reach_m, span_deg, step_deg = COARSE_REFINE
    win = _Window(window, res, pad_m)
    found = max((_local(q, win, res, x, y, yaw, reach_m, span_deg, step_deg) for x, y, yaw in peaks),
                key=lambda f: f[0])
    coarse_score, x, y, yaw_deg = found
    # the retrieval's answer is the cell of the coarse pose (fast's is its aligned candidate's cell, likewise)
    cell = grid.cell_of((min(max(x, x0), x1 - 1e-6), min(max(y, y0), y1 - 1e-6)))
    pose, _ = _refine(q, window, Pose2D(x, y, math.radians(yaw_deg)), pad_m)
    return pose, cell, coarse_score


def _local(query: _Query, win: _Window, res: float, x: float, y: float, yaw_deg: float, reach_m: float, span_deg: float,
           step_deg: float) -> tuple[float, float, float, float]:
    """(score, x, y, heading deg) of the best placement within +-reach_m and +-span_deg of (x, y, yaw_deg)."""
    from bevclassic.retrieval._common import peak_offset

    size = _size(query.query, res)
    r = int(math.ceil(reach_m / res))
    u, v = win.frame.to_pixel(np.array([x, y]))
    h, w = win.images[0].shape[:2]
    top = min(max(int(round(v - size / 2)) - r, 0), h - size - 2 * r)
    left = min(max(int(round(u - size / 2)) - r, 0), w - size - 2 * r)
    region = (slice(top, top + size + 2 * r), slice(left, left + size + 2 * r))
    found = (-np.inf, yaw_deg, None)
    for yd in yaw_deg + np.arange(-span_deg, span_deg + 1e-9, step_deg):
        s = _scores(win, _template(query, math.radians(yd), res, size), region)
        a, b = np.unravel_index(int(np.argmax(s)), s.shape)
        if s[a, b] > found[0]:
            found = (float(s[a, b]), float(yd), (s, a, b))
    score, yd, (s, a, b) = found
    da, db = peak_offset(s, a, b)
    x, y = win.frame.to_world(np.array([left + b + db + size / 2, top + a + da + size / 2]))
    return score, float(x), float(y), yd % 360.0


#: the folder of each pipeline's predictions under --predictions
SLUG = {"reference": "reference", "fast's coarse + reference fine": "fast_coarse_reference_fine", "fast": "fast"}


def _run_reference(ds, samples) -> tuple[dict, list[float]]:
    from bevclassic.predictions import Prediction

    preds, cpu = {}, []
    for s in samples:
        t = time.process_time()
        window, grid = ds.load_window(s)
        pose, cell, score = localize_reference(ds.load_query(s), window, grid)
        dt = time.process_time() - t
        cpu.append(dt)
        preds[s.id] = Prediction(s.id, cell, pose, score=score, ok=pose is not None, time_s=dt)
    return preds, cpu


def _run_fast(loc, ds, samples) -> tuple[dict, list[float], dict, list[float]]:
    """``fast``'s predictions and CPU, and those of its coarse stage followed by the reference's local
    refinement from the top candidate's pose (CPU: the prepare and retrieve stages + the refinement; the map
    index's one-time build is left out, as it is timed on the wall clock)."""
    from bevclassic.predictions import Prediction

    preds, cpu, hyb, chyb = {}, [], {}, []
    for s in samples:
        t = time.process_time()
        r = loc.localize_sample(ds, s)
        dt = time.process_time() - t
        cpu.append(dt)
        preds[s.id] = Prediction(s.id, r.cell, r.pose, score=float(r.confidence), ok=r.ok, time_s=dt,
                                 p_2m=r.p_2m)
        top = r.retrieval.candidates[0] if r.retrieval is not None and r.retrieval.candidates else None
        coarse_s = sum(r.timings.get(k, 0.0) for k in ("prepare", "retrieve"))
        t = time.process_time()
        if top is not None and top.pose is not None:
            window, _ = ds.load_window(s)
            pose, score = refine_locally(r.query if r.query is not None else ds.load_query(s), window, top.pose)
            ok = True
        else:
            pose, score, ok = None, 0.0, False
        chyb.append(coarse_s + time.process_time() - t)
        hyb[s.id] = Prediction(s.id, None if top is None else top.cell, pose, score=score, ok=ok, time_s=chyb[-1])
    return preds, cpu, hyb, chyb


def main(argv=None) -> int:
    sys.path.insert(0, str(REPO / "eval"))
    import _common

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("datasets", nargs="+", type=Path)
    ap.add_argument("--limit", type=int, default=40, help="first N samples of each dataset")
    ap.add_argument("--chunk", type=int, default=5, help="samples per turn of each pipeline")
    ap.add_argument("--out", type=Path, default=None, help="markdown report (default: stdout only)")
    ap.add_argument("--predictions", type=Path, default=None,
                    help="folder for each pipeline's predictions.jsonl per dataset")
    args = ap.parse_args(argv)
    _common.setup_process()
    from bevclassic import metrics
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.predictions import PredictionWriter
    from bevclassic.presets import resolve

    import types

    import bevclassic.localizer as L

    L.time = types.SimpleNamespace(perf_counter=time.process_time)  # fast's stage clock: CPU seconds, as here
    _, cfg = resolve("fast")
    loc = Localizer(cfg)
    rows, ratios_all, paired = [], [], []
    for d in args.datasets:
        ds = Dataset(d)
        samples = list(ds)[: args.limit]
        ref, fast, hyb, cref, cfast, chyb = {}, {}, {}, [], [], []
        for k in range(0, len(samples), args.chunk):
            part = samples[k:k + args.chunk]
            p, c = _run_reference(ds, part)
            ref.update(p)
            cref += c
            p, c, ph, ch = _run_fast(loc, ds, part)
            fast.update(p)
            cfast += c
            hyb.update(ph)
            chyb += ch
            print(f"[reference] {d.name}: {min(k + args.chunk, len(samples))}/{len(samples)}", file=sys.stderr,
                  flush=True)
        ratios = [f / r for f, r in zip(cfast, cref) if r > 0]
        ratios_all += ratios
        ids = [s.id for s in samples]
        scored = {}
        for name, preds, cpu in (("reference", ref, cref), ("fast's coarse + reference fine", hyb, chyb),
                                 ("fast", fast, cfast)):
            m, per = metrics.score(ds, preds, ids=ids)
            scored[name] = {p.id: p.error_m <= 1.0 for p in per}
            a = m["splits"]["overall"]
            rows.append((d.name, name, len(samples), 1000 * float(np.median(cpu)), 1000 * float(np.mean(cpu)),
                         a["top1x1"], a["top3x3"], a["recall_m"]["1"], a["recall_m"]["2"],
                         float(np.median(ratios)) if name == "fast" else None))
            if args.predictions:
                out = args.predictions / d.name / SLUG[name] / "predictions.jsonl"
                if out.exists():
                    out.unlink()
                with PredictionWriter(out) as w:
                    for sid in ids:
                        w.write(preds[sid])
        f, h = scored["fast"], scored["fast's coarse + reference fine"]
        # (a sample without a ground-truth pose is not scored)
        paired.append((d.name, sum(f.get(i, False) and not h.get(i, False) for i in ids),
                       sum(h.get(i, False) and not f.get(i, False) for i in ids)))
    from _common import Column, pct

    cols = ["dataset", "pipeline", "samples", Column("CPU ms (median)", fmt=".0f"), Column("CPU ms (mean)", fmt=".0f"),
            *(Column(t, fmt=pct) for t in ("top-1x1 %", "top-3x3 %", "R@1m %", "R@2m %")),
            "fast / reference (median of per-query ratios)"]
    table = _common.markdown_table(cols, rows)
    lines = _common.header("fast beside a simple reference pipeline", __file__, argv) + [
        "", *table, "",
        "Query by query, within 1 m: fast's fine stage against the reference's local refinement from the same "
        "coarse pose (fast's), won / lost:", "",
        *_common.markdown_table(["dataset", "within 1 m by fast only", "within 1 m by the local refinement only"],
                                paired), "",
        f"All samples: fast / reference CPU per query, median of the per-query ratios "
        f"{float(np.median(ratios_all)):.2f} ({len(ratios_all)} queries).", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
