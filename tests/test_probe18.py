"""Session 18's probe (eval/results/probe18_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the key, or the right result)."""
from __future__ import annotations

import json

import pytest

from test_dataset import _hand_made


# --- validate --set checks the whole config, as eval does ------------------------------------------
@pytest.mark.parametrize("override, named", [
    ("aligner.options.corridor_reach_m=500", "corridor_reach_m: 500.0 is out of range"),
    ("aligner.name=nope", "unknown aligner 'nope'"),
    ("aligner.options.nope=1", "unknown key 'nope'"),
])
def test_validate_refuses_the_stage_options_eval_refuses(tmp_path, capsys, override, named):
    from bevclassic.cli import main

    root = tmp_path / "d"
    _hand_made(root)
    # validate said "format v1, valid" (exit 0) with the option eval then refused (exit 2)
    assert main(["eval", str(root), "--out", str(tmp_path / "r"), "--set", override]) == 2
    assert named in capsys.readouterr().err
    assert main(["validate", str(root), "--set", override]) == 2
    out, err = capsys.readouterr()
    assert named in err and "valid" not in out
    assert main(["validate", str(root)]) == 0  # the dataset itself is valid

