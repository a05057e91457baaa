"""Session 23's structural pass (eval/results/split23_notes.md): one reader, one check, one writer for each
job. Each test fails on the code before its change: a second copy that answered differently."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from test_dataset import _hand_made


def _run_record(**extra) -> dict:
    return {"preset": "fast", "localizer": {"frames": 1}, "dataset": "/data/town", **extra}


# --- one reader of a run folder's config.json -------------------------------------------------------
def test_a_run_folder_whose_config_has_a_byte_order_mark_is_a_run_folder_everywhere(tmp_path):
    from bevclassic.dataset import Dataset
    from bevclassic.errors import DatasetError
    from bevclassic.evaluation import check_run_folder

    run = tmp_path / "run"
    run.mkdir()
    # an editor's byte-order mark: the run-folder check read config.json as plain UTF-8 and refused the folder
    # ("not a bevclassic run folder") while the config check and the dataset reader read past the mark
    (run / "config.json").write_bytes(b"\xef\xbb\xbf" + json.dumps(_run_record()).encode())
    (run / "report.md").write_text("# a run\n")
    check_run_folder(run)
    from bevclassic.evaluation import read_run_config

    assert read_run_config(run)["dataset"] == "/data/town"
    (run / "predictions.jsonl").write_text("")
    with pytest.raises(DatasetError, match="eval run folder .* its dataset is /data/town"):
        Dataset(run)


@pytest.mark.parametrize("content", [b"[1, 2]", b"{\"localizer\": 5, \"dataset\": \"d\"}", b"{\"dataset\": \"d\"}",
                                     b"{torn", b"\xff\xfe"])
def test_read_run_config_is_none_for_what_no_run_wrote(tmp_path, content):
    from bevclassic.evaluation import is_run_config, read_run_config

    (tmp_path / "config.json").write_bytes(content)
    assert read_run_config(tmp_path) is None
    assert read_run_config(tmp_path / "nowhere") is None
    assert is_run_config(_run_record()) and not is_run_config({"localizer": {}}) and not is_run_config([1])


def test_a_settings_file_error_is_an_input_error_and_a_config_error_naming_file_and_line(tmp_path):
    from bevclassic.config import load_config_json
    from bevclassic.errors import ConfigError, InputError

    bad = tmp_path / "preset.json"
    bad.write_text('{\n  "frames": 2,\n  "aligner": \n}\n')
    with pytest.raises(ConfigError) as e:
        load_config_json(bad)
    assert isinstance(e.value, InputError) and (e.value.file, e.value.line) == (str(bad), 4)
    assert str(e.value).startswith(f"{bad}:4: malformed JSON")
    # a missing file was a bare FileNotFoundError (an OSError, neither of the two)
    with pytest.raises(ConfigError, match="settings file not found") as e:
        load_config_json(tmp_path / "missing.json")
    assert isinstance(e.value, InputError)
    (tmp_path / "folder.json").mkdir()
    with pytest.raises(ConfigError, match="is a folder, not a settings file"):
        load_config_json(tmp_path / "folder.json")
