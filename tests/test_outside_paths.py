"""Every command that opens a dataset takes the --allow-outside-paths its refusals name."""
from __future__ import annotations

import json
import os

import pytest

from bevclassic.cli import build_parser, main

from test_probe15 import _tiny_dataset


def _linked_dataset(tmp_path):
    """A dataset whose maps and queries are symlinks to folders outside it."""
    src = _tiny_dataset(tmp_path)
    ds = tmp_path / "linked"
    ds.mkdir()
    for name in ("dataset.json", "samples.jsonl"):
        (ds / name).write_bytes((src / name).read_bytes())
    os.symlink(src / "maps", ds / "maps")
    os.symlink(src / "queries", ds / "queries")
    return ds


def test_localize_refuses_a_path_outside_the_dataset_naming_a_flag_it_takes(tmp_path, capsys):
    ds = _linked_dataset(tmp_path)
    assert main(["localize", str(ds), "--id", "q0", "--out", str(tmp_path / "b1"), "-q"]) == 1
    err = capsys.readouterr().err
    assert "leads outside the dataset folder" in err and "--allow-outside-paths" in err
    assert main(["localize", str(ds), "--id", "q0", "--out", str(tmp_path / "b2"), "-q",
                 "--allow-outside-paths"]) == 0
    assert json.loads((tmp_path / "b2" / "bundle.json").read_text())["error"]["position_m"] < 1.0


@pytest.mark.parametrize("argv", [
    ["eval", "D", "--out", "O"], ["validate", "D"], ["localize", "D", "--id", "x", "--out", "O"],
    ["bev", "D", "--id", "x", "--out", "O"], ["index", "D"], ["train-retriever", "D", "--out", "m.pt"]])
def test_every_command_that_opens_a_dataset_takes_the_flag(argv):
    args = build_parser().parse_args(argv + ["--allow-outside-paths"])
    assert args.allow_outside_paths is True
