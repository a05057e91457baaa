"""Session 26, lead: the benchmarks' processes set up as the command line sets up its own."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

EVAL = Path(__file__).resolve().parents[1] / "eval"


def test_every_eval_script_that_localizes_in_its_process_sets_it_up_like_the_command_line():
    # bench_speed's worker runs in trees older than bevclassic._malloc and sets the thresholds itself
    localizes = re.compile(r"\bevaluate\(|\bLocalizer\(|\.localize\(")
    missing = sorted(p.name for p in EVAL.glob("*.py")
                     if p.name not in ("_common.py", "bench_speed.py") and localizes.search(p.read_text("utf-8"))
                     and "setup_process()" not in p.read_text("utf-8"))
    assert missing == []


def test_setup_process_fixes_the_malloc_thresholds_and_one_opencv_thread():
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import _common, cv2, bevclassic._malloc as m; "
            "assert not m._set; _common.setup_process(); print(m._set, cv2.getNumThreads())")
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", code, str(EVAL)], capture_output=True, text=True, env=env,
                         check=True).stdout.split()
    assert out == ["True", "1"]
