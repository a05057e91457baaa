"""Every command that opens a dataset takes the --allow-outside-paths its refusals name."""
from __future__ import annotations

import json
import os

import pytest

from bevclassic.cli import build_parser, main
from bevclassic.dataset import DatasetWriter, Sample
from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.raster import render_query

from test_retrieval import toy_town


def _linked_dataset(tmp_path):
    """A dataset whose map is a symlink to a file outside its folder."""
    town = toy_town(seed=5, size_m=200.0)
    with DatasetWriter(tmp_path / "src", classes=town.classes, grid_cells=4) as w:
        rel = w.add_map("town", town)
        pose = Pose2D(101.0, 98.0, 0.7)
        q, _ = w.write_query("q0", render_query(town, pose, EgoFrame((120, 120), 0.5)))
        w.add_sample(Sample(id="q0", map=rel, window=(40.0, 40.0, 160.0, 160.0), pose=pose, query=q))
    ds = tmp_path / "linked"
    ds.mkdir()
    for name in ("dataset.json", "samples.jsonl"):
        (ds / name).write_bytes((tmp_path / "src" / name).read_bytes())
    os.symlink(tmp_path / "src" / "maps", ds / "maps")
    os.symlink(tmp_path / "src" / "queries", ds / "queries")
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
