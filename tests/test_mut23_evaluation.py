"""Kill tests for the evaluation mutants of the mut23 audit: a sample that raised is 0 % trustworthy and stays in
the integrity metrics, a run under ``calibration: none`` scores none of them, a run folder of another dataset is
refused, and failures are counted by the kind of reason."""
from __future__ import annotations

import json

import pytest

from test_pipeline import TEST_CONFIG, make_planted_dataset

from bevclassic.predictions import Prediction


@pytest.fixture
def planted(tmp_path):
    make_planted_dataset(tmp_path / "ds", n=8, seed=3)
    return tmp_path / "ds"


def test_a_sample_that_raised_writes_p_2m_zero_and_stays_in_the_integrity_metrics(planted, tmp_path):
    """EVA14: written with p_2m None, the errored samples left the ECE and the coverage, which then looked
    better."""
    from bevclassic.evaluation import evaluate
    from bevclassic.predictions import read_predictions

    (planted / "queries" / "s001.png").unlink()  # the sample raises: its query file is missing
    evaluate(planted, tmp_path / "run", TEST_CONFIG, plots=False)
    preds = read_predictions(tmp_path / "run" / "predictions.jsonl")
    assert preds["s001"].extra["reason"].startswith("error:") and preds["s001"].p_2m == 0.0
    assert all(p.p_2m is not None for p in preds.values())
    it = json.loads((tmp_path / "run" / "metrics.json").read_text())["splits"]["overall"]["integrity"]
    assert it["n_with_p"] == 8


#: what config.json's localizer holds, as far as the report reads it
CFG = dict(TEST_CONFIG, segmenter={"name": "query"}, frames=1, top_k=1)


def _finish(tmp_path, ds_dir, preds, cfg):
    from bevclassic.dataset import Dataset
    from bevclassic.evaluation import finish_run

    ds = Dataset(ds_dir)
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"preset": "t", "localizer": cfg}))
    finish_run(out, ds, preds, ids=[s.id for s in ds.samples], label="t", config=cfg, plots=False)
    return json.loads((out / "metrics.json").read_text())


def test_a_run_under_calibration_none_scores_no_integrity_metrics(planted, tmp_path):
    """EVA18: lines an older version wrote with "p_2m": 0.0 under calibration none scored an integrity section of
    zeros."""
    from bevclassic.dataset import Dataset

    ds = Dataset(planted)
    preds = {s.id: Prediction(s.id, ds.grid(s).cell_of(s.pose.xy), s.pose, p_2m=0.0) for s in ds.samples}
    m = _finish(tmp_path, planted, preds, dict(CFG, calibration="none"))
    assert m["splits"]["overall"]["recall_m"]["1"] == 1.0 and "integrity" not in m["splits"]["overall"]


def test_failures_are_counted_by_the_kind_of_reason(planted, tmp_path):
    """EVA16: one key per kind ("declined"), not one per confidence value."""
    from bevclassic.dataset import Dataset

    ds = Dataset(planted)
    preds = {s.id: Prediction(s.id, None, s.pose) for s in ds.samples}
    a, b, c = (s.id for s in ds.samples[:3])
    preds[a] = Prediction(a, None, None, ok=False, extra={"reason": "declined: confidence 0.100 < 0.300"})
    preds[b] = Prediction(b, None, None, ok=False, extra={"reason": "declined: confidence 0.200 < 0.300"})
    preds[c] = Prediction(c, None, None, ok=False, extra={"reason": "error: OSError: boom (x.py:1)"})
    m = _finish(tmp_path, planted, preds, CFG)
    assert m["failures"] == {"declined": 2, "error": 1}


def test_a_run_folder_of_another_dataset_is_refused(planted, tmp_path):
    """EVA11: resumed against another dataset, the other one's lines stayed and config.json was rewritten."""
    from bevclassic.errors import ConfigError
    from bevclassic.evaluation import evaluate

    other = tmp_path / "other"
    make_planted_dataset(other, n=2, seed=4)
    out = tmp_path / "run"
    evaluate(other, out, TEST_CONFIG, plots=False)
    before = (out / "config.json").read_text()
    with pytest.raises(ConfigError, match="different dataset"):
        evaluate(planted, out, TEST_CONFIG, plots=False)
    assert (out / "config.json").read_text() == before
    assert sorted(json.loads(t)["id"] for t in (out / "predictions.jsonl").read_text().splitlines()) == ["s000", "s001"]


def test_a_failed_prediction_is_zero_when_calibrated_and_absent_otherwise():
    """EVA14 at the unit."""
    from bevclassic.evaluation import _failed_prediction

    p = _failed_prediction("a", "error: x", time_s=0.0, cpu_s=0.0)
    assert p.p_2m == 0.0 and not p.ok and p.pose is None
    assert _failed_prediction("a", "error: x", time_s=0.0, cpu_s=0.0, calibrated=False).p_2m is None
