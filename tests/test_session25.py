"""Session 25: the lead's eval fixes."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))


def test_bench_fine_counts_only_map_sets_as_real_maps():
    """A clean query cut to 48 m (``clean48_s7``) is synthetic: it was counted among "real maps (all)"."""
    from bench_fine import _groups

    recs = [{"dataset": d} for d in ("clean_s1", "clean48_s7", "noisy_s2", "hard_s3", "real_av2_s2",
                                     "real_holland_s3", "av2-pit_noisy_s1")]
    groups = dict(_groups(recs))
    real = [r["dataset"] for r in recs if groups["real maps (all)"](r)]
    assert real == ["real_av2_s2", "real_holland_s3", "av2-pit_noisy_s1"]
    assert [r["dataset"] for r in recs if groups["clean48"](r)] == ["clean48_s7"]
