"""The process pool path of eval with the real default stages on a tiny synthetic town."""
from __future__ import annotations

import json

import pytest

from bevclassic import registry


def test_default_stages_are_registered():
    """A stage module that disappears (a split gone wrong) fails here instead of skipping the
    pool test: the default preset's stages are part of the product."""
    from bevclassic.presets import PRESETS

    for kind in ("segmenter", "retriever", "aligner"):
        assert PRESETS["fast"][kind]["name"] in registry.available(kind), kind


def test_pool_matches_one_process_and_resumes(tmp_path):
    from bevclassic.evaluation import evaluate
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    data = tmp_path / "town"
    write_dataset(data, seed=3, samples=4, level="clean", frames=2, town_size_m=600.0, query_m=60.0)
    _, cfg = resolve("fast", {"frames": 2})
    one = evaluate(data, tmp_path / "one", cfg, workers=1, plots=False)
    # the pool run starts from a resumed state: one sample done, the rest in 2 workers
    evaluate(data, tmp_path / "pool", cfg, workers=1, limit=1, plots=False)
    pool = evaluate(data, tmp_path / "pool", cfg, workers=2, plots=False)
    assert pool.skipped == 1 and pool.new == 3

    def lines(run):
        out = {}
        for text in (run / "predictions.jsonl").read_text().splitlines():
            d = json.loads(text)
            out[d["id"]] = (d.get("cell"), d.get("pose"), d["ok"])
        return out

    a, b = lines(tmp_path / "one"), lines(tmp_path / "pool")
    assert len(a) == len(b) == 4
    for sid in a:  # same deterministic stages, same answers, whichever process ran them
        assert a[sid][0] == b[sid][0] and a[sid][2] == b[sid][2]
        if a[sid][1]:
            assert b[sid][1] == pytest.approx(a[sid][1], abs=1e-6)
    assert one.metrics["splits"] == pool.metrics["splits"]
    # the default preset localizes most of a clean town (a real outcome, not plumbing only)
    assert one.metrics["splits"]["overall"]["recall_m"]["2"] >= 0.5
