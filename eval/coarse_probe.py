"""The coarse stage alone: top-1x1 / top-3x3 of retriever settings on the same queries, and where
each query it misses loses the truth.

The retrieval runs as eval runs it (:meth:`Localizer.window_index`: a view of the map's index), the
query as ``fast``'s segmenter makes it. Settings are retriever options (JSON), compared query by
query in one process; ``--misses`` describes the first setting's misses: the coarse pairs near the
truth, the refined hypotheses near it, the re-ranked places, and the rank of the truth's block among
the candidates. From the repository root::

    PYTHONPATH=. .venv/bin/python eval/coarse_probe.py T/clean_s1 T/noisy_s1 ... \\
        --variants '{}' '{"coarse_rotations": 48}' '{"final_places": 8}' --misses

It prints; nothing is written. Session 19's probes (``eval/results/fine_notes.md``) were made with it.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

from bevclassic.dataset import Dataset
from bevclassic.grid import SearchGrid
from bevclassic.localizer import Localizer, load_inputs
from bevclassic.presets import resolve


def _near(h, truth) -> tuple[float, float]:
    """Metres and degrees from a hypothesis ``(score, cell, x, y, yaw)`` to the truth."""
    return (math.hypot(h[2] - truth.x, h[3] - truth.y),
            math.degrees(abs(math.remainder(h[4] - truth.yaw, 2 * math.pi))))


def describe_miss(sample, retrieval) -> str:
    """Where a query whose truth is outside the top-1 block lost it."""
    truth, dbg = sample.pose, retrieval.debug
    fine = sorted(dbg.get("fine_hypotheses", []), key=lambda h: -h[0])
    near_fine = [(k, round(h[0], 3), *(round(v, 1) for v in _near(h, truth))) for k, h in enumerate(fine)
                 if _near(h, truth)[0] < 8 and _near(h, truth)[1] < 15]
    pairs = [(k, round(math.hypot(p[0] - truth.x, p[1] - truth.y), 1),
              round(math.degrees(abs(math.remainder(p[2] - truth.yaw, 2 * math.pi)))))
             for k, p in enumerate(dbg.get("pair_poses", []))]
    near_pairs = [p for p in pairs if p[1] < 12 and p[2] < 20]
    finals = [(round(h[0], 3), *(round(v, 1) for v in _near(h, truth))) for h in dbg.get("final_hypotheses", [])]
    return (f"margin {retrieval.margin:.3f}; coarse pairs near the truth (rank, m, deg) {near_pairs[:3]}; "
            f"refined near it (rank, score, m, deg) {near_fine[:3]}, best refined "
            f"{fine[0][0] if fine else float('nan'):.3f}; re-ranked places (score, m, deg) {finals}")


def main(argv=None) -> int:
    from _common import setup_process

    setup_process()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--variants", nargs="+", default=["{}"], help="retriever options as JSON, one per setting")
    ap.add_argument("--misses", action="store_true", help="describe the first setting's misses")
    args = ap.parse_args(argv)
    base = resolve(args.preset)[1]
    variants = [json.loads(v) for v in args.variants]
    locs = [Localizer({**base, "retriever": {**base["retriever"],
                                             "options": {**base["retriever"].get("options", {}), **v}}})
            for v in variants]
    hits = [[0, 0] for _ in variants]
    cpu = [0.0] * len(variants)
    n = 0
    for d in args.datasets:
        ds = Dataset(d)
        for s in ds:
            window, grid = ds.load_window(s)
            truth_cell = grid.cell_of(s.pose.xy) if grid.contains(s.pose.xy) else None
            inputs, _ = load_inputs(ds, s)
            query = locs[0].segmenter.segment(inputs)
            if tuple(query.classes) != tuple(window.classes):
                query = query.with_classes(window.classes)
            n += 1
            for i, loc in enumerate(locs):
                index = loc.window_index(ds, s, window, grid)
                t0 = time.process_time()
                r = loc.retriever.retrieve(query, index)
                cpu[i] += time.process_time() - t0
                best = r.best
                if best is None or truth_cell is None:
                    continue
                hits[i][0] += tuple(best.cell) == tuple(truth_cell)
                in3 = SearchGrid.cells_within(tuple(best.cell), tuple(truth_cell), 1)
                hits[i][1] += in3
                if args.misses and i == 0 and not in3:
                    rank = next((k for k, c in enumerate(r.candidates)
                                 if SearchGrid.cells_within(tuple(c.cell), tuple(truth_cell), 1)), None)
                    print(f"  {ds.root.name}/{s.id}: {describe_miss(s, r)}; the truth's block is candidate {rank}")
    for v, (top1, top3), c in zip(args.variants, hits, cpu):
        print(f"{v}: n {n}, top-1x1 {top1}, top-3x3 {top3}, retrieval CPU {1000 * c / max(n, 1):.0f} ms per query")
    return 0


if __name__ == "__main__":
    sys.exit(main())
