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
