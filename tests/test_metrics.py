"""metrics.json equals an independent scorer written from the format document alone.

The scorer below reads only samples.jsonl, predictions.jsonl, dataset.json and the
map sidecars with the json module and plain Python; it shares no code with
bevclassic.metrics.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from test_pipeline import TEST_CONFIG, make_planted_dataset


def independent_scores(dataset: Path, predictions: Path) -> dict:
    header = json.loads((dataset / "dataset.json").read_text())
    n_cells = header.get("grid_cells", 10)
    preds = {}
    for line in predictions.read_text().splitlines():
        if line.strip():
            p = json.loads(line)
            preds[p["id"]] = p
    rows = []
    for line in (dataset / "samples.jsonl").read_text().splitlines():
        if not line.strip():
            continue
        s = json.loads(line)
        if "pose" not in s:
            continue
        window = s.get("window")
        if window is None:
            side = json.loads((dataset / s["map"]).with_suffix(".json").read_text())
            window = side["bounds"]
        x0, y0, x1, y1 = window
        tx, ty, tyaw = s["pose"]["x"], s["pose"]["y"], s["pose"]["yaw"]
        # grid: row 0 at the north edge, column 0 at the west edge; far edges -> last cell
        col = min(n_cells - 1, int((tx - x0) // ((x1 - x0) / n_cells)))
        row = min(n_cells - 1, int((y1 - ty) // ((y1 - y0) / n_cells)))
        p = preds.get(s["id"])
        cell = p.get("cell") if p else None
        top1 = cell is not None and cell[0] == row and cell[1] == col
        top3 = cell is not None and abs(cell[0] - row) <= 1 and abs(cell[1] - col) <= 1
        good = p is not None and p.get("ok", "pose" in p) is True and p.get("pose") is not None
        err = yaw_deg = float("inf")
        if good:
            err = math.sqrt((p["pose"]["x"] - tx) ** 2 + (p["pose"]["y"] - ty) ** 2)
            d = (p["pose"]["yaw"] - tyaw + math.pi) % (2 * math.pi) - math.pi
            yaw_deg = abs(d) * 180.0 / math.pi
        ctx = s.get("context", {})
        rows.append({"night": ctx.get("night", False), "rain": ctx.get("rain", False), "top1": top1,
                     "top3": top3, "err": err, "yaw": yaw_deg})
    splits = {"overall": rows, "day": [r for r in rows if not r["night"]],
              "night": [r for r in rows if r["night"]], "rain": [r for r in rows if r["rain"]]}
    out = {}
    for name, rs in splits.items():
        n = len(rs)
        f = (lambda k: k / n if n else None)
        out[name] = {
            "n": n,
            "top1x1": f(sum(r["top1"] for r in rs)),
            "top3x3": f(sum(r["top3"] for r in rs)),
            "recall_m": {str(d): f(sum(r["err"] <= d for r in rs)) for d in (1, 2, 5, 10)},
            "scaled_recall_m": {str(d): f(sum(r["err"] <= d * 200 / 30 for r in rs)) for d in (1, 2, 5, 10)},
            "heading_recall_deg": {str(a): f(sum(r["yaw"] <= a for r in rs)) for a in (1, 3, 5)},
        }
    return out


def test_metrics_json_matches_an_independent_scorer(tmp_path):
    from bevclassic.evaluation import evaluate

    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=24, seed=7)
    out = tmp_path / "run"
    evaluate(ds, out, TEST_CONFIG, label="test", plots=False)
    ours = json.loads((out / "metrics.json").read_text())["splits"]
    theirs = independent_scores(ds, out / "predictions.jsonl")
    for split, t in theirs.items():
        o = ours[split]
        assert o["n"] == t["n"], split
        for key in ("top1x1", "top3x3"):
            assert o[key] == t[key], (split, key)
        for key in ("recall_m", "scaled_recall_m", "heading_recall_deg"):
            assert o[key] == t[key], (split, key)
    # the planted outcomes make the numbers non-trivial: neither all hits nor all misses
    o = ours["overall"]
    assert 0 < o["top1x1"] < o["top3x3"] < 1
    assert 0 < o["recall_m"]["1"] < o["recall_m"]["2"] < o["recall_m"]["10"] < 1
    assert 0 < o["heading_recall_deg"]["1"] < o["heading_recall_deg"]["5"] < 1
    assert ours["night"]["n"] + ours["day"]["n"] == o["n"] == 24


def test_rescoring_from_files_gives_metrics_json(tmp_path):
    from bevclassic.evaluation import evaluate
    from bevclassic.metrics import score_files

    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=8, seed=2)
    evaluate(ds, tmp_path / "run", TEST_CONFIG, plots=False)
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    again = score_files(ds, tmp_path / "run" / "predictions.jsonl")
    assert again["splits"] == saved["splits"]


def test_missing_prediction_counts_as_a_miss(tmp_path):
    from bevclassic.dataset import Dataset
    from bevclassic.metrics import score

    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=4, seed=3)
    m, per = score(Dataset(ds), {})
    o = m["splits"]["overall"]
    assert o["n"] == 4 and o["top3x3"] == 0.0 and o["recall_m"]["10"] == 0.0 and o["median_error_m"] is None
    assert m["n_predicted"] == 0


def test_truth_on_the_far_edge_belongs_to_the_last_cell(tmp_path):
    from bevclassic.dataset import Dataset, Prediction
    from bevclassic.metrics import score

    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=4, seed=4)
    d = Dataset(ds)
    s = d["s003"]  # planted on the window's east edge
    assert s.pose.x == pytest.approx(s.window[2])
    row = int((s.window[3] - s.pose.y) // 50.0)
    m, _ = score(d, {"s003": Prediction("s003", (row, 9), s.pose)}, ids=["s003"])
    assert m["splits"]["overall"]["top1x1"] == 1.0 and m["splits"]["overall"]["recall_m"]["1"] == 1.0


def _scores_with_p(ps, errs):
    from bevclassic.metrics import SampleScore

    return [SampleScore(f"s{i}", False, False, (0, 0), (0, 0), True, e, 0.0, 0.0, 0.0, p, e)
            for i, (p, e) in enumerate(zip(ps, errs))]


def test_integrity_metrics_against_hand_computed_values():
    from bevclassic.metrics import aggregate

    # 10 samples: p = 0.95 x 4 (3 within 2 m, one 50 m off), p = 0.55 x 2 (1 hit), p = 0.1 x 3 (0 hits),
    # one without p_2m (counted in coverage's denominator, not in the ECE)
    ps = [0.95] * 4 + [0.55] * 2 + [0.1] * 3 + [None]
    errs = [0.3, 0.5, 1.9, 50.0, 1.0, 3.0, 20.0, 30.0, 40.0, 0.2]
    agg = aggregate(_scores_with_p(ps, errs))
    it = agg["integrity"]
    assert it["n_with_p"] == 9
    # bins: 0.95 -> |0.95 - 0.75| x 4, 0.55 -> |0.55 - 0.5| x 2, 0.1 -> |0.1 - 0| x 3
    assert it["ece"] == pytest.approx((4 * 0.2 + 2 * 0.05 + 3 * 0.1) / 9)
    assert it["at"]["0.9"] == {"n": 4, "coverage": 0.4, "precision": 0.75}
    assert it["at"]["0.5"]["coverage"] == pytest.approx(0.6)
    assert it["at"]["0.5"]["precision"] == pytest.approx(4 / 6)
    assert it["at"]["0.99"] == {"n": 0, "coverage": 0.0, "precision": None}
    assert it["sure_and_wrong"] == 1


def test_integrity_absent_without_p_2m_and_declined_pose_is_judged():
    from bevclassic.dataset import Prediction
    from bevclassic.geometry import Pose2D
    from bevclassic.metrics import aggregate, score_sample

    agg = aggregate(_scores_with_p([None, None], [0.1, 5.0]))
    assert "integrity" not in agg  # absent, not zero
    assert agg["recall_m"]["2"] == 0.5

    class _S:  # a minimal sample
        id, night, rain, pose, window = "a", False, False, Pose2D(10.0, 10.0, 0.0), (0.0, 0.0, 100.0, 100.0)

    from bevclassic.grid import SearchGrid

    grid = SearchGrid((0.0, 0.0, 100.0, 100.0), 10)
    declined = Prediction("a", (0, 0), Pose2D(11.0, 10.0, 0.0), ok=False, p_2m=0.2)
    s = score_sample(_S(), grid, declined)
    assert not s.ok and s.error_m == float("inf")  # the paper's metrics: a decline is a miss
    assert s.within_2m and s.pose_error_m == pytest.approx(1.0)  # integrity: its pose was within 2 m


def test_prediction_p_2m_and_hypotheses_round_trip_and_bad_values(tmp_path):
    from bevclassic.dataset import Hypothesis, Prediction, read_predictions
    from bevclassic.errors import InputError
    from bevclassic.geometry import Pose2D

    p = Prediction("a", (1, 2), Pose2D(1.0, 2.0, 0.5), p_2m=0.8,
                   hypotheses=(Hypothesis(Pose2D(81.0, 2.0, 0.5), 0.1),))
    f = tmp_path / "predictions.jsonl"
    f.write_text(json.dumps(p.to_dict()) + "\n" + json.dumps({"id": "b", "ok": False}) + "\n")
    got = read_predictions(f)
    assert got["a"].p_2m == 0.8 and got["a"].hypotheses[0].pose.x == 81.0
    assert got["a"].hypotheses[0].p_2m == 0.1 and "p_2m" not in got["a"].extra
    assert got["b"].p_2m is None and got["b"].hypotheses == ()
    for bad, key in [({"p_2m": 1.5}, "p_2m"), ({"p_2m": "x"}, "p_2m"),
                     ({"hypotheses": [{"pose": {"x": 0, "y": 0, "yaw": 0}, "p_2m": -0.1}]}, "hypotheses[0].p_2m"),
                     ({"hypotheses": {"x": 1}}, "hypotheses")]:
        f.write_text(json.dumps({"id": "a", **bad}) + "\n")
        with pytest.raises(InputError) as e:
            read_predictions(f)
        assert e.value.key == key and e.value.line == 1


def test_run_report_and_plots_show_integrity_and_hypotheses(tmp_path):
    """A run whose predictions carry p_2m and hypotheses gets the integrity section, the three
    integrity plots and the eval-compare columns; the same run without p_2m gets none of them."""
    from bevclassic.dataset import Dataset, Hypothesis, Prediction
    from bevclassic.evaluation import finish_run, run_summary
    from bevclassic.geometry import Pose2D
    from bevclassic.report import compare_table, load_run

    make_planted_dataset(tmp_path / "ds", n=8)
    ds = Dataset(tmp_path / "ds")
    preds_p, preds_plain = {}, {}
    for i, s in enumerate(ds.samples):
        t = s.pose
        off = 0.5 if i % 2 == 0 else 60.0  # half within 2 m, half 60 m off
        pose = Pose2D(t.x + off, t.y, t.yaw)
        hyps = (Hypothesis(Pose2D(t.x, t.y + 0.5, t.yaw), 0.3),) if off > 2 else ()
        cell = ds.grid(s).cell_of(t.xy)
        preds_p[s.id] = Prediction(s.id, cell, pose, p_2m=0.95 if i < 4 else 0.1, hypotheses=hyps)
        preds_plain[s.id] = Prediction(s.id, cell, pose)
    cfg = dict(TEST_CONFIG, segmenter={"name": "query"}, retriever={"name": "pyramid"},
               aligner={"name": "correlation"}, frames=1, top_k=1)
    runs = []
    for name, preds in (("with_p", preds_p), ("plain", preds_plain)):
        out = tmp_path / name
        out.mkdir()
        (out / "config.json").write_text(json.dumps({"preset": name, "localizer": cfg}))
        files = {p.name for p in finish_run(out, ds, preds, ids=[s.id for s in ds.samples], label=name,
                                             config=cfg)}
        report = (out / "report.md").read_text()
        metrics, rec = load_run(out)
        runs.append((name, metrics, rec))
        it = metrics["splits"]["overall"].get("integrity")
        if name == "with_p":
            # samples 0-3 at p 0.95: 0 and 2 within 2 m, 1 and 3 60 m off -> 2 sure and wrong
            assert it["at"]["0.9"] == {"n": 4, "coverage": 0.5, "precision": 0.5}
            assert it["sure_and_wrong"] == 2 and it["with_hypotheses"] == 4
            assert it["misses_in_hypotheses"] == 4
            assert "## Integrity (calibrated p_2m)" in report
            assert dict(run_summary(metrics))["p_2m >= 0.9"] == "50.0% covered, 50.0% within 2 m"
            assert {"reliability.png", "coverage_precision.png", "hypotheses.png"} <= files
        else:
            assert it is None and "Integrity" not in report
            assert "p_2m ECE" not in dict(run_summary(metrics))
            assert not {"reliability.png", "coverage_precision.png", "hypotheses.png"} & files
    table = compare_table(runs)
    assert "ECE" in table and table.splitlines()[-1].endswith("- | - | - | - |")
