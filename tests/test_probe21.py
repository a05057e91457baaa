"""Session 21's probe (eval/results/probe21_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file and key, or the right result)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import ConfigError, InputError

#: the largest double, the "no answer" sentinel of many C and C++ tools
DBL_MAX = sys.float_info.max


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from bevclassic.synth import write_dataset

    d = tmp_path_factory.mktemp("small") / "d"
    write_dataset(d, seed=21, samples=3)
    return d


def _truth_lines(dataset: Path) -> list[dict]:
    """Prediction lines of another tool that found every sample exactly, sure of each."""
    lines = []
    for raw in (dataset / "samples.jsonl").read_text().splitlines():
        s = json.loads(raw)
        lines.append({"id": s["id"], "pose": dict(s["pose"]), "ok": True, "p_2m": 1.0})
    return lines


def _write_lines(path: Path, lines: list[dict]) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "predictions.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))


# --- plots and tables: another tool's pose at DBL_MAX ------------------------------------------------
def test_a_pose_at_dbl_max_is_scored_plotted_and_printed_in_a_few_digits(small_dataset, tmp_path):
    import bevclassic as bc

    lines = _truth_lines(small_dataset)
    for line in lines[:2]:  # a tool writing "not found" as the largest double, sure of it
        line["pose"] = {"x": DBL_MAX, "y": 0.0, "yaw": 0.0}
    out = tmp_path / "r"
    _write_lines(out, lines)
    # robustness.png's axis limit was 1.5 x 1.15 x 1.8e308 = inf: "Axis limits cannot be NaN or Inf"
    # after the run had been scored; hypotheses.png's span likewise
    run = bc.evaluate(small_dataset, out)
    for name in ("robustness.png", "hypotheses.png", "error_cdf.png", "report.md"):
        assert (out / name).stat().st_size > 0, name
    med = run.metrics["splits"]["overall"]["median_error_m"]
    assert med > 1e308
    # the median was printed as its 309 digits in report.md, the CLI's table and eval-compare's
    report = (out / "report.md").read_text()
    assert "Median position error over localized samples: 1.8e+308 m;" in report
    from bevclassic.evaluation import run_summary
    from bevclassic.report import compare_table, load_run

    assert ("median error", "1.8e+308 m") in run_summary(run.metrics)
    assert "| 1.8e+308 m |" in compare_table([("r", *load_run(out))])
    assert max(len(line) for line in report.splitlines()) < 400
