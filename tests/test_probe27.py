"""Session 27, probe27: a demanding user's findings, each with the test that failed before its fix."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.cli import main as cli_main


# --- the demo's remarks are written above its progress bar, not on its line ---------------------------------
def test_a_demo_remark_starts_its_own_line_under_the_progress_bar(tmp_path, capsys):
    """`demo --preset p.json` with frames=2 on the demo's one-frame town: "localizing: 50%|...| 1/2 [...]bevclassic
    demo: frames=2, but ..." (the remark ran on after the bar's text on one line, as eval's did before 9d28806)."""
    (tmp_path / "p.json").write_text('{"frames": 2}')
    assert cli_main(["demo", "--out", str(tmp_path / "demo"), "--samples", "1", "--workers", "1",
                     "--preset", str(tmp_path / "p.json")]) == 0
    err = capsys.readouterr().err
    assert "bevclassic demo: frames=2, but 1 of 1 sample(s)" in err
    assert "]bevclassic demo" not in err and "localizing" in err, err


# --- the AV2 builder: a torn pose feather, and a log holding two map archives --------------------------------
def _av2_log_copy(tmp_path):
    """A folder of links to the real AV2 log's files, which a test replaces one by one."""
    import os

    from conftest import real_data

    src = real_data("av2-pit-7fab2350")
    d = tmp_path / "log"
    for f in src.rglob("*"):
        if f.is_file():
            (d / f.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            os.symlink(f, d / f.relative_to(src))
    return src, d


@pytest.mark.parametrize("cut", [5000, 6])
def test_a_torn_av2_pose_feather_is_refused_naming_it(tmp_path, cut):
    """`dataset av2 LOG` whose city_SE3_egovehicle.feather was cut short (a copy stopped): a pyarrow traceback
    ("pyarrow.lib.ArrowInvalid: Not an Arrow file ..."); the lidar reader says the same of a torn sweep."""
    pytest.importorskip("pyarrow")
    from bevclassic.builders import build_av2
    from bevclassic.errors import InputError

    src, d = _av2_log_copy(tmp_path)
    poses = d / "city_SE3_egovehicle.feather"
    poses.unlink()
    poses.write_bytes((src / poses.name).read_bytes()[:cut])
    with pytest.raises(InputError, match="truncated|cannot read as feather") as e:
        build_av2(d, tmp_path / "ds")
    assert e.value.file.endswith("city_SE3_egovehicle.feather")
    assert cli_main(["dataset", "av2", str(d), "--out", str(tmp_path / "ds2")]) == 1


def test_an_av2_log_with_two_map_archives_is_refused(tmp_path):
    """A log's map/ holding two log_map_archive_*.json (another log's copied in): the first by name was taken
    without a word, the other one unread; a log has one map, and which is this log's only the user knows."""
    from bevclassic.builders import build_av2
    from bevclassic.errors import InputError

    src, d = _av2_log_copy(tmp_path)
    own = next((src / "map").glob("log_map_archive_*.json"))
    other = d / "map" / "log_map_archive_0000aaaa-other-log____PIT_city_1.json"
    other.write_bytes(own.read_bytes())
    with pytest.raises(InputError, match="2 map archives") as e:
        build_av2(d, tmp_path / "ds")
    assert own.name in str(e.value) and other.name in str(e.value)
    assert not (tmp_path / "ds").exists()


# --- an in-process eval reads samples.jsonl once ------------------------------------------------------------
def test_an_in_process_eval_opens_its_dataset_once(tmp_path, monkeypatch):
    """`eval DATASET --limit 2` (one worker) of a 200,000-sample samples.jsonl: 34 s and 932 MB, of which 14 s and
    310 MB were a second Dataset the in-process run opened beside the one eval had (17 s and 430 MB now)."""
    import bevclassic as bc
    from bevclassic import evaluation

    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--seed", "3", "--town-size", "800",
                     "-q"]) == 0
    opened = []

    class Counted(evaluation.Dataset):
        def __init__(self, *a, **k):
            opened.append(a[0])
            super().__init__(*a, **k)

    monkeypatch.setattr(evaluation, "Dataset", Counted)
    run = bc.evaluate(tmp_path / "d", tmp_path / "r", workers=1, plots=False)
    assert run.new == 2 and len(opened) == 1, opened


# --- bc.evaluate's result shows in a notebook as a short line ------------------------------------------------
def test_an_eval_run_repr_is_a_summary_not_the_whole_metrics(tmp_path):
    """`run = bc.evaluate(...)`, then `run` in a notebook cell: 10,000 characters of metrics.json's nested dicts
    (every split, every reliability bin) on one line. LocalizationResult's repr is a summary; so is EvalRun's now,
    its numbers those of metrics.json."""
    import bevclassic as bc

    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--seed", "3", "--town-size", "800",
                     "-q"]) == 0
    run = bc.evaluate(tmp_path / "d", tmp_path / "r", workers=1, plots=False)
    text = repr(run)
    r2 = run.metrics["splits"]["overall"]["recall_m"]["2"]
    assert len(text) < 400, text
    assert "samples=2" in text and "new=2" in text and f"R@2m={100 * r2:.1f}%" in text and "'r'" not in text
    assert str(tmp_path / "r") in text


