"""Fixes to things a user trips over once: a preset's options surviving a stage switch, a
byte-order mark, ``demo --fresh`` inside someone's folder, ``eval --allow-outside-paths``,
and the best pose of a declined sample."""
from __future__ import annotations

import json

import pytest

from bevclassic.cli import main
from bevclassic.config import apply_overrides, parse_overrides
from bevclassic.dataset import read_predictions
from bevclassic.errors import ConfigError
from test_bad_input import outside_file, sample
from test_dataset import _hand_made


def test_switching_a_stage_drops_the_options_of_the_stage_it_replaces():
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    _, fast = resolve("fast")
    # a preset file that tunes its aligner, as eval/presets/*.json may
    fast = apply_overrides(fast, {"aligner": {"name": "correlation", "options": {"seed_margin": 0.02}}})
    merged = apply_overrides(fast, parse_overrides(["aligner.name=orb"]))
    assert merged["aligner"] == {"name": "orb"}
    cfg = LocalizerConfig.from_mapping(merged)   # correlation's options would be unknown to orb
    assert cfg.aligner.name == "orb"
    # the same name keeps the options and merges the override into them
    kept = apply_overrides(fast, parse_overrides(["aligner.options.seed_margin=0.05"]))
    assert kept["aligner"]["name"] == "correlation"
    assert kept["aligner"]["options"]["seed_margin"] == 0.05


def test_a_preset_option_for_another_stage_is_an_error_not_silently_kept():
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    _, fast = resolve("fast")
    bad = apply_overrides(fast, {"aligner": {"name": "orb", "options": {"seed_margin": 0.1}}})
    with pytest.raises(ConfigError, match="seed_margin"):
        Localizer(bad)


def test_dataset_json_with_a_byte_order_mark_opens(tmp_path):
    from bevclassic.dataset import Dataset

    root = _hand_made(tmp_path / "ds")
    text = (root / "dataset.json").read_text(encoding="utf-8")
    (root / "dataset.json").write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    assert len(Dataset(root).samples) == 2


def test_demo_refuses_a_folder_it_did_not_write_and_fresh_deletes_only_its_own_parts(tmp_path, capsys):
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("years of work")
    assert main(["demo", "--out", str(home), "--fresh", "--samples", "2", "-q"]) == 2
    assert "thesis.tex" in capsys.readouterr().err
    assert (home / "thesis.tex").read_text() == "years of work"


def test_demo_fresh_rewrites_its_own_folder(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--samples", "2", "--workers", "1", "-q"]) == 0
    marker = out / "eval" / "marker"
    marker.write_text("x")
    assert main(["demo", "--out", str(out), "--samples", "2", "--workers", "1", "-q", "--fresh"]) == 0
    assert not marker.exists()
    assert sorted(p.name for p in out.iterdir()) == [".demo.lock", "data", "eval", "localize"]  # the lock: an empty file
    assert len(read_predictions(out / "eval" / "predictions.jsonl")) == 2


def test_eval_allow_outside_paths_localizes_what_it_otherwise_refuses(tmp_path, capsys):
    root = _hand_made(tmp_path / "ds")
    sample(0, query=outside_file)(root)
    argv = ["eval", str(root), "--out", str(tmp_path / "run"), "-q", "--no-plots"]
    assert main(argv) == 1
    assert "leads outside the dataset folder" in capsys.readouterr().err
    assert main(argv + ["--allow-outside-paths"]) == 0
    preds = read_predictions(tmp_path / "run" / "predictions.jsonl")
    assert set(preds) == {"s0", "s1"}
    assert not any(p.extra.get("reason", "").startswith("error") for p in preds.values())


def test_a_declined_sample_keeps_its_best_pose_and_is_still_a_miss(tmp_path):
    from bevclassic.evaluation import to_prediction
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset
    from bevclassic.dataset import Dataset

    write_dataset(tmp_path / "d", seed=3, samples=1, level="clean")
    ds = Dataset(tmp_path / "d")
    _, cfg = resolve("fast")
    accepted = Localizer(cfg).localize_sample(ds, ds.samples[0])
    assert accepted.ok
    strict = apply_overrides(cfg, {"min_confidence": 1.0})   # nothing is confident enough
    result = Localizer(strict).localize_sample(ds, ds.samples[0])
    assert not result.ok and result.reason.startswith("declined")
    pred = to_prediction("x", result, time_s=0.0, cpu_s=0.0)
    assert not pred.ok and pred.pose == accepted.pose      # the pose it would have accepted
    line = json.loads(json.dumps(pred.to_dict()))
    assert line["ok"] is False and "pose" in line
    from bevclassic.metrics import score_sample

    s0 = ds.samples[0]
    declined = score_sample(s0, ds.grid(s0), pred)
    ok = score_sample(s0, ds.grid(s0), to_prediction("x", accepted, time_s=0.0, cpu_s=0.0))
    assert declined.error_m == float("inf") and not declined.ok        # a miss for the paper's metrics
    assert declined.pose_error_m == pytest.approx(ok.error_m)          # judged on its pose for p_2m


def test_a_city_grid_writes_its_best_cells_not_every_cell():
    from types import SimpleNamespace

    import numpy as np

    from bevclassic.evaluation import MAX_CELL_SCORES, TOP_CELLS, to_prediction
    from bevclassic.geometry import Pose2D

    def result(cells):
        rng = np.random.default_rng(0)
        cs = rng.random(cells)
        cs[0, 0] = np.nan  # never evaluated
        cs[3, 7] = 2.0     # the best cell
        return cs, SimpleNamespace(
            ok=True, reason="", confidence=0.5, frames_used=1, chosen=None, aligned=(), timings={},
            retrieval=SimpleNamespace(margin=0.1, cell_scores=cs), cell=(3, 7), pose=Pose2D(1.0, 2.0, 0.0),
            score=0.9, p_2m=0.8, hypotheses=(), alignment=None)

    cs, small = result((10, 10))
    line = to_prediction("a", small, time_s=0, cpu_s=0).extra
    assert "top_cells" not in line and line["cell_scores"][3][7] == 2.0 and line["cell_scores"][0][0] is None
    cs, city = result((100, 140))
    assert cs.size > MAX_CELL_SCORES
    line = to_prediction("b", city, time_s=0, cpu_s=0).extra
    assert "cell_scores" not in line and len(line["top_cells"]) == TOP_CELLS
    assert line["top_cells"][0] == [3, 7, 2.0]
    scores = [c[2] for c in line["top_cells"]]
    assert scores == sorted(scores, reverse=True)
    r, c = line["top_cells"][5][:2]
    assert cs[r, c] == pytest.approx(line["top_cells"][5][2], abs=1e-4)
    assert len(json.dumps(line)) < 3000
