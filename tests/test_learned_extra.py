"""Without torch everything else works, and the learned parts name the extra to install.

Torch is made unimportable in a fresh interpreter (``sys.modules["torch"] = None``,
which makes ``import torch`` raise ImportError) instead of being uninstalled.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HINT = "pip install 'bevclassic[learned]'"

# run the CLI (or a snippet) with torch blocked
_PRELUDE = "import sys\nsys.modules['torch'] = None\n"


def _run_blocked(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _PRELUDE + code], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def _cli(args: list[str]) -> str:
    return f"from bevclassic.cli import main\nsys.exit(main({args!r}))\n"


def _tiny_dataset(root: Path) -> None:
    import numpy as np

    from bevclassic.dataset import DatasetWriter, Sample
    from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
    from bevclassic.raster import CLASSES, MapRaster, render_query

    frame = MapFrame((0.0, 0.0, 100.0, 100.0), 1.0)
    layers = np.zeros((len(CLASSES),) + frame.shape, bool)
    layers[0, 40:60, :] = True
    m = MapRaster(layers, CLASSES, frame)
    with DatasetWriter(root, grid_cells=4) as w:
        rel = w.add_map("town", m)
        pose = Pose2D(30.0, 50.0, 0.0)
        qrel, vrel = w.write_query("s0", render_query(m, pose, EgoFrame.square(20.0, 1.0)))
        w.add_sample(Sample("s0", rel, None, pose, qrel, 1.0, query_valid=vrel))


def test_without_torch_the_registry_and_classical_stages_work(tmp_path):
    code = textwrap.dedent("""
        import json
        from bevclassic import registry
        import bevclassic.learned                      # cheap: no torch at import
        from bevclassic.learned import data            # numpy-only parts work
        names = registry.available("retriever")
        registry.create("retriever", "pyramid", {})    # classical stages unaffected
        try:
            registry.create("retriever", "learned", {"model": "model.pt"})
        except Exception as e:
            print(json.dumps({"names": names, "type": type(e).__name__, "msg": str(e)}))
    """)
    out = _run_blocked(code, tmp_path)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert "learned" in got["names"] and "pyramid" in got["names"]
    assert got["type"] == "MissingExtraError"
    assert HINT in got["msg"] and "'torch'" in got["msg"]


def test_without_torch_the_cli_lists_plugins_and_learned_commands_name_the_extra(tmp_path):
    plugins = _run_blocked(_cli(["plugins"]), tmp_path)
    assert plugins.returncode == 0, plugins.stderr
    assert "learned" in plugins.stdout and "model = \"\"" in plugins.stdout

    data = tmp_path / "data"
    _tiny_dataset(data)
    train = _run_blocked(_cli(["train-retriever", str(data), "--out", str(tmp_path / "m.pt")]), tmp_path)
    assert train.returncode == 1
    assert HINT in train.stderr, train.stderr

    ev = _run_blocked(_cli(["eval", str(data), "--out", str(tmp_path / "run"), "--quiet", "--no-plots",
                            "--preset", "learned", "--set", "retriever.options.model=m.pt"]), tmp_path)
    assert ev.returncode != 0
    assert HINT in ev.stderr, ev.stderr
    assert "Traceback" not in ev.stderr