# --- `bevclassic index DATASET` checks its cache folder before building -------------------------------------
@pytest.mark.parametrize("how", ["--out", "env"])
def test_index_of_a_dataset_refuses_an_unwritable_cache_before_building(tmp_path, monkeypatch, capsys, how):
    """`index d --out afile/cache` (or BEVCLASSIC_INDEX_CACHE=afile/c, or a read-only dataset folder): the index
    was built (minutes on a city map), then "Not a directory: afile/cache" ("Read-only file system: d/.cache"),
    naming neither what is wrong nor which. The single-map form checked its --out first already."""
    from bevclassic import mapindex

    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--town-size", "800",
                     "-q"]) == 0
    (tmp_path / "afile").write_text("x")
    built = []
    monkeypatch.setattr(mapindex, "build_and_save", lambda *a, **k: built.append(a) or pytest.fail("built"))
    capsys.readouterr()
    if how == "--out":
        rc = cli_main(["index", str(tmp_path / "d"), "--out", str(tmp_path / "afile" / "cache")])
    else:
        monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", str(tmp_path / "afile" / "c"))
        rc = cli_main(["index", str(tmp_path / "d")])
    err = capsys.readouterr().err
    assert rc == 2 and not built
    assert "afile is a file, not a folder" in err, err


# --- a JSON error's place is said once ----------------------------------------------------------------------
def test_a_torn_string_is_said_without_a_doubled_at(tmp_path):
    """A samples.jsonl cut inside a string: "samples.jsonl:10: malformed JSON (Unterminated string starting at at
    column 274)"; a sidecar with a tab inside a string: "(Invalid control character at at line 1 column 18)"."""
    from bevclassic._io import load_json, read_jsonl
    from bevclassic.errors import InputError

    (tmp_path / "s.jsonl").write_text('{"id": "a"}\n{"id": "b", "map": "maps/to')
    with pytest.raises(InputError) as e:
        list(read_jsonl(tmp_path / "s.jsonl"))
    assert e.value.line == 2 and "Unterminated string starting at column 20)" in str(e.value), str(e.value)
    (tmp_path / "m.json").write_text('{"resolution_m": "0.5\t"}')
    with pytest.raises(InputError) as e:
        load_json(tmp_path / "m.json")
    assert "Invalid control character at line 1 column 22)" in str(e.value), str(e.value)


# --- validate: a query that observed nothing, or holds no class, is said ------------------------------------
def test_validate_names_a_query_every_localizer_declines(tmp_path):
    """A query PNG of zeros (an exporter that cast probabilities to uint8) and a query_valid of zeros (a mask
    written inverted) were "valid" without a word; eval then declined them ("query has no structure inside its
    valid area", "(almost) no valid pixels"). validate said it already of a history frame's empty mask."""
    import cv2

    from bevclassic.dataset.validate import validate_dataset

    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "3", "--seed", "3", "--town-size", "800", "-q"]) == 0
    rows = [json.loads(line) for line in (d / "samples.jsonl").read_text().splitlines()]
    cv2.imwrite(str(d / "queries" / "zero.png"), np.zeros((200, 200), np.uint8))
    rows[1]["query"] = "queries/zero.png"
    rows[1].pop("query_valid", None)
    rows[2]["query_valid"] = "queries/zero.png"
    (d / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    ds, errors, summary = validate_dataset(d)
    assert not errors
    said = [w for w in summary["warnings"] if "samples.jsonl" in w]
    assert len(said) == 2, said
    assert "samples.jsonl:2, key 'query'" in said[0] and "no class" in said[0]
    assert "samples.jsonl:3, key 'query_valid'" in said[1] and "observed nothing" in said[1]
    # a config that builds its BEV from sensors reads no query raster (validate --preset lidar): nothing to say
    assert not [w for w in validate_dataset(d, reads_query=False)[2]["warnings"] if "samples.jsonl" in w]


# --- localize --id "" is a usage error -----------------------------------------------------------------------
def test_localize_of_an_empty_id_is_a_usage_error(tmp_path, capsys):
    """`localize d --id "$ID" --out b` with ID unset: exit 1, "no sample with id ''", after the dataset was read
    (bev said "a dataset folder needs --id", exit 2, and an empty path is a usage error everywhere)."""
    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--town-size", "800",
                     "-q"]) == 0
    capsys.readouterr()
    assert cli_main(["localize", str(tmp_path / "d"), "--id", " ", "--out", str(tmp_path / "b")]) == 2
    assert "--id: an empty sample id (an unset variable in a script?)" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()
