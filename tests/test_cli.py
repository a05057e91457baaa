"""The pipeline's subcommands: exit codes (0 ok, 1 bad data, 2 usage) and what they write."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from bevclassic.cli import main
from test_pipeline import make_planted_dataset

PLANTED_SET = ["--set", "retriever.name=test-planted", "--set", "aligner.name=test-planted"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli") / "ds"
    make_planted_dataset(root, n=8, seed=11)
    return root


def test_usage_errors_exit_2(dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval"])
    assert e.value.code == 2
    assert main(["eval", str(dataset), "--out", str(tmp_path / "a"), "--set", "frmaes=2"]) == 2
    assert "did you mean 'frames'" in capsys.readouterr().err
    assert main(["eval", str(dataset), "--out", str(tmp_path / "b"), "--preset", "nope"]) == 2
    assert main(["eval", str(dataset), "--out", str(tmp_path / "c"), "--workers", "0"]) == 2
    assert main(["eval", str(dataset), "--out", str(tmp_path / "d"), *PLANTED_SET,
                 "--set", "aligner.options.bogus=1"]) == 2
    assert "unknown key 'bogus'" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()  # nothing written before the config is known good


def test_bad_data_exits_1(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "missing"), "--out", str(tmp_path / "r"), *PLANTED_SET]) == 1
    assert "dataset folder not found" in capsys.readouterr().err
    bad = tmp_path / "bad"
    make_planted_dataset(bad, n=2, seed=5)
    with open(bad / "samples.jsonl", "a") as f:
        f.write('{"id": "x", "map": \n')
    assert main(["eval", str(bad), "--out", str(tmp_path / "r2"), *PLANTED_SET]) == 1
    err = capsys.readouterr().err
    assert "samples.jsonl:3" in err and "malformed JSON" in err
    assert main(["eval-compare", str(tmp_path)]) == 1
    assert "metrics.json not found" in capsys.readouterr().err


def test_eval_writes_run_folder_and_prints_table(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["eval", str(dataset), "--out", str(out), "--quiet", *PLANTED_SET]) == 0
    printed = capsys.readouterr().out
    assert "top-1x1" in printed and "Recall@1 m" in printed
    for name in ("config.json", "predictions.jsonl", "metrics.json", "report.md", "error_cdf.png",
                 "error_hist.png", "robustness.png", "score_heatmaps.png"):
        assert (out / name).is_file(), name
    assert len((out / "predictions.jsonl").read_text().splitlines()) == 8
    report = (out / "report.md").read_text()
    assert "| top-1x1 |" in report and "46.7%" in report and "| night |" in report
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["preset"] == "fast" and cfg["localizer"]["aligner"]["name"] == "test-planted"

    out2 = tmp_path / "run2"
    assert main(["eval", str(dataset), "--out", str(out2), "--quiet", "--no-plots", "--limit", "3",
                 *PLANTED_SET, "--set", "frames=2"]) == 0
    table = tmp_path / "cmp.md"
    capsys.readouterr()
    assert main(["eval-compare", str(out), str(out2), "--names", "one,two", "--out", str(table)]) == 0
    text = capsys.readouterr().out
    # the planted samples carry no history: frames=2 is the setting, each used 1 frame
    assert "| one | fast | 1 | 8 |" in text and "| two | fast | 2 (used <= 1) | 3 |" in text
    assert table.read_text().count("\n| ") == 3  # separator + two rows


def test_localize_bundle(dataset, tmp_path, capsys):
    out = tmp_path / "bundle"
    assert main(["localize", str(dataset), "--id", "s000", "--out", str(out), *PLANTED_SET]) == 0
    b = json.loads((out / "bundle.json").read_text())
    assert b["ok"] and b["error"]["position_m"] < 1e-6  # s000 is planted as an exact answer
    assert len(b["retrieval"]["cell_scores"]) == 10 and b["top1x1"] is True
    for key in ("composite", "query", "window", "overlay", "retrieval.surface"):
        assert (out / b["files"][key]).is_file(), key
    out_text = capsys.readouterr().out
    # the planted aligner is not the one the p_2m tables were fitted on: no decision on its p_2m
    assert b["accept"] is None and "UNRATED" in out_text and "pose" in out_text
    assert main(["localize", str(dataset), "--id", "s000", "--out", str(tmp_path / "q"), "-q", *PLANTED_SET]) == 0
    quiet = capsys.readouterr().out.strip().splitlines()
    assert len(quiet) == 1 and quiet[0].startswith("s000: ") and "p_2m" in quiet[0]  # one line to grep
    assert main(["localize", str(dataset), "--id", "nope", "--out", str(out), *PLANTED_SET]) == 1
    assert "no sample with id 'nope'" in capsys.readouterr().err


def test_presets_listed_and_mirrored(capsys):
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import PRESETS

    assert main(["presets"]) == 0
    text = capsys.readouterr().out
    for name in ("fast", "accurate", "paper-orb", "paper-sift", "learned", "lidar", "fusion"):
        assert name in text
    mirror = Path(__file__).resolve().parents[1] / "eval" / "presets"
    for name, cfg in PRESETS.items():
        LocalizerConfig.from_mapping(cfg)  # every preset is a valid config
        assert json.loads((mirror / f"{name}.json").read_text()) == cfg, f"eval/presets/{name}.json is stale"


def test_eval_json_is_the_only_stdout_and_versions_are_recorded(dataset, tmp_path, capsys):
    import numpy

    out = tmp_path / "run"
    assert main(["eval", str(dataset), "--out", str(out), "--json", "--no-plots", "--quiet", *PLANTED_SET]) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)  # nothing but the JSON on stdout
    assert doc["new"] == 8 and doc["resumed"] == 0 and doc["retried"] == 0
    assert doc["results"]["samples"] == "8" and doc["results"]["top-1x1"] == "50.0%"  # 4 of 8 planted right
    assert doc["metrics"]["splits"]["overall"]["top1x1"] == 0.5  # and as a number, as in metrics.json
    assert doc["metrics"] == json.loads((out / "metrics.json").read_text())
    assert doc["segmenters"] == {"query": 8}
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["versions"]["numpy"] == numpy.__version__
    assert {"bevclassic", "numpy", "scipy", "opencv"} <= set(cfg["versions"])
    # another library version does not block a resume; it is said and kept
    cfg["versions"]["numpy"] = "0.0.1"
    (out / "config.json").write_text(json.dumps(cfg))
    assert main(["eval", str(dataset), "--out", str(out), "--no-plots", "--quiet", *PLANTED_SET]) == 0
    cap = capsys.readouterr()
    assert "0 localized now, 8 resumed, 0 retried" in cap.out
    assert f"numpy 0.0.1 -> {numpy.__version__}" in cap.err
    again = json.loads((out / "config.json").read_text())
    assert again["earlier_versions"][0]["numpy"] == "0.0.1"


def test_verbose_lists_samples_and_excludes_quiet(dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", str(dataset), "--out", str(tmp_path / "x"), "--quiet", "--verbose"])
    assert e.value.code == 2
    capsys.readouterr()
    assert main(["eval", str(dataset), "--out", str(tmp_path / "v"), "--verbose", "--no-plots", *PLANTED_SET]) == 0
    err = capsys.readouterr().err
    assert sum(line.startswith("s0") for line in err.splitlines()) == 8
    assert "s000: ok" in err or "s000: not localized" in err


def test_synth_quiet_and_verbose(tmp_path, capsys):
    base = ["synth", "--samples", "1", "--town-size", "600", "--no-picture"]
    assert main(base + ["--out", str(tmp_path / "q"), "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and "wrote 1 samples" in cap.out
    assert main(base + ["--out", str(tmp_path / "v"), "--verbose"]) == 0
    assert "town:" in capsys.readouterr().err


def test_eval_json_is_one_object_on_stdout_on_errors_too(tmp_path, capsys):
    """With --json a failing eval still prints one JSON object on stdout (the error and the exit code),
    for a usage error (exit 2) and for a dataset that is not there (exit 1); the message stays on stderr."""
    for argv, code in ((["--workers", "0"], 2), ([], 1)):
        rc = main(["eval", str(tmp_path / "nope"), "--out", str(tmp_path / "run"), "--json", *argv])
        cap = capsys.readouterr()
        doc = json.loads(cap.out)
        assert rc == code and doc["exit_code"] == code and doc["error"] and doc["error"] in cap.err
