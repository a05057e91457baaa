"""Session 17's probe (eval/results/probe17_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file / key, or the right result)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from bevclassic.errors import InputError


# --- two dataset builds into one folder at once: the second is refused, not interleaved ----------
def test_a_second_dataset_writer_on_a_folder_being_written_is_refused_naming_the_first(tmp_path, capsys):
    from bevclassic._io import FolderLockedError
    from bevclassic.cli import main
    from bevclassic.dataset import DatasetWriter, read_jsonl

    d = tmp_path / "d"
    w = DatasetWriter(d)
    w.add_sample({"id": "a", "map": "maps/m.png", "query": "queries/a.png"})
    # `synth --out d --overwrite` while the first build runs: it said "wrote 20 samples", as did the first,
    # and the folder held the second's samples beside the first's map (or lines of both in one file)
    with pytest.raises(FolderLockedError) as e:
        DatasetWriter(d, overwrite=True)
    assert f"pid {os.getpid()}" in str(e.value)
    assert main(["synth", "--out", str(d), "--overwrite", "--samples", "1", "--town-size", "800", "-q"]) == 1
    err = capsys.readouterr().err
    assert "in use by another run" in err and f"pid {os.getpid()}" in err and "Traceback" not in err
    # without --overwrite the advice was "replace it with --overwrite": a second writer onto the first
    assert main(["synth", "--out", str(d), "--samples", "1", "--town-size", "800", "-q"]) != 0
    assert "--overwrite" not in capsys.readouterr().err
    assert (d / "samples.jsonl.part").read_text().count("\n") == 1  # the first build's line, untouched
    w.close()
    assert [s["id"] for _, s in read_jsonl(d / "samples.jsonl")] == ["a"]
    # once the first has finished, the folder is a dataset like any other: --overwrite replaces it
    with DatasetWriter(d, overwrite=True) as w2:
        w2.add_sample({"id": "b", "map": "maps/m.png", "query": "queries/b.png"})
    assert [s["id"] for _, s in read_jsonl(d / "samples.jsonl")] == ["b"]
